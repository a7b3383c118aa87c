//! `wrizz simulate` (the simulated annotator) and `wrizz study scaling --quick`, through the
//! real binary on tiny synthetic scenes.

mod common;

use std::path::{Path, PathBuf};

use common::{fails, ok, s};
use wrizz::labels::format::Ordinal;

/// Four 48x32 synth scenes and a plan of 10 intra + 5 cross pairs per couple on them.
fn scenes_and_plan(dir: &Path, seed: &str) -> (PathBuf, PathBuf) {
    let scenes = dir.join(format!("scenes-{seed}"));
    ok(&[
        "synth",
        "-o",
        s(&scenes),
        "--count",
        "4",
        "--size",
        "48x32",
        "--seed",
        seed,
    ]);
    let plan = dir.join(format!("plan-{seed}.json"));
    ok(&[
        "plan",
        s(&scenes.join("images")),
        "-o",
        s(&plan),
        "--intra-per-image",
        "10",
        "--cross-per-image-pair",
        "5",
    ]);
    (scenes, plan)
}

fn simulate(scenes: &Path, plan: &Path, out: &Path, extra: &[&str]) -> Vec<u8> {
    let mut args = vec![
        "simulate",
        "--scenes",
        s(scenes),
        "--plan",
        s(plan),
        "-o",
        s(out),
    ];
    args.extend_from_slice(extra);
    ok(&args);
    std::fs::read(out).unwrap()
}

#[test]
fn simulate_is_repeatable_and_seeded() {
    let dir = tempfile::tempdir().unwrap();
    let (scenes, plan) = scenes_and_plan(dir.path(), "1");
    let noisy = ["--noise", "0.5", "--seed"];
    let out = |n: &str| dir.path().join(format!("{n}.json"));
    let a = simulate(&scenes, &plan, &out("a"), &[&noisy[..], &["3"]].concat());
    let b = simulate(&scenes, &plan, &out("b"), &[&noisy[..], &["3"]].concat());
    let c = simulate(&scenes, &plan, &out("c"), &[&noisy[..], &["4"]].concat());
    assert_eq!(a, b, "the same seed gives the same bytes");
    assert_ne!(a, c, "another seed gives other answers or times");
    // An ordinary labels file: the library reads it and validate accepts it.
    let labels = wrizz::labels::files::read_labels_file(&out("a")).unwrap();
    assert_eq!(labels.len(), 50); // 4 x 10 intra + 2 couples x 5 cross
    assert!(labels
        .iter()
        .all(|l| l.annotator == "sim:3" && l.shown_ms > 0));
    ok(&["validate", s(&out("a")), s(&plan)]);
}

#[test]
fn noise_zero_honours_the_equal_band() {
    let dir = tempfile::tempdir().unwrap();
    let (scenes, plan) = scenes_and_plan(dir.path(), "2");
    let mut equal_counts = vec![];
    for band in ["0", "0.3"] {
        let out = dir.path().join(format!("band-{band}.json"));
        simulate(
            &scenes,
            &plan,
            &out,
            &["--noise", "0", "--equal-band", band],
        );
        let band: f32 = band.parse().unwrap();
        let labels = wrizz::labels::files::read_labels_file(&out).unwrap();
        let gt = |image: &str, x: u32, y: u32| {
            let (w, _, v) =
                wrizz::synth::load_traversability(&scenes.join("traversability").join(image))
                    .unwrap();
            v[(y * w + x) as usize]
        };
        let mut equal = 0;
        for l in &labels {
            let d = gt(&l.b.image, l.b.x, l.b.y) - gt(&l.a.image, l.a.x, l.a.y);
            let want = if d.abs() <= band {
                equal += 1;
                Ordinal::Equal
            } else if d > 0.0 {
                Ordinal::BMore
            } else {
                Ordinal::AMore
            };
            assert_eq!(
                l.answer.ordinal(),
                Some(want),
                "pair {} with d = {d}",
                l.pair
            );
        }
        equal_counts.push(equal);
    }
    assert!(equal_counts[1] > equal_counts[0], "{equal_counts:?}");
}

#[test]
fn errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let (scenes, plan) = scenes_and_plan(dir.path(), "3");
    let out = dir.path().join("out.json");
    // Scenes of another seed: same names and sizes, other pictures.
    let (other, _) = scenes_and_plan(dir.path(), "4");
    let err = fails(&[
        "simulate",
        "--scenes",
        s(&other),
        "--plan",
        s(&plan),
        "-o",
        s(&out),
    ]);
    assert!(err.contains(s(&other.join("images"))), "{err}");
    assert!(
        err.contains("other scenes") && err.contains(s(&plan)),
        "{err}"
    );
    // A scene whose ground truth is missing.
    let missing = scenes.join("traversability/scene_0002.png");
    std::fs::remove_file(&missing).unwrap();
    let err = fails(&[
        "simulate",
        "--scenes",
        s(&scenes),
        "--plan",
        s(&plan),
        "-o",
        s(&out),
    ]);
    assert!(err.contains(s(&missing)), "{err}");
    assert!(!out.exists(), "nothing is written on an error");
    let err = fails(&[
        "simulate",
        "--scenes",
        s(&dir.path().join("nowhere")),
        "--plan",
        s(&plan),
        "-o",
        s(&out),
    ]);
    assert!(err.contains("nowhere"), "{err}");
}

#[cfg(feature = "train")]
#[test]
fn study_scaling_quick_writes_json_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    let stdout = ok(&["study", "scaling", "--quick", "-o", s(&out)]);
    assert!(
        stdout.contains("HDR@0.25") && stdout.contains("label ratio"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("scaling.json")).unwrap()).unwrap();
    let arms = json["arms"].as_object().unwrap();
    assert_eq!(arms.keys().collect::<Vec<_>>(), ["active", "random"]);
    for points in arms.values() {
        let points = points.as_array().unwrap();
        let labels: Vec<u64> = points
            .iter()
            .map(|p| p["labels"].as_u64().unwrap())
            .collect();
        assert_eq!(labels, [8, 16]);
        for p in points {
            assert_eq!(p["seed"], 1);
            assert!(p["seconds"].as_f64().unwrap() > 0.0);
            let hdr = p["hdr"].as_object().unwrap();
            assert_eq!(hdr.keys().collect::<Vec<_>>(), ["0.1", "0.25", "0.5"]);
            assert!(hdr
                .values()
                .all(|v| (0.0..=1.0).contains(&v.as_f64().unwrap())));
        }
    }
    // Paired arms: the first round is the same labels, so the same model and numbers.
    assert_eq!(arms["random"][0], arms["active"][0]);
    let png = image::open(out.join("scaling.png")).unwrap();
    assert_eq!((png.width(), png.height()), (800, 500));

    // Run again in the same folder: the finished seed is kept, not trained again.
    let before = std::fs::read(out.join("scaling.json")).unwrap();
    let again = ok(&["study", "scaling", "--quick", "-o", s(&out)]);
    assert!(again.contains("seed 1: done in an earlier run"), "{again}");
    assert!(!again.contains("labels: HDR"), "trained again: {again}");
    assert_eq!(std::fs::read(out.join("scaling.json")).unwrap(), before);
    // Other settings there are refused, naming the difference.
    let e = fails(&[
        "study",
        "scaling",
        "--quick",
        "--epochs",
        "3",
        "-o",
        s(&out),
    ]);
    assert!(
        e.contains("other settings") && e.contains("epochs: 2 there, 3 now"),
        "{e}"
    );
}

#[cfg(feature = "train")]
#[test]
fn study_scaling_runs_on_class_masks_with_a_tier_map() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("real");
    ok(&[
        "synth",
        "-o",
        s(&scenes),
        "--count",
        "12",
        "--size",
        "96x64",
        "--seed",
        "4",
    ]);
    let out = dir.path().join("study");
    let stdout = ok(&[
        "study",
        "scaling",
        "--quick",
        "--arms",
        "random",
        "--images",
        s(&scenes.join("images")),
        "--masks",
        s(&scenes.join("masks")),
        "--tiers",
        s(&scenes.join("tiers.json")),
        "--test-fraction",
        "0.25",
        "-o",
        s(&out),
    ]);
    // 12 images, a quarter held out as one block of consecutive names.
    assert!(stdout.contains("9 pool images"), "{stdout}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("scaling.json")).unwrap()).unwrap();
    let labels: Vec<u64> = json["arms"]["random"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["labels"].as_u64().unwrap())
        .collect();
    assert_eq!(labels, [8, 16]);
}
