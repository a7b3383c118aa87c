//! `wrizz study scaling`: the scaling study (`crate::train::study`).

use std::path::PathBuf;

use crate::train::config::ranges;

/// Arguments of `wrizz study`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub study: Study,
}

/// The studies.
#[derive(clap::Subcommand, Debug)]
pub enum Study {
    /// HDR against labels for random and active pair selection, with the simulated annotator.
    Scaling(ScalingArgs),
}

/// Arguments of `wrizz study scaling`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Per seed: a pool of synthetic scenes (or --images with --masks/--tiers) to select pairs on, and \
held-out test scenes whose pairs are answered without mistakes and never selected. The first \
round (random) is shared by the arms; each later budget adds one round of the arm's choosing, \
answered by the simulated annotator, and a model trained from scratch on the arm's labels is \
scored on the test pairs. Writes DIR/scaling.json (every point), DIR/ratio.json (the label ratio \
with a bootstrap 95% interval, when both arms ran) and DIR/scaling.png, and prints a table. \
scaling.json is rewritten after every seed: run the same command in the same DIR again and it \
keeps the finished seeds (DIR/study.json holds the settings; other settings there are refused). \
With --images, the data counts, not its paths: every image's fingerprint, its mask's sha256 and the \
tier map's content; the same data under another path resumes, changed data is refused, naming it. \
Protocol: docs/results.md, \"Scaling study\".")]
pub struct ScalingArgs {
    /// Output directory.
    #[arg(short = 'o', long = "out", value_name = "DIR")]
    pub out: PathBuf,
    /// A tiny study for tests (one seed, budgets 8,16, small scenes, 2 epochs): about a minute.
    #[arg(long)]
    pub quick: bool,
    /// Seeds (1..=N) [default: 5; --quick: 1].
    #[arg(allow_negative_numbers = true, long, value_name = "N", value_parser = ranges::at_least(1u64))]
    pub seeds: Option<u64>,
    /// Labels per arm at which a model is trained, increasing [default: 32,64,128,256,512].
    #[arg(allow_negative_numbers = true, long, value_name = "N,..", value_delimiter = ',', value_parser = ranges::at_least_one)]
    pub budgets: Vec<usize>,
    /// Which arms to run.
    #[arg(long, value_name = "ARM,..", value_delimiter = ',', value_parser = ["random", "active"], default_value = "random,active")]
    pub arms: Vec<String>,
    /// Training epochs of each model [default: 8; --quick: 2].
    #[arg(allow_negative_numbers = true, long, value_name = "N", value_parser = ranges::at_least_one)]
    pub epochs: Option<usize>,
    /// Synthetic pool scenes per seed [default: 64; --quick: 6].
    #[arg(allow_negative_numbers = true, long, value_name = "N", value_parser = ranges::at_least(1u64))]
    pub scenes: Option<u64>,
    /// The simulated annotator's mistake probability at the equal band's edge.
    #[arg(allow_negative_numbers = true, long, value_name = "F", default_value_t = 0.1, value_parser = ranges::probability)]
    pub noise: f64,
    /// Ground-truth differences up to this are "equal".
    #[arg(allow_negative_numbers = true, long, value_name = "D", default_value_t = 0.1, value_parser = ranges::fraction)]
    pub equal_band: f64,
    /// Share of each active round drawn at random.
    #[arg(allow_negative_numbers = true, long, value_name = "F", default_value_t = 0.25, value_parser = ranges::probability)]
    pub random_mix: f64,
    /// Real images instead of synthetic scenes (with --masks and --tiers).
    #[arg(long, value_name = "DIR", requires_all = ["masks", "tiers"])]
    pub images: Option<PathBuf>,
    /// Class masks of --images, laid out as they are.
    #[arg(long, value_name = "DIR", requires = "images")]
    pub masks: Option<PathBuf>,
    // The help names the built-in maps from their list.
    #[arg(
        long,
        value_name = "MAP",
        requires = "images",
        help = super::train::tiers_help("The masks' tier map")
    )]
    pub tiers: Option<PathBuf>,
    /// With --images: the share of images each seed holds out for testing.
    #[arg(allow_negative_numbers = true, long, value_name = "F", default_value_t = 0.2, value_parser = ranges::open_fraction)]
    pub test_fraction: f64,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::study::{self, Arm, Scenes, StudyConfig};
    let Study::Scaling(a) = args.study;
    // Before any scene is made or model trained: a file at -o would fail only then.
    crate::fsio::check_out_folder(&a.out, "-o", "a folder for the study")?;
    let started = std::time::Instant::now();
    let mut cfg = if a.quick {
        StudyConfig::quick(a.out.clone())
    } else {
        StudyConfig::full(a.out.clone())
    };
    if let Some(n) = a.seeds {
        cfg.seeds = n;
    }
    if !a.budgets.is_empty() {
        cfg.budgets = a.budgets.clone();
    }
    cfg.arms = a
        .arms
        .iter()
        .map(|s| {
            if s == "active" {
                Arm::Active
            } else {
                Arm::Random
            }
        })
        .collect();
    if let Some(e) = a.epochs {
        cfg.epochs = e;
    }
    if let (Some(n), Scenes::Synth { pool, .. }) = (a.scenes, &mut cfg.scenes) {
        *pool = n;
    }
    if let (Some(images), Some(masks), Some(tiers)) = (&a.images, &a.masks, &a.tiers) {
        cfg.scenes = Scenes::Masks {
            images: images.clone(),
            masks: masks.clone(),
            tiers: tiers.clone(),
            test_fraction: a.test_fraction,
        };
        cfg.bottom_bias = 0.9;
    }
    cfg.noise = a.noise;
    cfg.equal_band = a.equal_band;
    cfg.random_mix = a.random_mix;
    let stop = super::train::stop_flag()?;
    let r = study::run(&cfg, stop, &super::progress::say)?;
    println!();
    print!("{}", r.scaling.table());
    if let Some(ratio) = &r.ratio {
        println!();
        println!("{}", ratio.summary());
    }
    println!();
    println!("wrote {}", r.json.display());
    println!(
        "wrote {}{}",
        r.png.display(),
        if r.png_text {
            ""
        } else {
            " (no font found: set WRIZZ_FONT to a .ttf for axis text)"
        }
    );
    println!("finished in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}
