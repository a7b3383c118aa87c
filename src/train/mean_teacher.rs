//! The mean teacher (Tarvainen & Valpola): a student trained by gradient, a teacher that is an
//! exponential moving average (EMA) of it, and a consistency loss pulling the student's map on
//! one augmented view towards the teacher's on another. The consistency weight ramps up.
//!
//! `step` is one training step, shared by the trainer and `bench-train`; how the teacher runs,
//! the ramp and the EMA decay live here and only here. The defaults are the authors' trainer:
//! the teacher runs in train mode (batch statistics, its own running statistics), the EMA covers
//! parameters only with torch-ema's warm-up, and beta and the decay change once per epoch.

use anyhow::Result;
use tch::{nn, Device, Kind, Reduction, Tensor};

use super::adam::Adam;
use super::augment::Batch;
use super::config::{Precision, TeacherNorm};
use super::loss::LossConfig;
use super::model::{prepare_input, TravNet};

/// EMA decay while beta ramps up, and after.
pub const DECAY_DURING_RAMP: f64 = 0.99;
pub const DECAY_AFTER_RAMP: f64 = 0.999;

/// Consistency weight and EMA decay for epoch `epoch` (counted from 1) with `ramp_epochs` R:
/// beta_max * exp(-5 (1 - e/R)^2) and decay 0.99 for e <= R, then beta_max and 0.999.
pub fn ramp(epoch: usize, ramp_epochs: usize, beta_max: f64) -> (f64, f64) {
    if epoch <= ramp_epochs {
        let x = 1.0 - epoch as f64 / ramp_epochs as f64;
        (beta_max * (-5.0 * x * x).exp(), DECAY_DURING_RAMP)
    } else {
        (beta_max, DECAY_AFTER_RAMP)
    }
}

/// torch-ema's warm-up: the decay of EMA update number `n` (counted from 1, as torch-ema counts
/// `num_updates` before using it) is min(decay, (1 + n) / (10 + n)), so early updates follow the
/// student closely instead of averaging in the random start for hundreds of steps.
pub fn warmed_decay(decay: f64, n: i64) -> f64 {
    let n = n as f64;
    decay.min((1.0 + n) / (10.0 + n))
}

/// teacher = decay * teacher + (1 - decay) * student. With `TeacherNorm::Batch` over the
/// student's parameters only (the teacher's BatchNorm statistics are its own); with
/// `TeacherNorm::Running` over every floating-point variable, BatchNorm statistics included, and
/// counters copied.
pub fn ema_update(teacher: &nn::VarStore, student: &nn::VarStore, decay: f64, norm: TeacherNorm) {
    let s = student.variables();
    tch::no_grad(|| {
        for (name, mut t) in teacher.variables() {
            let src = &s[&name];
            let averaged = match norm {
                TeacherNorm::Batch => src.requires_grad(),
                TeacherNorm::Running => t.is_floating_point(),
            };
            if averaged {
                // t = decay t + (1 - decay) src, as one pass over t.
                let _ = t.lerp_(src, 1.0 - decay);
            } else if norm == TeacherNorm::Running {
                t.copy_(src);
            }
        }
    });
}

/// The student and the teacher, each with its variables.
pub struct Networks {
    pub student_vs: nn::VarStore,
    pub student: TravNet,
    pub teacher_vs: nn::VarStore,
    pub teacher: TravNet,
}

impl Networks {
    /// Freshly initialised networks on `device`, the student first (both draw from torch's global
    /// generator, so the order fixes which gets which weights).
    pub fn new(device: Device) -> Networks {
        let student_vs = nn::VarStore::new(device);
        let student = TravNet::new(&student_vs.root());
        let teacher_vs = nn::VarStore::new(device);
        let teacher = TravNet::new(&teacher_vs.root());
        Networks {
            student_vs,
            student,
            teacher_vs,
            teacher,
        }
    }

    /// Makes the teacher a copy of the student, as a run starts.
    pub fn copy_student_to_teacher(&mut self) -> Result<()> {
        self.teacher_vs.copy(&self.student_vs)?;
        Ok(())
    }

    /// The network that is validated and saved as the model: the teacher under mean teacher,
    /// else the student.
    pub fn evaluated(&self, mean_teacher: bool) -> (&nn::VarStore, &TravNet) {
        if mean_teacher {
            (&self.teacher_vs, &self.teacher)
        } else {
            (&self.student_vs, &self.student)
        }
    }
}

/// How a step scores the student.
#[derive(Clone, Copy, Debug)]
pub struct StepLoss {
    /// The pairwise loss and its parameters.
    pub pairwise: LossConfig,
    /// Weight of the ranking loss.
    pub alpha: f64,
    pub precision: Precision,
    /// How the teacher's BatchNorm runs in the step, and so what the EMA covers.
    pub teacher_norm: TeacherNorm,
    /// torch-ema's warm-up of the EMA decay (`warmed_decay`).
    pub ema_warmup: bool,
}

/// One batch on the device: the student's images, the teacher's (another augmentation of the
/// same images; none without a mean teacher), and the labeled pairs as flat pixel indices into
/// the stacked prediction with their labels t.
pub struct StepInput {
    pub student: Tensor,
    pub teacher: Option<Tensor>,
    pub index_a: Tensor,
    pub index_b: Tensor,
    pub t: Tensor,
}

impl StepInput {
    pub fn from_batch(b: &Batch, device: Device) -> StepInput {
        let shape = [
            b.images as i64,
            3,
            b.size.height as i64,
            b.size.width as i64,
        ];
        let images = |v: &[f32]| Tensor::from_slice(v).view(shape).to_device(device);
        StepInput {
            student: images(&b.student),
            teacher: b.teacher.as_deref().map(images),
            index_a: Tensor::from_slice(&b.index_a).to_device(device),
            index_b: Tensor::from_slice(&b.index_b).to_device(device),
            t: Tensor::from_slice(&b.t).to_device(device),
        }
    }
}

/// One training step: the student's map (train mode), alpha x the ranking loss on the labeled
/// pixels, plus with a teacher view beta x the MSE to the teacher's map (no grad; train mode under
/// `TeacherNorm::Batch`, eval mode under `Running`); then Adam, and with a teacher view the EMA
/// at `decay`, warmed up by Adam's step count (one EMA update per step, so it is torch-ema's
/// `num_updates` and survives a resume with Adam's state). `(beta, decay)` come from `ramp`.
/// Returns the loss; a non-finite loss is returned before any update, for the caller to stop.
pub fn step(
    nets: &Networks,
    adam: &mut Adam,
    input: &StepInput,
    loss: &StepLoss,
    (beta, decay): (f64, f64),
) -> f64 {
    let pred = nets
        .student
        .forward_t(&prepare_input(&input.student, loss.precision), true)
        .to_kind(Kind::Float);
    let flat = pred.view([-1]);
    let p_a = flat.index_select(0, &input.index_a);
    let p_b = flat.index_select(0, &input.index_b);
    let rank = loss.pairwise.pairwise(&p_a, &p_b, &input.t);
    let total = match &input.teacher {
        Some(xt) => {
            let target = tch::no_grad(|| {
                nets.teacher
                    .forward_t(
                        &prepare_input(xt, loss.precision),
                        loss.teacher_norm == TeacherNorm::Batch,
                    )
                    .to_kind(Kind::Float)
            });
            let mse = pred.mse_loss(&target, Reduction::Mean);
            &rank * loss.alpha + mse * beta
        }
        None => &rank * loss.alpha,
    };
    let value = total.double_value(&[]);
    if !value.is_finite() {
        return value;
    }
    adam.backward_step(&total);
    if input.teacher.is_some() {
        let decay = if loss.ema_warmup {
            warmed_decay(decay, adam.step_count())
        } else {
            decay
        };
        ema_update(&nets.teacher_vs, &nets.student_vs, decay, loss.teacher_norm);
    }
    value
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn ramp_follows_the_reference_per_epoch() {
        // R = 10, beta_max = 10: e = 1 gives 10 exp(-5 * 0.81), e = 5 gives 10 exp(-1.25),
        // e = 10 ends the ramp at beta_max with decay 0.99, e = 11 is past it: 0.999.
        let (b1, d1) = ramp(1, 10, 10.0);
        assert!(close(b1, 10.0 * (-4.05f64).exp()), "{b1}");
        assert!(close(b1, 0.174_223_746_394_935_15), "{b1}");
        assert_eq!(d1, 0.99);
        let (b5, d5) = ramp(5, 10, 10.0);
        assert!(close(b5, 2.865_047_968_601_901), "{b5}");
        assert_eq!(d5, 0.99);
        assert_eq!(ramp(10, 10, 10.0), (10.0, 0.99));
        assert_eq!(ramp(11, 10, 10.0), (10.0, 0.999));
        // beta_max multiplies the ramp; no ramp at all is beta_max from epoch 1.
        assert!(close(ramp(5, 10, 2.0).0, 2.0 * (-1.25f64).exp()));
        assert_eq!(ramp(1, 0, 10.0), (10.0, 0.999));
    }

    #[test]
    fn ema_decay_warms_up_as_torch_ema() {
        // min(0.99, (1 + n) / (10 + n)): n = 0 -> 1/10, n = 1 -> 2/11, n = 100 -> 101/110.
        assert!(close(warmed_decay(0.99, 0), 0.1));
        assert!(close(warmed_decay(0.99, 1), 2.0 / 11.0));
        assert!(close(warmed_decay(0.99, 100), 101.0 / 110.0));
        assert!(close(warmed_decay(0.99, 100), 0.918_181_818_181_818_2));
        // Late updates use the decay itself.
        assert_eq!(warmed_decay(0.99, 10_000), 0.99);
        assert_eq!(warmed_decay(0.999, 10_000), 0.999);
    }

    #[test]
    fn ema_covers_parameters_only_under_batch_norm() {
        let s = nn::VarStore::new(Device::Cpu);
        let _w = s.root().ones("w", &[2]);
        let _stat = s.root().ones_no_train("running_mean", &[2]);
        let t = nn::VarStore::new(Device::Cpu);
        let _tw = t.root().zeros("w", &[2]);
        let _tstat = t.root().zeros_no_train("running_mean", &[2]);
        let read = |vs: &nn::VarStore, n: &str| vs.variables()[n].double_value(&[0]);
        ema_update(&t, &s, 0.9, TeacherNorm::Batch);
        assert!((read(&t, "w") - 0.1).abs() < 1e-6);
        assert_eq!(
            read(&t, "running_mean"),
            0.0,
            "the teacher keeps its own stats"
        );
        ema_update(&t, &s, 0.9, TeacherNorm::Running);
        assert!((read(&t, "w") - 0.19).abs() < 1e-6);
        assert!((read(&t, "running_mean") - 0.1).abs() < 1e-6);
    }
}
