//! The run loop: terminal set-up and restore, events, effects (shard appends) and drawing.
//! Everything that decides anything lives in `app` and `screen`; this file only moves bytes and
//! turns what happens (keys, finished background work, re-read shards, time) into
//! `State::update` calls.

use std::io::{self, BufWriter, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex, Once};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossterm::event::{self, Event as TermEvent};
use crossterm::terminal::{self, EnterAlternateScreen, LeaveAlternateScreen};
use crossterm::{cursor, execute};
use ratatui::backend::CrosstermBackend;
use ratatui::layout::Rect;
use ratatui::Terminal;

use crate::labels::format::{now_utc, PlannedPair, Record};
use crate::labels::shard::{read_shard_dir, ShardWriter};
use crate::tui::app::{Clock, Effect, Event, State};
use crate::tui::background::Background;
use crate::tui::claims::store::ClaimStore;
use crate::tui::claims::RENEW_EVERY_S;
use crate::tui::graphics::{self, Graphics};
use crate::tui::halfblock::ColorMode;
use crate::tui::hangup;
use crate::tui::keys::action_for;
use crate::tui::prefetch::Expected;
use crate::tui::render;
use crate::tui::resume::resume;
use crate::tui::watchdog::Watchdog;

/// How often the shard directory is re-read for other sessions' labels.
pub const REFRESH_EVERY: Duration = Duration::from_secs(20);
/// How often pairs held by other sessions are tried again once nothing else is left.
const RETRY_HELD_EVERY: Duration = Duration::from_secs(1);

/// What a labeling session needs.
pub struct Session {
    pub pairs: Vec<PlannedPair>,
    /// Where the plan's relative image paths are resolved.
    pub images_root: PathBuf,
    pub shard_dir: PathBuf,
    pub annotator: String,
    /// Half-blocks or a graphics protocol (`--graphics`).
    pub graphics: Graphics,
}

/// What happened, printed after the terminal is restored.
#[derive(Debug)]
pub struct Summary {
    /// Effective labels this session (pairs answered; repeat answers apart).
    pub labels: usize,
    /// Second answers to repeat pairs this session, for self-agreement: not new labels.
    pub repeats: usize,
    /// Records appended (labels, re-labels, retractions).
    pub records: usize,
    pub shard: Option<PathBuf>,
    pub done: usize,
    pub total: usize,
    pub bad_images: Vec<(String, String)>,
    pub warnings: Vec<String>,
    /// Set when a signal ended the session.
    pub signal: Option<&'static str>,
}

impl Summary {
    pub fn print(&self, out: &mut impl Write) {
        // Errors are ignored: after SIGHUP there may be no terminal to print to.
        for w in &self.warnings {
            let _ = writeln!(out, "warning: {w}");
        }
        if let Some(sig) = self.signal {
            let _ = writeln!(out, "stopped by {sig}; every acknowledged label is saved");
        }
        let _ = match &self.shard {
            Some(p) => writeln!(
                out,
                "{}{} this session ({} record{}) in {}; {}/{} pairs done",
                crate::count(self.labels, "label", "labels"),
                match self.repeats {
                    0 => String::new(),
                    n => format!(
                        " and {}",
                        crate::count(n, "repeat answer", "repeat answers")
                    ),
                },
                self.records,
                if self.records == 1 { "" } else { "s" },
                p.display(),
                self.done,
                self.total
            ),
            None if self.done >= self.total => writeln!(
                out,
                "nothing to label: {}/{} pairs done",
                self.done, self.total
            ),
            None => writeln!(
                out,
                "0 labels this session; {}/{} pairs done, {} to go",
                self.done,
                self.total,
                self.total - self.done
            ),
        };
        if !self.bad_images.is_empty() {
            let _ = writeln!(out, "images that could not be shown:");
            for (name, why) in &self.bad_images {
                let _ = writeln!(out, "  {name}: {why}");
            }
        }
    }
}

/// The watchdog of the session on screen, disarmed by `restore_terminal`.
static WATCHDOG: Mutex<Option<Watchdog>> = Mutex::new(None);

/// Puts the terminal back: raw mode off, alternate screen left, cursor shown. Safe to call
/// more than once and when there is no terminal any more.
pub fn restore_terminal() {
    let _ = terminal::disable_raw_mode();
    let _ = execute!(io::stdout(), LeaveAlternateScreen, cursor::Show);
    let watchdog = WATCHDOG.lock().unwrap_or_else(|e| e.into_inner()).take();
    if let Some(w) = watchdog {
        w.disarm();
    }
}

/// Restores the terminal when dropped, on every way out of the loop (return, `?`, panic).
struct TerminalGuard;

impl Drop for TerminalGuard {
    fn drop(&mut self) {
        restore_terminal();
    }
}

fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            // Only the main thread owns the terminal; a prefetch thread's panic is caught and
            // becomes a placeholder, a refresh thread's only skips that refresh.
            if std::thread::current().name() == Some("main") {
                restore_terminal();
            }
            previous(info);
        }));
    });
}

fn signal_flags() -> Result<Vec<(&'static str, Arc<AtomicBool>)>> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGQUIT, SIGTERM};
    let mut flags = Vec::new();
    for (name, sig) in [
        ("SIGTERM", SIGTERM),
        ("SIGHUP", SIGHUP),
        ("SIGINT", SIGINT),
        ("SIGQUIT", SIGQUIT),
    ] {
        let flag = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(sig, Arc::clone(&flag))
            .with_context(|| format!("cannot install a {name} handler"))?;
        flags.push((name, flag));
    }
    Ok(flags)
}

/// A hook for tests/tui_e2e.rs, which drives the real binary: `WRIZZ_TEST_PANIC_AFTER=n` makes
/// the labeler panic once `n` records are written, to reach the panic path. Debug builds only
/// (what `cargo test` builds the binary as); a release build has no such variable.
#[cfg(debug_assertions)]
struct PanicAfter(Option<usize>);

#[cfg(debug_assertions)]
impl PanicAfter {
    fn from_env() -> Self {
        PanicAfter(
            std::env::var("WRIZZ_TEST_PANIC_AFTER")
                .ok()
                .and_then(|v| v.parse().ok()),
        )
    }

    fn check(&self, records_written: usize) {
        if self.0.is_some_and(|n| records_written >= n) {
            panic!("WRIZZ_TEST_PANIC_AFTER: a panic on purpose, after {records_written} records");
        }
    }
}

/// A hook for tests/tui_team.rs: `WRIZZ_TEST_DISK_FULL_AFTER=n` makes every shard append after
/// the first `n` fail as a full disk does (ENOSPC). Debug builds only, as `PanicAfter`.
#[cfg(debug_assertions)]
struct DiskFullAfter(Option<usize>);

#[cfg(debug_assertions)]
impl DiskFullAfter {
    fn from_env() -> Self {
        DiskFullAfter(
            std::env::var("WRIZZ_TEST_DISK_FULL_AFTER")
                .ok()
                .and_then(|v| v.parse().ok()),
        )
    }

    fn check(&self, appended: usize) -> Result<()> {
        match self.0 {
            Some(n) if appended >= n => Err(io::Error::from_raw_os_error(libc::ENOSPC))
                .context("WRIZZ_TEST_DISK_FULL_AFTER: appending to the shard"),
            _ => Ok(()),
        }
    }
}

/// Claims pairs until the next one is this session's or none is left (`State::to_claim`).
fn settle_claims(state: &mut State, claims: &mut ClaimStore, clock: &Clock) -> Result<()> {
    while let Some((id, key)) = state.to_claim() {
        let outcome = claims.claim(&key)?;
        state.update(Event::Claimed(id, outcome), clock);
    }
    Ok(())
}

/// The shard directory, created if only its last part is missing. A missing parent is more
/// likely a typo or an unmounted share than a wish for a new tree: an error before any pair.
fn prepare_shard_dir(dir: &std::path::Path) -> Result<()> {
    if dir.is_dir() {
        return Ok(());
    }
    let parent = crate::fsio::parent_dir(dir);
    if !parent.is_dir() {
        anyhow::bail!(
            "shard directory {} is missing and so is {}: create it (mkdir -p) or fix --shard-dir",
            dir.display(),
            parent.display()
        );
    }
    match std::fs::create_dir(dir) {
        // Another session of the team, starting at the same moment, made it.
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists && dir.is_dir() => Ok(()),
        r => r.with_context(|| format!("cannot create shard directory {}", dir.display())),
    }
}

/// Runs a labeling session in the terminal until the annotator quits, every pair is done and
/// they quit, or a signal arrives.
pub fn run(session: Session) -> Result<Summary> {
    let shards = read_shard_dir(&session.shard_dir)?;
    let warnings: Vec<String> = shards.iter().flat_map(|s| s.warnings.clone()).collect();
    let records: Vec<_> = shards.into_iter().map(|s| s.records).collect();
    let start = resume(&session.pairs, &records, &session.annotator);
    let total = start.done + start.pending.len();
    if start.pending.is_empty() && start.repeats.is_empty() {
        return Ok(Summary {
            labels: 0,
            repeats: 0,
            records: 0,
            shard: None,
            done: start.done,
            total,
            bad_images: vec![],
            warnings,
            signal: None,
        });
    }
    // The shard is created at the first record, so a session that labels nothing leaves no
    // empty file; the directory is checked (and this session's claims file written) now, so a
    // bad path fails before the screen opens.
    prepare_shard_dir(&session.shard_dir)?;
    // Shared with the hangup watcher, which releases the claims if it must end the process.
    let claims = Arc::new(Mutex::new(ClaimStore::open(
        &session.shard_dir,
        &session.annotator,
    )?));
    let lock_claims = || claims.lock().unwrap_or_else(|e| e.into_inner());
    let mut warnings = warnings;
    warnings.extend(lock_claims().take_warnings());
    let mut writer: Option<ShardWriter> = None;
    let every_pair: Vec<PlannedPair> = start
        .pending
        .iter()
        .chain(&start.repeats)
        .cloned()
        .collect();
    let expected = Expected::for_pairs(&every_pair, &session.images_root);
    let t0 = Instant::now();
    let clock = || Clock {
        ms: t0.elapsed().as_millis() as u64,
        utc: now_utc(),
    };
    let flags = signal_flags()?;
    #[cfg(debug_assertions)]
    let panic_after = PanicAfter::from_env();
    #[cfg(debug_assertions)]
    let disk_full = DiskFullAfter::from_env();
    // Before raw mode and before any event is read: auto may query the terminal (<= 200 ms).
    let graphics::Selected {
        choice,
        mut late_replies,
        ..
    } = graphics::select(session.graphics);
    let mut state = State::new(&session.annotator, start.pending, start.done, &clock())
        .claiming()
        .with_repeats(start.repeats)
        .drawn_with(ColorMode::from_env(), choice.setup());
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get().clamp(1, 3));
    let mut background = Background::new(expected, state.graphics, threads);

    install_panic_hook();
    if let Ok(exe) = std::env::current_exe() {
        *WATCHDOG.lock().unwrap_or_else(|e| e.into_inner()) = Watchdog::start(&exe);
    }
    terminal::enable_raw_mode()
        .context("cannot put the terminal in raw mode (is this a terminal?)")?;
    let guard = TerminalGuard;
    execute!(io::stdout(), EnterAlternateScreen, cursor::Hide)?;
    let backend = CrosstermBackend::new(BufWriter::with_capacity(1 << 18, io::stdout()));
    let mut term = Terminal::new(backend)?;
    // An SSH drop can leave crossterm spinning inside `event::poll` (see hangup.rs): a thread
    // watches the tty and the signal flags and ends the process if this loop cannot.
    let hangup = hangup::Shared::new();
    let exit_claims = Arc::clone(&claims);
    let _watcher = hangup::watch(
        &hangup,
        flags.clone(),
        Box::new(move || {
            restore_terminal();
            // The main loop is stuck (in crossterm, not in a claim call, which is a few
            // syscalls): wait a moment for the lock, never forever.
            for _ in 0..50 {
                if let Ok(mut c) = exit_claims.try_lock() {
                    c.close();
                    return;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
        }),
        format!(
            "wrizz label: the terminal went away or a stop signal went unanswered; every acknowledged label is saved under {}",
            session.shard_dir.display()
        ),
    );

    // Other sessions may be labeling the same plan into the same directory: every
    // REFRESH_EVERY the shards are re-read on a thread and pairs they labeled meanwhile are
    // dropped from this session's queue (overlap pairs excepted, as on resume).
    let mut refresh: Option<mpsc::Receiver<Vec<Vec<Record>>>> = None;
    let mut last_refresh = Instant::now();
    let mut signal = None;
    // What stopped the session, if anything failed: a label that could not be appended, or
    // the claim of the next pair (after every label so far was saved).
    let mut failure: Option<anyhow::Error> = None;
    let mut claim_failed = false;
    // A resize changes no state but needs a frame; so does the first one.
    let mut resized = true;
    let mut drawn = state.revision();
    let mut last_draw = Instant::now();
    let mut last_renew = Instant::now();
    let mut last_retry = Instant::now();
    let mut appended = 0usize;
    'session: loop {
        if let Some((name, _)) = flags.iter().find(|(_, f)| f.load(Ordering::Relaxed)) {
            signal = Some(*name);
            break;
        }
        // Nothing is shown before it is claimed: claim the next pair now, before the draw.
        if let Err(e) = settle_claims(&mut state, &mut lock_claims(), &clock()) {
            failure = Some(e.context("cannot claim the next pair"));
            claim_failed = true;
            break;
        }
        let news = lock_claims().take_warnings();
        if let Some(last) = news.last() {
            state.message = Some(last.clone());
        }
        warnings.extend(news);
        if last_renew.elapsed() >= Duration::from_secs(RENEW_EVERY_S) {
            last_renew = Instant::now();
            if let Err(e) = lock_claims().renew() {
                state.message = Some(format!("{e:#}"));
            }
        }
        if state.shown().is_none()
            && state.held_elsewhere() > 0
            && last_retry.elapsed() >= RETRY_HELD_EVERY
        {
            last_retry = Instant::now();
            state.retry_held();
            continue;
        }
        if hangup.gone.load(Ordering::SeqCst) {
            signal = Some("a hangup (the terminal is gone)");
            break;
        }
        if refresh.is_none() && last_refresh.elapsed() >= REFRESH_EVERY {
            let (tx, rx) = mpsc::channel();
            let dir = session.shard_dir.clone();
            let spawned = std::thread::Builder::new()
                .name("wrizz-refresh".into())
                .spawn(move || {
                    if let Ok(shards) = read_shard_dir(&dir) {
                        let _ = tx.send(shards.into_iter().map(|s| s.records).collect());
                    }
                });
            match spawned {
                Ok(_) => refresh = Some(rx),
                Err(_) => last_refresh = Instant::now(),
            }
        }
        if let Some(rx) = &refresh {
            match rx.try_recv() {
                Ok(records) => {
                    state.update(Event::ShardsRefreshed(records), &clock());
                    state.retry_held();
                    refresh = None;
                    last_refresh = Instant::now();
                }
                Err(mpsc::TryRecvError::Disconnected) => {
                    refresh = None;
                    last_refresh = Instant::now();
                }
                Err(mpsc::TryRecvError::Empty) => {}
            }
        }
        let size = term.size()?;
        let area = Rect::new(0, 0, size.width, size.height);
        state.update(Event::Resized(size.width, size.height), &clock());
        background.pump(&mut state, area, &clock());
        if let Some(enc) = &mut background.encoder {
            enc.write_deletes(term.backend_mut())?;
        }
        // Redraw on change, and once a second for the rate and ETA.
        if resized || state.revision() != drawn || last_draw.elapsed() >= Duration::from_secs(1) {
            state.update(Event::Tick, &clock());
            term.draw(|f| render::draw(&state, f))?;
            resized = false;
            drawn = state.revision();
            last_draw = Instant::now();
        }
        let timeout = Duration::from_millis(if background.loading(&state) { 10 } else { 200 });
        match event::poll(timeout) {
            Ok(true) => {}
            Ok(false) => continue,
            // A signal arriving during the wait: the flags are checked at the top.
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e.into()),
        }
        match event::read()? {
            TermEvent::Key(key) => {
                if late_replies.swallow(&key) {
                    continue;
                }
                let Some(action) = action_for(key) else {
                    continue;
                };
                for effect in state.update(action, &clock()) {
                    match effect {
                        Effect::Append(record) => {
                            // The hangup watcher never ends the process mid-append.
                            let _appending =
                                hangup.append.lock().unwrap_or_else(|e| e.into_inner());
                            #[cfg(debug_assertions)]
                            let result = disk_full.check(appended);
                            #[cfg(not(debug_assertions))]
                            let result = Ok(());
                            let result = result.and_then(|_| match &mut writer {
                                Some(w) => w.append(&record),
                                None => ShardWriter::create(&session.shard_dir, &session.annotator)
                                    .and_then(|w| writer.insert(w).append(&record)),
                            });
                            if let Err(e) = result {
                                failure = Some(e);
                                break 'session;
                            }
                            appended += 1;
                        }
                        Effect::FinishClaim(key) => {
                            if let Err(e) = lock_claims().finish(&key) {
                                state.message = Some(format!("{e:#}"));
                            }
                        }
                        Effect::ReopenClaim(key) => {
                            if let Err(e) = lock_claims().reopen(&key) {
                                state.message = Some(format!("{e:#}"));
                            }
                        }
                        Effect::Quit => break 'session,
                    }
                }
                #[cfg(debug_assertions)]
                panic_after.check(state.records_written);
            }
            TermEvent::Resize(..) => {
                term.autoresize()?;
                resized = true;
            }
            _ => {}
        }
    }
    hangup.stopped.store(true, Ordering::SeqCst);
    if let Some(enc) = &mut background.encoder {
        // Kitty keeps transmitted images until deleted; none may outlive the session.
        let _ = enc.cleanup(term.backend_mut());
    }
    drop(term);
    drop(guard);
    // Claims with no label go back to the team, on every way out.
    lock_claims().close();
    if let Some(e) = failure {
        return Err(e.context(stop_message(
            claim_failed,
            writer.as_ref().map(|w| w.path()),
            appended,
        )));
    }
    Ok(Summary {
        labels: state.history().iter().filter(|d| !d.repeat).count(),
        repeats: state.history().iter().filter(|d| d.repeat).count(),
        records: state.records_written,
        shard: writer.as_ref().map(|w| w.path().to_path_buf()),
        done: state.done(),
        total: state.total,
        bad_images: state.bad_images.clone().into_iter().collect(),
        warnings,
        signal,
    })
}

/// The first words of a session's error: what failed, and where the labels made are.
fn stop_message(claim_failed: bool, shard: Option<&std::path::Path>, appended: usize) -> String {
    let records = crate::count(appended, "record", "records");
    match (claim_failed, shard) {
        (true, Some(p)) => format!(
            "the session stopped before the next pair: every label of this session is saved, in {} ({records})",
            p.display()
        ),
        (true, None) => "the session stopped before the first pair; no label was written".into(),
        (false, Some(p)) => format!(
            "the session stopped: the last label could not be saved; every label before it is in {} ({records} this session)",
            p.display()
        ),
        (false, None) => "the session stopped: the first label could not be saved; no label was written this session".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_claim_is_not_reported_as_a_lost_label() {
        let shard = std::path::Path::new("labels/me.jsonl");
        let claim = stop_message(true, Some(shard), 4);
        assert!(
            claim.contains("every label of this session is saved, in labels/me.jsonl (4 records)")
                && !claim.contains("could not be saved"),
            "{claim}"
        );
        let append = stop_message(false, Some(shard), 4);
        assert!(
            append.contains("the last label could not be saved"),
            "{append}"
        );
    }

    fn printed(done: usize, total: usize, shard: Option<&str>) -> String {
        let summary = Summary {
            labels: usize::from(shard.is_some()),
            repeats: 0,
            records: usize::from(shard.is_some()),
            shard: shard.map(PathBuf::from),
            done,
            total,
            bad_images: vec![],
            warnings: vec![],
            signal: None,
        };
        let mut out = Vec::new();
        summary.print(&mut out);
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn the_quit_summary_tells_no_labels_yet_from_nothing_left() {
        assert_eq!(
            printed(1, 18, None),
            "0 labels this session; 1/18 pairs done, 17 to go\n"
        );
        assert_eq!(
            printed(18, 18, None),
            "nothing to label: 18/18 pairs done\n"
        );
        assert!(printed(2, 18, Some("labels/me.jsonl"))
            .starts_with("1 label this session (1 record) in labels/me.jsonl; 2/18"));
    }

    #[test]
    fn repeat_answers_are_counted_apart_from_labels() {
        let mut out = Vec::new();
        Summary {
            labels: 12,
            repeats: 8,
            records: 20,
            shard: Some("labels/me.jsonl".into()),
            done: 12,
            total: 12,
            bad_images: vec![],
            warnings: vec![],
            signal: None,
        }
        .print(&mut out);
        assert!(String::from_utf8(out).unwrap().starts_with(
            "12 labels and 8 repeat answers this session (20 records) in labels/me.jsonl; 12/12"
        ));
    }
}
