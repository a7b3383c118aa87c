//! `wrizz train --task segment`: the paper's strongly supervised baseline, TravNet with a C-class
//! head (C = the tier map's classes) on per-pixel cross-entropy, ignored classes left out. Same
//! augmentation (flip and crop move the mask too), Adam with StepLR, progress bar, `best`/`last`
//! checkpoints and `--resume`; after each epoch the mean IoU on a held-out block of images.
//!
//! Its checkpoints are ordinary wrizz checkpoints whose sidecar has `variant: "segment"` and a
//! `segment` section (the map's name and class names, in head order), so `eval --tiers` knows
//! what it loads and `--init` of a W-RIZZ run takes everything but the head (the paper's PT).

use anyhow::{bail, Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tch::{nn, Device, Kind, Reduction, Tensor};

use super::adam::Adam;
use super::checkpoint::{self, Normalization, Position, ResumeInfo, SegmentInfo, Sidecar};
use super::config::TrainConfig;
use super::fold::FoldedNet;
use super::infer;
use super::model::{self, prepare_input, Precision, TravNet};
use super::run_dir::{
    adam_info, run_settings, RunDir, LEGACY_TIER_MAP_FILE, RESUME, TIER_MAP_FILE,
};
use super::seeds::{self, derive_seed};
use super::segment_data::{self, SegmentBatch, SegmentData, IGNORED, IGNORE_INDEX};
use crate::tiers::metrics::ConfusionMatrix;
use crate::tiers::{Encoding, TierMap, TierMapFile};

/// The sidecar's variant of a segmentation run.
pub const VARIANT: &str = "segment";

/// Where the masks are and how to read them.
#[derive(Clone, Debug)]
pub struct SegmentTask {
    pub masks: PathBuf,
    /// A tier map file or built-in name (`TierMap::open`).
    pub tiers: PathBuf,
}

/// How a run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentSummary {
    pub epochs_done: usize,
    pub interrupted: bool,
    pub epoch_losses: Vec<f64>,
    /// Validation mean IoU over classes after each epoch (when there are held-out images).
    pub val_miou: Vec<f64>,
    pub best_path: PathBuf,
}

/// Validation of one epoch: mean IoU over the classes and over the tiers.
#[derive(Clone, Copy, Debug, PartialEq)]
struct ValScore {
    miou: Option<f64>,
    tier_miou: Option<f64>,
}

/// Trains per `cfg` (its label fields unused) on `task`'s masks. `stop` (Ctrl-C) writes `last`.
pub fn train(
    cfg: &TrainConfig,
    task: &SegmentTask,
    stop: Arc<AtomicBool>,
    say: &dyn Fn(String),
) -> Result<SegmentSummary> {
    let (run, claim) = prepare(cfg, task, say, false)?;
    let Prepared {
        map,
        device,
        dir,
        data,
        vs,
        net,
        adam,
        start,
    } = run;
    let run = SegmentRun {
        cfg,
        map: &map,
        device,
        data,
        vs,
        net,
        dir,
    };
    let summary = run.train(adam, start, &stop, say);
    drop(claim);
    summary
}

/// What a segmentation run starts from: the map, its data, the network with the weights it
/// starts from (`--init`, or the run `--resume` continues) and where it stands.
pub(super) struct Prepared {
    pub map: TierMap,
    pub device: Device,
    pub dir: RunDir,
    pub data: SegmentData,
    pub vs: nn::VarStore,
    pub net: TravNet,
    pub adam: Adam,
    pub start: Position,
}

/// Everything a run loads and checks before its first step, in the order a run does it. A
/// `dry_run` claims and changes nothing in the run directory (and needs none: an empty `out`
/// skips its checks); otherwise the directory is claimed (the lock is returned, to hold while
/// training) and a new run's old files are removed.
pub(super) fn prepare(
    cfg: &TrainConfig,
    task: &SegmentTask,
    say: &dyn Fn(String),
    dry_run: bool,
) -> Result<(Prepared, Option<crate::fsio::DirLock>)> {
    cfg.check_numbers()?;
    if cfg.resume && cfg.init.is_some() {
        crate::bail_usage!(
            "--init is for a new run: --resume continues from the run's own weights; drop --init"
        );
    }
    let map = TierMap::open(&task.tiers)?;
    let map_file = tier_map_file(&task.tiers)?;
    let device = cfg.device.resolve()?;
    let dir = RunDir::new(&cfg.out);
    let resumed = if cfg.resume {
        Some(check_resume(cfg, &map, &map_file, &task.tiers, &dir)?)
    } else {
        if !(dry_run && cfg.out.as_os_str().is_empty()) {
            dir.check_fresh(cfg.overwrite)?;
        }
        None
    };
    let data = SegmentData::load(
        &cfg.images,
        &task.masks,
        &map,
        cfg.size,
        cfg.resize,
        cfg.val_fraction,
    )?;
    let sizes = (&data.cache.source_sizes, &data.cache.names);
    if let Some(line) = super::dataset::transposed_size_warning(cfg.size, sizes.0, sizes.1) {
        say(line);
    }
    say(format!(
        "loaded {} with masks at {} ({} of tier map {}); held out the last {} for validation",
        crate::count(data.cache.names.len(), "image", "images"),
        cfg.size,
        crate::count(map.classes.len(), "class", "classes"),
        map.name,
        data.val.len()
    ));
    let claim = if dry_run {
        None
    } else {
        let claim = dir.create(say)?;
        if !cfg.resume {
            super::trainer::say_removed(&dir, &dir.start_fresh(cfg.overwrite)?, say);
            let mut bytes = serde_json::to_vec_pretty(&map_file)?;
            bytes.push(b'\n');
            crate::fsio::write_atomic(&dir.root().join(TIER_MAP_FILE), &bytes)?;
        }
        Some(claim)
    };
    let rng = super::torch_rng::seeded(cfg.seed);
    let mut vs = nn::VarStore::new(device);
    let net = TravNet::with_classes(&vs.root(), map.classes.len() as i64);
    drop(rng);
    let mut adam = Adam::new(&vs, cfg.lr);
    let start = match &resumed {
        Some(side) => {
            let file = dir
                .root()
                .join(side.resume.as_ref().map_or(RESUME, |r| &r.file));
            let pos = checkpoint::load_resume(&file, &vs, None, &mut adam)?;
            say(format!(
                "resuming {} at epoch {}, step {}",
                dir.root().display(),
                pos.epoch + 1,
                pos.steps_done
            ));
            pos
        }
        None => {
            if let Some(init) = &cfg.init {
                let r = checkpoint::init_encoder(&mut vs, init)?;
                say(format!(
                    "initialised {} tensors from {} ({} ignored)",
                    r.loaded,
                    init.display(),
                    r.ignored.len()
                ));
            }
            Position {
                epoch: 0,
                steps_done: 0,
                loss_sum: 0.0,
                best_hdr: f64::INFINITY,
            }
        }
    };
    let prepared = Prepared {
        map,
        device,
        dir,
        data,
        vs,
        net,
        adam,
        start,
    };
    Ok((prepared, claim))
}

/// The map file `spec` names (`TierMap::open`'s file or built-in map), as written: `TierMap`
/// keeps no colours or indices by class, the file has them.
pub(crate) fn tier_map_file(spec: &Path) -> Result<TierMapFile> {
    let bytes = if spec.exists() {
        crate::fsio::read_named(spec)?
    } else {
        let name = spec.to_string_lossy();
        let Some((_, text)) = crate::tiers::BUILT_IN.iter().find(|(n, _)| *n == name) else {
            bail!("{}: no such tier map file", spec.display());
        };
        text.as_bytes().to_vec()
    };
    serde_json::from_slice(&bytes).with_context(|| format!("reading {}", spec.display()))
}

/// Reads the run's `last` sidecar and checks that the flags, and the map's content, repeat the
/// run's.
fn check_resume(
    cfg: &TrainConfig,
    map: &TierMap,
    map_file: &TierMapFile,
    spec: &Path,
    dir: &RunDir,
) -> Result<Sidecar> {
    let side = super::resume::read_last(dir)?;
    let Some(seg) = &side.segment else {
        bail!(
            "--resume {}: a W-RIZZ run, not a segmentation run (drop --task segment)",
            dir.root().display()
        );
    };
    let mut diffs = Vec::new();
    // A run before 2026-12-22 kept its copy as tiers.json (`LEGACY_TIER_MAP_FILE`).
    let kept = [TIER_MAP_FILE, LEGACY_TIER_MAP_FILE]
        .map(|f| dir.root().join(f))
        .into_iter()
        .find(|p| p.exists());
    let map_diffs = if let Some(kept) = &kept {
        let bytes = crate::fsio::read_named(kept)?;
        let run: TierMapFile = serde_json::from_slice(&bytes).with_context(|| {
            format!("reading {}, the run's copy of its tier map", kept.display())
        })?;
        map_differences(&run, map_file)
    } else {
        // A run from before the copy was kept: its sidecar has the class names alone.
        let mut d: Vec<String> =
            classes_differ(&seg.classes, &class_names(map), "the run's map", "the map")
                .into_iter()
                .collect();
        if seg.tier_map != map.name {
            d.push(format!(
                "its name is {} (the run's: {})",
                map.name, seg.tier_map
            ));
        }
        d
    };
    if !map_diffs.is_empty() {
        let source = match &kept {
            Some(kept) => kept.display().to_string(),
            None => "its sidecar".into(),
        };
        diffs.push(format!(
            "--tiers {}: not the map the run trained with ({source}): {}",
            spec.display(),
            map_diffs.join(", ")
        ));
    }
    if side.size != cfg.size {
        diffs.push(format!("--size: the run's is {}", side.size));
    }
    if side.seed != cfg.seed {
        diffs.push(format!("--seed: the run's is {}", side.seed));
    }
    if let Some(r) = &side.resume {
        let s = &r.settings;
        if (s.batch, s.augment) != (cfg.batch, cfg.augment) || s.val_fraction != cfg.val_fraction {
            diffs.push(format!(
                "--batch / --no-augment / --val-fraction: the run's are {}, {}, {}",
                s.batch, !s.augment, s.val_fraction
            ));
        }
    }
    if !diffs.is_empty() {
        bail!(
            "--resume {}: these flags differ from the run's: {}",
            dir.root().display(),
            diffs.join("; ")
        );
    }
    Ok(side)
}

/// How the class list `now` differs from `then` (names in head order), in words naming both
/// (`then_is`: "the run's map", "the model"); None when they are the same.
pub fn classes_differ(
    then: &[String],
    now: &[String],
    then_is: &str,
    now_is: &str,
) -> Option<String> {
    if then == now {
        return None;
    }
    let missing: Vec<&str> = then
        .iter()
        .filter(|c| !now.contains(c))
        .map(String::as_str)
        .collect();
    let added: Vec<&str> = now
        .iter()
        .filter(|c| !then.contains(c))
        .map(String::as_str)
        .collect();
    if missing.is_empty() && added.is_empty() {
        let (i, (a, b)) = then
            .iter()
            .zip(now)
            .enumerate()
            .find(|(_, (a, b))| a != b)
            .expect("lists of the same names that differ differ somewhere");
        return Some(format!(
            "the same classes in another order: class {} is \"{b}\" in {now_is}, \"{a}\" in {then_is}",
            i + 1
        ));
    }
    let mut parts = Vec::new();
    if !added.is_empty() {
        parts.push(format!(
            "{now_is} has classes {then_is} lacks: {}",
            added.join(", ")
        ));
    }
    if !missing.is_empty() {
        parts.push(format!(
            "{then_is} has classes {now_is} lacks: {}",
            missing.join(", ")
        ));
    }
    Some(parts.join("; "))
}

/// What differs between the map a run trained with and the one given now: the name, the encoding,
/// the number of tiers, the classes (names and their order, the head's), and each class's
/// colour or index, tier and ignore. Ranks (autolabel's only) and the description do not count.
pub fn map_differences(run: &TierMapFile, now: &TierMapFile) -> Vec<String> {
    let mut out = Vec::new();
    if run.name != now.name {
        out.push(format!(
            "its name is {} (the run's: {})",
            now.name, run.name
        ));
    }
    if run.encoding != now.encoding {
        out.push(format!(
            "its encoding is {} (the run's: {})",
            encoding_name(now.encoding),
            encoding_name(run.encoding)
        ));
    }
    if run.tiers != now.tiers {
        out.push(format!(
            "it has {} tiers (the run's: {})",
            now.tiers, run.tiers
        ));
    }
    let names = |f: &TierMapFile| f.classes.iter().map(|c| c.name.clone()).collect::<Vec<_>>();
    if let Some(d) = classes_differ(&names(run), &names(now), "the run's map", "the map") {
        out.push(d);
    }
    for c in &now.classes {
        let Some(r) = run.classes.iter().find(|r| r.name == c.name) else {
            continue;
        };
        let code = |c: &crate::tiers::ClassSpec| match (c.rgb, c.index) {
            (Some([r, g, b]), _) => format!("colour ({r}, {g}, {b})"),
            (None, Some(i)) => format!("index {i}"),
            (None, None) => "no colour or index".into(),
        };
        let tier = |c: &crate::tiers::ClassSpec| match (c.ignore, c.tier) {
            (true, _) => "ignored".to_string(),
            (false, Some(t)) => format!("tier {t}"),
            (false, None) => "no tier".into(),
        };
        for (now_is, then) in [(code(c), code(r)), (tier(c), tier(r))] {
            if now_is != then {
                out.push(format!(
                    "class \"{}\" is {now_is} (the run's: {then})",
                    c.name
                ));
            }
        }
    }
    out
}

fn encoding_name(e: Encoding) -> &'static str {
    match e {
        Encoding::Rgb => "rgb",
        Encoding::Index => "index",
    }
}

fn class_names(map: &TierMap) -> Vec<String> {
    map.classes.iter().map(|c| c.name.clone()).collect()
}

struct SegmentRun<'a> {
    cfg: &'a TrainConfig,
    map: &'a TierMap,
    device: Device,
    data: SegmentData,
    vs: nn::VarStore,
    net: TravNet,
    dir: RunDir,
}

impl SegmentRun<'_> {
    fn train(
        &self,
        mut adam: Adam,
        start: Position,
        stop: &AtomicBool,
        say: &dyn Fn(String),
    ) -> Result<SegmentSummary> {
        let cfg = self.cfg;
        let steps_per_epoch = self.data.train.len().div_ceil(cfg.batch);
        say(training_line(
            self.data.train.len(),
            steps_per_epoch,
            cfg.epochs,
            cfg.size,
        ));
        let mut summary = SegmentSummary {
            epochs_done: start.epoch,
            interrupted: false,
            epoch_losses: vec![],
            val_miou: vec![],
            best_path: self.dir.best(),
        };
        // Lower is better in `Position::best_hdr`: it holds minus the best validation mIoU.
        let mut best = start.best_hdr;
        for epoch in start.epoch..cfg.epochs {
            adam.lr = cfg.lr * cfg.lr_gamma.powi((epoch / cfg.lr_step.max(1)) as i32);
            let (skip, carried) = if epoch == start.epoch {
                (start.steps_done, start.loss_sum)
            } else {
                (0, 0.0)
            };
            let mut order = self.data.train.clone();
            let seed = derive_seed(cfg.seed, &[seeds::SHUFFLE, epoch as u64]);
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
            let bar = super::trainer::epoch_bar(cfg, epoch, steps_per_epoch, skip);
            let started = Instant::now();
            let (mut steps, mut loss_sum, mut images) = (skip, carried, 0usize);
            // A producer thread augments the next batches while this one trains on the current,
            // as the W-RIZZ loop does; batch k's draws depend on k alone, so resume is exact.
            let result: Result<()> = std::thread::scope(|scope| {
                let (tx, rx) = std::sync::mpsc::sync_channel::<SegmentBatch>(2);
                let (data, order) = (&self.data, &order[..]);
                scope.spawn(move || {
                    for (k, chunk) in order.chunks(cfg.batch).enumerate().skip(skip) {
                        // At least one step per start, as the W-RIZZ loop.
                        if stop.load(Ordering::Relaxed) && k > skip {
                            break;
                        }
                        let seed = derive_seed(cfg.seed, &[seeds::BATCH, epoch as u64, k as u64]);
                        let batch = segment_data::make_batch(data, chunk, cfg.augment, seed);
                        if tx.send(batch).is_err() {
                            break;
                        }
                    }
                });
                for batch in rx.iter() {
                    let value = self.step(&mut adam, &batch);
                    if !value.is_finite() {
                        let out = &cfg.out;
                        return Err(super::trainer::non_finite_loss(
                            value,
                            epoch + 1,
                            steps + 1,
                            out,
                        ));
                    }
                    (steps, loss_sum, images) =
                        (steps + 1, loss_sum + value, images + batch.images);
                    let rate = images as f64 / started.elapsed().as_secs_f64().max(1e-9);
                    bar.set_message(format!(
                        "loss {:.4} {rate:.1} img/s",
                        loss_sum / steps as f64
                    ));
                    bar.inc(1);
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                }
                Ok(())
            });
            result?;
            bar.finish_and_clear();
            let mean_loss = (steps > 0).then(|| loss_sum / steps as f64);
            if steps < steps_per_epoch {
                let pos = Position {
                    epoch,
                    steps_done: steps,
                    loss_sum,
                    best_hdr: best,
                };
                self.save_last(&adam, pos, mean_loss, None, true)?;
                say(format!(
                    "interrupted in epoch {} after step {steps} of {steps_per_epoch}: checkpoint written to {} (continue with --resume {})",
                    epoch + 1,
                    self.dir.last().display(),
                    cfg.out.display()
                ));
                summary.interrupted = true;
                return Ok(summary);
            }
            let rate = images as f64 / started.elapsed().as_secs_f64().max(1e-9);
            let score = self.validate()?;
            say(format!(
                "epoch {}/{}: loss {:.4}, {rate:.1} img/s, lr {:.1e}, {}",
                epoch + 1,
                cfg.epochs,
                mean_loss.unwrap_or(f64::NAN),
                adam.lr,
                val_text(score, self.data.val.len(), self.map)
            ));
            summary.epoch_losses.extend(mean_loss);
            summary.val_miou.extend(score.miou);
            let now = score.miou.map_or(f64::INFINITY, |m| -m);
            // Without held-out images the latest epoch counts as the best.
            if now <= best || score.miou.is_none() {
                best = now;
                let side = self.sidecar(epoch + 1, mean_loss, Some(score), false, None);
                self.dir.check_claimed()?;
                checkpoint::save(&self.vs, &self.dir.best(), &side)?;
            }
            let pos = Position {
                epoch: epoch + 1,
                steps_done: 0,
                loss_sum: 0.0,
                best_hdr: best,
            };
            self.save_last(&adam, pos, mean_loss, Some(score), false)?;
            summary.epochs_done = epoch + 1;
        }
        Ok(summary)
    }

    /// One step: cross-entropy over the batch's labeled pixels, then Adam. A non-finite loss is
    /// returned before any update.
    fn step(&self, adam: &mut Adam, b: &SegmentBatch) -> f64 {
        let (h, w) = (b.size.height as i64, b.size.width as i64);
        let x = Tensor::from_slice(&b.pixels)
            .view([b.images as i64, 3, h, w])
            .to_device(self.device);
        let target = Tensor::from_slice(&b.targets)
            .view([b.images as i64, h, w])
            .to_device(self.device);
        let logits = self
            .net
            .forward_t(&prepare_input(&x, self.cfg.precision), true)
            .to_kind(Kind::Float);
        let labeled = b.targets.iter().filter(|&&t| t != IGNORE_INDEX).count();
        // Summed and divided by hand: a batch whose pixels are all ignored gives 0, not NaN.
        let loss =
            logits.cross_entropy_loss::<Tensor>(&target, None, Reduction::Sum, IGNORE_INDEX, 0.0)
                / labeled.max(1) as f64;
        let value = loss.double_value(&[]);
        if value.is_finite() {
            adam.backward_step(&loss);
        }
        value
    }

    /// Mean IoU over classes and over tiers on the held-out images (eval mode, BatchNorm folded).
    fn validate(&self) -> Result<ValScore> {
        if self.data.val.is_empty() {
            return Ok(ValScore {
                miou: None,
                tier_miou: None,
            });
        }
        let folded = FoldedNet::new(&self.net, Precision::Fp32);
        let maps = infer::predict_cached(&folded, &self.data.cache, &self.data.val, self.device, 8);
        let classes = self.map.classes.len();
        let mut by_class = ConfusionMatrix::new(classes);
        let mut by_tier = ConfusionMatrix::new(self.map.tiers as usize);
        let tier = |c: u8| {
            if c == IGNORED {
                IGNORED
            } else {
                self.map.tier(c).unwrap_or(IGNORED)
            }
        };
        for (&i, scores) in self.data.val.iter().zip(&maps) {
            let predicted = argmax_classes(scores, classes, self.map);
            let truth = &self.data.targets[i];
            by_class.add_maps(&predicted, truth, IGNORED)?;
            let p: Vec<u8> = predicted.iter().map(|&c| tier(c)).collect();
            let t: Vec<u8> = truth.iter().map(|&c| tier(c)).collect();
            by_tier.add_maps(&p, &t, IGNORED)?;
        }
        Ok(ValScore {
            miou: by_class.metrics().miou,
            tier_miou: by_tier.metrics().miou,
        })
    }

    fn save_last(
        &self,
        adam: &Adam,
        pos: Position,
        loss: Option<f64>,
        score: Option<ValScore>,
        interrupted: bool,
    ) -> Result<()> {
        self.dir.check_claimed()?;
        let cfg = self.cfg;
        checkpoint::save_resume(&self.dir.resume_file(), &self.vs, None, adam, &pos)?;
        let info = ResumeInfo {
            file: RESUME.into(),
            optimizer: adam_info(cfg, adam),
            steps_done: pos.steps_done,
            settings: run_settings(cfg),
        };
        let epoch = if interrupted {
            pos.epoch + 1
        } else {
            pos.epoch
        };
        let side = self.sidecar(epoch, loss, score, interrupted, Some(info));
        checkpoint::save(&self.vs, &self.dir.last(), &side)
    }

    fn sidecar(
        &self,
        epoch: usize,
        loss: Option<f64>,
        score: Option<ValScore>,
        interrupted: bool,
        resume: Option<ResumeInfo>,
    ) -> Sidecar {
        let cfg = self.cfg;
        Sidecar {
            schema: checkpoint::SIDECAR_SCHEMA,
            kind: checkpoint::SIDECAR_KIND.into(),
            architecture: model::ARCHITECTURE.into(),
            size: cfg.size,
            resize: cfg.resize,
            normalization: Normalization::default(),
            variant: VARIANT.into(),
            // Unused by a segmentation run (its loss is cross-entropy); kept for the schema.
            loss: cfg.loss,
            labels: vec![],
            val_labels: vec![],
            epoch,
            epochs: cfg.epochs,
            seed: cfg.seed,
            train_loss: loss,
            metrics: None,
            interrupted,
            time: crate::labels::format::now_utc(),
            resume,
            segment: Some(SegmentInfo {
                tier_map: self.map.name.clone(),
                classes: class_names(self.map),
                val_miou: score.and_then(|s| s.miou),
                val_tier_miou: score.and_then(|s| s.tier_miou),
            }),
            best: None,
        }
    }
}

/// Per pixel, the class with the highest output among the map's classes that are not ignored
/// (an ignored class is never a prediction). `scores` is C x H x W, row-major: logits or their
/// sigmoid (the folded network's), which rank the same.
pub fn argmax_classes(scores: &[f32], classes: usize, map: &TierMap) -> Vec<u8> {
    let hw = scores.len() / classes;
    let usable: Vec<usize> = (0..classes)
        .filter(|&c| map.tier(c as u8).is_some())
        .collect();
    (0..hw)
        .map(|i| {
            let mut best = (usable[0], f32::NEG_INFINITY);
            for &c in &usable {
                let v = scores[c * hw + i];
                if v > best.1 {
                    best = (c, v);
                }
            }
            best.0 as u8
        })
        .collect()
}

/// The line a segmentation run starts training with.
fn training_line(
    images: usize,
    steps_per_epoch: usize,
    epochs: usize,
    size: super::config::Size,
) -> String {
    format!(
        "training segmentation on {}, {} per epoch, {}, {size}",
        crate::count(images, "image", "images"),
        crate::count(steps_per_epoch, "step", "steps"),
        crate::count(epochs, "epoch", "epochs"),
    )
}

fn val_text(score: ValScore, images: usize, map: &TierMap) -> String {
    let pct = |v: Option<f64>| v.map_or("-".into(), |v| format!("{:.1}%", 100.0 * v));
    match score.miou {
        Some(_) => format!(
            "val mIoU {} over classes, {} over the {} tiers, on {}",
            pct(score.miou),
            pct(score.tier_miou),
            map.name,
            crate::count(images, "image", "images")
        ),
        None => "no validation images".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::data::Size;
    use std::path::Path;

    #[test]
    fn a_tiny_run_learns_synth_masks_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let set = dir.path().join("synth");
        crate::synth::write_dataset(&set, 6, 48, 32, 3).unwrap();
        let mut cfg = TrainConfig::new(set.join("images"), vec![], dir.path().join("run"));
        cfg.size = Size {
            height: 32,
            width: 48,
        };
        cfg.epochs = 8;
        cfg.batch = 2;
        cfg.augment = false;
        cfg.progress = false;
        cfg.val_fraction = 0.2;
        cfg.seed = 4;
        let task = SegmentTask {
            masks: set.join("masks"),
            tiers: set.join(crate::synth::TIER_MAP_FILE),
        };
        // Stop after the first step: `last` is written mid-epoch and the run resumes from it.
        let stop = Arc::new(AtomicBool::new(true));
        let first = train(&cfg, &task, stop, &|_| {}).unwrap();
        assert!(first.interrupted);
        let side = checkpoint::read_sidecar(&cfg.out.join("last.safetensors")).unwrap();
        assert_eq!(side.variant, VARIANT);
        assert_eq!(side.resume.as_ref().unwrap().steps_done, 1);
        cfg.resume = true;
        let lines = std::sync::Mutex::new(Vec::new());
        let summary = train(&cfg, &task, Arc::new(AtomicBool::new(false)), &|l| {
            lines.lock().unwrap().push(l)
        })
        .unwrap();
        assert_eq!(summary.epochs_done, 8);
        let lines = lines.into_inner().unwrap();
        assert!(
            lines
                .iter()
                .any(|l| l.contains("resuming") && l.contains("step 1")),
            "{lines:?}"
        );
        assert!(lines.iter().any(|l| l.contains("val mIoU")), "{lines:?}");
        let losses = &summary.epoch_losses;
        assert!(
            losses.last().unwrap() < &(losses[0] * 0.8),
            "loss did not fall: {losses:?}"
        );
        let best = checkpoint::read_sidecar(&summary.best_path).unwrap();
        let seg = best.segment.expect("a segment section");
        let map = TierMap::open(&task.tiers).unwrap();
        assert_eq!(seg.classes, class_names(&map));
        assert!(seg.val_miou.is_some());
        // The head has one output per class, and loading gives it back.
        let loaded = checkpoint::load_any(&cfg.out, Device::Cpu).unwrap();
        assert_eq!(loaded.net.outputs(), map.classes.len() as i64);
        let err = checkpoint::load(&cfg.out, Device::Cpu)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("segmentation model"), "{err}");
        // A resume with another seed is refused, naming the flag.
        cfg.seed = 5;
        let err = train(&cfg, &task, Arc::new(AtomicBool::new(false)), &|_| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains("--seed"), "{err}");
    }

    #[test]
    fn one_image_or_step_is_counted_in_the_singular() {
        let size = Size {
            height: 32,
            width: 32,
        };
        let line = training_line(1, 1, 1, size);
        assert_eq!(
            line,
            "training segmentation on 1 image, 1 step per epoch, 1 epoch, 32x32"
        );
        assert!(training_line(2, 3, 4, size).contains("on 2 images, 3 steps per epoch, 4 epochs"));
        let map = TierMap::open(Path::new("rugd")).unwrap();
        let score = ValScore {
            miou: Some(0.5),
            tier_miou: Some(0.5),
        };
        let val = val_text(score, 1, &map);
        assert!(val.ends_with("on 1 image"), "{val}");
    }

    #[test]
    fn class_lists_differ_by_order_or_by_names() {
        let v = |s: &[&str]| s.iter().map(|c| c.to_string()).collect::<Vec<_>>();
        let run = v(&["sky", "grass", "bush"]);
        assert_eq!(classes_differ(&run, &run, "the run's map", "the map"), None);
        let d = classes_differ(&run, &v(&["sky", "bush", "grass"]), "then", "now").unwrap();
        assert_eq!(
            d,
            r#"the same classes in another order: class 2 is "bush" in now, "grass" in then"#
        );
        let d = classes_differ(&run, &v(&["sky", "grass", "rock"]), "then", "now").unwrap();
        assert_eq!(
            d,
            "now has classes then lacks: rock; then has classes now lacks: bush"
        );
    }

    #[test]
    fn argmax_skips_ignored_classes() {
        let text = r#"{"schema":1,"kind":"wrizz-tiers","name":"t","encoding":"index","tiers":2,
"classes":[{"name":"void","index":0,"ignore":true},{"name":"a","index":1,"tier":0},{"name":"b","index":2,"tier":1}]}"#;
        let map = TierMap::parse(Path::new("t.json"), text.as_bytes()).unwrap();
        // Two pixels, three classes: void is highest at both, then b at the first, a at the second.
        let scores = [9.0, 9.0, 0.1, 0.7, 0.5, 0.2];
        assert_eq!(argmax_classes(&scores, 3, &map), vec![2, 1]);
    }
}
