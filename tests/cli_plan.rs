//! `wrizz plan` (and `wrizz validate` on plans) on generated PNGs and the real RUGD sample.

mod common;
use common::*;
use std::path::Path;
use wrizz::labels::format::PairKind;
use wrizz::labels::plan::Plan;

#[test]
fn plans_three_pairs_per_two_images_and_prints_a_summary() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 6, 40, 30);
    let plan_path = t.path().join("plan.json");
    let out = ok(&["plan", s(&images), "-o", s(&plan_path), "--seed", "3"]);
    assert!(
        out.contains("6 images, 9 pairs (6 intra, 3 cross), 0 marked overlap"),
        "{out}"
    );
    let plan = Plan::load(&plan_path).unwrap();
    assert_eq!(plan.counts(), (6, 3));
    assert_eq!(plan.settings.seed, 3);
    assert_eq!(plan.images.len(), 6);
    assert!(plan
        .images
        .iter()
        .all(|i| (i.w, i.h) == (40, 30) && i.fp.starts_with("sha256:")));
    ok(&["validate", s(&plan_path), "--images", s(&images)]);
}

#[test]
fn same_seed_is_byte_identical_and_flags_take_effect() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 8, 64, 48);
    let p = |name: &str| t.path().join(name);
    let flags = [
        "--bottom-bias",
        "1",
        "--overlap",
        "0.5",
        "--intra-per-image",
        "3",
    ];
    for name in ["a.json", "b.json"] {
        let out = p(name);
        let mut args = vec!["plan", s(&images), "-o", s(&out)];
        args.extend(flags);
        ok(&args);
    }
    ok(&["plan", s(&images), "-o", s(&p("c.json")), "--seed", "9"]);
    let a = std::fs::read(p("a.json")).unwrap();
    assert_eq!(a, std::fs::read(p("b.json")).unwrap());
    assert_ne!(a, std::fs::read(p("c.json")).unwrap());
    let plan = Plan::load(&p("a.json")).unwrap();
    assert_eq!(plan.counts(), (24, 4));
    assert!(
        plan.pairs.iter().all(|q| q.a.y >= 24 && q.b.y >= 24),
        "bottom bias 1"
    );
    assert!(plan.overlap_count() > 0 && plan.overlap_count() < plan.pairs.len());
}

#[test]
fn replanning_after_adding_images_keeps_existing_pairs() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 4, 32, 32);
    let plan_path = t.path().join("plan.json");
    ok(&["plan", s(&images), "-o", s(&plan_path), "--seed", "5"]);
    let old = Plan::load(&plan_path).unwrap();

    for i in 10..13 {
        write_png(&images.join(format!("new{i}.png")), 32, 32, i);
    }
    // Planning to the existing file extends it, with its settings.
    let out = ok(&["plan", s(&images), "-o", s(&plan_path)]);
    assert!(out.contains("kept 6 pairs, 3 new images"), "{out}");
    let new = Plan::load(&plan_path).unwrap();
    assert_eq!(&new.pairs[..old.pairs.len()], &old.pairs[..]);
    let added = &new.pairs[old.pairs.len()..];
    assert_eq!(
        added.iter().filter(|p| p.kind == PairKind::Intra).count(),
        3
    );
    assert!(added
        .iter()
        .filter(|p| p.kind == PairKind::Intra)
        .all(|p| p.a.image.starts_with("new")));
    assert_eq!(new.settings.seed, 5);

    // --extend into a new file gives the same plan.
    let other = t.path().join("other.json");
    ok(&[
        "plan",
        s(&images),
        "-o",
        s(&other),
        "--extend",
        s(&t.path().join("plan.json")),
    ]);
    assert_eq!(Plan::load(&other).unwrap().pairs.len(), new.pairs.len());

    // Conflicting settings are refused, not silently ignored.
    let err = fails(&["plan", s(&images), "-o", s(&plan_path), "--seed", "6"]);
    assert!(
        err.contains("--seed 6") && err.contains("--overwrite"),
        "{err}"
    );
    ok(&[
        "plan",
        s(&images),
        "-o",
        s(&plan_path),
        "--seed",
        "6",
        "--overwrite",
    ]);
    assert_eq!(Plan::load(&plan_path).unwrap().settings.seed, 6);
}

#[test]
fn bad_input_is_one_clear_error() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("plan.json");
    let err = fails(&["plan", s(&t.path().join("nope")), "-o", s(&out)]);
    assert!(
        err.contains("nope") && err.contains("not a directory"),
        "{err}"
    );
    let empty = t.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    assert!(err.contains("no images found"), "{err}");
    write_pngs(&empty, 2, 8, 8);
    let err = fails(&["plan", s(&empty), "-o", s(&out), "--bottom-bias", "2"]);
    assert!(err.contains("--bottom-bias"), "{err}");
    std::fs::write(empty.join("broken.png"), b"not a png").unwrap();
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    assert!(err.contains("broken.png"), "{err}");
    assert!(!out.exists(), "nothing written on error");
    // A corrupt plan given to --extend names the file.
    std::fs::write(&out, b"{\"schema\":1,").unwrap();
    std::fs::remove_file(empty.join("broken.png")).unwrap();
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    assert!(err.contains("plan.json"), "{err}");
}

#[test]
fn validate_catches_changed_resized_and_missing_images() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 4, 20, 20);
    let plan_path = t.path().join("plan.json");
    ok(&["plan", s(&images), "-o", s(&plan_path)]);
    write_png(&images.join("img00.png"), 20, 20, 200); // same size, new content
    write_png(&images.join("img01.png"), 21, 20, 1); // new size
    std::fs::remove_file(images.join("img02.png")).unwrap();
    let err = fails(&["validate", s(&plan_path), "--images", s(&images)]);
    assert!(err.contains("img00.png changed"), "{err}");
    assert!(
        err.contains("img01.png is 21x20 but the file says 20x20"),
        "{err}"
    );
    assert!(err.contains("img02.png missing"), "{err}");
    assert!(err.contains("3 problems"), "{err}");
}

#[test]
fn rugd_sample_plans_to_26_intra_and_13_cross_and_validates() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/rugd-sample/images");
    if !root.is_dir() {
        eprintln!("skipping: RUGD sample not found at {}", root.display());
        return;
    }
    let t = tempfile::tempdir().unwrap();
    let plan_path = t.path().join("rugd.json");
    let out = ok(&[
        "plan",
        s(&root),
        "-o",
        s(&plan_path),
        "--bottom-bias",
        "0.9",
    ]);
    assert!(
        out.contains("26 images, 39 pairs (26 intra, 13 cross)"),
        "{out}"
    );
    let plan = Plan::load(&plan_path).unwrap();
    assert!(plan.images.iter().all(|i| (i.w, i.h) == (688, 550)));
    for p in plan.pairs.iter().filter(|p| p.kind == PairKind::Intra) {
        let d =
            ((p.a.x as f64 - p.b.x as f64).powi(2) + (p.a.y as f64 - p.b.y as f64).powi(2)).sqrt();
        assert!(d >= 0.05 * 550.0, "pair {} too close: {d}", p.id);
    }
    let out = ok(&["validate", s(&plan_path), "--images", s(&root)]);
    assert!(out.contains("agree with 26 images"), "{out}");
}
