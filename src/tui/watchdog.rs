//! Puts the terminal back when the labeler dies without a chance to do it itself (`kill -9`,
//! the OOM killer). No process can run code after SIGKILL, so a small child process does it:
//! it saves the terminal's settings before the labeler enters raw mode, then blocks reading a
//! pipe from the labeler. The kernel closes that pipe however the labeler ends. A clean exit
//! first writes a "restored" byte; end-of-file without it means nobody restored the terminal,
//! so the watchdog leaves the alternate screen, shows the cursor and restores the settings.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};

/// The hidden subcommand that runs the watchdog (see `main.rs`).
pub const SUBCOMMAND: &str = "__tty-watchdog";

/// Sent by the labeler after it restored the terminal itself.
const RESTORED: u8 = b'r';

/// Sent by the watchdog once the settings are saved, so raw mode comes after the save.
const READY: &str = "ready";

/// The labeler's end of the watchdog.
pub struct Watchdog {
    pipe: ChildStdin,
    child: Child,
}

impl Watchdog {
    /// Starts `exe SUBCOMMAND` and waits until it saved the terminal settings. `None` when it
    /// cannot (no controlling terminal, say): the labeler then runs without a watchdog, as
    /// every ordinary exit restores the terminal anyway.
    pub fn start(exe: &Path) -> Option<Watchdog> {
        let mut child = Command::new(exe)
            .arg(SUBCOMMAND)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .ok()?;
        let mut line = String::new();
        let ready = child
            .stdout
            .take()
            .map(|out| BufReader::new(out).read_line(&mut line).is_ok())
            .unwrap_or(false);
        let pipe = child.stdin.take();
        match pipe {
            Some(pipe) if ready && line.trim() == READY => Some(Watchdog { pipe, child }),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                None
            }
        }
    }

    /// Tells the watchdog the terminal is restored, so it exits without touching it.
    pub fn disarm(mut self) {
        let _ = self.pipe.write_all(&[RESTORED]);
        let _ = self.pipe.flush();
        drop(self.pipe);
        // Reaped here on a normal exit; after a panic the process ends soon anyway.
        let _ = self.child.try_wait();
    }
}

/// What the watchdog does once its pipe closes, decided from what it read.
#[derive(Debug, PartialEq, Eq)]
pub enum Verdict {
    /// The labeler restored the terminal: leave it alone.
    Restored,
    /// The labeler died with the terminal still in its hands.
    Abandoned,
}

/// Reads the pipe to its end.
pub fn wait_for_verdict(mut pipe: impl Read) -> Verdict {
    let mut buf = [0u8; 16];
    loop {
        match pipe.read(&mut buf) {
            Ok(0) => return Verdict::Abandoned,
            Ok(n) if buf[..n].contains(&RESTORED) => return Verdict::Restored,
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return Verdict::Abandoned,
        }
    }
}

/// True when `now` still has the labeler's raw mode, recognisable by signal keys (ISIG) being
/// off. A shell's line editor turns echo and canonical mode off too, but keeps ISIG: a shell
/// that already took the terminal back (bash restores it after a job dies of a signal) is
/// left alone rather than having its line editing undone.
pub fn still_raw(now: &libc::termios) -> bool {
    now.c_lflag & libc::ISIG == 0
}

/// Leaves the alternate screen, shows the cursor, resets colours.
pub const RESET_SEQUENCE: &str = "\x1b[0m\x1b[?25h\x1b[?1049l";

/// The message shown after the watchdog restored the terminal.
pub const MESSAGE: &str = "wrizz label ended without restoring the terminal (killed?); the watchdog restored it.\r\nEvery acknowledged label is in the shard: run the same command to resume.\r\n";

/// The watchdog's main: save, signal ready, wait, restore if abandoned.
pub fn run() -> anyhow::Result<()> {
    // After the labeler dies the shell takes the foreground back, which makes this process a
    // background one: without ignoring SIGTTOU its tcsetattr and writes would stop it. SIGHUP
    // and SIGINT are ignored so a dropped connection or a stray ^C does not end it before the
    // labeler does.
    // SAFETY: setting a signal's disposition to SIG_IGN has no preconditions.
    unsafe {
        libc::signal(libc::SIGTTOU, libc::SIG_IGN);
        libc::signal(libc::SIGHUP, libc::SIG_IGN);
        libc::signal(libc::SIGINT, libc::SIG_IGN);
        libc::signal(libc::SIGQUIT, libc::SIG_IGN);
    }
    let mut tty = OpenOptions::new().read(true).write(true).open("/dev/tty")?;
    let saved = get_attrs(&tty).ok_or_else(|| anyhow::anyhow!("not a terminal"))?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{READY}")?;
        out.flush()?;
    }
    if wait_for_verdict(std::io::stdin().lock()) == Verdict::Restored {
        return Ok(());
    }
    if get_attrs(&tty).is_some_and(|now| still_raw(&now)) {
        set_attrs(&tty, &saved);
    }
    let _ = write!(tty, "{RESET_SEQUENCE}\r\n{MESSAGE}");
    let _ = tty.flush();
    Ok(())
}

fn get_attrs(tty: &File) -> Option<libc::termios> {
    use std::os::fd::AsRawFd;
    // SAFETY: termios is plain data; tcgetattr fills it or fails without touching memory
    // beyond it, and the fd is open for the call's duration.
    unsafe {
        let mut t: libc::termios = std::mem::zeroed();
        (libc::tcgetattr(tty.as_raw_fd(), &mut t) == 0).then_some(t)
    }
}

fn set_attrs(tty: &File, attrs: &libc::termios) {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid termios read earlier from the same terminal, and an open fd.
    unsafe {
        libc::tcsetattr(tty.as_raw_fd(), libc::TCSANOW, attrs);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restored_byte_before_end_of_file_disarms() {
        assert_eq!(wait_for_verdict(&b"r"[..]), Verdict::Restored);
        assert_eq!(wait_for_verdict(&b"xxr"[..]), Verdict::Restored);
    }

    #[test]
    fn end_of_file_alone_means_abandoned() {
        assert_eq!(wait_for_verdict(&b""[..]), Verdict::Abandoned);
        assert_eq!(wait_for_verdict(&b"zz"[..]), Verdict::Abandoned);
    }

    #[test]
    fn raw_mode_is_told_apart_from_a_line_editor() {
        // SAFETY: termios is plain data; all-zero is a valid value.
        let mut t: libc::termios = unsafe { std::mem::zeroed() };
        assert!(still_raw(&t), "cfmakeraw clears ISIG");
        // readline: no echo, no canonical mode, but signal keys on.
        t.c_lflag = libc::ISIG;
        assert!(!still_raw(&t));
    }

    #[test]
    fn a_watchdog_that_cannot_start_is_none() {
        assert!(Watchdog::start(Path::new("/nonexistent/wrizz")).is_none());
        // A program that never says ready (it exits at once) is not a watchdog either.
        assert!(Watchdog::start(Path::new("/bin/true")).is_none());
    }
}
