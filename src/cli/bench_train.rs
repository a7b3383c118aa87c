//! `wrizz bench-train` (hidden): trainer and inference throughput for docs/benchmarks.md.

/// Arguments of `wrizz bench-train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Network input size, HxW.
    #[arg(long, default_value = "240x424")]
    pub size: String,
    /// Timed steps of the pure forward/backward measurement (0 skips it).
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
    use crate::train::model::Precision;
    let size: crate::train::data::Size = args
        .size
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--size: {e}"))?;
    println!("threads: {}", tch::get_num_threads());
    for (p, name) in [
        (Precision::Fp32, "fp32 NCHW"),
        (Precision::Bf16, "bf16 channels-last"),
    ] {
        let ms = bench::inference_ms(size, 10, p);
        println!("batch-1 inference {name} {size}: {ms:.1} ms (median of 10)");
        if args.steps == 0 {
            continue;
        }
        let pure = bench::pure_step(size, 16, args.steps, p)?;
        println!(
            "pure training step {name} {size}, 16 images: {pure:.2} img/s (median of {})",
            args.steps
        );
        if args.scenes > 0 {
            let e2e = bench::end_to_end(size, args.scenes, 1, p)?;
            println!(
                "end-to-end trainer {name}, mean teacher, {size}: {e2e:.2} img/s ({:.0}% of pure)",
                100.0 * e2e / pure
            );
        }
    }
    Ok(())
}
