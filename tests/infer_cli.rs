//! `wrizz eval` and `wrizz predict` with `--precision`: the BatchNorm-folded network in fp32 and
//! in bf16 give the same scores and maps, up to bf16 rounding.
#![cfg(feature = "train")]

mod common;

use common::{ok, s, wrizz};
use wrizz::labels::plan::PlanSettings;

#[test]
fn eval_and_predict_agree_across_precisions() {
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("labels.json");
    let settings = PlanSettings {
        seed: 3,
        intra_per_image: 8,
        cross_per_image_pair: 3,
        ..Default::default()
    };
    let (images, set) = wrizz::train::demo::make_labeled_set(
        &dir.path().join("set"),
        &labels,
        6,
        (48, 32),
        3,
        settings,
    )
    .unwrap();
    let run = dir.path().join("run");
    ok(&[
        "train",
        "--images",
        s(&images),
        "--labels",
        s(&labels),
        "--out",
        s(&run),
        "--epochs",
        "2",
        "--size",
        "32x48",
        "--batch",
        "2",
        "--precision",
        "fp32",
    ]);

    let hdr = |precision: &str| -> Vec<f64> {
        let json = ok(&[
            "eval",
            "--model",
            s(&run),
            "--images",
            s(&images),
            "--labels",
            s(&labels),
            "--json",
            "--precision",
            precision,
        ]);
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        let r = &v["models"][0]["hdr"];
        assert_eq!(r["table_i"]["pairs"], set.len() as u64);
        r["table_ii"]
            .as_array()
            .unwrap()
            .iter()
            .map(|h| h["all"].as_f64().unwrap())
            .collect()
    };
    let (full, half) = (hdr("fp32"), hdr("bf16"));
    assert_eq!(full.len(), 3);
    for (f, h) in full.iter().zip(&half) {
        // A few pairs near a threshold may flip under bf16 rounding, not more.
        assert!((f - h).abs() <= 0.1, "fp32 HDR {full:?} vs bf16 {half:?}");
    }

    let img = images.join("scene_0001.png");
    let map = |precision: &str| -> image::GrayImage {
        let out = dir.path().join(format!("pred-{precision}"));
        ok(&[
            "predict",
            "--model",
            s(&run),
            s(&img),
            "-o",
            s(&out),
            "--precision",
            precision,
        ]);
        image::open(out.join("scene_0001.trav.png"))
            .unwrap()
            .to_luma8()
    };
    let (full, half) = (map("fp32"), map("bf16"));
    assert_eq!(full.dimensions(), (48, 32));
    assert_eq!(half.dimensions(), (48, 32));
    let worst = full
        .pixels()
        .zip(half.pixels())
        .map(|(a, b)| (a[0] as i32 - b[0] as i32).abs())
        .max()
        .unwrap();
    assert!(worst <= 8, "bf16 map strays by {worst}/255 from fp32");

    let bad = wrizz(&[
        "predict",
        "--model",
        s(&run),
        s(&img),
        "-o",
        s(&dir.path().join("x")),
        "--precision",
        "fp16",
    ]);
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("fp16"),
        "the error names the bad value"
    );
}
