//! A private tmux server for driving the real labeler by keystrokes and reading its screen.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A tmux server on its own socket, killed when dropped.
pub struct Tmux {
    socket: String,
}

impl Tmux {
    /// Fails with how to get tmux when it is missing.
    pub fn new() -> Tmux {
        let ok = Command::new("tmux").arg("-V").output();
        if !ok.map(|o| o.status.success()).unwrap_or(false) {
            panic!(
                "tmux is not installed: run `make test`, which installs it (apt-get install tmux)"
            );
        }
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        Tmux {
            socket: format!("wrizz-test-{}-{nanos}", std::process::id()),
        }
    }

    /// Runs `tmux ARGS` on this server, asserting success; returns stdout.
    pub fn cmd(&self, args: &[&str]) -> String {
        let out = Command::new("tmux")
            .args(["-L", &self.socket, "-f", "/dev/null"])
            .args(args)
            .output()
            .expect("running tmux");
        assert!(
            out.status.success(),
            "tmux {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    /// Starts the shell command `script` in `dir` in a new `cols` x `rows` session `name`.
    pub fn start(&self, name: &str, (cols, rows): (u16, u16), dir: &Path, script: &str) {
        let script = format!("cd '{}' && {script}", dir.display());
        self.cmd(&[
            "new-session",
            "-d",
            "-x",
            &cols.to_string(),
            "-y",
            &rows.to_string(),
            "-s",
            name,
            "sh",
            "-c",
            &script,
        ]);
    }

    /// The screen's text, without colours.
    pub fn screen(&self, name: &str) -> String {
        self.cmd(&["capture-pane", "-p", "-t", name])
    }

    /// Polls the screen until `pred` holds, or fails with the screen after 30 s.
    pub fn wait_for(&self, name: &str, what: &str, pred: impl Fn(&str) -> bool) -> String {
        let start = Instant::now();
        loop {
            let s = self.screen(name);
            if pred(&s) {
                return s;
            }
            if start.elapsed() > Duration::from_secs(30) {
                panic!("timed out waiting for {what}; screen:\n{s}");
            }
            std::thread::sleep(Duration::from_millis(40));
        }
    }

    pub fn wait_text(&self, name: &str, text: &str) -> String {
        self.wait_for(name, text, |s| s.contains(text))
    }

    /// Sends one key (tmux key name, e.g. `Left`, `q`), once the pictures on screen are
    /// decoded: as a person would, since the labeler takes no judgement of a pair still loading.
    pub fn keys(&self, name: &str, key: &str) {
        self.wait_for(name, "the pictures to load", |s| !s.contains("loading "));
        // The labeler takes no key within MIN_VIEW_MS of a pair coming into view.
        std::thread::sleep(Duration::from_millis(200));
        self.cmd(&["send-keys", "-t", name, key]);
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = Command::new("tmux")
            .args(["-L", &self.socket, "kill-server"])
            .output();
    }
}
