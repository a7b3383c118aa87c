//! Throughput measurements behind the hidden `wrizz bench-train` (figures go to
//! docs/benchmarks.md): the pure training step on ready-made tensors, the end-to-end trainer
//! (data, augmentation, mean teacher), and batch-1 inference latency with and without BatchNorm
//! folding.

use anyhow::Result;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;
use tch::nn;
use tch::{Device, Kind, Tensor};

use super::config::{LossKind, TrainConfig};
use super::data::Size;
use super::fold::{FoldedNet, Infer};
use super::loss::{LossConfig, DEFAULT_SNOW_CLAMP};
use super::mean_teacher::{self, Networks, StepInput, StepLoss};
use super::model::{prepare_input, Precision, TravNet};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Images per second of one mean-teacher step on random tensors of `images` images: the
/// trainer's own `mean_teacher::step` (student and teacher forward, ranking and consistency loss,
/// backward, Adam, EMA), so the end-to-end ratio compares like with like.
pub fn pure_step(size: Size, images: i64, steps: usize, precision: Precision) -> Result<f64> {
    tch::manual_seed(0);
    let mut nets = Networks::new(Device::Cpu);
    nets.copy_student_to_teacher()?;
    // The trainer's own optimizer (resumable state), so pure and end to end do the same work.
    let mut opt = super::adam::Adam::new(&nets.student_vs, 1e-3);
    let (h, w) = (size.height as i64, size.width as i64);
    let x = Tensor::randn([images, 3, h, w], (Kind::Float, Device::Cpu));
    let n = images * h * w;
    let input = StepInput {
        teacher: Some(x.shallow_clone()),
        student: x,
        index_a: Tensor::randint(n, [64], (Kind::Int64, Device::Cpu)),
        index_b: Tensor::randint(n, [64], (Kind::Int64, Device::Cpu)),
        t: Tensor::randint(3, [64], (Kind::Int64, Device::Cpu)) - 1,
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
    let mut times = Vec::new();
    for k in 0..steps + 1 {
        let start = Instant::now();
        mean_teacher::step(&nets, &mut opt, &input, &loss, (10.0, 0.99));
        if k > 0 {
            times.push(start.elapsed().as_secs_f64());
        }
    }
    Ok(images as f64 / median(times))
}

/// Median batch-1 inference latencies in milliseconds, (plain eval-mode net, BatchNorm-folded
/// net), both without grad. The two alternate run by run, so load from other processes hits
/// both alike and their ratio stays meaningful on a shared machine.
pub fn inference_ms(size: Size, runs: usize, precision: Precision) -> (f64, f64) {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::new(&vs.root());
    let folded = FoldedNet::new(&net, precision);
    let x = Tensor::randn(
        [1, 3, size.height as i64, size.width as i64],
        (Kind::Float, Device::Cpu),
    );
    let time = |f: &dyn Fn() -> Tensor| {
        let start = Instant::now();
        let _ = f().double_value(&[0, 0, 0, 0]);
        start.elapsed().as_secs_f64() * 1000.0
    };
    let (mut plain, mut fast) = (Vec::new(), Vec::new());
    tch::no_grad(|| {
        for k in 0..runs + 2 {
            let a = time(&|| net.forward_t(&prepare_input(&x, precision), false));
            let b = time(&|| folded.infer(&x));
            if k >= 2 {
                plain.push(a);
                fast.push(b);
            }
        }
    });
    (median(plain), median(fast))
}

/// End-to-end trainer images/s (mean teacher, augmentation, prefetch) on synthetic scenes.
pub fn end_to_end(size: Size, scenes: u64, epochs: usize, precision: Precision) -> Result<f64> {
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
    let s = super::trainer::train(&cfg, Arc::new(AtomicBool::new(false)), &|m| {
        eprintln!("{m}")
    })?;
    Ok(median(s.images_per_second))
}
