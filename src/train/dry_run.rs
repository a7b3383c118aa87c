//! `wrizz train --dry-run`: everything a run loads and checks, then its plan (image pairs before
//! and after rebalancing, labels by kind, steps, and the per-epoch schedules) without training.
//! `--task segment` has its own plan (`segment_plan`): images and masks, classes, split, steps
//! and learning rates.

use anyhow::Result;
use serde::Serialize;

use super::config::TrainConfig;
use super::dataset::Dataset;
use super::mean_teacher;
use super::segment::{self, SegmentTask};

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
    /// `--resize`: reference or bilinear.
    pub resize: String,
    /// Labels in the training files, by kind.
    pub labels_intra: usize,
    pub labels_cross: usize,
    /// Skips among the labels (recorded, never trained on).
    pub labels_skipped: usize,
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
    // What a run would start from, loaded as a run loads it (`--init` before the data).
    let mut opening = super::trainer::Opening::new(cfg, say)?;
    let ds = Dataset::prepare(cfg, say)?;
    let start = opening.position(cfg, &ds, say)?;
    drop(opening);
    let labels = super::data::load_label_files(&cfg.labels)?;
    let (labels_intra, labels_cross, labels_skipped) = super::data::count_kinds(&labels);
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
        resize: cfg.resize.to_string(),
        labels_intra,
        labels_cross,
        labels_skipped,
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
            "dry run: training {} for {} at {} ({} resize), batch {}\n",
            if self.mean_teacher {
                "with mean teacher"
            } else {
                "without mean teacher (INIT)"
            },
            crate::count(self.epochs, "epoch", "epochs"),
            self.size,
            self.resize,
            self.batch
        );
        out += &format!(
            "labels: {} intra, {} cross{}; {}\n",
            self.labels_intra,
            self.labels_cross,
            match self.labels_skipped {
                0 => String::new(),
                n => format!(" ({} left out)", crate::count(n, "skip", "skips")),
            },
            crate::count(self.val_pairs, "validation pair", "validation pairs")
        );
        out += &format!(
            "image pairs: {} ({} equal, {} unequal); after rebalancing {} per epoch ({} equal, {} unequal)\n",
            self.rows, self.rows_equal_before, self.rows_inequal_before, self.rows_after,
            self.rows_equal, self.rows_inequal
        );
        out += &position_text(self.first_epoch, self.first_epoch_steps_done, self.epochs);
        out += &format!("steps per epoch: {}\n", self.steps_per_epoch);
        let from = from_epoch(self.first_epoch);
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

/// Where a resumed run stands, as a line (none for a run starting at its beginning).
fn position_text(first_epoch: usize, steps_done: usize, epochs: usize) -> String {
    if first_epoch > epochs {
        format!(
            "nothing to train: the run has done {} (pass a larger --epochs to train more)\n",
            if epochs == 1 {
                "its 1 epoch".to_string()
            } else {
                format!("all {epochs} epochs")
            }
        )
    } else if first_epoch > 1 || steps_done > 0 {
        format!("resuming at epoch {first_epoch} of {epochs}, after step {steps_done} of it\n")
    } else {
        String::new()
    }
}

/// " from epoch E" after a schedule's name when it does not start at epoch 1.
fn from_epoch(first_epoch: usize) -> String {
    match first_epoch {
        1 => String::new(),
        e => format!(" from epoch {e}"),
    }
}

/// The plan of a segmentation run (`--task segment --dry-run`), as `--json` prints it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SegmentPlan {
    /// Always "segment".
    pub task: &'static str,
    /// The tier map's name, its number of tiers, its classes in head order and those of them
    /// that are ignored (no loss, never predicted).
    pub tier_map: String,
    pub tiers: u8,
    pub classes: Vec<String>,
    pub ignored_classes: Vec<String>,
    /// Images with their masks, and how they are split (the held-out block is the last in name
    /// order).
    pub images: usize,
    pub train_images: usize,
    pub val_images: usize,
    pub first_epoch: usize,
    pub first_epoch_steps_done: usize,
    pub epochs: usize,
    pub batch: usize,
    pub size: String,
    /// `--resize`: reference or bilinear.
    pub resize: String,
    pub augment: bool,
    pub steps_per_epoch: usize,
    /// Over epochs `first_epoch`..E.
    pub lr_by_epoch: Vec<f64>,
}

/// `plan` of a segmentation run: loads and checks the map, every image and mask, and what the
/// run would start from (`--init`, or the run `--resume` continues), as a run does.
pub fn segment_plan(
    cfg: &TrainConfig,
    task: &SegmentTask,
    say: &dyn Fn(String),
) -> Result<SegmentPlan> {
    let (run, _) = segment::prepare(cfg, task, say, true)?;
    let map = &run.map;
    let first_epoch = run.start.epoch + 1;
    Ok(SegmentPlan {
        task: segment::VARIANT,
        tier_map: map.name.clone(),
        tiers: map.tiers,
        classes: map.classes.iter().map(|c| c.name.clone()).collect(),
        ignored_classes: map
            .classes
            .iter()
            .filter(|c| c.tier.is_none())
            .map(|c| c.name.clone())
            .collect(),
        images: run.data.cache.names.len(),
        train_images: run.data.train.len(),
        val_images: run.data.val.len(),
        first_epoch,
        first_epoch_steps_done: run.start.steps_done,
        epochs: cfg.epochs,
        batch: cfg.batch,
        size: cfg.size.to_string(),
        resize: cfg.resize.to_string(),
        augment: cfg.augment,
        steps_per_epoch: run.data.train.len().div_ceil(cfg.batch),
        lr_by_epoch: (first_epoch..=cfg.epochs)
            .map(|e| cfg.lr_at(e - 1))
            .collect(),
    })
}

impl SegmentPlan {
    /// The plan as lines for a person.
    pub fn text(&self) -> String {
        let mut out = format!(
            "dry run: training segmentation for {} at {} ({} resize), batch {}{}\n",
            crate::count(self.epochs, "epoch", "epochs"),
            self.size,
            self.resize,
            self.batch,
            if self.augment {
                ""
            } else {
                ", no augmentation"
            }
        );
        out += &format!(
            "classes: {} of tier map {} ({}; {})\n",
            self.classes.len(),
            self.tier_map,
            crate::count(self.tiers as usize, "tier", "tiers"),
            if self.ignored_classes.is_empty() {
                "none ignored".to_string()
            } else {
                format!("ignored: {}", self.ignored_classes.join(", "))
            }
        );
        out += &format!(
            "images: {} with masks; {} for training, the last {} in name order held out for validation\n",
            self.images, self.train_images, self.val_images
        );
        out += &position_text(self.first_epoch, self.first_epoch_steps_done, self.epochs);
        out += &format!("steps per epoch: {}\n", self.steps_per_epoch);
        let lrs: Vec<String> = self
            .lr_by_epoch
            .iter()
            .map(|x| format!("{x:.1e}"))
            .collect();
        out += &format!(
            "lr by epoch{}: {}\n",
            from_epoch(self.first_epoch),
            lrs.join(" ")
        );
        out
    }
}
