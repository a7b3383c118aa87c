//! `wrizz autolabel` through the real binary: labels that agree with the mask tiers at every point,
//! reproducible bytes, files the other commands read, clear errors; synth → autolabel → validate.

mod common;

use common::{fails, ok, s, stderr, stdout, wrizz};
use image::{Rgb, RgbImage};
use std::collections::HashMap;
use std::path::Path;

const MAP: &str = r#"{
  "schema": 1,
  "kind": "wrizz-tiers",
  "name": "tiny",
  "encoding": "rgb",
  "tiers": 3,
  "classes": [
    {"name": "void", "rgb": [0, 0, 0], "ignore": true},
    {"name": "road", "rgb": [200, 200, 200], "tier": 2},
    {"name": "grass", "rgb": [0, 150, 0], "tier": 1},
    {"name": "tree", "rgb": [0, 60, 0], "tier": 0}
  ]
}
"#;

/// Tier of each colour of MAP (None: ignored).
fn tier_of(rgb: [u8; 3]) -> Option<i8> {
    match rgb {
        [200, 200, 200] => Some(2),
        [0, 150, 0] => Some(1),
        [0, 60, 0] => Some(0),
        [0, 0, 0] => None,
        other => panic!("colour {other:?} is not in the test map"),
    }
}

/// `n` images and masks (diagonal bands of the three classes, void in the top rows) and MAP.
fn dataset(root: &Path, n: u32, w: u32, h: u32) {
    for sub in ["images", "masks"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    let colours = [[200, 200, 200], [0, 150, 0], [0, 60, 0]];
    for i in 0..n {
        RgbImage::from_fn(w, h, |x, y| Rgb([(i * 9) as u8, x as u8, y as u8]))
            .save(root.join(format!("images/img{i:02}.png")))
            .unwrap();
        RgbImage::from_fn(w, h, |x, y| {
            if y < h / 4 {
                Rgb([0, 0, 0])
            } else {
                Rgb(colours[((x + y + i) / 5 % 3) as usize])
            }
        })
        .save(root.join(format!("masks/img{i:02}.png")))
        .unwrap();
    }
    std::fs::write(root.join("tiny.json"), MAP).unwrap();
}

/// `wrizz autolabel` of `dataset`'s images and masks, through its map, into `out`.
fn autolabel_args(root: &Path, out: &Path) -> Vec<String> {
    let path = |p: &Path| s(p).to_string();
    vec![
        "autolabel".into(),
        "--images".into(),
        path(&root.join("images")),
        "--masks".into(),
        path(&root.join("masks")),
        "--tiers".into(),
        path(&root.join("tiny.json")),
        "-o".into(),
        path(out),
    ]
}

fn autolabel(root: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args = autolabel_args(root, out);
    args.extend(extra.iter().map(|a| a.to_string()));
    ok(&argv(&args))
}

fn labels(path: &Path) -> Vec<serde_json::Value> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    assert_eq!(v["kind"], "wrizz-labels");
    v["labels"].as_array().unwrap().clone()
}

/// Every label's t is the sign of tier(B) - tier(A), read from the mask files, and no point is on
/// an ignored pixel. Returns the labels.
fn check_against_masks(
    out: &Path,
    masks: &Path,
    tier: &dyn Fn(&Path, u32, u32) -> Option<i8>,
) -> Vec<serde_json::Value> {
    let labels = labels(out);
    for l in &labels {
        let at = |e: &serde_json::Value| {
            let image = e["image"].as_str().unwrap();
            let stem = &image[..image.rfind('.').unwrap()];
            let mask = masks.join(format!("{stem}.png"));
            let (x, y) = (
                e["x"].as_u64().unwrap() as u32,
                e["y"].as_u64().unwrap() as u32,
            );
            tier(&mask, x, y).unwrap_or_else(|| panic!("point on an ignored pixel: {e}"))
        };
        let t = l["answer"].as_i64().unwrap() as i8;
        assert_eq!(t, (at(&l["b"]) - at(&l["a"])).signum(), "{l}");
    }
    labels
}

fn rgb_at(mask: &Path, x: u32, y: u32) -> [u8; 3] {
    image::open(mask).unwrap().to_rgb8().get_pixel(x, y).0
}

#[test]
fn labels_agree_with_the_mask_tiers_and_the_other_commands_read_them() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 8, 40, 30);
    let out = root.join("auto.json");
    let said = autolabel(root, &out, &["--intra-per-image", "6", "--seed", "4"]);
    assert!(
        said.contains("8 images, 52 labels from tier map tiny"),
        "{said}"
    );
    let labels = check_against_masks(&out, &root.join("masks"), &|m, x, y| {
        tier_of(rgb_at(m, x, y))
    });
    assert_eq!(labels.len(), 8 * 6 + 4);
    assert!(labels.iter().all(|l| l["annotator"] == "auto:tiny"));
    let answers: Vec<i64> = labels
        .iter()
        .map(|l| l["answer"].as_i64().unwrap())
        .collect();
    for t in [-1, 0, 1] {
        assert!(answers.contains(&t), "no t = {t} among {answers:?}");
    }
    // An ordinary labels file: validate against the images, merge (to the same bytes: it is
    // already sorted as merge sorts), export.
    ok(&["validate", s(&out), "--images", s(&root.join("images"))]);
    let merged = root.join("merged.json");
    ok(&["merge", s(&out), "-o", s(&merged)]);
    assert_eq!(
        std::fs::read(&merged).unwrap(),
        std::fs::read(&out).unwrap()
    );
    let csv = root.join("auto.csv");
    let said = ok(&["export", s(&out), "-o", s(&csv)]);
    assert!(said.contains("wrote 52 labels"), "{said}");
}

#[test]
fn the_default_is_three_pairs_per_two_images_mostly_in_the_bottom_half() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 40, 40, 32);
    let out = root.join("auto.json");
    autolabel(root, &out, &[]);
    let labels = labels(&out);
    let intra = labels.iter().filter(|l| l["kind"] == "intra").count();
    assert_eq!((intra, labels.len() - intra), (40, 20));
    let ys: Vec<u64> = labels
        .iter()
        .flat_map(|l| [l["a"]["y"].as_u64().unwrap(), l["b"]["y"].as_u64().unwrap()])
        .collect();
    let bottom = ys.iter().filter(|&&y| y >= 16).count() as f64 / ys.len() as f64;
    // 90% forced into the bottom half, and more than half of the rest (the top quarter is void).
    assert!(bottom > 0.9, "{bottom}");
    let none = root.join("uniform.json");
    autolabel(root, &none, &["--bottom-bias", "0"]);
    let ys: Vec<u64> = labels_ys(&none);
    let bottom0 = ys.iter().filter(|&&y| y >= 16).count() as f64 / ys.len() as f64;
    assert!(bottom0 < bottom, "{bottom0} vs {bottom}");
}

fn labels_ys(path: &Path) -> Vec<u64> {
    labels(path)
        .iter()
        .flat_map(|l| [l["a"]["y"].as_u64().unwrap(), l["b"]["y"].as_u64().unwrap()])
        .collect()
}

#[test]
fn same_seed_same_bytes_other_seed_other_labels() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 6, 32, 24);
    let (a, b, c) = (
        root.join("a.json"),
        root.join("b.json"),
        root.join("c.json"),
    );
    autolabel(root, &a, &["--seed", "9"]);
    autolabel(root, &b, &["--seed", "9"]);
    autolabel(root, &c, &["--seed", "10"]);
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
}

#[test]
fn bad_masks_and_maps_are_errors_naming_the_file() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 3, 32, 24);
    let run = |map: &str| {
        fails(&[
            "autolabel",
            "--images",
            s(&root.join("images")),
            "--masks",
            s(&root.join("masks")),
            "--tiers",
            map,
            "-o",
            s(&root.join("out.json")),
        ])
    };
    let map = root.join("tiny.json");

    let mut odd = image::open(root.join("masks/img01.png")).unwrap().to_rgb8();
    odd.put_pixel(5, 20, Rgb([1, 2, 3]));
    odd.save(root.join("masks/img01.png")).unwrap();
    let e = run(s(&map));
    assert!(
        e.contains("img01.png") && e.contains("pixel (5, 20)") && e.contains("(1, 2, 3)"),
        "{e}"
    );

    RgbImage::from_pixel(30, 24, Rgb([0, 150, 0]))
        .save(root.join("masks/img01.png"))
        .unwrap();
    let e = run(s(&map));
    assert!(
        e.contains("masks/img01.png") && e.contains("30x24") && e.contains("32x24"),
        "{e}"
    );

    std::fs::remove_file(root.join("masks/img01.png")).unwrap();
    let e = run(s(&map));
    assert!(e.contains("no mask for image img01.png"), "{e}");
    RgbImage::from_pixel(32, 24, Rgb([0, 150, 0]))
        .save(root.join("masks/img01.png"))
        .unwrap();

    std::fs::write(&map, MAP.replace("\"tier\": 1", "\"tier\": 7")).unwrap();
    let e = run(s(&map));
    assert!(
        e.contains("tiny.json") && e.contains("grass") && e.contains("tier 7"),
        "{e}"
    );
    std::fs::write(&map, MAP.replace("\"tier\": 1}", "\"tier\": 1,}")).unwrap();
    let e = run(s(&map));
    assert!(e.contains("tiny.json: line 10"), "{e}");
    let e = run("nonesuch");
    assert!(e.contains("nonesuch") && e.contains("rugd"), "{e}");
    // Nothing was written by the failed runs.
    assert!(!root.join("out.json").exists());
}

#[test]
fn unreadable_images_stop_autolabel_unless_skipped_as_plan_skips_them() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 3, 32, 24);
    let broken = root.join("images/img03.png");
    std::fs::write(&broken, b"not a png").unwrap();
    let out = root.join("out.json");
    let mut args = autolabel_args(root, &out);
    let e = fails(&argv(&args));
    assert!(
        e.contains("1 of 4 images could not be read")
            && e.contains(s(&broken))
            && e.contains("pass --skip-unreadable to label the others"),
        "{e}"
    );
    assert!(!out.exists(), "nothing written on error");
    // Skipped: named in a warning, and the others labeled (the broken image has no mask either).
    args.push("--skip-unreadable".into());
    let o = wrizz(&argv(&args));
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("warning: 1 of 4 images could not be read")
            && stderr(&o).contains(s(&broken))
            && stderr(&o).contains("they get no labels (--skip-unreadable)"),
        "{}",
        stderr(&o)
    );
    assert!(stdout(&o).starts_with("3 images, "), "{}", stdout(&o));
    let labels = labels(&out);
    assert!(!labels.is_empty());
    assert!(labels
        .iter()
        .all(|l| l["a"]["image"] != "img03.png" && l["b"]["image"] != "img03.png"));
}

#[test]
fn masks_that_cannot_be_used_are_named_together_and_skipped_on_request() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    dataset(root, 4, 32, 24);
    std::fs::remove_file(root.join("masks/img01.png")).unwrap();
    std::fs::write(root.join("masks/img02.png"), b"not a png").unwrap();
    let out = root.join("out.json");
    let mut args = autolabel_args(root, &out);
    // Both at once, so a large set is fixed in one pass.
    let e = fails(&argv(&args));
    assert!(
        e.contains("2 of 4 masks could not be used")
            && e.contains("no mask for image img01.png")
            && e.contains("img02.png")
            && e.contains("pass --skip-unreadable"),
        "{e}"
    );
    assert!(!out.exists(), "nothing written on error");
    args.push("--skip-unreadable".into());
    let o = wrizz(&argv(&args));
    let err = stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("warning: 2 masks could not be used")
            && err.contains("img01.png")
            && err.contains("img02.png"),
        "{err}"
    );
    assert!(stdout(&o).starts_with("2 images, "), "{}", stdout(&o));
    let skipped = ["img01.png", "img02.png"];
    assert!(labels(&out).iter().all(|l| {
        !skipped.contains(&l["a"]["image"].as_str().unwrap())
            && !skipped.contains(&l["b"]["image"].as_str().unwrap())
    }));
    // A colour the map does not list is the map's mismatch, not an unreadable mask: it stops
    // autolabel even with --skip-unreadable.
    std::fs::remove_file(&out).unwrap();
    let mut odd = image::open(root.join("masks/img03.png")).unwrap().to_rgb8();
    odd.put_pixel(5, 20, Rgb([1, 2, 3]));
    odd.save(root.join("masks/img03.png")).unwrap();
    let e = fails(&argv(&args));
    assert!(
        e.contains("1 of 4 masks use classes the tier map tiny does not list")
            && e.contains("pixel (5, 20)"),
        "{e}"
    );
    assert!(!out.exists());
}

fn argv(args: &[String]) -> Vec<&str> {
    args.iter().map(String::as_str).collect()
}

#[test]
fn synth_output_autolabels_and_validates_with_no_shared_data() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    ok(&[
        "synth",
        "-o",
        s(root),
        "--count",
        "6",
        "--size",
        "64x40",
        "--seed",
        "3",
    ]);
    let out = root.join("auto.json");
    let said = ok(&[
        "autolabel",
        "--images",
        s(&root.join("images")),
        "--masks",
        s(&root.join("masks")),
        "--tiers",
        s(&root.join("tiers.json")),
        "-o",
        s(&out),
        "--intra-per-image",
        "4",
    ]);
    assert!(
        said.contains("6 images, 27 labels from tier map synth"),
        "{said}"
    );
    ok(&["validate", s(&out), "--images", s(&root.join("images"))]);
    // The map synth wrote, read here as plain JSON: grey value -> tier.
    let map: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("tiers.json")).unwrap()).unwrap();
    let tiers: HashMap<u64, i8> = map["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["index"].as_u64().unwrap(),
                c["tier"].as_i64().unwrap() as i8,
            )
        })
        .collect();
    let labels = check_against_masks(&out, &root.join("masks"), &|m, x, y| {
        let v = image::open(m).unwrap().to_luma8().get_pixel(x, y)[0];
        Some(tiers[&(v as u64)])
    });
    assert!(labels.iter().all(|l| l["annotator"] == "auto:synth"));
}

fn shared(rel: &str) -> std::path::PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data")
        .join(rel);
    assert!(p.is_dir(), "this test needs {}", p.display());
    p
}

#[test]
#[ignore = "needs ../shared/data/rugd-sample (cargo test --test cli_autolabel -- --ignored)"]
fn rugd_sample_autolabels_with_the_built_in_map() {
    let root = shared("rugd-sample");
    // The tiers from the paper, applied to the sample's own colormap file (not the shipped map).
    let tier_by_name: HashMap<&str, i8> = [
        ("concrete", 3),
        ("asphalt", 3),
        ("dirt", 2),
        ("sand", 2),
        ("grass", 2),
        ("gravel", 2),
        ("mulch", 2),
        ("rock-bed", 2),
        ("water", 1),
        ("bush", 1),
    ]
    .into_iter()
    .collect();
    let colormap = std::fs::read_to_string(root.join("RUGD_annotation-colormap.txt")).unwrap();
    let by_colour: HashMap<[u8; 3], i8> = colormap
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let rgb = [f[2], f[3], f[4]].map(|v| v.parse().unwrap());
            (rgb, *tier_by_name.get(f[1]).unwrap_or(&0))
        })
        .collect();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("rugd.json");
    let said = ok(&[
        "autolabel",
        "--images",
        s(&root.join("images")),
        "--masks",
        s(&root.join("annotations")),
        "--tiers",
        "rugd",
        "-o",
        s(&out),
    ]);
    assert!(said.contains("26 images, 39 labels"), "{said}");
    check_against_masks(&out, &root.join("annotations"), &|m, x, y| {
        Some(by_colour[&rgb_at(m, x, y)])
    });
    ok(&["validate", s(&out), "--images", s(&root.join("images"))]);
}

#[test]
#[ignore = "needs ../shared/data/ycor (cargo test --test cli_autolabel -- --ignored)"]
fn ycor_frames_autolabel_with_the_built_in_ranked_map() {
    let src = shared("ycor");
    // The first 30 frames, linked into a folder of their own.
    let t = tempfile::tempdir().unwrap();
    for sub in ["images", "masks"] {
        std::fs::create_dir(t.path().join(sub)).unwrap();
    }
    let mut frames: Vec<String> = std::fs::read_dir(src.join("images"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    frames.sort();
    for f in &frames[..30] {
        let stem = f.trim_end_matches(".jpg");
        std::os::unix::fs::symlink(src.join("images").join(f), t.path().join("images").join(f))
            .unwrap();
        let m = format!("{stem}.png");
        std::os::unix::fs::symlink(src.join("masks").join(&m), t.path().join("masks").join(&m))
            .unwrap();
    }
    let out = t.path().join("ycor.json");
    let said = ok(&[
        "autolabel",
        "--images",
        s(&t.path().join("images")),
        "--masks",
        s(&t.path().join("masks")),
        "--tiers",
        "ycor-ranked",
        "-o",
        s(&out),
    ]);
    assert!(said.contains("30 images, 45 labels"), "{said}");
    // The README's palette colours, through the expanded palette: colour -> (tier, rank).
    let by_colour: HashMap<[u8; 3], Option<(i8, i8)>> = [
        ([255, 255, 255], None),
        ([178, 176, 153], Some((2, 2))),
        ([128, 255, 0], Some((2, 0))),
        ([156, 76, 30], Some((2, 1))),
        ([255, 0, 128], Some((1, 0))),
        ([255, 0, 0], Some((0, 0))),
        ([0, 160, 0], Some((1, 0))),
        ([40, 80, 0], Some((0, 0))),
        ([1, 88, 255], Some((0, 0))),
    ]
    .into_iter()
    .collect();
    // Tier and rank folded into one order for the check.
    check_against_masks(&out, &t.path().join("masks"), &|m, x, y| {
        by_colour[&rgb_at(m, x, y)].map(|(tier, rank)| tier * 10 + rank)
    });
    ok(&["validate", s(&out), "--images", s(&t.path().join("images"))]);
}

/// A WayFAST-shaped dataset: colour frames beside depth, path, μ and ν images of the same names
/// and an index naming each sample's files, colour frame first. The path and traction images are
/// half the frames' size; the path is the bottom half, columns 2 to w/2 - 3 of the map; μ at map
/// column x is 10 x + 5 i (8-bit) in frame i. Returns the index.
fn wayfast(root: &Path, n: u32, w: u32, h: u32) -> std::path::PathBuf {
    use image::{GrayImage, Luma};
    for sub in ["rgb", "depth", "path", "mu", "nu"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    let (tw, th) = (w / 2, h / 2);
    let mut index = String::from("image,depth,path,mu,nu,v,w,x,y,z,t\n");
    for i in 0..n {
        let name = format!("{i:05}.png");
        RgbImage::from_fn(w, h, |x, y| Rgb([(i * 9) as u8, x as u8, y as u8]))
            .save(root.join("rgb").join(&name))
            .unwrap();
        for sub in ["depth", "nu"] {
            GrayImage::new(w, h)
                .save(root.join(sub).join(&name))
                .unwrap();
        }
        GrayImage::from_fn(tw, th, |x, y| {
            Luma([if y >= th / 2 && (2..tw - 2).contains(&x) {
                255
            } else {
                0
            }])
        })
        .save(root.join("path").join(&name))
        .unwrap();
        GrayImage::from_fn(tw, th, |x, _| Luma([(10 * x + 5 * i).min(255) as u8]))
            .save(root.join("mu").join(&name))
            .unwrap();
        index += &format!("rgb/{name},depth/{name},path/{name},mu/{name},nu/{name},0,0,0,0,0,0\n");
    }
    let csv = root.join("train.csv");
    std::fs::write(&csv, index).unwrap();
    csv
}

#[test]
fn wayfast_traction_labels_lie_on_the_path_and_follow_its_traction() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("wayfast");
    let index = wayfast(&root, 6, 48, 32);
    let out = t.path().join("traction.json");
    let args = [
        "autolabel",
        "--images",
        s(&root),
        "--traction",
        s(&index),
        "-o",
        s(&out),
        "--intra-per-image",
        "8",
        "--equal-band",
        "0.15",
    ];
    let said = ok(&args);
    assert!(
        said.contains("6 images, 51 labels from traction (equal within 0.15)"),
        "{said}"
    );
    let labels = labels(&out);
    assert_eq!(labels.len(), 6 * 8 + 3);
    let seen = check_against_traction(&labels, &root, "rgb/", 0.15);
    assert_eq!(seen, [true; 3]);
    // An ordinary labels file; the same inputs give the same bytes.
    ok(&["validate", s(&out), "--images", s(&root)]);
    let again = t.path().join("again.json");
    let mut args2 = args;
    args2[6] = s(&again);
    ok(&args2);
    assert_eq!(std::fs::read(&again).unwrap(), std::fs::read(&out).unwrap());

    // A frame without a path is named and gets no pairs; a missing traction image stops it,
    // named, unless skipped.
    image::GrayImage::new(24, 16)
        .save(root.join("path/00001.png"))
        .unwrap();
    std::fs::remove_file(root.join("mu/00002.png")).unwrap();
    let bad = t.path().join("bad.json");
    let run = |extra: &[&str]| {
        let mut args = vec!["autolabel", "--images", s(&root), "--traction", s(&index)];
        args.extend(["-o", s(&bad)]);
        args.extend(extra);
        wrizz(&args)
    };
    let o = run(&[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("1 of 6 frames (their path or traction image) could not be used")
            && e.contains("mu/00002.png"),
        "{e}"
    );
    assert!(!bad.exists());
    let o = run(&["--skip-unreadable"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("1 frame could not be used") && e.contains("mu/00002.png"),
        "{e}"
    );
    assert!(
        e.contains("rgb/00001.png: its path image marks no pixel; it gets no pairs"),
        "{e}"
    );
    assert!(stdout(&o).contains("4 images"), "{}", stdout(&o));
    let images: std::collections::HashSet<String> = labels_images(&bad);
    assert!(!images.contains("rgb/00001.png") && !images.contains("rgb/00002.png"));
}

/// Every label's points lie on the path and its t compares the traction under them (μ from the
/// files, at the map pixel under the frame pixel's centre; the maps are half the frames' size),
/// equal within `band`. Colour frames are under `frames` ("rgb/"), their maps under path/ and
/// mu/ with the same names. Returns which of t = -1, 0, 1 occurred.
fn check_against_traction(
    labels: &[serde_json::Value],
    root: &Path,
    frames: &str,
    band: f64,
) -> [bool; 3] {
    let mu = |e: &serde_json::Value| {
        let image = e["image"].as_str().unwrap();
        let name = image
            .strip_prefix(frames)
            .unwrap_or_else(|| panic!("{image}: only colour frames are labeled"));
        let (x, y) = (
            e["x"].as_u64().unwrap() as u32,
            e["y"].as_u64().unwrap() as u32,
        );
        let on_path = image::open(root.join("path").join(name))
            .unwrap()
            .to_luma8();
        assert_eq!(
            on_path.get_pixel(x / 2, y / 2)[0],
            255,
            "{e} is off the path"
        );
        let traction = image::open(root.join("mu").join(name)).unwrap().to_luma8();
        traction.get_pixel(x / 2, y / 2)[0] as f64 / 255.0
    };
    let mut seen = [false; 3];
    for l in labels {
        let d = mu(&l["b"]) - mu(&l["a"]);
        let want = if d.abs() <= band {
            0
        } else {
            d.signum() as i64
        };
        assert_eq!(l["answer"].as_i64().unwrap(), want, "{l}");
        assert_eq!(l["annotator"], "auto:traction");
        seen[(want + 1) as usize] = true;
    }
    seen
}

#[test]
fn synth_writes_a_wayfast_layout_that_autolabels_from_traction() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("scenes");
    let said = ok(&[
        "synth",
        "-o",
        s(&root),
        "--count",
        "4",
        "--size",
        "64x40",
        "--wayfast",
    ]);
    assert!(
        said.contains("WayFAST layout") && said.contains("index.csv"),
        "{said}"
    );
    let out = t.path().join("traction.json");
    let said = ok(&[
        "autolabel",
        "--images",
        s(&root),
        "--traction",
        s(&root.join("index.csv")),
        "-o",
        s(&out),
        "--intra-per-image",
        "10",
    ]);
    assert!(said.contains("4 images, 42 labels from traction"), "{said}");
    check_against_traction(&labels(&out), &root, "images/", 0.1);
    ok(&["validate", s(&out), "--images", s(&root)]);
}

fn labels_images(path: &Path) -> std::collections::HashSet<String> {
    labels(path)
        .iter()
        .flat_map(|l| [&l["a"]["image"], &l["b"]["image"]])
        .map(|v| v.as_str().unwrap().to_string())
        .collect()
}

#[test]
fn traction_and_masks_are_two_ways_and_a_wrong_mix_is_a_usage_error() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    let out = root.join("o.json");
    // `wrizz autolabel --images x -o OUT` and `rest`.
    let refused = |rest: &[&str]| {
        let mut args = vec!["autolabel", "--images", "x", "-o", s(&out)];
        args.extend(rest);
        common::usage_error(&args)
    };
    let e = refused(&["--masks", "m"]);
    assert!(e.contains("--tiers"), "{e}");
    let e = refused(&["--traction", "i.csv", "--masks", "m"]);
    assert!(e.contains("cannot be used with"), "{e}");
    let e = refused(&["--masks", "m", "--tiers", "rugd", "--equal-band", "0.2"]);
    assert!(e.contains("--equal-band"), "{e}");
    let e = refused(&["--traction", "i.csv", "--equal-band", "2"]);
    assert!(e.contains("between 0 and 1"), "{e}");
}
