//! The training loop: student (and teacher) networks, Adam with a step schedule, mean-teacher
//! consistency, per-epoch validation HDR, checkpoints, Ctrl-C and NaN handling.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tch::nn::{self, OptimizerConfig};
use tch::{Device, Kind, Reduction, Tensor};

use super::checkpoint::{self, LabelFile, Normalization, Sidecar};
use super::data::{self, Batch, ImageCache, Item, Pair, Size};
use super::infer;
use super::loss::{pairwise_loss, LossKind};
use super::model::{self, prepare_input, Precision, TravNet};
use crate::labels::format::PairLabel;
use crate::metrics::{self, HdrReport};

/// Everything a run needs; the CLI fills it from flags.
#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub images: PathBuf,
    pub labels: Vec<PathBuf>,
    pub val_labels: Vec<PathBuf>,
    /// Fraction of training items held out for validation when no `val_labels` are given.
    pub val_fraction: f64,
    pub out: PathBuf,
    pub resume: bool,
    pub init: Option<PathBuf>,
    pub loss: LossKind,
    pub margin: f64,
    pub mean_teacher: bool,
    pub alpha: f64,
    pub beta: f64,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub size: Size,
    pub seed: u64,
    pub device: Device,
    pub rebalance: bool,
    pub augment: bool,
    pub precision: Precision,
    /// Show progress bars (off in tests and when stderr is not a terminal: indicatif hides them).
    pub progress: bool,
}

impl TrainConfig {
    /// The paper's defaults for everything but the paths.
    pub fn new(images: PathBuf, labels: Vec<PathBuf>, out: PathBuf) -> TrainConfig {
        TrainConfig {
            images,
            labels,
            val_labels: vec![],
            val_fraction: 0.1,
            out,
            resume: false,
            init: None,
            loss: LossKind::Rizz,
            margin: 0.5,
            mean_teacher: true,
            alpha: 1.0,
            beta: 10.0,
            epochs: 30,
            batch: 8,
            lr: 1e-3,
            lr_step: 20,
            lr_gamma: 0.1,
            size: Size {
                height: 240,
                width: 424,
            },
            seed: 0,
            device: Device::Cpu,
            rebalance: true,
            augment: true,
            precision: Precision::Fp32,
            progress: true,
        }
    }
}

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
}

/// Mean-teacher consistency weight and EMA decay at fractional epoch `e` of `epochs`:
/// a Gaussian ramp-up over the first quarter, beta_max * exp(-5 (1 - e/R)^2), decay 0.99 during
/// the ramp and 0.999 after.
pub fn ramp(e: f64, epochs: usize, beta_max: f64) -> (f64, f64) {
    let r = (epochs as f64 / 4.0).max(1e-9);
    if e < r {
        let x = 1.0 - e / r;
        (beta_max * (-5.0 * x * x).exp(), 0.99)
    } else {
        (beta_max, 0.999)
    }
}

/// teacher = decay * teacher + (1 - decay) * student, over every floating-point variable
/// (weights and BatchNorm statistics); counters are copied.
pub fn ema_update(teacher: &nn::VarStore, student: &nn::VarStore, decay: f64) {
    let s = student.variables();
    tch::no_grad(|| {
        for (name, mut t) in teacher.variables() {
            let src = &s[&name];
            if t.is_floating_point() {
                t *= decay;
                t += src * (1.0 - decay);
            } else {
                t.copy_(src);
            }
        }
    });
}

/// The error for a non-finite loss.
pub fn non_finite_loss(value: f64, epoch: usize, step: usize, out: &Path) -> anyhow::Error {
    anyhow::anyhow!(
        "training loss became {} at epoch {epoch}, step {step}: the run diverged. Lower --lr (now too high for these labels) or check the labels; the last good checkpoint (if any) is in {}",
        if value.is_nan() { "NaN" } else { "infinite" },
        out.display()
    )
}

struct Dataset {
    cache: ImageCache,
    train_items: Vec<Item>,
    val_pairs: Vec<Pair>,
    label_files: Vec<LabelFile>,
    val_files: Vec<LabelFile>,
}

fn prepare(cfg: &TrainConfig, say: &dyn Fn(String)) -> Result<Dataset> {
    if cfg.labels.is_empty() {
        bail!("no --labels given: pass label shards, directories of shards or merged label files");
    }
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
    let train_pairs: Vec<Pair> = train.iter().map(|t| t.0).collect();
    let mut items = data::make_items(&train_pairs);
    let mut val_pairs: Vec<Pair> = val.iter().map(|t| t.0).collect();
    if cfg.val_labels.is_empty() && cfg.val_fraction > 0.0 && items.len() >= 2 {
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0005_EED0_F7A1);
        items.shuffle(&mut rng);
        let n_val =
            ((items.len() as f64 * cfg.val_fraction).round() as usize).clamp(1, items.len() - 1);
        for it in items.drain(..n_val) {
            val_pairs.extend(it.pairs);
        }
        say(format!(
            "held out {n_val} of {} image pairs ({} labels) for validation (--val-fraction {})",
            n_val + items.len(),
            val_pairs.len(),
            cfg.val_fraction
        ));
    }
    Ok(Dataset {
        cache,
        train_items: items,
        val_pairs,
        label_files: checkpoint::hash_label_files(&cfg.labels)?,
        val_files: checkpoint::hash_label_files(&cfg.val_labels)?,
    })
}

fn batch_tensors(b: &Batch, device: Device) -> (Tensor, Option<Tensor>, Tensor, Tensor, Tensor) {
    let shape = [
        b.images as i64,
        3,
        b.size.height as i64,
        b.size.width as i64,
    ];
    let x = Tensor::from_slice(&b.student).view(shape).to_device(device);
    let xt = b
        .teacher
        .as_ref()
        .map(|v| Tensor::from_slice(v).view(shape).to_device(device));
    let ia = Tensor::from_slice(&b.index_a).to_device(device);
    let ib = Tensor::from_slice(&b.index_b).to_device(device);
    let t = Tensor::from_slice(&b.t).to_device(device);
    (x, xt, ia, ib, t)
}

/// Trains per `cfg`. `stop` is raised by Ctrl-C: the run writes `last` and returns.
pub fn train(
    cfg: &TrainConfig,
    stop: Arc<AtomicBool>,
    say: &dyn Fn(String),
) -> Result<TrainSummary> {
    if cfg.epochs == 0 || cfg.batch == 0 {
        bail!("--epochs and --batch must be at least 1");
    }
    tch::manual_seed(cfg.seed as i64);
    let ds = prepare(cfg, say)?;
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;

    let mut student_vs = nn::VarStore::new(cfg.device);
    let student = TravNet::new(&student_vs.root());
    let teacher_vs = nn::VarStore::new(cfg.device);
    let teacher = TravNet::new(&teacher_vs.root());
    let mut first_epoch = 0;
    let mut best_hdr = f64::INFINITY;
    let last = cfg.out.join("last.safetensors");
    let last_student = cfg.out.join("last.student.safetensors");
    let best_path = cfg.out.join("best.safetensors");
    if cfg.resume {
        let side = checkpoint::read_sidecar(&last).with_context(|| {
            format!(
                "--resume {}: no last checkpoint to resume from",
                cfg.out.display()
            )
        })?;
        let student_file = if cfg.mean_teacher {
            &last_student
        } else {
            &last
        };
        student_vs
            .load(student_file)
            .with_context(|| format!("resuming from {}", student_file.display()))?;
        first_epoch = if side.interrupted {
            side.epoch.saturating_sub(1)
        } else {
            side.epoch
        };
        if let Ok(b) = checkpoint::read_sidecar(&best_path) {
            best_hdr = b
                .metrics
                .and_then(|m| m.table_i.all)
                .unwrap_or(f64::INFINITY);
        }
        say(format!(
            "resuming {} after epoch {first_epoch}",
            cfg.out.display()
        ));
    } else if let Some(init) = &cfg.init {
        let r = checkpoint::init_encoder(&mut student_vs, init)?;
        say(format!(
            "initialised {} tensors from {} ({} ignored)",
            r.loaded,
            init.display(),
            r.ignored.len()
        ));
    }
    let mut teacher_vs = teacher_vs;
    if cfg.resume && cfg.mean_teacher {
        teacher_vs
            .load(&last)
            .with_context(|| format!("resuming teacher from {}", last.display()))?;
    } else {
        teacher_vs.copy(&student_vs)?;
    }
    let mut opt = nn::Adam::default().build(&student_vs, cfg.lr)?;

    let repeats = if cfg.rebalance {
        data::rebalance_repeats(&ds.train_items)
    } else {
        vec![1; ds.train_items.len()]
    };
    let epoch_items: Vec<usize> = repeats
        .iter()
        .enumerate()
        .flat_map(|(i, &r)| std::iter::repeat_n(i, r))
        .collect();
    let steps_per_epoch = epoch_items.len().div_ceil(cfg.batch);
    say(format!(
        "training {} on {} image pairs ({} per epoch after rebalancing), {} steps per epoch, {} epochs, {}",
        if cfg.mean_teacher { "with mean teacher" } else { "without mean teacher (INIT)" },
        ds.train_items.len(),
        epoch_items.len(),
        steps_per_epoch,
        cfg.epochs,
        cfg.size
    ));

    let mut summary = TrainSummary {
        epochs_done: first_epoch,
        interrupted: false,
        best: None,
        last_loss: None,
        epoch_losses: vec![],
        images_per_second: vec![],
        best_path: best_path.clone(),
    };
    let sidecar =
        |epoch: usize, loss: Option<f64>, metrics: Option<HdrReport>, interrupted: bool| Sidecar {
            schema: checkpoint::SIDECAR_SCHEMA,
            kind: checkpoint::SIDECAR_KIND.into(),
            architecture: model::ARCHITECTURE.into(),
            size: cfg.size,
            normalization: Normalization::default(),
            variant: if cfg.mean_teacher {
                "mean-teacher"
            } else {
                "init"
            }
            .into(),
            loss: cfg.loss,
            labels: ds.label_files.clone(),
            val_labels: ds.val_files.clone(),
            epoch,
            epochs: cfg.epochs,
            seed: cfg.seed,
            train_loss: loss,
            metrics,
            interrupted,
            time: crate::labels::format::now_utc(),
        };
    let eval_vs = if cfg.mean_teacher {
        &teacher_vs
    } else {
        &student_vs
    };
    let eval_net = if cfg.mean_teacher { &teacher } else { &student };
    let save_last = |epoch: usize,
                     loss: Option<f64>,
                     metrics: Option<HdrReport>,
                     interrupted: bool|
     -> Result<()> {
        if cfg.mean_teacher {
            checkpoint::save_weights(&student_vs, &last_student)?;
        }
        checkpoint::save(eval_vs, &last, &sidecar(epoch, loss, metrics, interrupted))
    };

    for epoch in first_epoch..cfg.epochs {
        let lr = cfg.lr * cfg.lr_gamma.powi((epoch / cfg.lr_step.max(1)) as i32);
        opt.set_lr(lr);
        let mut order = epoch_items.clone();
        let mut rng =
            ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(1000).wrapping_add(epoch as u64));
        order.shuffle(&mut rng);
        let bar = if cfg.progress {
            ProgressBar::new(steps_per_epoch as u64)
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
        let started = Instant::now();
        let mut images_seen = 0usize;
        let mut loss_sum = 0.0;
        let mut steps_done = 0usize;
        // A producer thread augments the next batches while this one trains on the current.
        let result: Result<()> = std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::sync_channel::<Batch>(2);
            let cache = &ds.cache;
            let items = &ds.train_items;
            let order = &order;
            let stop_p = stop.clone();
            scope.spawn(move || {
                for (k, chunk) in order.chunks(cfg.batch).enumerate() {
                    if stop_p.load(Ordering::Relaxed) {
                        break;
                    }
                    let refs: Vec<&Item> = chunk.iter().map(|&i| &items[i]).collect();
                    let seed = cfg.seed
                        ^ ((epoch as u64) << 32)
                        ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                    let b = data::make_batch(cache, &refs, cfg.augment, cfg.mean_teacher, seed);
                    if tx.send(b).is_err() {
                        break;
                    }
                }
            });
            for (step, b) in rx.iter().enumerate() {
                let (x, xt, ia, ib, t) = batch_tensors(&b, cfg.device);
                let pred = student
                    .forward_t(&prepare_input(&x, cfg.precision), true)
                    .to_kind(Kind::Float);
                let flat = pred.view([-1]);
                let p_a = flat.index_select(0, &ia);
                let p_b = flat.index_select(0, &ib);
                let rank = pairwise_loss(cfg.loss, &p_a, &p_b, &t, cfg.margin);
                let e = epoch as f64 + step as f64 / steps_per_epoch as f64;
                let (beta, decay) = ramp(e, cfg.epochs, cfg.beta);
                let loss = match &xt {
                    Some(xt) => {
                        let target = tch::no_grad(|| {
                            teacher
                                .forward_t(&prepare_input(xt, cfg.precision), false)
                                .to_kind(Kind::Float)
                        });
                        let mse = pred.mse_loss(&target, Reduction::Mean);
                        &rank * cfg.alpha + mse * beta
                    }
                    None => &rank * cfg.alpha,
                };
                let value = loss.double_value(&[]);
                if !value.is_finite() {
                    return Err(non_finite_loss(value, epoch + 1, step + 1, &cfg.out));
                }
                opt.backward_step(&loss);
                if cfg.mean_teacher {
                    ema_update(&teacher_vs, &student_vs, decay);
                }
                loss_sum += value;
                steps_done += 1;
                images_seen += b.images;
                let rate = images_seen as f64 / started.elapsed().as_secs_f64().max(1e-9);
                bar.set_message(format!(
                    "loss {:.4} {rate:.1} img/s",
                    loss_sum / steps_done as f64
                ));
                bar.inc(1);
                if stop.load(Ordering::Relaxed) {
                    break;
                }
            }
            Ok(())
        });
        bar.finish_and_clear();
        let train_secs = started.elapsed().as_secs_f64();
        result?;
        let mean_loss = (steps_done > 0).then(|| loss_sum / steps_done as f64);
        summary.last_loss = mean_loss.or(summary.last_loss);
        if let Some(l) = mean_loss {
            summary.epoch_losses.push(l);
        }
        if stop.load(Ordering::Relaxed) {
            save_last(epoch + 1, mean_loss, None, true)?;
            say(format!(
                "interrupted in epoch {}: checkpoint written to {} (continue with --resume {})",
                epoch + 1,
                last.display(),
                cfg.out.display()
            ));
            summary.interrupted = true;
            return Ok(summary);
        }
        let metrics = if ds.val_pairs.is_empty() {
            None
        } else {
            let scored = infer::evaluate(eval_net, &ds.cache, &ds.val_pairs, cfg.device)?;
            Some(metrics::report(&scored))
        };
        let rate = images_seen as f64 / train_secs.max(1e-9);
        summary.images_per_second.push(rate);
        let hdr_text = match &metrics {
            Some(m) => format!(
                "val HDR {} (= {}, ≠ {}) at tau 0.25 on {} pairs",
                pct(m.table_i.all),
                pct(m.table_i.equal),
                pct(m.table_i.unequal),
                m.table_i.pairs
            ),
            None => "no validation pairs".into(),
        };
        say(format!(
            "epoch {}/{}: loss {:.4}, {rate:.1} img/s, lr {lr:.1e}, {hdr_text}",
            epoch + 1,
            cfg.epochs,
            mean_loss.unwrap_or(f64::NAN)
        ));
        save_last(epoch + 1, mean_loss, metrics.clone(), false)?;
        let hdr_now = metrics
            .as_ref()
            .and_then(|m| m.table_i.all)
            .unwrap_or(f64::INFINITY);
        // Without validation pairs the latest epoch counts as the best.
        if hdr_now <= best_hdr || metrics.is_none() {
            best_hdr = hdr_now;
            checkpoint::save(
                eval_vs,
                &best_path,
                &sidecar(epoch + 1, mean_loss, metrics.clone(), false),
            )?;
            summary.best = metrics;
        }
        summary.epochs_done = epoch + 1;
    }
    Ok(summary)
}

fn pct(r: Option<f64>) -> String {
    r.map_or("-".into(), |r| format!("{:.1}%", 100.0 * r))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_rises_to_beta_max_over_a_quarter() {
        let (b0, d0) = ramp(0.0, 40, 10.0);
        assert!((b0 - 10.0 * (-5f64).exp()).abs() < 1e-12);
        assert_eq!(d0, 0.99);
        let (b5, _) = ramp(5.0, 40, 10.0);
        assert!((b5 - 10.0 * (-1.25f64).exp()).abs() < 1e-12);
        assert_eq!(ramp(10.0, 40, 10.0), (10.0, 0.999));
        assert_eq!(ramp(30.0, 40, 10.0), (10.0, 0.999));
    }

    #[test]
    fn ema_moves_teacher_towards_student() {
        let s = nn::VarStore::new(Device::Cpu);
        let _a = s.root().ones("w", &[2]);
        let t = nn::VarStore::new(Device::Cpu);
        let _b = t.root().zeros("w", &[2]);
        ema_update(&t, &s, 0.9);
        let w = t.variables()["w"].double_value(&[0]);
        assert!((w - 0.1).abs() < 1e-6);
    }

    #[test]
    fn non_finite_loss_error_is_clear() {
        let e = non_finite_loss(f64::NAN, 2, 5, Path::new("runs/x")).to_string();
        assert!(
            e.contains("NaN")
                && e.contains("epoch 2")
                && e.contains("--lr")
                && e.contains("runs/x"),
            "{e}"
        );
    }
    #[test]
    fn tiny_run_lowers_loss_and_hdr_on_its_own_pairs() {
        use crate::labels::plan::PlanSettings;
        let dir = tempfile::tempdir().unwrap();
        let labels = dir.path().join("labels.json");
        let settings = PlanSettings {
            seed: 3,
            intra_per_image: 12,
            cross_per_image_pair: 6,
            bottom_bias: 0.5,
            ..Default::default()
        };
        let (images, _) = super::super::demo::make_labeled_set(
            &dir.path().join("set"),
            &labels,
            6,
            (48, 32),
            3,
            settings,
        )
        .unwrap();
        let mut cfg =
            TrainConfig::new(images.clone(), vec![labels.clone()], dir.path().join("run"));
        cfg.val_labels = vec![labels.clone()];
        cfg.size = Size {
            height: 32,
            width: 48,
        };
        cfg.epochs = 12;
        cfg.batch = 1;
        cfg.mean_teacher = false;
        cfg.augment = false;
        cfg.progress = false;
        cfg.seed = 5;
        let untrained = dir.path().join("untrained.safetensors");
        super::super::demo::save_untrained(&untrained, cfg.size, cfg.seed).unwrap();
        let summary = train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap();
        assert_eq!(summary.epochs_done, 12);
        let losses = &summary.epoch_losses;
        assert!(
            losses.last().unwrap() < &(losses[0] * 0.8),
            "loss did not fall: {losses:?}"
        );
        let reports = infer::eval_checkpoints(
            &[untrained, summary.best_path.clone()],
            &images,
            &[labels],
            Device::Cpu,
        )
        .unwrap();
        let before = reports[0].1.table_i.all.unwrap();
        let after = reports[1].1.table_i.all.unwrap();
        assert!(
            after < before - 0.05,
            "HDR {before} -> {after}, losses {losses:?}"
        );
    }

    #[test]
    fn diverging_run_stops_with_a_clear_error() {
        use crate::labels::plan::PlanSettings;
        let dir = tempfile::tempdir().unwrap();
        let labels = dir.path().join("labels.json");
        let settings = PlanSettings {
            seed: 1,
            intra_per_image: 4,
            ..Default::default()
        };
        let (images, _) = super::super::demo::make_labeled_set(
            &dir.path().join("set"),
            &labels,
            4,
            (48, 32),
            1,
            settings,
        )
        .unwrap();
        let mut cfg = TrainConfig::new(images, vec![labels], dir.path().join("run"));
        cfg.size = Size {
            height: 32,
            width: 48,
        };
        cfg.epochs = 5;
        cfg.batch = 1;
        cfg.val_fraction = 0.0;
        cfg.progress = false;
        // Adam moves every weight by about lr per step: 1e30 overflows float32 within a step or two.
        cfg.lr = 1e30;
        let err = train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {})
            .unwrap_err()
            .to_string();
        assert!(err.contains("training loss became"), "{err}");
        assert!(err.contains("--lr"), "{err}");
    }
}
