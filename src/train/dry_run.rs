//! `wrizz train --dry-run`: everything a run loads and checks, then its plan (image pairs before
//! and after rebalancing, labels by kind, steps, and the per-epoch schedules) without training.

use anyhow::Result;
use serde::Serialize;

use super::adam::Adam;
use super::config::TrainConfig;
use super::dataset::Dataset;
use super::mean_teacher::{self, Networks};
use super::resume;
use super::run_dir::RunDir;

/// The plan of a run, as `--dry-run --json` prints it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunPlan {
    pub mean_teacher: bool,
    /// The epoch (1-based) the run would start in: 1, or where `--resume` continues the run,
    /// and the steps of it already done. Above `epochs` when a resumed run has nothing left.
    pub first_epoch: usize,
    pub first_epoch_steps_done: usize,
    pub epochs: usize,
    pub batch: usize,
    pub size: String,
    /// Labels in the training files, by kind.
    pub labels_intra: usize,
    pub labels_cross: usize,
    pub val_pairs: usize,
    /// Image pairs (items) before rebalancing, and how many of them count as equal / unequal.
    pub rows: usize,
    pub rows_equal_before: usize,
    pub rows_inequal_before: usize,
    /// Image pairs of one epoch after rebalancing (repeats counted), equal / unequal.
    pub rows_after: usize,
    pub rows_equal: usize,
    pub rows_inequal: usize,
    pub steps_per_epoch: usize,
    /// Over epochs `first_epoch`..E: the consistency weight and EMA decay (empty without a mean teacher) and
    /// the learning rate.
    pub beta_by_epoch: Vec<f64>,
    pub ema_decay_by_epoch: Vec<f64>,
    pub lr_by_epoch: Vec<f64>,
}

/// Loads and checks what `cfg` would train on (labels, images, split) and what it would start
/// from (`--init`, or the run `--resume` continues, its flags included) and returns its plan,
/// from the epoch the run would start at.
pub fn plan(cfg: &TrainConfig, say: &dyn Fn(String)) -> Result<RunPlan> {
    cfg.check()?;
    let device = cfg.device.resolve()?;
    let dir = RunDir::new(&cfg.out);
    let resumed = resume::check(cfg, &dir)?;
    if !cfg.resume && !cfg.out.as_os_str().is_empty() {
        dir.check_fresh(cfg.overwrite)?;
    }
    // The weights a run would start from, loaded as it loads them (`--init` before the data).
    let rng = super::torch_rng::seeded(cfg.seed);
    let mut nets = Networks::new(device);
    drop(rng);
    let mut adam = Adam::new(&nets.student_vs, cfg.lr);
    let fresh = match &resumed {
        None => Some(super::trainer::start_fresh(cfg, &mut nets, say)?),
        Some(_) => None,
    };
    let ds = Dataset::prepare(cfg, say)?;
    let start = match (&resumed, fresh) {
        (Some(side), _) => {
            let labels = (&ds.label_files[..], &ds.val_files[..]);
            resume::restore(side, cfg, &dir, labels, &mut nets, &mut adam, say)?
        }
        (None, Some(start)) => start,
        (None, None) => unreachable!("a fresh run has its start"),
    };
    drop((nets, adam));
    let labels = super::data::load_label_files(&cfg.labels)?;
    let (labels_intra, labels_cross) = super::data::count_kinds(&labels);
    let epoch_items = ds.epoch_items(cfg.rebalance);
    let items = &ds.train_items;
    // The classes are rebalancing's own (`data::rebalance`), so the plan cannot disagree with it.
    let counts = ds.rebalance_counts(cfg.rebalance);
    let first_epoch = start.epoch + 1;
    let epochs = first_epoch..=cfg.epochs;
    let ramp = |e| mean_teacher::ramp(e, cfg.ramp_epochs, cfg.beta);
    let (beta_by_epoch, ema_decay_by_epoch) = if cfg.mean_teacher {
        epochs.clone().map(ramp).unzip()
    } else {
        (vec![], vec![])
    };
    Ok(RunPlan {
        mean_teacher: cfg.mean_teacher,
        first_epoch,
        first_epoch_steps_done: start.steps_done,
        epochs: cfg.epochs,
        batch: cfg.batch,
        size: cfg.size.to_string(),
        labels_intra,
        labels_cross,
        val_pairs: ds.val_pairs.len(),
        rows: items.len(),
        rows_equal_before: counts.before.equal,
        rows_inequal_before: counts.before.inequal,
        rows_after: epoch_items.len(),
        rows_equal: counts.after.equal,
        rows_inequal: counts.after.inequal,
        steps_per_epoch: epoch_items.len().div_ceil(cfg.batch),
        beta_by_epoch,
        ema_decay_by_epoch,
        lr_by_epoch: epochs.map(|e| cfg.lr_at(e - 1)).collect(),
    })
}

impl RunPlan {
    /// The plan as lines for a person.
    pub fn text(&self) -> String {
        let list = |v: &[f64], lr: bool| {
            v.iter()
                .map(|x| {
                    if lr {
                        format!("{x:.1e}")
                    } else {
                        format!("{x:.4}")
                    }
                })
                .collect::<Vec<_>>()
                .join(" ")
        };
        let mut out = format!(
            "dry run: training {} for {} at {}, batch {}\n",
            if self.mean_teacher {
                "with mean teacher"
            } else {
                "without mean teacher (INIT)"
            },
            super::count(self.epochs, "epoch", "epochs"),
            self.size,
            self.batch
        );
        out += &format!(
            "labels: {} intra, {} cross; {}\n",
            self.labels_intra,
            self.labels_cross,
            super::count(self.val_pairs, "validation pair", "validation pairs")
        );
        out += &format!(
            "image pairs: {} ({} equal, {} unequal); after rebalancing {} per epoch ({} equal, {} unequal)\n",
            self.rows, self.rows_equal_before, self.rows_inequal_before, self.rows_after,
            self.rows_equal, self.rows_inequal
        );
        if self.first_epoch > self.epochs {
            out += &format!(
                "nothing to train: the run has done {} (pass a larger --epochs to train more)\n",
                if self.epochs == 1 {
                    "its 1 epoch".to_string()
                } else {
                    format!("all {} epochs", self.epochs)
                }
            );
        } else if self.first_epoch > 1 || self.first_epoch_steps_done > 0 {
            out += &format!(
                "resuming at epoch {} of {}, after step {} of it\n",
                self.first_epoch, self.epochs, self.first_epoch_steps_done
            );
        }
        out += &format!("steps per epoch: {}\n", self.steps_per_epoch);
        let from = match self.first_epoch {
            1 => String::new(),
            e => format!(" from epoch {e}"),
        };
        if self.mean_teacher {
            out += &format!(
                "beta by epoch{from}: {}\n",
                list(&self.beta_by_epoch, false)
            );
            out += &format!(
                "EMA decay by epoch{from}: {}\n",
                list(&self.ema_decay_by_epoch, false)
            );
        }
        out += &format!("lr by epoch{from}: {}\n", list(&self.lr_by_epoch, true));
        out
    }
}
