//! TravNet: a ResNet-18 encoder-decoder that maps an RGB image to per-pixel relative
//! traversability in [0, 1]. A function of an `nn::Path`.
//!
//! The encoder's variables carry torchvision's ResNet-18 names at the root of the path
//! (`conv1.weight`, `bn1.running_mean`, `layer1.0.conv1.weight`, `layer2.0.downsample.0.weight`,
//! ...), so torchvision weights load without renaming. The rest sits under `bottleneck.*`,
//! `decoder.<stage>.*` and `head.*`.
//!
//! Shapes for an HxW input (stride in brackets): conv1 64 [2] -> layer1 64 [4] -> layer2 128 [8]
//! -> layer3 256 [16] -> layer4 512 [32] -> bottleneck 256 [32]. Each decoder stage takes the
//! concatenation of the previous output and a skip, convolves, upsamples (nearest) to the next
//! skip's size and convolves again; the last stage upsamples to HxW. Bias-free convolutions before
//! BatchNorm (and in the bottleneck), a biased 1x1 head with a sigmoid: 15,730,849 trainable
//! parameters.

use std::sync::atomic::{AtomicBool, Ordering};
use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

/// Name of the final layer, left out when a checkpoint initialises another model's encoder.
pub const HEAD_PREFIX: &str = "head.";

/// Architecture name written into checkpoint sidecars.
pub const ARCHITECTURE: &str = "travnet-resnet18-unet";

/// BatchNorm with torchvision's three buffers (`running_mean`, `running_var`,
/// `num_batches_tracked`), so state dicts match name for name.
#[derive(Debug)]
pub(super) struct BatchNorm {
    pub(super) inner: nn::BatchNorm,
    num_batches_tracked: Tensor,
}

/// BatchNorm's epsilon (torchvision's, and tch's default); folding for inference needs it.
pub(super) const BN_EPS: f64 = 1e-5;

/// Weight of the newest batch in BatchNorm's running statistics (PyTorch's and tch's default).
const BN_MOMENTUM: f64 = 0.1;

pub(super) fn batch_norm(p: nn::Path, channels: i64) -> BatchNorm {
    // PyTorch's BatchNorm starts at gamma = 1, beta = 0; tch would draw gamma from U(0, 1).
    let cfg = nn::BatchNormConfig {
        eps: BN_EPS,
        momentum: BN_MOMENTUM,
        ws_init: nn::Init::Const(1.0),
        bs_init: nn::Init::Const(0.0),
        ..Default::default()
    };
    let inner = nn::batch_norm2d(&p, channels, cfg);
    let num_batches_tracked = p.add(
        "num_batches_tracked",
        Tensor::zeros([], (Kind::Int64, p.device())),
        false,
    );
    BatchNorm {
        inner,
        num_batches_tracked,
    }
}

impl ModuleT for BatchNorm {
    /// Any N x C x ... input: tch's module would insist on 4-D, and the phase tail normalises a
    /// 5-D view (`TravNet::phase_tail`).
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        if train {
            tch::no_grad(|| {
                let mut n = self.num_batches_tracked.shallow_clone();
                n += 1;
            });
        }
        let bn = &self.inner;
        Tensor::batch_norm(
            xs,
            bn.ws.as_ref(),
            bn.bs.as_ref(),
            Some(&bn.running_mean),
            Some(&bn.running_var),
            train,
            BN_MOMENTUM,
            BN_EPS,
            true,
        )
    }
}

/// A convolution that remembers its stride and padding (tch keeps them private).
#[derive(Debug)]
pub(super) struct Conv {
    pub(super) inner: nn::Conv2D,
    pub(super) stride: i64,
    pub(super) padding: i64,
}

pub(super) fn conv_with(
    p: nn::Path,
    c_in: i64,
    c_out: i64,
    k: i64,
    stride: i64,
    padding: i64,
    bias: bool,
) -> Conv {
    let init = pytorch_default_init(c_in * k * k);
    let cfg = nn::ConvConfig {
        stride,
        padding,
        bias,
        ws_init: init,
        bs_init: init,
        ..Default::default()
    };
    Conv {
        inner: nn::conv2d(p, c_in, c_out, k, cfg),
        stride,
        padding,
    }
}

/// PyTorch's default for a convolution's weight and bias: kaiming-uniform with a = sqrt(5), i.e.
/// gain sqrt(2 / (1 + 5)) times sqrt(3 / fan_in), which is U(+-1/sqrt(fan_in)); the bias draws from
/// the same bound. (tch's default would be kaiming-uniform for ReLU, sqrt(6) times wider.)
pub(super) fn pytorch_default_init(fan_in: i64) -> nn::Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    nn::Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

fn conv(p: nn::Path, c_in: i64, c_out: i64, k: i64, stride: i64, padding: i64) -> Conv {
    conv_with(p, c_in, c_out, k, stride, padding, false)
}

/// Applies a convolution in the input's precision: fp32 master weights are cast to the input's
/// kind (bf16 compute) when they differ; autograd carries the gradient back to the fp32 weights.
pub(super) fn conv_fwd(c: &Conv, xs: &Tensor) -> Tensor {
    if xs.kind() == c.inner.ws.kind() {
        return xs.apply(&c.inner);
    }
    conv_with_weights(xs, &c.inner.ws, c.inner.bs.as_ref(), c.stride, c.padding)
}

/// A stride-`stride` convolution with weights cast to the input's kind.
fn conv_with_weights(
    xs: &Tensor,
    ws: &Tensor,
    bs: Option<&Tensor>,
    stride: i64,
    padding: i64,
) -> Tensor {
    let k = xs.kind();
    xs.conv2d(
        &ws.to_kind(k),
        bs.map(|b| b.to_kind(k)).as_ref(),
        [stride, stride],
        [padding, padding],
        [1, 1],
        1,
    )
}

/// A 3x3 convolution's weights `[Co, Ci, 3, 3]` after a nearest 2x upsampling, seen from the
/// small input: `[4 Co, Ci, 3, 3]`, output channel `p * Co + o` being channel `o` at output
/// pixels (2i + a, 2j + b), phase p = 2a + b. Each phase repeats some taps onto the same input
/// pixel, so their weights add up (`fold_taps`). Differentiable: training takes it too.
pub(super) fn phase_conv_weight(w: &Tensor) -> Tensor {
    let phases: Vec<Tensor> = [0, 1]
        .into_iter()
        .flat_map(|a| {
            let rows = fold_taps(w, a, 2);
            [0, 1].map(|b| fold_taps(&rows, b, 3))
        })
        .collect();
    Tensor::cat(&phases, 0)
}

/// The 3 taps of `w` along `dim` (2: rows, 3: columns) as seen from phase `a` of a nearest 2x
/// upsampling: phase 0 reads input offsets -1, 0, 0 and phase 1 offsets 0, 0, +1.
fn fold_taps(w: &Tensor, a: i64, dim: i64) -> Tensor {
    let (t0, t1, t2) = (w.select(dim, 0), w.select(dim, 1), w.select(dim, 2));
    let zero = t0.zeros_like();
    let taps = if a == 0 {
        [t0, t1 + t2, zero]
    } else {
        [zero, t0 + t1, t2]
    };
    Tensor::stack(&taps, dim)
}

/// A 1x1 head `[K, C, 1, 1]` applied per phase to `phase_conv_weight`'s output: `[4 K, 4 C, 1,
/// 1]`, output `k * 4 + p` reading channels `p * C ..`, the order `pixel_shuffle(2)` reads.
pub(super) fn phase_head_weight(hw: &Tensor) -> Tensor {
    let (k, c) = (hw.size()[0], hw.size()[1]);
    let eye = Tensor::eye(4, (hw.kind(), hw.device()));
    (hw.reshape([k, 1, 1, c]) * eye.view([1, 4, 4, 1])).reshape([k * 4, 4 * c, 1, 1])
}

/// Biases to match: the convolution's repeats per phase, the head's per output.
pub(super) fn phase_conv_bias(b: &Tensor) -> Tensor {
    b.repeat([4])
}

pub(super) fn phase_head_bias(b: &Tensor) -> Tensor {
    b.repeat_interleave_self_int(4, 0, None::<i64>)
}

/// torchvision's BasicBlock.
#[derive(Debug)]
pub(super) struct BasicBlock {
    pub(super) conv1: Conv,
    pub(super) bn1: BatchNorm,
    pub(super) conv2: Conv,
    pub(super) bn2: BatchNorm,
    pub(super) downsample: Option<(Conv, BatchNorm)>,
}

fn basic_block(p: nn::Path, c_in: i64, c_out: i64, stride: i64) -> BasicBlock {
    let downsample = (stride != 1 || c_in != c_out).then(|| {
        let d = &p / "downsample";
        (
            conv(&d / "0", c_in, c_out, 1, stride, 0),
            batch_norm(&d / "1", c_out),
        )
    });
    BasicBlock {
        conv1: conv(&p / "conv1", c_in, c_out, 3, stride, 1),
        bn1: batch_norm(&p / "bn1", c_out),
        conv2: conv(&p / "conv2", c_out, c_out, 3, 1, 1),
        bn2: batch_norm(&p / "bn2", c_out),
        downsample,
    }
}

impl ModuleT for BasicBlock {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let y = self.bn1.forward_t(&conv_fwd(&self.conv1, xs), train).relu();
        let y = conv_fwd(&self.conv2, &y);
        let y = self.bn2.forward_t(&y, train);
        let identity = match &self.downsample {
            Some((c, bn)) => bn.forward_t(&conv_fwd(c, xs), train),
            None => xs.shallow_clone(),
        };
        (y + identity).relu()
    }
}

fn layer(p: nn::Path, c_in: i64, c_out: i64, stride: i64) -> [BasicBlock; 2] {
    [
        basic_block(&p / "0", c_in, c_out, stride),
        basic_block(&p / "1", c_out, c_out, 1),
    ]
}

/// 3x3 conv + BN + ReLU.
#[derive(Debug)]
pub(super) struct ConvBnRelu {
    pub(super) conv: Conv,
    pub(super) bn: BatchNorm,
}

fn conv_bn_relu(p: nn::Path, c_in: i64, c_out: i64) -> ConvBnRelu {
    ConvBnRelu {
        conv: conv(&p / "conv", c_in, c_out, 3, 1, 1),
        bn: batch_norm(&p / "bn", c_out),
    }
}

impl ModuleT for ConvBnRelu {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        self.bn.forward_t(&conv_fwd(&self.conv, xs), train).relu()
    }
}

/// One decoder stage: conv, upsample to `size`, conv.
#[derive(Debug)]
pub(super) struct UpStage {
    pub(super) before: ConvBnRelu,
    pub(super) after: ConvBnRelu,
}

impl UpStage {
    fn forward_t(&self, xs: &Tensor, size: [i64; 2], train: bool) -> Tensor {
        let y = self.before.forward_t(xs, train);
        let y = y.upsample_nearest2d(size, None, None);
        self.after.forward_t(&y, train)
    }
}

/// The network. Build it with `TravNet::new(&vs.root())` (traversability: one output and a
/// sigmoid) or `TravNet::with_classes` (segmentation: C logits).
#[derive(Debug)]
pub struct TravNet {
    pub(super) conv1: Conv,
    pub(super) bn1: BatchNorm,
    pub(super) layers: [[BasicBlock; 2]; 4],
    pub(super) bottleneck: [Conv; 2],
    pub(super) stages: [UpStage; 5],
    pub(super) head: Conv,
    /// Output channels of the head: 1 (traversability, sigmoid) or C classes (logits).
    pub(super) outputs: i64,
    /// Runs the last decoder stage upsampled and convolved at full resolution instead of as
    /// `phase_tail`: for benchmarks and tests that compare the two.
    full_res_tail: AtomicBool,
}

/// (input channels, middle channels, output channels) of the five decoder stages.
const STAGES: [(i64, i64, i64); 5] = [
    (256 + 512, 256, 128),
    (128 + 256, 128, 64),
    (64 + 128, 64, 32),
    (32 + 64, 32, 32),
    (32 + 64, 32, 32),
];

impl TravNet {
    /// The traversability network: a 1-channel head and a sigmoid.
    pub fn new(p: &nn::Path) -> TravNet {
        TravNet::with_classes(p, 1)
    }

    /// The same network with a `classes`-channel head returning logits (no sigmoid) when
    /// `classes` > 1: the segmentation baseline; 1 gives `new`.
    pub fn with_classes(p: &nn::Path, classes: i64) -> TravNet {
        let _rng = super::torch_rng::exclusive();
        let b = p / "bottleneck";
        let d = p / "decoder";
        let stages = std::array::from_fn(|i| {
            let (c_in, c_mid, c_out) = STAGES[i];
            let s = &d / i;
            UpStage {
                before: conv_bn_relu(&s / "0", c_in, c_mid),
                after: conv_bn_relu(&s / "1", c_mid, c_out),
            }
        });
        TravNet {
            conv1: conv(p / "conv1", 3, 64, 7, 2, 3),
            bn1: batch_norm(p / "bn1", 64),
            layers: [
                layer(p / "layer1", 64, 64, 1),
                layer(p / "layer2", 64, 128, 2),
                layer(p / "layer3", 128, 256, 2),
                layer(p / "layer4", 256, 512, 2),
            ],
            bottleneck: [
                conv(&b / "0", 512, 256, 3, 1, 1),
                conv(&b / "1", 256, 256, 3, 1, 1),
            ],
            stages,
            head: conv_with(p / "head", 32, classes, 1, 1, 0, true),
            outputs: classes,
            full_res_tail: AtomicBool::new(false),
        }
    }

    /// Output channels: 1 for traversability, C for a segmentation head.
    pub fn outputs(&self) -> i64 {
        self.outputs
    }

    /// With `true`, the last decoder stage runs at full resolution (the reference's wiring) even
    /// where `phase_tail` applies; the two agree up to rounding. For side-by-side benchmarks.
    pub fn set_full_res_tail(&self, on: bool) {
        self.full_res_tail.store(on, Ordering::Relaxed);
    }

    /// `xs`: N x 3 x H x W, ImageNet-normalised. Returns N x 1 x H x W in [0, 1] (or, with a
    /// C-class head, N x C x H x W logits), in the input's kind: a bf16 input computes in bf16
    /// (see `prepare_input`).
    pub fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let size = xs.size();
        let out_size = [size[2], size[3]];
        let c1 = self.bn1.forward_t(&conv_fwd(&self.conv1, xs), train).relu();
        let mut x = c1.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        // Skips, deepest first: layer4, layer3, layer2, layer1, conv1.
        let mut skips = Vec::with_capacity(5);
        for blocks in &self.layers {
            for block in blocks {
                x = block.forward_t(&x, train);
            }
            skips.push(x.shallow_clone());
        }
        skips.reverse();
        skips.push(c1);
        let mut y = conv_fwd(&self.bottleneck[0], &x).relu();
        y = conv_fwd(&self.bottleneck[1], &y).relu();
        y = Tensor::cat(&[&y, &skips[0]], 1);
        let (last, inner) = self.stages.split_last().expect("the decoder has stages");
        for (stage, next) in inner.iter().zip(&skips[1..]) {
            let s = next.size();
            y = stage.forward_t(&y, [s[2], s[3]], train);
            y = Tensor::cat(&[&y, next], 1);
        }
        let y = last.before.forward_t(&y, train);
        let s = y.size();
        let out = if [2 * s[2], 2 * s[3]] == out_size && !self.full_res_tail.load(Ordering::Relaxed)
        {
            self.phase_tail(&last.after, &y, train)
        } else {
            let y = y.upsample_nearest2d(out_size, None, None);
            conv_fwd(&self.head, &last.after.forward_t(&y, train))
        };
        if self.outputs == 1 {
            out.sigmoid()
        } else {
            out
        }
    }

    /// The last stage's upsampling, conv + BatchNorm + ReLU and the head, at a quarter of the
    /// pixels: where the upsampling is exactly 2x, the 3x3 conv of the upsampled map is one
    /// conv with four times the outputs on the small map (`phase_conv_weight`). Everything after
    /// it acts per pixel, so it runs before `pixel_shuffle` interleaves only the head's maps.
    /// BatchNorm's batch statistics pool the four phases, which together are the full-resolution
    /// map, so training (statistics, running averages, gradients) is unchanged up to rounding.
    /// The full-resolution conv on 32 channels is the slowest per FLOP of the network; this
    /// form measured 1.2x faster on the tail's own forward + backward, 1.0-1.1x on a whole
    /// training step (docs/benchmarks.md).
    fn phase_tail(&self, after: &ConvBnRelu, xs: &Tensor, train: bool) -> Tensor {
        let conv = &after.conv.inner;
        let bias = conv.bs.as_ref().map(phase_conv_bias);
        let y = conv_with_weights(xs, &phase_conv_weight(&conv.ws), bias.as_ref(), 1, 1);
        let (n, c4, h, w) = y.size4().expect("a 4-D map");
        let c = c4 / 4;
        let y = if y.stride()[1] == 1 {
            // Channels-last: memory is N, h, w, phase, C, i.e. a channels-last 5-D map
            // N x C x h x w x 4, which BatchNorm's channels-last kernel takes without a copy.
            let y5 = y.permute([0, 2, 3, 1]).reshape([n, h, w, 4, c]);
            let y5 = after
                .bn
                .forward_t(&y5.permute([0, 4, 1, 2, 3]), train)
                .relu();
            y5.permute([0, 2, 3, 4, 1])
                .reshape([n, h, w, c4])
                .permute([0, 3, 1, 2])
        } else {
            // NCHW: the phases are a batch dimension, (4N) x C x h x w.
            let y = after
                .bn
                .forward_t(&y.reshape([n * 4, c, h, w]), train)
                .relu();
            y.reshape([n, c4, h, w])
        };
        let head = &self.head.inner;
        let bias = head.bs.as_ref().map(phase_head_bias);
        conv_with_weights(&y, &phase_head_weight(&head.ws), bias.as_ref(), 1, 0).pixel_shuffle(2)
    }
}

/// Multiply-adds of one convolution per output pixel, and its output size for an `h` x `w` input.
fn conv_cost(c: &Conv, (h, w): (i64, i64)) -> (f64, (i64, i64)) {
    let s = c.inner.ws.size();
    let k = (s[2], s[3]);
    let out = |n: i64, k: i64| (n + 2 * c.padding - k) / c.stride + 1;
    let (ho, wo) = (out(h, k.0), out(w, k.1));
    ((s[0] * s[1] * k.0 * k.1 * ho * wo) as f64, (ho, wo))
}

impl TravNet {
    /// GFLOP of one forward pass of one `height` x `width` image through the convolutions
    /// (2 FLOP per multiply-add), from the layers' own weight shapes, strides and paddings,
    /// following the wiring of `forward_t`. BatchNorm, ReLU, pooling, upsampling and concat are
    /// left out: they are memory traffic, well under 1% of the arithmetic.
    pub fn forward_gflop(&self, height: i64, width: i64) -> f64 {
        let mut macs = 0.0;
        let mut run = |c: &Conv, at: (i64, i64)| {
            let (m, out) = conv_cost(c, at);
            macs += m;
            out
        };
        let c1 = run(&self.conv1, (height, width));
        // max_pool2d 3x3, stride 2, padding 1.
        let mut x = ((c1.0 - 1) / 2 + 1, (c1.1 - 1) / 2 + 1);
        let mut skips = Vec::new();
        for blocks in &self.layers {
            for b in blocks {
                let input = x;
                x = run(&b.conv1, input);
                run(&b.conv2, x);
                if let Some((d, _)) = &b.downsample {
                    run(d, input);
                }
            }
            skips.push(x);
        }
        skips.reverse();
        skips.push(c1);
        run(&self.bottleneck[0], x);
        run(&self.bottleneck[1], x);
        for (i, stage) in self.stages.iter().enumerate() {
            run(&stage.before.conv, x);
            x = skips.get(i + 1).copied().unwrap_or((height, width));
            run(&stage.after.conv, x);
        }
        run(&self.head, x);
        2.0 * macs / 1e9
    }
}

pub use super::config::Precision;

/// Casts a float input batch for `precision`: bf16 and channels-last for Bf16; channels-last
/// fp32 on the CPU, where oneDNN then convolves without reordering every activation (a fp32
/// training step measured 1.27x faster than NCHW, docs/benchmarks.md); NCHW on CUDA, as the
/// reference trains. The layers keep the input's layout, so the whole pass follows it.
pub fn prepare_input(xs: &Tensor, precision: Precision) -> Tensor {
    match precision {
        Precision::Fp32 if xs.device() == tch::Device::Cpu => channels_last(xs),
        Precision::Fp32 => xs.shallow_clone(),
        Precision::Bf16 => channels_last(&xs.to_kind(Kind::BFloat16)),
    }
}

/// The same N x C x H x W tensor stored channels-last (NHWC in memory); tch has no
/// memory-format argument, so through a permuted copy.
pub fn channels_last(xs: &Tensor) -> Tensor {
    xs.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2])
}

/// Number of trainable parameter elements in `vs`.
pub fn trainable_parameters(vs: &nn::VarStore) -> i64 {
    vs.trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum()
}

/// Number of non-trainable elements (BatchNorm buffers) in `vs`.
pub fn buffer_elements(vs: &nn::VarStore) -> i64 {
    let trainable: i64 = trainable_parameters(vs);
    let all: i64 = vs.variables().values().map(|t| t.numel() as i64).sum();
    all - trainable
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn parameter_and_buffer_counts_match_the_design() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        assert_eq!(trainable_parameters(&vs), 15_730_849);
        assert_eq!(buffer_elements(&vs), 11_230);
        let names = vs.variables();
        for n in [
            "conv1.weight",
            "bn1.running_var",
            "bn1.num_batches_tracked",
            "layer1.0.conv1.weight",
            "layer2.0.downsample.0.weight",
            "layer4.1.bn2.bias",
            "head.weight",
            "head.bias",
        ] {
            assert!(names.contains_key(n), "missing {n}");
        }
    }

    #[test]
    fn initialisation_matches_pytorch_defaults() {
        let _rng = crate::train::torch_rng::seeded(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let vars = vs.variables();
        let values = |t: &Tensor| -> Vec<f64> {
            Vec::try_from(t.flatten(0, -1).to_kind(Kind::Double)).unwrap()
        };
        // BatchNorm: gamma = 1 and beta = 0 everywhere (30 of them).
        let mut norms = 0;
        for name in vars.keys().filter(|n| n.ends_with(".running_mean")) {
            let prefix = name.trim_end_matches("running_mean");
            let gamma = values(&vars[&format!("{prefix}weight")]);
            let beta = values(&vars[&format!("{prefix}bias")]);
            assert!(
                gamma.iter().all(|&g| g == 1.0),
                "{prefix}weight is not all 1"
            );
            assert!(beta.iter().all(|&b| b == 0.0), "{prefix}bias is not all 0");
            norms += 1;
        }
        assert_eq!(norms, 30);
        // Convolutions: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = c_in * k * k. A uniform
        // draw has standard deviation bound / sqrt(3) and reaches close to the bound.
        let mut convs = 0;
        for (name, w) in vars.iter().filter(|(_, t)| t.dim() == 4) {
            let s = w.size();
            let bound = 1.0 / ((s[1] * s[2] * s[3]) as f64).sqrt();
            let v = values(w);
            let max = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            // The bound rounds to f32 in the tensor.
            assert!(
                max <= bound as f32 as f64,
                "{name}: |w| reaches {max} > {bound}"
            );
            if v.len() >= 4096 {
                let mean = v.iter().sum::<f64>() / v.len() as f64;
                let sd =
                    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
                let ratio = sd / (bound / 3f64.sqrt());
                assert!(
                    (0.95..1.05).contains(&ratio),
                    "{name}: sd {sd}, bound {bound}"
                );
                assert!(mean.abs() < 0.05 * bound, "{name}: mean {mean}");
                assert!(max > 0.98 * bound, "{name}: max {max} short of {bound}");
            }
            convs += 1;
        }
        // conv1, 16 in the blocks, 3 downsamples, 2 bottleneck, 10 decoder, head.
        assert_eq!(convs, 33);
        // The head's bias draws from the same bound: fan_in 32.
        let head_bias = values(&vars["head.bias"]);
        assert!(head_bias[0].abs() <= 1.0 / 32f64.sqrt() && head_bias[0] != 0.0);
    }

    #[test]
    fn bf16_forward_and_backward_track_fp32() {
        let _rng = crate::train::torch_rng::seeded(2);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let x = Tensor::randn([2, 3, 32, 48], (Kind::Float, Device::Cpu));
        let full = tch::no_grad(|| net.forward_t(&x, false));
        let half = net.forward_t(&prepare_input(&x, Precision::Bf16), false);
        assert_eq!(half.kind(), Kind::BFloat16);
        let diff = (&full - half.to_kind(Kind::Float))
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 0.05, "bf16 strays from fp32 by {diff}");
        // Gradients reach the fp32 master weights.
        half.to_kind(Kind::Float).sum(Kind::Float).backward();
        let g = vs.variables()["conv1.weight"].grad();
        assert_eq!(g.kind(), Kind::Float);
        assert!(g.abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }

    /// Two copies of a net with `classes` outputs (in double precision if `double`), the
    /// second running its last stage at full resolution.
    fn twin_nets(classes: i64, double: bool) -> [(nn::VarStore, TravNet); 2] {
        let make = || {
            let mut vs = nn::VarStore::new(Device::Cpu);
            let net = TravNet::with_classes(&vs.root(), classes);
            if double {
                vs.double();
            }
            (vs, net)
        };
        let (a, mut b) = (make(), make());
        b.0.copy(&a.0).unwrap();
        b.1.set_full_res_tail(true);
        [a, b]
    }

    #[test]
    fn the_phase_tail_trains_like_the_full_resolution_tail() {
        let _rng = crate::train::torch_rng::seeded(21);
        let x = Tensor::randn([2, 3, 64, 96], (Kind::Double, Device::Cpu));
        let cl = channels_last(&x);
        // The channels-last case must reach the 5-D BatchNorm branch.
        let probe = cl.conv2d(
            &Tensor::ones([8, 3, 3, 3], (Kind::Double, Device::Cpu)),
            None::<Tensor>,
            [1, 1],
            [1, 1],
            [1, 1],
            1,
        );
        assert_eq!(probe.stride()[1], 1, "conv output is not channels-last");
        for (classes, input) in [(1, &x), (1, &cl), (3, &x)] {
            let nets = twin_nets(classes, true);
            let grad = Tensor::randn([2, classes, 64, 96], (Kind::Double, Device::Cpu));
            let outs: Vec<Tensor> = nets
                .iter()
                .map(|(_, net)| {
                    let y = net.forward_t(input, true);
                    (&y * &grad).sum(Kind::Double).backward();
                    y.detach()
                })
                .collect();
            let scale = outs[1].abs().max().double_value(&[]);
            let diff = (&outs[0] - &outs[1]).abs().max().double_value(&[]) / scale;
            assert!(diff < 1e-10, "{classes} classes: outputs differ by {diff}");
            // Every gradient, running statistic and batch count, name by name.
            let (a, b) = (nets[0].0.variables(), nets[1].0.variables());
            for (name, va) in &a {
                let vb = &b[name];
                let (ta, tb) = if va.requires_grad() {
                    (va.grad(), vb.grad())
                } else {
                    (va.shallow_clone(), vb.shallow_clone())
                };
                let ta = ta.to_kind(Kind::Double);
                let tb = tb.to_kind(Kind::Double);
                let scale = tb.abs().max().double_value(&[]).max(1e-300);
                let diff = (&ta - &tb).abs().max().double_value(&[]) / scale;
                assert!(diff < 1e-9, "{classes} classes, {name}: differs by {diff}");
            }
            assert_eq!(a.len(), b.len());
        }
    }

    #[test]
    fn the_phase_tail_trains_like_the_full_resolution_tail_in_bf16() {
        // bf16 rounds the summed taps once instead of each tap, so only close, not equal; this
        // guards the bf16 channels-last kernels (5-D BatchNorm with fp32 statistics).
        let _rng = crate::train::torch_rng::seeded(22);
        let nets = twin_nets(1, false);
        let x = prepare_input(
            &Tensor::randn([2, 3, 64, 96], (Kind::Float, Device::Cpu)),
            Precision::Bf16,
        );
        let outs: Vec<Tensor> = nets
            .iter()
            .map(|(_, net)| {
                let y = net.forward_t(&x, true).to_kind(Kind::Float);
                y.mean(Kind::Float).backward();
                y.detach()
            })
            .collect();
        let diff = (&outs[0] - &outs[1]).abs().max().double_value(&[]);
        assert!(diff < 0.02, "bf16 outputs differ by {diff}");
        for name in [
            "decoder.4.1.conv.weight",
            "decoder.4.1.bn.weight",
            "conv1.weight",
        ] {
            let (ga, gb) = (
                nets[0].0.variables()[name].grad(),
                nets[1].0.variables()[name].grad(),
            );
            let cos = (&ga * &gb).sum(Kind::Float).double_value(&[])
                / (ga.norm().double_value(&[]) * gb.norm().double_value(&[]));
            assert!(cos > 0.99, "{name}: gradient cosine {cos}");
        }
        let (ra, rb) = (
            nets[0].0.variables()["decoder.4.1.bn.running_var"].shallow_clone(),
            nets[1].0.variables()["decoder.4.1.bn.running_var"].shallow_clone(),
        );
        let diff = (&ra - &rb).abs().max().double_value(&[]);
        assert!(diff < 1e-3, "running variance differs by {diff}");
    }

    #[test]
    fn a_class_head_gives_one_logit_map_per_class() {
        let _rng = crate::train::torch_rng::seeded(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::with_classes(&vs.root(), 5);
        assert_eq!(net.outputs(), 5);
        // Only the head differs from the 1-output network: 32 x 4 more weights, 4 more biases.
        assert_eq!(trainable_parameters(&vs), 15_730_849 + 4 * 32 + 4);
        let x = Tensor::randn([2, 3, 32, 48], (Kind::Float, Device::Cpu));
        let y = tch::no_grad(|| net.forward_t(&x, false));
        assert_eq!(y.size(), vec![2, 5, 32, 48]);
        // Logits, not a sigmoid: some fall outside [0, 1].
        let outside = y.lt(0.0).logical_or(&y.gt(1.0)).any().int64_value(&[]);
        assert_eq!(outside, 1);
    }

    #[test]
    fn output_has_input_size_and_lies_in_unit_interval() {
        let _rng = crate::train::torch_rng::seeded(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let x = Tensor::randn([2, 3, 30, 50], (Kind::Float, Device::Cpu));
        let y = tch::no_grad(|| net.forward_t(&x, false));
        assert_eq!(y.size(), vec![2, 1, 30, 50]);
        let lo = y.min().double_value(&[]);
        let hi = y.max().double_value(&[]);
        assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi));
    }

    #[test]
    fn forward_gflop_matches_a_hand_count() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        // 32x64 input: conv1 16x32, pool 8x16, layer1..4 at 8x16, 4x8, 2x4, 1x2. Terms are
        // c_out x c_in x k x k x output pixels.
        let px = |h: i64, w: i64| (h * w) as f64;
        let k3 = |ci: i64, co: i64, p: f64| (co * ci * 9) as f64 * p;
        let mut macs = (64 * 3 * 49) as f64 * px(16, 32);
        macs += 4.0 * k3(64, 64, px(8, 16));
        for (ci, co, p) in [
            (64, 128, px(4, 8)),
            (128, 256, px(2, 4)),
            (256, 512, px(1, 2)),
        ] {
            // First block: strided conv1, conv2 and a 1x1 downsample; second block: two convs.
            macs += k3(ci, co, p) + 3.0 * k3(co, co, p) + (co * ci) as f64 * p;
        }
        macs += k3(512, 256, px(1, 2)) + k3(256, 256, px(1, 2));
        // Decoder: (in, mid, out, size before upsampling, size after).
        for (ci, cm, co, before, after) in [
            (768, 256, 128, px(1, 2), px(2, 4)),
            (384, 128, 64, px(2, 4), px(4, 8)),
            (192, 64, 32, px(4, 8), px(8, 16)),
            (96, 32, 32, px(8, 16), px(16, 32)),
            (96, 32, 32, px(16, 32), px(32, 64)),
        ] {
            macs += k3(ci, cm, before) + k3(cm, co, after);
        }
        macs += 32.0 * px(32, 64);
        let want = 2.0 * macs / 1e9;
        let got = net.forward_gflop(32, 64);
        assert!((got - want).abs() < 1e-9, "{got} vs hand count {want}");
        // The figure for the paper's size.
        let full = net.forward_gflop(240, 424);
        assert!((13.0..15.0).contains(&full), "{full} GFLOP at 240x424");
    }
}
