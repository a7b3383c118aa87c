//! Claim overhead per pair change on a local disk (docs/benchmarks.md, "Team hand-out"): six
//! sessions in one shard directory walk the same plan order, so most claim attempts first meet
//! pairs the others hold, as a team starting together does. One pair change = claiming the next
//! free pair (the failed attempts included) + marking the previous one done. Measured with an
//! empty claims folder and with 25,000 done markers already in it (the paper's label count).
//!
//! `cargo bench --no-default-features --bench claims` prints p50/p95/max, then criterion's
//! medians for one claim + done and one lease renewal.

use std::path::Path;
use std::time::{Duration, Instant};

use criterion::Criterion;
use wrizz::tui::claims::store::ClaimStore;
use wrizz::tui::claims::{ClaimOutcome, CLAIMS_DIR};

mod common;

const SESSIONS: usize = 6;

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Per pair change, in ms, for SESSIONS sessions taking turns through 3000 keys (30 in a smoke run).
fn pair_changes(dir: &Path) -> Vec<f64> {
    let mut stores: Vec<ClaimStore> = (0..SESSIONS)
        .map(|i| ClaimStore::open(dir, &format!("ann{i}")).unwrap())
        .collect();
    let keys: Vec<String> = (0..common::scaled(3000, 30))
        .map(|i| format!("{i:016x}"))
        .collect();
    let mut next = [0usize; SESSIONS];
    let mut current: Vec<Option<String>> = vec![None; SESSIONS];
    let mut times = Vec::new();
    loop {
        let mut progressed = false;
        for s in 0..SESSIONS {
            let t = Instant::now();
            if let Some(done) = current[s].take() {
                stores[s].finish(&done).unwrap();
            }
            while next[s] < keys.len() {
                let key = &keys[next[s]];
                next[s] += 1;
                if stores[s].claim(key).unwrap() == ClaimOutcome::Mine {
                    current[s] = Some(key.clone());
                    break;
                }
            }
            if current[s].is_some() {
                times.push(t.elapsed().as_secs_f64() * 1000.0);
                progressed = true;
            }
        }
        if !progressed {
            break;
        }
    }
    times
}

fn report(what: &str, mut times: Vec<f64>) {
    times.sort_by(f64::total_cmp);
    println!(
        "claims, {what}: per pair change p50 {:.3} ms, p95 {:.3} ms, max {:.3} ms ({} changes, {SESSIONS} sessions)",
        percentile(&times, 0.5),
        percentile(&times, 0.95),
        times.last().unwrap(),
        times.len()
    );
}

fn main() {
    // The target dir is on the same disk as the checkout: a local disk, not tmpfs.
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bench-claims");
    let _ = std::fs::remove_dir_all(&root);
    let empty = root.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    report("empty claims folder", pair_changes(&empty));

    let full = root.join("full");
    std::fs::create_dir_all(full.join(CLAIMS_DIR)).unwrap();
    let markers = common::scaled(25_000, 250);
    for i in 0..markers {
        std::fs::write(full.join(CLAIMS_DIR).join(format!("d{i:015x}.done")), b"{}").unwrap();
    }
    report(&format!("{markers} done markers"), pair_changes(&full));

    let mut c = Criterion::default()
        .sample_size(20)
        .measurement_time(Duration::from_secs(2))
        .configure_from_args();
    let solo = root.join("solo");
    std::fs::create_dir_all(&solo).unwrap();
    let mut store = ClaimStore::open(&solo, "ann").unwrap();
    let mut n = 0u64;
    c.bench_function("claim a free pair and mark it done", |b| {
        b.iter(|| {
            n += 1;
            let key = format!("{n:016x}");
            assert_eq!(store.claim(&key).unwrap(), ClaimOutcome::Mine);
            store.finish(&key).unwrap();
        })
    });
    c.bench_function("renew the lease", |b| b.iter(|| store.renew().unwrap()));
    drop(store);
    c.final_summary();
    let _ = std::fs::remove_dir_all(&root);
}
