//! The built-in demo: synthetic scenes, planned pairs, simulated annotator, a short CPU training
//! run, and the HDR of the untrained and trained model on held-out scenes.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use tch::{nn, Device};

use super::checkpoint::{self, Normalization, Sidecar};
use super::config::TrainConfig;
use super::data::Size;
use super::model::{self, Precision, TravNet};
use super::trainer;
use crate::labels::format::{Answer, Ordinal, PairLabel};
use crate::labels::plan::{Plan, PlanSettings};
use crate::simulate::{Annotator, GroundTruth, Source};

/// Demo knobs (the CLI exposes them).
#[derive(Clone, Debug)]
pub struct DemoConfig {
    pub out: PathBuf,
    pub train_scenes: u64,
    pub test_scenes: u64,
    /// Scene size (width, height) in pixels.
    pub scene_size: (u32, u32),
    /// Network input size.
    pub size: Size,
    pub epochs: usize,
    pub mean_teacher: bool,
    pub seed: u64,
    pub progress: bool,
}

impl DemoConfig {
    pub fn new(out: PathBuf) -> DemoConfig {
        DemoConfig {
            out,
            train_scenes: 48,
            test_scenes: 16,
            scene_size: (224, 128),
            size: Size {
                height: 64,
                width: 112,
            },
            epochs: 12,
            mean_teacher: true,
            seed: 7,
            progress: true,
        }
    }
}

/// The demo's simulated annotator (`crate::simulate`): differences up to this are "equal".
pub const EQUAL_BAND: f64 = 0.1;
/// Its mistake probability at the equal band's edge.
pub const NOISE: f64 = 0.1;

/// Synthesises a scene set in `dir`, plans pairs on it and labels them with the simulated
/// annotator (seeded by `seed`) into `labels`. Returns the image directory and the labels.
pub fn make_labeled_set(
    dir: &Path,
    labels: &Path,
    count: u64,
    scene_size: (u32, u32),
    seed: u64,
    settings: PlanSettings,
) -> Result<(PathBuf, Vec<PairLabel>)> {
    let images = crate::synth::write_dataset(dir, count, scene_size.0, scene_size.1, seed)?;
    let plan = Plan::for_directory(&images, settings)?;
    let who = Annotator {
        noise: NOISE,
        equal_band: EQUAL_BAND,
        seed,
    };
    let mut truth = GroundTruth::new(Source::Scenes(dir.to_path_buf()));
    let out = crate::simulate::answer_pairs(&plan.pairs, &mut truth, &who)?;
    crate::labels::files::write_labels_file(labels, &out)?;
    Ok((images, out))
}

/// Saves a freshly initialised network as the "untrained" checkpoint.
pub fn save_untrained(path: &Path, size: Size, seed: u64) -> Result<()> {
    let _rng = super::torch_rng::seeded(seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let _net = TravNet::new(&vs.root());
    let side = Sidecar {
        schema: checkpoint::SIDECAR_SCHEMA,
        kind: checkpoint::SIDECAR_KIND.into(),
        architecture: model::ARCHITECTURE.into(),
        size,
        resize: crate::images::Resize::default(),
        normalization: Normalization::default(),
        variant: "untrained".into(),
        loss: super::loss::LossKind::Rizz,
        labels: vec![],
        val_labels: vec![],
        epoch: 0,
        epochs: 0,
        seed,
        train_loss: None,
        metrics: None,
        interrupted: false,
        time: crate::labels::format::now_utc(),
        resume: None,
        segment: None,
        best: None,
    };
    checkpoint::save(&vs, path, &side)
}

/// What the demo produced.
pub struct DemoResult {
    pub table: String,
    pub untrained: crate::metrics::HdrReport,
    pub trained: crate::metrics::HdrReport,
    /// The test scenes' ground truth scored like a model: the best HDR this annotator allows.
    pub truth: crate::metrics::HdrReport,
    pub heatmaps: Vec<PathBuf>,
}

/// Step 2's line: what the demo trains.
fn training_line(cfg: &DemoConfig) -> String {
    format!(
        "[2/4] training on CPU at {} for {} ({})",
        cfg.size,
        crate::count(cfg.epochs, "epoch", "epochs"),
        if cfg.mean_teacher {
            "mean teacher"
        } else {
            "student only, --no-mean-teacher"
        }
    )
}

pub fn run(cfg: &DemoConfig, stop: Arc<AtomicBool>, say: &dyn Fn(String)) -> Result<DemoResult> {
    let out = &cfg.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let settings = |seed| PlanSettings {
        seed,
        intra_per_image: 12,
        cross_per_image_pair: 6,
        min_separation: 0.05,
        bottom_bias: 0.5,
        overlap: 0.0,
        repeat: 0.0,
    };
    say(format!(
        "[1/4] synthesising {} training and {} test scenes ({}x{}), planning pairs and labeling them with a simulated annotator",
        cfg.train_scenes, cfg.test_scenes, cfg.scene_size.0, cfg.scene_size.1
    ));
    let train_labels = out.join("labels/train.labels.json");
    let test_labels = out.join("labels/test.labels.json");
    let (train_images, train_set) = make_labeled_set(
        &out.join("scenes/train"),
        &train_labels,
        cfg.train_scenes,
        cfg.scene_size,
        cfg.seed,
        settings(cfg.seed),
    )?;
    let (test_images, test_set) = make_labeled_set(
        &out.join("scenes/test"),
        &test_labels,
        cfg.test_scenes,
        cfg.scene_size,
        cfg.seed.wrapping_add(1_000_003),
        settings(cfg.seed + 1),
    )?;
    let count =
        |s: &[PairLabel], o: Ordinal| s.iter().filter(|l| l.answer == Answer::Ordinal(o)).count();
    say(format!(
        "      {} training labels ({} equal), {} test labels ({} equal)",
        train_set.len(),
        count(&train_set, Ordinal::Equal),
        test_set.len(),
        count(&test_set, Ordinal::Equal)
    ));

    let untrained = out.join("untrained.safetensors");
    save_untrained(&untrained, cfg.size, cfg.seed)?;
    let run_dir = out.join("run");
    say(training_line(cfg));
    let mut tc = TrainConfig::new(
        train_images.clone(),
        vec![train_labels.clone()],
        run_dir.clone(),
    );
    tc.size = cfg.size;
    tc.epochs = cfg.epochs;
    tc.lr_step = (cfg.epochs * 2 / 3).max(1);
    // 43 training images make 22 image pairs: 3 steps an epoch at batch 8, too few EMA updates
    // for the teacher to follow the student in 12 epochs; batch 2 gives 11 (same images/s).
    tc.batch = 2;
    tc.mean_teacher = cfg.mean_teacher;
    tc.seed = cfg.seed;
    tc.progress = cfg.progress;
    tc.val_fraction = 0.1;
    // The authors' rule (the lowest HDR at any of five thresholds) on the demo's 60 validation
    // pairs kept epoch 1, whose map is nearly flat and scores well at tau 0.1 only; the demo
    // reports tau 0.25, so it keeps the epoch best at that.
    tc.best_by = super::config::BestBy::Hdr025;
    // Every demo run starts over in its folder: a second `wrizz demo` replaces the first's run.
    tc.overwrite = true;
    // The trainer's stop line offers `--resume`, which `wrizz demo` does not take: the demo
    // starts over when run again (above), so that offer is left out here.
    let without_resume_offer = |m: String| match m.split_once(" (continue with --resume") {
        Some((before, _)) => before.to_string(),
        None => m,
    };
    let summary = trainer::train(&tc, stop, &|m| {
        say(format!("      {}", without_resume_offer(m)))
    })?;
    if summary.interrupted {
        anyhow::bail!(
            "demo interrupted during training; the partial run is in {}. `wrizz demo` starts over when run again",
            run_dir.display()
        );
    }

    say("[3/4] scoring the untrained and the trained model on the held-out test scenes".into());
    let models = [untrained.clone(), summary.best_path.clone()];
    let mut reports = super::infer::eval_checkpoints(
        &models,
        &test_images,
        std::slice::from_ref(&test_labels),
        Device::Cpu,
    )?;
    reports[0].0 = "untrained".into();
    reports[1].0 = "trained".into();
    // The annotator's band and mistakes put a floor under any map's HDR: show it.
    let mut truth = GroundTruth::new(Source::Scenes(out.join("scenes/test")));
    let truth_report =
        crate::metrics::report(&crate::simulate::score_truth(&test_set, &mut truth)?);
    reports.push(("ground truth (a perfect map)".into(), truth_report.clone()));
    let table = crate::metrics::format_tables(&reports);

    say("[4/4] writing heatmaps of the first test scenes".into());
    let model = checkpoint::load(&run_dir, Device::Cpu)?;
    let shown: Vec<PathBuf> = (0..cfg.test_scenes.min(4))
        .map(|i| test_images.join(crate::synth::scene_name(i)))
        .collect();
    let written = super::predict::predict_images(
        &model,
        &shown,
        &out.join("heatmaps"),
        Device::Cpu,
        Precision::Fp32,
    )?;
    Ok(DemoResult {
        table,
        untrained: reports[0].1.clone(),
        trained: reports[1].1.clone(),
        truth: truth_report,
        heatmaps: written.into_iter().map(|w| w.overlay).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_training_line_counts_epochs_in_the_singular_for_one() {
        let mut cfg = DemoConfig::new(PathBuf::from("demo"));
        assert!(training_line(&cfg).contains("for 12 epochs (mean teacher)"));
        cfg.epochs = 1;
        assert!(
            training_line(&cfg).contains("for 1 epoch (mean teacher)"),
            "{}",
            training_line(&cfg)
        );
    }
}
