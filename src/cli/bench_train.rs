//! `wrizz bench-train` (hidden): trainer and inference throughput, and the bf16-vs-fp32 HDR
//! comparison, for docs/benchmarks.md. Every figure comes with its share of a bf16 GEMM ceiling
//! measured in the same run, so figures from a loaded machine stay comparable.

use std::path::PathBuf;

/// What `--profile-loop` repeats, for a profiler (`perf`) to sample with nothing else around it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProfileLoop {
    /// Batch-1 inference through the BatchNorm-folded net.
    Infer,
    /// The pure mean-teacher step on 16 images.
    Step,
    /// Not a loop: the median time of each phase of a step (forwards, backward, Adam, EMA).
    Phases,
}

/// Arguments of `wrizz bench-train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Network input size, HxW [default: 240x424, or 64x112 with --compare-precision].
    #[arg(long, value_name = "HxW")]
    pub size: Option<crate::train::config::Size>,
    /// Timed batch-1 inference runs of each network (unfolded and folded alternate).
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Timed steps of the pure forward/backward measurement (0 skips it).
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// Synthetic scenes for the end-to-end measurement (0 skips it).
    #[arg(long, default_value_t = 32)]
    pub scenes: u64,
    /// Instead of throughput: train the same run (mean teacher unless --no-mean-teacher) in fp32
    /// and in bf16 on synthetic scenes and compare their HDR on held-out scenes. On a loaded
    /// machine set OMP_NUM_THREADS=1.
    #[arg(long)]
    pub compare_precision: bool,
    /// --compare-precision: training scenes.
    #[arg(long, default_value_t = 160)]
    pub train_scenes: u64,
    /// --compare-precision: held-out scenes (24 intra pairs each, plus cross pairs).
    #[arg(long, default_value_t = 64)]
    pub val_scenes: u64,
    /// --compare-precision: epochs of each run.
    #[arg(long, default_value_t = 15)]
    pub epochs: usize,
    /// --compare-precision: image pairs per step.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// --compare-precision: seed of the scenes and labels, and the first training seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// --compare-precision: training seeds per precision (seed, seed + 1, ...). With 2 or more,
    /// a verdict says whether bf16 - fp32 lies inside the fp32 seed-to-seed spread at every tau.
    #[arg(allow_negative_numbers = true, long, default_value_t = 1, value_parser = crate::train::config::ranges::at_least(1u64))]
    pub seeds: u64,
    /// --compare-precision: train up to N runs at once, each in its own `wrizz train` process
    /// with an equal share of the threads (OUT/run-*.log has each one's output).
    #[arg(allow_negative_numbers = true, long, default_value_t = 1, value_parser = crate::train::config::ranges::at_least(1u64))]
    pub jobs: u64,
    /// --compare-precision, with one seed: also train fp32 with seed + 1, for the seed-to-seed
    /// spread.
    #[arg(long, conflicts_with = "seeds")]
    pub noise_floor: bool,
    /// --compare-precision: train the student alone (INIT) instead of with a mean teacher.
    #[arg(long)]
    pub no_mean_teacher: bool,
    /// Measure only this precision (default: fp32, then bf16).
    #[arg(long, value_enum)]
    pub precision: Option<crate::train::config::Precision>,
    /// Where the throughput figures and `--profile-loop phases` run (--compare-precision, the
    /// perf loops and the streaming measurement stay on the CPU). `cuda` needs a wrizz built
    /// against a CUDA libtorch (`make build-cuda`).
    #[arg(long, value_enum, default_value_t = crate::train::config::DeviceChoice::Cpu)]
    pub device: crate::train::config::DeviceChoice,
    /// Print the figures as one JSON object on stdout (gemm_bf16_gflops, gemm_fp32_gflops,
    /// ceiling_gflops, net_gflop, infer_ms, train_img_s, ...); the progress lines go to stderr.
    #[arg(long)]
    pub json: bool,
    /// Instead of the figures: repeat one batch-1 inference (folded) or one training step
    /// `--runs` times and nothing else, for `perf record` (docs/benchmarks.md, profiles).
    #[arg(long, value_enum, value_name = "WHAT")]
    pub profile_loop: Option<ProfileLoop>,
    /// Instead of the figures: train on these images (with --stream-labels) once with the image
    /// cache and once streaming, --steps steps each: start-up time and images/s of both.
    #[arg(long, value_name = "DIR", requires = "stream_labels")]
    pub stream_images: Option<PathBuf>,
    /// With --stream-images: the labels of those images (shards or a merged file) to train on.
    #[arg(long, value_name = "FILE", requires = "stream_images")]
    pub stream_labels: Option<PathBuf>,
    /// --compare-precision: keep scenes, labels and runs here (default: a temporary directory).
    /// Rerunning the same command there scores finished runs and continues unfinished ones.
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// --compare-precision --out DIR: say where each run stands and score the finished ones,
    /// training and writing nothing (safe beside a comparison that is running).
    #[arg(long, requires_all = ["compare_precision", "out"])]
    pub status: bool,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    use crate::train::bench;
    use crate::train::model::Precision;
    let default_size = if args.compare_precision {
        crate::train::data::Size {
            height: 64,
            width: 112,
        }
    } else {
        crate::train::config::TrainConfig::default().size
    };
    let size = args.size.unwrap_or(default_size);
    let json = args.json;
    // With --json stdout carries only the JSON object; the lines go to stderr.
    let say = |line: String| {
        if json {
            eprintln!("{line}")
        } else {
            println!("{line}")
        }
    };
    say(format!(
        "threads: {}; freed memory {} (src/train/malloc.rs; WRIZZ_MALLOC=default for glibc's defaults)",
        tch::get_num_threads(),
        if crate::train::malloc::is_kept() { "kept for reuse" } else { "returned (glibc defaults)" }
    ));
    // `--profile-loop phases` times on CUDA too; the perf loops and the rest are CPU work.
    let on_cpu_only = args.compare_precision
        || matches!(
            args.profile_loop,
            Some(ProfileLoop::Infer | ProfileLoop::Step)
        )
        || args.stream_images.is_some();
    if on_cpu_only && args.device != crate::train::config::DeviceChoice::Cpu {
        crate::bail_usage!("--device cuda measures throughput and `--profile-loop phases` only; --compare-precision, --profile-loop infer|step and --stream-images run on the CPU (use `wrizz train --device cuda` for a CUDA run)");
    }
    let device = args.device.resolve()?;
    if args.compare_precision {
        return compare_precision(&args, size);
    }
    if let Some(what) = args.profile_loop {
        let p = args.precision.unwrap_or(Precision::Bf16);
        return bench::profile_loop(what, size, args.runs, p, device);
    }
    if let (Some(images), Some(labels)) = (&args.stream_images, &args.stream_labels) {
        let p = args.precision.unwrap_or(Precision::Bf16);
        let (cached, streamed) = bench::cache_vs_stream(images, labels, size, args.steps, p, &say)?;
        say(format!(
            "streamed / cached: {:.2} of the images/s; start-up {:.1} s vs {:.1} s",
            streamed.img_s / cached.img_s,
            streamed.start_up_s,
            cached.start_up_s
        ));
        return Ok(());
    }
    let opts = bench::Options {
        size,
        runs: args.runs,
        steps: args.steps,
        scenes: args.scenes,
        precisions: match args.precision {
            Some(p) => vec![p],
            None => vec![Precision::Fp32, Precision::Bf16],
        },
        device,
        gemm_side: bench::gemm_side(device),
    };
    let report = bench::measure(&opts, &say)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    Ok(())
}

#[cfg(feature = "train")]
fn compare_precision(args: &Args, size: crate::train::data::Size) -> anyhow::Result<()> {
    use crate::train::compare;
    let temp = tempfile::tempdir()?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| temp.path().to_path_buf());
    let mut cfg = compare::CompareConfig::new(out);
    cfg.size = size;
    cfg.train_scenes = args.train_scenes;
    cfg.val_scenes = args.val_scenes;
    cfg.epochs = args.epochs;
    cfg.batch = args.batch;
    cfg.seed = args.seed;
    cfg.seeds = args.seeds;
    cfg.jobs = args.jobs as usize;
    cfg.exe = Some(std::env::current_exe()?);
    cfg.noise_floor = args.noise_floor;
    cfg.mean_teacher = !args.no_mean_teacher;
    cfg.progress = true;
    cfg.status_only = args.status;
    println!(
        "comparing fp32 and bf16 training at {size}: {} training scenes, {} held-out scenes, {} epochs, batch {}, seeds {}..={}, {}",
        cfg.train_scenes,
        cfg.val_scenes,
        cfg.epochs,
        cfg.batch,
        cfg.seed,
        cfg.seed + cfg.seeds - 1,
        if cfg.mean_teacher { "mean teacher" } else { "student only (INIT)" }
    );
    let started = std::time::Instant::now();
    let stop = super::train::stop_flag()?;
    let c = compare::run(&cfg, stop, &|m| println!("{m}"))?;
    println!();
    print!("{}", compare::format_comparison(&c));
    if args.status {
        println!(
            "{} of {} runs finished; rerun without --status to continue the rest",
            c.runs.len(),
            cfg.runs().len()
        );
        return Ok(());
    }
    println!(
        "{} training labels; finished in {:.0} s{}",
        c.train_labels,
        started.elapsed().as_secs_f64(),
        match &args.out {
            Some(out) => format!(
                "; {} has the figures as JSON",
                out.join("comparison.json").display()
            ),
            None => String::new(),
        }
    );
    Ok(())
}
