//! Adam on TravNet's 15.7M parameters: libtorch's (tch `nn::Adam`, what the trainer used before
//! `--resume` kept optimizer state) against wrizz's own (`src/train/adam.rs`, plain tensor ops
//! over the 94 parameter tensors). Two measurements: the update alone on fixed gradients, and a
//! whole student step (forward, backward, update) on 16 images at 64x112.
//! Results: docs/benchmarks.md, "Optimizer".

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Tensor};
use wrizz::train::adam::Adam;
use wrizz::train::model::TravNet;

fn input(images: i64) -> Tensor {
    tch::manual_seed(0);
    Tensor::randn([images, 3, 64, 112], (Kind::Float, Device::Cpu))
}

fn update(c: &mut Criterion) {
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = TravNet::new(&vs.root());
    let mut ours = Adam::new(&vs, 1e-3);
    // Gradients of a realistic size (tiny ones would make the squared moments denormal, which
    // is slow for reasons that have nothing to do with the optimizer): sum(p * g) has gradient g.
    let targets: Vec<Tensor> = ours
        .params()
        .iter()
        .map(|p| p.randn_like() * 1e-3)
        .collect();
    let loss = ours
        .params()
        .iter()
        .zip(&targets)
        .map(|(p, g)| (p * g).sum(Kind::Float))
        .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b);
    // The same gradients for both: returned for ours, left in .grad for libtorch's.
    let grads = Tensor::run_backward(&[&loss], ours.params(), true, false);
    loss.backward();
    let mut reference = nn::Adam::default().build(&vs, 1e-3).unwrap();
    let mut g = c.benchmark_group("adam update, 15.7M parameters");
    g.sample_size(20);
    g.bench_function("libtorch nn::Adam", |b| b.iter(|| reference.step()));
    g.bench_function("wrizz Adam", |b| b.iter(|| ours.step(&grads)));
    g.finish();
}

fn student_step(c: &mut Criterion) {
    let x = input(16);
    let target = Tensor::rand([16, 1, 64, 112], (Kind::Float, Device::Cpu));
    let mut g = c.benchmark_group("student step, 16 images 64x112");
    g.sample_size(10).sampling_mode(SamplingMode::Flat);
    let loss = |net: &TravNet| {
        net.forward_t(&x, true)
            .mse_loss(&target, tch::Reduction::Mean)
    };
    {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let mut opt = nn::Adam::default().build(&vs, 1e-3).unwrap();
        g.bench_function("libtorch nn::Adam", |b| {
            b.iter(|| opt.backward_step(&loss(&net)))
        });
    }
    {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let mut opt = Adam::new(&vs, 1e-3);
        g.bench_function("wrizz Adam", |b| b.iter(|| opt.backward_step(&loss(&net))));
    }
    g.finish();
}

criterion_group!(benches, update, student_step);
criterion_main!(benches);
