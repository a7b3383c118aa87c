//! `wrizz plan` (and `wrizz validate` on plans) on generated PNGs and the real RUGD sample.

mod common;
use common::*;
use std::path::Path;
use std::process::{Command, Output, Stdio};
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

// Ignored (so counted as skipped, never passed silently) because the sample is not in the
// repository: run it with `cargo test --test cli_plan -- --ignored` where ../shared/data exists.
#[test]
#[ignore = "needs the RUGD sample at ../shared/data/rugd-sample beside the checkout"]
fn rugd_sample_plans_to_26_intra_and_13_cross_and_validates() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/rugd-sample/images");
    assert!(
        root.is_dir(),
        "the RUGD sample is not at {} (this test needs it)",
        root.display()
    );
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

/// `wrizz ARGS` in `dir`, in a session of its own (no controlling terminal), so that `label`
/// gets as far as opening the terminal and stops there instead of taking over the test's.
fn detached_in(dir: &Path, args: &[&str]) -> Output {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_wrizz"));
    cmd.args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    // SAFETY: setsid is async-signal-safe and touches no memory of this process.
    unsafe {
        cmd.pre_exec(|| {
            libc::setsid();
            Ok(())
        });
    }
    cmd.output().expect("the wrizz binary runs")
}

#[test]
fn a_plan_made_in_one_folder_is_used_from_another_without_images() {
    let t = tempfile::tempdir().unwrap();
    let project = t.path().join("project");
    let elsewhere = t.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    write_pngs(&project.join("data/images"), 4, 24, 16);
    // Relative paths, from the project folder: the plan goes into a subfolder.
    ok_in(&project, &["plan", "data/images", "-o", "plans/plan.json"]);
    let plan = Plan::load(&project.join("plans/plan.json")).unwrap();
    assert_eq!(plan.images_dir.as_deref(), Some("../data/images"));

    // validate from elsewhere, no --images: the images are checked, and found.
    let out = ok_in(&elsewhere, &["validate", "../project/plans/plan.json"]);
    assert!(out.contains("agree with 4 images"), "{out}");
    assert!(
        out.contains("remembered by ../project/plans/plan.json"),
        "{out}"
    );
    // ... and a changed image is caught that way too.
    write_png(&project.join("data/images/img02.png"), 24, 16, 99);
    let o = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["validate", "../project/plans/plan.json"])
        .current_dir(&elsewhere)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stdout(&o).contains("img02.png changed"), "{}", stdout(&o));
    write_png(&project.join("data/images/img02.png"), 24, 16, 2);

    // label from elsewhere, no --images: it finds the images and goes on to open the terminal
    // (which a detached test process has not got).
    let o = detached_in(
        &elsewhere,
        &["label", "../project/plans/plan.json", "-n", "alice"],
    );
    let err = stderr(&o);
    assert!(!o.status.success());
    assert!(err.contains("terminal"), "{err}");
    assert!(!err.contains("images"), "{err}");

    // A plan from before images_dir: label looks beside the plan, finds nothing and says so;
    // --images still works, and overrides a remembered folder too.
    let text = std::fs::read_to_string(project.join("plans/plan.json")).unwrap();
    let old: String = text
        .lines()
        .filter(|l| !l.contains("\"images_dir\""))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(project.join("plans/old.json"), old).unwrap();
    let o = detached_in(
        &elsewhere,
        &["label", "../project/plans/old.json", "-n", "alice"],
    );
    let err = stderr(&o);
    assert!(
        err.contains("none of the plan's images") && err.contains("--images"),
        "{err}"
    );
    for plan in ["old.json", "plan.json"] {
        let plan = format!("../project/plans/{plan}");
        let args = [
            "label",
            &plan,
            "-n",
            "alice",
            "--images",
            "../project/data/images",
        ];
        let err = stderr(&detached_in(&elsewhere, &args));
        assert!(err.contains("terminal") && !err.contains("images"), "{err}");
        let o = detached_in(
            &elsewhere,
            &["label", &plan, "-n", "alice", "--images", "."],
        );
        assert!(
            stderr(&o).contains("none of the plan's images"),
            "{}",
            stderr(&o)
        );
    }
}

#[test]
fn repeat_marks_a_seeded_fraction_and_extension_keeps_it() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 8, 40, 30);
    let plan_path = t.path().join("plan.json");
    let err = fails(&["plan", s(&images), "-o", s(&plan_path), "--repeat", "1.5"]);
    assert!(err.contains("--repeat") && err.contains("1.5"), "{err}");
    assert!(!plan_path.exists());

    let args = [
        "plan",
        s(&images),
        "-o",
        s(&plan_path),
        "--intra-per-image",
        "4",
        "--repeat",
        "0.5",
    ];
    let out = ok(&args);
    let plan = Plan::load(&plan_path).unwrap();
    let n = plan.repeat_count();
    assert!(n > 0 && n < plan.pairs.len(), "{n} of {}", plan.pairs.len());
    assert!(out.contains(&format!("{n} pairs marked repeat")), "{out}");
    assert_eq!(plan.settings.repeat, 0.5);
    let text = std::fs::read_to_string(&plan_path).unwrap();
    assert!(text.contains("\"repeat\": 0.5") && text.contains("\"repeat\": true"));
    // The same flags again: the same bytes (the file is extended with nothing new).
    let again = t.path().join("again.json");
    let mut args2 = args.to_vec();
    args2[3] = s(&again);
    ok(&args2);
    assert_eq!(std::fs::read(&again).unwrap(), text.as_bytes());

    // Extending keeps the setting, marks new pairs, and refuses another fraction.
    write_png(&images.join("new.png"), 40, 30, 77);
    write_png(&images.join("new2.png"), 40, 30, 78);
    ok(&["plan", s(&images), "-o", s(&plan_path)]);
    let extended = Plan::load(&plan_path).unwrap();
    assert_eq!(extended.settings.repeat, 0.5);
    assert_eq!(&extended.pairs[..plan.pairs.len()], &plan.pairs[..]);
    let err = fails(&["plan", s(&images), "-o", s(&plan_path), "--repeat", "0.1"]);
    assert!(
        err.contains("--repeat 0.1 (the plan has 0.5)") && err.contains("--overwrite"),
        "{err}"
    );
    // Without --repeat no pair is marked and the setting is not written.
    let plain = t.path().join("plain.json");
    ok(&["plan", s(&images), "-o", s(&plain)]);
    assert!(!std::fs::read_to_string(&plain).unwrap().contains("repeat"));
}
