//! Adam over a VarStore's trainable variables in plain tensor ops, with a state that can be saved
//! and restored: tch's `nn::Optimizer` keeps its moments inside libtorch, out of reach, so a
//! resumed run would restart them from zero.
//!
//! The update is torch.optim.Adam's (and libtorch's, which `nn::Adam` wraps) without weight decay
//! or amsgrad, the configuration the trainer has always used. Per parameter, at its step t:
//!
//!   m = b1 m + (1 - b1) g,   v = b2 v + (1 - b2) g²
//!   p -= lr / (1 - b1^t) · m / (sqrt(v) / sqrt(1 - b2^t) + eps)

use anyhow::{bail, Result};
use std::collections::HashMap;
use tch::{nn, Tensor};

/// torch.optim.Adam's defaults.
pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

/// Tensor-name prefixes in a saved state: `adam.exp_avg/<variable>` and so on.
const EXP_AVG: &str = "adam.exp_avg/";
const EXP_AVG_SQ: &str = "adam.exp_avg_sq/";
const STEP: &str = "adam.step/";

pub struct Adam {
    pub lr: f64,
    /// Trainable variables, sorted by name; shallow clones sharing storage with the VarStore.
    names: Vec<String>,
    params: Vec<Tensor>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Updates each parameter has had (a parameter without a gradient is skipped, as in torch).
    steps: Vec<i64>,
    /// Room for the largest parameter: the update's temporaries live here.
    scratch: Tensor,
}

impl Adam {
    /// Adam over the trainable variables of `vs` (BatchNorm statistics are not trainable).
    pub fn new(vs: &nn::VarStore, lr: f64) -> Adam {
        let mut vars: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let (names, params): (Vec<String>, Vec<Tensor>) = vars.into_iter().unzip();
        let zeros = || params.iter().map(Tensor::zeros_like).collect::<Vec<_>>();
        let largest = params.iter().max_by_key(|p| p.numel());
        let scratch = match largest {
            Some(p) => p.new_zeros([p.numel() as i64], (p.kind(), p.device())),
            None => Tensor::zeros([0], (tch::Kind::Float, tch::Device::Cpu)),
        };
        assert!(
            params
                .iter()
                .all(|p| (p.kind(), p.device()) == (scratch.kind(), scratch.device())),
            "Adam needs every trainable variable of one kind on one device"
        );
        Adam {
            scratch,
            lr,
            exp_avg: zeros(),
            exp_avg_sq: zeros(),
            steps: vec![0; params.len()],
            names,
            params,
        }
    }

    /// The parameters, in the order `step` takes their gradients.
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// Number of parameter tensors updated.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// The largest per-parameter step count (all are equal when every parameter gets a gradient).
    pub fn step_count(&self) -> i64 {
        self.steps.iter().copied().max().unwrap_or(0)
    }

    /// Back-propagates `loss` to the parameters and applies one update. The gradients are
    /// returned by autograd rather than accumulated into `.grad`, so there is nothing to zero.
    pub fn backward_step(&mut self, loss: &Tensor) {
        let grads = Tensor::run_backward(&[loss], &self.params, false, false);
        self.step(&grads);
    }

    /// One update with `grads` (one per parameter, in `params` order; undefined ones are
    /// skipped). Works in place and in one scratch buffer: no allocation per parameter.
    pub fn step(&mut self, grads: &[Tensor]) {
        assert_eq!(grads.len(), self.params.len(), "one gradient per parameter");
        tch::no_grad(|| {
            for (i, g) in grads.iter().enumerate() {
                if !g.defined() {
                    continue;
                }
                self.steps[i] += 1;
                let t = self.steps[i] as f64;
                let bias1 = 1.0 - BETA1.powf(t);
                let bias2 = 1.0 - BETA2.powf(t);
                let p = &mut self.params[i];
                let mut buf = self.scratch.narrow(0, 0, p.numel() as i64).view_as(p);
                // v = b2 v + (1 - b2) g², m = b1 m + (1 - b1) g
                let _ = g.mul_out(&buf, g);
                let _ = self.exp_avg_sq[i].lerp_(&buf, 1.0 - BETA2);
                let _ = self.exp_avg[i].lerp_(g, 1.0 - BETA1);
                // buf = -(sqrt(v) / sqrt(1 - b2^t) + eps) (1 - b1^t) / lr, so p += m / buf is
                // p -= lr / (1 - b1^t) m / (sqrt(v) / sqrt(1 - b2^t) + eps).
                let _ = self.exp_avg_sq[i].sqrt_out(&buf);
                let _ = buf.g_div_scalar_(bias2.sqrt());
                let _ = buf.g_add_scalar_(EPS);
                let _ = buf.g_mul_scalar_(-bias1 / self.lr);
                let _ = p.addcdiv_(&self.exp_avg[i], &buf);
            }
        });
    }

    /// The state as named tensors, for a safetensors file.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(3 * self.len());
        for (i, name) in self.names.iter().enumerate() {
            out.push((format!("{EXP_AVG}{name}"), self.exp_avg[i].shallow_clone()));
            out.push((
                format!("{EXP_AVG_SQ}{name}"),
                self.exp_avg_sq[i].shallow_clone(),
            ));
            out.push((
                format!("{STEP}{name}"),
                Tensor::from_slice(&[self.steps[i]]),
            ));
        }
        out
    }

    /// Restores a state written by `state`. Every parameter must be there with its shape.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>) -> Result<()> {
        let get = |key: String, shape: &[i64]| -> Result<&Tensor> {
            let Some(t) = tensors.get(&key) else {
                bail!("the saved optimizer state has no {key}");
            };
            if t.size() != shape {
                bail!(
                    "the saved optimizer state's {key} has shape {:?}, the model's parameter {:?}",
                    t.size(),
                    shape
                );
            }
            Ok(t)
        };
        for (i, name) in self.names.iter().enumerate() {
            let shape = self.params[i].size();
            let m = get(format!("{EXP_AVG}{name}"), &shape)?;
            let v = get(format!("{EXP_AVG_SQ}{name}"), &shape)?;
            let step = get(format!("{STEP}{name}"), &[1])?;
            tch::no_grad(|| {
                self.exp_avg[i].copy_(m);
                self.exp_avg_sq[i].copy_(v);
            });
            self.steps[i] = step.int64_value(&[0]);
        }
        Ok(())
    }
}

/// Whether `name` is a tensor of a saved optimizer state.
pub fn is_state_tensor(name: &str) -> bool {
    name.starts_with("adam.")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{ModuleT, OptimizerConfig};
    use tch::{Device, Kind};

    /// A small conv net with BatchNorm, as TravNet has (and as there, no bias before the
    /// BatchNorm: its gradient would be pure rounding noise, which Adam scales up to lr steps).
    fn net(vs: &nn::VarStore) -> impl ModuleT {
        let p = vs.root();
        nn::seq_t()
            .add(nn::conv2d(
                &p / "c1",
                3,
                8,
                3,
                nn::ConvConfig {
                    bias: false,
                    ..Default::default()
                },
            ))
            .add(nn::batch_norm2d(&p / "bn", 8, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::conv2d(&p / "c2", 8, 1, 3, Default::default()))
    }

    /// A regression loss on fixed inputs that change with the step (no global RNG, which
    /// tests running in parallel share).
    fn loss(net: &impl ModuleT, step: i64) -> Tensor {
        let wave = |n: i64, f: f64| (Tensor::arange(n, (Kind::Float, Device::Cpu)) * f).sin();
        let x = wave(4 * 3 * 9 * 9, 0.37 + 0.01 * step as f64).view([4, 3, 9, 9]);
        let y = wave(4 * 25, 0.53 - 0.02 * step as f64).view([4, 1, 5, 5]);
        net.forward_t(&x, true).mse_loss(&y, tch::Reduction::Mean)
    }

    #[test]
    fn follows_tch_adam_within_float_noise() {
        let _rng = crate::train::torch_rng::seeded(1);
        let vs_a = nn::VarStore::new(Device::Cpu);
        let net_a = net(&vs_a);
        let mut vs_b = nn::VarStore::new(Device::Cpu);
        let net_b = net(&vs_b);
        vs_b.copy(&vs_a).unwrap();
        let mut reference = nn::Adam::default().build(&vs_a, 1e-2).unwrap();
        let mut ours = Adam::new(&vs_b, 1e-2);
        assert_eq!(
            ours.len(),
            5,
            "two conv weights, a bias, BatchNorm's affine pair"
        );
        let start = vs_a.variables()["c1.weight"].copy();
        for step in 0..20 {
            if step == 10 {
                reference.set_lr(1e-3);
                ours.lr = 1e-3;
            }
            reference.backward_step(&loss(&net_a, step));
            ours.backward_step(&loss(&net_b, step));
        }
        let (a, b) = (vs_a.variables(), vs_b.variables());
        let mut worst = 0f64;
        for (name, ta) in &a {
            let diff = (ta - &b[name]).abs().max().double_value(&[]);
            worst = worst.max(diff);
        }
        let moved = (&a["c1.weight"] - start).abs().max().double_value(&[]);
        assert!(moved > 0.05, "the weights moved by {moved} only");
        eprintln!("largest difference from nn::Adam after 20 steps: {worst:e}");
        assert!(worst <= 1e-6, "largest difference from nn::Adam: {worst}");
        assert_eq!(ours.step_count(), 20);
    }

    #[test]
    fn first_step_is_lr_times_the_gradient_sign() {
        let vs = nn::VarStore::new(Device::Cpu);
        let w = vs.root().zeros("w", &[3]);
        let mut opt = Adam::new(&vs, 0.1);
        // d/dw of sum(c * w) is c: Adam's first step is -lr * c / (|c| + eps).
        let c = Tensor::from_slice(&[2.0f32, -0.5, 0.0]);
        opt.backward_step(&(&w * &c).sum(Kind::Float));
        let got: Vec<f32> = Vec::try_from(&w.detach()).unwrap();
        assert!((got[0] + 0.1).abs() < 1e-6, "{got:?}");
        assert!((got[1] - 0.1).abs() < 1e-6, "{got:?}");
        assert_eq!(got[2], 0.0);
        // Second step with the same gradient: m and v are bias-corrected, so again -lr * sign.
        opt.backward_step(&(&w * &c).sum(Kind::Float));
        let got: Vec<f32> = Vec::try_from(&w.detach()).unwrap();
        assert!((got[0] + 0.2).abs() < 1e-6, "{got:?}");
    }

    #[test]
    fn state_round_trips_and_continues_identically() {
        let _rng = crate::train::torch_rng::seeded(2);
        let vs_a = nn::VarStore::new(Device::Cpu);
        let net_a = net(&vs_a);
        let mut opt_a = Adam::new(&vs_a, 1e-2);
        for step in 0..3 {
            opt_a.backward_step(&loss(&net_a, step));
        }
        // A second model with the same weights: one with the restored state, one without.
        let mut vs_b = nn::VarStore::new(Device::Cpu);
        let net_b = net(&vs_b);
        vs_b.copy(&vs_a).unwrap();
        let mut vs_c = nn::VarStore::new(Device::Cpu);
        let net_c = net(&vs_c);
        vs_c.copy(&vs_a).unwrap();
        let saved: HashMap<String, Tensor> = opt_a
            .state()
            .into_iter()
            .map(|(n, t)| (n, t.copy()))
            .collect();
        assert!(saved.keys().all(|k| is_state_tensor(k)));
        let mut opt_b = Adam::new(&vs_b, 1e-2);
        opt_b.load_state(&saved).unwrap();
        let mut opt_c = Adam::new(&vs_c, 1e-2);
        for step in 3..6 {
            opt_a.backward_step(&loss(&net_a, step));
            opt_b.backward_step(&loss(&net_b, step));
            opt_c.backward_step(&loss(&net_c, step));
        }
        let max_diff = |x: &nn::VarStore, y: &nn::VarStore| {
            let (x, y) = (x.variables(), y.variables());
            x.iter()
                .map(|(n, t)| (t - &y[n]).abs().max().double_value(&[]))
                .fold(0f64, f64::max)
        };
        assert_eq!(max_diff(&vs_a, &vs_b), 0.0);
        assert!(
            max_diff(&vs_a, &vs_c) > 1e-4,
            "a fresh state should diverge"
        );
        assert_eq!(opt_b.step_count(), 6);

        let mut wrong: HashMap<String, Tensor> = saved
            .iter()
            .map(|(n, t)| (n.clone(), t.shallow_clone()))
            .collect();
        wrong.insert(
            "adam.exp_avg/c1.weight".into(),
            Tensor::zeros([2], (Kind::Float, Device::Cpu)),
        );
        let err = opt_b.load_state(&wrong).unwrap_err().to_string();
        assert!(err.contains("c1.weight") && err.contains("shape"), "{err}");
        wrong.remove("adam.exp_avg/c1.weight");
        let err = opt_b.load_state(&wrong).unwrap_err().to_string();
        assert!(err.contains("no adam.exp_avg/c1.weight"), "{err}");
    }
}
