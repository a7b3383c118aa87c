//! `--resume`: the check that a continuation repeats the run's flags (before any slow work), and
//! restoring the networks, Adam and the position from the run directory.

use anyhow::{bail, Context, Result};

use super::adam::Adam;
use super::checkpoint::{self, LabelFile, Position, Sidecar};
use super::config::{LossKind, TrainConfig};
use super::mean_teacher::Networks;
use super::run_dir::{value_name, RunDir};

/// With `--resume`: the run's `last` sidecar, once the flags are known to match it.
pub fn check(cfg: &TrainConfig, dir: &RunDir) -> Result<Option<Sidecar>> {
    if !cfg.resume {
        return Ok(None);
    }
    let last = dir.last();
    let side = read_last(dir)?;
    let diffs = mismatches(&side, cfg);
    if !diffs.is_empty() {
        bail!(
            "--resume {}: these flags differ from the run's (see {}): {}. Pass the run's own flags to continue it, or start a new run with --out",
            dir.root().display(),
            checkpoint::sidecar_path(&last).display(),
            diffs.join("; ")
        );
    }
    Ok(Some(side))
}

/// The `last` sidecar a resume continues from, or an error saying what to do instead: a
/// directory holding no run wants `--out`, and one holding only part of a run (a run killed
/// before its first epoch's `last` was complete leaves `best.*`, say) can only start again.
pub fn read_last(dir: &RunDir) -> Result<Sidecar> {
    let last = dir.last();
    let root = dir.root().display();
    if !checkpoint::sidecar_path(&last).exists() {
        let found = dir.existing_run_files();
        if found.is_empty() {
            bail!("--resume {root}: no last checkpoint to resume from: {root} holds no run; start one with --out {root}");
        }
        bail!(
            "--resume {root}: no last checkpoint to resume from: {root} holds only {} (the run was stopped before its first epoch's checkpoint was complete), so there is nothing to continue. Start the run again with --out {root} --overwrite",
            found.join(", ")
        );
    }
    checkpoint::read_sidecar(&last)
        .with_context(|| format!("--resume {root}: cannot read the last checkpoint's sidecar"))
}

/// Loads the run `side` describes into `nets` and `adam` and returns where it stands; `say` gets
/// what differs but is accepted, and the resume line.
pub fn restore(
    side: &Sidecar,
    cfg: &TrainConfig,
    dir: &RunDir,
    labels: (&[LabelFile], &[LabelFile]),
    nets: &mut Networks,
    adam: &mut Adam,
    say: &dyn Fn(String),
) -> Result<Position> {
    for note in notes(side, cfg, labels) {
        say(note);
    }
    let start = match &side.resume {
        Some(info) => checkpoint::load_resume(
            &dir.root().join(&info.file),
            &nets.student_vs,
            cfg.mean_teacher.then_some(&nets.teacher_vs),
            adam,
        )?,
        None => {
            let start = legacy(cfg, dir, side, nets)?;
            say(format!(
                "note: {} was written by an older wrizz without optimizer state: Adam restarts from zero and an interrupted epoch runs again",
                dir.root().display()
            ));
            start
        }
    };
    if start.epoch >= cfg.epochs {
        say(format!(
            "nothing to do: {dir} has done {} and --epochs is {}; to train more, pass a larger --epochs (e.g. --resume {dir} --epochs {})",
            crate::count(start.epoch, "epoch", "epochs"),
            cfg.epochs,
            start.epoch + 10,
            dir = dir.root().display()
        ));
        return Ok(start);
    }
    say(format!(
        "resuming {} at epoch {}, step {} (Adam step {})",
        dir.root().display(),
        start.epoch + 1,
        start.steps_done,
        adam.step_count()
    ));
    Ok(start)
}

/// The flags of `cfg` that differ from the run `side` describes, each as "--flag now (the run:
/// then)". Epochs may differ (a run can be extended); precision changes rounding only and is
/// left to `notes`.
pub fn mismatches(side: &Sidecar, cfg: &TrainConfig) -> Vec<String> {
    let loss_name = |l: LossKind| l.to_string();
    let on_off = |b: bool| if b { "on" } else { "off" }.to_string();
    // (flag, now, the run's)
    let mut compared = vec![
        ("--size", cfg.size.to_string(), side.size.to_string()),
        // A run from before --resize records none and trained on bilinear (`Sidecar::resize`).
        ("--resize", cfg.resize.to_string(), side.resize.to_string()),
        ("--loss", loss_name(cfg.loss), loss_name(side.loss)),
        ("--seed", cfg.seed.to_string(), side.seed.to_string()),
    ];
    if let Some(info) = &side.resume {
        let (s, o) = (&info.settings, &info.optimizer);
        compared.extend([
            ("--batch", cfg.batch.to_string(), s.batch.to_string()),
            ("--margin", cfg.margin.to_string(), s.margin.to_string()),
            ("--alpha", cfg.alpha.to_string(), s.alpha.to_string()),
            ("--beta", cfg.beta.to_string(), s.beta.to_string()),
            ("--lr", cfg.lr.to_string(), o.lr.to_string()),
            ("--lr-step", cfg.lr_step.to_string(), o.lr_step.to_string()),
            (
                "--lr-gamma",
                cfg.lr_gamma.to_string(),
                o.lr_gamma.to_string(),
            ),
            (
                "rebalancing (--no-rebalance)",
                on_off(cfg.rebalance),
                on_off(s.rebalance),
            ),
            (
                "augmentation (--no-augment)",
                on_off(cfg.augment),
                on_off(s.augment),
            ),
        ]);
        // Recorded since issue 10; older runs have none of these, so they are not compared.
        let recorded = [
            (
                "--ramp-epochs",
                cfg.ramp_epochs.to_string(),
                s.ramp_epochs.map(|r| r.to_string()),
            ),
            (
                "--teacher-norm",
                value_name(cfg.teacher_norm),
                s.teacher_norm.clone(),
            ),
            (
                "EMA warm-up (--no-ema-warmup)",
                on_off(cfg.ema_warmup),
                s.ema_warmup.map(on_off),
            ),
            ("--best-by", value_name(cfg.best_by), s.best_by.clone()),
        ];
        compared.extend(
            recorded
                .into_iter()
                .filter_map(|(flag, now, then)| then.map(|then| (flag, now, then))),
        );
        if cfg.val_labels.is_empty() && side.val_labels.is_empty() {
            compared.push((
                "--val-fraction",
                cfg.val_fraction.to_string(),
                s.val_fraction.to_string(),
            ));
        }
    }
    let mut out: Vec<String> = compared
        .into_iter()
        .filter(|(_, now, then)| now != then)
        .map(|(flag, now, then)| format!("{flag} {now} (the run: {then})"))
        .collect();
    if cfg.variant() != side.variant {
        out.push(if cfg.mean_teacher {
            format!(
                "mean teacher on (the run: {}; add --no-mean-teacher)",
                side.variant
            )
        } else {
            "--no-mean-teacher (the run used a mean teacher)".to_string()
        });
    }
    out
}

/// Differences a resume accepts, to say so: more or fewer epochs, another precision, changed
/// label files (`labels`: the training and validation files now).
fn notes(side: &Sidecar, cfg: &TrainConfig, labels: (&[LabelFile], &[LabelFile])) -> Vec<String> {
    let mut notes = Vec::new();
    if side.epochs != cfg.epochs {
        notes.push(format!(
            "note: --epochs {} (the run: {}): the run now ends there (the ramp is fixed by --ramp-epochs)",
            cfg.epochs, side.epochs
        ));
    }
    if let Some(info) = &side.resume {
        if info.settings.precision != cfg.precision.name() {
            notes.push(format!(
                "note: --precision {} (the run: {run}): the continuation rounds differently; pass --precision {run} to keep the run's",
                cfg.precision.name(),
                run = info.settings.precision
            ));
        }
    }
    let hashes = |v: &[LabelFile]| v.iter().map(|f| f.sha256.clone()).collect::<Vec<_>>();
    if hashes(&side.labels) != hashes(labels.0) || hashes(&side.val_labels) != hashes(labels.1) {
        notes.push(
            "warning: the label files differ from the ones the run trained on (their sha256 in last.json): the continuation uses the new labels".into(),
        );
    }
    notes
}

/// Resumes a run directory written before the resume file existed: the student from
/// `last.student.safetensors` (or `last` for INIT), the teacher from `last`, the best HDR from
/// `best.json`; an interrupted epoch starts over.
fn legacy(
    cfg: &TrainConfig,
    dir: &RunDir,
    side: &Sidecar,
    nets: &mut Networks,
) -> Result<Position> {
    let last = dir.last();
    let student_file = if cfg.mean_teacher {
        dir.last_student()
    } else {
        last.clone()
    };
    nets.student_vs
        .load(&student_file)
        .with_context(|| format!("resuming from {}", student_file.display()))?;
    if cfg.mean_teacher {
        nets.teacher_vs
            .load(&last)
            .with_context(|| format!("resuming teacher from {}", last.display()))?;
    }
    let best_hdr = checkpoint::read_sidecar(&dir.best())
        .ok()
        .and_then(|b| b.metrics)
        .and_then(|m| m.table_i.all)
        .unwrap_or(f64::INFINITY);
    Ok(Position {
        epoch: if side.interrupted {
            side.epoch.saturating_sub(1)
        } else {
            side.epoch
        },
        steps_done: 0,
        loss_sum: 0.0,
        best_hdr,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::adam;
    use crate::train::config::{BestBy, Size, TeacherNorm};
    use crate::train::run_dir::{LAST, RESUME};
    use crate::train::test_support::{copy_dir, max_diff, only, tensors, tiny_run};
    use crate::train::trainer::{train, train_observed};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    use tch::Tensor;

    #[test]
    fn stopped_and_resumed_runs_end_where_a_straight_run_does() {
        let dir = tempfile::tempdir().unwrap();
        // Every run starts from one saved initialisation: a run stopped before its first step.
        // (Initialisation draws from torch's global generator, which the tests running in
        // parallel in this process share.)
        let mut init = tiny_run(dir.path());
        init.out = dir.path().join("init");
        let s = train(&init, Arc::new(AtomicBool::new(true)), &|_| {}).unwrap();
        assert!(s.interrupted && s.epoch_losses.is_empty());
        let mut straight = init.clone();
        straight.out = dir.path().join("straight");
        straight.resume = true;
        copy_dir(&init.out, &straight.out);
        let s0 = train(&straight, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap();
        assert_eq!(s0.epochs_done, 2);
        let want = tensors(&straight.out.join(RESUME));
        let want_last = tensors(&straight.out.join(LAST));
        let steps_per_epoch = want["adam.step/head.weight"].int64_value(&[0]) as usize / 2;
        assert!(steps_per_epoch >= 2, "{steps_per_epoch} steps per epoch");

        // Stop after epoch 1 (as Ctrl-C while it validates) and in the middle of epoch 1.
        for (label, stop_after) in [
            ("after epoch 1", steps_per_epoch),
            ("mid-epoch", steps_per_epoch / 2),
        ] {
            let mut cfg = straight.clone();
            cfg.out = dir.path().join(format!("run-{}", stop_after));
            copy_dir(&init.out, &cfg.out);
            let stop = Arc::new(AtomicBool::new(false));
            let stop_at = |steps: usize| {
                if steps >= stop_after {
                    stop.store(true, Ordering::Relaxed)
                }
            };
            let s = train_observed(&cfg, stop.clone(), &|_| {}, &stop_at).unwrap();
            assert!(s.interrupted, "{label}");
            let side = checkpoint::read_sidecar(&cfg.out.join(LAST)).unwrap();
            assert!(side.interrupted, "{label}");
            let info = side
                .resume
                .clone()
                .expect("last.json names the resume file");
            assert_eq!(info.file, RESUME);
            assert_eq!(info.optimizer.step, stop_after as i64, "{label}");
            // A copy of the stopped run whose optimizer state is dropped, to show the check bites.
            let dropped = dir.path().join(format!("dropped-{}", stop_after));
            copy_dir(&cfg.out, &dropped);

            cfg.resume = true;
            let lines = std::sync::Mutex::new(Vec::new());
            let s = train(&cfg, Arc::new(AtomicBool::new(false)), &|m| {
                lines.lock().unwrap().push(m)
            })
            .unwrap();
            assert_eq!(s.epochs_done, 2, "{label}");
            let lines = lines.into_inner().unwrap();
            assert!(
                lines.iter().any(|l| l.starts_with("resuming")),
                "{label}: {lines:?}"
            );
            let got = tensors(&cfg.out.join(RESUME));
            for part in ["student/", "teacher/", "adam."] {
                let (d, name) = max_diff(&only(&want, part), &only(&got, part));
                eprintln!("{label}: largest {part} difference {d} ({name})");
                assert!(d <= 1e-6, "{label}: {name} differs by {d}");
            }
            let (d, name) = max_diff(&want_last, &tensors(&cfg.out.join(LAST)));
            assert!(d <= 1e-6, "{label}: last.safetensors {name} differs by {d}");
            // An epoch resumed mid-way reports the loss over all of its steps.
            assert!(
                !s.epoch_losses.is_empty() && s0.epoch_losses.ends_with(&s.epoch_losses),
                "{label}: {:?} vs {:?}",
                s.epoch_losses,
                s0.epoch_losses
            );

            if label == "mid-epoch" {
                continue;
            }
            // The same resume with Adam's moments and steps zeroed ends elsewhere.
            let file = dropped.join(RESUME);
            let zeroed: Vec<(String, Tensor)> = tensors(&file)
                .into_iter()
                .map(|(n, t)| {
                    let t = if adam::is_state_tensor(&n) {
                        t.zeros_like()
                    } else {
                        t
                    };
                    (n, t)
                })
                .collect();
            Tensor::write_safetensors(&zeroed, &file).unwrap();
            cfg.out = dropped;
            train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap();
            let got = tensors(&cfg.out.join(RESUME));
            let (d, _) = max_diff(&only(&want, "student/"), &only(&got, "student/"));
            assert!(
                d > 1e-4,
                "{label}: dropping Adam's state changed the student by {d} only"
            );
        }
    }

    #[test]
    fn resume_with_other_flags_says_what_differs() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = tiny_run(dir.path());
        cfg.epochs = 1;
        cfg.mean_teacher = false;
        train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap();
        let side = checkpoint::read_sidecar(&cfg.out.join(LAST)).unwrap();
        assert!(mismatches(&side, &cfg).is_empty());
        let mut other = cfg.clone();
        other.resume = true;
        other.epochs = 3;
        other.size = Size {
            height: 64,
            width: 96,
        };
        other.loss = LossKind::Diw;
        other.mean_teacher = true;
        other.batch = 4;
        other.augment = false;
        other.ramp_epochs = 3;
        other.teacher_norm = TeacherNorm::Running;
        other.ema_warmup = false;
        other.best_by = BestBy::Hdr025;
        other.resize = crate::images::Resize::Bilinear;
        let err = format!(
            "{:#}",
            train(&other, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap_err()
        );
        for part in [
            "--size 64x96 (the run: 32x48)",
            "--loss diw (the run: rizz)",
            "mean teacher on (the run: init; add --no-mean-teacher)",
            "--batch 4 (the run: 2)",
            "augmentation (--no-augment) off (the run: on)",
            "--ramp-epochs 3 (the run: 10)",
            "--teacher-norm running (the run: batch)",
            "EMA warm-up (--no-ema-warmup) off (the run: on)",
            "--best-by hdr0.25 (the run: reference)",
            "--resize bilinear (the run: reference)",
            "--out",
        ] {
            assert!(err.contains(part), "missing {part:?} in: {err}");
        }
        assert!(!err.contains("--epochs"), "{err}");
        // A run made before those four flags were recorded is not held to them.
        let mut old_side = side.clone();
        let settings = &mut old_side.resume.as_mut().unwrap().settings;
        (settings.ramp_epochs, settings.teacher_norm) = (None, None);
        (settings.ema_warmup, settings.best_by) = (None, None);
        let mut flags_of_today = cfg.clone();
        flags_of_today.ramp_epochs = 3;
        flags_of_today.best_by = BestBy::Hdr025;
        assert!(mismatches(&old_side, &flags_of_today).is_empty());
        assert_eq!(mismatches(&side, &flags_of_today).len(), 2);
        // A run made before --resize trained on bilinear: resuming it takes --resize bilinear.
        let mut json = serde_json::to_value(&side).unwrap();
        json.as_object_mut().unwrap().remove("resize").unwrap();
        let unrecorded: Sidecar = serde_json::from_value(json).unwrap();
        assert_eq!(
            mismatches(&unrecorded, &cfg),
            ["--resize reference (the run: bilinear)"]
        );
        let mut bilinear = cfg.clone();
        bilinear.resize = crate::images::Resize::Bilinear;
        assert!(mismatches(&unrecorded, &bilinear).is_empty());
        // Another precision is accepted, and the note names the flag that keeps the run's.
        let mut bf16 = cfg.clone();
        bf16.precision = crate::train::config::Precision::Bf16;
        let labels = (&side.labels[..], &side.val_labels[..]);
        let said = notes(&side, &bf16, labels).join("\n");
        assert!(
            said.contains("--precision bf16 (the run: fp32)")
                && said.contains("pass --precision fp32 to keep the run's"),
            "{said}"
        );
        assert!(notes(&side, &cfg, labels).is_empty());
        // More epochs alone is a continuation.
        let mut longer = cfg.clone();
        longer.resume = true;
        longer.epochs = 2;
        let lines = std::sync::Mutex::new(Vec::new());
        let s = train(&longer, Arc::new(AtomicBool::new(false)), &|m| {
            lines.lock().unwrap().push(m)
        })
        .unwrap();
        assert_eq!((s.epochs_done, s.epoch_losses.len()), (2, 1));
        let lines = lines.into_inner().unwrap();
        assert!(
            lines.iter().any(|l| l.contains("--epochs 2 (the run: 1)")),
            "{lines:?}"
        );
    }
}
