//! `wrizz export-model`: a trained model in files that run without wrizz.
//!
//! - TorchScript (`.pt`): the network traced into a graph that `torch.jit.load` (Python) and
//!   `torch::jit::load` (C++, e.g. a ROS node) run as is. ImageNet normalisation is inside, so
//!   the input is an RGB batch in [0, 1] at the model's size, as torchvision's `ToTensor` gives.
//! - A state_dict under the authors' names (`.pth` as `torch.save` writes it, or
//!   `.safetensors`), for their `TravNetUp3NNRGB` and its `load_state_dict`.

use anyhow::{bail, Context, Result};
use std::path::Path;
use tch::{nn, CModule, Device, Kind, Tensor};

use super::checkpoint::Loaded;
pub use super::config::ModelFormat;
use super::names;

/// Largest difference tolerated between the traced module's map and the network's own on the
/// self-check: the same operations in the same order give the same floats, up to libtorch
/// picking another convolution algorithm for another batch size.
pub const TRACE_TOLERANCE: f64 = 1e-4;

/// The model's tensors under the reference's names (`TravNetUp3NNRGB`'s state_dict, BatchNorm
/// counters included), sorted by name, on the CPU.
pub fn reference_state_dict(vs: &nn::VarStore) -> Result<Vec<(String, Tensor)>> {
    let mut out = Vec::new();
    for (ours, t) in vs.variables() {
        let Some(theirs) = names::to_reference(&ours) else {
            bail!("tensor {ours} has no name in the reference's layout (is this a TravNet?)");
        };
        out.push((theirs, t.detach().to_device(Device::Cpu).contiguous()));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The network as a TorchScript function of an RGB batch in [0, 1]: normalised with the
/// model's mean and std, run in eval mode in fp32 on the CPU. Its output is N x 1 x H x W in
/// [0, 1] (a segmentation model's: N x C x H x W logits). The graph holds the model's H x W,
/// and an input of another size is an error; the batch size is free.
pub fn traced(loaded: &mut Loaded) -> Result<CModule> {
    if loaded.vs.device() != Device::Cpu {
        bail!("export traces on the CPU: load the model there");
    }
    loaded.vs.freeze();
    // The phase-split tail reshapes by the batch size, which a trace would fix; the
    // reference's wiring (upsample, then convolve) keeps the batch free.
    loaded.net.set_full_res_tail(true);
    let size = loaded.sidecar.size;
    let (h, w) = (size.height as i64, size.width as i64);
    // The mean at full size: the subtraction's broadcast then refuses an input of another size.
    // The graph's upsampling sizes are constants, and some other sizes (one pixel less, say)
    // would pass through the network's strides to the same shapes and give a wrong map.
    let (mean, std) = mean_std(&loaded.sidecar.normalization);
    let mean = mean.expand([1, 3, h, w], false).contiguous();
    let example = Tensor::full([1, 3, h, w], 0.5, (Kind::Float, Device::Cpu));
    let net = &loaded.net;
    let module = tch::no_grad(|| {
        CModule::create_by_tracing("TravNet", "forward", &[example], &mut |xs| {
            vec![net.forward_t(&((&xs[0] - &mean) / &std), false)]
        })
    })
    .context("tracing the network")?;
    Ok(module)
}

/// The normalisation's mean and std as 1 x 3 x 1 x 1 tensors, to broadcast over a batch.
pub fn mean_std(norm: &super::checkpoint::Normalization) -> (Tensor, Tensor) {
    let view = |v: &[f32; 3]| Tensor::from_slice(v).view([1, 3, 1, 1]);
    (view(&norm.mean), view(&norm.std))
}

/// Runs `module` and the network side by side on a batch of two random images and returns the
/// largest difference of their maps: a trace that fixed something it should not have (the
/// batch size, a shape) shows here, not on the robot.
pub fn check_trace(module: &CModule, loaded: &Loaded) -> Result<f64> {
    let size = loaded.sidecar.size;
    let _rng = super::torch_rng::seeded(1);
    let x = Tensor::rand(
        [2, 3, size.height as i64, size.width as i64],
        (Kind::Float, Device::Cpu),
    );
    let (mean, std) = mean_std(&loaded.sidecar.normalization);
    tch::no_grad(|| {
        let traced = module
            .forward_ts(&[x.shallow_clone()])
            .context("running the traced module")?;
        let direct = loaded.net.forward_t(&((&x - &mean) / &std), false);
        if traced.size() != direct.size() {
            bail!(
                "the traced module gives maps of shape {:?}, the network {:?}",
                traced.size(),
                direct.size()
            );
        }
        Ok((&traced - &direct).abs().max().double_value(&[]))
    })
}

/// Writes `module` to `path` atomically.
pub fn save_torchscript(module: &CModule, path: &Path) -> Result<()> {
    // libtorch names the archive inside after the file: so the file's own name, not a temp's.
    crate::fsio::write_atomic_named(path, |tmp| {
        module
            .save(tmp)
            .with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Writes the reference-named state_dict of `vs` as `format` (Pth or Safetensors) to `path`.
pub fn save_reference_state_dict(
    vs: &nn::VarStore,
    format: ModelFormat,
    path: &Path,
) -> Result<usize> {
    let tensors = reference_state_dict(vs)?;
    match format {
        ModelFormat::Pth => super::pth::write::write_state_dict(path, &tensors)?,
        ModelFormat::Safetensors => crate::fsio::write_atomic_with(path, |tmp| {
            Tensor::write_safetensors(&tensors, tmp)
                .with_context(|| format!("writing {}", tmp.display()))
        })?,
        ModelFormat::Torchscript => bail!("a TorchScript module is not a state_dict"),
    }
    Ok(tensors.len())
}

#[cfg(test)]
mod tests;
