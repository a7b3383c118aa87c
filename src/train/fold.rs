//! Inference network with BatchNorm folded into the convolutions.
//!
//! In eval mode a BatchNorm is a per-channel affine map, so conv + BN is one convolution with
//! weight `w * s` and bias `beta + (b - mean) * s`, where `s = gamma / sqrt(var + eps)` (b = 0 for
//! a bias-free conv). `FoldedNet` holds only those folded tensors, detached from any VarStore,
//! in fp32 or bf16 (then weights and activations are channels-last), and always runs without
//! gradients. Its output equals `TravNet::forward_t(x, false)` up to rounding.
//!
//! Two kernel sets run it (`Kernels`): ATen's `conv2d` followed by separate ReLU / add passes,
//! or oneDNN's fused convolution (`onednn`), with each weight packed once and the ReLU,
//! residual add or sigmoid inside the convolution. The fused set is the default wherever its
//! self-check passes.

use std::cell::OnceCell;
use std::sync::OnceLock;

use tch::{Device, Kind, Tensor};

use super::model::{
    channels_last, phase_conv_bias, phase_conv_weight, phase_head_bias, phase_head_weight,
    prepare_input, BatchNorm, Conv, Precision, TravNet, BN_EPS,
};
use super::onednn::{self, Epilogue, PackedConv};

/// Which kernels run a `FoldedNet`'s convolutions and what follows them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// ATen's `conv2d`, then ReLU, residual add and sigmoid as passes of their own.
    Aten,
    /// oneDNN's fused convolution: weights packed once, epilogues fused. CPU only.
    Fused,
}

impl Kernels {
    /// The fastest set that works for `precision` on `device`: `Fused` on a CPU where
    /// `onednn::works_for` passes (checked once per precision and process), else `Aten`.
    pub fn best(precision: Precision, device: Device) -> Kernels {
        if device != Device::Cpu {
            return Kernels::Aten;
        }
        static FP32: OnceLock<bool> = OnceLock::new();
        static BF16: OnceLock<bool> = OnceLock::new();
        let works = match precision {
            Precision::Fp32 => FP32.get_or_init(|| onednn::works_for(Kind::Float)),
            Precision::Bf16 => BF16.get_or_init(|| onednn::works_for(Kind::BFloat16)),
        };
        if *works {
            Kernels::Fused
        } else {
            Kernels::Aten
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernels::Aten => "ATen conv2d",
            Kernels::Fused => "oneDNN fused",
        }
    }
}

/// Something that maps an N x 3 x H x W fp32 batch (ImageNet-normalised) to N x 1 x H x W fp32
/// traversability in eval mode without gradients: the plain `TravNet` or a `FoldedNet`.
pub trait Infer {
    fn infer(&self, xs: &Tensor) -> Tensor;
}

impl Infer for TravNet {
    fn infer(&self, xs: &Tensor) -> Tensor {
        tch::no_grad(|| self.forward_t(xs, false).to_kind(Kind::Float))
    }
}

/// A convolution with its BatchNorm (if any) folded in.
#[derive(Debug)]
struct FoldedConv {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: i64,
    padding: i64,
    /// The weight in oneDNN's layout, packed at the first fused call for that call's input size.
    packed: OnceCell<PackedConv>,
}

/// A convolution's weight and bias with its BatchNorm (if any) folded in, in f64 so that the
/// only rounding is the final cast.
fn folded_f64(conv: &Conv, bn: Option<&BatchNorm>) -> (Tensor, Option<Tensor>) {
    let w = conv.inner.ws.detach().to_kind(Kind::Double);
    let b = conv
        .inner
        .bs
        .as_ref()
        .map(|b| b.detach().to_kind(Kind::Double));
    match bn {
        None => (w, b),
        Some(bn) => {
            let bn = &bn.inner;
            let d = |t: &Tensor| t.detach().to_kind(Kind::Double);
            let gamma = bn
                .ws
                .as_ref()
                .map_or_else(|| d(&bn.running_var).ones_like(), d);
            let beta = bn
                .bs
                .as_ref()
                .map_or_else(|| d(&bn.running_mean).zeros_like(), d);
            let scale = gamma / (d(&bn.running_var) + BN_EPS).sqrt();
            let shift = match b {
                Some(b) => b - d(&bn.running_mean),
                None => -d(&bn.running_mean),
            };
            let bias = beta + shift * &scale;
            (w * scale.view([-1, 1, 1, 1]), Some(bias))
        }
    }
}

impl FoldedConv {
    fn new(conv: &Conv, bn: Option<&BatchNorm>, precision: Precision) -> FoldedConv {
        let (weight, bias) = folded_f64(conv, bn);
        FoldedConv::from_f64(weight, bias, conv.stride, conv.padding, precision)
    }

    /// A convolution of these f64 weights, cast once to `precision`.
    fn from_f64(
        weight: Tensor,
        bias: Option<Tensor>,
        stride: i64,
        padding: i64,
        precision: Precision,
    ) -> FoldedConv {
        let (weight, bias) = match precision {
            Precision::Fp32 => (
                weight.to_kind(Kind::Float),
                bias.map(|b| b.to_kind(Kind::Float)),
            ),
            // Channels-last weights, like the input, so oneDNN needs no reorder per call.
            Precision::Bf16 => (
                prepare_input(&weight.to_kind(Kind::Float), Precision::Bf16),
                bias.map(|b| b.to_kind(Kind::BFloat16)),
            ),
        };
        FoldedConv {
            weight,
            bias,
            stride,
            padding,
            packed: OnceCell::new(),
        }
    }

    fn forward(&self, xs: &Tensor) -> Tensor {
        xs.conv2d(
            &self.weight,
            self.bias.as_ref(),
            [self.stride, self.stride],
            [self.padding, self.padding],
            [1, 1],
            1,
        )
    }

    /// `epilogue(conv(xs))`, or `relu(conv(xs) + other)` for `Epilogue::AddRelu`.
    fn run(&self, xs: &Tensor, epilogue: Epilogue, other: Option<&Tensor>, k: Kernels) -> Tensor {
        match k {
            Kernels::Fused => {
                // `Kernels::best` ran the same call on a tiny input, so a failure here is a bug,
                // and panics as tch's own operators do.
                let packed = self.packed.get_or_init(|| {
                    PackedConv::new(
                        &self.weight,
                        self.bias.as_ref(),
                        self.stride,
                        self.padding,
                        &xs.size(),
                    )
                    .expect("packing a folded convolution for oneDNN")
                });
                packed
                    .forward(xs, epilogue, other)
                    .expect("oneDNN fused convolution")
            }
            Kernels::Aten => {
                let mut y = self.forward(xs);
                match (epilogue, other) {
                    (Epilogue::None, _) => y,
                    (Epilogue::Relu, _) => y.relu_(),
                    (Epilogue::Sigmoid, _) => y.sigmoid(),
                    (Epilogue::AddRelu, Some(other)) => {
                        y += other;
                        y.relu_()
                    }
                    (Epilogue::AddRelu, None) => {
                        unreachable!("a residual epilogue without its input")
                    }
                }
            }
        }
    }
}

#[derive(Debug)]
struct FoldedBlock {
    conv1: FoldedConv,
    conv2: FoldedConv,
    downsample: Option<FoldedConv>,
}

impl FoldedBlock {
    fn forward(&self, xs: &Tensor, k: Kernels) -> Tensor {
        let y = self.conv1.run(xs, Epilogue::Relu, None, k);
        let identity = match &self.downsample {
            Some(d) => d.run(xs, Epilogue::None, None, k),
            None => xs.shallow_clone(),
        };
        self.conv2.run(&y, Epilogue::AddRelu, Some(&identity), k)
    }
}

/// TravNet for inference: BatchNorm folded, no gradients, fp32 or bf16 channels-last.
#[derive(Debug)]
pub struct FoldedNet {
    precision: Precision,
    kernels: Kernels,
    conv1: FoldedConv,
    layers: Vec<[FoldedBlock; 2]>,
    bottleneck: [FoldedConv; 2],
    /// Per decoder stage: the conv before and the conv after upsampling.
    stages: Vec<(FoldedConv, FoldedConv)>,
    head: FoldedConv,
    /// The last stage's conv after upsampling and the head, at the lower resolution.
    tail: PhaseTail,
}

/// The last decoder stage's nearest 2x upsampling, 3x3 conv and ReLU, then the 1x1 head, all
/// at the resolution before upsampling. Upsampling repeats each row and column, so each output
/// phase (a, b) (the pixel (2i+a, 2j+b)) of the 3x3 conv is a 3x3 conv of the small input whose
/// repeated taps are summed; the four phases are one conv with 4x the output channels
/// (`model::phase_conv_weight`, which the unfolded net uses in training too). ReLU, the 1x1 head and the sigmoid act per pixel, so they run before the
/// pixel shuffle, which then only interleaves the head's 4 maps. At 240x424 this replaces the
/// slowest convolution of the net, 32 channels at full resolution, with a 128-channel one at a
/// quarter of the pixels (docs/benchmarks.md).
#[derive(Debug)]
struct PhaseTail {
    conv: FoldedConv,
    head: FoldedConv,
}

impl PhaseTail {
    fn new(
        after: (Tensor, Option<Tensor>),
        head: (Tensor, Option<Tensor>),
        p: Precision,
    ) -> PhaseTail {
        let (w, b) = after;
        let conv = FoldedConv::from_f64(
            phase_conv_weight(&w),
            b.as_ref().map(phase_conv_bias),
            1,
            1,
            p,
        );
        let (hw, hb) = head;
        let head = FoldedConv::from_f64(
            phase_head_weight(&hw),
            hb.as_ref().map(phase_head_bias),
            1,
            0,
            p,
        );
        PhaseTail { conv, head }
    }

    /// `xs` is the input of the last upsampling; the result is the head's output at twice its
    /// height and width.
    fn run(&self, xs: &Tensor, k: Kernels) -> Tensor {
        let y = self.conv.run(xs, Epilogue::Relu, None, k);
        pixel_shuffle_2(&self.head.run(&y, Epilogue::Sigmoid, None, k))
    }
}

/// `pixel_shuffle(2)`, for a channels-last map as one permuted copy of element pairs. Output
/// pixels (2i+a, 2j) and (2i+a, 2j+1) are adjacent both in the input's channels and in the
/// output's row, so each pair moves as one 32-bit (bf16) or 64-bit (fp32) element, and the
/// copy's inner loop runs along a row. ATen's channels-last kernel moves one element at a
/// time: 0.27 ms against 0.11 ms for the head's 4 channels at 120x212 in bf16
/// (docs/benchmarks.md). Anything else goes to `pixel_shuffle`.
fn pixel_shuffle_2(h: &Tensor) -> Tensor {
    let pair = match h.kind() {
        Kind::BFloat16 => Kind::Int,
        Kind::Float => Kind::Int64,
        _ => return h.pixel_shuffle(2),
    };
    let s = h.size();
    let nhwc = h.permute([0, 2, 3, 1]);
    if s.len() != 4 || s[1] % 4 != 0 || !nhwc.is_contiguous() {
        return h.pixel_shuffle(2);
    }
    let (n, c, hh, wh) = (s[0], s[1] / 4, s[2], s[3]);
    // Channel 4k + 2a + b holds output pixel (2i+a, 2j+b) of map k: as pairs, [n, hh, wh, k, a].
    nhwc.view_dtype(pair)
        .view([n, hh, wh, c, 2])
        .permute([0, 3, 1, 4, 2])
        .contiguous()
        .view_dtype(h.kind())
        .view([n, c, 2 * hh, 2 * wh])
}

impl FoldedNet {
    /// Folds a (trained) network's current weights and BatchNorm running statistics, to run
    /// on the fastest kernels that work here (`Kernels::best`). Later changes to `net` do not
    /// reach the folded copy.
    pub fn new(net: &TravNet, precision: Precision) -> FoldedNet {
        let device = net.conv1.inner.ws.device();
        FoldedNet::with_kernels(net, precision, Kernels::best(precision, device))
    }

    /// `new` with the kernels chosen by the caller (benchmarks and tests compare the two).
    pub fn with_kernels(net: &TravNet, precision: Precision, kernels: Kernels) -> FoldedNet {
        tch::no_grad(|| {
            let fold = |c: &Conv, bn: Option<&BatchNorm>| FoldedConv::new(c, bn, precision);
            let last = net.stages.last().expect("the decoder has stages");
            FoldedNet {
                precision,
                kernels,
                conv1: fold(&net.conv1, Some(&net.bn1)),
                layers: net
                    .layers
                    .iter()
                    .map(|blocks| {
                        blocks.each_ref().map(|b| FoldedBlock {
                            conv1: fold(&b.conv1, Some(&b.bn1)),
                            conv2: fold(&b.conv2, Some(&b.bn2)),
                            downsample: b.downsample.as_ref().map(|(c, bn)| fold(c, Some(bn))),
                        })
                    })
                    .collect(),
                bottleneck: net.bottleneck.each_ref().map(|c| fold(c, None)),
                stages: net
                    .stages
                    .iter()
                    .map(|s| {
                        (
                            fold(&s.before.conv, Some(&s.before.bn)),
                            fold(&s.after.conv, Some(&s.after.bn)),
                        )
                    })
                    .collect(),
                head: fold(&net.head, None),
                tail: PhaseTail::new(
                    folded_f64(&last.after.conv, Some(&last.after.bn)),
                    folded_f64(&net.head, None),
                    precision,
                ),
            }
        })
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// The same wiring as `TravNet::forward_t` (skips, upsampling, concatenation); unit tests
    /// hold the two outputs together. With `phase_tail`, the last stage runs as `PhaseTail`
    /// wherever its upsampling is exactly 2x (even input sizes); without, always at full
    /// resolution.
    fn forward_with(&self, xs: &Tensor, phase_tail: bool) -> Tensor {
        let k = self.kernels;
        let size = xs.size();
        let out_size = [size[2], size[3]];
        let c1 = self.conv1.run(xs, Epilogue::Relu, None, k);
        let mut x = c1.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        let mut skips = Vec::with_capacity(5);
        for blocks in &self.layers {
            for block in blocks {
                x = block.forward(&x, k);
            }
            skips.push(x.shallow_clone());
        }
        skips.reverse();
        skips.push(c1);
        let mut y = self.bottleneck[0].run(&x, Epilogue::Relu, None, k);
        y = self.bottleneck[1].run(&y, Epilogue::Relu, None, k);
        y = Tensor::cat(&[&y, &skips[0]], 1);
        for (i, (before, after)) in self.stages.iter().enumerate() {
            let next = skips.get(i + 1);
            let target = next.map_or(out_size, |n| {
                let s = n.size();
                [s[2], s[3]]
            });
            y = before.run(&y, Epilogue::Relu, None, k);
            let s = y.size();
            if phase_tail && next.is_none() && target == [2 * s[2], 2 * s[3]] {
                return self.tail.run(&y, k);
            }
            y = y.upsample_nearest2d(target, None, None);
            y = after.run(&y, Epilogue::Relu, None, k);
            if let Some(next) = next {
                y = Tensor::cat(&[&y, next], 1);
            }
        }
        self.head.run(&y, Epilogue::Sigmoid, None, k)
    }
}

impl Infer for FoldedNet {
    fn infer(&self, xs: &Tensor) -> Tensor {
        self.infer_with(xs, true)
    }
}

impl FoldedNet {
    /// `infer` with the last decoder stage always at full resolution (no `PhaseTail`): the
    /// benchmark's side-by-side figure.
    pub fn infer_without_phase_tail(&self, xs: &Tensor) -> Tensor {
        self.infer_with(xs, false)
    }

    /// `infer`, choosing whether the phase tail may run (tests compare the two).
    fn infer_with(&self, xs: &Tensor, phase_tail: bool) -> Tensor {
        tch::no_grad(|| {
            let mut xs = prepare_input(xs, self.precision);
            if self.kernels == Kernels::Fused && self.precision == Precision::Fp32 {
                // oneDNN's fast path is channels-last in fp32 too.
                xs = channels_last(&xs);
            }
            self.forward_with(&xs, phase_tail).to_kind(Kind::Float)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::model::{batch_norm, conv_fwd, conv_with};
    use tch::nn::ModuleT;
    use tch::{nn, Device};

    /// Gives every BatchNorm non-trivial statistics and affine parameters, so a fold that
    /// dropped or misplaced any of them would change the output.
    fn randomise_batch_norms(vs: &nn::VarStore) {
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                let bn = name.contains("bn") || name.contains("downsample.1.");
                if name.ends_with("running_mean") {
                    let _ = t.uniform_(-0.3, 0.3);
                } else if name.ends_with("running_var") {
                    let _ = t.uniform_(0.5, 2.0);
                } else if bn && name.ends_with(".bias") {
                    let _ = t.uniform_(-0.2, 0.2);
                } else if bn && name.ends_with(".weight") {
                    let _ = t.uniform_(0.5, 1.5);
                }
            }
        });
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn pairs_shuffle_like_pixel_shuffle() {
        let opts = (Kind::Float, Device::Cpu);
        for kind in [Kind::Float, Kind::BFloat16] {
            for (n, c4, h, w) in [(1, 4, 5, 7), (2, 12, 3, 4)] {
                let x = Tensor::randn([n, c4, h, w], opts).to_kind(kind);
                let want = x.pixel_shuffle(2);
                for input in [channels_last(&x), x.shallow_clone()] {
                    let got = pixel_shuffle_2(&input);
                    assert_eq!(got.size(), want.size());
                    assert_eq!(got.kind(), kind);
                    assert!(got.equal(&want), "{kind:?} {:?}", input.stride());
                }
            }
        }
    }

    #[test]
    fn the_fused_cpu_kernels_are_never_picked_for_cuda() {
        // No CUDA call is made: `best` decides by the device alone before any self-check.
        for p in [Precision::Fp32, Precision::Bf16] {
            assert_eq!(Kernels::best(p, Device::Cuda(0)), Kernels::Aten);
        }
    }

    /// The kernel sets to test: ATen's, and the fused one, which must be what `FoldedNet::new`
    /// picks wherever the CPU has the instructions oneDNN needs for it (or its tests would
    /// quietly cover the ATen path twice). bf16 needs AVX512-BF16 or AMX; on a CPU without them
    /// (an AVX2-only AMD EPYC, say) the fallback is tested alone, and the test says so.
    fn both_kernels(precision: Precision) -> Vec<Kernels> {
        let fused_expected = precision == Precision::Fp32 || Precision::cpu_multiplies_bf16();
        let picked = Kernels::best(precision, Device::Cpu);
        if !fused_expected && picked == Kernels::Aten {
            eprintln!(
                "note: this CPU has no AVX512-BF16 or AMX, so only ATen's {} kernels are tested here",
                precision.name()
            );
            return vec![Kernels::Aten];
        }
        assert_eq!(
            picked,
            Kernels::Fused,
            "oneDNN's fused convolution should work for {} on this CPU",
            precision.name()
        );
        vec![Kernels::Aten, Kernels::Fused]
    }

    #[test]
    fn folded_fp32_matches_the_unfolded_eval_net() {
        let _rng = crate::train::torch_rng::seeded(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let x = Tensor::randn([1, 3, 64, 96], (Kind::Float, Device::Cpu));
        for kernels in both_kernels(Precision::Fp32) {
            // Folded before the statistics change: must come out different, or the test is blind.
            let stale = FoldedNet::with_kernels(&net, Precision::Fp32, kernels);
            randomise_batch_norms(&vs);
            let folded = FoldedNet::with_kernels(&net, Precision::Fp32, kernels);
            let want = net.infer(&x);
            let got = folded.infer(&x);
            assert_eq!(got.size(), vec![1, 1, 64, 96]);
            assert_eq!(got.kind(), Kind::Float);
            let spread = want.std(true).double_value(&[]);
            assert!(
                spread > 1e-3,
                "output is saturated (std {spread}), the test would be blind"
            );
            let diff = max_diff(&want, &got);
            assert!(
                diff < 1e-4,
                "folded fp32 on {} differs by {diff}",
                kernels.name()
            );
            let stale_diff = max_diff(&want, &stale.infer(&x));
            assert!(
                stale_diff > 1e-2,
                "BatchNorm statistics barely matter here ({stale_diff}), the test would be blind"
            );
        }
    }

    #[test]
    fn the_phase_tail_equals_upsampling_at_full_resolution() {
        let _rng = crate::train::torch_rng::seeded(13);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        randomise_batch_norms(&vs);
        // Even sizes take the tail; odd ones upsample as before and must match too.
        for (h, w) in [(64, 96), (63, 95)] {
            let x = Tensor::randn([2, 3, h, w], (Kind::Float, Device::Cpu));
            let want = net.infer(&x);
            for kernels in both_kernels(Precision::Fp32) {
                let folded = FoldedNet::with_kernels(&net, Precision::Fp32, kernels);
                let tail = folded.infer_with(&x, true);
                let full = folded.infer_with(&x, false);
                assert_eq!(tail.size(), vec![2, 1, h, w]);
                let (d_tail, d_full) = (max_diff(&want, &tail), max_diff(&want, &full));
                assert!(
                    d_tail < 1e-4 && d_full < 1e-4,
                    "{h}x{w} on {}: tail {d_tail}, full resolution {d_full}",
                    kernels.name()
                );
            }
        }
    }

    #[test]
    fn folded_bf16_tracks_the_unfolded_fp32_net() {
        let _rng = crate::train::torch_rng::seeded(12);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        randomise_batch_norms(&vs);
        let x = Tensor::randn([2, 3, 64, 96], (Kind::Float, Device::Cpu));
        let want = net.infer(&x);
        for kernels in both_kernels(Precision::Bf16) {
            let folded = FoldedNet::with_kernels(&net, Precision::Bf16, kernels);
            let got = folded.infer(&x);
            assert_eq!(got.kind(), Kind::Float);
            assert_eq!(got.size(), vec![2, 1, 64, 96]);
            let diff = max_diff(&want, &got);
            assert!(
                diff < 0.05,
                "folded bf16 on {} strays from fp32 by {diff}",
                kernels.name()
            );
        }
    }

    #[test]
    fn fused_weights_packed_for_one_size_serve_another() {
        // Packing happens at the first call, for its input size; a later call at another size
        // (and batch) must still be right.
        let _rng = crate::train::torch_rng::seeded(14);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        randomise_batch_norms(&vs);
        let folded = FoldedNet::with_kernels(&net, Precision::Fp32, Kernels::Fused);
        let first = Tensor::randn([1, 3, 64, 96], (Kind::Float, Device::Cpu));
        let _ = folded.infer(&first);
        let x = Tensor::randn([3, 3, 48, 80], (Kind::Float, Device::Cpu));
        let diff = max_diff(&net.infer(&x), &folded.infer(&x));
        assert!(diff < 1e-4, "fused fp32 at a second size differs by {diff}");
    }

    #[test]
    fn a_biased_conv_and_its_batch_norm_fold_into_one_conv() {
        // TravNet's convs before BatchNorm are bias-free; the fold must still handle a bias.
        let _rng = crate::train::torch_rng::seeded(13);
        let vs = nn::VarStore::new(Device::Cpu);
        let conv = conv_with(&vs.root() / "c", 3, 5, 3, 2, 1, true);
        let bn = batch_norm(&vs.root() / "bn", 5);
        tch::no_grad(|| {
            let _ = conv
                .inner
                .bs
                .as_ref()
                .expect("biased")
                .shallow_clone()
                .uniform_(-1.0, 1.0);
        });
        randomise_batch_norms(&vs);
        let x = Tensor::randn([2, 3, 17, 23], (Kind::Float, Device::Cpu));
        let want = tch::no_grad(|| bn.forward_t(&conv_fwd(&conv, &x), false));
        let folded = FoldedConv::new(&conv, Some(&bn), Precision::Fp32);
        let got = tch::no_grad(|| folded.forward(&x));
        assert_eq!(got.size(), want.size());
        let diff = max_diff(&want, &got);
        // A fold that ignored the conv bias would be off by |b| * scale, up to about 1.
        assert!(diff < 1e-5, "folded conv differs by {diff}");
    }
}
