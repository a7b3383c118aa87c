//! Golden files: one example of every on-disk format wrizz reads and writes, in tests/golden/
//! (see labels/README.md for why they are not under labels/). Each must load to the values
//! below, and where wrizz writes the format, writing the loaded values again must give the same
//! bytes: a change that stops old files from loading, or silently changes what is written,
//! fails here.
//!
//! The files: `images/` (four 12x8 synth scenes), `plan.json` (made by `wrizz plan images
//! --seed 5 --overlap 0.5`), `plan-before-images-dir.json` (the same plan as written before
//! plans remembered their images), `shard-alice.jsonl` (labels, a skip, an undo and relabel, a
//! torn last line), `shard-bob.jsonl`, `labels.json` (`wrizz merge` of both shards, with the
//! conflict it set aside), `labels-before-set-aside.json` (the same merge as written before
//! labels files kept what a merge set aside) and `paper.csv` (`wrizz export labels.json`, the
//! paper's reference CSV).

mod common;

use common::s;
use std::path::{Path, PathBuf};
use wrizz::labels::csv::{export_csv, import_csv, ImportOptions};
use wrizz::labels::files::{
    encode_labels_file, encode_labels_file_parts_with, read_labels_file, read_labels_file_full,
};
use wrizz::labels::format::{Answer, PairKind, PairLabel, Record};
use wrizz::labels::merge::{merge_paths, ConflictPolicy};
use wrizz::labels::plan::{resolve_images_dir, scan_images, Plan, PlanSettings};
use wrizz::labels::shard::{encode_record, read_shard};

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name)
}

fn bytes(name: &str) -> Vec<u8> {
    std::fs::read(golden(name)).unwrap()
}

// The plan's pairs, by position, as the shards refer to them.
const P0: &str = "eff0dae75a5890ea";
const P1: &str = "d9220ad4029f98e5";
const P2: &str = "0e98f4be2e92cbb6";
const P3: &str = "1157d2a5060308dd";
const P4: &str = "0524d9d7e797caf7";
const P5: &str = "2f9d82939e50dbfd";

fn t(v: i8) -> Answer {
    Answer::Ordinal(wrizz::labels::format::Ordinal::from_t(v).unwrap())
}

/// (pair, annotator, answer) of each label, sorted.
fn answers(labels: &[PairLabel]) -> Vec<(String, String, Answer)> {
    let mut out: Vec<_> = labels
        .iter()
        .map(|l| (l.pair.0.clone(), l.annotator.clone(), l.answer))
        .collect();
    out.sort();
    out
}

fn row(pair: &str, who: &str, answer: Answer) -> (String, String, Answer) {
    (pair.to_string(), who.to_string(), answer)
}

#[test]
fn plan_with_images_dir_loads_and_is_reproduced_by_its_seed() {
    let path = golden("plan.json");
    let plan = Plan::load(&path).unwrap();
    assert_eq!(plan.images_dir.as_deref(), Some("images"));
    assert_eq!(plan.images.len(), 4);
    assert_eq!(plan.counts(), (4, 2));
    assert_eq!(plan.overlap_count(), 1);
    let ids: Vec<&str> = plan.pairs.iter().map(|p| p.id.0.as_str()).collect();
    assert_eq!(ids, [P0, P1, P2, P3, P4, P5]);
    assert!(plan.pairs[1].overlap);
    assert_eq!(plan.pairs[2].kind, PairKind::Cross);
    // The remembered folder is found relative to the plan, whatever the working directory.
    let images = resolve_images_dir(None, Some(&path)).unwrap();
    assert_eq!(images, golden("images"));

    // Same seed and images: the same plan, byte for byte, once the folder is recorded.
    let settings = PlanSettings {
        seed: 5,
        overlap: 0.5,
        ..PlanSettings::default()
    };
    let mut again = Plan::new(scan_images(&images).unwrap(), settings).unwrap();
    let out = tempfile::tempdir().unwrap();
    let out_path = out.path().join("plan.json");
    again.set_images_dir(&images, &golden("plan.json")).unwrap();
    again.save(&out_path).unwrap();
    assert_eq!(std::fs::read(&out_path).unwrap(), bytes("plan.json"));
}

#[test]
fn plan_from_before_images_dir_loads_with_the_same_pairs() {
    let path = golden("plan-before-images-dir.json");
    assert!(!String::from_utf8(bytes("plan-before-images-dir.json"))
        .unwrap()
        .contains("images_dir"));
    let old = Plan::load(&path).unwrap();
    assert_eq!(old.images_dir, None);
    assert_eq!(old.images_dir_from(&path), None);
    let new = Plan::load(&golden("plan.json")).unwrap();
    assert_eq!(old.pairs, new.pairs);
    assert_eq!(old.images, new.images);
    let e = resolve_images_dir(None, Some(&path))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("plan-before-images-dir.json") && e.contains("--images"),
        "{e}"
    );
    // Saved again, it stays without the field.
    let out = tempfile::tempdir().unwrap();
    old.save(&out.path().join("p.json")).unwrap();
    assert_eq!(
        std::fs::read(out.path().join("p.json")).unwrap(),
        bytes("plan-before-images-dir.json")
    );
}

#[test]
fn shard_with_skip_retraction_and_torn_tail_loads() {
    let path = golden("shard-alice.jsonl");
    let shard = read_shard(&path).unwrap();
    // Seven whole lines; the eighth was torn by a crash and is skipped with a warning.
    assert_eq!(shard.records.len(), 7);
    assert_eq!(shard.line_numbers, (1..=7).collect::<Vec<_>>());
    assert_eq!(shard.warnings.len(), 1, "{:?}", shard.warnings);
    assert!(
        shard.warnings[0].contains("shard-alice.jsonl:8: torn last line"),
        "{:?}",
        shard.warnings
    );
    let retractions = shard
        .records
        .iter()
        .filter(|r| matches!(r, Record::Retract(_)))
        .count();
    assert_eq!(retractions, 1);
    // The undo withdrew P3's first answer (0); the relabel (1) stands.
    let effective = shard.effective_labels();
    assert_eq!(
        answers(&effective),
        vec![
            row(P4, "alice", t(-1)),
            row(P2, "alice", Answer::Skip),
            row(P3, "alice", t(1)),
            row(P1, "alice", t(-1)),
            row(P0, "alice", t(1)),
        ]
    );
    // The writer still writes exactly these lines.
    let text = bytes("shard-alice.jsonl");
    let whole: Vec<&[u8]> = text.split_inclusive(|&b| b == b'\n').take(7).collect();
    for (record, line) in shard.records.iter().zip(whole) {
        assert_eq!(encode_record(record), line);
    }

    let bob = read_shard(&golden("shard-bob.jsonl")).unwrap();
    assert!(bob.warnings.is_empty());
    assert_eq!(
        answers(&bob.effective_labels()),
        vec![
            row(P5, "bob", t(0)),
            row(P1, "bob", t(1)),
            row(P0, "bob", t(1)),
        ]
    );
}

#[test]
fn merged_labels_file_loads_and_is_what_merge_writes() {
    let labels = read_labels_file(&golden("labels.json")).unwrap();
    // P1 is a 1-1 conflict (alice -1, bob 1): majority drops both; P5 comes from bob alone.
    assert_eq!(
        answers(&labels),
        vec![
            row(P4, "alice", t(-1)),
            row(P2, "alice", Answer::Skip),
            row(P3, "alice", t(1)),
            row(P5, "bob", t(0)),
            row(P0, "alice", t(1)),
            row(P0, "bob", t(1)),
        ]
    );
    // The 1-1 conflict the majority dropped is kept apart, for later merges.
    let full = read_labels_file_full(&golden("labels.json")).unwrap();
    assert_eq!(full.labels, labels);
    assert_eq!(
        answers(&full.set_aside),
        vec![row(P1, "alice", t(-1)), row(P1, "bob", t(1))]
    );
    assert_eq!(
        encode_labels_file_parts_with(&full.labels, &full.set_aside).concat(),
        bytes("labels.json")
    );
    let merged = merge_paths(
        &[golden("shard-alice.jsonl"), golden("shard-bob.jsonl")],
        ConflictPolicy::Majority,
    )
    .unwrap();
    assert_eq!(merged.labels, labels);
    assert_eq!(merged.set_aside, full.set_aside);
    assert_eq!(merged.summary.conflicts, 1);
    assert_eq!(merged.summary.dropped, 2);

    // A labels file written before `set_aside` existed loads as it did: the same labels.
    let old = read_labels_file_full(&golden("labels-before-set-aside.json")).unwrap();
    assert_eq!(old.labels, labels);
    assert!(old.set_aside.is_empty());
    assert_eq!(
        encode_labels_file(&old.labels),
        bytes("labels-before-set-aside.json")
    );
}

#[test]
fn papers_csv_imports_and_is_what_export_writes() {
    let csv = bytes("paper.csv");
    let imported = import_csv(&golden("paper.csv"), &csv, &ImportOptions::default(), None).unwrap();
    // Every ordinal label of labels.json; the skip has no CSV form.
    let expected: Vec<(String, String, Answer)> =
        answers(&read_labels_file(&golden("labels.json")).unwrap())
            .into_iter()
            .filter(|(_, _, a)| *a != Answer::Skip)
            .map(|(p, _, a)| (p, "import".to_string(), a))
            .collect();
    assert_eq!(answers(&imported), expected);
    for l in &imported {
        assert_eq!((l.a.w, l.a.h, l.b.w, l.b.h), (12, 8, 12, 8));
        assert!(l.a.fp.is_empty(), "no fingerprints in the CSV");
    }
    let labels = read_labels_file(&golden("labels.json")).unwrap();
    let (written, report) = export_csv(&labels).unwrap();
    assert_eq!(written, csv);
    assert_eq!(
        (report.rows, report.labels, report.skipped_not_written),
        (3, 5, 1)
    );
}

#[test]
fn every_golden_file_validates_against_the_images_the_plan_remembers() {
    // From another working directory, with no --images: the plan says where its images are.
    let elsewhere = tempfile::tempdir().unwrap();
    let files = [
        "plan.json",
        "plan-before-images-dir.json",
        "shard-alice.jsonl",
        "shard-bob.jsonl",
        "labels.json",
        "labels-before-set-aside.json",
        "paper.csv",
    ];
    let paths: Vec<PathBuf> = files.iter().map(|f| golden(f)).collect();
    let mut args = vec!["validate"];
    args.extend(paths.iter().map(|p| s(p)));
    let out = common::ok_in(elsewhere.path(), &args);
    assert!(out.contains("all 7 files agree with 4 images"), "{out}");
    assert!(out.contains("remembered by"), "{out}");
}
