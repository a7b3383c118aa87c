//! The bf16-vs-fp32 check behind `wrizz bench-train --compare-precision`: train the same
//! run (mean teacher unless turned off; same synthetic scenes, simulated labels and flags) in fp32
//! and in bf16 for one or more seeds, then score every run on many labels of held-out scenes.
//! With two or more fp32 seeds it applies issue 10's rule: bf16 may be the CPU default only if the
//! bf16 - fp32 difference of the seed means lies inside the fp32 seed-to-seed spread at every tau
//! (at 240x424 it was not, by a hair, so fp32 is: docs/benchmarks.md).
//!
//! Runs live in `OUT/run-<precision>-s<seed>` and are resumable: a rerun of the same command
//! scores finished runs without training them again and continues unfinished ones, so a study of
//! many hours can span sessions, and its runs can be trained by separate `wrizz train` processes
//! (`train_command` prints each one's command line).

use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;
use tch::{nn, Device};

use super::checkpoint;
use super::config::TrainConfig;
use super::data::{self, ImageCache, Pair, Size};
use super::model::{Precision, TravNet};
use super::resume;
use super::run_dir::RunDir;
use super::trainer;
use crate::labels::plan::PlanSettings;
use crate::metrics::HdrReport;

/// Sizes of the comparison (the CLI exposes them).
#[derive(Clone, Debug)]
pub struct CompareConfig {
    pub out: PathBuf,
    /// Network input size.
    pub size: Size,
    pub train_scenes: u64,
    pub val_scenes: u64,
    pub epochs: usize,
    /// Image pairs per step.
    pub batch: usize,
    /// Seed of the scenes and labels, and the first training seed.
    pub seed: u64,
    /// Training seeds per precision: `seed`, `seed + 1`, ...
    pub seeds: u64,
    /// With one seed: also train fp32 with `seed + 1`, for the seed-to-seed spread.
    pub noise_floor: bool,
    pub mean_teacher: bool,
    pub progress: bool,
    /// Runs trained at once, each by a `wrizz train` child process (`exe`) with an equal share
    /// of the threads; 1 trains them one after another in this process.
    pub jobs: usize,
    /// The wrizz binary the children run (the CLI passes its own).
    pub exe: Option<PathBuf>,
    /// Only say where each run stands and score the finished ones, from the scenes and labels
    /// already in `out`: nothing is trained or written, so it is safe beside a running
    /// comparison.
    pub status_only: bool,
}

impl CompareConfig {
    pub fn new(out: PathBuf) -> CompareConfig {
        CompareConfig {
            out,
            size: Size {
                height: 64,
                width: 112,
            },
            train_scenes: 160,
            val_scenes: 64,
            epochs: 15,
            batch: 4,
            seed: 0,
            seeds: 1,
            noise_floor: false,
            mean_teacher: true,
            progress: false,
            jobs: 1,
            exe: None,
            status_only: false,
        }
    }

    /// Scenes are rendered at twice the network size, as photos are larger than the input.
    fn scene_size(&self) -> (u32, u32) {
        (self.size.width * 2, self.size.height * 2)
    }

    /// The runs, in training order: fp32 and bf16 for each seed, then the noise-floor run.
    pub fn runs(&self) -> Vec<(Precision, u64)> {
        let mut runs: Vec<(Precision, u64)> = (self.seed..self.seed + self.seeds.max(1))
            .flat_map(|s| [(Precision::Fp32, s), (Precision::Bf16, s)])
            .collect();
        if self.noise_floor && self.seeds <= 1 {
            runs.push((Precision::Fp32, self.seed + 1));
        }
        runs
    }

    pub fn run_dir(&self, precision: Precision, seed: u64) -> PathBuf {
        self.out.join(format!("run-{}-s{seed}", precision.name()))
    }

    fn train_images(&self) -> PathBuf {
        self.out.join("scenes/train/images")
    }

    fn train_labels(&self) -> PathBuf {
        self.out.join("labels/train.labels.json")
    }

    /// The training settings of one run; `train_command` gives the same as `wrizz train` flags.
    pub fn train_config(&self, precision: Precision, seed: u64) -> TrainConfig {
        let mut tc = TrainConfig::new(
            self.train_images(),
            vec![self.train_labels()],
            self.run_dir(precision, seed),
        );
        tc.size = self.size;
        tc.epochs = self.epochs;
        tc.batch = self.batch;
        tc.lr_step = (self.epochs * 2 / 3).max(1);
        tc.mean_teacher = self.mean_teacher;
        tc.seed = seed;
        tc.precision = precision;
        tc.progress = self.progress;
        // Validation happens afterwards on the held-out scenes; the last epoch is the model.
        tc.val_fraction = 0.0;
        // A fresh run (one without `last`, killed before its first checkpoint, say) starts
        // over in its folder; a run to continue gets `resume` instead (`train_args`).
        tc.overwrite = true;
        tc
    }

    /// `wrizz train`'s arguments (after the subcommand) for one run: exactly `train_config`'s
    /// settings, continuing the run in its directory with `resume`.
    pub fn train_args(&self, precision: Precision, seed: u64, resume: bool) -> Vec<String> {
        let tc = self.train_config(precision, seed);
        let mut args: Vec<String> = vec![
            "--images".into(),
            tc.images.display().to_string(),
            "--labels".into(),
            tc.labels[0].display().to_string(),
            (if resume { "--resume" } else { "--out" }).into(),
            tc.out.display().to_string(),
        ];
        for (flag, value) in [
            ("--size", tc.size.to_string()),
            ("--epochs", tc.epochs.to_string()),
            ("--batch", tc.batch.to_string()),
            ("--lr-step", tc.lr_step.to_string()),
            ("--seed", tc.seed.to_string()),
            ("--precision", precision.name().to_string()),
            ("--val-fraction", "0".to_string()),
        ] {
            args.extend([flag.to_string(), value]);
        }
        if !tc.mean_teacher {
            args.push("--no-mean-teacher".into());
        }
        if !resume {
            args.push("--overwrite".into());
        }
        args
    }

    /// One run as a `wrizz train` command line, to train runs in other processes (rerunning
    /// the comparison then scores them).
    pub fn train_command(&self, precision: Precision, seed: u64, resume: bool) -> String {
        format!(
            "wrizz train {}",
            self.train_args(precision, seed, resume).join(" ")
        )
    }
}

/// One training run and its held-out scores.
#[derive(Clone, Debug, Serialize)]
pub struct RunResult {
    pub name: String,
    pub precision: &'static str,
    pub seed: u64,
    /// The mean teacher (the saved model), when the run has one.
    pub teacher: Option<HdrReport>,
    pub student: HdrReport,
    /// Time and median images/s of the epochs this process trained; none when it found the run
    /// already trained.
    pub train_seconds: Option<f64>,
    pub images_per_second: Option<f64>,
}

/// What the comparison measured.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    pub train_labels: usize,
    pub val_labels: usize,
    pub runs: Vec<RunResult>,
}

/// Which network of a run is scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Teacher,
    Student,
}

impl Role {
    fn name(self) -> &'static str {
        match self {
            Role::Teacher => "teacher",
            Role::Student => "student",
        }
    }

    /// HDR at tau 0.1 / 0.25 / 0.5 of this role in `run` (the student when there is no teacher).
    fn hdr(self, run: &RunResult) -> Vec<f64> {
        match (self, &run.teacher) {
            (Role::Teacher, Some(t)) => table_ii(t),
            _ => table_ii(&run.student),
        }
    }
}

/// bf16 against fp32 over seeds at tau 0.1 / 0.25 / 0.5 (issue 10's rule for the CPU default).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SeedVerdict {
    pub role: Role,
    pub fp32_seeds: usize,
    pub bf16_seeds: usize,
    pub fp32_mean: Vec<f64>,
    pub bf16_mean: Vec<f64>,
    /// bf16 mean - fp32 mean.
    pub difference: Vec<f64>,
    /// Largest - smallest fp32 HDR over its seeds.
    pub fp32_spread: Vec<f64>,
    /// |difference| <= spread, per tau.
    pub inside: Vec<bool>,
}

impl SeedVerdict {
    /// None without two fp32 runs and one bf16 run: there is no spread to compare with.
    pub fn of(runs: &[RunResult], role: Role) -> Option<SeedVerdict> {
        let of = |p: Precision| -> Vec<Vec<f64>> {
            runs.iter()
                .filter(|r| r.precision == p.name())
                .map(|r| role.hdr(r))
                .collect()
        };
        let (fp32, bf16) = (of(Precision::Fp32), of(Precision::Bf16));
        if fp32.len() < 2 || bf16.is_empty() {
            return None;
        }
        let taus = fp32[0].len();
        let mean = |v: &[Vec<f64>], t: usize| v.iter().map(|x| x[t]).sum::<f64>() / v.len() as f64;
        let spread = |t: usize| {
            let xs = fp32.iter().map(|x| x[t]);
            xs.clone().fold(f64::MIN, f64::max) - xs.fold(f64::MAX, f64::min)
        };
        let fp32_mean: Vec<f64> = (0..taus).map(|t| mean(&fp32, t)).collect();
        let bf16_mean: Vec<f64> = (0..taus).map(|t| mean(&bf16, t)).collect();
        let difference: Vec<f64> = (0..taus).map(|t| bf16_mean[t] - fp32_mean[t]).collect();
        let fp32_spread: Vec<f64> = (0..taus).map(spread).collect();
        let inside = (0..taus)
            .map(|t| difference[t].abs() <= fp32_spread[t])
            .collect();
        Some(SeedVerdict {
            role,
            fp32_seeds: fp32.len(),
            bf16_seeds: bf16.len(),
            fp32_mean,
            bf16_mean,
            difference,
            fp32_spread,
            inside,
        })
    }

    /// Issue 10's rule: bf16 may be the CPU default only inside the spread at every tau.
    pub fn bf16_may_be_default(&self) -> bool {
        self.inside.iter().all(|&i| i)
    }
}

/// Scores a weights file on the held-out pairs as `wrizz eval` does: BatchNorm folded, fp32.
fn score_weights(weights: &Path, cache: &ImageCache, pairs: &[Pair]) -> Result<HdrReport> {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::new(&vs.root());
    vs.load(weights)
        .with_context(|| format!("loading {}", weights.display()))?;
    let folded = super::fold::FoldedNet::new(&net, Precision::Fp32);
    let scored = super::infer::evaluate(&folded, cache, pairs, Device::Cpu)?;
    Ok(crate::metrics::report(&scored))
}

/// How far a run directory is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Progress {
    Fresh,
    Unfinished,
    Finished,
}

/// Where the run `tc` stands in its directory. A run there with other flags or another
/// precision is an error rather than a result of the wrong run.
fn progress(tc: &TrainConfig) -> Result<Progress> {
    let last = RunDir::new(&tc.out).last();
    if !checkpoint::sidecar_path(&last).exists() {
        return Ok(Progress::Fresh);
    }
    let side = checkpoint::read_sidecar(&last)?;
    let mut diffs = resume::mismatches(&side, tc);
    let recorded = side.resume.as_ref().map(|r| r.settings.precision.as_str());
    if recorded != Some(tc.precision.name()) {
        diffs.push(format!(
            "--precision {} (the run: {})",
            tc.precision.name(),
            recorded.unwrap_or("unknown")
        ));
    }
    if !diffs.is_empty() {
        bail!(
            "{} holds a run with other settings: {}. Use another --out for this comparison",
            tc.out.display(),
            diffs.join("; ")
        );
    }
    let steps_done = side.resume.as_ref().map_or(0, |r| r.steps_done);
    Ok(
        if side.epoch >= tc.epochs && steps_done == 0 && !side.interrupted {
            Progress::Finished
        } else {
            Progress::Unfinished
        },
    )
}

/// How far an unfinished run has come, for `status_only`.
fn standing(tc: &TrainConfig, state: Progress) -> Result<String> {
    if state == Progress::Fresh {
        return Ok("not started".into());
    }
    let side = checkpoint::read_sidecar(&RunDir::new(&tc.out).last())?;
    let steps = side.resume.as_ref().map_or(0, |r| r.steps_done);
    // An interrupted run's sidecar names the epoch it was in, an epoch-end one the epoch done.
    let done = if side.interrupted {
        side.epoch.saturating_sub(1)
    } else {
        side.epoch
    };
    Ok(format!(
        "{done} of {} epochs done{}, checkpoint in {}",
        tc.epochs,
        if side.interrupted {
            format!(", stopped after step {steps} of epoch {}", done + 1)
        } else {
            String::new()
        },
        tc.out.display()
    ))
}

pub fn run(cfg: &CompareConfig, stop: Arc<AtomicBool>, say: &dyn Fn(String)) -> Result<Comparison> {
    let out = &cfg.out;
    // A second comparison here would rewrite the scenes under the first one's training runs and
    // race it for their checkpoints; `--status` only reads, so it needs no claim.
    let _claim = if cfg.status_only {
        None
    } else {
        Some(crate::fsio::lock_dir(
            out,
            "wrizz bench-train --compare-precision",
        )?)
    };
    // Training labels as in the demo; validation scenes get many more pairs, so that one label
    // moves HDR by well under 0.001 and the comparison is not decided by a handful of pairs.
    let train_settings = PlanSettings {
        seed: cfg.seed,
        intra_per_image: 12,
        cross_per_image_pair: 6,
        min_separation: 0.05,
        bottom_bias: 0.5,
        overlap: 0.0,
        repeat: 0.0,
    };
    let val_settings = PlanSettings {
        seed: cfg.seed + 1,
        intra_per_image: 24,
        ..train_settings.clone()
    };
    let val_labels = out.join("labels/val.labels.json");
    let (train_set, val_images, val_set) = if cfg.status_only {
        // Read, never rewrite: training children may be loading these files right now.
        let read = |path: &Path| {
            crate::labels::files::read_labels_file(path).with_context(|| {
                format!(
                    "{} holds no comparison yet; run the same command without --status to start it",
                    out.display()
                )
            })
        };
        (
            read(&cfg.train_labels())?,
            out.join("scenes/val/images"),
            read(&val_labels)?,
        )
    } else {
        say(format!(
            "synthesising {} training and {} held-out scenes ({}x{}) and labeling them with the simulated annotator",
            cfg.train_scenes,
            cfg.val_scenes,
            cfg.scene_size().0,
            cfg.scene_size().1
        ));
        // Deterministic in the seed, so a rerun writes the very scenes and labels its runs saw.
        let (_, train_set) = super::demo::make_labeled_set(
            &out.join("scenes/train"),
            &cfg.train_labels(),
            cfg.train_scenes,
            cfg.scene_size(),
            cfg.seed,
            train_settings,
        )?;
        let (val_images, val_set) = super::demo::make_labeled_set(
            &out.join("scenes/val"),
            &val_labels,
            cfg.val_scenes,
            cfg.scene_size(),
            cfg.seed.wrapping_add(1_000_003),
            val_settings,
        )?;
        (train_set, val_images, val_set)
    };
    let mut names = Vec::new();
    let mut index = std::collections::HashMap::new();
    let resolved = data::resolve_pairs(&val_set, &mut names, &mut index);
    let val_pairs: Vec<Pair> = resolved.iter().map(|r| r.0).collect();
    // Resized as the runs it trains resize (TrainConfig's default).
    let val_cache = ImageCache::load(&val_images, names, cfg.size, Default::default())?;
    data::check_sizes(&val_cache, &resolved, &val_images)?;
    say(format!(
        "{} training labels, {} held-out labels",
        train_set.len(),
        val_pairs.len()
    ));

    let trained_apart = if cfg.jobs > 1 && !cfg.status_only {
        train_in_children(cfg, &stop, say)?
    } else {
        Default::default()
    };
    let mut runs = Vec::new();
    for (precision, seed) in cfg.runs() {
        let name = format!("{} seed {seed}", precision.name());
        let mut tc = cfg.train_config(precision, seed);
        let state = progress(&tc)?;
        if cfg.status_only && state != Progress::Finished {
            say(format!("{name}: {}", standing(&tc, state)?));
            continue;
        }
        let (mut train_seconds, mut images_per_second) = (None, None);
        if let Some(&seconds) = trained_apart.get(&(precision, seed)) {
            if state != Progress::Finished {
                bail!("{name} stopped before its last epoch (see its log in {}); rerun the same command to continue", out.display());
            }
            train_seconds = Some(seconds);
        } else if state == Progress::Finished {
            say(format!(
                "{name}: already trained in {}, scoring it",
                tc.out.display()
            ));
        } else {
            tc.resume = state == Progress::Unfinished;
            tc.overwrite = !tc.resume;
            say(format!(
                "{} {name} (the same as: {})",
                if tc.resume { "continuing" } else { "training" },
                cfg.train_command(precision, seed, tc.resume)
            ));
            let started = Instant::now();
            let s = trainer::train(&tc, stop.clone(), &|m| say(format!("  {m}")))?;
            if s.interrupted {
                bail!("interrupted while training {name}; rerun the same command to continue");
            }
            train_seconds = Some(started.elapsed().as_secs_f64());
            let mut v = s.images_per_second.clone();
            v.sort_by(f64::total_cmp);
            images_per_second = v.get(v.len() / 2).copied();
        }
        let files = RunDir::new(&tc.out);
        let score = |w: PathBuf| score_weights(&w, &val_cache, &val_pairs);
        let (teacher, student) = if cfg.mean_teacher {
            (Some(score(files.last())?), score(files.last_student())?)
        } else {
            (None, score(files.last())?)
        };
        let at = |r: &HdrReport| r.table_i.all.unwrap_or(f64::NAN);
        say(format!(
            "  {name}: held-out HDR at tau 0.25: {}student {:.4}{}",
            teacher
                .as_ref()
                .map_or(String::new(), |t| format!("teacher {:.4}, ", at(t))),
            at(&student),
            match (train_seconds, images_per_second) {
                (Some(t), Some(i)) => format!(" ({t:.0} s, {i:.1} img/s)"),
                _ => String::new(),
            }
        ));
        runs.push(RunResult {
            name,
            precision: precision.name(),
            seed,
            teacher,
            student,
            train_seconds,
            images_per_second,
        });
    }
    let c = Comparison {
        train_labels: train_set.len(),
        val_labels: val_pairs.len(),
        runs,
    };
    if cfg.status_only {
        return Ok(c);
    }
    let json = serde_json::json!({
        "comparison": &c,
        "verdicts": roles(&c).iter().filter_map(|&r| SeedVerdict::of(&c.runs, r)).collect::<Vec<_>>(),
    });
    let path = out.join("comparison.json");
    crate::fsio::write_atomic(&path, serde_json::to_string_pretty(&json)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(c)
}

/// A map that rates every point alike: each unequal label wrong, each equal one right.
fn is_flat(r: &HdrReport) -> bool {
    let t = &r.table_i;
    t.pairs > 0 && t.all == Some(t.unequal_pairs as f64 / t.pairs as f64)
}

/// A `wrizz train` child process of `train_in_children`.
struct Trainer {
    key: (Precision, u64),
    name: String,
    log_path: PathBuf,
    process: std::process::Child,
    started: Instant,
}

/// Trains every unfinished run in `wrizz train` child processes, `cfg.jobs` at a time, each with
/// an equal share of this process's threads and its output in `OUT/run-<precision>-s<seed>.log`;
/// returns each one's wall time. The children have their own process group, so a Ctrl-C reaches
/// them once, from here (two would make them exit before writing their checkpoint).
fn train_in_children(
    cfg: &CompareConfig,
    stop: &AtomicBool,
    say: &dyn Fn(String),
) -> Result<std::collections::HashMap<(Precision, u64), f64>> {
    use std::os::unix::process::CommandExt;
    use std::process::{Command, Stdio};
    use std::sync::atomic::Ordering;
    let exe = cfg
        .exe
        .as_ref()
        .context("training runs in parallel needs the wrizz binary (CompareConfig::exe)")?;
    let threads = (tch::get_num_threads().max(1) as usize / cfg.jobs).max(1);
    let mut queue = Vec::new();
    for (precision, seed) in cfg.runs() {
        let state = progress(&cfg.train_config(precision, seed))?;
        if state != Progress::Finished {
            queue.push((precision, seed, state == Progress::Unfinished));
        }
    }
    queue.reverse();
    let mut running: Vec<Trainer> = Vec::new();
    let mut done = std::collections::HashMap::new();
    let mut failure = None;
    loop {
        while running.len() < cfg.jobs && !stop.load(Ordering::Relaxed) && failure.is_none() {
            let Some((precision, seed, resume)) = queue.pop() else {
                break;
            };
            let name = format!("{} seed {seed}", precision.name());
            let log_path = cfg
                .out
                .join(format!("run-{}-s{seed}.log", precision.name()));
            let log = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log_path)
                .with_context(|| format!("opening {}", log_path.display()))?;
            let child = Command::new(exe)
                .arg("train")
                .args(cfg.train_args(precision, seed, resume))
                .env("OMP_NUM_THREADS", threads.to_string())
                .stdin(Stdio::null())
                .stdout(log.try_clone()?)
                .stderr(log)
                .process_group(0)
                .spawn()
                .with_context(|| format!("starting {}", exe.display()))?;
            say(format!(
                "{} {name} in process {} ({threads} thread{}, output in {}; the same as: {})",
                if resume { "continuing" } else { "training" },
                child.id(),
                if threads == 1 { "" } else { "s" },
                log_path.display(),
                cfg.train_command(precision, seed, resume)
            ));
            running.push(Trainer {
                key: (precision, seed),
                name,
                log_path,
                process: child,
                started: Instant::now(),
            });
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
        if stop.load(Ordering::Relaxed) || failure.is_some() {
            for t in &running {
                // One SIGTERM: the child writes its checkpoint and stops.
                unsafe { libc::kill(t.process.id() as libc::pid_t, libc::SIGTERM) };
            }
            for t in running.iter_mut() {
                t.process.wait()?;
            }
            break;
        }
        let mut i = 0;
        while i < running.len() {
            match running[i].process.try_wait()? {
                None => i += 1,
                Some(status) => {
                    let Trainer {
                        key,
                        name,
                        log_path,
                        started,
                        ..
                    } = running.remove(i);
                    let seconds = started.elapsed().as_secs_f64();
                    if status.success() {
                        say(format!("  {name}: trained in {seconds:.0} s"));
                        done.insert(key, seconds);
                    } else {
                        let log = std::fs::read_to_string(&log_path).unwrap_or_default();
                        let tail: Vec<&str> = log.lines().rev().take(5).collect();
                        failure = Some(anyhow::anyhow!(
                            "training {name} failed ({status}); the end of {}:\n{}",
                            log_path.display(),
                            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
                        ));
                    }
                }
            }
        }
    }
    if let Some(e) = failure {
        return Err(e);
    }
    if stop.load(Ordering::Relaxed) {
        bail!("interrupted: the runs wrote checkpoints; rerun the same command to continue");
    }
    Ok(done)
}

fn roles(c: &Comparison) -> &'static [Role] {
    if c.runs.first().is_some_and(|r| r.teacher.is_some()) {
        &[Role::Teacher, Role::Student]
    } else {
        &[Role::Student]
    }
}

fn table_ii(r: &HdrReport) -> Vec<f64> {
    r.table_ii
        .iter()
        .map(|h| h.all.unwrap_or(f64::NAN))
        .collect()
}

/// HDR at tau 0.1 / 0.25 / 0.5 of every run (teacher and student, as fractions), bf16 - fp32
/// for each seed that has both, and with two or more fp32 seeds the seed means, the fp32 spread
/// and the verdict of issue 10's rule.
pub fn format_comparison(c: &Comparison) -> String {
    let taus: Vec<String> = crate::metrics::TABLE_II_TAUS
        .iter()
        .map(|t| format!("tau={t}"))
        .collect();
    let mut out = format!(
        "held-out HDR (fraction of {} labels, lower is better)\n{:<32}{:>10}{:>10}{:>10}\n",
        c.val_labels, "model", taus[0], taus[1], taus[2]
    );
    let row = |out: &mut String, name: String, cells: Vec<String>| {
        out.push_str(&format!("{name:<32}"));
        for cell in cells {
            out.push_str(&format!("{cell:>10}"));
        }
        out.push('\n');
    };
    let plain = |v: &[f64]| v.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>();
    let signed = |v: &[f64]| v.iter().map(|x| format!("{x:+.4}")).collect::<Vec<_>>();
    for &role in roles(c) {
        let role_name = role.name();
        for r in &c.runs {
            row(
                &mut out,
                format!("{} {role_name}", r.name),
                plain(&role.hdr(r)),
            );
        }
        for bf16 in c.runs.iter().filter(|r| r.precision == "bf16") {
            let fp32 = c
                .runs
                .iter()
                .find(|r| r.precision == "fp32" && r.seed == bf16.seed);
            if let Some(fp32) = fp32 {
                let d: Vec<f64> = (role.hdr(bf16).iter().zip(role.hdr(fp32)))
                    .map(|(a, b)| a - b)
                    .collect();
                row(
                    &mut out,
                    format!("bf16 - fp32, seed {} {role_name}", bf16.seed),
                    signed(&d),
                );
            }
        }
        if let Some(v) = SeedVerdict::of(&c.runs, role) {
            let (nf, nb) = (v.fp32_seeds, v.bf16_seeds);
            row(
                &mut out,
                format!("fp32 mean of {nf} {role_name}"),
                plain(&v.fp32_mean),
            );
            row(
                &mut out,
                format!("bf16 mean of {nb} {role_name}"),
                plain(&v.bf16_mean),
            );
            row(
                &mut out,
                format!("bf16 - fp32 means {role_name}"),
                signed(&v.difference),
            );
            row(
                &mut out,
                format!("fp32 seed spread {role_name}"),
                plain(&v.fp32_spread),
            );
            let yes_no = v
                .inside
                .iter()
                .map(|&i| if i { "yes" } else { "no" }.to_string());
            row(
                &mut out,
                format!("inside the spread? {role_name}"),
                yes_no.collect(),
            );
            out.push_str(&format!(
                "{role_name}: {}\n",
                if v.bf16_may_be_default() {
                    "bf16 - fp32 is inside the fp32 seed spread at every tau, so bf16 could be the CPU default"
                } else {
                    "bf16 - fp32 is outside the fp32 seed spread at some tau, so fp32 stays the CPU default"
                }
            ));
        }
    }
    let flat = c
        .runs
        .iter()
        .all(|r| is_flat(&r.student) && r.teacher.as_ref().is_none_or(is_flat));
    if flat && c.runs.len() > 1 {
        out.push_str("warning: every run scores exactly the share of unequal labels at tau 0.25, as a flat map does: the models have not learned, so these differences say nothing. Train for more steps\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::ScoredPair;

    /// A report whose HDR at every tau is `bad` / 4 (four unequal pairs, `bad` ranked wrong).
    fn report_with(bad: usize) -> HdrReport {
        let pairs: Vec<ScoredPair> = (0..4)
            .map(|i| ScoredPair {
                p_a: 0.0,
                p_b: if i < bad { -1.0 } else { 1.0 },
                t: 1,
            })
            .collect();
        crate::metrics::report(&pairs)
    }

    fn result(precision: &'static str, seed: u64, teacher: usize, student: usize) -> RunResult {
        RunResult {
            name: format!("{precision} seed {seed}"),
            precision,
            seed,
            teacher: Some(report_with(teacher)),
            student: report_with(student),
            train_seconds: None,
            images_per_second: None,
        }
    }

    fn line(text: &str, prefix: &str) -> String {
        text.lines()
            .find(|l| l.starts_with(prefix))
            .unwrap_or_else(|| panic!("no row {prefix:?} in\n{text}"))
            .to_string()
    }

    #[test]
    fn the_table_gives_each_run_and_bf16_minus_fp32_per_seed() {
        let c = Comparison {
            train_labels: 10,
            val_labels: 4,
            runs: vec![result("fp32", 0, 1, 2), result("bf16", 0, 2, 2)],
        };
        let text = format_comparison(&c);
        assert!(text.contains("fraction of 4 labels"), "{text}");
        assert!(line(&text, "fp32 seed 0 teacher").ends_with("0.2500    0.2500    0.2500"));
        let d = line(&text, "bf16 - fp32, seed 0 teacher");
        assert!(d.ends_with("+0.2500   +0.2500   +0.2500"), "{d}");
        let d = line(&text, "bf16 - fp32, seed 0 student");
        assert!(d.ends_with("+0.0000   +0.0000   +0.0000"), "{d}");
        // One fp32 seed has no spread, so no verdict.
        assert!(!text.contains("inside the spread"), "{text}");
        assert_eq!(SeedVerdict::of(&c.runs, Role::Teacher), None);
    }

    #[test]
    fn the_verdict_compares_the_seed_means_with_the_fp32_spread() {
        // Teacher HDRs (every tau alike): fp32 1/4, 3/4, 2/4 -> mean 0.5, spread 0.5;
        // bf16 3/4, 3/4, 3/4 -> mean 0.75: +0.25 lies inside 0.5.
        let runs = vec![
            result("fp32", 0, 1, 0),
            result("bf16", 0, 3, 4),
            result("fp32", 1, 3, 0),
            result("bf16", 1, 3, 4),
            result("fp32", 2, 2, 0),
            result("bf16", 2, 3, 4),
        ];
        let v = SeedVerdict::of(&runs, Role::Teacher).unwrap();
        assert_eq!((v.fp32_seeds, v.bf16_seeds), (3, 3));
        assert_eq!(v.fp32_mean, vec![0.5; 3]);
        assert_eq!(v.bf16_mean, vec![0.75; 3]);
        assert_eq!(v.difference, vec![0.25; 3]);
        assert_eq!(v.fp32_spread, vec![0.5; 3]);
        assert!(v.bf16_may_be_default());
        // Students: fp32 0, 0, 0 (no spread); bf16 1.0: outside.
        let s = SeedVerdict::of(&runs, Role::Student).unwrap();
        assert_eq!(s.fp32_spread, vec![0.0; 3]);
        assert_eq!(s.inside, vec![false; 3]);
        assert!(!s.bf16_may_be_default());
        let text = format_comparison(&Comparison {
            train_labels: 1,
            val_labels: 4,
            runs,
        });
        assert!(line(&text, "fp32 seed spread teacher").ends_with("0.5000    0.5000    0.5000"));
        assert!(line(&text, "inside the spread? teacher").ends_with("yes       yes       yes"));
        assert!(line(&text, "teacher: ").contains("bf16 could be the CPU default"));
        assert!(line(&text, "student: ").contains("fp32 stays the CPU default"));
        assert!(!text.contains("have not learned"), "{text}");
        // All flat (every unequal label wrong): the verdict comes with a warning.
        let flat: Vec<RunResult> = [("fp32", 0), ("fp32", 1), ("bf16", 0)]
            .into_iter()
            .map(|(p, s)| result(p, s, 4, 4))
            .collect();
        let text = format_comparison(&Comparison {
            train_labels: 1,
            val_labels: 4,
            runs: flat,
        });
        assert!(text.contains("the models have not learned"), "{text}");
    }

    #[test]
    fn seeds_give_both_precisions_each_and_the_noise_floor_one_more_fp32() {
        let mut cfg = CompareConfig::new(PathBuf::from("/x"));
        cfg.seed = 4;
        cfg.seeds = 2;
        use Precision::{Bf16, Fp32};
        assert_eq!(cfg.runs(), vec![(Fp32, 4), (Bf16, 4), (Fp32, 5), (Bf16, 5)]);
        cfg.seeds = 1;
        cfg.noise_floor = true;
        assert_eq!(cfg.runs(), vec![(Fp32, 4), (Bf16, 4), (Fp32, 5)]);
        assert_eq!(cfg.run_dir(Bf16, 5), PathBuf::from("/x/run-bf16-s5"));
    }

    #[test]
    fn the_printed_command_is_the_same_run_as_the_comparisons() {
        #[derive(clap::Parser)]
        struct Train {
            #[command(flatten)]
            args: crate::cli::train::Args,
        }
        use clap::Parser;
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("scenes/train/images")).unwrap();
        let mut cfg = CompareConfig::new(dir.path().to_path_buf());
        cfg.size = Size {
            height: 96,
            width: 160,
        };
        cfg.epochs = 9;
        cfg.batch = 3;
        for mean_teacher in [true, false] {
            cfg.mean_teacher = mean_teacher;
            let line = cfg.train_command(Precision::Bf16, 7, false);
            let words = line.split(' ').skip(1);
            let parsed = Train::try_parse_from(words).unwrap().args.config().unwrap();
            let ours = cfg.train_config(Precision::Bf16, 7);
            // Progress bars are the only thing the command line does not carry.
            let show = |c: &TrainConfig| {
                format!(
                    "{:?}",
                    TrainConfig {
                        progress: false,
                        ..c.clone()
                    }
                )
            };
            assert_eq!(show(&parsed), show(&ours), "{line}");
            // Continuing: the same run, resumed.
            let args = cfg.train_args(Precision::Bf16, 7, true);
            let words = std::iter::once("train".to_string()).chain(args);
            let parsed = Train::try_parse_from(words).unwrap().args.config().unwrap();
            let resumed = TrainConfig {
                resume: true,
                overwrite: false,
                ..ours.clone()
            };
            assert_eq!(show(&parsed), show(&resumed));
        }
    }

    #[test]
    fn a_rerun_scores_finished_runs_and_continues_an_interrupted_one() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = CompareConfig::new(dir.path().to_path_buf());
        cfg.size = Size {
            height: 32,
            width: 64,
        };
        cfg.train_scenes = 4;
        cfg.val_scenes = 2;
        cfg.epochs = 1;
        cfg.batch = 2;
        cfg.seeds = 1;
        let lines = std::sync::Mutex::new(Vec::new());
        let say = |m: String| lines.lock().unwrap().push(m);
        // Before anything: a status says there is nothing to report, and creates nothing.
        let status = CompareConfig {
            status_only: true,
            ..cfg.clone()
        };
        let err = run(&status, Arc::new(AtomicBool::new(false)), &say).unwrap_err();
        assert!(
            err.to_string().contains("holds no comparison yet"),
            "{err:#}"
        );
        assert!(!dir.path().join("labels").exists());
        // Stopped from the start: the first run is interrupted and the comparison says so.
        let err = run(&cfg, Arc::new(AtomicBool::new(true)), &say).unwrap_err();
        assert!(
            err.to_string().contains("rerun the same command"),
            "{err:#}"
        );
        // A status in between trains nothing and scores nothing unfinished.
        lines.lock().unwrap().clear();
        let between = run(&status, Arc::new(AtomicBool::new(false)), &say).unwrap();
        assert!(between.runs.is_empty());
        let said = lines.lock().unwrap().join("\n");
        assert!(said.contains("fp32 seed 0: 0 of 1 epochs done"), "{said}");
        assert!(said.contains("bf16 seed 0: not started"), "{said}");
        assert!(!dir.path().join("comparison.json").exists());
        // While another comparison holds the directory, a second one is refused before it
        // writes anything, and a status still reads.
        let other = crate::fsio::lock_dir(dir.path(), "a comparison").unwrap();
        let err = run(&cfg, Arc::new(AtomicBool::new(false)), &say).unwrap_err();
        assert!(
            err.to_string()
                .contains("is in use by a comparison (process"),
            "{err:#}"
        );
        assert!(run(&status, Arc::new(AtomicBool::new(false)), &say).is_ok());
        drop(other);
        let first = run(&cfg, Arc::new(AtomicBool::new(false)), &say).unwrap();
        let said = lines.lock().unwrap().join("\n");
        assert!(said.contains("continuing fp32 seed 0"), "{said}");
        assert!(said.contains("training bf16 seed 0"), "{said}");
        assert!(first.runs.iter().all(|r| r.train_seconds.is_some()));
        lines.lock().unwrap().clear();
        let again = run(&cfg, Arc::new(AtomicBool::new(false)), &say).unwrap();
        let said = lines.lock().unwrap().join("\n");
        assert!(said.contains("fp32 seed 0: already trained"), "{said}");
        assert!(said.contains("bf16 seed 0: already trained"), "{said}");
        assert!(again.runs.iter().all(|r| r.train_seconds.is_none()));
        // Once all are finished, a status scores them as the full rerun does.
        let finished = run(&status, Arc::new(AtomicBool::new(false)), &say).unwrap();
        assert_eq!(
            finished.runs.iter().map(|r| &r.student).collect::<Vec<_>>(),
            again.runs.iter().map(|r| &r.student).collect::<Vec<_>>()
        );
        for (a, b) in first.runs.iter().zip(&again.runs) {
            assert_eq!(
                (&a.teacher, &a.student),
                (&b.teacher, &b.student),
                "{}",
                a.name
            );
        }
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("comparison.json")).unwrap())
                .unwrap();
        assert_eq!(json["comparison"]["runs"].as_array().unwrap().len(), 2);
        // A run of other flags in the same place is refused, not scored as this one.
        cfg.batch = 1;
        let err = run(&cfg, Arc::new(AtomicBool::new(false)), &say).unwrap_err();
        assert!(
            err.to_string().contains("--batch 1 (the run: 2)"),
            "{err:#}"
        );
    }
}
