//! A team on one plan and one shard directory (issue 9): concurrent `wrizz label` sessions in
//! tmux get disjoint pairs through the claim files, a session killed with -9 gives its pair
//! back, and the faults (unwritable or missing shard directory, foreign files among the claims,
//! a full disk) end with a clear message and nothing acknowledged lost.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use wrizz::labels::format::PairId;
use wrizz::labels::plan::{scan_images, Plan, PlanSettings};
use wrizz::labels::shard::{apply_retractions, list_shards, read_shard};

mod common;

use common::tmux::Tmux;

const BIN: &str = env!("CARGO_BIN_EXE_wrizz");

/// 10 tiny images and a 60-pair plan (6 intra pairs each), a few of them overlap pairs.
fn write_dataset(dir: &Path, overlap: f64) -> Plan {
    common::write_pngs(&dir.join("images"), 10, 40, 30);
    let settings = PlanSettings {
        intra_per_image: 6,
        cross_per_image_pair: 0,
        overlap,
        ..PlanSettings::default()
    };
    let plan = Plan::new(scan_images(dir).unwrap(), settings).unwrap();
    plan.save(&dir.join("plan.json")).unwrap();
    plan
}

/// Starts `wrizz label plan.json` as `annotator` in tmux session `name`; the shell's pid goes
/// to `name.pid` in `dir`.
fn start(tmux: &Tmux, name: &str, dir: &Path, annotator: &str, extra_env: &str) {
    let script = format!(
        "echo $$ > '{name}.pid'; env TERM=xterm-256color {extra_env} '{BIN}' label plan.json --annotator {annotator} --shard-dir labels --graphics halfblocks; echo WRIZZ-EXIT=$?; sleep 300"
    );
    tmux.start(name, (80, 24), dir, &script);
}

/// The labeler's pid: the child of the shell that wrote `name.pid`.
fn labeler_pid(dir: &Path, name: &str) -> String {
    let shell = std::fs::read_to_string(dir.join(format!("{name}.pid"))).unwrap();
    let out = Command::new("pgrep")
        .args(["-P", shell.trim()])
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .expect("the labeler's pid")
        .trim()
        .to_string()
}

/// Effective labels per (pair, annotator) over every shard in `dir`.
fn label_counts(dir: &Path) -> HashMap<(PairId, String), usize> {
    let mut counts = HashMap::new();
    for shard in list_shards(dir).unwrap() {
        let contents = read_shard(&shard).unwrap();
        for l in apply_retractions(contents.records).0 {
            *counts.entry((l.pair, l.annotator)).or_insert(0) += 1;
        }
    }
    counts
}

/// The claims folder, `.claim` files with their holders: what a stuck team was waiting for.
fn claims_listing(dir: &Path) -> String {
    let mut out = String::new();
    for e in std::fs::read_dir(dir.join("labels/.claims")).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if !name.ends_with(".done") {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            out.push_str(&format!("{name}: {text}\n"));
        }
    }
    out
}

/// The screen with wrapped lines joined back.
fn joined(tmux: &Tmux, name: &str) -> String {
    tmux.cmd(&["capture-pane", "-p", "-J", "-t", name])
}

fn claim_files(dir: &Path, ending: &str) -> usize {
    std::fs::read_dir(dir.join("labels/.claims"))
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(ending)
        })
        .count()
}

#[test]
fn six_sessions_label_a_plan_once_over_with_one_killed_and_restarted() {
    let tmux = Tmux::new();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let plan = write_dataset(dir, 0.05);
    let total = plan.pairs.len();
    assert_eq!(total, 60);
    let overlap: Vec<&PairId> = plan
        .pairs
        .iter()
        .filter(|p| p.overlap)
        .map(|p| &p.id)
        .collect();
    assert!(!overlap.is_empty(), "the plan has overlap pairs");
    // Five annotators, one of them in two sessions (their sessions are disjoint too).
    let annotators = ["ann", "bob", "cat", "dan", "eve", "eve"];
    let mut live: Vec<(String, &str)> = Vec::new();
    for (i, who) in annotators.iter().enumerate() {
        let name = format!("s{i}");
        start(&tmux, &name, dir, who, "");
        live.push((name, who));
    }
    let done_text = format!("All {total} pairs are done");
    let keys = ["Left", "Right", "Down"];
    let mut presses = 0usize;
    let mut killed = false;
    let started = Instant::now();
    while !live.is_empty() {
        assert!(
            started.elapsed() < Duration::from_secs(90),
            "the team did not finish; screens:\n{}\nclaims:\n{}",
            live.iter()
                .map(|(n, _)| tmux.screen(n))
                .collect::<Vec<_>>()
                .join("\n"),
            claims_listing(dir)
        );
        let mut finished = Vec::new();
        for (i, (name, who)) in live.iter().enumerate() {
            let screen = tmux.screen(name);
            assert!(
                !screen.contains("WRIZZ-EXIT="),
                "session {name} ended early:\n{}",
                joined(&tmux, name)
            );
            if screen.contains(&done_text) {
                tmux.keys(name, "q");
                let end = tmux.wait_text(name, "WRIZZ-EXIT=");
                assert!(end.contains("WRIZZ-EXIT=0"), "{end}");
                finished.push(i);
            } else if screen.lines().next().is_some_and(|t| t.contains(" pair ")) {
                tmux.keys(name, keys[presses % keys.len()]);
                presses += 1;
                // Mid-way, one session dies with -9 and its annotator starts again.
                if presses == 40 && !killed {
                    killed = true;
                    let pid = labeler_pid(dir, name);
                    assert!(Command::new("kill")
                        .args(["-9", &pid])
                        .status()
                        .unwrap()
                        .success());
                    // The watchdog repaints once the labeler is gone (after the shell's exit line).
                    tmux.wait_text(name, "the watchdog restore");
                    finished.push(i);
                    let again = format!("{name}-again");
                    start(&tmux, &again, dir, who, "");
                    tmux.wait_for(&again, "the restarted session", |s| {
                        s.contains(" pair ") || s.contains(&done_text)
                    });
                    live.push((again, who));
                    break;
                }
            }
        }
        for i in finished.into_iter().rev() {
            live.remove(i);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(killed);
    let counts = label_counts(&dir.join("labels"));
    let twice: Vec<_> = counts.iter().filter(|(_, n)| **n > 1).collect();
    assert!(
        twice.len() <= 1 && twice.iter().all(|(_, n)| **n == 2),
        "{twice:?}"
    );
    for p in &plan.pairs {
        let by: Vec<&String> = counts
            .keys()
            .filter(|(id, _)| *id == p.id)
            .map(|(_, who)| who)
            .collect();
        if p.overlap {
            // Every annotator, once (eve's two sessions between them).
            assert_eq!(by.len(), 5, "overlap pair {} labeled by {by:?}", p.id);
        } else {
            assert!(by.len() <= 2, "pair {} labeled by {by:?}", p.id);
            assert!(!by.is_empty(), "pair {} never labeled", p.id);
        }
    }
    let distinct_plain = plan.pairs.iter().filter(|p| !p.overlap).count();
    let plain_labels: usize = counts
        .iter()
        .filter(|((id, _), _)| !overlap.contains(&id))
        .map(|(_, n)| n)
        .sum();
    assert!(
        plain_labels <= distinct_plain + 1,
        "{plain_labels} labels on {distinct_plain} plain pairs"
    );
    // Every session let go of its claims: only done markers are left.
    assert_eq!(claim_files(dir, ".claim"), 0);
    assert!(claim_files(dir, ".done") >= distinct_plain);
}

/// A directory no one can write to: a read-only tmpfs as root (where modes do not stop
/// writes), mode 0555 otherwise. None if neither works here.
fn read_only_dir(path: &Path) -> Option<ReadOnly> {
    std::fs::create_dir_all(path).unwrap();
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "ro,size=64k", "tmpfs"])
        .arg(path)
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o555)).unwrap();
    }
    let guard = ReadOnly {
        path: path.to_path_buf(),
        mounted,
    };
    let writable = std::fs::write(path.join("probe"), b"x").is_ok();
    (!writable).then_some(guard)
}

struct ReadOnly {
    path: std::path::PathBuf,
    mounted: bool,
}

impl Drop for ReadOnly {
    fn drop(&mut self) {
        if self.mounted {
            let _ = Command::new("umount").arg(&self.path).output();
        } else {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&self.path, std::fs::Permissions::from_mode(0o755));
        }
    }
}

#[test]
fn an_unwritable_or_missing_shard_directory_fails_before_any_pair() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_dataset(dir, 0.0);
    let plan = dir.join("plan.json");
    let missing = dir.join("no-such-share/labels");
    // No terminal is needed to fail: the check comes before the screen opens.
    let out = common::fails(&[
        "label",
        common::s(&plan),
        "--annotator",
        "ann",
        "--shard-dir",
        common::s(&missing),
    ]);
    assert!(
        out.contains("no-such-share") && out.contains("missing"),
        "{out}"
    );
    assert!(!missing.exists());
    let ro = dir.join("ro");
    let Some(_guard) = read_only_dir(&ro) else {
        eprintln!("skipped the read-only case: this machine cannot make a read-only directory");
        return;
    };
    let out = common::fails(&[
        "label",
        common::s(&plan),
        "--annotator",
        "ann",
        "--shard-dir",
        common::s(&ro),
    ]);
    assert!(
        out.contains(&format!("{}", ro.join(".claims").display()))
            && out.contains("must be writable"),
        "{out}"
    );
}

#[test]
fn a_full_disk_stops_the_session_with_the_acknowledged_labels_safe() {
    let tmux = Tmux::new();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_dataset(dir, 0.0);
    // A foreign file among the claims: ignored, with a warning at the end.
    std::fs::create_dir_all(dir.join("labels/.claims")).unwrap();
    std::fs::write(dir.join("labels/.claims/notes.txt"), "mine").unwrap();
    start(&tmux, "full", dir, "ann", "WRIZZ_TEST_DISK_FULL_AFTER=3");
    for i in 0..4 {
        tmux.wait_text("full", &format!(" {i}/60 done"));
        tmux.keys("full", "Left");
    }
    tmux.wait_text("full", "WRIZZ-EXIT=");
    let screen = joined(&tmux, "full");
    assert!(screen.contains("WRIZZ-EXIT=1"), "{screen}");
    let flat = &screen;
    assert!(
        flat.contains("the last label could not be saved")
            && flat.contains("every label before it is in")
            && flat.contains("No space left on device"),
        "{screen}"
    );
    let counts = label_counts(&dir.join("labels"));
    assert_eq!(counts.values().sum::<usize>(), 3, "{counts:?}");
    // The pair whose label failed is given back; the three labeled ones are done.
    assert_eq!(claim_files(dir, ".claim"), 0);
    assert_eq!(claim_files(dir, ".done"), 3);
    assert!(dir.join("labels/.claims/notes.txt").exists());
    // Foreign files are reported and left alone.
    start(&tmux, "next", dir, "ann", "");
    tmux.wait_text("next", " 3/60 done");
    tmux.keys("next", "q");
    tmux.wait_text("next", "WRIZZ-EXIT=0");
    let screen = joined(&tmux, "next");
    assert!(
        screen.contains("warning: ignoring notes.txt"),
        "a warning names the foreign file:\n{screen}"
    );
}
