//! Throughput measurements behind the hidden `wrizz bench-train` (figures go to
//! docs/benchmarks.md): the pure training step on ready-made tensors, the end-to-end trainer
//! (data, augmentation, mean teacher), and batch-1 inference latency with and without BatchNorm
//! folding, all beside a bf16 GEMM ceiling measured in the same run (`measure`). On CUDA
//! (`Options::device`) the same figures, each timed to the device's completion (`sync`).

use anyhow::Result;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;
use tch::nn;
use tch::{Device, Kind, Tensor};

use super::config::{DeviceChoice, LossKind, TrainConfig};
use super::data::Size;
use super::fold::{FoldedNet, Infer, Kernels};
use super::loss::{LossConfig, DEFAULT_SNOW_CLAMP};
use super::mean_teacher::{self, Networks, StepInput, StepLoss};
use super::model::{prepare_input, Precision, TravNet};
pub use crate::cli::bench_train::ProfileLoop;

/// Waits until `device` has finished its queued work: CUDA runs kernels asynchronously, so a
/// timer must not stop before them. The CPU runs libtorch ops synchronously.
fn sync(device: Device) {
    if let Device::Cuda(index) = device {
        tch::Cuda::synchronize(index as i64);
    }
}

/// The side of the square GEMM behind the ceiling: 2048 saturates the CPU's 2 cores, while a GPU
/// needs a larger product to reach its peak.
pub fn gemm_side(device: Device) -> i64 {
    if device.is_cuda() {
        8192
    } else {
        2048
    }
}

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Student, teacher (a copy) and the trainer's own optimizer (resumable state, so pure and end
/// to end do the same work), with a random batch of `images` images; seeded, so runs compare.
fn random_step_setup(
    size: Size,
    images: i64,
    device: Device,
) -> Result<(Networks, super::adam::Adam, Tensor)> {
    let _rng = super::torch_rng::seeded(0);
    let mut nets = Networks::new(device);
    nets.copy_student_to_teacher()?;
    let opt = super::adam::Adam::new(&nets.student_vs, 1e-3);
    let (h, w) = (size.height as i64, size.width as i64);
    let x = Tensor::randn([images, 3, h, w], (Kind::Float, device));
    Ok((nets, opt, x))
}

/// Images per second of one mean-teacher step on random tensors of `images` images: the
/// trainer's own `mean_teacher::step` (student and teacher forward, ranking and consistency loss,
/// backward, Adam, EMA), so the end-to-end ratio compares like with like. Steps alternate with
/// the last decoder stage at full resolution (`TravNet::set_full_res_tail`), timed apart, so the
/// phase tail's gain is measured side by side under the same load.
pub fn pure_step(
    size: Size,
    images: i64,
    steps: usize,
    precision: Precision,
    device: Device,
) -> Result<PureStep> {
    let (nets, mut opt, x) = random_step_setup(size, images, device)?;
    let (h, w) = (size.height as i64, size.width as i64);
    let n = images * h * w;
    let input = StepInput {
        teacher: Some(x.shallow_clone()),
        student: x,
        index_a: Tensor::randint(n, [64], (Kind::Int64, device)),
        index_b: Tensor::randint(n, [64], (Kind::Int64, device)),
        t: Tensor::randint(3, [64], (Kind::Int64, device)) - 1,
    };
    let loss = StepLoss {
        pairwise: LossConfig {
            kind: LossKind::Rizz,
            margin: 0.5,
            snow_clamp: DEFAULT_SNOW_CLAMP,
        },
        alpha: 1.0,
        precision,
        teacher_norm: TrainConfig::default().teacher_norm,
        ema_warmup: true,
    };
    let mut times = [Vec::new(), Vec::new()];
    let mut faults = Vec::new();
    // One untimed warm-up step of each tail, then `steps` timed ones each.
    for k in 0..2 * (steps + 1) {
        let full_res = k % 2 == 1;
        nets.student.set_full_res_tail(full_res);
        nets.teacher.set_full_res_tail(full_res);
        let start = Instant::now();
        let faults_before = super::malloc::page_faults();
        mean_teacher::step(&nets, &mut opt, &input, &loss, (10.0, 0.99));
        sync(device);
        if k > 1 {
            times[k % 2].push(start.elapsed().as_secs_f64());
            if !full_res {
                faults.push((super::malloc::page_faults() - faults_before) as f64);
            }
        }
    }
    let [phase, full] = times;
    Ok(PureStep {
        img_s: images as f64 / median(phase),
        full_res_tail_img_s: images as f64 / median(full),
        page_faults: median(faults),
    })
}

/// `pure_step`'s medians over the timed steps.
#[derive(Clone, Copy, Debug)]
pub struct PureStep {
    pub img_s: f64,
    /// The same steps with the last decoder stage at full resolution, as before the phase tail.
    pub full_res_tail_img_s: f64,
    /// Minor page faults of the whole process in one step: near zero once glibc keeps freed
    /// memory (`train::malloc`), about one per 4 KB of activations without.
    pub page_faults: f64,
}

/// Median batch-1 inference latencies in milliseconds, all without grad: the plain eval-mode
/// net, the BatchNorm-folded net on ATen's kernels, and (where they work) on oneDNN's fused
/// ones. They alternate run by run, so load from other processes hits each alike and their
/// ratios stay meaningful on a shared machine.
/// `double_value` copies one element to the host, which waits for the device.
pub fn inference_ms(size: Size, runs: usize, precision: Precision, device: Device) -> InferenceRow {
    let _rng = super::torch_rng::seeded(0);
    let vs = nn::VarStore::new(device);
    let net = TravNet::new(&vs.root());
    let aten = FoldedNet::with_kernels(&net, precision, Kernels::Aten);
    let fused = (Kernels::best(precision, device) == Kernels::Fused)
        .then(|| FoldedNet::with_kernels(&net, precision, Kernels::Fused));
    let x = Tensor::randn(
        [1, 3, size.height as i64, size.width as i64],
        (Kind::Float, device),
    );
    let time = |f: &dyn Fn() -> Tensor| {
        let start = Instant::now();
        let _ = f().double_value(&[0, 0, 0, 0]);
        start.elapsed().as_secs_f64() * 1000.0
    };
    // Each fast path against the fp32 eval-mode net, on this run's input: the map tolerance
    // (0.05) decides which paths count as correct.
    let reference = net.infer(&x);
    let diff = |f: &FoldedNet| (f.infer(&x) - &reference).abs().max().double_value(&[]);
    let folded_diff = diff(&aten);
    let fused_diff = fused.as_ref().map(diff);
    let (mut plain, mut folded, mut fast, mut full_res) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    tch::no_grad(|| {
        for k in 0..runs + 2 {
            let a = time(&|| net.forward_t(&prepare_input(&x, precision), false));
            let b = time(&|| aten.infer(&x));
            let c = fused.as_ref().map(|f| time(&|| f.infer(&x)));
            let d = fused
                .as_ref()
                .map(|f| time(&|| f.infer_without_phase_tail(&x)));
            if k >= 2 {
                plain.push(a);
                folded.push(b);
                fast.extend(c);
                full_res.extend(d);
            }
        }
    });
    InferenceRow {
        precision: precision.name().into(),
        unfolded_ms: median(plain),
        folded_ms: median(folded),
        folded_fused_ms: (!fast.is_empty()).then(|| median(fast)),
        folded_fused_full_res_tail_ms: (!full_res.is_empty()).then(|| median(full_res)),
        folded_max_diff: folded_diff,
        folded_fused_max_diff: fused_diff,
    }
}

/// The largest difference of a batch-1 map from the fp32 eval-mode net's that still counts as
/// the same prediction (the bf16 tolerance the tests hold every path to).
pub const MAP_TOLERANCE: f64 = 0.05;

/// End-to-end trainer images/s (mean teacher, augmentation, prefetch) on synthetic scenes: the
/// median over `epochs` epochs.
pub fn end_to_end(
    size: Size,
    scenes: u64,
    epochs: usize,
    precision: Precision,
    device: Device,
) -> Result<f64> {
    let dir = tempfile::tempdir()?;
    let labels = dir.path().join("labels.json");
    let settings = crate::labels::plan::PlanSettings {
        seed: 1,
        intra_per_image: 4,
        cross_per_image_pair: 2,
        ..Default::default()
    };
    let (images, _) = super::demo::make_labeled_set(
        &dir.path().join("set"),
        &labels,
        scenes,
        (size.width, size.height),
        1,
        settings,
    )?;
    let mut cfg = TrainConfig::new(images, vec![labels], dir.path().join("run"));
    cfg.size = size;
    cfg.epochs = epochs;
    cfg.val_fraction = 0.0;
    cfg.rebalance = false;
    cfg.precision = precision;
    cfg.device = DeviceChoice::of(device);
    let s = super::trainer::train(&cfg, Arc::new(AtomicBool::new(false)), &|m| {
        eprintln!("{m}")
    })?;
    Ok(median(s.images_per_second))
}

/// Runs `what` `runs` times at `size` in `precision` after one warm-up, printing only a line at
/// the start and the end (so a profiler's samples between them are the loop's). The perf loops
/// (`Infer`, `Step`) run on the CPU; `Phases` times on `device`.
pub fn profile_loop(
    what: ProfileLoop,
    size: Size,
    runs: usize,
    precision: Precision,
    device: Device,
) -> Result<()> {
    let _rng = super::torch_rng::seeded(0);
    let (h, w) = (size.height as i64, size.width as i64);
    let started = Instant::now();
    match what {
        ProfileLoop::Infer => {
            let vs = nn::VarStore::new(Device::Cpu);
            let folded = FoldedNet::new(&TravNet::new(&vs.root()), precision);
            let x = Tensor::randn([1, 3, h, w], (Kind::Float, Device::Cpu));
            let _ = folded.infer(&x);
            eprintln!("profile loop: {runs} folded batch-1 inferences");
            for _ in 0..runs {
                let _ = folded.infer(&x).double_value(&[0, 0, 0, 0]);
            }
        }
        ProfileLoop::Step => {
            eprintln!(
                "profile loop: 2 x ({runs} + 1) mean-teacher steps of 16 images, the phase tail and the full-resolution tail alternating"
            );
            pure_step(size, 16, runs, precision, Device::Cpu)?;
        }
        ProfileLoop::Phases => {
            for (phase, ms) in step_phases(size, 16, runs, precision, device)? {
                println!("{phase}: {ms:.1} ms (median of {runs}, 16 images)");
            }
        }
    }
    eprintln!(
        "profile loop done in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Median milliseconds of each phase of a mean-teacher step on `images` random images, timed
/// one after another (the CPU runs libtorch ops synchronously, and CUDA is synced at each mark,
/// so each phase's time is its own):
/// student forward, teacher forward, losses, backward, Adam, EMA. The same calls as
/// `mean_teacher::step`, taken apart; a profile by phase rather than by operator.
pub fn step_phases(
    size: Size,
    images: i64,
    steps: usize,
    precision: Precision,
    device: Device,
) -> Result<Vec<(&'static str, f64)>> {
    let (nets, mut opt, x) = random_step_setup(size, images, device)?;
    let (h, w) = (size.height as i64, size.width as i64);
    let (ia, ib) = (
        Tensor::randint(images * h * w, [64], (Kind::Int64, device)),
        Tensor::randint(images * h * w, [64], (Kind::Int64, device)),
    );
    let t = Tensor::randint(3, [64], (Kind::Int64, device)) - 1;
    let pairwise = LossConfig {
        kind: LossKind::Rizz,
        margin: 0.5,
        snow_clamp: DEFAULT_SNOW_CLAMP,
    };
    let names = [
        "student forward",
        "teacher forward",
        "losses",
        "backward",
        "Adam",
        "EMA",
    ];
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    for k in 0..steps + 1 {
        let mut lap = Vec::new();
        let mut clock = Instant::now();
        let mut mark = |lap: &mut Vec<f64>| {
            sync(device);
            lap.push(clock.elapsed().as_secs_f64() * 1000.0);
            clock = Instant::now();
        };
        let pred = nets
            .student
            .forward_t(&prepare_input(&x, precision), true)
            .to_kind(Kind::Float);
        mark(&mut lap);
        let target = tch::no_grad(|| {
            nets.teacher
                .forward_t(&prepare_input(&x, precision), true)
                .to_kind(Kind::Float)
        });
        mark(&mut lap);
        let flat = pred.view([-1]);
        let rank = pairwise.pairwise(&flat.index_select(0, &ia), &flat.index_select(0, &ib), &t);
        let total = rank + pred.mse_loss(&target, tch::Reduction::Mean) * 10.0;
        let _ = total.double_value(&[]);
        mark(&mut lap);
        let grads = Tensor::run_backward(&[&total], opt.params(), false, false);
        mark(&mut lap);
        opt.step(&grads);
        mark(&mut lap);
        let norm = TrainConfig::default().teacher_norm;
        mean_teacher::ema_update(&nets.teacher_vs, &nets.student_vs, 0.99, norm);
        mark(&mut lap);
        if k > 0 {
            for (i, ms) in lap.into_iter().enumerate() {
                times[i].push(ms);
            }
        }
    }
    Ok(names
        .into_iter()
        .zip(times.into_iter().map(median))
        .collect())
}

/// One path of `cache_vs_stream`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PathFigures {
    /// Seconds from the start until the images were cached (or, streamed, their headers read
    /// and the validation images decoded).
    pub start_up_s: f64,
    /// Training images per second over the timed steps.
    pub img_s: f64,
}

/// The trainer on `images` and `labels` at `size`, first with every image cached, then streamed
/// (a zero budget): start-up time and images/s over `steps` steps after two warm-up steps, the
/// run stopped there (mean teacher, default settings otherwise).
pub fn cache_vs_stream(
    images: &std::path::Path,
    labels: &std::path::Path,
    size: Size,
    steps: usize,
    precision: Precision,
    say: &dyn Fn(String),
) -> Result<(PathFigures, PathFigures)> {
    let dir = tempfile::tempdir()?;
    let run = |budget: u64, name: &str| -> Result<PathFigures> {
        let mut cfg = TrainConfig::new(
            images.to_path_buf(),
            vec![labels.to_path_buf()],
            dir.path().join(name),
        );
        cfg.size = size;
        cfg.epochs = 1;
        cfg.precision = precision;
        cfg.progress = false;
        cfg.cache_budget = Some(budget);
        let stop = Arc::new(AtomicBool::new(false));
        let started = Instant::now();
        let ready = std::sync::Mutex::new(None);
        let stamps = std::sync::Mutex::new(Vec::new());
        super::trainer::train_observed(
            &cfg,
            stop.clone(),
            &|line| {
                if line.starts_with("cached ") || line.starts_with("streaming ") {
                    *ready.lock().unwrap() = Some(started.elapsed().as_secs_f64());
                }
                say(line)
            },
            &|n| {
                stamps.lock().unwrap().push(Instant::now());
                if n == steps + 2 {
                    stop.store(true, std::sync::atomic::Ordering::Relaxed);
                }
            },
        )?;
        let stamps = stamps.into_inner().unwrap();
        anyhow::ensure!(
            stamps.len() == steps + 2,
            "the run ended after {} steps",
            stamps.len()
        );
        let seconds = (stamps[steps + 1] - stamps[1]).as_secs_f64();
        let figures = PathFigures {
            start_up_s: ready.into_inner().unwrap().unwrap_or(f64::NAN),
            img_s: (steps * 2 * cfg.batch) as f64 / seconds,
        };
        say(format!(
            "{name}: start-up {:.1} s, {:.2} img/s over {steps} steps",
            figures.start_up_s, figures.img_s
        ));
        Ok(figures)
    };
    Ok((run(u64::MAX, "cached")?, run(0, "streamed")?))
}

/// The bf16 GEMM's side on a CPU without bf16 instructions: its generic fallback loop took over
/// 12 minutes of CPU for one 2048^3 product, and 256^3 is 512x less work.
const BF16_FALLBACK_GEMM_SIDE: i64 = 256;

/// GFLOP/s of `runs` n x n x n matrix products in `kind` through libtorch (oneDNN, AMX where
/// the CPU has it for bf16), one per sample after a warm-up: the machine's practical ceiling for
/// the convolutions, which are GEMMs underneath.
pub fn gemm_samples(kind: Kind, n: i64, runs: usize, device: Device) -> Vec<f64> {
    let opts = (kind, device);
    let (a, b) = (Tensor::randn([n, n], opts), Tensor::randn([n, n], opts));
    let flop = 2.0 * (n as f64).powi(3);
    let _ = a.matmul(&b);
    sync(device);
    (0..runs)
        .map(|_| {
            let start = Instant::now();
            let c = a.matmul(&b);
            sync(device);
            let seconds = start.elapsed().as_secs_f64();
            drop(c);
            flop / seconds / 1e9
        })
        .collect()
}

/// GEMM samples in both precisions, taken before, between and after the other measurements, so
/// that the ceiling reflects the machine over the whole run (a shared host's load changes).
struct Ceilings {
    device: Device,
    fp32_side: i64,
    bf16_side: i64,
    fp32: Vec<f64>,
    bf16: Vec<f64>,
}

impl Ceilings {
    fn new(side: i64, device: Device) -> Ceilings {
        let bf16_fast = device.is_cuda() || Precision::cpu_multiplies_bf16();
        Ceilings {
            device,
            fp32_side: side,
            bf16_side: if bf16_fast {
                side
            } else {
                side.min(BF16_FALLBACK_GEMM_SIDE)
            },
            fp32: Vec::new(),
            bf16: Vec::new(),
        }
    }

    fn sample(&mut self, runs: usize) {
        let (device, f, b) = (self.device, self.fp32_side, self.bf16_side);
        self.fp32.extend(gemm_samples(Kind::Float, f, runs, device));
        self.bf16
            .extend(gemm_samples(Kind::BFloat16, b, runs, device));
    }

    fn fp32(&self) -> f64 {
        median(self.fp32.clone())
    }

    fn bf16(&self) -> f64 {
        median(self.bf16.clone())
    }

    /// The machine's ceiling: its fastest GEMM, in whichever precision that is (bf16 with AMX,
    /// fp32 on a CPU without bf16 instructions), and which precision it was.
    fn best(&self) -> (f64, Precision) {
        if self.bf16() >= self.fp32() {
            (self.bf16(), Precision::Bf16)
        } else {
            (self.fp32(), Precision::Fp32)
        }
    }
}

/// What `measure` runs.
#[derive(Clone, Debug)]
pub struct Options {
    pub size: Size,
    /// Timed batch-1 inference runs of each network.
    pub runs: usize,
    /// Timed pure training steps (0 skips them and the end-to-end run).
    pub steps: usize,
    /// Synthetic scenes of the end-to-end run (0 skips it).
    pub scenes: u64,
    pub precisions: Vec<Precision>,
    /// Where everything runs, the GEMM ceiling included.
    pub device: Device,
    /// The side of the ceiling's square GEMM (`gemm_side`; tests take a small one, since a CPU
    /// without bf16 instructions multiplies bf16 on a slow fallback).
    pub gemm_side: i64,
}

/// Batch-1 inference medians of one precision.
#[derive(Clone, Debug, serde::Serialize)]
pub struct InferenceRow {
    pub precision: String,
    pub unfolded_ms: f64,
    /// BatchNorm folded, on ATen's conv2d with separate ReLU and add passes.
    pub folded_ms: f64,
    /// BatchNorm folded, on oneDNN's fused convolutions (packed weights, fused epilogues);
    /// none where they do not work here.
    pub folded_fused_ms: Option<f64>,
    /// The same with the last decoder stage upsampled and convolved at full resolution, as
    /// before the phase tail (`fold::PhaseTail`), for the side-by-side figure.
    pub folded_fused_full_res_tail_ms: Option<f64>,
    /// Largest difference of each folded path's map from the fp32 eval-mode net's.
    pub folded_max_diff: f64,
    pub folded_fused_max_diff: Option<f64>,
}

/// Training throughput of one precision.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainingRow {
    pub precision: String,
    pub pure_img_s: f64,
    /// The pure step with the last decoder stage at full resolution, alternating with it.
    pub pure_full_res_tail_img_s: f64,
    /// Minor page faults of one pure step (median).
    pub pure_page_faults_per_step: f64,
    pub end_to_end_img_s: Option<f64>,
}

/// One run of `bench-train`; `--json` prints it. Ratios are to the same run's GEMM ceiling.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub size: String,
    /// "cpu" or "cuda".
    pub device: String,
    pub threads: i64,
    /// Whether glibc kept freed memory for reuse (`train::malloc`; off with WRIZZ_MALLOC=default).
    pub malloc_kept: bool,
    /// Median of every bf16 GEMM sample taken through the run (before, between and after the
    /// rest); a 256^3 product on a CPU without bf16 instructions (`gemm_bf16_side`).
    pub gemm_bf16_gflops: f64,
    pub gemm_bf16_side: i64,
    /// The same for fp32 products, at the full side.
    pub gemm_fp32_gflops: f64,
    pub gemm_fp32_side: i64,
    /// The larger of the two, which every share below is of, and its precision.
    pub ceiling_gflops: f64,
    pub ceiling_precision: String,
    /// Convolution GFLOP of one forward pass of one image at `size`.
    pub net_gflop: f64,
    /// The fastest batch-1 path whose map stays within `MAP_TOLERANCE` of the fp32 net's in this
    /// run, and which it was.
    pub infer_ms: f64,
    pub infer_path: String,
    /// net_gflop / infer_ms as a fraction of ceiling_gflops.
    pub infer_of_ceiling: f64,
    /// End-to-end mean-teacher trainer images/s, the fastest precision (none if not run).
    pub train_img_s: Option<f64>,
    /// train_img_s x 4 forward passes' work per image (student forward and backward, teacher
    /// forward) as a fraction of ceiling_gflops.
    pub train_of_ceiling: Option<f64>,
    pub inference: Vec<InferenceRow>,
    pub training: Vec<TrainingRow>,
}

/// Epochs of the end-to-end run; their median rate is reported, so the first epoch's warm-up
/// (oneDNN creating its primitives, the heap growing) counts no more than the pure step's
/// untimed first steps do. With 2 steps an epoch (32 scenes) one epoch was mostly warm-up.
pub const END_TO_END_EPOCHS: usize = 3;

/// Forward passes' worth of arithmetic per image in a mean-teacher step: the student's forward,
/// its backward (about twice a forward: gradients for inputs and weights) and the teacher's
/// forward.
pub const TRAIN_PASSES_PER_IMAGE: f64 = 4.0;

/// How a precision computes, for the printed lines.
fn layout(p: Precision, device: Device) -> &'static str {
    match p {
        // As `prepare_input` feeds them: CUDA trains fp32 in NCHW, as the reference does.
        Precision::Fp32 if device.is_cuda() => "fp32 NCHW",
        Precision::Fp32 => "fp32 channels-last",
        Precision::Bf16 => "bf16 channels-last",
    }
}

/// Runs the measurements of `opts`, telling `say` each figure as it comes.
pub fn measure(opts: &Options, say: &dyn Fn(String)) -> Result<Report> {
    let (size, device) = (opts.size, opts.device);
    if !device.is_cuda() && !Precision::cpu_multiplies_bf16() {
        say(format!("note: this CPU has no AVX512-BF16 or AMX: bf16 matrix products (bf16 inference and training) run on a slow fallback here, so the bf16 figures say little about the code; the ceiling is the fp32 GEMM, and the bf16 GEMM is timed at {BF16_FALLBACK_GEMM_SIDE}^3 only"));
    }
    let net_gflop = {
        let vs = nn::VarStore::new(Device::Cpu);
        TravNet::new(&vs.root()).forward_gflop(size.height as i64, size.width as i64)
    };
    let mut gemm = Ceilings::new(opts.gemm_side, device);
    gemm.sample(5);
    say(format!(
        "GEMM ceiling on {}: fp32 {:.0} GFLOP/s ({}^3 matmul), bf16 {:.0} GFLOP/s ({}^3); TravNet forward at {size}: {net_gflop:.2} GFLOP",
        DeviceChoice::of(device).name(),
        gemm.fp32(),
        gemm.fp32_side,
        gemm.bf16(),
        gemm.bf16_side,
    ));
    let mut inference = Vec::new();
    let mut training = Vec::new();
    for &p in &opts.precisions {
        let t = inference_ms(size, opts.runs, p, device);
        gemm.sample(3);
        let ceiling = gemm.best().0;
        let share = |ms: f64| 100.0 * net_gflop / (ms / 1000.0) / ceiling;
        let fused = match (t.folded_fused_ms, t.folded_fused_max_diff, t.folded_fused_full_res_tail_ms) {
            (Some(ms), Some(d), Some(full)) => format!(
                ", folded on oneDNN fused kernels {ms:.1} ms ({:.2}x the ATen folded; {:.0}% of the GEMM ceiling; max map diff {d:.4}; {:.2}x the same with the last stage at full resolution, {full:.1} ms)",
                t.folded_ms / ms,
                share(ms),
                full / ms
            ),
            _ => ", oneDNN fused kernels unavailable here".into(),
        };
        say(format!(
            "batch-1 inference {} {size}: unfolded {:.1} ms, BatchNorm folded {:.1} ms ({:.2}x; {:.0}% of the GEMM ceiling; max map diff from fp32 {:.4}){fused}; medians of {}, alternating",
            layout(p, device),
            t.unfolded_ms,
            t.folded_ms,
            t.unfolded_ms / t.folded_ms,
            share(t.folded_ms),
            t.folded_max_diff,
            opts.runs,
        ));
        inference.push(t);
        if opts.steps == 0 {
            continue;
        }
        let PureStep {
            img_s: pure,
            full_res_tail_img_s: pure_full,
            page_faults,
        } = pure_step(size, 16, opts.steps, p, device)?;
        gemm.sample(3);
        let of_ceiling = |img_s: f64, gemm: &Ceilings| {
            img_s * TRAIN_PASSES_PER_IMAGE * net_gflop / gemm.best().0
        };
        say(format!(
            "pure training step {} {size}, 16 images: {pure:.2} img/s (median of {}; {:.0}% of the GEMM ceiling; {page_faults:.0} page faults a step; {:.2}x the same with the last stage at full resolution, {pure_full:.2} img/s, alternating)",
            layout(p, device),
            opts.steps,
            100.0 * of_ceiling(pure, &gemm),
            pure / pure_full
        ));
        let mut e2e = None;
        if opts.scenes > 0 {
            let rate = end_to_end(size, opts.scenes, END_TO_END_EPOCHS, p, device)?;
            gemm.sample(3);
            say(format!(
                "end-to-end trainer {}, mean teacher, {size}: {rate:.2} img/s (median of {END_TO_END_EPOCHS} epochs; {:.0}% of pure, {:.0}% of the GEMM ceiling)",
                layout(p, device),
                100.0 * rate / pure,
                100.0 * of_ceiling(rate, &gemm)
            ));
            e2e = Some(rate);
        }
        training.push(TrainingRow {
            precision: p.name().into(),
            pure_img_s: pure,
            pure_full_res_tail_img_s: pure_full,
            pure_page_faults_per_step: page_faults,
            end_to_end_img_s: e2e,
        });
    }
    let (ceiling, ceiling_precision) = gemm.best();
    let fastest = inference
        .iter()
        .flat_map(|r| {
            let fused = r
                .folded_fused_ms
                .map(|ms| (ms, format!("{} folded, oneDNN fused", r.precision)));
            [
                Some((r.folded_ms, format!("{} folded, ATen", r.precision))),
                fused,
            ]
        })
        .flatten()
        .min_by(|a, b| a.0.total_cmp(&b.0));
    let (infer_ms, infer_path) = fastest.unwrap_or((f64::NAN, String::new()));
    let train_img_s = training
        .iter()
        .filter_map(|r| r.end_to_end_img_s)
        .max_by(f64::total_cmp);
    say(format!(
        "GEMM ceiling over the whole run: {ceiling:.0} GFLOP/s, {} (medians of all samples: fp32 {:.0}, bf16 {:.0})",
        ceiling_precision.name(),
        gemm.fp32(),
        gemm.bf16()
    ));
    Ok(Report {
        size: size.to_string(),
        device: DeviceChoice::of(device).name().into(),
        threads: tch::get_num_threads() as i64,
        malloc_kept: super::malloc::is_kept(),
        gemm_bf16_gflops: gemm.bf16(),
        gemm_bf16_side: gemm.bf16_side,
        gemm_fp32_gflops: gemm.fp32(),
        gemm_fp32_side: gemm.fp32_side,
        ceiling_gflops: ceiling,
        ceiling_precision: ceiling_precision.name().into(),
        net_gflop,
        infer_ms,
        infer_path,
        infer_of_ceiling: net_gflop / (infer_ms / 1000.0) / ceiling,
        train_img_s,
        train_of_ceiling: train_img_s.map(|r| r * TRAIN_PASSES_PER_IMAGE * net_gflop / ceiling),
        inference,
        training,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tiny_run_reports_every_key() {
        let opts = Options {
            size: Size {
                height: 32,
                width: 48,
            },
            runs: 1,
            steps: 1,
            scenes: 2,
            precisions: vec![Precision::Fp32],
            device: Device::Cpu,
            gemm_side: 128,
        };
        let report = measure(&opts, &|_| {}).unwrap();
        let json = serde_json::to_value(&report).unwrap();
        for key in [
            "gemm_bf16_gflops",
            "gemm_fp32_gflops",
            "ceiling_gflops",
            "net_gflop",
            "infer_ms",
            "train_img_s",
        ] {
            let v = json[key].as_f64();
            assert!(v.is_some_and(|v| v > 0.0), "{key}: {:?}", json[key]);
        }
        // The shares are of the faster of the two GEMMs, named.
        let (fp32, bf16) = (report.gemm_fp32_gflops, report.gemm_bf16_gflops);
        assert_eq!(report.ceiling_gflops, fp32.max(bf16));
        let faster = if bf16 >= fp32 { "bf16" } else { "fp32" };
        assert_eq!(report.ceiling_precision, faster);
        let share = report.net_gflop / (report.infer_ms / 1000.0) / report.ceiling_gflops;
        assert!((report.infer_of_ceiling - share).abs() < 1e-9);
        let vs = nn::VarStore::new(Device::Cpu);
        let want = TravNet::new(&vs.root()).forward_gflop(32, 48);
        assert_eq!(json["net_gflop"].as_f64(), Some(want));
        assert_eq!(json["size"], "32x48");
        assert_eq!(json["device"], "cpu");
        assert_eq!(json["inference"][0]["precision"], "fp32");
        // Both folded paths ran, beside each other, and agree with fp32.
        let row = &json["inference"][0];
        for key in [
            "folded_ms",
            "folded_fused_ms",
            "folded_fused_full_res_tail_ms",
        ] {
            assert!(
                row[key].as_f64().is_some_and(|v| v > 0.0),
                "{key}: {:?}",
                row[key]
            );
        }
        for key in ["folded_max_diff", "folded_fused_max_diff"] {
            assert!(
                row[key].as_f64().is_some_and(|d| d < MAP_TOLERANCE),
                "{key}: {:?}",
                row[key]
            );
        }
        assert!(json["training"][0]["pure_page_faults_per_step"]
            .as_f64()
            .is_some());
        for key in ["pure_img_s", "pure_full_res_tail_img_s"] {
            let v = json["training"][0][key].as_f64();
            assert!(v.is_some_and(|v| v > 0.0), "{key}: {v:?}");
        }
    }

    #[test]
    fn step_phases_times_each_phase_of_a_step() {
        let size = Size {
            height: 32,
            width: 48,
        };
        let phases = step_phases(size, 2, 1, Precision::Fp32, Device::Cpu).unwrap();
        let names: Vec<_> = phases.iter().map(|(name, _)| *name).collect();
        assert_eq!(
            names,
            [
                "student forward",
                "teacher forward",
                "losses",
                "backward",
                "Adam",
                "EMA"
            ]
        );
        // Every phase does work: a phase that times nothing would read 0 ms here.
        for (name, ms) in phases {
            assert!(ms > 0.0, "{name}: {ms} ms");
        }
    }
}
