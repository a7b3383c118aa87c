//! `wrizz merge`, `wrizz stats` and `wrizz validate` on shards written through ShardWriter.

mod common;
use common::*;
use std::path::Path;
use wrizz::labels::files::read_labels_file;
use wrizz::labels::format::{Answer, Ordinal, PairLabel, Record, Retraction};
use wrizz::labels::plan::{Plan, PlanSettings};
use wrizz::labels::shard::ShardWriter;

fn label_of(plan: &Plan, pair: usize, t: i8, who: &str) -> PairLabel {
    let p = &plan.pairs[pair];
    PairLabel {
        pair: p.id.clone(),
        kind: p.kind,
        a: p.a.clone(),
        b: p.b.clone(),
        answer: Answer::Ordinal(Ordinal::from_t(t).unwrap()),
        annotator: who.into(),
        time: format!("2026-12-13T06:00:{pair:02}.000Z"),
        shown_ms: 700,
        repeat: false,
    }
}

/// Images, a plan of 9 pairs, and shards: ann labels 0..6 (undoing one), bob labels 3..9,
/// agreeing on 3 and 4, disagreeing on 5, and skipping 8.
fn setup(root: &Path) -> Plan {
    write_pngs(&root.join("images"), 6, 30, 20);
    let plan = Plan::for_directory(&root.join("images"), PlanSettings::default()).unwrap();
    let shards = root.join("shards");
    let mut ann = ShardWriter::create(&shards, "ann").unwrap();
    for i in 0..6 {
        ann.append(&Record::Label(label_of(&plan, i, 1, "ann")))
            .unwrap();
    }
    ann.append(&Record::Retract(Retraction {
        pair: plan.pairs[0].id.clone(),
        annotator: "ann".into(),
        time: "2026-12-13T06:01:00.000Z".into(),
        repeat: None,
    }))
    .unwrap();
    let mut bob = ShardWriter::create(&shards, "bob").unwrap();
    for (i, t) in [(3, 1), (4, 1), (5, -1), (6, 0), (7, 0)] {
        bob.append(&Record::Label(label_of(&plan, i, t, "bob")))
            .unwrap();
    }
    let mut skip = label_of(&plan, 8, 0, "bob");
    skip.answer = Answer::Skip;
    bob.append(&Record::Label(skip)).unwrap();
    plan
}

#[test]
fn merge_counts_resolves_conflicts_and_is_idempotent() {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let shards = t.path().join("shards");
    let merged = t.path().join("merged.json");
    let out = ok(&["merge", s(&shards), "-o", s(&merged)]);
    // ann: 1..6 (5 labels), bob: 3..8 (5 ordinal + 1 skip); pair 5 conflicts and majority
    // drops it on the 1-1 tie: 10 - 2 = 8 ordinal labels.
    assert!(
        out.contains("conflicts                1   pair, policy majority, 2 labels dropped"),
        "{out}"
    );
    assert!(out.contains("ann vs bob"), "{out}");
    assert!(out.contains("conflict: pair"), "{out}");
    let labels = read_labels_file(&merged).unwrap();
    assert_eq!(
        labels.iter().filter(|l| l.answer != Answer::Skip).count(),
        8
    );
    assert_eq!(labels.len(), 9);
    // Agreement over pairs 3, 4, 5: 2 of 3.
    assert!(out.contains("66.7%   over 3 rating pairs"), "{out}");

    // stats on the merged file reads its set-aside votes too, and says so.
    let stats = ok(&["stats", s(&merged)]);
    assert!(
        stats.contains("set aside read           2   (of the labels above")
            && stats.contains("--conflicts keep-all"),
        "{stats}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&ok(&["stats", "--json", s(&merged)])).unwrap();
    assert_eq!(json["set_aside_read"], 2);
    let plain = ok(&["stats", s(&shards)]);
    assert!(!plain.contains("set aside read"), "{plain}");

    // Merging again, the output among the inputs, changes nothing.
    let first = std::fs::read(&merged).unwrap();
    ok(&["merge", s(&shards), s(&merged), "-o", s(&merged)]);
    assert_eq!(std::fs::read(&merged).unwrap(), first);

    let keep = t.path().join("keep.json");
    ok(&[
        "merge",
        s(&shards),
        "-o",
        s(&keep),
        "--conflicts",
        "keep-all",
    ]);
    assert_eq!(read_labels_file(&keep).unwrap().len(), 11);
    let drop = t.path().join("drop.json");
    ok(&["merge", s(&shards), "-o", s(&drop), "--conflicts", "drop"]);
    assert_eq!(read_labels_file(&drop).unwrap().len(), 9);

    // A shard's name for the merged file is refused before anything is written, since every
    // reader would then take it for a shard.
    let misnamed = t.path().join("merged.jsonl");
    let e = common::usage_error(&["merge", s(&shards), "-o", s(&misnamed)]);
    assert!(e.contains("name it .json"), "{e}");
    assert!(!misnamed.exists());
}

#[test]
fn stats_json_has_the_documented_keys() {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let out = ok(&["stats", "--json", s(&t.path().join("shards"))]);
    let v: serde_json::Value = serde_json::from_str(&out).expect("one JSON object");
    assert_eq!(v["labels"], 10);
    assert_eq!(v["skipped"], 1);
    assert_eq!(v["conflicts"], 1);
    assert_eq!(v["by_value"]["1"], 7);
    assert_eq!(v["by_value"]["-1"], 1);
    assert_eq!(v["by_value"]["0"], 2);
    assert_eq!(v["annotators"]["ann"]["labels"], 5);
    assert_eq!(v["annotators"]["bob"]["skipped"], 1);
    assert_eq!(v["agreement"]["pairs"], 3);
    let table = ok(&["stats", s(&t.path().join("shards"))]);
    assert!(
        table.contains("B more (t=1)") && table.contains("bob"),
        "{table}"
    );
}

#[test]
fn torn_tail_is_a_warning_and_a_bad_line_an_error_naming_file_and_line() {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let shards = t.path().join("shards");
    let shard = std::fs::read_dir(&shards)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_str().unwrap().starts_with("bob-"))
        .unwrap();
    let good = std::fs::read(&shard).unwrap();
    let mut torn = good.clone();
    torn.extend_from_slice(b"{\"schema\":1,\"op\":\"lab");
    std::fs::write(&shard, &torn).unwrap();
    let o = wrizz(&["stats", "--json", s(&shards)]);
    assert!(o.status.success());
    assert!(stderr(&o).contains(":7: torn last line"), "{}", stderr(&o));

    let mut bad = good.clone();
    bad.extend_from_slice(b"{\"schema\":1,\"op\":\"label\"}\n");
    std::fs::write(&shard, &bad).unwrap();
    let merged = t.path().join("m.json");
    let err = fails(&["merge", s(&shards), "-o", s(&merged)]);
    let name = shard.file_name().unwrap().to_str().unwrap();
    assert!(err.contains(&format!("{name}:7:")), "{err}");
    assert!(!merged.exists());
    let err = fails(&["validate", s(&shards)]);
    assert!(
        err.contains(&format!("{name}:7:")) && err.contains("1 problem"),
        "{err}"
    );

    let err = fails(&["merge", s(&t.path().join("missing")), "-o", s(&merged)]);
    assert!(err.contains("missing: no such file"), "{err}");
}

#[test]
fn validate_checks_labels_against_images() {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let images = t.path().join("images");
    let shards = t.path().join("shards");
    let merged = t.path().join("merged.json");
    ok(&["merge", s(&shards), "-o", s(&merged)]);
    let out = ok(&["validate", s(&shards), s(&merged), "--images", s(&images)]);
    assert!(out.contains("agree with 6 images"), "{out}");
    write_png(&images.join("img03.png"), 30, 20, 99);
    let err = fails(&["validate", s(&shards), s(&merged), "--images", s(&images)]);
    assert!(err.contains("img03.png changed"), "{err}");
    assert!(err.contains("merged.json"), "{err}");
}

#[test]
fn no_command_replaces_a_file_of_another_kind() {
    let t = tempfile::tempdir().unwrap();
    let p = |name: &str| t.path().join(name);
    ok(&[
        "synth",
        "-o",
        s(&p("scenes")),
        "--count",
        "4",
        "--size",
        "32x24",
    ]);
    let images = p("scenes/images");
    let plan = p("plan.json");
    ok(&["plan", s(&images), "-o", s(&plan), "--seed", "1"]);
    let sim = p("sim.json");
    let simulate = |out: &Path| {
        vec![
            "simulate".to_string(),
            "--scenes".into(),
            s(&p("scenes")).into(),
            "--plan".into(),
            s(&plan).into(),
            "-o".into(),
            s(out).into(),
        ]
    };
    let args = simulate(&sim);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let csv = p("x.csv");
    ok(&["export", s(&sim), "-o", s(&csv)]);
    let shard = {
        let mut w = ShardWriter::create(&p("labels"), "ann").unwrap();
        let l = read_labels_file(&sim).unwrap().remove(0);
        w.append(&Record::Label(PairLabel {
            annotator: "ann".into(),
            ..l
        }))
        .unwrap();
        w.path().to_path_buf()
    };
    let notes = p("notes.txt");
    std::fs::write(&notes, "keep me\n").unwrap();

    let files = [&plan, &sim, &csv, &shard, &notes];
    let before: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let autolabel = |out: &Path| {
        vec![
            "autolabel".to_string(),
            "--images".into(),
            s(&images).into(),
            "--masks".into(),
            s(&p("scenes/masks")).into(),
            "--tiers".into(),
            s(&p("scenes/tiers.json")).into(),
            "-o".into(),
            s(out).into(),
        ]
    };
    let refused: Vec<(Vec<String>, &Path, &str)> = vec![
        (
            vec!["import".into(), s(&csv).into(), "-o".into(), s(&csv).into()],
            &csv,
            "a CSV file",
        ),
        (
            vec!["export".into(), s(&sim).into(), "-o".into(), s(&sim).into()],
            &sim,
            "a labels file",
        ),
        (
            vec![
                "export".into(),
                s(&sim).into(),
                "-o".into(),
                s(&shard).into(),
            ],
            &shard,
            "a label shard",
        ),
        (simulate(&plan), &plan, "a plan"),
        (
            vec!["merge".into(), s(&sim).into(), "-o".into(), s(&plan).into()],
            &plan,
            "a plan",
        ),
        (
            vec!["merge".into(), s(&sim).into(), "-o".into(), s(&csv).into()],
            &csv,
            "a CSV file",
        ),
        (
            vec![
                "merge".into(),
                s(&sim).into(),
                "-o".into(),
                s(&notes).into(),
            ],
            &notes,
            "a file wrizz does not recognise",
        ),
        (autolabel(&plan), &plan, "a plan"),
        (
            vec![
                "plan".into(),
                s(&images).into(),
                "-o".into(),
                s(&sim).into(),
                "--overwrite".into(),
            ],
            &sim,
            "a labels file",
        ),
    ];
    for (args, target, held) in &refused {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let e = fails(&args);
        assert!(
            e.contains(&format!("{} already holds {held}", target.display()))
                && e.contains("another name"),
            "{args:?}: {e}"
        );
    }
    for (f, b) in files.iter().zip(&before) {
        assert_eq!(&std::fs::read(f).unwrap(), b, "{} changed", f.display());
    }

    // The same kind may be replaced: merge onto its own input, export over its CSV, a plan
    // from scratch over the plan, autolabel and simulate over a labels file.
    ok(&["merge", s(&sim), "-o", s(&sim)]);
    ok(&["export", s(&sim), "-o", s(&csv)]);
    ok(&["plan", s(&images), "-o", s(&plan), "--overwrite"]);
    let args = autolabel(&sim);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let args = simulate(&sim);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
}

#[test]
fn a_time_that_is_not_rfc_3339_is_an_error_naming_file_and_line() {
    let t = tempfile::tempdir().unwrap();
    setup(t.path());
    let shards = t.path().join("shards");
    let shard = std::fs::read_dir(&shards)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_str().unwrap().starts_with("bob-"))
        .unwrap();
    let text = std::fs::read_to_string(&shard).unwrap();
    let second = text.lines().nth(1).unwrap();
    let time = &second[second.find("2026-12-13T").unwrap()..][..24];
    std::fs::write(&shard, text.replacen(time, "yesterday", 1)).unwrap();
    let name = shard.file_name().unwrap().to_str().unwrap();
    for args in [
        vec!["merge", s(&shards), "-o", s(&t.path().join("m.json"))],
        vec!["validate", s(&shards)],
    ] {
        let e = fails(&args);
        assert!(
            e.contains(&format!("{name}:2:")) && e.contains("time \"yesterday\""),
            "{args:?}: {e}"
        );
    }
    // In a labels file too.
    let merged = t.path().join("merged.json");
    std::fs::write(&shard, &text).unwrap();
    ok(&["merge", s(&shards), "-o", s(&merged)]);
    let bytes = std::fs::read_to_string(&merged).unwrap();
    let at = bytes.find("\"time\":\"").unwrap() + 8;
    let bad = format!("{}yesterday{}", &bytes[..at], &bytes[at + 24..]);
    std::fs::write(&merged, bad).unwrap();
    let e = fails(&["validate", s(&merged)]);
    assert!(
        e.contains("merged.json: label 1") && e.contains("line 2") && e.contains("yesterday"),
        "{e}"
    );
}
