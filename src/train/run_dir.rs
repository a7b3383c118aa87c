//! A run directory: the names of its files, and writing them.
//!
//! `best.safetensors` + `best.json`: the model with the best validation HDR so far.
//! `last.safetensors` + `last.json`: the model at the end of the latest epoch (or where Ctrl-C
//! stopped it). The model in both is the evaluated one: the teacher under mean teacher.
//! `last.resume.safetensors`: everything `--resume` needs (student, teacher, Adam, position).
//! `last.student.safetensors` (mean teacher only): the student's weights alone, so it can be
//! scored beside the teacher (bench-train's precision comparison does); runs written before the
//! resume file existed also resume their student from it.
//! `run.tiers.json` (segmentation runs only): the run's copy of its tier map, which `--resume`
//! compares the map it is given with. Not `tiers.json`, the name `wrizz synth` gives a dataset's
//! map, so that a run in a dataset's folder neither mistakes that map for a run's nor deletes it
//! with `--overwrite`.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

use super::adam::{self, Adam};
use super::checkpoint::{
    self, BestChoice, LabelFile, Normalization, OptimizerInfo, Position, ResumeInfo, RunSettings,
    Sidecar,
};
use super::config::TrainConfig;
use super::mean_teacher::Networks;
use super::model;
use crate::metrics::HdrReport;

pub const BEST: &str = "best.safetensors";
pub const LAST: &str = "last.safetensors";
pub const LAST_STUDENT: &str = "last.student.safetensors";
pub const RESUME: &str = "last.resume.safetensors";
/// The copy of its tier map a segmentation run keeps in its directory, as it trained with it: a
/// resume compares the map it is given with this one.
pub const TIER_MAP_FILE: &str = "run.tiers.json";
/// Where runs before 2026-12-22 kept that copy. Read on `--resume` only (a dataset's own map has
/// this name), never counted as a run file or deleted.
pub const LEGACY_TIER_MAP_FILE: &str = "tiers.json";

/// Every file a run writes into its directory (the lock aside): what makes a directory hold a
/// run, and what `--overwrite` removes before a new one starts there.
pub const RUN_FILES: [&str; 7] = [
    BEST,
    "best.json",
    LAST,
    "last.json",
    LAST_STUDENT,
    RESUME,
    TIER_MAP_FILE,
];

/// The files of one run directory.
#[derive(Clone, Debug)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> RunDir {
        RunDir {
            root: root.to_path_buf(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn best(&self) -> PathBuf {
        self.root.join(BEST)
    }

    pub fn last(&self) -> PathBuf {
        self.root.join(LAST)
    }

    pub fn last_student(&self) -> PathBuf {
        self.root.join(LAST_STUDENT)
    }

    pub fn resume_file(&self) -> PathBuf {
        self.root.join(RESUME)
    }

    /// Creates the directory and claims it: a second trainer writing the same checkpoints
    /// would interleave two runs' files. The claim lasts while the lock lives. Under it, the
    /// temp files an earlier writer left when it was killed mid-write are removed (`say` hears
    /// which): with the claim held no other writer can be filling them.
    pub fn create(&self, say: &dyn Fn(String)) -> Result<crate::fsio::DirLock> {
        let claim = crate::fsio::lock_dir(&self.root, "wrizz train")?;
        let removed = self.remove_stale_temps()?;
        if !removed.is_empty() {
            say(format!(
                "removed {} left in {} by a write that was cut off (a killed run): {}",
                crate::count(removed.len(), "temp file", "temp files"),
                self.root.display(),
                removed
                    .iter()
                    .map(|r| format!("{} ({})", r.0, crate::train::budget::show_bytes(r.1)))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(claim)
    }

    /// Deletes the temp files of interrupted checkpoint and sidecar writes
    /// (`.wrizz-XXXXXX.tmp.safetensors`, `.wrizz-XXXXXX.tmp.json`, as `fsio` names them) and
    /// returns their names and sizes. Only under the run's claim: a live writer's temp file
    /// would be deleted under it.
    fn remove_stale_temps(&self) -> Result<Vec<(String, u64)>> {
        let mut removed = Vec::new();
        let entries = std::fs::read_dir(&self.root)
            .with_context(|| format!("listing {}", self.root.display()))?;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !is_stale_temp(&name) || !e.file_type().is_ok_and(|t| t.is_file()) {
                continue;
            }
            let size = e.metadata().map_or(0, |m| m.len());
            std::fs::remove_file(e.path()).with_context(|| {
                format!(
                    "removing {}, a temp file of an interrupted write (delete it by hand)",
                    e.path().display()
                )
            })?;
            removed.push((name, size));
        }
        removed.sort();
        if !removed.is_empty() {
            crate::fsio::sync_dir(&self.root);
        }
        Ok(removed)
    }

    /// Before a checkpoint is written: the directory still holds this run's claim. A run folder
    /// deleted or moved during training would otherwise be made again by the next write, holding
    /// only the later files and no claim, so another trainer could start in it, and the run
    /// would end naming a `best` that is not there.
    pub fn check_claimed(&self) -> Result<()> {
        let lock = self.root.join(crate::fsio::LOCK_FILE);
        if lock.is_file() {
            return Ok(());
        }
        anyhow::bail!(
            "{} was removed or moved while training (its lock file {} is gone), so this run's checkpoints have nowhere to go; nothing more was written. Train again with --out, or --resume the run where it was moved to",
            self.root.display(),
            crate::fsio::LOCK_FILE
        )
    }

    /// The names of the run files (`RUN_FILES`) already in the directory.
    pub fn existing_run_files(&self) -> Vec<&'static str> {
        RUN_FILES
            .into_iter()
            .filter(|f| self.root.join(f).exists())
            .collect()
    }

    /// For a new run: an error when the directory already holds a run and `overwrite` is off,
    /// saying how to continue that run or replace it. Changes nothing.
    pub fn check_fresh(&self, overwrite: bool) -> Result<()> {
        let found = self.existing_run_files();
        if found.is_empty() || overwrite {
            return Ok(());
        }
        anyhow::bail!(
            "{dir} already holds a run ({}): continue it with --resume {dir}, or pass --overwrite to delete those files and start a new run there (or choose another --out)",
            found.join(", "),
            dir = self.root.display()
        )
    }

    /// For a new run, under the run's claim: refuses a directory holding a run (see
    /// `check_fresh`) or, with `overwrite`, deletes that run's files, so that nothing of the old
    /// run stays beside the new one. Returns the files removed.
    pub fn start_fresh(&self, overwrite: bool) -> Result<Vec<&'static str>> {
        self.check_fresh(overwrite)?;
        let found = self.existing_run_files();
        for f in &found {
            let path = self.root.join(f);
            std::fs::remove_file(&path).with_context(|| {
                format!("--overwrite: removing {} of the old run", path.display())
            })?;
        }
        if !found.is_empty() {
            crate::fsio::sync_dir(&self.root);
        }
        Ok(found)
    }
}

/// Whether `name` is a temp file of a checkpoint or sidecar write (`fsio`'s `.wrizz-` prefix and
/// `.tmp.<ext>` suffix, for the extensions a run writes).
fn is_stale_temp(name: &str) -> bool {
    name.starts_with(".wrizz-")
        && [".tmp.safetensors", ".tmp.json"]
            .iter()
            .any(|s| name.ends_with(s))
}

/// Writes one run's checkpoints; holds what every sidecar of the run shares.
pub struct RunWriter<'a> {
    pub dir: RunDir,
    cfg: &'a TrainConfig,
    labels: Vec<LabelFile>,
    val_labels: Vec<LabelFile>,
}

impl<'a> RunWriter<'a> {
    pub fn new(
        dir: RunDir,
        cfg: &'a TrainConfig,
        labels: Vec<LabelFile>,
        val_labels: Vec<LabelFile>,
    ) -> RunWriter<'a> {
        RunWriter {
            dir,
            cfg,
            labels,
            val_labels,
        }
    }

    /// `best`: the evaluated model after `epoch` epochs (1-based), chosen for `why`.
    pub fn save_best(
        &self,
        nets: &Networks,
        epoch: usize,
        loss: Option<f64>,
        metrics: Option<HdrReport>,
        why: BestChoice,
    ) -> Result<()> {
        self.dir.check_claimed()?;
        let (vs, _) = nets.evaluated(self.cfg.mean_teacher);
        let side = Sidecar {
            best: Some(why),
            ..self.sidecar(epoch, loss, metrics, false, None)
        };
        checkpoint::save(vs, &self.dir.best(), &side).with_context(|| self.not_written())
    }

    /// `last` at `pos`, with the resume file. The resume file goes first, then the evaluated
    /// model and its sidecar: the resume file alone holds everything a continuation needs, so it
    /// is consistent however a crash cuts this off.
    pub fn save_last(
        &self,
        nets: &Networks,
        adam: &Adam,
        pos: Position,
        loss: Option<f64>,
        metrics: Option<HdrReport>,
        interrupted: bool,
    ) -> Result<()> {
        let cfg = self.cfg;
        let teacher = cfg.mean_teacher.then_some(&nets.teacher_vs);
        // The claim is checked before each file, not only once: the writes take seconds, and
        // each would make a folder moved meanwhile again (`fsio` creates missing parents).
        let write = || -> Result<()> {
            self.dir.check_claimed()?;
            checkpoint::save_resume(
                &self.dir.resume_file(),
                &nets.student_vs,
                teacher,
                adam,
                &pos,
            )?;
            if cfg.mean_teacher {
                self.dir.check_claimed()?;
                checkpoint::save_weights(&nets.student_vs, &self.dir.last_student())?;
            }
            let info = ResumeInfo {
                file: RESUME.into(),
                optimizer: adam_info(cfg, adam),
                steps_done: pos.steps_done,
                settings: run_settings(cfg),
            };
            // The sidecar counts epochs begun: an interrupted epoch is reported as the current
            // one.
            let epoch = if interrupted {
                pos.epoch + 1
            } else {
                pos.epoch
            };
            let side = self.sidecar(epoch, loss, metrics, interrupted, Some(info));
            let (vs, _) = nets.evaluated(cfg.mean_teacher);
            self.dir.check_claimed()?;
            checkpoint::save(vs, &self.dir.last(), &side)
        };
        // Where the folder itself has gone, its own error says all: no files there to resume.
        write().map_err(|e| match self.dir.check_claimed() {
            Ok(()) => e.context(self.not_written()),
            Err(_) => e,
        })
    }

    /// What a failed checkpoint write leaves, for its error (a full disk, say).
    fn not_written(&self) -> String {
        format!(
            "the checkpoint was not written to {dir}; the files already there are whole (each is replaced only once its new copy is complete), so once the cause is fixed `--resume {dir}` continues from the last one",
            dir = self.dir.root().display()
        )
    }

    fn sidecar(
        &self,
        epoch: usize,
        loss: Option<f64>,
        metrics: Option<HdrReport>,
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
            variant: cfg.variant().into(),
            loss: cfg.loss,
            labels: self.labels.clone(),
            val_labels: self.val_labels.clone(),
            epoch,
            epochs: cfg.epochs,
            seed: cfg.seed,
            train_loss: loss,
            metrics,
            interrupted,
            time: crate::labels::format::now_utc(),
            resume,
            segment: None,
            best: None,
        }
    }
}

/// The flags a resume must repeat, as `last.json` records them (W-RIZZ and segment runs alike).
pub fn run_settings(cfg: &TrainConfig) -> RunSettings {
    RunSettings {
        batch: cfg.batch,
        margin: cfg.margin,
        alpha: cfg.alpha,
        beta: cfg.beta,
        val_fraction: cfg.val_fraction,
        rebalance: cfg.rebalance,
        augment: cfg.augment,
        precision: cfg.precision.name().into(),
        ramp_epochs: Some(cfg.ramp_epochs),
        teacher_norm: Some(value_name(cfg.teacher_norm)),
        ema_warmup: Some(cfg.ema_warmup),
        best_by: Some(value_name(cfg.best_by)),
    }
}

/// A flag value as the command line spells it (`hdr0.25`, `batch`).
pub fn value_name(value: impl clap::ValueEnum) -> String {
    value
        .to_possible_value()
        .map(|v| v.get_name().to_string())
        .unwrap_or_default()
}

/// How the resume file describes the optimizer of a run with `cfg` (W-RIZZ and segment runs alike).
pub fn adam_info(cfg: &TrainConfig, adam: &Adam) -> OptimizerInfo {
    OptimizerInfo {
        kind: "adam".into(),
        lr: cfg.lr,
        lr_step: cfg.lr_step,
        lr_gamma: cfg.lr_gamma,
        beta1: adam::BETA1,
        beta2: adam::BETA2,
        eps: adam::EPS,
        weight_decay: 0.0,
        step: adam.step_count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taking_the_claim_removes_stale_checkpoint_temps_and_nothing_else() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("run");
        std::fs::create_dir_all(&root).unwrap();
        let stale = [".wrizz-a1B2c3.tmp.safetensors", ".wrizz-x9y8z7.tmp.json"];
        let kept = [
            "best.safetensors",
            "best.json",
            "notes.tmp.json",
            ".wrizz-a1B2c3.tmp.png",
            ".wrizz.lock.bak",
        ];
        for f in stale.iter().chain(&kept) {
            std::fs::write(root.join(f), vec![0u8; 3000]).unwrap();
        }
        std::fs::create_dir(root.join(".wrizz-dir.tmp.json")).unwrap();
        let said = std::cell::RefCell::new(vec![]);
        let claim = RunDir::new(&root)
            .create(&|m| said.borrow_mut().push(m))
            .unwrap();
        for f in stale {
            assert!(!root.join(f).exists(), "{f} stayed");
        }
        for f in kept {
            assert!(root.join(f).exists(), "{f} was removed");
        }
        assert!(root.join(".wrizz-dir.tmp.json").is_dir());
        let said = said.into_inner();
        assert_eq!(said.len(), 1, "{said:?}");
        assert!(
            said[0].starts_with("removed 2 temp files left in")
                && said[0].contains(".wrizz-a1B2c3.tmp.safetensors (2.9 KB)"),
            "{said:?}"
        );
        drop(claim);
        // Nothing left to remove: nothing said.
        let said = std::cell::RefCell::new(vec![]);
        let _claim = RunDir::new(&root)
            .create(&|m| said.borrow_mut().push(m))
            .unwrap();
        assert!(said.into_inner().is_empty());
    }

    #[test]
    fn a_segmentation_runs_tier_map_copy_is_a_run_file() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        // A segmentation run stopped before its first checkpoint leaves only its map's copy.
        std::fs::write(dir.path().join(TIER_MAP_FILE), b"{}").unwrap();
        let err = run.check_fresh(false).unwrap_err().to_string();
        assert!(
            err.contains("already holds a run (run.tiers.json)"),
            "{err}"
        );
        // --overwrite removes it with the rest, so no old map stays beside a new run.
        std::fs::write(run.best(), b"").unwrap();
        assert_eq!(run.start_fresh(true).unwrap(), [BEST, TIER_MAP_FILE]);
        assert!(!dir.path().join(TIER_MAP_FILE).exists());
    }

    #[test]
    fn a_datasets_tier_map_is_neither_a_run_nor_deleted_by_overwrite() {
        // `wrizz synth` writes DIR/tiers.json; a run started in DIR is not refused for it, and
        // --overwrite of a run there keeps it.
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        let dataset_map = dir.path().join(LEGACY_TIER_MAP_FILE);
        std::fs::write(&dataset_map, b"{\"name\": \"synth\"}").unwrap();
        assert!(run.check_fresh(false).is_ok());
        std::fs::write(run.last(), b"").unwrap();
        assert_eq!(run.start_fresh(true).unwrap(), [LAST]);
        assert_eq!(
            std::fs::read(&dataset_map).unwrap(),
            b"{\"name\": \"synth\"}"
        );
    }
}
