//! The file work of claims (the rules are in `claims.rs`): this session's file, links for
//! claims, renames for done and undo, the lease renewal, and releasing at the end. Every call is
//! a few syscalls on names in one folder, cheap enough for a pair change (docs/benchmarks.md).

use std::collections::{BTreeSet, HashSet};
use std::fs::File;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

use super::{classify, verdict, ClaimOutcome, Entry, Holder, Seen, Verdict, CLAIMS_DIR, LEASE_S};

/// This session's claims in one shard directory. Dropping it releases every claim that has no
/// label (those still named `.claim`) and removes the session file.
pub struct ClaimStore {
    dir: PathBuf,
    me: Holder,
    session_path: PathBuf,
    session_file: File,
    /// Earlier session files, full of links (a file system caps links per inode, 65,000 on
    /// ext4): renewed along with the current one, removed at the end.
    older: Vec<(PathBuf, File)>,
    held: HashSet<String>,
    /// The shared clock at the last renewal (the session file's mtime), and when that was here.
    renewed: (i64, Instant),
    warnings: Vec<String>,
    warned: BTreeSet<String>,
}

impl ClaimStore {
    /// Creates the claims folder and this session's file; fails (naming the folder) when the
    /// shard directory cannot be written. Foreign files in the folder are reported in
    /// `take_warnings`.
    pub fn open(shard_dir: &Path, annotator: &str) -> Result<ClaimStore> {
        let dir = shard_dir.join(CLAIMS_DIR);
        std::fs::create_dir_all(&dir).with_context(|| {
            format!(
                "cannot create {}: the shard directory must be writable",
                dir.display()
            )
        })?;
        let me = Holder {
            host: hostname(),
            boot: boot_id(),
            pid: std::process::id(),
            start: process_start(std::process::id()).unwrap_or(0),
            annotator: annotator.to_string(),
            session: format!("{:016x}", rand::random::<u64>()),
            lease_s: LEASE_S,
        };
        let session_path = dir.join(format!("{}.session", me.session));
        let text = serde_json::to_vec(&me).expect("a holder serializes");
        crate::fsio::write_atomic(&session_path, &text).with_context(|| {
            format!(
                "cannot write to {}: the shard directory must be writable",
                dir.display()
            )
        })?;
        let session_file = File::open(&session_path)
            .with_context(|| format!("cannot open {}", session_path.display()))?;
        let mut store = ClaimStore {
            dir,
            me,
            session_path,
            session_file,
            older: Vec::new(),
            held: HashSet::new(),
            renewed: (0, Instant::now()),
            warnings: Vec::new(),
            warned: BTreeSet::new(),
        };
        store.renew()?;
        store.warn_foreign()?;
        Ok(store)
    }

    /// This session's id and record.
    pub fn holder(&self) -> &Holder {
        &self.me
    }

    /// Warnings since the last call (foreign or corrupt files among the claims).
    pub fn take_warnings(&mut self) -> Vec<String> {
        std::mem::take(&mut self.warnings)
    }

    /// Tries to claim `key` for this session.
    pub fn claim(&mut self, key: &str) -> Result<ClaimOutcome> {
        if self.held.contains(key) {
            return Ok(ClaimOutcome::Mine);
        }
        let claim = self.dir.join(format!("{key}.claim"));
        // Two rounds: a stale claim taken over is tried once more.
        for _ in 0..2 {
            match self.link(&claim) {
                Ok(()) => return self.won(key, &claim),
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
                Err(e) => {
                    return Err(e).with_context(|| format!("cannot claim {}", claim.display()))
                }
            }
            let Some((seen, bytes)) = self.look(&claim)? else {
                continue; // released meanwhile
            };
            if seen
                .holder
                .as_ref()
                .is_some_and(|h| h.session == self.me.session)
            {
                // NFS: a retried link whose first reply was lost fails though it worked.
                return self.won(key, &claim);
            }
            match verdict(&seen, &self.me, self.now_ms(), &process_start) {
                Verdict::Stands => return Ok(ClaimOutcome::Held),
                Verdict::Stale(why) => {
                    if seen.holder.is_none() {
                        self.warn(format!(
                            "{} is not a wrizz claim ({why}): ignored and replaced",
                            claim.display()
                        ));
                    }
                    self.take_over(&claim, &bytes)?;
                }
            }
        }
        Ok(ClaimOutcome::Held)
    }

    /// The pair's label is appended and synced: its claim becomes a done marker.
    pub fn finish(&mut self, key: &str) -> Result<()> {
        self.held.remove(key);
        let (claim, done) = self.names(key);
        match std::fs::rename(&claim, &done) {
            // Taken over after a clock jump: the other session's claim is left alone.
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
            r => r.with_context(|| format!("cannot mark {} done", claim.display())),
        }
    }

    /// An undo brought the pair back: its done marker becomes this session's claim again.
    pub fn reopen(&mut self, key: &str) -> Result<()> {
        let (claim, done) = self.names(key);
        match std::fs::rename(&done, &claim) {
            Ok(()) => {
                self.held.insert(key.to_string());
                Ok(())
            }
            Err(e) if e.kind() == io::ErrorKind::NotFound => self.claim(key).map(|_| ()),
            Err(e) => Err(e).with_context(|| format!("cannot reopen {}", done.display())),
        }
    }

    /// Touches the session file, which renews every claim (they are links to it).
    pub fn renew(&mut self) -> Result<()> {
        use std::os::fd::AsRawFd;
        let files = self.older.iter().map(|(p, f)| (p, f));
        for (path, file) in files.chain([(&self.session_path, &self.session_file)]) {
            // SAFETY: a valid open descriptor; null times mean "now", in the file system's
            // clock (NFS sets the server's time).
            let rc = unsafe { libc::futimens(file.as_raw_fd(), std::ptr::null()) };
            if rc != 0 {
                return Err(io::Error::last_os_error())
                    .with_context(|| format!("cannot renew {}", path.display()));
            }
        }
        let mtime = self
            .session_file
            .metadata()
            .and_then(|m| m.modified())
            .with_context(|| format!("cannot stat {}", self.session_path.display()))?;
        self.renewed = (epoch_ms(mtime), Instant::now());
        Ok(())
    }

    /// Claims held now (not yet labeled).
    pub fn held(&self) -> usize {
        self.held.len()
    }

    /// Releases every claim with no label and removes the session file.
    pub fn close(&mut self) {
        for key in std::mem::take(&mut self.held) {
            let _ = std::fs::remove_file(self.dir.join(format!("{key}.claim")));
        }
        let _ = std::fs::remove_file(&self.session_path);
        for (path, _) in self.older.drain(..) {
            let _ = std::fs::remove_file(path);
        }
    }

    /// Links `claim` to the session file; a file with as many links as the file system allows
    /// is followed by a fresh copy.
    fn link(&mut self, claim: &Path) -> io::Result<()> {
        match std::fs::hard_link(&self.session_path, claim) {
            Err(e) if e.raw_os_error() == Some(libc::EMLINK) => {
                let n = self.older.len() + 1;
                let path = self.dir.join(format!("{}.{n}.session", self.me.session));
                let text = serde_json::to_vec(&self.me).expect("a holder serializes");
                crate::fsio::write_atomic(&path, &text).map_err(io::Error::other)?;
                let file = File::open(&path)?;
                let old_path = std::mem::replace(&mut self.session_path, path);
                let old_file = std::mem::replace(&mut self.session_file, file);
                self.older.push((old_path, old_file));
                std::fs::hard_link(&self.session_path, claim)
            }
            r => r,
        }
    }

    fn names(&self, key: &str) -> (PathBuf, PathBuf) {
        (
            self.dir.join(format!("{key}.claim")),
            self.dir.join(format!("{key}.done")),
        )
    }

    fn won(&mut self, key: &str, claim: &Path) -> Result<ClaimOutcome> {
        let (_, done) = self.names(key);
        if done.symlink_metadata().is_ok() {
            let _ = std::fs::remove_file(claim);
            return Ok(ClaimOutcome::Done);
        }
        self.held.insert(key.to_string());
        Ok(ClaimOutcome::Mine)
    }

    /// The shared clock now: the last renewal's mtime plus the time since, on this host's
    /// monotonic clock (a wall-clock jump here changes nothing).
    fn now_ms(&self) -> i64 {
        self.renewed.0 + self.renewed.1.elapsed().as_millis() as i64
    }

    /// A claim's holder and mtime (None if it is gone), and its bytes.
    fn look(&mut self, claim: &Path) -> Result<Option<(Seen, Vec<u8>)>> {
        let bytes = match std::fs::read(claim) {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", claim.display())),
        };
        let renewed_ms = match claim.symlink_metadata().and_then(|m| m.modified()) {
            Ok(t) => epoch_ms(t),
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot stat {}", claim.display())),
        };
        let holder = serde_json::from_slice::<Holder>(&bytes).ok();
        if holder.is_none() {
            self.warn(format!(
                "{} is not a wrizz claim: ignored while it is newer than the lease",
                claim.display()
            ));
        }
        Ok(Some((Seen { holder, renewed_ms }, bytes)))
    }

    /// Moves a stale claim aside under a name of this session's, so of two sessions breaking it
    /// at once only one gets it; if what was moved is not what was judged (it was claimed
    /// afresh meanwhile), it is put back.
    fn take_over(&mut self, claim: &Path, judged: &[u8]) -> Result<()> {
        let aside = PathBuf::from(format!("{}.stale-{}", claim.display(), self.me.session));
        match std::fs::rename(claim, &aside) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
            Err(e) => {
                return Err(e).with_context(|| format!("cannot take over {}", claim.display()))
            }
        }
        if std::fs::read(&aside).ok().as_deref() != Some(judged) {
            let _ = std::fs::hard_link(&aside, claim);
        }
        let _ = std::fs::remove_file(&aside);
        Ok(())
    }

    fn warn(&mut self, message: String) {
        if self.warned.insert(message.clone()) {
            self.warnings.push(message);
        }
    }

    fn warn_foreign(&mut self) -> Result<()> {
        let listing = std::fs::read_dir(&self.dir)
            .with_context(|| format!("cannot list {}", self.dir.display()))?;
        let foreign: Vec<String> = listing
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|name| classify(name) == Entry::Foreign)
            .collect();
        if let Some(first) = foreign.first() {
            let more = match foreign.len() {
                1 => String::new(),
                n => format!(" and {} more", n - 1),
            };
            self.warn(format!(
                "ignoring {first}{more} in {}: not wrizz claims",
                self.dir.display()
            ));
        }
        Ok(())
    }
}

impl Drop for ClaimStore {
    fn drop(&mut self) {
        self.close();
    }
}

fn epoch_ms(t: SystemTime) -> i64 {
    match t.duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_millis() as i64,
        Err(e) => -(e.duration().as_millis() as i64),
    }
}

fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it or
    // truncates, and the last byte stays 0.
    let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len() - 1) };
    if rc != 0 {
        return "unknown-host".into();
    }
    let end = buf.iter().position(|b| *b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// The kernel's boot id, or "" where there is none to read (then only leases count).
fn boot_id() -> String {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

/// A live process's start time in clock ticks after boot; None when it is gone or a zombie.
pub fn process_start(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after the last ')'.
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    if matches!(fields.first(), Some(&"Z") | Some(&"X")) {
        return None;
    }
    fields.get(19)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir.join(CLAIMS_DIR))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| !n.ends_with(".session"))
            .collect();
        v.sort();
        v
    }

    #[test]
    fn two_sessions_never_hold_one_key_and_done_markers_stick() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = ClaimStore::open(dir.path(), "ann").unwrap();
        let mut b = ClaimStore::open(dir.path(), "ann").unwrap();
        assert_eq!(a.claim("k1").unwrap(), ClaimOutcome::Mine);
        assert_eq!(a.claim("k1").unwrap(), ClaimOutcome::Mine, "idempotent");
        assert_eq!(b.claim("k1").unwrap(), ClaimOutcome::Held);
        assert_eq!(b.claim("k2").unwrap(), ClaimOutcome::Mine);
        a.finish("k1").unwrap();
        assert_eq!(b.claim("k1").unwrap(), ClaimOutcome::Done);
        // Undo: the marker is a claim again, held by a.
        a.reopen("k1").unwrap();
        assert_eq!(b.claim("k1").unwrap(), ClaimOutcome::Held);
        assert_eq!(names(dir.path()), vec!["k1.claim", "k2.claim"]);
        // Quitting releases what has no label; done markers stay.
        a.finish("k1").unwrap();
        drop(b);
        drop(a);
        assert_eq!(names(dir.path()), vec!["k1.done"]);
        let mut c = ClaimStore::open(dir.path(), "bob").unwrap();
        assert_eq!(c.claim("k2").unwrap(), ClaimOutcome::Mine);
        assert_eq!(c.claim("k1").unwrap(), ClaimOutcome::Done);
    }

    #[test]
    fn a_dead_process_claim_is_taken_over_and_renewal_moves_every_claim() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = ClaimStore::open(dir.path(), "ann").unwrap();
        a.claim("k1").unwrap();
        // Rewrite a's record as a process that has exited: a child that was reaped.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead_pid = child.id();
        child.wait().unwrap();
        let mut dead = a.holder().clone();
        dead.pid = dead_pid;
        dead.session = "deadbeef".into();
        let session = a.session_path.clone();
        std::fs::write(&session, serde_json::to_vec(&dead).unwrap()).unwrap();
        a.held.clear();
        std::mem::forget(a); // as after kill -9: nothing released
        let mut b = ClaimStore::open(dir.path(), "bob").unwrap();
        assert_eq!(b.claim("k1").unwrap(), ClaimOutcome::Mine);
        assert!(b.take_warnings().is_empty(), "a dead session is no warning");
        // Renewal: the claim's mtime is the session file's.
        let claim = dir.path().join(CLAIMS_DIR).join("k1.claim");
        let old = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_000_000);
        b.session_file.set_modified(old).unwrap();
        assert_eq!(claim.metadata().unwrap().modified().unwrap(), old);
        b.renew().unwrap();
        assert!(claim.metadata().unwrap().modified().unwrap() > old);
    }

    #[test]
    fn foreign_and_corrupt_files_among_the_claims_are_ignored_with_warnings() {
        let dir = tempfile::tempdir().unwrap();
        let claims = dir.path().join(CLAIMS_DIR);
        std::fs::create_dir_all(&claims).unwrap();
        std::fs::write(claims.join("notes.txt"), "hello").unwrap();
        std::fs::write(claims.join("k1.claim"), "garbage").unwrap();
        let old = File::options()
            .write(true)
            .open(claims.join("k1.claim"))
            .unwrap();
        old.set_modified(SystemTime::UNIX_EPOCH).unwrap();
        std::fs::write(claims.join("k2.claim"), "{\"half\":").unwrap();
        let mut s = ClaimStore::open(dir.path(), "ann").unwrap();
        let w = s.take_warnings();
        assert!(w.iter().any(|w| w.contains("notes.txt")), "{w:?}");
        // Old and corrupt: replaced. Fresh and corrupt: it may be anything; left for a lease.
        assert_eq!(s.claim("k1").unwrap(), ClaimOutcome::Mine);
        assert_eq!(s.claim("k2").unwrap(), ClaimOutcome::Held);
        let w = s.take_warnings();
        assert!(
            w.iter()
                .any(|w| w.contains("k1.claim") && w.contains("replaced")),
            "{w:?}"
        );
        assert!(w.iter().any(|w| w.contains("k2.claim")), "{w:?}");
        assert!(
            claims.join("notes.txt").exists(),
            "foreign files are left alone"
        );
    }

    #[test]
    fn an_unwritable_shard_directory_fails_at_open_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("plain-file");
        std::fs::write(&file, "x").unwrap();
        let err = ClaimStore::open(&file, "ann").err().unwrap();
        assert!(format!("{err:#}").contains("plain-file"), "{err:#}");
    }

    #[test]
    fn this_process_has_a_start_time_a_reaped_one_has_none() {
        assert!(process_start(std::process::id()).is_some());
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        assert_eq!(process_start(pid), None);
    }
}
