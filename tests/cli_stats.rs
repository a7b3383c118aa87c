//! `wrizz stats --plan`: progress, pace, self-agreement, `--json` and `--watch`; and a team's
//! group-shared shard directory (setgid, umask 002) that another user's `merge` reads.

mod common;
use common::*;
use std::io::Read;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wrizz::labels::format::{Answer, Ordinal, PairLabel, Record};
use wrizz::labels::plan::Plan;
use wrizz::labels::shard::ShardWriter;

fn answer(plan: &Plan, pair: usize, t: Option<i8>, who: &str, time: &str, ms: u64) -> Record {
    let p = &plan.pairs[pair];
    Record::Label(PairLabel {
        pair: p.id.clone(),
        kind: p.kind,
        a: p.a.clone(),
        b: p.b.clone(),
        answer: t.map_or(Answer::Skip, |t| {
            Answer::Ordinal(Ordinal::from_t(t).unwrap())
        }),
        annotator: who.into(),
        time: format!("2026-12-13T{time}.000Z"),
        shown_ms: ms,
        repeat: false,
    })
}

fn repeat(mut r: Record) -> Record {
    if let Record::Label(l) = &mut r {
        l.repeat = true;
    }
    r
}

/// A 9-pair plan with every pair marked repeat, and shards: ann labels pairs 0..4 (1 to 4 s on
/// screen, 10 s apart), skips pair 4 (5 s) and answers 0 (the same) and 1 (differently) again;
/// bob labels 3 and 5 (2 s each, 30 s apart).
fn setup(root: &Path) -> (PathBuf, PathBuf, Plan) {
    let images = root.join("images");
    write_pngs(&images, 6, 30, 20);
    let plan_path = root.join("plan.json");
    ok(&["plan", s(&images), "-o", s(&plan_path), "--repeat", "1"]);
    let plan = Plan::load(&plan_path).unwrap();
    assert_eq!(plan.pairs.len(), 9);
    let shards = root.join("shards");
    let mut ann = ShardWriter::create(&shards, "ann").unwrap();
    for i in 0..4 {
        let at = format!("10:00:{:02}", i * 10);
        ann.append(&answer(
            &plan,
            i,
            Some(1),
            "ann",
            &at,
            1000 * (i as u64 + 1),
        ))
        .unwrap();
    }
    ann.append(&answer(&plan, 4, None, "ann", "10:00:40", 5000))
        .unwrap();
    ann.append(&repeat(answer(&plan, 0, Some(1), "ann", "10:01:00", 1000)))
        .unwrap();
    ann.append(&repeat(answer(&plan, 1, Some(-1), "ann", "10:01:10", 1000)))
        .unwrap();
    let mut bob = ShardWriter::create(&shards, "bob").unwrap();
    bob.append(&answer(&plan, 3, Some(1), "bob", "10:00:00", 2000))
        .unwrap();
    bob.append(&answer(&plan, 5, Some(1), "bob", "10:00:30", 2000))
        .unwrap();
    (plan_path, shards, plan)
}

fn close(v: &serde_json::Value, want: f64) -> bool {
    v.as_f64().is_some_and(|x| (x - want).abs() < 1e-6)
}

#[test]
fn stats_plan_json_has_progress_timing_and_self_agreement() {
    let t = tempfile::tempdir().unwrap();
    let (plan, shards, _) = setup(t.path());
    let out = ok(&["stats", "--json", "--plan", s(&plan), s(&shards)]);
    let v: serde_json::Value = serde_json::from_str(&out).expect("one JSON object");
    // The keys stats always had, unchanged: repeat answers are not labels.
    assert_eq!(v["labels"], 6);
    assert_eq!(v["skipped"], 1);
    assert_eq!(
        (v["duplicates"].clone(), v["conflicts"].clone()),
        (0.into(), 0.into())
    );
    assert_eq!(v["annotators"]["ann"]["labels"], 4);
    assert_eq!(v["agreement"]["pairs"], 1);
    assert_eq!(v["repeats"], 2);
    // Self-agreement: ann's pair 0 the same, pair 1 not.
    assert_eq!(v["self_agreement"]["overall"]["pairs"], 2);
    assert_eq!(v["self_agreement"]["overall"]["agree"], 1);
    assert!(close(
        &v["self_agreement"]["annotators"]["ann"]["percent"],
        50.0
    ));

    let p = &v["progress"];
    assert_eq!(
        (p["done"].clone(), p["total"].clone()),
        (5.into(), 9.into())
    );
    assert_eq!(
        (p["skipped"].clone(), p["remaining"].clone()),
        (1.into(), 3.into())
    );
    // Second answers of pairs 2, 3 (two annotators), 4, 5; and 3 untouched pairs twice each.
    assert_eq!(p["repeats_waiting"], 5);
    assert_eq!(p["answers_left"], 11);
    // Seconds on screen: ann 1,2,3,4,5,1,1 and bob 2,2.
    assert!(close(&v["seconds_per_label"]["median"], 2.0), "{v}");
    assert!(close(&v["seconds_per_label"]["p90"], 4.2), "{v}");
    let ann = &v["annotators"]["ann"];
    assert!(close(&ann["seconds_per_label"]["median"], 2.0));
    assert!(close(&ann["seconds_per_label"]["p90"], 4.4));
    // ann: 7 answers from 09:59:59 to 10:01:10; bob: 2 from 09:59:58 to 10:00:30.
    let (ann_rate, bob_rate) = (7.0 * 3600.0 / 71.0, 2.0 * 3600.0 / 32.0);
    assert!(close(&ann["labels_per_hour"], ann_rate), "{ann}");
    assert!(close(&v["annotators"]["bob"]["labels_per_hour"], bob_rate));
    assert!(close(&v["labels_per_hour"], ann_rate + bob_rate));
    assert!(close(&p["eta_hours"], 11.0 / (ann_rate + bob_rate)));
    assert_eq!(ann["progress"]["done"], 4);
    assert_eq!(ann["progress"]["skipped"], 1);
    assert_eq!(ann["progress"]["total"], 9);
    assert_eq!(v["annotators"]["bob"]["progress"]["done"], 2);

    let table = ok(&["stats", "--plan", s(&plan), s(&shards)]);
    assert!(
        table.contains(
            "progress                 5   of 9 planned pairs labeled (55.6%), 1 skipped, 3 to do"
        ),
        "{table}"
    );
    assert!(
        table.contains("ETA                     11   answers left"),
        "{table}"
    );
    assert!(
        table.contains("self-agreement       50.0%   over 2 repeat pairs"),
        "{table}"
    );
    assert!(
        table.contains("median 2.0 s, p90 4.2 s over 9 timed answers"),
        "{table}"
    );
    // Without --plan: the timing, no progress.
    let plain = ok(&["stats", s(&shards)]);
    assert!(plain.contains("median 2.0 s, p90 4.2 s"), "{plain}");
    assert!(!plain.contains("progress"), "{plain}");
    let v: serde_json::Value = serde_json::from_str(&ok(&["stats", "--json", s(&shards)])).unwrap();
    assert!(v.get("progress").is_none());
    assert!(close(&v["seconds_per_label"]["median"], 2.0));

    let err = fails(&[
        "stats",
        "--plan",
        s(&t.path().join("nope.json")),
        s(&shards),
    ]);
    assert!(err.contains("nope.json"), "{err}");
}

#[test]
fn merge_drops_repeat_answers_and_counts_them() {
    let t = tempfile::tempdir().unwrap();
    let (_, shards, _) = setup(t.path());
    let merged = t.path().join("merged.json");
    let out = ok(&["merge", s(&shards), "-o", s(&merged)]);
    assert!(out.contains("repeats                  2"), "{out}");
    assert!(out.contains("conflicts                0"), "{out}");
    let labels = wrizz::labels::files::read_labels_file(&merged).unwrap();
    assert_eq!(labels.len(), 7);
    assert!(labels.iter().all(|l| !l.repeat));
}

#[test]
fn a_repeat_answer_in_the_same_shard_keeps_the_first_and_undo_takes_the_latest() {
    let t = tempfile::tempdir().unwrap();
    let (_, shards, plan) = setup(t.path());
    let dir = t.path().join("undo");
    let mut w = ShardWriter::create(&dir, "ann").unwrap();
    w.append(&answer(&plan, 0, Some(1), "ann", "10:00:00", 900))
        .unwrap();
    w.append(&repeat(answer(&plan, 0, Some(-1), "ann", "10:00:10", 900)))
        .unwrap();
    let undo = || {
        Record::Retract(wrizz::labels::format::Retraction {
            pair: plan.pairs[0].id.clone(),
            annotator: "ann".into(),
            time: "2026-12-13T10:00:20.000Z".into(),
            repeat: None,
        })
    };
    let effective = |path: &Path| -> Vec<(i8, bool)> {
        let labels = wrizz::labels::shard::read_shard(path)
            .unwrap()
            .into_effective_labels();
        labels
            .iter()
            .map(|l| (l.answer.ordinal().unwrap().t(), l.repeat))
            .collect()
    };
    let path = w.path().to_path_buf();
    assert_eq!(effective(&path), [(1, false), (-1, true)]);
    // Undo withdraws the repeat answer (the latest), not the first answer.
    w.append(&undo()).unwrap();
    assert_eq!(effective(&path), [(1, false)]);
    w.append(&undo()).unwrap();
    assert!(effective(&path).is_empty());
    // The whole setup's shards: ann's first answers to 0 and 1 survive her repeat answers.
    let v: serde_json::Value = serde_json::from_str(&ok(&["stats", "--json", s(&shards)])).unwrap();
    assert_eq!(v["annotators"]["ann"]["labels"], 4);
}

/// Waits until `out` (what a child printed so far) contains `what`; fails after a minute.
fn wait_for(out: &Arc<Mutex<String>>, what: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let text = out.lock().unwrap().clone();
        if text.contains(what) {
            return text;
        }
        assert!(Instant::now() < deadline, "no {what:?} in:\n{text}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn watch_redraws_in_place_and_restores_the_screen_on_ctrl_c() {
    let t = tempfile::tempdir().unwrap();
    let (plan_path, shards, plan) = setup(t.path());
    let mut child = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["stats", "--watch", "--interval", "0.2", "--plan"])
        .args([&plan_path, &shards])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = Arc::new(Mutex::new(String::new()));
    let reader = {
        let out = Arc::clone(&out);
        let mut pipe = child.stdout.take().unwrap();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = pipe.read(&mut buf) {
                if n == 0 {
                    break;
                }
                out.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        })
    };
    let first = wait_for(&out, "5   of 9 planned pairs");
    assert!(
        first.starts_with("\x1b[?1049h\x1b[?25l"),
        "alternate screen, cursor hidden"
    );
    assert!(
        first.contains("\x1b[H"),
        "each frame starts at the top left"
    );
    // A label arrives while watching: the next frame shows it.
    let mut cat = ShardWriter::create(&shards, "cat").unwrap();
    cat.append(&answer(&plan, 6, Some(0), "cat", "10:02:00", 1500))
        .unwrap();
    wait_for(&out, "6   of 9 planned pairs");
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let status = child.wait().unwrap();
    reader.join().unwrap();
    assert!(status.success(), "Ctrl-C ends --watch cleanly: {status}");
    let text = out.lock().unwrap().clone();
    let left = text
        .rfind("\x1b[?1049l")
        .expect("the alternate screen is left");
    let tail = &text[left..];
    assert!(
        tail.starts_with("\x1b[?1049l\x1b[?25h"),
        "cursor shown again"
    );
    assert!(
        tail.contains("6   of 9 planned pairs"),
        "the last frame stays: {tail}"
    );
    assert!(
        !tail.contains("\x1b[H"),
        "printed plainly after the screen is left"
    );
    assert!(text.matches("\x1b[H").count() >= 2, "redrawn in place");
    let err = fails(&["stats", "--watch", "--json", s(&shards)]);
    assert!(err.contains("--json"), "{err}");
}

/// Set in a child's environment: "DIR\tANNOTATOR" to append two labels to a new shard in.
const CHILD_ENV: &str = "WRIZZ_GROUP_SHARD_CHILD";

/// The child that writes a shard (this test binary run again under `umask 002`): the umask is
/// process-wide, so it cannot be set for one thread of the test. Without the variable it does
/// nothing.
#[test]
fn group_child_writes_a_shard() {
    let Ok(spec) = std::env::var(CHILD_ENV) else {
        return;
    };
    let (dir, who) = spec.split_once('\t').unwrap();
    let root = Path::new(dir);
    let plan = Plan::load(&root.join("plan.json")).unwrap();
    let mut w = ShardWriter::create(&root.join("shards").join(who), who).unwrap();
    for (i, at) in [(0, "11:00:00"), (1, "11:00:05")] {
        w.append(&answer(&plan, i, Some(1), who, at, 900)).unwrap();
    }
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o7777
}

fn gid_of(group: &str) -> Option<u32> {
    let groups = std::fs::read_to_string("/etc/group").ok()?;
    groups.lines().find_map(|l| {
        let mut f = l.split(':');
        (f.next()? == group).then(|| f.nth(1)?.parse().ok())?
    })
}

/// `sh -c 'umask 002 && exec PROGRAM ARGS'`.
fn under_umask_002(program: &Path, args: &[&str]) -> Command {
    let mut c = Command::new("sh");
    c.arg("-c")
        .arg("umask 002 && exec \"$0\" \"$@\"")
        .arg(program)
        .args(args);
    c
}

#[test]
fn a_setgid_shard_directory_under_umask_002_is_shared_by_the_group() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    let root_user = unsafe { libc::geteuid() } == 0;
    // The team's group: as root "users" (nobody is not in it by default), else our own group.
    let group = if root_user { gid_of("users") } else { None }
        .unwrap_or_else(|| unsafe { libc::getegid() });
    write_pngs(&root.join("images"), 4, 30, 20);
    ok(&[
        "plan",
        s(&root.join("images")),
        "-o",
        s(&root.join("plan.json")),
    ]);
    // The set-up docs/labeling.md gives: the directory owned by the group, setgid, no access
    // for others, so only group membership lets anyone read it.
    let shared = root.join("shards");
    std::fs::create_dir(&shared).unwrap();
    std::os::unix::fs::chown(&shared, None, Some(group)).unwrap();
    std::fs::set_permissions(&shared, std::fs::Permissions::from_mode(0o2770)).unwrap();
    assert_eq!(mode(&shared), 0o2770);

    for who in ["alice", "bob"] {
        let me = std::env::current_exe().unwrap();
        let o = under_umask_002(
            &me,
            &["--exact", "group_child_writes_a_shard", "--test-threads=1"],
        )
        .env(CHILD_ENV, format!("{}\t{who}", root.display()))
        .output()
        .unwrap();
        assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    }
    for who in ["alice", "bob"] {
        let sub = shared.join(who);
        let meta = std::fs::metadata(&sub).unwrap();
        // A folder made inside inherits the group and the setgid bit.
        assert_eq!(meta.gid(), group, "{}", sub.display());
        assert_eq!(mode(&sub), 0o2775, "{}: {:o}", sub.display(), mode(&sub));
        let shards: Vec<PathBuf> = std::fs::read_dir(&sub)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(shards.len(), 1);
        let meta = std::fs::metadata(&shards[0]).unwrap();
        assert_eq!(meta.gid(), group, "{}", shards[0].display());
        assert_eq!(mode(&shards[0]), 0o664, "{}", shards[0].display());
    }

    if !root_user {
        eprintln!(
            "SKIPPED (not root): merge as another user of the group; only the modes and group \
             ownership were checked"
        );
        return;
    }
    let setpriv = Path::new("/usr/bin/setpriv");
    if !setpriv.exists() {
        eprintln!("SKIPPED (no /usr/bin/setpriv): merge as another user of the group");
        return;
    }
    // nobody reaches the directory through the temp dir (0700 by default).
    std::fs::set_permissions(root, std::fs::Permissions::from_mode(0o755)).unwrap();
    let wrizz = env!("CARGO_BIN_EXE_wrizz");
    let merged = shared.join("merged.json");
    let as_nobody = |gid: u32, out: &Path| {
        let regid = format!("--regid={gid}");
        under_umask_002(
            setpriv,
            &[
                "--reuid=65534",
                &regid,
                "--clear-groups",
                wrizz,
                "merge",
                s(&shared),
                "-o",
                s(out),
            ],
        )
        .output()
        .unwrap()
    };
    let o = as_nobody(group, &merged);
    assert!(
        o.status.success(),
        "merge as nobody:{group}: {}{}",
        stdout(&o),
        stderr(&o)
    );
    assert!(stdout(&o).contains("wrote 4 labels"), "{}", stdout(&o));
    let meta = std::fs::metadata(&merged).unwrap();
    assert_eq!((meta.uid(), meta.gid()), (65534, group));
    assert_eq!(mode(&merged), 0o664);
    let labels = wrizz::labels::files::read_labels_file(&merged).unwrap();
    let mut who: Vec<&str> = labels.iter().map(|l| l.annotator.as_str()).collect();
    who.sort();
    who.dedup();
    assert_eq!(who, ["alice", "bob"]);
    // Outside the group, the same command is refused with the directory named.
    if group != 65534 {
        let elsewhere = root.join("elsewhere.json");
        let o = as_nobody(65534, &elsewhere);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains(s(&shared)) && stderr(&o).contains("ermission denied"),
            "{}",
            stderr(&o)
        );
    }
}

#[test]
fn wrong_inputs_are_named_not_passed_off_as_no_labels() {
    let t = tempfile::tempdir().unwrap();
    let (plan, _, _) = setup(t.path());
    let images = t.path().join("images");
    // A folder holding no shards (the images, given by mistake): said, for each command.
    for cmd in ["stats", "merge", "export"] {
        let mut args = vec![cmd, s(&images)];
        let out = t.path().join(format!("out-{cmd}"));
        if cmd != "stats" {
            args.extend(["-o", s(&out)]);
        }
        let o = wrizz(&args);
        assert!(o.status.success(), "{cmd}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("no shards (*.jsonl) in this directory"),
            "{cmd}: {}",
            stderr(&o)
        );
    }
    // No timed answers: no "median n/a s".
    let text = stdout(&wrizz(&["stats", s(&images)]));
    assert!(
        text.contains("seconds per label n/a (no timed answers)"),
        "{text}"
    );
    // A folder where a plan is wanted.
    let err = fails(&["stats", s(&images), "--plan", s(&images)]);
    assert!(err.contains("is a folder, not a file"), "{err}");
    // --interval 0 is a usage error, before anything is read.
    let o = wrizz(&[
        "stats",
        s(&images),
        "--plan",
        s(&plan),
        "--watch",
        "--interval",
        "0",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("must be above 0"), "{}", stderr(&o));
}

#[test]
fn output_that_cannot_be_written_ends_the_command_without_a_panic() {
    let t = tempfile::tempdir().unwrap();
    let (_, shards, _) = setup(t.path());
    // A reader that has quit: a quiet end, status 141 as after SIGPIPE.
    let mut child = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["stats", s(&shards)])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(141), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    // A full disk behind the redirect: one line saying so.
    let full = std::fs::File::create("/dev/full").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["stats", s(&shards)])
        .stdout(full)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).starts_with("error: cannot write the output: No space left on device"),
        "{}",
        stderr(&o)
    );
}
