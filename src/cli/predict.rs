//! `wrizz predict`: traversability heatmaps for images.

use std::path::PathBuf;

use crate::train::config::{DeviceChoice, Precision};

/// Arguments of `wrizz predict`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "For each image writes into OUT_DIR, by --format:\n  png (the default): <stem>.heatmap.png (warm = more traversable), <stem>.overlay.png (heatmap over the photo) and <stem>.trav.png (8-bit grayscale map, value/255 = traversability);\n  npy: <stem>.npy, the float32 map at network resolution (H x W), for scripts (numpy.load).\n--format npy writes only the .npy; --format png,npy (or --format png --format npy) writes both.\nImages found in a folder keep their subfolder under OUT_DIR (coll/a/x.png -> OUT_DIR/a/x.*); two images that would write the same names are refused before anything is written."
)]
pub struct Args {
    /// Checkpoint (.safetensors), run directory (its best.safetensors), or the authors' model as
    /// a torch.save .pth (run at 240x424).
    #[arg(long, value_name = "CKPT")]
    pub model: PathBuf,
    /// Images, or directories of images (with --image-list: the one folder it lists).
    #[arg(value_name = "IMAGES", required = true)]
    pub images: Vec<PathBuf>,
    /// Predict only the images FILE lists, in the one folder given: one path per line, or a
    /// .csv whose first column is the image (a header row first), as the WayFAST dataset's
    /// index lists its colour frames beside their depth and traction images.
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,
    /// Output directory.
    #[arg(short = 'o', long = "out", value_name = "OUT_DIR")]
    pub out: PathBuf,
    /// What to write: png (heatmap, overlay, 8-bit map), npy (float32 map); a list or repeated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "png",
        value_name = "FORMAT"
    )]
    pub format: Vec<MapFormat>,
    /// Also show each heatmap in the terminal (needs the png format).
    #[arg(long)]
    pub show: bool,
    /// Where to predict: cpu, or cuda (needs a CUDA build of libtorch: make build-cuda).
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
    /// Inference arithmetic (BatchNorm is folded into the convolutions either way): bf16
    /// runs in channels-last layout, several times faster on AMX CPUs (and slower on CPUs
    /// without bf16 instructions, which a warning names), maps typically within 0.01 of fp32's.
    #[arg(long, value_enum, default_value_t = Precision::Fp32)]
    pub precision: Precision,
    /// How images of another size become the network's input: reference (the authors' skimage
    /// resize) or bilinear [default: the model's, as its sidecar records; the authors' .pth:
    /// reference; a wrizz run from before --resize: bilinear].
    #[arg(long, value_enum)]
    pub resize: Option<crate::images::Resize>,
}

/// An output of `wrizz predict`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MapFormat {
    Png,
    Npy,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

/// How `--show` can draw here: Err(why not) when standard output is not a terminal or the
/// terminal cannot draw (TERM unset or dumb); else whether to use kitty and iTerm2 images, from
/// the environment only. viuer would otherwise query the terminal and wait for an answer with
/// no time limit, which a silent terminal never gives.
#[cfg(any(feature = "train", test))]
fn show_mode(
    stdout_is_terminal: bool,
    env: &crate::tui::graphics::detect::TermEnv,
) -> Result<(bool, bool), &'static str> {
    if !stdout_is_terminal {
        return Err("standard output is not a terminal");
    }
    let term = env.term.as_deref().unwrap_or("");
    if term.is_empty() || term == "dumb" {
        return Err("the terminal (TERM unset or dumb) cannot draw images");
    }
    let program = env.term_program.as_deref().unwrap_or("");
    let kitty = !env.is_multiplexer() && (term.contains("kitty") || program == "ghostty");
    let iterm = !env.is_multiplexer() && matches!(program, "iTerm.app" | "WezTerm");
    Ok((kitty, iterm))
}

/// Draws a heatmap in the terminal (`--show`).
#[cfg(feature = "train")]
fn show(heatmap: &std::path::Path, (use_kitty, use_iterm): (bool, bool)) -> anyhow::Result<()> {
    let conf = viuer::Config {
        absolute_offset: false,
        width: Some(60),
        use_kitty,
        use_iterm,
        ..Default::default()
    };
    let img = image::open(heatmap)?;
    viuer::print(&img, &conf).map_err(|e| anyhow::anyhow!("showing {}: {e}", heatmap.display()))?;
    Ok(())
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::predict::Predicted;
    let outputs = crate::train::predict::Outputs {
        png: args.format.contains(&MapFormat::Png),
        npy: args.format.contains(&MapFormat::Npy),
    };
    if args.show && !outputs.png {
        crate::bail_usage!(
            "--show shows the heatmap PNG: add png to --format (e.g. --format png,npy)"
        );
    }
    let shows = match show_mode(
        std::io::IsTerminal::is_terminal(&std::io::stdout()),
        &crate::tui::graphics::detect::TermEnv::from_env(),
    ) {
        Ok(mode) => args.show.then_some(mode),
        Err(why) => {
            if args.show {
                eprintln!("note: --show draws nothing: {why} (the heatmap PNGs are written)");
            }
            None
        }
    };
    crate::fsio::check_out_folder(&args.out, "-o", "a folder for the maps")?;
    let device = args.device.resolve()?;
    crate::cli::warn_of_bf16_fallback(args.precision, args.device);
    let (files, earlier_maps) = match &args.image_list {
        Some(list) => {
            let [root] = args.images.as_slice() else {
                crate::bail_usage!(
                    "--image-list names images in one folder: give that folder alone, not {} paths",
                    args.images.len()
                );
            };
            let listed = crate::images::list::read_image_list(list)?;
            (crate::train::predict::listed_inputs(root, &listed)?, 0)
        }
        None => crate::train::predict::inputs(&args.images, &args.out)?,
    };
    if earlier_maps > 0 {
        eprintln!(
            "note: left out {} in {} (files named *.heatmap.png, *.overlay.png or *.trav.png there)",
            crate::count(earlier_maps, "earlier map", "earlier maps"),
            args.out.display()
        );
    }
    let mut model = crate::train::checkpoint::load(&args.model, device)?;
    if let Some(resize) = args.resize {
        model.sidecar.resize = resize;
    }
    let bar = crate::cli::progress::bar("predicting");
    bar.set_length(files.len() as u64);
    let mut shown: Result<(), anyhow::Error> = Ok(());
    let done = crate::train::predict::predict_images_as(
        &model,
        &files,
        &args.out,
        device,
        args.precision,
        outputs,
        &mut |p| {
            bar.inc(1);
            let w = match p {
                Predicted::Written(w) => w,
                Predicted::Unreadable { why, .. } => {
                    bar.suspend(|| eprintln!("skipped: {why}"));
                    return;
                }
            };
            let mut written: Vec<String> = Vec::new();
            if let Some(p) = &w.png {
                written.extend([
                    p.heatmap.display().to_string(),
                    p.overlay.display().to_string(),
                    p.map.display().to_string(),
                ]);
            }
            if let Some(n) = &w.npy {
                written.push(n.display().to_string());
            }
            bar.suspend(|| println!("{} -> {}", w.source.display(), written.join(", ")));
            if let (Some(mode), Some(p), Ok(())) = (shows, &w.png, &shown) {
                shown = bar.suspend(|| show(&p.heatmap, mode));
            }
        },
    )?;
    bar.finish_and_clear();
    shown?;
    let unreadable: Vec<String> = done
        .iter()
        .filter_map(|p| match p {
            Predicted::Unreadable { why, .. } => Some(why.clone()),
            Predicted::Written(_) => None,
        })
        .collect();
    if !unreadable.is_empty() {
        anyhow::bail!(
            "{}\nthey have no maps; {}",
            crate::images::unreadable_report(&unreadable, done.len()),
            match done.len() - unreadable.len() {
                0 => "there were no other images".to_string(),
                1 => "the other image does".to_string(),
                n => format!("the other {n} images do"),
            }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tui::graphics::detect::TermEnv;

    #[test]
    fn show_draws_only_on_a_terminal_and_queries_none() {
        let env = |term: Option<&str>, program: Option<&str>, tmux: bool| TermEnv {
            tmux,
            term: term.map(String::from),
            term_program: program.map(String::from),
        };
        let xterm = env(Some("xterm-256color"), None, false);
        assert!(show_mode(false, &xterm)
            .unwrap_err()
            .contains("not a terminal"));
        assert!(show_mode(true, &env(None, None, false)).is_err());
        assert!(show_mode(true, &env(Some("dumb"), None, false)).is_err());
        assert_eq!(show_mode(true, &xterm), Ok((false, false)));
        assert_eq!(
            show_mode(true, &env(Some("xterm-kitty"), None, false)),
            Ok((true, false))
        );
        assert_eq!(
            show_mode(true, &env(Some("xterm-kitty"), None, true)),
            Ok((false, false))
        );
        assert_eq!(
            show_mode(true, &env(Some("xterm-256color"), Some("iTerm.app"), false)),
            Ok((false, true))
        );
    }
}
