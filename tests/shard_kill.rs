//! Crash safety: a writer SIGKILLed at random moments, 50 times. Every shard stays readable and
//! holds every record the writer acknowledged (printed after its fsync).
//!
//! The writer is this test binary run again as a child (`appender` below, selected with
//! `--exact` and switched on by an environment variable), so the shipped `wrizz` carries no
//! test-only subcommand while the test still kill -9s a real process appending through
//! `ShardWriter`.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use wrizz::labels::format::{
    now_utc, Answer, Endpoint, Ordinal, PairId, PairKind, PairLabel, Point, Record, Retraction,
};
use wrizz::labels::shard::{read_shard, ShardWriter};

/// Set in the child's environment: the directory to append in, the annotator and optionally how
/// many records to append (default: until killed), tab-separated.
const CHILD_ENV: &str = "WRIZZ_SHARD_KILL_CHILD";

/// Appends up to `count` records to a new shard in `dir`, printing "shard PATH" first and then
/// "L id" / "R id" for each record once `append` has returned (fsynced). Every fifth record
/// retracts the one before, so retractions are exercised too. Returns what it printed.
fn append_records(dir: &Path, annotator: &str, count: u64, out: &mut impl Write) -> Vec<String> {
    let mut w = ShardWriter::create(dir, annotator).unwrap();
    let mut printed = Vec::new();
    let mut say = |line: String, out: &mut dyn Write| {
        writeln!(out, "{line}").unwrap();
        out.flush().unwrap();
        printed.push(line);
    };
    say(format!("shard {}", w.path().display()), out);
    let ep = |x: u32, y: u32| Endpoint {
        image: "kill.png".into(),
        x,
        y,
        w: 1000,
        h: 1000,
        fp: "sha256:00".into(),
    };
    let mut last: Option<PairId> = None;
    for i in 0..count {
        let (x, y) = ((i % 1000) as u32, ((i / 1000) % 1000) as u32);
        let record = match last.take() {
            Some(pair) if i % 5 == 4 => Record::Retract(Retraction {
                pair,
                annotator: annotator.into(),
                time: now_utc(),
                repeat: None,
            }),
            _ => Record::Label(PairLabel {
                pair: PairId::of(
                    "kill.png",
                    Point::new(x, y),
                    "kill.png",
                    Point::new(999, 999),
                ),
                kind: PairKind::Intra,
                a: ep(x, y),
                b: ep(999, 999),
                answer: Answer::Ordinal(Ordinal::from_t((i % 3) as i8 - 1).expect("-1..=1")),
                annotator: annotator.into(),
                time: now_utc(),
                shown_ms: i,
                repeat: false,
            }),
        };
        w.append(&record).unwrap();
        match &record {
            Record::Label(l) => {
                say(format!("L {}", l.pair), out);
                last = Some(l.pair.clone());
            }
            Record::Retract(r) => say(format!("R {}", r.pair), out),
        }
    }
    printed
}

/// Run by `killed_writers_lose_nothing_acknowledged` as its child, with `CHILD_ENV` set: appends
/// until it is killed. Run on its own (no `CHILD_ENV`) it appends 50 records and checks that the
/// shard reads back as exactly what it acknowledged.
#[test]
fn appender() {
    match std::env::var(CHILD_ENV) {
        Ok(spec) => {
            let parts: Vec<&str> = spec.split('\t').collect();
            let count = parts
                .get(2)
                .map_or(u64::MAX, |c| c.parse().expect("a count"));
            let mut out = std::io::stdout();
            // The harness has printed "test appender ... " without a newline: end that line.
            writeln!(out).unwrap();
            append_records(Path::new(parts[0]), parts[1], count, &mut out);
        }
        Err(_) => {
            let dir = tempfile::tempdir().unwrap();
            let printed = append_records(dir.path(), "solo", 50, &mut std::io::sink());
            let shard = printed[0].strip_prefix("shard ").unwrap();
            assert_eq!(on_disk(Path::new(shard)), printed[1..]);
            assert_eq!(printed.iter().filter(|l| l.starts_with("R ")).count(), 10);
        }
    }
}

/// The shard's records as the child prints them.
fn on_disk(shard: &Path) -> Vec<String> {
    let contents = read_shard(shard).unwrap();
    contents
        .records
        .iter()
        .map(|r| match r {
            Record::Label(l) => format!("L {}", l.pair),
            Record::Retract(r) => format!("R {}", r.pair),
        })
        .collect()
}

// A tiny deterministic generator for the kill delays (no test dependency needed).
fn next(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

#[test]
fn killed_writers_lose_nothing_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = 0x5eed_u64 ^ std::process::id() as u64;
    let mut total_acked = 0;
    let mut torn = 0;
    for round in 0..50 {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["appender", "--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, format!("{}\tk{round}", dir.path().display()))
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                match line {
                    // The test harness prints its own lines ("running 1 test"); keep the child's.
                    Ok(l)
                        if !l.starts_with("shard ")
                            && !l.starts_with("L ")
                            && !l.starts_with("R ") => {}
                    Ok(l) => {
                        if tx.send(l).is_err() {
                            break;
                        }
                    }
                    Err(_) => break,
                }
            }
        });
        // The first line names the shard; wait for it so each round writes something.
        let first = rx
            .recv_timeout(Duration::from_secs(10))
            .expect("writer started");
        let shard = first
            .strip_prefix("shard ")
            .expect("shard line")
            .to_string();
        // Kill after 0 to 60 ms of appending.
        let delay = Duration::from_micros(next(&mut rng) % 60_000);
        let start = Instant::now();
        while start.elapsed() < delay {
            std::thread::sleep(Duration::from_micros(200));
        }
        child.kill().unwrap(); // SIGKILL on Unix
        child.wait().unwrap();
        reader.join().unwrap();
        let acked: Vec<String> = rx.try_iter().collect();

        let contents = read_shard(std::path::Path::new(&shard))
            .unwrap_or_else(|e| panic!("round {round}: shard unreadable after kill: {e:#}"));
        torn += contents.warnings.len();
        let on_disk: Vec<String> = contents
            .records
            .iter()
            .map(|r| match r {
                Record::Label(l) => format!("L {}", l.pair),
                Record::Retract(r) => format!("R {}", r.pair),
            })
            .collect();
        // Acknowledged records are a prefix of what is on disk (at most one more record may
        // have reached the disk before its acknowledgement was printed).
        assert!(
            on_disk.len() >= acked.len() && on_disk[..acked.len()] == acked[..],
            "round {round}: {} acknowledged, {} on disk",
            acked.len(),
            on_disk.len()
        );
        assert!(
            on_disk.len() <= acked.len() + 1,
            "round {round}: unacknowledged extras"
        );
        total_acked += acked.len();
    }
    assert!(
        total_acked > 0,
        "the writer acknowledged nothing in 50 rounds"
    );
    eprintln!("50 kills: {total_acked} acknowledged records, {torn} torn tails skipped");
}

/// Shards are created like every file wrizz writes: 0644 under umask 022, 0664 under 002.
#[test]
fn shards_follow_the_umask() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    for (umask, want) in [("022", 0o644), ("002", 0o664)] {
        let o = Command::new("sh")
            .arg("-c")
            .arg(format!("umask {umask} && exec \"$0\" \"$@\""))
            .arg(std::env::current_exe().unwrap())
            .args(["appender", "--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, format!("{}\tu{umask}\t3", dir.path().display()))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = String::from_utf8_lossy(&o.stdout);
        let shard = out
            .lines()
            .find_map(|l| l.strip_prefix("shard "))
            .unwrap_or_else(|| panic!("no shard line in {out}"));
        assert_eq!(on_disk(Path::new(shard)).len(), 3);
        let mode = std::fs::metadata(shard).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, want, "umask {umask}: {mode:o}");
    }
}
