//! The bf16-vs-fp32 check behind `wrizz bench-train --compare-precision`: train the same
//! run (mean teacher unless turned off) (same synthetic scenes, simulated labels, seed and flags) once in fp32 and
//! once in bf16, then score both on many labels of held-out scenes. Optionally a second fp32 run
//! with another seed shows how far two fp32 runs land apart (the noise floor of the comparison).

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;
use tch::{nn, Device};

use super::config::TrainConfig;
use super::data::{self, ImageCache, Pair, Size};
use super::model::{Precision, TravNet};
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
    pub seed: u64,
    /// Also train fp32 with `seed + 1`, for the seed-to-seed spread.
    pub noise_floor: bool,
    pub mean_teacher: bool,
    pub progress: bool,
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
            noise_floor: false,
            mean_teacher: true,
            progress: false,
        }
    }

    /// Scenes are rendered at twice the network size, as photos are larger than the input.
    fn scene_size(&self) -> (u32, u32) {
        (self.size.width * 2, self.size.height * 2)
    }
}

/// One training run and its held-out scores.
#[derive(Clone, Debug)]
pub struct RunResult {
    pub name: String,
    pub precision: Precision,
    pub seed: u64,
    /// The mean teacher (the saved model), when the run has one.
    pub teacher: Option<HdrReport>,
    pub student: HdrReport,
    pub train_seconds: f64,
    pub images_per_second: f64,
}

/// What the comparison measured.
#[derive(Clone, Debug)]
pub struct Comparison {
    pub train_labels: usize,
    pub val_labels: usize,
    pub runs: Vec<RunResult>,
}

/// Scores a weights file on the held-out pairs, evaluated in fp32 eval mode like `wrizz eval`.
fn score_weights(weights: &Path, cache: &ImageCache, pairs: &[Pair]) -> Result<HdrReport> {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::new(&vs.root());
    vs.load(weights)
        .with_context(|| format!("loading {}", weights.display()))?;
    let scored = super::infer::evaluate(&net, cache, pairs, Device::Cpu)?;
    Ok(crate::metrics::report(&scored))
}

pub fn run(cfg: &CompareConfig, stop: Arc<AtomicBool>, say: &dyn Fn(String)) -> Result<Comparison> {
    let out = &cfg.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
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
    let train_labels = out.join("labels/train.labels.json");
    let val_labels = out.join("labels/val.labels.json");
    say(format!(
        "synthesising {} training and {} held-out scenes ({}x{}) and labeling them with the simulated annotator",
        cfg.train_scenes,
        cfg.val_scenes,
        cfg.scene_size().0,
        cfg.scene_size().1
    ));
    let (train_images, train_set) = super::demo::make_labeled_set(
        &out.join("scenes/train"),
        &train_labels,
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
    let mut names = Vec::new();
    let mut index = std::collections::HashMap::new();
    let resolved = data::resolve_pairs(&val_set, &mut names, &mut index);
    let val_pairs: Vec<Pair> = resolved.iter().map(|r| r.0).collect();
    let val_cache = ImageCache::load(&val_images, names, cfg.size)?;
    data::check_sizes(&val_cache, &resolved)?;
    say(format!(
        "{} training labels, {} held-out labels",
        train_set.len(),
        val_pairs.len()
    ));

    let mut plan = vec![
        ("fp32".to_string(), Precision::Fp32, cfg.seed),
        ("bf16".to_string(), Precision::Bf16, cfg.seed),
    ];
    if cfg.noise_floor {
        plan.push((
            format!("fp32 seed {}", cfg.seed + 1),
            Precision::Fp32,
            cfg.seed + 1,
        ));
    }
    let mut runs = Vec::new();
    for (name, precision, seed) in plan {
        let run_dir = out.join(format!("run-{}", name.replace(' ', "-")));
        let mut tc = TrainConfig::new(
            train_images.clone(),
            vec![train_labels.clone()],
            run_dir.clone(),
        );
        tc.size = cfg.size;
        tc.epochs = cfg.epochs;
        tc.batch = cfg.batch;
        tc.lr_step = (cfg.epochs * 2 / 3).max(1);
        tc.mean_teacher = cfg.mean_teacher;
        tc.seed = seed;
        tc.precision = precision;
        tc.progress = cfg.progress;
        // Validation happens afterwards on the held-out scenes; the last epoch is the model.
        tc.val_fraction = 0.0;
        say(format!("training {name} (seed {seed})"));
        let started = Instant::now();
        let s = trainer::train(&tc, stop.clone(), &|m| say(format!("  {m}")))?;
        if s.interrupted {
            anyhow::bail!("interrupted while training {name}");
        }
        let train_seconds = started.elapsed().as_secs_f64();
        let images_per_second = {
            let mut v = s.images_per_second.clone();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let files = RunDir::new(&run_dir);
        let last = files.last();
        let (teacher, student) = if cfg.mean_teacher {
            let student = files.last_student();
            (
                Some(score_weights(&last, &val_cache, &val_pairs)?),
                score_weights(&student, &val_cache, &val_pairs)?,
            )
        } else {
            (None, score_weights(&last, &val_cache, &val_pairs)?)
        };
        let at = |r: &HdrReport| r.table_i.all.unwrap_or(f64::NAN);
        say(format!(
            "  {name}: {train_seconds:.0} s, {images_per_second:.1} img/s, held-out HDR at tau 0.25: {}student {:.4}",
            teacher
                .as_ref()
                .map_or(String::new(), |t| format!("teacher {:.4}, ", at(t))),
            at(&student)
        ));
        runs.push(RunResult {
            name,
            precision,
            seed,
            teacher,
            student,
            train_seconds,
            images_per_second,
        });
    }
    Ok(Comparison {
        train_labels: train_set.len(),
        val_labels: val_pairs.len(),
        runs,
    })
}

fn table_ii(r: &HdrReport) -> Vec<f64> {
    r.table_ii
        .iter()
        .map(|h| h.all.unwrap_or(f64::NAN))
        .collect()
}

/// HDR at tau 0.1 / 0.25 / 0.5 of every run (teacher and student, as fractions), then each
/// other run's difference from the first (fp32) run.
pub fn format_comparison(c: &Comparison) -> String {
    let taus: Vec<String> = crate::metrics::TABLE_II_TAUS
        .iter()
        .map(|t| format!("tau={t}"))
        .collect();
    let mut out = format!(
        "held-out HDR (fraction of {} labels, lower is better)\n{:<30}{:>10}{:>10}{:>10}\n",
        c.val_labels, "model", taus[0], taus[1], taus[2]
    );
    let row = |out: &mut String, name: String, v: &[f64], signed: bool| {
        out.push_str(&format!("{name:<30}"));
        for x in v {
            if signed {
                out.push_str(&format!("{x:>+10.4}"));
            } else {
                out.push_str(&format!("{x:>10.4}"));
            }
        }
        out.push('\n');
    };
    let roles: &[&str] = if c.runs[0].teacher.is_some() {
        &["teacher", "student"]
    } else {
        &["student"]
    };
    for &role in roles {
        let pick = |r: &RunResult| match (role, &r.teacher) {
            ("teacher", Some(t)) => table_ii(t),
            _ => table_ii(&r.student),
        };
        for r in &c.runs {
            row(&mut out, format!("{} {role}", r.name), &pick(r), false);
        }
        let base = pick(&c.runs[0]);
        for r in &c.runs[1..] {
            let d: Vec<f64> = pick(r).iter().zip(&base).map(|(a, b)| a - b).collect();
            row(
                &mut out,
                format!("{} - {} {role}", r.name, c.runs[0].name),
                &d,
                true,
            );
        }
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

    #[test]
    fn the_table_gives_each_run_and_its_difference_from_fp32() {
        let run = |name: &str, precision, teacher: usize, student: usize| RunResult {
            name: name.into(),
            precision,
            seed: 0,
            teacher: Some(report_with(teacher)),
            student: report_with(student),
            train_seconds: 1.0,
            images_per_second: 1.0,
        };
        let c = Comparison {
            train_labels: 10,
            val_labels: 4,
            runs: vec![
                run("fp32", Precision::Fp32, 1, 2),
                run("bf16", Precision::Bf16, 2, 2),
            ],
        };
        let text = format_comparison(&c);
        assert!(text.contains("fraction of 4 labels"), "{text}");
        let line = |prefix: &str| {
            text.lines()
                .find(|l| l.starts_with(prefix))
                .unwrap_or_else(|| panic!("no row {prefix:?} in\n{text}"))
                .to_string()
        };
        assert!(line("fp32 teacher").ends_with("0.2500    0.2500    0.2500"));
        assert!(line("bf16 - fp32 teacher").ends_with("+0.2500   +0.2500   +0.2500"));
        assert!(line("bf16 - fp32 student").ends_with("+0.0000   +0.0000   +0.0000"));
    }
}
