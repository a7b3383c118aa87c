//! `wrizz demo`: the whole pipeline on synthetic scenes in a few minutes on a CPU.

use std::path::PathBuf;

use crate::train::config::ranges;

/// Arguments of `wrizz demo`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Synthesises scenes with known traversability, plans point pairs on them, answers them with a simulated annotator, trains on CPU at a reduced resolution (the paper's method, mean teacher, unless --no-mean-teacher) and prints the HDR of the untrained and the trained model on held-out scenes. Everything goes under --out (default demo-out/)."
)]
pub struct Args {
    /// Output directory (scenes, labels, run, heatmaps).
    #[arg(long, default_value = "demo-out", value_name = "DIR")]
    pub out: PathBuf,
    /// Training epochs (at least 1).
    #[arg(allow_negative_numbers = true, long, default_value_t = 12, value_parser = ranges::at_least_one)]
    pub epochs: usize,
    /// Training scenes, at least 1 (test scenes are a third of this, at least 2).
    #[arg(allow_negative_numbers = true, long, default_value_t = 48, value_parser = ranges::at_least(1u64))]
    pub scenes: u64,
    /// Train the student alone (the paper's INIT variant) instead of with the mean teacher.
    #[arg(long)]
    pub no_mean_teacher: bool,
    /// Seed of the whole demo: scenes, labels, initialisation and training.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::demo::{run, DemoConfig};
    // Before the scenes are made: a file at --out would fail only once they are.
    crate::fsio::check_out_folder(&args.out, "--out", "a folder for the demo's outputs")?;
    let started = std::time::Instant::now();
    let mut cfg = DemoConfig::new(args.out.clone());
    cfg.epochs = args.epochs;
    cfg.train_scenes = args.scenes;
    cfg.test_scenes = (args.scenes / 3).max(2);
    cfg.mean_teacher = !args.no_mean_teacher;
    cfg.seed = args.seed;
    let stop = super::train::stop_flag()?;
    let r = run(&cfg, stop, &super::progress::say)?;
    println!();
    print!("{}", r.table);
    println!();
    let hdr = |r: &crate::metrics::HdrReport| {
        r.table_i
            .all
            .map_or("-".into(), |v| format!("{:.1}%", 100.0 * v))
    };
    println!(
        "HDR at tau 0.25 on held-out scenes: untrained {} -> trained {} (lower is better; the ground truth itself scores {})",
        hdr(&r.untrained),
        hdr(&r.trained),
        hdr(&r.truth)
    );
    println!("outputs in {}/:", args.out.display());
    println!("  scenes/{{train,test}}/images, scenes/*/traversability  synthetic scenes and ground truth");
    println!("  labels/train.labels.json, labels/test.labels.json     simulated labels");
    println!("  run/best.safetensors (+ .json)                        trained checkpoint");
    // Relative to the output folder, as the lines above.
    for h in &r.heatmaps {
        let shown = h.strip_prefix(&args.out).unwrap_or(h);
        println!("  {:<53} heatmap overlay", shown.display());
    }
    println!("finished in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}
