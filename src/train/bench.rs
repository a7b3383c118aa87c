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

use super::data::Size;
use super::fold::{FoldedNet, Infer};
use super::loss::{pairwise_loss, LossKind};
use super::model::{prepare_input, Precision, TravNet};
use super::trainer::ema_update;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Images per second of one mean-teacher step on random tensors of `images` images: student
/// forward + teacher forward (no grad) + ranking and consistency loss + backward + Adam + EMA,
/// the same work as the trainer's step, so the end-to-end ratio compares like with like.
pub fn pure_step(size: Size, images: i64, steps: usize, precision: Precision) -> Result<f64> {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::new(&vs.root());
    let mut teacher_vs = nn::VarStore::new(Device::Cpu);
    let teacher = TravNet::new(&teacher_vs.root());
    teacher_vs.copy(&vs)?;
    // The trainer's own optimizer (resumable state), so pure and end to end do the same work.
    let mut opt = super::adam::Adam::new(&vs, 1e-3);
    let (h, w) = (size.height as i64, size.width as i64);
    let x = Tensor::randn([images, 3, h, w], (Kind::Float, Device::Cpu));
    let n = images * h * w;
    let ia = Tensor::randint(n, [64], (Kind::Int64, Device::Cpu));
    let ib = Tensor::randint(n, [64], (Kind::Int64, Device::Cpu));
    let t = Tensor::randint(3, [64], (Kind::Int64, Device::Cpu)) - 1;
    let mut times = Vec::new();
    for k in 0..steps + 1 {
        let start = Instant::now();
        let input = prepare_input(&x, precision);
        let pred = net.forward_t(&input, true).to_kind(Kind::Float);
        let target = tch::no_grad(|| teacher.forward_t(&input, false).to_kind(Kind::Float));
        let flat = pred.view([-1]);
        let rank = pairwise_loss(
            LossKind::Rizz,
            &flat.index_select(0, &ia),
            &flat.index_select(0, &ib),
            &t,
            0.5,
        );
        let loss = rank + pred.mse_loss(&target, tch::Reduction::Mean) * 10.0;
        opt.backward_step(&loss);
        ema_update(&teacher_vs, &vs, 0.99);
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
    let mut cfg = super::trainer::TrainConfig::new(images, vec![labels], dir.path().join("run"));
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
