//! `wrizz export-model`: a trained model for use outside wrizz (TorchScript, or the authors'
//! state_dict names).

use std::path::PathBuf;

pub use crate::train::config::ModelFormat;

/// Arguments of `wrizz export-model`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Formats (by default from the name given to -o):
  torchscript (.pt): the network traced into TorchScript, fp32, BatchNorm in eval mode. It takes \
an N x 3 x H x W float32 RGB batch in [0, 1] at the model's size (normalisation is inside) and \
gives N x 1 x H x W traversability in [0, 1]. Python: torch.jit.load(\"travnet.pt\"); C++: \
torch::jit::load. Resize frames of another size to the model's first (it trained on the \
resize its run records: reference = skimage.transform.resize).
  pth (.pth), safetensors (.safetensors): the weights under the authors' names, for their \
TravNetUp3NNRGB(pretrained=False, output_size=(H, W)).load_state_dict(...), which takes \
ImageNet-normalised input.
The model's size and what it takes are printed; --json prints them as one object.")]
pub struct Args {
    /// Checkpoint (.safetensors), run directory (its best.safetensors), or the authors' model as
    /// a torch.save .pth.
    #[arg(long, value_name = "CKPT")]
    pub model: PathBuf,
    /// File to write.
    #[arg(short = 'o', long = "out", value_name = "FILE")]
    pub out: PathBuf,
    /// What to write [default: from the file name: .pt torchscript, .pth pth, .safetensors
    /// safetensors].
    #[arg(long, value_enum)]
    pub format: Option<ModelFormat>,
    /// Print what was written as one JSON object (file, format, input and output shapes, size,
    /// resize, normalisation; a segmentation model's classes) instead of the message.
    #[arg(long)]
    pub json: bool,
}

/// The format to write: `--format`, else the one `-o`'s name implies; a name that implies
/// another format than `--format` is a usage error, so a `.pth` is never TorchScript.
pub fn chosen_format(args: &Args) -> anyhow::Result<ModelFormat> {
    let implied = ModelFormat::from_extension(&args.out);
    match (args.format, implied) {
        (Some(f), Some(i)) if f != i => crate::bail_usage!(
            "-o {} names a {} file, and --format asks for {}: name the file .{} or drop --format",
            args.out.display(),
            format_name(i),
            format_name(f),
            extension(f)
        ),
        (Some(f), _) => Ok(f),
        (None, Some(i)) => Ok(i),
        (None, None) => crate::bail_usage!(
            "cannot tell the format from -o {}: give --format torchscript, pth or safetensors, or name the file .pt, .pth or .safetensors",
            args.out.display()
        ),
    }
}

fn format_name(f: ModelFormat) -> &'static str {
    match f {
        ModelFormat::Torchscript => "torchscript",
        ModelFormat::Pth => "pth",
        ModelFormat::Safetensors => "safetensors",
    }
}

fn extension(f: ModelFormat) -> &'static str {
    match f {
        ModelFormat::Torchscript => "pt",
        ModelFormat::Pth => "pth",
        ModelFormat::Safetensors => "safetensors",
    }
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::{checkpoint, export};
    use anyhow::bail;
    if args.out.is_dir() {
        crate::bail_usage!(
            "-o {} is a folder: give a file name, e.g. {}",
            args.out.display(),
            args.out
                .join(format!("travnet.{}", args.format.map_or("pt", extension)))
                .display()
        );
    }
    let format = chosen_format(&args)?;
    check_target(&args, format)?;
    let mut loaded = checkpoint::load_any(&args.model, tch::Device::Cpu)?;
    let size = loaded.sidecar.size;
    let outputs = loaded.net.outputs();
    let mut info = serde_json::json!({
        "file": args.out.display().to_string(),
        "format": format,
        "source": loaded.path.display().to_string(),
        "size": {"height": size.height, "width": size.width},
        "resize": loaded.sidecar.resize,
        "normalization": {
            "mean": loaded.sidecar.normalization.mean.map(short_f64),
            "std": loaded.sidecar.normalization.std.map(short_f64),
        },
    });
    if let Some(seg) = &loaded.sidecar.segment {
        info["classes"] = serde_json::json!(seg.classes);
        info["tier_map"] = serde_json::json!(seg.tier_map);
    }
    match format {
        ModelFormat::Torchscript => {
            let module = export::traced(&mut loaded)?;
            let diff = export::check_trace(&module, &loaded)?;
            if diff.is_nan() || diff > export::TRACE_TOLERANCE {
                bail!(
                    "the traced module's maps differ from the network's by {diff:.2e} (more than {:.0e}): nothing written; please report this with the model",
                    export::TRACE_TOLERANCE
                );
            }
            export::save_torchscript(&module, &args.out)?;
            info["input"] = serde_json::json!({
                "shape": ["N", 3, size.height, size.width],
                "dtype": "float32",
                "channels": "RGB",
                "range": [0.0, 1.0],
                "normalised_inside": true,
            });
            info["output"] = output_info(outputs, size);
            info["trace_max_difference"] = serde_json::json!(diff);
        }
        ModelFormat::Pth | ModelFormat::Safetensors => {
            let n = export::save_reference_state_dict(&loaded.vs, format, &args.out)?;
            info["tensors"] = serde_json::json!(n);
            info["names"] = serde_json::json!("reference");
            info["input"] = serde_json::json!({
                "shape": ["N", 3, size.height, size.width],
                "dtype": "float32",
                "channels": "RGB",
                "normalised_inside": false,
            });
            info["output"] = output_info(outputs, size);
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&info)?);
        return Ok(());
    }
    let file = args.out.display();
    let (h, w) = (size.height, size.width);
    match format {
        ModelFormat::Torchscript => {
            println!("wrote {file}: TorchScript, traced on the CPU in fp32");
            println!(
                "  input:  N x 3 x {h} x {w} float32, RGB in [0, 1] (normalisation is inside)"
            );
            println!("  output: {}", output_words(outputs, size));
            println!("  Python: m = torch.jit.load(\"{file}\", map_location=\"cpu\"); m(x)");
            println!("  C++:    torch::jit::load(\"{file}\")");
        }
        _ => {
            println!(
                "wrote {file}: {} tensors under the authors' names ({})",
                info["tensors"],
                format_name(format)
            );
            let load = if format == ModelFormat::Pth {
                format!("torch.load(\"{file}\")")
            } else {
                format!("safetensors.torch.load_file(\"{file}\")")
            };
            let head = if outputs == 1 {
                String::new()
            } else {
                format!(", output_channels={outputs}")
            };
            println!(
                "  TravNetUp3NNRGB(pretrained=False, output_size=({h}, {w}){head}).load_state_dict({load})"
            );
            println!("  input: N x 3 x {h} x {w}, RGB in [0, 1] normalised with the ImageNet mean and std");
        }
    }
    if let Some(seg) = &loaded.sidecar.segment {
        println!(
            "  classes, in output order ({}): {}",
            seg.tier_map,
            seg.classes.join(", ")
        );
    }
    println!(
        "  frames of another size: resize to {h} x {w} (height x width) first, with the {} resize the model trained on",
        loaded.sidecar.resize
    );
    Ok(())
}

/// An f32 as the f64 its shortest decimal form names (0.485, not 0.48500001430511475).
#[cfg(feature = "train")]
fn short_f64(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(v as f64)
}

#[cfg(feature = "train")]
fn output_info(outputs: i64, size: crate::train::config::Size) -> serde_json::Value {
    let what = if outputs == 1 {
        "traversability in [0, 1], higher is easier to drive on"
    } else {
        "class logits"
    };
    serde_json::json!({"shape": ["N", outputs, size.height, size.width], "meaning": what})
}

#[cfg(feature = "train")]
fn output_words(outputs: i64, size: crate::train::config::Size) -> String {
    let (h, w) = (size.height, size.width);
    if outputs == 1 {
        format!("N x 1 x {h} x {w}, traversability in [0, 1] (higher: easier to drive on)")
    } else {
        format!("N x {outputs} x {h} x {w}, class logits")
    }
}

/// Refuses an -o that would destroy something. A file there is replaced only when it already
/// holds what this export writes (TorchScript, or the authors' names), so a run's checkpoints
/// and resume file, images, label files and anything else are kept.
#[cfg(feature = "train")]
fn check_target(args: &Args, format: ModelFormat) -> anyhow::Result<()> {
    use crate::labels::files::{sniff, FileKind};
    use crate::train::{checkpoint, names, pth};
    let out = &args.out;
    let keep = |what: &str| -> anyhow::Result<()> {
        anyhow::bail!(
            "-o {} is {what}: export-model replaces only a model file it wrote (TorchScript, or a state_dict under the authors' names); give another file name",
            out.display()
        )
    };
    if let Some(at) = out
        .ancestors()
        .skip(1)
        .find(|a| !a.as_os_str().is_empty() && a.exists())
    {
        if !at.is_dir() {
            crate::bail_usage!(
                "-o {}: {} is a file, not a folder",
                out.display(),
                at.display()
            );
        }
    }
    match sniff(out)? {
        None => return Ok(()),
        Some(FileKind::Folder) => return keep("a folder"),
        Some(k @ (FileKind::Plan | FileKind::Labels | FileKind::Shard | FileKind::Csv)) => {
            return keep(k.describe())
        }
        Some(FileKind::Other) => {}
    }
    let model = checkpoint::resolve_model(&args.model)?;
    if let (Ok(a), Ok(b)) = (std::fs::canonicalize(out), std::fs::canonicalize(&model)) {
        if a == b {
            return keep("the model being exported");
        }
    }
    // Read once: the file's tensors (if it holds a state_dict) decide both questions.
    let layout = checkpoint::read_tensors(out)
        .ok()
        .map(|t| names::detect(t.iter().map(|(n, _)| n.as_str())));
    let torchscript = layout.is_none() && pth::is_torchscript(out);
    let ours = match format {
        ModelFormat::Torchscript => torchscript,
        ModelFormat::Pth | ModelFormat::Safetensors => layout == Some(names::Layout::Reference),
    };
    if ours {
        return Ok(());
    }
    let what = match layout {
        Some(names::Layout::Wrizz) => "a wrizz checkpoint or resume file",
        Some(_) => "another model's weights",
        None if torchscript => "a TorchScript module, and the format asked for is another",
        None => "a file that is not an export of this format",
    };
    keep(what)
}
