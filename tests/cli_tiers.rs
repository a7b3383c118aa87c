//! Table IV through the real binary on `wrizz synth` output: a tiny segmentation run, a W-RIZZ run
//! on automatic labels initialised from it (MT+PT), then `eval --tiers --json --save-maps`; the
//! four metrics recomputed here from the saved maps and the masks must equal the printed ones.
#![cfg(feature = "train")]

mod common;

use common::{fails, ok, s, stderr, wrizz};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

const TINY: &[&str] = &["--size", "32x48", "--batch", "2", "--seed", "1"];

/// Copies scenes `range` of a synth set (images and masks) into `to`.
fn copy_scenes(from: &Path, to: &Path, range: std::ops::Range<usize>) {
    for sub in ["images", "masks"] {
        std::fs::create_dir_all(to.join(sub)).unwrap();
        for i in range.clone() {
            let name = format!("scene_{i:04}.png");
            std::fs::copy(from.join(sub).join(&name), to.join(sub).join(&name)).unwrap();
        }
    }
}

/// Synth's tier map with "sky" ignored, so saved maps must carry 255; returns the mask value ->
/// tier table (None: ignored).
fn map_with_ignored_sky(synth: &Path, out: &Path) -> BTreeMap<u8, Option<u8>> {
    let mut map: Value =
        serde_json::from_slice(&std::fs::read(synth.join("tiers.json")).unwrap()).unwrap();
    let mut tiers = BTreeMap::new();
    for class in map["classes"].as_array_mut().unwrap() {
        let index = class["index"].as_u64().unwrap() as u8;
        if class["name"] == "sky" {
            let c = class.as_object_mut().unwrap();
            c.remove("tier");
            c.insert("ignore".into(), Value::Bool(true));
            tiers.insert(index, None);
        } else {
            tiers.insert(index, Some(class["tier"].as_u64().unwrap() as u8));
        }
    }
    std::fs::write(out, serde_json::to_vec_pretty(&map).unwrap()).unwrap();
    tiers
}

/// The four metrics from a confusion matrix, computed here from their definitions.
fn metrics(c: &[[u64; 4]; 4]) -> [Option<f64>; 4] {
    let total: u64 = c.iter().flatten().sum();
    let (mut ious, mut accs, mut fw_iou, mut fw_acc) = (vec![], vec![], 0.0, 0.0);
    for (k, row) in c.iter().enumerate() {
        let gt: u64 = row.iter().sum();
        let pred: u64 = c.iter().map(|r| r[k]).sum();
        let hit = row[k] as f64;
        if gt + pred > 0 {
            let iou = hit / ((gt + pred) as f64 - hit);
            ious.push(iou);
            fw_iou += gt as f64 / total as f64 * iou;
        }
        if gt > 0 {
            let acc = hit / gt as f64;
            accs.push(acc);
            fw_acc += gt as f64 / total as f64 * acc;
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    [mean(&ious), Some(fw_iou), mean(&accs), Some(fw_acc)]
}

#[test]
fn table_iv_matches_the_saved_maps() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let synth = d.join("synth");
    ok(&[
        "synth",
        "-o",
        s(&synth),
        "--count",
        "8",
        "--size",
        "48x32",
        "--seed",
        "3",
    ]);
    let map = d.join("map.json");
    let tiers = map_with_ignored_sky(&synth, &map);
    let (train, test) = (d.join("train"), d.join("test"));
    copy_scenes(&synth, &train, 0..5);
    copy_scenes(&synth, &test, 5..8);
    let (train_images, train_masks) = (train.join("images"), train.join("masks"));

    // The segmentation baseline.
    let seg = d.join("seg");
    let mut args = vec![
        "train",
        "--task",
        "segment",
        "--images",
        s(&train_images),
        "--masks",
        s(&train_masks),
        "--tiers",
        s(&map),
        "--out",
        s(&seg),
        "--epochs",
        "2",
        "--val-fraction",
        "0.2",
    ];
    args.extend_from_slice(TINY);
    // Without its masks the task is a wrong command line, refused before any work.
    let no_masks: Vec<&str> = args
        .iter()
        .enumerate()
        .filter(|&(i, a)| *a != "--masks" && (i == 0 || args[i - 1] != "--masks"))
        .map(|(_, a)| *a)
        .collect();
    let o = wrizz(&no_masks);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--task segment needs --masks DIR"));
    assert!(!seg.exists());
    let out = ok(&args);
    assert!(
        out.contains("epoch 2/2") && out.contains("val mIoU"),
        "{out}"
    );
    let side: Value =
        serde_json::from_slice(&std::fs::read(seg.join("best.json")).unwrap()).unwrap();
    assert_eq!(side["variant"], "segment");
    assert_eq!(
        side["segment"]["classes"].as_array().unwrap().len(),
        tiers.len()
    );

    // W-RIZZ on automatic labels, initialised from the segmentation run but its head (MT+PT).
    let labels = d.join("labels.json");
    ok(&[
        "autolabel",
        "--images",
        s(&train_images),
        "--masks",
        s(&train_masks),
        "--tiers",
        s(&map),
        "-o",
        s(&labels),
        "--seed",
        "2",
    ]);
    let mt = d.join("mt");
    let mut args = vec![
        "train",
        "--images",
        s(&train_images),
        "--labels",
        s(&labels),
        "--out",
        s(&mt),
        "--epochs",
        "1",
        "--no-mean-teacher",
        "--init",
        s(&seg),
    ];
    args.extend_from_slice(TINY);
    let out = ok(&args);
    assert!(
        out.contains("(2 ignored)"),
        "the head alone is left out: {out}"
    );

    // A segmentation model cannot be scored by HDR, nor a W-RIZZ one on tiers without cutoffs.
    let err = fails(&[
        "eval",
        "--model",
        s(&seg),
        "--images",
        s(&train_images),
        "--labels",
        s(&labels),
    ]);
    assert!(err.contains("segmentation model"), "{err}");
    let (test_images, test_masks) = (test.join("images"), test.join("masks"));
    let err = fails(&[
        "eval",
        "--tiers",
        s(&map),
        "--images",
        s(&test_images),
        "--masks",
        s(&test_masks),
        "--model",
        s(&mt),
    ]);
    assert!(err.contains("--train-images"), "{err}");

    let maps = d.join("maps");
    let base = [
        "eval",
        "--tiers",
        s(&map),
        "--train-images",
        s(&train_images),
        "--train-masks",
        s(&train_masks),
        "--images",
        s(&test_images),
        "--masks",
        s(&test_masks),
        "--model",
        s(&seg),
        s(&mt),
    ];
    let mut args = base.to_vec();
    args.extend(["--json", "--save-maps", s(&maps)]);
    let json: Value = serde_json::from_str(&ok(&args)).unwrap();
    let models = json["models"].as_array().unwrap();
    assert_eq!(models.len(), 2);
    for (m, name, kind) in [(&models[0], "seg", "segment"), (&models[1], "mt", "wrizz")] {
        assert_eq!(m["kind"], kind);
        let cutoffs = m["cutoffs"].as_array().unwrap();
        assert_eq!(cutoffs.len(), if kind == "wrizz" { 3 } else { 0 });
        let mut c = [[0u64; 4]; 4];
        let mut ignored = 0;
        for i in 5..8 {
            let stem = format!("scene_{i:04}");
            let saved = image::open(maps.join(name).join(format!("{stem}.png"))).unwrap();
            let saved = saved.as_luma8().expect("8-bit grey").clone();
            let mask = image::open(test_masks.join(format!("{stem}.png")))
                .unwrap()
                .into_luma8();
            assert_eq!(saved.dimensions(), mask.dimensions());
            for (p, g) in saved.pixels().zip(mask.pixels()) {
                match tiers[&g[0]] {
                    None => {
                        assert_eq!(p[0], 255, "an ignored pixel is 255");
                        ignored += 1;
                    }
                    Some(t) => {
                        assert!(p[0] < 4, "a tier, got {}", p[0]);
                        c[t as usize][p[0] as usize] += 1;
                    }
                }
            }
        }
        assert!(ignored > 0, "the test scenes show sky");
        let want = metrics(&c);
        for (key, w) in ["miou", "fw_miou", "macc", "fw_macc"].iter().zip(want) {
            let got = m[key].as_f64();
            assert!(
                got.zip(w).is_some_and(|(g, w)| (g - w).abs() < 1e-9),
                "{name} {key}: printed {got:?}, recomputed {w:?}"
            );
        }
        let gt_pixels: u64 = (0..4)
            .map(|k| m["per_tier"][k.to_string()]["pixels"].as_u64().unwrap())
            .sum();
        assert_eq!(gt_pixels, c.iter().flatten().sum::<u64>());
    }

    // The text table: cutoffs printed first, then Table IV and its footnote.
    let text = ok(&base);
    assert!(text.contains(&format!("cutoffs of {}", s(&mt))), "{text}");
    assert!(
        text.contains("Table IV") && text.contains("fw-mIoU"),
        "{text}"
    );
    assert!(
        text.contains("Means run over the tiers that occur"),
        "{text}"
    );
}

/// A synth set of 12 scenes in `d/synth` (images, masks, tiers.json).
fn synth_set(d: &Path) -> std::path::PathBuf {
    let synth = d.join("synth");
    ok(&[
        "synth",
        "-o",
        s(&synth),
        "--count",
        "12",
        "--size",
        "80x48",
        "--seed",
        "5",
    ]);
    synth
}

/// `wrizz train --task segment` on `synth` with tiny settings, then `more`.
fn segment_args<'a>(synth: &'a Path, more: &[&'a str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "train",
        "--task",
        "segment",
        "--images",
        s(&synth.join("images")),
        "--masks",
        s(&synth.join("masks")),
        "--tiers",
        s(&synth.join("tiers.json")),
        "--size",
        "48x80",
        "--batch",
        "4",
        "--seed",
        "1",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    args.extend(more.iter().map(|a| a.to_string()));
    args
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn a_segment_dry_run_prints_its_plan_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let synth = synth_set(dir.path());
    let run = dir.path().join("run");
    let args = segment_args(
        &synth,
        &[
            "--out",
            s(&run),
            "--epochs",
            "3",
            "--lr-step",
            "2",
            "--val-fraction",
            "0.25",
        ],
    );
    let mut json = args.clone();
    json.extend(["--dry-run".into(), "--json".into()]);
    let plan: Value = serde_json::from_str(&ok(&strs(&json))).unwrap();
    assert_eq!(plan["task"], "segment");
    assert_eq!(plan["tier_map"], "synth");
    assert_eq!(plan["classes"].as_array().unwrap().len(), 10, "{plan}");
    // 12 images, the last 3 held out; 9 in batches of 4.
    assert_eq!(
        (&plan["images"], &plan["train_images"], &plan["val_images"]),
        (&Value::from(12), &Value::from(9), &Value::from(3)),
        "{plan}"
    );
    assert_eq!(plan["steps_per_epoch"], 3, "{plan}");
    let lr: Vec<f64> = plan["lr_by_epoch"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(lr.len(), 3);
    assert!(
        (lr[1] - 1e-3).abs() < 1e-12 && (lr[2] - 1e-4).abs() < 1e-12,
        "{lr:?}"
    );
    let mut text = args.clone();
    text.push("--dry-run".into());
    let text = ok(&strs(&text));
    assert!(
        text.contains("training segmentation for 3 epochs")
            && text.contains("10 of tier map synth")
            && text.contains("steps per epoch: 3"),
        "{text}"
    );
    assert!(!run.exists(), "a dry run writes no run directory");
    // Without --out, too.
    let mut bare = segment_args(&synth, &["--dry-run"]);
    bare.push("--json".into());
    ok(&strs(&bare));
    // The 80x48 scenes at --size 80x48 (height 80, width 48): turned sideways, and warned of.
    let mut sideways = segment_args(&synth, &["--dry-run", "--size", "80x48"]);
    let at = sideways.iter().position(|a| a == "48x80").unwrap();
    sideways.drain(at - 1..=at);
    let o = common::wrizz(&strs(&sideways));
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(
        common::stderr(&o).contains("Did you mean --size 48x80?"),
        "{}",
        common::stderr(&o)
    );
}

#[test]
fn a_segment_run_refuses_wrizz_only_flags_naming_them() {
    let dir = tempfile::tempdir().unwrap();
    let synth = synth_set(dir.path());
    let run = dir.path().join("run");
    for extra in [&["--dry-run"][..], &[]] {
        let mut args = segment_args(
            &synth,
            &[
                "--out",
                s(&run),
                "--loss",
                "rizz",
                "--no-mean-teacher",
                "--beta",
                "3",
            ],
        );
        args.extend(extra.iter().map(|a| a.to_string()));
        let o = common::wrizz(&strs(&args));
        assert_eq!(o.status.code(), Some(2), "a wrong command line");
        let err = common::stderr(&o);
        assert!(
            err.contains("--loss, --no-mean-teacher, --beta are for --task wrizz"),
            "{err}"
        );
    }
    assert!(!run.exists(), "nothing was trained");
}

/// `synth`'s tier map edited by `edit`, written to `to`.
fn edited_map(synth: &Path, to: &Path, edit: impl Fn(&mut Value)) {
    let mut map: Value =
        serde_json::from_slice(&std::fs::read(synth.join("tiers.json")).unwrap()).unwrap();
    edit(&mut map);
    std::fs::write(to, serde_json::to_vec_pretty(&map).unwrap()).unwrap();
}

#[test]
fn a_segment_resume_compares_the_maps_content_and_eval_says_what_differs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let synth = synth_set(d);
    let run = d.join("run");
    let out = ok(&strs(&segment_args(
        &synth,
        &["--out", s(&run), "--epochs", "1"],
    )));
    assert!(out.contains("steps per epoch, 1 epoch, 48x80"), "{out}");
    assert!(
        run.join("run.tiers.json").is_file(),
        "the run keeps its map"
    );
    let resume_with = |map: &Path| {
        let mut args = segment_args(&synth, &["--resume", s(&run), "--epochs", "2", "--dry-run"]);
        let at = args.iter().position(|a| a == "--tiers").unwrap();
        args[at + 1] = s(map).to_string();
        args
    };
    // The same content under another path (and another description) is the run's map.
    let copy = d.join("copy.json");
    edited_map(&synth, &copy, |m| m["description"] = "a copy".into());
    let plan = ok(&strs(&resume_with(&copy)));
    assert!(plan.contains("resuming at epoch 2 of 2"), "{plan}");

    let sky_ignored = d.join("sky-ignored.json");
    edited_map(&synth, &sky_ignored, |m| {
        let sky = m["classes"][0].as_object_mut().unwrap();
        sky.remove("tier");
        sky.insert("ignore".into(), Value::Bool(true));
    });
    let err = fails(&strs(&resume_with(&sky_ignored)));
    assert!(
        err.contains("not the map the run trained with")
            && err.contains(r#"class "sky" is ignored (the run's: tier 0)"#),
        "{err}"
    );
    // A run from before the copy's rename kept it as tiers.json: still compared, by that file.
    std::fs::rename(run.join("run.tiers.json"), run.join("tiers.json")).unwrap();
    let err = fails(&strs(&resume_with(&sky_ignored)));
    assert!(
        err.contains(&format!("({})", run.join("tiers.json").display()))
            && err.contains(r#"class "sky" is ignored (the run's: tier 0)"#),
        "{err}"
    );
    std::fs::rename(run.join("tiers.json"), run.join("run.tiers.json")).unwrap();
    let renamed = d.join("renamed.json");
    edited_map(&synth, &renamed, |m| {
        m["name"] = "other".into();
        m["classes"][1]["tier"] = 3.into();
        m["classes"][2]["index"] = 200.into();
    });
    let err = fails(&strs(&resume_with(&renamed)));
    assert!(
        err.contains("its name is other (the run's: synth)")
            && err.contains(r#"class "grass" is tier 3 (the run's: tier 2)"#)
            && err.contains(r#"class "bush" is index 200 (the run's: index 2)"#),
        "{err}"
    );
    let reordered = d.join("reordered.json");
    edited_map(&synth, &reordered, |m| {
        m["classes"].as_array_mut().unwrap().swap(0, 1);
    });
    let err = fails(&strs(&resume_with(&reordered)));
    assert!(
        err.contains(
            r#"the same classes in another order: class 1 is "grass" in the map, "sky" in the run's map"#
        ),
        "{err}"
    );
    // eval --tiers with the reordered map says the same of the model.
    let err = fails(&[
        "eval",
        "--tiers",
        s(&reordered),
        "--images",
        s(&synth.join("images")),
        "--masks",
        s(&synth.join("masks")),
        "--model",
        s(&run),
    ]);
    assert!(
        err.contains(
            r#"class 1 is "grass" in this map, "sky" in the model (trained with tier map synth)"#
        ),
        "{err}"
    );
}
