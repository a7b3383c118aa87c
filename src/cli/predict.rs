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
    /// Images, or directories of images.
    #[arg(value_name = "IMAGES", required = true)]
    pub images: Vec<PathBuf>,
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
    /// runs in channels-last layout, several times faster on AMX CPUs, maps within about 0.01.
    #[arg(long, value_enum, default_value_t = Precision::Fp32)]
    pub precision: Precision,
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

/// Draws a heatmap in the terminal (`--show`).
#[cfg(feature = "train")]
fn show(heatmap: &std::path::Path) -> anyhow::Result<()> {
    let conf = viuer::Config {
        absolute_offset: false,
        width: Some(60),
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
        anyhow::bail!("--show shows the heatmap PNG: add png to --format (e.g. --format png,npy)");
    }
    let device = args.device.resolve()?;
    let files = crate::train::predict::inputs(&args.images)?;
    let model = crate::train::checkpoint::load(&args.model, device)?;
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
                    bar.suspend(|| eprintln!("skipped {why}"));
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
            if let (true, Some(p), Ok(())) = (args.show, &w.png, &shown) {
                shown = bar.suspend(|| show(&p.heatmap));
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
