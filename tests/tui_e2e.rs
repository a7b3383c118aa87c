//! End to end: the real `wrizz label` in a real terminal (tmux), driven by keystrokes.
//! Labels 10 pairs, undoes one, quits and checks the shard record by record; then kills a
//! session with SIGKILL mid-way and checks the next one resumes with nothing acknowledged lost.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use wrizz::labels::format::{Answer, Ordinal, PairId, Record};
use wrizz::labels::plan::{scan_images, Plan, PlanSettings};
use wrizz::labels::shard::{apply_retractions, list_shards, read_shard};

mod common;

const BIN: &str = env!("CARGO_BIN_EXE_wrizz");

/// The shared private tmux server, starting the labeler the way these tests want it.
struct Tmux(common::tmux::Tmux);

impl std::ops::Deref for Tmux {
    type Target = common::tmux::Tmux;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl Tmux {
    fn new() -> Tmux {
        Tmux(common::tmux::Tmux::new())
    }

    /// Starts `wrizz label` in a new 160x48 session; its pid goes to `pid_file`.
    fn start(&self, name: &str, dir: &Path, pid_file: &Path) {
        self.start_with(name, dir, pid_file, "plan.json")
    }

    /// As `start`, labeling `input` (a plan file or an image directory, relative to `dir`).
    fn start_with(&self, name: &str, dir: &Path, pid_file: &Path, input: &str) {
        self.start_env(name, dir, pid_file, input, "")
    }

    /// As `start_with`, with extra `VAR=value` words for `env`.
    fn start_env(&self, name: &str, dir: &Path, pid_file: &Path, input: &str, extra_env: &str) {
        // After the labeler exits: its exit status, and whether the tty is back in canonical
        // mode (raw mode off).
        let script = format!(
            "echo $$ > '{pid}'; env COLORTERM=truecolor TERM=xterm-256color {extra_env} '{bin}' label '{input}' --annotator e2e --shard-dir labels; echo WRIZZ-EXIT=$?; stty -a | tr ' ;' '\\n\\n' | grep -x -e icanon -e -icanon | sed 's/^/TTY=/'; sleep 120",
            pid = pid_file.display(),
            bin = BIN,
            input = input,
            extra_env = extra_env
        );
        // The binary runs as the shell's child (an `exec` would lose the exit line); its own
        // pid is found with pgrep below.
        self.0.start(name, (160, 48), dir, &script);
    }

    /// (alternate screen on, cursor visible) as tmux sees the pane.
    fn modes(&self, name: &str) -> (bool, bool) {
        let out = self.cmd(&[
            "display-message",
            "-p",
            "-t",
            name,
            "#{alternate_on} #{cursor_flag}",
        ]);
        let mut it = out.split_whitespace();
        (it.next() == Some("1"), it.next() == Some("1"))
    }

    /// Whether the pane's terminal is in canonical mode (raw mode off), read from outside.
    fn canonical(&self, name: &str) -> bool {
        let tty = self.cmd(&["display-message", "-p", "-t", name, "#{pane_tty}"]);
        let out = Command::new("stty")
            .args(["-F", tty.trim(), "-a"])
            .output()
            .expect("running stty");
        let flags = String::from_utf8_lossy(&out.stdout).into_owned();
        flags.split([' ', ';', '\n']).any(|w| w == "icanon")
    }
}

fn shown_pair(screen: &str) -> PairId {
    let title = screen.lines().next().unwrap_or("");
    let at = title.find(" pair ").expect("a pair in the title") + 6;
    PairId(title[at..at + 16].to_string())
}

/// The pid of the labeler: the child of the shell that wrote `pid_file`.
fn labeler_pid(pid_file: &Path) -> String {
    let shell = std::fs::read_to_string(pid_file)
        .unwrap()
        .trim()
        .to_string();
    let child = Command::new("pgrep").args(["-P", &shell]).output().unwrap();
    String::from_utf8_lossy(&child.stdout)
        .lines()
        .next()
        .expect("the labeler's pid")
        .trim()
        .to_string()
}

fn write_dataset(dir: &Path) -> Plan {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..10u32 {
        let img = image::RgbImage::from_fn(48, 32, |x, y| {
            image::Rgb([(x * 5 + i * 20) as u8, (y * 7) as u8, (i * 25) as u8])
        });
        img.save(images.join(format!("frame{i:02}.png"))).unwrap();
    }
    // Image paths in the plan are relative to the plan file's directory.
    let scanned = scan_images(dir).unwrap();
    let plan = Plan::new(scanned, PlanSettings::default()).unwrap();
    plan.save(&dir.join("plan.json")).unwrap();
    plan
}

/// A private tmux server and a temporary directory holding a 10-image dataset and its plan.
fn setup() -> (Tmux, tempfile::TempDir, Plan) {
    let tmux = Tmux::new();
    let tmp = tempfile::tempdir().unwrap();
    let plan = write_dataset(tmp.path());
    (tmux, tmp, plan)
}

/// The labeler exited and the terminal is as before: canonical mode (the script's `TTY=`
/// line), main screen, cursor shown.
fn assert_restored(tmux: &Tmux, name: &str, screen: &str) {
    assert!(screen.contains("TTY=icanon"), "raw mode left on:\n{screen}");
    assert_eq!(
        tmux.modes(name),
        (false, true),
        "alternate screen left, cursor shown"
    );
}

fn effective(shards: &[PathBuf]) -> Vec<(PairId, Answer)> {
    let mut out = Vec::new();
    for s in shards {
        let c = read_shard(s).unwrap();
        assert!(c.warnings.is_empty(), "{}: {:?}", s.display(), c.warnings);
        out.extend(
            apply_retractions(c.records)
                .0
                .into_iter()
                .map(|l| (l.pair, l.answer)),
        );
    }
    out.sort();
    out
}

#[test]
fn label_undo_quit_then_resume_after_sigkill() {
    let (tmux, tmp, plan) = setup();
    let dir = tmp.path();
    let total = plan.pairs.len();
    assert!(total >= 14, "plan has {total} pairs");
    let pid_file = dir.join("pid");

    // Session 1: 10 labels, one undo, quit.
    tmux.start("one", dir, &pid_file);
    let mut screen = tmux.wait_text("one", &format!(" 0/{total} done"));
    let keys = [
        "Left", "Right", "Down", "s", "a", "d", "=", "x", "Left", "Right",
    ];
    let answers = [
        Answer::Ordinal(Ordinal::AMore),
        Answer::Ordinal(Ordinal::BMore),
        Answer::Ordinal(Ordinal::Equal),
        Answer::Ordinal(Ordinal::Equal),
        Answer::Ordinal(Ordinal::AMore),
        Answer::Ordinal(Ordinal::BMore),
        Answer::Ordinal(Ordinal::Equal),
        Answer::Skip,
        Answer::Ordinal(Ordinal::AMore),
        Answer::Ordinal(Ordinal::BMore),
    ];
    let mut expected = Vec::new();
    for (i, (key, answer)) in keys.iter().zip(answers).enumerate() {
        let pair = shown_pair(&screen);
        tmux.keys("one", key);
        screen = tmux.wait_text("one", &format!(" {}/{total} done", i + 1));
        assert_ne!(shown_pair(&screen), pair, "the next pair is shown");
        expected.push((pair, answer));
    }
    tmux.keys("one", "u");
    screen = tmux.wait_text("one", &format!(" 9/{total} done"));
    let undone = expected.pop().unwrap();
    assert_eq!(shown_pair(&screen), undone.0, "the undone pair is back");
    assert!(
        screen.contains("UNDONE: was B more traversable"),
        "{screen}"
    );
    tmux.keys("one", "q");
    let screen = tmux.wait_text("one", "WRIZZ-EXIT=0");
    assert!(
        screen.contains("9 labels this session (11 records)"),
        "{screen}"
    );

    let shards = list_shards(&dir.join("labels")).unwrap();
    assert_eq!(shards.len(), 1);
    let records = read_shard(&shards[0]).unwrap().records;
    assert_eq!(records.len(), 11, "10 labels and 1 retraction");
    match &records[10] {
        Record::Retract(r) => {
            assert_eq!(r.pair, undone.0);
            assert_eq!(r.annotator, "e2e");
        }
        other => panic!("last record should be the retraction: {other:?}"),
    }
    for r in &records[..10] {
        let Record::Label(l) = r else { panic!("{r:?}") };
        let planned = plan.pairs.iter().find(|p| p.id == l.pair).unwrap();
        assert_eq!((&l.a, &l.b, l.kind), (&planned.a, &planned.b, planned.kind));
        assert_eq!(l.annotator, "e2e");
        assert!(l.time.ends_with('Z') && l.time.len() == 24, "{}", l.time);
    }
    let mut want = expected.clone();
    want.sort();
    assert_eq!(effective(&shards), want);

    // Session 2: resumes at 9, labels two, then is killed with SIGKILL.
    tmux.start("two", dir, &pid_file);
    let mut screen = tmux.wait_text("two", &format!(" 9/{total} done"));
    assert_eq!(
        shown_pair(&screen),
        undone.0,
        "the undone pair is first again"
    );
    for (i, key) in ["d", "a"].iter().enumerate() {
        let pair = shown_pair(&screen);
        tmux.keys("two", key);
        screen = tmux.wait_text("two", &format!(" {}/{total} done", 10 + i));
        let answer = if *key == "d" {
            Answer::Ordinal(Ordinal::BMore)
        } else {
            Answer::Ordinal(Ordinal::AMore)
        };
        expected.push((pair, answer));
    }
    let pid = labeler_pid(&pid_file);
    // A label in flight: its key may or may not be acknowledged before the kill.
    tmux.keys("two", "s");
    let killed = Command::new("kill").args(["-9", &pid]).status().unwrap();
    assert!(killed.success());
    // Nothing runs in a SIGKILLed process: the watchdog child puts the terminal back.
    tmux.wait_text("two", "the watchdog restored it");
    assert_eq!(
        tmux.modes("two"),
        (false, true),
        "alternate screen left, cursor shown after kill -9"
    );
    assert!(tmux.canonical("two"), "raw mode left on after kill -9");

    // Session 3: everything acknowledged is there.
    tmux.start("three", dir, &pid_file);
    let screen = tmux.wait_for("three", "the resumed session", |s| {
        s.contains(&format!(" 11/{total} done")) || s.contains(&format!(" 12/{total} done"))
    });
    let in_flight_saved = screen.contains(&format!(" 12/{total} done"));
    tmux.keys("three", "q");
    tmux.wait_text("three", "WRIZZ-EXIT=0");
    let shards = list_shards(&dir.join("labels")).unwrap();
    let got = effective(&shards);
    let mut want = expected.clone();
    want.sort();
    if in_flight_saved {
        assert_eq!(got.len(), 12);
        for w in &want {
            assert!(got.contains(w), "lost {w:?}");
        }
    } else {
        assert_eq!(got, want);
    }
    // The session that only quit wrote no shard of its own.
    let nonempty = shards
        .iter()
        .filter(|s| std::fs::metadata(s).unwrap().len() > 0)
        .count();
    assert_eq!(nonempty, 2, "{shards:?}");
}

/// Whether process `pid` is gone (or a zombie nobody has reaped yet).
fn process_gone(pid: &str) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(')')
            .next()
            .is_some_and(|rest| rest.trim_start().starts_with('Z')),
    }
}

#[test]
fn a_terminal_that_goes_away_ends_the_session_and_keeps_the_shard() {
    // An SSH drop or a closed tmux pane: the pty vanishes under the labeler. crossterm then
    // spins inside event::poll forever (crossterm#793); without the hangup watcher the
    // labeler stayed alive at 100% CPU.
    let (tmux, tmp, plan) = setup();
    let dir = tmp.path();
    let total = plan.pairs.len();
    let pid_file = dir.join("pid");
    tmux.start("gone", dir, &pid_file);
    tmux.wait_text("gone", &format!(" 0/{total} done"));
    tmux.keys("gone", "Right");
    tmux.wait_text("gone", &format!(" 1/{total} done"));
    let pid = labeler_pid(&pid_file);
    tmux.cmd(&["kill-session", "-t", "gone"]);
    let t0 = std::time::Instant::now();
    while !process_gone(&pid) && t0.elapsed() < Duration::from_secs(15) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let alive = !process_gone(&pid);
    if alive {
        let _ = Command::new("kill").args(["-9", &pid]).status();
    }
    assert!(
        !alive,
        "the labeler still runs 15 s after its terminal went away"
    );
    let shards = list_shards(&dir.join("labels")).unwrap();
    let got = effective(&shards);
    assert_eq!(got.len(), 1, "the acknowledged label is in the shard");
    assert_eq!(got[0].1, Answer::Ordinal(Ordinal::BMore));
    // The pair on screen went back to the team: no claim or session file is left behind to
    // hold it for the lease.
    let left: Vec<String> = std::fs::read_dir(dir.join("labels/.claims"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".claim") || n.ends_with(".session"))
        .collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}

#[test]
fn sigterm_and_sighup_restore_the_terminal_and_keep_the_shard() {
    let (tmux, tmp, plan) = setup();
    let dir = tmp.path();
    let total = plan.pairs.len();
    let pid_file = dir.join("pid");
    for (round, signal) in ["TERM", "HUP"].iter().enumerate() {
        let name = format!("sig{signal}");
        tmux.start(&name, dir, &pid_file);
        let done_before = 2 * round;
        tmux.wait_text(&name, &format!(" {done_before}/{total} done"));
        assert_eq!(
            tmux.modes(&name),
            (true, false),
            "alternate screen, cursor hidden"
        );
        for i in 1..=2 {
            tmux.keys(&name, "Right");
            tmux.wait_text(&name, &format!(" {}/{total} done", done_before + i));
        }
        let pid = labeler_pid(&pid_file);
        let sent = Command::new("kill")
            .args([&format!("-{signal}"), &pid])
            .status()
            .unwrap();
        assert!(sent.success());
        let screen = tmux.wait_text(&name, "TTY=");
        assert!(screen.contains("WRIZZ-EXIT=0"), "{screen}");
        assert!(
            screen.contains(&format!("stopped by SIG{signal}")),
            "{screen}"
        );
        assert_restored(&tmux, &name, &screen);
    }
    let shards = list_shards(&dir.join("labels")).unwrap();
    assert_eq!(shards.len(), 2, "one shard per session");
    let got = effective(&shards);
    assert_eq!(got.len(), 4);
    assert!(got
        .iter()
        .all(|(_, a)| *a == Answer::Ordinal(Ordinal::BMore)));
}

#[test]
// The labeler reads WRIZZ_TEST_PANIC_AFTER only in debug builds (what `cargo test` builds).
#[cfg_attr(
    not(debug_assertions),
    ignore = "the panic hook for tests exists in debug builds only"
)]
fn a_panic_restores_the_terminal_and_keeps_the_shard() {
    let (tmux, tmp, plan) = setup();
    let dir = tmp.path();
    let total = plan.pairs.len();
    let pid_file = dir.join("pid");
    let env = "WRIZZ_TEST_PANIC_AFTER=3";
    tmux.start_env("panic", dir, &pid_file, "plan.json", env);
    tmux.wait_text("panic", &format!(" 0/{total} done"));
    for (i, key) in ["a", "d"].iter().enumerate() {
        tmux.keys("panic", key);
        tmux.wait_text("panic", &format!(" {}/{total} done", i + 1));
    }
    tmux.keys("panic", "s");
    let screen = tmux.wait_text("panic", "TTY=");
    assert!(screen.contains("a panic on purpose"), "{screen}");
    assert!(screen.contains("WRIZZ-EXIT=101"), "{screen}");
    assert_restored(&tmux, "panic", &screen);
    // The panic hook restored the terminal and disarmed the watchdog, which stays quiet.
    assert!(!screen.contains("watchdog"), "{screen}");
    let shards = list_shards(&dir.join("labels")).unwrap();
    let answers: Vec<Answer> = effective(&shards).into_iter().map(|(_, a)| a).collect();
    assert_eq!(
        answers.len(),
        3,
        "the label that preceded the panic is saved"
    );
    for want in [Ordinal::AMore, Ordinal::BMore, Ordinal::Equal] {
        assert!(answers.contains(&Answer::Ordinal(want)), "{answers:?}");
    }
}

#[test]
fn a_corrupt_image_shows_a_placeholder_can_be_skipped_and_is_listed_at_quit() {
    let (tmux, tmp, plan) = setup();
    let dir = tmp.path();
    let total = plan.pairs.len();
    let first = &plan.pairs[0];
    std::fs::write(dir.join(&first.a.image), b"truncated").unwrap();
    let pid_file = dir.join("pid");
    tmux.start("bad", dir, &pid_file);
    let screen = tmux.wait_text("bad", "press x to skip this pair");
    assert!(screen.contains("changed since it was planned"), "{screen}");
    assert_eq!(shown_pair(&screen), first.id);
    tmux.keys("bad", "x");
    tmux.wait_text("bad", &format!(" 1/{total} done"));
    tmux.keys("bad", "q");
    let screen = tmux.wait_text("bad", "TTY=");
    assert!(screen.contains("WRIZZ-EXIT=0"), "{screen}");
    assert!(
        screen.contains("images that could not be shown:"),
        "{screen}"
    );
    assert!(screen.contains(&first.a.image), "{screen}");
    let got = effective(&list_shards(&dir.join("labels")).unwrap());
    assert_eq!(got, vec![(first.id.clone(), Answer::Skip)]);
}

#[test]
fn an_image_directory_is_planned_on_the_fly_and_resumes() {
    let tmux = Tmux::new();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    write_dataset(dir);
    // The same images give the same plan as `wrizz plan` with default settings.
    let expected = Plan::new(
        scan_images(&dir.join("images")).unwrap(),
        PlanSettings::default(),
    )
    .unwrap();
    let total = expected.pairs.len();
    let pid_file = dir.join("pid");
    tmux.start_with("dir1", dir, &pid_file, "images");
    let screen = tmux.wait_text("dir1", &format!(" 0/{total} done"));
    assert_eq!(shown_pair(&screen), expected.pairs[0].id);
    tmux.keys("dir1", "a");
    tmux.wait_text("dir1", &format!(" 1/{total} done"));
    tmux.keys("dir1", "q");
    tmux.wait_text("dir1", "WRIZZ-EXIT=0");
    tmux.start_with("dir2", dir, &pid_file, "images");
    let screen = tmux.wait_text("dir2", &format!(" 1/{total} done"));
    assert_eq!(shown_pair(&screen), expected.pairs[1].id);
    tmux.keys("dir2", "q");
    tmux.wait_text("dir2", "WRIZZ-EXIT=0");
}

#[test]
fn a_missing_plan_or_folder_is_named_as_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let gone = tmp.path().join("nonexist.json");
    let err = common::fails(&["label", common::s(&gone), "-n", "x"]);
    assert!(
        err.contains("nonexist.json does not exist") && err.contains("wrizz plan"),
        "{err}"
    );
}

#[test]
fn finishing_the_plan_with_model_says_the_next_session_adds_the_round() {
    let tmux = Tmux::new();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    common::write_pngs(&dir.join("images"), 2, 48, 32);
    let plan = Plan::new(scan_images(dir).unwrap(), PlanSettings::default()).unwrap();
    plan.save(&dir.join("plan.json")).unwrap();
    let total = plan.pairs.len();
    // Not loaded while pairs are left: any existing path will do.
    std::fs::create_dir(dir.join("run")).unwrap();
    let script = format!(
        "env TERM=xterm-256color '{BIN}' label plan.json -n e2e --shard-dir labels --model run --budget 7; echo WRIZZ-EXIT=$?; sleep 120"
    );
    tmux.0.start("model", (160, 48), dir, &script);
    for i in 0..total {
        tmux.wait_text("model", &format!(" {i}/{total} done"));
        tmux.keys("model", "a");
    }
    tmux.wait_text("model", &format!("All {total} pairs are done"));
    tmux.keys("model", "q");
    let screen = tmux.wait_text("model", "WRIZZ-EXIT=0");
    let flat = screen.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(
        flat.contains(
            "the plan is done: run the same command again to add the next active round of 7 pairs"
        ),
        "{screen}"
    );
    assert_eq!(
        Plan::load(&dir.join("plan.json")).unwrap(),
        plan,
        "no round added yet"
    );
}
