//! A run's data: its label files loaded and resolved, the images decoded once, the validation
//! split, and the training items with the rebalanced order of an epoch (drawn once, at load).

use anyhow::{bail, Result};
use std::collections::HashMap;

use super::checkpoint::{self, LabelFile};
use super::config::TrainConfig;
use super::data::{self, ImageCache, ImageSplit, Item, Pair, RebalanceCounts, Rebalanced};
use super::seeds::{self, derive_seed};
use crate::labels::format::PairLabel;

pub struct Dataset {
    pub cache: ImageCache,
    pub train_items: Vec<Item>,
    /// `train_items` rebalanced as the reference does (whether or not the run rebalances).
    pub rebalanced: Rebalanced,
    pub val_pairs: Vec<Pair>,
    /// The label files and their hashes, for the sidecars (and the resume check).
    pub label_files: Vec<LabelFile>,
    pub val_files: Vec<LabelFile>,
}

impl Dataset {
    /// Loads the labels of `cfg`, decodes their images at `cfg.size` and splits off validation.
    /// `say` gets the start-up lines.
    pub fn prepare(cfg: &TrainConfig, say: &dyn Fn(String)) -> Result<Dataset> {
        let labels = data::load_label_files(&cfg.labels)?;
        let val_labels: Vec<PairLabel> = if cfg.val_labels.is_empty() {
            vec![]
        } else {
            data::load_label_files(&cfg.val_labels)?
        };
        let mut names = Vec::new();
        let mut index = HashMap::new();
        let train = data::resolve_pairs(&labels, &mut names, &mut index);
        let val = data::resolve_pairs(&val_labels, &mut names, &mut index);
        if train.is_empty() {
            bail!(
                "the label files hold no usable pairs (every answer is a skip, or they are empty): {}",
                cfg.labels
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let (intra, cross) = data::count_kinds(&labels);
        say(format!(
            "loading {} images at {} ({} labels: {intra} intra, {cross} cross)",
            names.len(),
            cfg.size,
            labels.len()
        ));
        let cache = ImageCache::load(&cfg.images, names, cfg.size)?;
        data::check_sizes(&cache, &train)?;
        data::check_sizes(&cache, &val)?;
        let mut train_pairs: Vec<Pair> = train.iter().map(|t| t.0).collect();
        let mut val_pairs: Vec<Pair> = val.iter().map(|t| t.0).collect();
        if cfg.val_labels.is_empty() && cfg.val_fraction > 0.0 {
            let split = data::split_by_image(
                &train_pairs,
                &cache.names,
                cfg.val_fraction,
                derive_seed(cfg.seed, &[seeds::SPLIT]),
            );
            for line in split_summary(&split, cfg.val_fraction) {
                say(line);
            }
            if !split.val_images.is_empty() && split.train.is_empty() {
                bail!(
                    "holding out {} of {} images for validation leaves no training labels (every label touches a held-out image): lower --val-fraction, or pass --val-labels",
                    split.val_images.len(),
                    split.images
                );
            }
            train_pairs = split.train;
            val_pairs = split.val;
        }
        let train_items = data::make_items(&train_pairs);
        let rebalanced = data::rebalance(&train_items, derive_seed(cfg.seed, &[seeds::REBALANCE]));
        Ok(Dataset {
            cache,
            train_items,
            rebalanced,
            val_pairs,
            label_files: checkpoint::hash_label_files(&cfg.labels)?,
            val_files: checkpoint::hash_label_files(&cfg.val_labels)?,
        })
    }

    /// One epoch's items before shuffling, as indices into `train_items`: each once, or with
    /// `rebalance` the minority class's items oversampled to the majority's count.
    pub fn epoch_items(&self, rebalance: bool) -> Vec<usize> {
        if rebalance {
            self.rebalanced.order.clone()
        } else {
            (0..self.train_items.len()).collect()
        }
    }

    /// Image pairs (items) by class before and after rebalancing; without `rebalance` the after
    /// counts are the before counts.
    pub fn rebalance_counts(&self, rebalance: bool) -> RebalanceCounts {
        let counts = self.rebalanced.counts;
        if rebalance {
            counts
        } else {
            RebalanceCounts {
                after: counts.before,
                ..counts
            }
        }
    }
}

/// The start-up lines about a `--val-fraction` split: what was held out, what was left out, and
/// a warning with what to do when validation came out empty.
pub fn split_summary(split: &ImageSplit, fraction: f64) -> Vec<String> {
    if split.val_images.is_empty() {
        return vec![format!(
            "warning: {} labeled image(s): too few to hold any out for validation (--val-fraction {fraction}); training without validation, `best` is the latest epoch. Label more images or pass --val-labels",
            split.images
        )];
    }
    let mut lines = vec![format!(
        "held out {} of {} images ({} labels) for validation (--val-fraction {fraction}); {} cross labels between held-out and training images left out of both",
        split.val_images.len(),
        split.images,
        split.val.len(),
        split.straddling
    )];
    if split.val.is_empty() {
        lines.push(format!(
            "warning: the {} held-out image(s) have no labels among themselves (intra pairs, or cross pairs between them), so there is nothing to validate on; training without validation, `best` is the latest epoch. Raise --val-fraction, plan intra pairs, or pass --val-labels",
            split.val_images.len()
        ));
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_summary_reports_dropped_labels_and_warns_when_empty() {
        let split = ImageSplit {
            train: vec![],
            val: vec![],
            val_images: vec![3],
            images: 6,
            straddling: 9,
        };
        let lines = split_summary(&split, 0.1);
        assert!(
            lines[0].contains("held out 1 of 6 images (0 labels)"),
            "{lines:?}"
        );
        assert!(lines[0].contains("9 cross labels"), "{lines:?}");
        assert!(
            lines[1].starts_with("warning:") && lines[1].contains("--val-labels"),
            "{lines:?}"
        );
        let none = ImageSplit {
            val_images: vec![],
            images: 1,
            ..split
        };
        let lines = split_summary(&none, 0.1);
        assert!(
            lines.len() == 1 && lines[0].starts_with("warning:"),
            "{lines:?}"
        );
    }
}
