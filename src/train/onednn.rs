//! oneDNN's fused convolution (`mkldnn::_convolution_pointwise`), for batch-1 inference.
//!
//! tch binds only `aten::` operators, and this one lives in the `mkldnn::` namespace. libtorch
//! also exports it through AOTInductor's C shim (`torch/csrc/inductor/aoti_torch/c/shim_cpu.h`),
//! a C ABI whose tensor handles are `at::Tensor*`, the same pointers tch's `C_tensor` holds, so
//! it is called here directly, with no C++ to build.
//!
//! What it buys over `conv2d` + `relu_` (docs/benchmarks.md, issue 13): the weight is reordered
//! into oneDNN's blocked layout once (`PackedConv::new`) instead of on every call, and the ReLU,
//! the sigmoid or the residual add + ReLU run inside the convolution's own output pass.

use std::ffi::{c_char, CStr};
use std::ptr;

use anyhow::{bail, Result};
use tch::{Device, Kind, Tensor};
use torch_sys::C_tensor;

use super::model::channels_last;

extern "C" {
    fn aoti_torch_cpu_mkldnn__convolution_pointwise(
        x: *mut C_tensor,
        w: *mut C_tensor,
        b: *mut *mut C_tensor,
        padding: *const i64,
        padding_len: i64,
        stride: *const i64,
        stride_len: i64,
        dilation: *const i64,
        dilation_len: i64,
        groups: i64,
        attr: *const c_char,
        scalars: *const *const f64,
        scalars_len: i64,
        algorithm: *const *const c_char,
        ret0: *mut *mut C_tensor,
    ) -> i32;

    fn aoti_torch_cpu_mkldnn__convolution_pointwise_binary(
        x: *mut C_tensor,
        other: *mut C_tensor,
        w: *mut C_tensor,
        b: *mut *mut C_tensor,
        padding: *const i64,
        padding_len: i64,
        stride: *const i64,
        stride_len: i64,
        dilation: *const i64,
        dilation_len: i64,
        groups: i64,
        binary_attr: *const c_char,
        alpha: *mut f64,
        unary_attr: *const *const c_char,
        unary_scalars: *const *const f64,
        unary_scalars_len: i64,
        unary_algorithm: *const *const c_char,
        ret0: *mut *mut C_tensor,
    ) -> i32;
}

/// The text of this thread's last libtorch C-shim error. Looked up when needed rather than
/// linked: libtorch added `torch_exception_get_what_without_backtrace` in 2.13, and a binary
/// that names it neither links against nor starts on an older one (the 2.11 build of
/// scripts/gpu-bundle.sh).
fn last_shim_error() -> String {
    type What = unsafe extern "C" fn() -> *const c_char;
    // SAFETY: dlsym with a NUL-terminated name; the symbol, where it exists, has this signature
    // (torch/csrc/stable/c/shim.h), and its text is copied at once.
    unsafe {
        let sym = libc::dlsym(
            libc::RTLD_DEFAULT,
            c"torch_exception_get_what_without_backtrace".as_ptr(),
        );
        if sym.is_null() {
            return String::from("no message from this libtorch");
        }
        let what: What = std::mem::transmute::<*mut libc::c_void, What>(sym);
        let p = what();
        if p.is_null() {
            String::from("no message")
        } else {
            CStr::from_ptr(p).to_string_lossy().into_owned()
        }
    }
}

/// What runs on the convolution's output before it is written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epilogue {
    None,
    Relu,
    Sigmoid,
    /// `relu(conv(x) + other)`: the end of a residual block.
    AddRelu,
}

impl Epilogue {
    fn attr(self) -> &'static CStr {
        match self {
            Epilogue::None => c"none",
            Epilogue::Relu | Epilogue::AddRelu => c"relu",
            Epilogue::Sigmoid => c"sigmoid",
        }
    }
}

/// A convolution whose weight sits in oneDNN's blocked layout, ready for repeated calls.
#[derive(Debug)]
pub struct PackedConv {
    weight: Tensor,
    bias: Option<Tensor>,
    stride: [i64; 2],
    padding: [i64; 2],
}

impl PackedConv {
    /// Packs `weight` (C_out x C_in x k x k, fp32 or bf16, on the CPU) for inputs of
    /// `input_size` (N x C x H x W). Other input sizes still compute correctly; oneDNN may then
    /// reorder the weight again per call.
    pub fn new(
        weight: &Tensor,
        bias: Option<&Tensor>,
        stride: i64,
        padding: i64,
        input_size: &[i64],
    ) -> Result<PackedConv> {
        if weight.device() != Device::Cpu {
            bail!("oneDNN's fused convolution runs on the CPU only");
        }
        let (stride, padding) = ([stride, stride], [padding, padding]);
        let packed = weight.to_mkldnn().f_mkldnn_reorder_conv2d_weight(
            padding,
            stride,
            [1, 1],
            1,
            Some(input_size),
        )?;
        Ok(PackedConv {
            weight: packed,
            bias: bias.map(|b| b.shallow_clone()),
            stride,
            padding,
        })
    }

    /// `epilogue(conv(xs))`, or `relu(conv(xs) + other)` for `Epilogue::AddRelu`. `xs` is a
    /// dense (channels-last for speed) tensor of the weight's dtype; so is the result.
    pub fn forward(
        &self,
        xs: &Tensor,
        epilogue: Epilogue,
        other: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut bias = self.bias.as_ref().map(|b| b.as_ptr() as *mut C_tensor);
        let bias_ptr = bias
            .as_mut()
            .map_or(ptr::null_mut(), |b| b as *mut *mut C_tensor);
        let dilation = [1i64, 1];
        let mut out: *mut C_tensor = ptr::null_mut();
        // SAFETY: every handle points at a live at::Tensor owned by `self`, `xs` or `other` for
        // the whole call, and the shim only reads them; on success `out` is a new at::Tensor
        // that tch's Tensor then owns (and frees with `delete`, as the shim allocated it with
        // `new`).
        let status = unsafe {
            match (epilogue, other) {
                (Epilogue::AddRelu, Some(other)) => {
                    let mut alpha = 1.0f64;
                    let unary = Epilogue::AddRelu.attr().as_ptr();
                    aoti_torch_cpu_mkldnn__convolution_pointwise_binary(
                        xs.as_ptr() as *mut C_tensor,
                        other.as_ptr() as *mut C_tensor,
                        self.weight.as_ptr() as *mut C_tensor,
                        bias_ptr,
                        self.padding.as_ptr(),
                        2,
                        self.stride.as_ptr(),
                        2,
                        dilation.as_ptr(),
                        2,
                        1,
                        c"add".as_ptr(),
                        &mut alpha,
                        &unary,
                        ptr::null(),
                        0,
                        ptr::null(),
                        &mut out,
                    )
                }
                (Epilogue::AddRelu, None) => bail!("a residual epilogue needs the tensor to add"),
                (_, Some(_)) => bail!("only the residual epilogue adds a tensor"),
                (epilogue, None) => aoti_torch_cpu_mkldnn__convolution_pointwise(
                    xs.as_ptr() as *mut C_tensor,
                    self.weight.as_ptr() as *mut C_tensor,
                    bias_ptr,
                    self.padding.as_ptr(),
                    2,
                    self.stride.as_ptr(),
                    2,
                    dilation.as_ptr(),
                    2,
                    1,
                    epilogue.attr().as_ptr(),
                    ptr::null(),
                    0,
                    ptr::null(),
                    &mut out,
                ),
            }
        };
        if status != 0 || out.is_null() {
            bail!("oneDNN fused convolution failed: {}", last_shim_error());
        }
        // SAFETY: `out` is a fresh heap at::Tensor (see above), owned from here on.
        Ok(unsafe { Tensor::from_ptr(out) })
    }
}

/// Whether the fused convolution runs, and agrees with `conv2d`, here for `kind` (fp32 or
/// bf16): libtorch may lack oneDNN, or the CPU may lack bf16 support, and then callers keep
/// the plain path. One tiny convolution of each epilogue, compared with ATen's.
pub fn works_for(kind: Kind) -> bool {
    let check = || -> Result<bool> {
        tch::no_grad(|| {
            let opts = (Kind::Float, Device::Cpu);
            let cl = |t: Tensor| channels_last(&t.to_kind(kind));
            // Fixed, sign-mixed values rather than randn: the check must not move the global
            // torch RNG, or a run's random stream would depend on when it first folded a net.
            let wave = |shape: &[i64], step: f64| {
                let n: i64 = shape.iter().product();
                (Tensor::arange(n, opts) * step).sin().view(shape)
            };
            let x = cl(wave(&[1, 8, 9, 11], 0.37));
            let w = cl(wave(&[8, 8, 3, 3], 0.71) * 0.2);
            let b = (wave(&[8], 1.3) * 0.1).to_kind(kind);
            let packed = PackedConv::new(&w, Some(&b), 1, 1, &x.size())?;
            let conv = x.f_conv2d(&w, Some(&b), [1, 1], [1, 1], [1, 1], 1)?;
            let wants = [
                (Epilogue::None, conv.shallow_clone()),
                (Epilogue::Relu, conv.relu()),
                (Epilogue::Sigmoid, conv.sigmoid()),
                (Epilogue::AddRelu, (&conv + &x).relu()),
            ];
            let tolerance = if kind == Kind::Float { 1e-4 } else { 0.1 };
            for (epilogue, want) in wants {
                let other = (epilogue == Epilogue::AddRelu).then_some(&x);
                let got = packed.forward(&x, epilogue, other)?;
                if got.size() != want.size() {
                    return Ok(false);
                }
                let diff = (got.to_kind(Kind::Float) - want.to_kind(Kind::Float))
                    .abs()
                    .max()
                    .double_value(&[]);
                if diff.is_nan() || diff >= tolerance {
                    return Ok(false);
                }
            }
            Ok(true)
        })
    };
    check().unwrap_or(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a.to_kind(Kind::Float) - b.to_kind(Kind::Float))
            .abs()
            .max()
            .double_value(&[])
    }

    #[test]
    fn fused_epilogues_match_aten_in_fp32() {
        let _rng = crate::train::torch_rng::seeded(21);
        assert!(
            works_for(Kind::Float),
            "oneDNN's fused convolution should run on this CPU"
        );
        let opts = (Kind::Float, Device::Cpu);
        // A strided 3x3 with bias and an unbiased 1x1, at a size other than the packed one.
        for (k, stride, padding, bias) in [(3, 2, 1, true), (1, 1, 0, false)] {
            let w = Tensor::randn([16, 8, k, k], opts) * 0.2;
            let b = bias.then(|| Tensor::randn([16], opts));
            let packed = PackedConv::new(&w, b.as_ref(), stride, padding, &[1, 8, 20, 30]).unwrap();
            let x = Tensor::randn([2, 8, 13, 17], opts);
            let conv = x.conv2d(
                &w,
                b.as_ref(),
                [stride, stride],
                [padding, padding],
                [1, 1],
                1,
            );
            let relu = packed.forward(&x, Epilogue::Relu, None).unwrap();
            assert_eq!(relu.size(), conv.size());
            assert!(max_diff(&relu, &conv.relu()) < 1e-4);
            let none = packed.forward(&x, Epilogue::None, None).unwrap();
            assert!(max_diff(&none, &conv) < 1e-4);
            assert!(
                max_diff(&none, &relu) > 0.1,
                "the ReLU must actually have run in the fused call"
            );
            let sigmoid = packed.forward(&x, Epilogue::Sigmoid, None).unwrap();
            assert!(max_diff(&sigmoid, &conv.sigmoid()) < 1e-5);
            let other = Tensor::randn(conv.size(), opts);
            let add = packed.forward(&x, Epilogue::AddRelu, Some(&other)).unwrap();
            assert!(max_diff(&add, &(&conv + &other).relu()) < 1e-4);
        }
    }

    #[test]
    fn the_self_check_leaves_the_global_rng_alone() {
        let _rng = crate::train::torch_rng::seeded(22);
        let opts = (Kind::Float, Device::Cpu);
        let want = Tensor::randn([4], opts);
        tch::manual_seed(22);
        assert!(works_for(Kind::Float));
        let got = Tensor::randn([4], opts);
        assert_eq!(
            max_diff(&got, &want),
            0.0,
            "the self-check drew from the RNG"
        );
    }

    #[test]
    fn a_misused_epilogue_is_an_error_not_a_crash() {
        let opts = (Kind::Float, Device::Cpu);
        let w = Tensor::randn([4, 4, 3, 3], opts);
        let packed = PackedConv::new(&w, None, 1, 1, &[1, 4, 8, 8]).unwrap();
        let x = Tensor::randn([1, 4, 8, 8], opts);
        assert!(packed.forward(&x, Epilogue::AddRelu, None).is_err());
        assert!(packed.forward(&x, Epilogue::Relu, Some(&x)).is_err());
        // Wrong channel count: oneDNN's own error comes back as text.
        let bad = Tensor::randn([1, 5, 8, 8], opts);
        let err = packed.forward(&bad, Epilogue::Relu, None).unwrap_err();
        assert!(
            err.to_string().contains("oneDNN fused convolution failed"),
            "{err}"
        );
        // libtorch 2.13's own text, found at run time (`last_shim_error`).
        assert!(!err.to_string().contains("no message"), "{err}");
    }
}
