//! Ends the labeler when its terminal goes away (an SSH drop, a closed tmux pane) or a stop
//! signal arrives, even if the main thread is stuck.
//!
//! Why a thread: crossterm 0.29's event source spins forever once its tty is gone (it stays
//! readable while `read` returns 0 or EIO; crossterm issue #793), and `event::poll` then never
//! returns, timeout or not. The main loop would never look at its signal flags again, so the
//! process would burn a core until someone kills it with -9. This thread polls the tty for
//! POLLHUP and watches the signal flags; it raises `gone` so a healthy main loop stops on its
//! own, and if the loop has not stopped within `GRACE` it waits for any shard append in
//! flight, puts the terminal back as far as that is still possible, and exits the process.

use std::io::Write;
use std::os::fd::RawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How often the tty and the flags are looked at.
const EVERY: Duration = Duration::from_millis(200);

/// How long a healthy main loop gets to stop by itself before the process is ended.
const GRACE: Duration = Duration::from_millis(1500);

/// The exit status after a hangup, as a shell reports death by SIGHUP (128 + 1).
pub const HANGUP_STATUS: i32 = 129;

/// What the watcher shares with the main loop.
#[derive(Clone)]
pub struct Shared {
    /// Raised by the watcher when the terminal is gone; the main loop stops on it.
    pub gone: Arc<AtomicBool>,
    /// Raised by the main loop once it has left its loop: the watcher then does nothing.
    pub stopped: Arc<AtomicBool>,
    /// Held by the main loop around each shard append, so the process never ends in the
    /// middle of one.
    pub append: Arc<Mutex<()>>,
}

impl Shared {
    pub fn new() -> Shared {
        Shared {
            gone: Arc::new(AtomicBool::new(false)),
            stopped: Arc::new(AtomicBool::new(false)),
            append: Arc::new(Mutex::new(())),
        }
    }
}

impl Default for Shared {
    fn default() -> Self {
        Shared::new()
    }
}

/// The running watcher; stops when dropped.
pub struct Watcher {
    shared: Shared,
    handle: Option<JoinHandle<()>>,
}

impl Drop for Watcher {
    fn drop(&mut self) {
        self.shared.stopped.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Whether the terminal on `fd` has hung up (POLLHUP, POLLERR or POLLNVAL). Asks for no
/// events, so it never competes with crossterm for input bytes.
pub fn hung_up(fd: RawFd) -> bool {
    let mut p = libc::pollfd {
        fd,
        events: 0,
        revents: 0,
    };
    // SAFETY: one valid pollfd, a zero timeout.
    let n = unsafe { libc::poll(&mut p, 1, 0) };
    n > 0 && p.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0
}

/// The descriptor crossterm reads keys from: stdin when it is a terminal.
fn tty_fd() -> Option<RawFd> {
    // SAFETY: isatty only inspects the descriptor.
    (unsafe { libc::isatty(0) } == 1).then_some(0)
}

/// Starts the watcher. `signals` are the labeler's stop flags (SIGTERM, SIGHUP, …);
/// `before_exit` runs before a forced exit (the terminal put back, the session's claims
/// released); `message` is printed to stderr then.
pub fn watch(
    shared: &Shared,
    signals: Vec<(&'static str, Arc<AtomicBool>)>,
    before_exit: Box<dyn Fn() + Send>,
    message: String,
) -> Watcher {
    let fd = tty_fd();
    let s = shared.clone();
    let handle = std::thread::Builder::new()
        .name("wrizz-hangup".into())
        .spawn(move || {
            let mut since: Option<(Instant, i32)> = None;
            while !s.stopped.load(Ordering::SeqCst) {
                if since.is_none() {
                    if fd.is_some_and(hung_up) {
                        s.gone.store(true, Ordering::SeqCst);
                        since = Some((Instant::now(), HANGUP_STATUS));
                    } else if let Some((name, _)) =
                        signals.iter().find(|(_, f)| f.load(Ordering::Relaxed))
                    {
                        since = Some((Instant::now(), 128 + signal_number(name)));
                    }
                }
                if let Some((t, status)) = since {
                    if t.elapsed() >= GRACE {
                        // Never exit half-way through an append; hold the lock until exit so
                        // no new append starts either.
                        let _held = s.append.lock().unwrap_or_else(|e| e.into_inner());
                        if s.stopped.load(Ordering::SeqCst) {
                            return;
                        }
                        before_exit();
                        // Not eprintln!: it panics when stderr is a dead tty (EIO).
                        let _ = writeln!(std::io::stderr(), "{message}");
                        std::process::exit(status);
                    }
                }
                std::thread::sleep(EVERY);
            }
        })
        .ok();
    Watcher {
        shared: shared.clone(),
        handle,
    }
}

fn signal_number(name: &str) -> i32 {
    match name {
        "SIGHUP" => libc::SIGHUP,
        "SIGINT" => libc::SIGINT,
        "SIGQUIT" => libc::SIGQUIT,
        _ => libc::SIGTERM,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::fd::IntoRawFd;

    /// (master, slave) descriptors of a fresh pty, owned by the caller.
    fn openpty() -> (RawFd, RawFd) {
        let (master, slave, _out) = crate::tui::testpty::open();
        (master.into_raw_fd(), slave.into_raw_fd())
    }

    #[test]
    fn a_pty_whose_master_closed_has_hung_up() {
        let (master, slave) = openpty();
        assert!(!hung_up(slave), "a live pty has not hung up");
        // SAFETY: closing descriptors this test owns.
        unsafe { libc::close(master) };
        assert!(
            hung_up(slave),
            "the slave reports POLLHUP once the master is gone"
        );
        unsafe { libc::close(slave) };
    }

    #[test]
    fn a_closed_descriptor_counts_as_gone() {
        let (master, slave) = openpty();
        unsafe {
            libc::close(master);
            libc::close(slave);
        }
        assert!(hung_up(slave), "POLLNVAL on a closed descriptor");
    }

    #[test]
    fn a_stopped_main_loop_lets_the_watcher_end_quietly() {
        let shared = Shared::new();
        let flag = Arc::new(AtomicBool::new(true));
        let w = watch(
            &shared,
            vec![("SIGTERM", flag)],
            Box::new(|| {}),
            String::new(),
        );
        // Dropping marks the loop stopped and joins: the raised flag must not end the process.
        drop(w);
        assert!(shared.stopped.load(Ordering::SeqCst));
    }
}
