//! The training loop: epochs of shuffled, augmented batches through `mean_teacher::step`, a step
//! learning-rate schedule, validation HDR after each epoch, `best`/`last` checkpoints, and
//! stopping cleanly on Ctrl-C or a diverging loss.

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tch::Device;

use super::adam::Adam;
use super::augment::{self, Batch};
use super::checkpoint::{self, Position};
use super::config::TrainConfig;
use super::data::{ImageCache, Item};
use super::dataset::Dataset;
use super::fold::FoldedNet;
use super::infer;
use super::loss::LossConfig;
use super::mean_teacher::{self, Networks, StepInput, StepLoss};
use super::model::Precision;
use super::resume;
use super::run_dir::{RunDir, RunWriter};
use super::seeds::{self, derive_seed};
use super::stream::{self, Source};
use crate::metrics::{self, HdrReport, ScoredPair};

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainSummary {
    pub epochs_done: usize,
    pub interrupted: bool,
    pub best: Option<HdrReport>,
    pub last_loss: Option<f64>,
    /// Mean loss of each epoch, in order.
    pub epoch_losses: Vec<f64>,
    /// Training images per second of each epoch (the step loop, without validation).
    pub images_per_second: Vec<f64>,
    pub best_path: PathBuf,
    /// A resumed run that had already done the epochs asked for: nothing was trained.
    pub nothing_to_do: bool,
}

/// The error for a non-finite loss in the run writing to `out`.
pub fn non_finite_loss(value: f64, epoch: usize, step: usize, out: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "training loss became {} at epoch {epoch}, step {step}: the run diverged. Lower --lr (now too high for these labels) or check the labels; {}",
        if value.is_nan() { "NaN" } else { "infinite" },
        last_good(out)
    )
}

/// The error for weights (`names`) that became NaN or infinite in `epoch` (1-based).
pub fn non_finite_weights(names: &[String], epoch: usize, out: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "the model's weights became NaN or infinite in epoch {epoch} ({}): the run diverged, and this epoch was not saved. Lower --lr (now too high for these labels) or check the labels; {}",
        checkpoint::few_names(names),
        last_good(out)
    )
}

/// Where a failed run's last good checkpoint is, if it wrote one.
pub(super) fn last_good(out: &Path) -> String {
    let last = RunDir::new(out).last();
    if checkpoint::sidecar_path(&last).exists() {
        format!(
            "the last good checkpoint is {} (continue from it with --resume {})",
            last.display(),
            out.display()
        )
    } else {
        format!("no checkpoint was written to {}", out.display())
    }
}

/// Trains per `cfg`. `stop` is raised by Ctrl-C: the run writes `last` and returns.
pub fn train(
    cfg: &TrainConfig,
    stop: Arc<AtomicBool>,
    say: &dyn Fn(String),
) -> Result<TrainSummary> {
    train_observed(cfg, stop, say, &|_| {})
}

/// `train`, calling `after_step` with the number of steps this call has taken after each one
/// (before `stop` is looked at, so raising `stop` there ends the run at that exact step).
pub fn train_observed(
    cfg: &TrainConfig,
    stop: Arc<AtomicBool>,
    say: &dyn Fn(String),
    after_step: &dyn Fn(usize),
) -> Result<TrainSummary> {
    let mut run = Run::open(cfg, say)?;
    let mut summary = TrainSummary {
        epochs_done: run.start.epoch,
        interrupted: false,
        best: None,
        last_loss: None,
        epoch_losses: vec![],
        images_per_second: vec![],
        best_path: run.writer.dir.best(),
        nothing_to_do: run.start.epoch >= cfg.epochs,
    };
    let mut session_steps = 0usize;
    for epoch in run.start.epoch..cfg.epochs {
        let done = run.steps(epoch, &stop, &mut || {
            session_steps += 1;
            after_step(session_steps);
        })?;
        summary.last_loss = done.mean_loss().or(summary.last_loss);
        if stop.load(Ordering::Relaxed) && done.steps < run.steps_per_epoch {
            run.save_interrupted(epoch, &done, say)?;
            summary.interrupted = true;
            return Ok(summary);
        }
        run.finish_epoch(epoch, &done, &mut summary, say)?;
    }
    Ok(summary)
}

/// A run under way: its data, networks, optimizer and files, and where this call started it.
struct Run<'a> {
    cfg: &'a TrainConfig,
    /// Held for the whole run: no second trainer writes into this directory meanwhile.
    _claim: crate::fsio::DirLock,
    device: Device,
    ds: Dataset,
    nets: Networks,
    adam: Adam,
    writer: RunWriter<'a>,
    start: Position,
    /// One epoch's items before shuffling (with the rebalancing repeats).
    epoch_items: Vec<usize>,
    steps_per_epoch: usize,
    /// The best validation score so far, per `--best-by` (resume files call it best_hdr).
    best_score: f64,
}

/// The first steps of a run, shared with its dry run so that both load alike: the flags checked
/// (against the run to resume, too), the networks built on torch's seeded generator, and
/// `--init` read, all before the slow data, then the position to start from.
pub(super) struct Opening {
    pub device: Device,
    pub dir: RunDir,
    resumed: Option<checkpoint::Sidecar>,
    pub nets: Networks,
    pub adam: Adam,
    fresh: Option<Position>,
}

impl Opening {
    pub fn new(cfg: &TrainConfig, say: &dyn Fn(String)) -> Result<Opening> {
        cfg.check()?;
        let device = cfg.device.resolve()?;
        let dir = RunDir::new(&cfg.out);
        let resumed = resume::check(cfg, &dir)?;
        if !cfg.resume && !cfg.out.as_os_str().is_empty() {
            // Before the slow part; checked again under the claim, where the old run goes.
            dir.check_fresh(cfg.overwrite)?;
        }
        let rng = super::torch_rng::seeded(cfg.seed);
        let mut nets = Networks::new(device);
        drop(rng);
        let adam = Adam::new(&nets.student_vs, cfg.lr);
        // `--init` is read before the data and before the run directory is made: a bad file
        // fails fast and leaves nothing behind.
        let fresh = match &resumed {
            None => Some(start_fresh(cfg, &mut nets, say)?),
            Some(_) => None,
        };
        Ok(Opening {
            device,
            dir,
            resumed,
            nets,
            adam,
            fresh,
        })
    }

    /// Where the run starts: fresh, or the resumed run's weights, Adam state and position.
    pub fn position(
        &mut self,
        cfg: &TrainConfig,
        ds: &Dataset,
        say: &dyn Fn(String),
    ) -> Result<Position> {
        match (&self.resumed, self.fresh.take()) {
            (Some(side), _) => {
                let labels = (&ds.label_files[..], &ds.val_files[..]);
                let (nets, adam) = (&mut self.nets, &mut self.adam);
                resume::restore(side, cfg, &self.dir, labels, nets, adam, say)
            }
            (None, Some(start)) => Ok(start),
            (None, None) => unreachable!("a fresh run has its start"),
        }
    }
}

impl<'a> Run<'a> {
    /// Checks the flags (against the run to resume, too) before the slow part, then loads the
    /// data and builds or restores the networks and Adam.
    fn open(cfg: &'a TrainConfig, say: &dyn Fn(String)) -> Result<Run<'a>> {
        let mut opening = Opening::new(cfg, say)?;
        let ds = Dataset::prepare(cfg, say)?;
        let claim = opening.dir.create(say)?;
        if !cfg.resume {
            say_removed(&opening.dir, &opening.dir.start_fresh(cfg.overwrite)?, say);
        }
        let start = opening.position(cfg, &ds, say)?;
        let Opening {
            device,
            dir,
            nets,
            adam,
            ..
        } = opening;
        let epoch_items = ds.epoch_items(cfg.rebalance);
        let steps_per_epoch = epoch_items.len().div_ceil(cfg.batch);
        if start.epoch < cfg.epochs {
            say(format!(
                "training {} on {} ({} per epoch after rebalancing), {} per epoch, {}, {}",
                if cfg.mean_teacher {
                    "with mean teacher"
                } else {
                    "without mean teacher (INIT)"
                },
                crate::count(ds.train_items.len(), "image pair", "image pairs"),
                epoch_items.len(),
                crate::count(steps_per_epoch, "step", "steps"),
                crate::count(cfg.epochs, "epoch", "epochs"),
                cfg.size
            ));
        }
        let writer = RunWriter::new(dir, cfg, ds.label_files.clone(), ds.val_files.clone());
        Ok(Run {
            cfg,
            _claim: claim,
            device,
            ds,
            nets,
            adam,
            writer,
            best_score: start.best_hdr,
            start,
            epoch_items,
            steps_per_epoch,
        })
    }

    fn lr(&self, epoch: usize) -> f64 {
        self.cfg.lr_at(epoch)
    }

    /// The steps of `epoch` still to do, until its end or `stop`; `on_step` hears of each.
    fn steps(
        &mut self,
        epoch: usize,
        stop: &AtomicBool,
        on_step: &mut dyn FnMut(),
    ) -> Result<EpochDone> {
        // A resumed epoch skips the steps it had done and carries their loss.
        let (skip, carried_loss) = if epoch == self.start.epoch {
            let start = self.start;
            (start.steps_done.min(self.steps_per_epoch), start.loss_sum)
        } else {
            (0, 0.0)
        };
        self.adam.lr = self.lr(epoch);
        let run = EpochRun {
            cfg: self.cfg,
            device: self.device,
            ds: &self.ds,
            nets: &self.nets,
            epoch,
            order: shuffled(&self.epoch_items, self.cfg.seed, epoch),
            steps_per_epoch: self.steps_per_epoch,
            stop,
        };
        run.steps(&mut self.adam, skip, carried_loss, on_step)
    }

    /// An error, before anything is validated or saved, when a weight or BatchNorm statistic of
    /// the student or teacher became NaN or infinite in `epoch` (the loss can stay finite
    /// meanwhile: a saturated sigmoid hides them).
    fn check_finite(&self, epoch: usize) -> Result<()> {
        let mut bad = checkpoint::non_finite(&self.nets.student_vs);
        if self.cfg.mean_teacher {
            let teacher = checkpoint::non_finite(&self.nets.teacher_vs);
            bad.extend(teacher.into_iter().map(|n| format!("teacher {n}")));
        }
        if bad.is_empty() {
            return Ok(());
        }
        Err(non_finite_weights(&bad, epoch + 1, &self.cfg.out))
    }

    /// `last` for a run stopped inside `epoch`, and the line saying how to continue it.
    fn save_interrupted(&self, epoch: usize, done: &EpochDone, say: &dyn Fn(String)) -> Result<()> {
        self.check_finite(epoch)?;
        let pos = Position {
            epoch,
            steps_done: done.steps,
            loss_sum: done.loss_sum,
            best_hdr: self.best_score,
        };
        let w = &self.writer;
        w.save_last(&self.nets, &self.adam, pos, done.mean_loss(), None, true)?;
        say(format!(
            "interrupted in epoch {} after step {} of {}: checkpoint written to {} (continue with --resume {})",
            epoch + 1,
            done.steps,
            self.steps_per_epoch,
            w.dir.last().display(),
            self.cfg.out.display()
        ));
        Ok(())
    }

    /// After a whole epoch: validation, the epoch line, `best` if it is the best so far, `last`.
    fn finish_epoch(
        &mut self,
        epoch: usize,
        done: &EpochDone,
        summary: &mut TrainSummary,
        say: &dyn Fn(String),
    ) -> Result<()> {
        let mean_loss = done.mean_loss();
        self.check_finite(epoch)?;
        summary.epoch_losses.extend(mean_loss);
        let scored = validate(self.cfg, self.device, &self.ds, &self.nets)?;
        let metrics = scored.as_deref().map(metrics::report);
        let rate = done.images as f64 / done.seconds.max(1e-9);
        if done.images > 0 {
            summary.images_per_second.push(rate);
        }
        say(format!(
            "epoch {}/{}: loss {:.4}, {rate:.1} img/s, lr {:.1e}, {}",
            epoch + 1,
            self.cfg.epochs,
            mean_loss.unwrap_or(f64::NAN),
            self.lr(epoch),
            hdr_text(metrics.as_ref())
        ));
        // Without validation pairs the latest epoch counts as the best.
        let score = scored
            .as_ref()
            .map_or(f64::INFINITY, |v| self.cfg.best_by.score(v));
        let save = self.cfg.checkpoint_each_epoch || epoch + 1 == self.cfg.epochs;
        if metrics.is_none() || self.cfg.best_by.improves(score, self.best_score) {
            let why = self.cfg.best_by.choice(scored.as_deref(), self.best_score);
            self.best_score = score;
            // A validated best is saved when it happens: a later epoch can't bring it back.
            if save || metrics.is_some() {
                self.writer
                    .save_best(&self.nets, epoch + 1, mean_loss, metrics.clone(), why)?;
            }
            summary.best = metrics.clone();
        }
        let pos = Position {
            epoch: epoch + 1,
            steps_done: 0,
            loss_sum: 0.0,
            best_hdr: self.best_score,
        };
        if save {
            let (nets, adam) = (&self.nets, &self.adam);
            self.writer
                .save_last(nets, adam, pos, mean_loss, metrics, false)?;
        }
        summary.epochs_done = epoch + 1;
        Ok(())
    }
}

/// The line saying what `--overwrite` deleted, if anything.
pub(super) fn say_removed(dir: &RunDir, removed: &[&str], say: &dyn Fn(String)) {
    if !removed.is_empty() {
        say(format!(
            "--overwrite: removed the earlier run's {} from {}",
            removed.join(", "),
            dir.root().display()
        ));
    }
}

/// A new run: the encoder from `--init` if given, and the teacher a copy of the student.
pub(super) fn start_fresh(
    cfg: &TrainConfig,
    nets: &mut Networks,
    say: &dyn Fn(String),
) -> Result<Position> {
    if let Some(init) = &cfg.init {
        let r = checkpoint::init_encoder(&mut nets.student_vs, init)?;
        say(format!(
            "initialised {} from {} ({} ignored)",
            crate::count(r.loaded, "tensor", "tensors"),
            init.display(),
            r.ignored.len()
        ));
    }
    nets.copy_student_to_teacher()?;
    Ok(Position {
        epoch: 0,
        steps_done: 0,
        loss_sum: 0.0,
        best_hdr: f64::INFINITY,
    })
}

/// Epoch `epoch`'s order of `items`, shuffled by a seed of its own.
fn shuffled(items: &[usize], seed: u64, epoch: usize) -> Vec<usize> {
    let mut order = items.to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[seeds::SHUFFLE, epoch as u64]));
    order.shuffle(&mut rng);
    order
}

/// The validation pairs scored by the evaluated network, when there are any.
fn validate(
    cfg: &TrainConfig,
    device: Device,
    ds: &Dataset,
    nets: &Networks,
) -> Result<Option<Vec<ScoredPair>>> {
    if ds.val_pairs.is_empty() {
        return Ok(None);
    }
    let (_, net) = nets.evaluated(cfg.mean_teacher);
    // Scored as `wrizz eval` scores the saved checkpoint: BatchNorm folded, fp32 (and faster).
    let folded = FoldedNet::new(net, Precision::Fp32);
    Ok(Some(infer::evaluate(
        &folded,
        &ds.cache,
        &ds.val_pairs,
        device,
    )?))
}

fn hdr_text(metrics: Option<&HdrReport>) -> String {
    let pct = |r: Option<f64>| r.map_or("-".into(), |r| format!("{:.1}%", 100.0 * r));
    match metrics {
        Some(m) => format!(
            "val HDR {} (= {}, ≠ {}) at tau 0.25 on {}",
            pct(m.table_i.all),
            pct(m.table_i.equal),
            pct(m.table_i.unequal),
            crate::count(m.table_i.pairs, "pair", "pairs")
        ),
        None => "no validation pairs".into(),
    }
}

/// One epoch's steps: what they need.
struct EpochRun<'a> {
    cfg: &'a TrainConfig,
    device: Device,
    ds: &'a Dataset,
    nets: &'a Networks,
    epoch: usize,
    /// Item indices in this epoch's order; batches are its chunks.
    order: Vec<usize>,
    steps_per_epoch: usize,
    stop: &'a AtomicBool,
}

/// What an epoch's steps did. `steps` and `loss_sum` include those carried from before a resume.
struct EpochDone {
    steps: usize,
    loss_sum: f64,
    /// Images trained on in this call, and the seconds it took.
    images: usize,
    seconds: f64,
}

impl EpochDone {
    /// The epoch's mean loss so far (none before its first step).
    fn mean_loss(&self) -> Option<f64> {
        (self.steps > 0).then(|| self.loss_sum / self.steps as f64)
    }
}

impl EpochRun<'_> {
    /// Runs the epoch's steps from batch `skip` on, until the end or `stop`; `on_step` hears of
    /// each. A producer thread augments the next batches while this one trains on the current.
    fn steps(
        &self,
        adam: &mut Adam,
        skip: usize,
        carried_loss: f64,
        on_step: &mut dyn FnMut(),
    ) -> Result<EpochDone> {
        let (cfg, epoch) = (self.cfg, self.epoch);
        // Nothing in a step draws from torch's generator today; seeding it per epoch keeps a
        // resumed run on the same draws should something (dropout) start to.
        drop(super::torch_rng::seeded(derive_seed(
            cfg.seed,
            &[seeds::TORCH, epoch as u64],
        )));
        let loss = StepLoss {
            pairwise: LossConfig {
                kind: cfg.loss,
                margin: cfg.margin,
                snow_clamp: cfg.snow_clamp,
            },
            alpha: cfg.alpha,
            precision: cfg.precision,
            teacher_norm: cfg.teacher_norm,
            ema_warmup: cfg.ema_warmup,
        };
        let bar = self.progress_bar(skip);
        let started = Instant::now();
        let mut done = EpochDone {
            steps: skip,
            loss_sum: carried_loss,
            images: 0,
            seconds: 0.0,
        };
        let result: Result<()> = std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Batch>>(2);
            let (ds, order, stop) = (self.ds, &self.order[..], self.stop);
            scope.spawn(move || produce(cfg, ds, order, epoch, skip, stop, tx));
            for b in rx.iter() {
                let b = b?;
                let step = done.steps;
                let input = StepInput::from_batch(&b, self.device);
                let weights = mean_teacher::ramp(epoch + 1, cfg.ramp_epochs, cfg.beta);
                let value = mean_teacher::step(self.nets, adam, &input, &loss, weights);
                if !value.is_finite() {
                    return Err(non_finite_loss(value, epoch + 1, step + 1, &cfg.out));
                }
                done.loss_sum += value;
                done.steps += 1;
                done.images += b.images;
                let rate = done.images as f64 / started.elapsed().as_secs_f64().max(1e-9);
                let mean = done.loss_sum / done.steps as f64;
                bar.set_message(format!("loss {mean:.4} {rate:.1} img/s"));
                bar.inc(1);
                on_step();
                if self.stop.load(Ordering::Relaxed) {
                    break;
                }
            }
            Ok(())
        });
        bar.finish_and_clear();
        done.seconds = started.elapsed().as_secs_f64();
        result.map(|()| done)
    }

    fn progress_bar(&self, position: usize) -> ProgressBar {
        epoch_bar(self.cfg, self.epoch, self.steps_per_epoch, position)
    }
}

/// The bar of epoch `epoch` (0-based) of `steps` steps, at `position`; hidden without progress.
/// Shared by the W-RIZZ and segment loops.
pub(super) fn epoch_bar(
    cfg: &TrainConfig,
    epoch: usize,
    steps: usize,
    position: usize,
) -> ProgressBar {
    let bar = if cfg.progress {
        ProgressBar::new(steps as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "epoch {prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(format!("{}/{}", epoch + 1, cfg.epochs));
    bar.set_position(position as u64);
    bar
}

/// Sends the batches of epoch `epoch` (`order` chunked) from batch `skip` on, until the end,
/// `stop`, an error, or the receiver is gone. Streamed images are decoded on another thread
/// (and rayon's), `stream::DECODE_AHEAD` batches ahead.
fn produce(
    cfg: &TrainConfig,
    ds: &Dataset,
    order: &[usize],
    epoch: usize,
    skip: usize,
    stop: &AtomicBool,
    tx: std::sync::mpsc::SyncSender<Result<Batch>>,
) {
    let batches: Vec<&[usize]> = order.chunks(cfg.batch).skip(skip).collect();
    let make = |k: usize, cache: &ImageCache, items: &[&Item]| {
        let seed = derive_seed(cfg.seed, &[seeds::BATCH, epoch as u64, (skip + k) as u64]);
        augment::make_batch(cache, items, cfg.augment, cfg.mean_teacher, seed)
    };
    match &ds.source {
        Source::Cached => {
            for (k, chunk) in batches.iter().enumerate() {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                let items: Vec<&Item> = chunk.iter().map(|&i| &ds.train_items[i]).collect();
                if tx.send(Ok(make(k, &ds.cache, &items))).is_err() {
                    break;
                }
            }
        }
        Source::Streamed(paths) => std::thread::scope(|scope| {
            let (decoded_tx, decoded) = stream::queue();
            let items = &ds.train_items[..];
            let batches = &batches[..];
            scope.spawn(move || {
                stream::decode_batches(paths, &ds.cache, items, batches, stop, decoded_tx)
            });
            for (k, d) in decoded.into_iter().enumerate() {
                let batch = d.map(|d| make(k, &d.cache, &d.items.iter().collect::<Vec<_>>()));
                if tx.send(batch).is_err() {
                    break;
                }
            }
        }),
    }
}

#[cfg(test)]
mod tests;
