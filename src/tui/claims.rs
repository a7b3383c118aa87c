//! Team hand-out without a server (docs/labeling.md, "Hand-out"): before a session shows a pair
//! it claims it with a file in `SHARD_DIR/.claims/`, so concurrent sessions on one plan and
//! shard directory get disjoint pairs. This file is the pure part: claim names, the holder
//! record and whether a claim someone holds still stands. `claims/store.rs` does the file work.
//!
//! A claim is a hard link `KEY.claim` to the session's own file `SESSION.session` (one JSON
//! [`Holder`]); `link(2)` fails if the name exists, atomically on local disks and on NFS, and a
//! link costs no write. Renewing the lease touches the session file, which moves the mtime of
//! every claim at once (they are one inode). Once the pair's label is appended and fsynced, the
//! claim is renamed `KEY.done`, a marker no later session claims past.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::labels::format::PlannedPair;

pub mod store;

/// The folder of claims inside the shard directory.
pub const CLAIMS_DIR: &str = ".claims";
/// How long a claim from another host stands without a renewal.
pub const LEASE_S: u64 = 120;
/// How often a running session renews its lease (well inside it, so a late renewal is harmless).
pub const RENEW_EVERY_S: u64 = 20;

/// What a claim attempt found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClaimOutcome {
    /// This session holds the pair now: show it.
    Mine,
    /// A live session holds it: skip it for now, try again later.
    Held,
    /// Labeled already (a `.done` marker): drop it.
    Done,
}

/// Who holds a claim: the content of a session file (and so of each of its claims).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct Holder {
    pub host: String,
    /// The kernel's boot id (Linux): a pid from before a reboot is dead.
    #[serde(default)]
    pub boot: String,
    pub pid: u32,
    /// The process start time in clock ticks after boot (`/proc/PID/stat`, field 22): a pid
    /// reused by another process is told apart.
    #[serde(default)]
    pub start: u64,
    pub annotator: String,
    pub session: String,
    /// Seconds the claim stands after its file's mtime (the last renewal).
    pub lease_s: u64,
}

/// What the file-system part knows about a claim it could not take.
#[derive(Clone, Debug)]
pub struct Seen {
    /// None: the file is not a holder record (corrupt or foreign).
    pub holder: Option<Holder>,
    /// Its mtime (the last renewal), in the shared file system's clock, ms since the epoch.
    pub renewed_ms: i64,
}

/// Whether a claim stands, and if not, why it may be taken over.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verdict {
    Stands,
    Stale(String),
}

/// A process on this host, as `/proc` tells: its start time, or None when it is gone.
pub type ProbeProcess<'a> = &'a dyn Fn(u32) -> Option<u64>;

/// Whether `seen` still holds its pair, for session `me`. `now_ms` is the shared file
/// system's clock (the mtime this session's own renewal got), so hosts' clocks need not agree.
///
/// - Same host and boot: stands while the process (pid and start time) lives; kill -9 included.
/// - Same host, another boot: stale.
/// - Another host, or a file that is no holder record: stands while its mtime is within the
///   lease of now, in either direction. A clock that jumps by more than a lease makes a live
///   claim look stale until its next renewal; the cost is at most a pair labeled twice.
pub fn verdict(seen: &Seen, me: &Holder, now_ms: i64, probe: ProbeProcess) -> Verdict {
    let lease_ms = |s: u64| (s as i64).saturating_mul(1000);
    let age = now_ms - seen.renewed_ms;
    let Some(h) = &seen.holder else {
        return if age.abs() > lease_ms(LEASE_S) {
            Verdict::Stale(format!("not a claim, untouched for {} s", age.abs() / 1000))
        } else {
            Verdict::Stands
        };
    };
    if h.session == me.session {
        return Verdict::Stands;
    }
    if h.host == me.host && !h.boot.is_empty() && h.boot == me.boot {
        return match probe(h.pid) {
            None => Verdict::Stale(format!("process {} on {} is gone", h.pid, h.host)),
            Some(start) if h.start != 0 && start != h.start => Verdict::Stale(format!(
                "process {} on {} is gone (its pid was reused)",
                h.pid, h.host
            )),
            Some(_) => Verdict::Stands,
        };
    }
    if h.host == me.host && !me.boot.is_empty() && !h.boot.is_empty() {
        return Verdict::Stale(format!("{} has rebooted since", h.host));
    }
    if age.abs() > lease_ms(h.lease_s.max(1)) {
        Verdict::Stale(format!(
            "lease of {} on {} ran out {} s ago",
            h.session,
            h.host,
            (age.abs() - lease_ms(h.lease_s)) / 1000
        ))
    } else {
        Verdict::Stands
    }
}

/// The claim name of `pair` for `annotator`. A plain pair is one claim for the whole team. An
/// overlap pair goes to every annotator, so its claim is per annotator (two sessions of one
/// annotator still never both show it); so is the second showing of a repeat pair.
pub fn claim_key(pair: &PlannedPair, annotator: &str, repeat: bool) -> String {
    let id = safe_id(&pair.id.0);
    if !pair.overlap && !repeat {
        return id;
    }
    let who = hex::encode(&Sha256::digest(annotator.as_bytes())[..6]);
    if repeat {
        format!("{id}.{who}.r")
    } else {
        format!("{id}.{who}")
    }
}

/// A pair id as a file name: itself when it is plain (a plan's ids are 16 hex digits), else
/// a digest of it.
fn safe_id(id: &str) -> String {
    let plain = !id.is_empty() && id.len() <= 64 && id.bytes().all(|b| b.is_ascii_alphanumeric());
    if plain {
        id.to_string()
    } else {
        format!("h{}", hex::encode(&Sha256::digest(id.as_bytes())[..8]))
    }
}

/// What a file in the claims folder is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Entry {
    Claim(String),
    Done(String),
    Session(String),
    /// A session file being written, or a claim being taken over.
    Temp,
    /// Not wrizz's: ignored, with a warning.
    Foreign,
}

pub fn classify(name: &str) -> Entry {
    let key_ok =
        |k: &str| !k.is_empty() && k.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'.');
    if name.starts_with(".wrizz-") || name.contains(".claim.stale-") {
        return Entry::Temp;
    }
    if let Some(k) = name.strip_suffix(".claim").filter(|k| key_ok(k)) {
        return Entry::Claim(k.to_string());
    }
    if let Some(k) = name.strip_suffix(".done").filter(|k| key_ok(k)) {
        return Entry::Done(k.to_string());
    }
    if let Some(k) = name.strip_suffix(".session").filter(|k| key_ok(k)) {
        return Entry::Session(k.to_string());
    }
    Entry::Foreign
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tui::resume::tests::pair;

    fn holder(host: &str, pid: u32, session: &str) -> Holder {
        Holder {
            host: host.into(),
            boot: "boot-1".into(),
            pid,
            start: 500,
            annotator: "ann".into(),
            session: session.into(),
            lease_s: LEASE_S,
        }
    }

    fn seen(h: Option<Holder>, renewed_ms: i64) -> Seen {
        Seen {
            holder: h,
            renewed_ms,
        }
    }

    const NOW: i64 = 1_000_000_000;

    #[test]
    fn same_host_claims_stand_exactly_while_their_process_lives() {
        let me = holder("vm", 1, "mine");
        let other = seen(Some(holder("vm", 42, "theirs")), NOW - 10_000_000);
        let alive = |pid: u32| (pid == 42).then_some(500);
        let gone = |_: u32| None;
        let reused = |_: u32| Some(999);
        // A day-old mtime does not matter on the same host: the process is what counts.
        assert_eq!(verdict(&other, &me, NOW, &alive), Verdict::Stands);
        assert!(
            matches!(verdict(&other, &me, NOW, &gone), Verdict::Stale(w) if w.contains("gone"))
        );
        assert!(
            matches!(verdict(&other, &me, NOW, &reused), Verdict::Stale(w) if w.contains("reused"))
        );
        let mut rebooted = other.clone();
        rebooted.holder.as_mut().unwrap().boot = "boot-0".into();
        assert!(
            matches!(verdict(&rebooted, &me, NOW, &alive), Verdict::Stale(w) if w.contains("rebooted"))
        );
        // This session's own claim always stands.
        assert_eq!(
            verdict(&seen(Some(me.clone()), 0), &me, NOW, &gone),
            Verdict::Stands
        );
    }

    #[test]
    fn other_hosts_claims_stand_for_the_lease_either_side_of_now() {
        let me = holder("vm", 1, "mine");
        let never = |_: u32| -> Option<u64> { panic!("no process probe for another host") };
        let at = |ms: i64| seen(Some(holder("other", 42, "theirs")), ms);
        let lease = LEASE_S as i64 * 1000;
        assert_eq!(
            verdict(&at(NOW - lease + 1), &me, NOW, &never),
            Verdict::Stands
        );
        assert!(
            matches!(verdict(&at(NOW - lease - 1000), &me, NOW, &never), Verdict::Stale(w) if w.contains("ran out"))
        );
        // The clock jumped back (or theirs runs ahead): within a lease it stands, beyond it the
        // holder would have renewed into our time by now.
        assert_eq!(
            verdict(&at(NOW + lease / 2), &me, NOW, &never),
            Verdict::Stands
        );
        assert!(matches!(
            verdict(&at(NOW + 2 * lease), &me, NOW, &never),
            Verdict::Stale(_)
        ));
        // Corrupt files follow the lease rule by mtime.
        assert_eq!(
            verdict(&seen(None, NOW - 5), &me, NOW, &never),
            Verdict::Stands
        );
        assert!(
            matches!(verdict(&seen(None, NOW - 2 * lease), &me, NOW, &never), Verdict::Stale(w) if w.contains("not a claim"))
        );
    }

    #[test]
    fn plain_pairs_share_one_claim_overlap_and_repeats_are_per_annotator() {
        let plain = pair(1, false);
        let overlap = pair(2, true);
        assert_eq!(claim_key(&plain, "ann", false), plain.id.0);
        assert_eq!(claim_key(&plain, "bob", false), plain.id.0);
        let (a, b) = (
            claim_key(&overlap, "ann", false),
            claim_key(&overlap, "bob", false),
        );
        assert_ne!(a, b);
        assert!(a.starts_with(&overlap.id.0));
        let r = claim_key(&plain, "ann", true);
        assert!(r.ends_with(".r") && r != claim_key(&plain, "bob", true));
        // Odd ids become digests; every key classifies back as itself.
        let mut odd = pair(3, false);
        odd.id.0 = "../x y".into();
        let k = claim_key(&odd, "ann", false);
        assert!(k.starts_with('h') && !k.contains('/'));
        for key in [a, r, k] {
            assert_eq!(classify(&format!("{key}.claim")), Entry::Claim(key.clone()));
            assert_eq!(classify(&format!("{key}.done")), Entry::Done(key.clone()));
        }
        assert_eq!(classify("s1.session"), Entry::Session("s1".into()));
        assert_eq!(classify("notes.txt"), Entry::Foreign);
        assert_eq!(classify("a b.claim"), Entry::Foreign);
        assert_eq!(classify(".wrizz-x.tmp"), Entry::Temp);
    }

    #[test]
    fn holders_round_trip_as_json() {
        let h = holder("vm", 7, "s");
        let text = serde_json::to_string(&h).unwrap();
        assert_eq!(serde_json::from_str::<Holder>(&text).unwrap(), h);
        assert!(serde_json::from_str::<Holder>("{\"host\":1}").is_err());
    }
}
