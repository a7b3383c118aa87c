//! Merge throughput: N labels spread over 100 shards (20 annotators, 10% of pairs labeled twice,
//! 1% undone), read + parsed + merged + encoded to a labels file in memory
//! (not written to disk, not freed). Target: 1,000,000
//! labels in at most 2 s on 2 cores. Results: docs/benchmarks.md, "Merge".

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use std::io::Write;
use std::path::Path;
use wrizz::labels::files::encode_labels_file_parts;
use wrizz::labels::format::{
    Answer, Endpoint, Ordinal, PairId, PairKind, PairLabel, Point, Record, Retraction,
};
use wrizz::labels::merge::{merge_paths, ConflictPolicy};
use wrizz::labels::shard::encode_record;

mod common;

const SHARDS: usize = 100;

// A cheap deterministic hash (splitmix64) for point positions and answers.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E3779B97F4A7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

fn label_for_pair(p: usize, annotator: &str, salt: u64) -> PairLabel {
    let h = mix(p as u64);
    let image = |k: u64| format!("trail-{}/frame_{:05}.png", k % 7, k % 5000);
    let (ia, ib) = (image(h), image(h >> 20));
    let cross = p % 3 == 2 && ia != ib;
    let ib = if cross { ib } else { ia.clone() };
    let pa = Point::new((h >> 8) as u32 % 688, (h >> 24) as u32 % 550);
    let pb = Point::new((h >> 40) as u32 % 688, (h >> 50) as u32 % 550);
    let ep = |image: &str, pt: Point| Endpoint {
        image: image.to_string(),
        x: pt.x,
        y: pt.y,
        w: 688,
        h: 550,
        fp: format!("sha256:{:032x}", mix(image.len() as u64 ^ h >> 3) as u128),
    };
    PairLabel {
        pair: PairId::of(&ia, pa, &ib, pb),
        kind: if cross {
            PairKind::Cross
        } else {
            PairKind::Intra
        },
        a: ep(&ia, pa),
        b: ep(&ib, pb),
        answer: Answer::Ordinal(Ordinal::from_t((mix(h ^ salt) % 3) as i8 - 1).unwrap()),
        annotator: annotator.to_string(),
        time: "2026-12-13T06:00:00.123Z".to_string(),
        shown_ms: h % 5000,
        repeat: false,
    }
}

fn write_shards(dir: &Path, total: usize) {
    let per = total / SHARDS;
    for s in 0..SHARDS {
        let annotator = format!("ann{:02}", s % 20);
        let mut out = Vec::with_capacity(per * 400);
        for j in 0..per {
            let i = s * per + j;
            // Every tenth label is on a pair the next shard (another annotator) also has.
            let pair = if i.is_multiple_of(10) {
                (i + per) % total
            } else {
                i
            };
            let l = label_for_pair(pair, &annotator, s as u64);
            out.extend(encode_record(&Record::Label(l.clone())));
            if j % 100 == 99 {
                out.extend(encode_record(&Record::Retract(Retraction {
                    pair: l.pair,
                    annotator: annotator.clone(),
                    time: l.time,
                    repeat: None,
                })));
            }
        }
        let mut f = std::fs::File::create(dir.join(format!("{annotator}-{s:03}.jsonl"))).unwrap();
        f.write_all(&out).unwrap();
    }
}

fn bench_merge(c: &mut Criterion) {
    let mut group = c.benchmark_group("merge");
    group.sample_size(10);
    group.warm_up_time(std::time::Duration::from_secs(1));
    let totals: &[usize] = if common::measuring() {
        &[10_000, 100_000, 1_000_000]
    } else {
        &[10_000]
    };
    for &total in totals {
        let dir = tempfile::tempdir().unwrap();
        write_shards(dir.path(), total);
        group.throughput(Throughput::Elements(total as u64));
        group.bench_with_input(BenchmarkId::from_parameter(total), &total, |b, _| {
            // `wrizz merge` exits without freeing the labels, so freeing is not timed here.
            b.iter_with_large_drop(|| {
                let merged = merge_paths(&[dir.path()], ConflictPolicy::Majority).unwrap();
                let bytes = encode_labels_file_parts(&merged.labels);
                (merged, bytes)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_merge);
criterion_main!(benches);
