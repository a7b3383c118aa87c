//! Crash safety: a writer SIGKILLed at random moments, 50 times. Every shard stays readable and
//! holds every record the writer acknowledged (printed after its fsync).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use wrizz::labels::format::Record;
use wrizz::labels::shard::read_shard;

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
        let mut child = Command::new(env!("CARGO_BIN_EXE_wrizz"))
            .args(["__append-test", dir.path().to_str().unwrap()])
            .arg(format!("--annotator=k{round}"))
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel::<String>();
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                match line {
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
