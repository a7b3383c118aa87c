//! `wrizz bench-train` (hidden): trainer and inference throughput for docs/benchmarks.md.

/// Arguments of `wrizz bench-train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Network input size, HxW.
    #[arg(long, default_value = "240x424")]
    pub size: String,
    /// Timed steps of the pure forward/backward measurement.
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// Synthetic scenes for the end-to-end measurement (0 skips it).
    #[arg(long, default_value_t = 32)]
    pub scenes: u64,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::bench;
    let size: crate::train::data::Size = args
        .size
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--size: {e}"))?;
    println!("threads: {}", tch::get_num_threads());
    let ms = bench::inference_ms(size, 10);
    println!("batch-1 inference fp32 NCHW {size}: {ms:.1} ms (median of 10)");
    let pure = bench::pure_step(size, 16, args.steps)?;
    println!(
        "pure training step fp32 NCHW {size}, 16 images: {pure:.2} img/s (median of {})",
        args.steps
    );
    if args.scenes > 0 {
        let e2e = bench::end_to_end(size, args.scenes, 1)?;
        println!(
            "end-to-end trainer fp32, mean teacher, {size}: {e2e:.2} img/s ({:.0}% of pure)",
            100.0 * e2e / pure
        );
    }
    Ok(())
}
