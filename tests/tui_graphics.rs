//! End to end: `wrizz label` with terminal graphics, in a pseudo-terminal this test plays the
//! terminal for: a forced kitty session transmits full-resolution images and deletes every one
//! of them at quit; auto picks the protocol a terminal answers with, and half-blocks when the
//! terminal stays silent or the session is inside tmux.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use wrizz::labels::plan::{scan_images, Plan, PlanSettings};
use wrizz::labels::shard::{list_shards, read_shard};

/// The test pty (one file for the lib's unit tests, this file and the benches).
#[path = "common/pty.rs"]
mod testpty;

const BIN: &str = env!("CARGO_BIN_EXE_wrizz");

fn write_dataset(dir: &Path) -> Plan {
    let images = dir.join("images");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..6u32 {
        let img = image::RgbImage::from_fn(48, 32, |x, y| {
            image::Rgb([(x * 5 + i * 20) as u8, (y * 7) as u8, (i * 25) as u8])
        });
        img.save(images.join(format!("frame{i:02}.png"))).unwrap();
    }
    let plan = Plan::new(scan_images(dir).unwrap(), PlanSettings::default()).unwrap();
    plan.save(&dir.join("plan.json")).unwrap();
    plan
}

/// How the fake terminal answers the start-up graphics query.
#[derive(Clone, Copy, PartialEq)]
enum Answer {
    Silent,
    Kitty,
}

/// The labeler on a pty whose other side this struct reads (everything the labeler prints)
/// and writes (keys, query answers).
struct Session {
    child: Child,
    keys: File,
    out: Arc<Mutex<Vec<u8>>>,
}

extern "C" {
    fn setsid() -> i32;
    fn ioctl(fd: i32, request: u64, ...) -> i32;
}
const TIOCSCTTY: u64 = 0x540E;

impl Session {
    fn start(dir: &Path, args: &[&str], envs: &[(&str, &str)], answer: Answer) -> Session {
        // 120x40 cells of 10x20 pixels (the window-size ioctl reports the pixels).
        let (master, slave_in, slave_out) = testpty::open_sized(120, 40, 1200, 800);
        let slave_err = slave_out.try_clone().unwrap();
        let mut cmd = Command::new(BIN);
        cmd.current_dir(dir)
            .args(["label", "plan.json", "--annotator", "pty"])
            .args(args)
            .env_remove("TMUX")
            .env_remove("WRIZZ_GRAPHICS")
            .env_remove("TERM_PROGRAM")
            .env("TERM", "xterm-256color")
            .env("COLORTERM", "truecolor")
            .stdin(Stdio::from(slave_in))
            .stdout(Stdio::from(slave_out))
            .stderr(Stdio::from(slave_err));
        for (k, v) in envs {
            cmd.env(k, v);
        }
        // SAFETY: setsid and ioctl are async-signal-safe; the pty becomes the child's
        // controlling terminal, so its /dev/tty is this pty and not the test runner's.
        unsafe {
            cmd.pre_exec(|| {
                setsid();
                if ioctl(0, TIOCSCTTY, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().expect("spawn wrizz");
        drop(cmd); // closes this side's copies of the slave
        let out = Arc::new(Mutex::new(Vec::new()));
        let mut reader = master.try_clone().unwrap();
        let mut answerer = master.try_clone().unwrap();
        let sink = Arc::clone(&out);
        std::thread::spawn(move || {
            let mut buf = [0u8; 65536];
            let mut answered = false;
            // Ends with EIO once the labeler exits and the slave closes.
            while let Ok(n) = reader.read(&mut buf) {
                if n == 0 {
                    break;
                }
                let mut all = sink.lock().unwrap();
                all.extend_from_slice(&buf[..n]);
                if answer == Answer::Kitty && !answered && contains(&all, b"\x1b[5n") {
                    answered = true;
                    let _ = answerer.write_all(
                        b"\x1b_Gi=31;OK\x1b\\\x1b_Gi=32;OK\x1b\\\x1b[?62;4c\x1b[6;20;10t\x1b[0n",
                    );
                }
            }
        });
        Session {
            child,
            keys: master,
            out,
        }
    }

    fn output(&self) -> Vec<u8> {
        self.out.lock().unwrap().clone()
    }

    fn wait_for(&self, what: &str, pred: impl Fn(&[u8]) -> bool) {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(20) {
            if pred(&self.output()) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!(
            "timed out waiting for {what}; output tail: {:?}",
            String::from_utf8_lossy(&tail(&self.output()))
        );
    }

    fn key(&mut self, k: &str) {
        // The labeler takes no answer within 150 ms of a pair coming into view.
        std::thread::sleep(Duration::from_millis(200));
        self.keys.write_all(k.as_bytes()).unwrap();
    }

    fn quit(mut self) -> Vec<u8> {
        self.key("q");
        let t0 = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "wrizz exited with {status}");
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "wrizz did not quit");
            std::thread::sleep(Duration::from_millis(20));
        }
        // Let the reader drain what was written before the exit.
        std::thread::sleep(Duration::from_millis(200));
        self.output()
    }
}

fn contains(hay: &[u8], needle: &[u8]) -> bool {
    hay.windows(needle.len()).any(|w| w == needle)
}

fn count(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len()).filter(|w| *w == needle).count()
}

fn tail(b: &[u8]) -> Vec<u8> {
    b[b.len().saturating_sub(600)..].to_vec()
}

/// Kitty image ids transmitted (`i=<id>,a=T`).
fn transmitted_ids(out: &str) -> Vec<String> {
    out.match_indices(",a=T,U=1")
        .map(|(at, _)| {
            let start = out[..at].rfind("i=").unwrap() + 2;
            out[start..at].to_string()
        })
        .collect()
}

fn records(dir: &Path) -> usize {
    list_shards(&dir.join("labels"))
        .unwrap_or_default()
        .iter()
        .map(|s| read_shard(s).unwrap().records.len())
        .sum()
}

#[test]
fn forced_kitty_transmits_full_resolution_and_deletes_its_images_at_quit() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let mut s = Session::start(tmp.path(), &["--graphics", "kitty"], &[], Answer::Silent);
    s.wait_for("a kitty transmission", |o| contains(o, b",a=T,U=1,f=32"));
    let out = String::from_utf8_lossy(&s.output()).to_string();
    // Full resolution: several pixels per cell (10x20 here, 8x16 as the 48x32 sources are
    // smaller than the panel and kitty enlarges them itself), not one pixel per cell.
    let at = out.find(",a=T,U=1,f=32,").unwrap();
    let params = &out[at..at + 60];
    let field = |k: &str| -> u32 {
        let i = params.find(k).unwrap() + k.len();
        params[i..].split(',').next().unwrap().parse().unwrap()
    };
    let (px_w, cells_w) = (field("s="), field("c="));
    assert_eq!(px_w % cells_w, 0, "{params}");
    assert!([8, 10].contains(&(px_w / cells_w)), "{params}");
    // A label goes through as usual and the next pair's image is transmitted too.
    s.key("d");
    let t0 = Instant::now();
    while records(tmp.path()) < 1 {
        assert!(t0.elapsed() < Duration::from_secs(20), "no label written");
        std::thread::sleep(Duration::from_millis(20));
    }
    s.wait_for("the next pair's image", |o| count(o, b",a=T,U=1") >= 2);
    let out = String::from_utf8_lossy(&s.quit()).to_string();
    let ids = transmitted_ids(&out);
    assert!(ids.len() >= 2, "{ids:?}");
    let leave = out
        .rfind("\x1b[?1049l")
        .expect("the alternate screen was left");
    for id in &ids {
        let del = format!("\x1b_Ga=d,d=I,i={id},q=2;\x1b\\");
        let at = out
            .rfind(&del)
            .unwrap_or_else(|| panic!("image {id} never deleted"));
        assert!(at < leave, "image {id} deleted after leaving the screen");
    }
    assert_eq!(records(tmp.path()), 1);
}

#[test]
fn auto_uses_the_protocol_the_terminal_answers() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    let s = Session::start(tmp.path(), &[], &[], Answer::Kitty);
    s.wait_for("the query", |o| contains(o, b"\x1b_Gi=31,s=1,v=1,a=q"));
    s.wait_for("a kitty transmission", |o| contains(o, b",a=T,U=1"));
    // The terminal said it inflates zlib (the `o=z` probe): images go compressed.
    assert!(
        contains(&s.output(), b",a=T,U=1,f=32,o=z,"),
        "not compressed"
    );
    let out = s.quit();
    assert!(contains(&out, b"\x1b_Ga=d,d=I,i="), "no delete at quit");
}

#[test]
fn auto_falls_back_to_halfblocks_on_silence_and_skips_the_query_in_tmux() {
    let tmp = tempfile::tempdir().unwrap();
    write_dataset(tmp.path());
    // A terminal that never answers: half-blocks after the bounded wait.
    let s = Session::start(tmp.path(), &[], &[], Answer::Silent);
    s.wait_for("half-blocks", |o| contains(o, "▀".as_bytes()));
    let out = s.quit();
    assert!(
        contains(&out, b"\x1b[16t"),
        "auto outside tmux did not query"
    );
    assert!(
        !contains(&out, b",a=T"),
        "a kitty image with no kitty terminal"
    );
    // Inside tmux: no query at all, half-blocks even if the terminal would answer kitty.
    let s = Session::start(
        tmp.path(),
        &[],
        &[("TMUX", "/tmp/tmux-0/default,1,0")],
        Answer::Kitty,
    );
    s.wait_for("half-blocks", |o| contains(o, "▀".as_bytes()));
    let out = s.quit();
    assert!(
        !contains(&out, b"\x1b[16t"),
        "queried the terminal inside tmux"
    );
    assert!(!contains(&out, b"\x1b_G"), "graphics inside tmux");
    // WRIZZ_GRAPHICS=halfblocks outside tmux: no query either.
    let s = Session::start(
        tmp.path(),
        &[],
        &[("WRIZZ_GRAPHICS", "halfblocks")],
        Answer::Kitty,
    );
    s.wait_for("half-blocks", |o| contains(o, "▀".as_bytes()));
    let out = s.quit();
    assert!(
        !contains(&out, b"\x1b[16t"),
        "queried despite WRIZZ_GRAPHICS=halfblocks"
    );
}

#[test]
fn a_bad_wrizz_graphics_value_is_named_as_the_variables() {
    let run = |envs: &[(&str, &str)], args: &[&str]| {
        let out = Command::new(BIN)
            .args(["label", "missing-plan.json"])
            .args(args)
            .envs(envs.iter().copied())
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (code, err) = run(&[("WRIZZ_GRAPHICS", "Kitty")], &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("environment variable WRIZZ_GRAPHICS") && err.contains("\"Kitty\""),
        "{err}"
    );
    // Set to nothing, the variable counts as unset: the command runs (and fails on its plan).
    let (code, err) = run(&[("WRIZZ_GRAPHICS", "")], &["-n", "a"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("missing-plan.json") && !err.contains("WRIZZ_GRAPHICS"),
        "{err}"
    );
    // A bad value typed on the command line is the flag's, even with the variable set.
    let (code, err) = run(&[("WRIZZ_GRAPHICS", "Kitty")], &["--graphics", "foo"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("'foo'") && !err.contains("WRIZZ_GRAPHICS"),
        "{err}"
    );
}
