//! `wrizz plan`: sample point pairs on a folder of images into a plan file.

use anyhow::{bail, Result};
use std::path::PathBuf;

use crate::labels::plan::{scan_images_with, Plan, PlanSettings};

/// Arguments of `wrizz plan`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Defaults follow the paper: per image one intra-image pair (points at least 5% of min(W, H) \
apart), per two images one cross-image pair: 3 pairs per 2 images. The same seed and images give \
a byte-identical plan. If -o already exists (or with --extend OLD), its pairs are kept exactly \
and only images it does not have are planned, with its settings.")]
pub struct Args {
    /// Folder of images (searched recursively for png, jpg, jpeg, tif, tiff).
    pub images: PathBuf,
    /// Plan file to write.
    #[arg(short, long, value_name = "PLAN.json")]
    pub output: PathBuf,
    /// Keep this plan's pairs and settings and add pairs for new images only [default: -o if it
    /// exists].
    #[arg(long, value_name = "OLD_PLAN")]
    pub extend: Option<PathBuf>,
    /// Plan from scratch even if -o exists (labels of the old pairs will match no planned pair).
    #[arg(long, conflicts_with = "extend")]
    pub overwrite: bool,
    /// Random seed [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Intra-image pairs per image [default: 1].
    #[arg(long, value_name = "N")]
    pub intra_per_image: Option<u32>,
    /// Cross-image pairs per randomly paired couple of images [default: 1].
    #[arg(long, value_name = "N")]
    pub cross_per_image_pair: Option<u32>,
    /// Minimum distance between an intra pair's points, as a fraction of min(W, H)
    /// [default: 0.05].
    #[arg(long, value_name = "F")]
    pub min_separation: Option<f64>,
    /// Fraction of points forced into the bottom half of the image, where the ground is; the
    /// rest are uniform (the paper uses 0.9 on RUGD) [default: 0].
    #[arg(long, value_name = "F")]
    pub bottom_bias: Option<f64>,
    /// Fraction of pairs marked `overlap`, to be labeled by a second annotator for agreement
    /// [default: 0].
    #[arg(long, value_name = "F")]
    pub overlap: Option<f64>,
    /// Fraction of pairs marked `repeat`: `wrizz label` shows them a second time to the same
    /// annotator later in the session, and `wrizz stats` reports self-agreement [default: 0].
    #[arg(long, value_name = "F")]
    pub repeat: Option<f64>,
}

impl Args {
    fn settings(&self) -> PlanSettings {
        let d = PlanSettings::default();
        PlanSettings {
            seed: self.seed.unwrap_or(d.seed),
            intra_per_image: self.intra_per_image.unwrap_or(d.intra_per_image),
            cross_per_image_pair: self.cross_per_image_pair.unwrap_or(d.cross_per_image_pair),
            min_separation: self.min_separation.unwrap_or(d.min_separation),
            bottom_bias: self.bottom_bias.unwrap_or(d.bottom_bias),
            overlap: self.overlap.unwrap_or(d.overlap),
            repeat: self.repeat.unwrap_or(d.repeat),
        }
    }

    // Flags given that differ from the plan being extended: extending keeps its settings.
    fn clashes(&self, old: &PlanSettings) -> Vec<String> {
        let mut out = Vec::new();
        let mut check = |flag: &str, given: Option<String>, had: String| {
            if let Some(g) = given {
                if g != had {
                    out.push(format!("{flag} {g} (the plan has {had})"));
                }
            }
        };
        check(
            "--seed",
            self.seed.map(|v| v.to_string()),
            old.seed.to_string(),
        );
        check(
            "--intra-per-image",
            self.intra_per_image.map(|v| v.to_string()),
            old.intra_per_image.to_string(),
        );
        check(
            "--cross-per-image-pair",
            self.cross_per_image_pair.map(|v| v.to_string()),
            old.cross_per_image_pair.to_string(),
        );
        check(
            "--min-separation",
            self.min_separation.map(|v| v.to_string()),
            old.min_separation.to_string(),
        );
        check(
            "--bottom-bias",
            self.bottom_bias.map(|v| v.to_string()),
            old.bottom_bias.to_string(),
        );
        check(
            "--overlap",
            self.overlap.map(|v| v.to_string()),
            old.overlap.to_string(),
        );
        check(
            "--repeat",
            self.repeat.map(|v| v.to_string()),
            old.repeat.to_string(),
        );
        out
    }
}

pub fn run(args: Args) -> Result<()> {
    let base = match (&args.extend, args.overwrite) {
        (Some(old), _) => Some(old.clone()),
        (None, false) if args.output.exists() => Some(args.output.clone()),
        _ => None,
    };
    let old = match &base {
        Some(p) => Some(Plan::load(p)?),
        None => None,
    };
    if let (Some(old), Some(p)) = (&old, &base) {
        let clashes = args.clashes(&old.settings);
        if !clashes.is_empty() {
            bail!(
                "{} already exists and extending it keeps its settings, but you asked for {}; \
                 drop those flags, write a new plan with another -o, or pass --overwrite",
                p.display(),
                clashes.join(", ")
            );
        }
    } else {
        args.settings().check()?;
    }

    let bar = crate::cli::progress::bar("reading images");
    let images = scan_images_with(&args.images, &|n| bar.set_length(n as u64), &|| bar.inc(1))?;
    bar.finish_and_clear();

    let mut plan = match (old, &base) {
        (Some(old), Some(p)) => {
            let kept = old.pairs.len();
            let (plan, report) = old.extend(images)?;
            println!(
                "extending {}: kept {kept} pairs, {} new images, {} new pairs",
                p.display(),
                report.new_images.len(),
                report.new_pairs
            );
            for m in &report.missing_images {
                eprintln!(
                    "warning: {m} is in the plan but not in {} (its pairs are kept)",
                    args.images.display()
                );
            }
            for c in &report.changed_images {
                eprintln!(
                    "warning: {c} changed since it was planned (its pairs are kept; run `wrizz validate` on your labels)"
                );
            }
            plan
        }
        _ => Plan::new(images, args.settings())?,
    };
    // Remembered so `label`, `validate`, `train --plan` and `eval --plan` need no --images.
    plan.set_images_dir(&args.images, &args.output)?;
    plan.save(&args.output)?;
    let (intra, cross) = plan.counts();
    println!(
        "{} images, {} pairs ({intra} intra, {cross} cross), {} marked overlap",
        plan.images.len(),
        plan.pairs.len(),
        plan.overlap_count()
    );
    if plan.repeat_count() > 0 {
        println!(
            "{} pairs marked repeat (shown again to the same annotator)",
            plan.repeat_count()
        );
    }
    println!("wrote {}", args.output.display());
    Ok(())
}
