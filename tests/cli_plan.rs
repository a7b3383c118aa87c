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
    // One image: one intra pair, said in the singular.
    let one = t.path().join("one");
    write_pngs(&one, 1, 40, 30);
    let out = ok(&["plan", s(&one), "-o", s(&t.path().join("one.json"))]);
    assert!(out.contains("1 image, 1 pair (1 intra, 0 cross)"), "{out}");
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
    // A plan that is not OLD's bytes is not replaced by OLD's extension.
    let held = std::fs::read(&other).unwrap();
    let first = t.path().join("first.json");
    std::fs::copy(t.path().join("plan.json"), &first).unwrap();
    ok(&[
        "plan",
        s(&images),
        "-o",
        s(&first),
        "--overwrite",
        "--seed",
        "9",
    ]);
    let err = fails(&["plan", s(&images), "-o", s(&other), "--extend", s(&first)]);
    assert!(
        err.contains("already exists and is not") && err.contains("leave out --extend"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&other).unwrap(),
        held,
        "the other plan was replaced"
    );
    // Extending a plan into a copy of itself is fine.
    let copy = t.path().join("copy.json");
    std::fs::copy(&first, &copy).unwrap();
    ok(&["plan", s(&images), "-o", s(&copy), "--extend", s(&first)]);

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

/// `wrizz plan ROOT/images -o plan.json` after `wrizz plan ROOT -o plan.json` once extended the
/// plan with the same frames under other relative paths, each old image "missing".
#[test]
fn extending_from_another_folder_is_refused_and_the_same_folder_spelt_otherwise_is_not() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("root");
    write_pngs(&root.join("images"), 4, 32, 32);
    let plan_path = t.path().join("plan.json");
    ok(&["plan", s(&root), "-o", s(&plan_path)]);
    let held = std::fs::read(&plan_path).unwrap();
    let err = fails(&["plan", s(&root.join("images")), "-o", s(&plan_path)]);
    assert!(
        err.contains("was planned on the images in")
            && err.contains("root/images")
            && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(std::fs::read(&plan_path).unwrap(), held);
    // The same folder by another path extends it (no new images: nothing added).
    let out = ok_in(t.path(), &["plan", "./root/", "-o", "plan.json"]);
    assert!(out.contains("kept 6 pairs, 0 new images"), "{out}");
}

#[test]
fn bad_input_is_one_clear_error() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("plan.json");
    // A missing folder is said to be missing (a typo), a file to be a file.
    let err = fails(&["plan", s(&t.path().join("nope")), "-o", s(&out)]);
    assert!(
        err.contains("nope does not exist") && !err.contains("not a directory"),
        "{err}"
    );
    let file = t.path().join("notes.txt");
    std::fs::write(&file, "x").unwrap();
    let err = fails(&["plan", s(&file), "-o", s(&out)]);
    assert!(
        err.contains("notes.txt is a file, not a folder of images"),
        "{err}"
    );
    let empty = t.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    assert!(err.contains("no images found"), "{err}");
    write_pngs(&empty, 2, 8, 8);
    let err = usage_error(&["plan", s(&empty), "-o", s(&out), "--bottom-bias", "2"]);
    assert!(err.contains("--bottom-bias"), "{err}");
    // Settings that sample no pair would write an empty plan: a wrong command line, too.
    let err = usage_error(&[
        "plan",
        s(&empty),
        "-o",
        s(&out),
        "--intra-per-image",
        "0",
        "--cross-per-image-pair",
        "0",
    ]);
    assert!(err.contains("plans no pairs"), "{err}");
    assert!(!out.exists(), "an empty plan was written");
    // One of them is enough.
    ok(&["plan", s(&empty), "-o", s(&out), "--intra-per-image", "0"]);
    std::fs::remove_file(&out).unwrap();
    std::fs::write(empty.join("broken.png"), b"not a png").unwrap();
    std::fs::write(empty.join("cut.png"), b"\x89PNG\r\n").unwrap();
    // One pixel holds no two points: named like an unreadable file, and skipped the same way.
    write_png(&empty.join("tiny.png"), 1, 1, 5);
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    // Every unreadable image is named in the one error, with the way on, each by its path
    // as given (the folder joined) and why: the image too small as the unreadable ones.
    let line = |name: &str| format!("\n  {}: ", empty.join(name).display());
    assert!(
        err.contains("3 of 5 images could not be read")
            && err.contains(&line("broken.png"))
            && err.contains(&line("cut.png"))
            && err.contains(&format!("{}1x1: too small", line("tiny.png")))
            && err.contains("--skip-unreadable"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written on error");
    // Labeling the folder directly plans it on the fly, and stops the same way, before any
    // terminal is touched.
    let err = fails(&["label", s(&empty), "-n", "ann"]);
    assert!(
        err.contains("3 of 5 images")
            && err.contains("cut.png")
            && err.contains("--skip-unreadable"),
        "{err}"
    );
    // A blank annotator name is a wrong command line, refused before the images are read.
    let err = usage_error(&["label", s(&empty), "-n", " "]);
    assert!(err.contains("--annotator is empty"), "{err}");
    // Skipping them plans the others, and naming them again; once fixed, planning again adds
    // their pairs.
    let o = wrizz(&["plan", s(&empty), "-o", s(&out), "--skip-unreadable"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("cut.png"), "{}", stderr(&o));
    let names = |p: &Plan| p.images.iter().map(|i| i.path.clone()).collect::<Vec<_>>();
    assert_eq!(
        names(&Plan::load(&out).unwrap()),
        ["img00.png", "img01.png"]
    );
    write_png(&empty.join("broken.png"), 8, 8, 9);
    write_png(&empty.join("cut.png"), 8, 8, 3);
    write_png(&empty.join("tiny.png"), 8, 8, 4);
    ok(&["plan", s(&empty), "-o", s(&out)]);
    let plan = Plan::load(&out).unwrap();
    assert_eq!(plan.images.len(), 5);
    assert!(plan.pairs.iter().any(|p| p.a.image == "cut.png"));
    std::fs::remove_file(&out).unwrap();
    std::fs::remove_file(empty.join("cut.png")).unwrap();
    std::fs::write(empty.join("broken.png"), b"not a png").unwrap();
    // A corrupt plan given to --extend names the file.
    std::fs::write(&out, b"{\"schema\":1,").unwrap();
    std::fs::remove_file(empty.join("broken.png")).unwrap();
    let err = fails(&["plan", s(&empty), "-o", s(&out)]);
    assert!(err.contains("plan.json"), "{err}");
}

/// A dataset laid out as WayFAST's: colour frames beside depth, path and traction images of the
/// same names, and an index CSV naming each sample's files with the colour frame first.
#[test]
fn an_image_list_plans_only_the_frames_it_names() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path().join("wayfast");
    for sub in ["rgb", "depth", "path", "mu"] {
        write_pngs(&root.join(sub), 4, 24, 16);
    }
    let mut index = String::from("color,depth,path,mu,nu,a,b,c,d,e,f\n");
    for i in 0..4 {
        index += &format!(
            "rgb/img{i:02}.png,depth/img{i:02}.png,path/img{i:02}.png,mu/img{i:02}.png,nu/img{i:02}.png,0,0,0,0,0,0\n"
        );
    }
    let csv = t.path().join("train.csv");
    std::fs::write(&csv, &index).unwrap();
    let out = t.path().join("plan.json");
    let said = ok(&["plan", s(&root), "-o", s(&out), "--image-list", s(&csv)]);
    assert!(said.starts_with("4 images, 6 pairs"), "{said}");
    let plan = Plan::load(&out).unwrap();
    let planned: Vec<&str> = plan.images.iter().map(|i| i.path.as_str()).collect();
    assert_eq!(
        planned,
        [
            "rgb/img00.png",
            "rgb/img01.png",
            "rgb/img02.png",
            "rgb/img03.png"
        ]
    );
    // `wrizz label` takes the list with a folder; a plan holds only its images already.
    let e = usage_error(&["label", s(&out), "-n", "ann", "--image-list", s(&csv)]);
    assert!(e.contains("--image-list picks images of a folder"), "{e}");
    // Without the list, the depth and traction images would be planned too.
    let all = t.path().join("all.json");
    let said = ok(&["plan", s(&root), "-o", s(&all)]);
    assert!(said.starts_with("16 images"), "{said}");

    // A plain list; a frame it names that is not there is named, as an unreadable image is.
    let txt = t.path().join("frames.txt");
    std::fs::write(&txt, "# two frames\nrgb/img01.png\nrgb/gone.png\n").unwrap();
    let two = t.path().join("two.json");
    let e = fails(&["plan", s(&root), "-o", s(&two), "--image-list", s(&txt)]);
    assert!(
        e.contains("1 of 2 images could not be read") && e.contains("gone.png"),
        "{e}"
    );
    assert!(!two.exists());
    std::fs::write(&txt, "rgb/img01.png\n../elsewhere.png\n").unwrap();
    let e = fails(&["plan", s(&root), "-o", s(&two), "--image-list", s(&txt)]);
    assert!(
        e.contains("frames.txt line 2") && e.contains("inside it"),
        "{e}"
    );
    assert!(!two.exists());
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
        err.contains("img01.png is 21x20 now, and plan.json records 20x20"),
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

/// Per-round rules of `plan --select`: returns (intra, cross) of the round.
fn check_round(old: &Plan, new: &Plan) -> (usize, usize) {
    // The old pairs, byte for byte, then the round.
    let bytes = |p: &[wrizz::labels::format::PlannedPair]| serde_json::to_string(p).unwrap();
    assert_eq!(bytes(&new.pairs[..old.pairs.len()]), bytes(&old.pairs));
    let round = &new.pairs[old.pairs.len()..];
    let mut per_image = std::collections::HashMap::new();
    let mut couples = std::collections::HashSet::new();
    for p in round {
        assert!(!old.pairs.iter().any(|o| o.id == p.id), "{} repeats", p.id);
        match p.kind {
            PairKind::Intra => {
                let n = per_image.entry(p.a.image.clone()).or_insert(0);
                *n += 1;
                assert!(*n <= 2, "{} has {n} intra pairs in one round", p.a.image);
            }
            PairKind::Cross => {
                let mut c = [p.a.image.clone(), p.b.image.clone()];
                c.sort();
                assert!(couples.insert(c.clone()), "couple {c:?} twice in one round");
            }
        }
    }
    let intra = round.iter().filter(|p| p.kind == PairKind::Intra).count();
    (intra, round.len() - intra)
}

#[test]
fn select_random_adds_a_round_within_the_limits() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 12, 40, 30);
    let plan_path = t.path().join("plan.json");
    // A new plan: its first round is random.
    let out = ok(&[
        "plan",
        s(&images),
        "-o",
        s(&plan_path),
        "--select",
        "random",
        "--budget",
        "12",
        "--bottom-bias",
        "1",
    ]);
    assert!(
        out.contains("round of 12 pairs (8 intra, 4 cross)"),
        "{out}"
    );
    let first = Plan::load(&plan_path).unwrap();
    assert_eq!(first.images.len(), 12);
    let empty = Plan {
        pairs: vec![],
        ..first.clone()
    };
    assert_eq!(check_round(&empty, &first), (8, 4));
    assert!(first.pairs.iter().all(|p| p.a.y >= 15 && p.b.y >= 15));
    ok(&["validate", s(&plan_path), "--images", s(&images)]);

    // A second round keeps the first byte for byte, another seed gives another round.
    let copy = t.path().join("copy.json");
    std::fs::copy(&plan_path, &copy).unwrap();
    let round = ["--select", "random", "--budget", "30"];
    let mut args = vec!["plan", s(&images), "-o", s(&plan_path)];
    args.extend(round);
    let out = ok(&args);
    assert!(out.contains("kept 12 pairs"), "{out}");
    let second = Plan::load(&plan_path).unwrap();
    assert_eq!(check_round(&first, &second), (20, 10));
    let mut other = vec!["plan", s(&images), "-o", s(&copy), "--seed", "9"];
    other.extend(round);
    ok(&other);
    assert_ne!(Plan::load(&copy).unwrap().pairs, second.pairs);

    // Mistakes are named before anything is written.
    let before = std::fs::read(&plan_path).unwrap();
    let plan_flag = ["plan", s(&images), "-o", s(&plan_path)];
    let with = |extra: &[&str]| -> Vec<String> {
        plan_flag
            .iter()
            .chain(extra)
            .map(|a| a.to_string())
            .collect()
    };
    // A wrong command line is status 2, as clap's own errors; a missing run or too few images
    // is a failed run, status 1.
    let usage =
        |extra: &[&str]| usage_error(&with(extra).iter().map(String::as_str).collect::<Vec<_>>());
    let e = usage(&["--select", "random", "--budget", "0"]);
    assert!(e.contains("--budget") && e.contains("at least 1"), "{e}");
    let e = fails_owned(&with(&["--select", "random", "--budget", "1000"]));
    assert!(
        e.contains("1000 pairs on 12 images") && e.contains("lower --budget"),
        "{e}"
    );
    let e = usage(&["--select", "active", "--budget", "5"]);
    assert!(
        e.contains("--select active needs --model RUN") && e.contains("--select random"),
        "{e}"
    );
    let missing = t.path().join("no-such-run");
    let o = wrizz(
        &with(&[
            "--select",
            "active",
            "--budget",
            "5",
            "--model",
            s(&missing),
        ])
        .iter()
        .map(String::as_str)
        .collect::<Vec<_>>(),
    );
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("no-such-run") && e.contains("no such run directory"),
        "{e}"
    );
    let e = usage(&["--select", "active", "--budget", "5", "--random-mix", "2"]);
    assert!(
        e.contains("--random-mix") && e.contains("between 0 and 1"),
        "{e}"
    );
    for flag in ["--overlap", "--repeat", "--bottom-bias", "--min-separation"] {
        let e = usage(&[flag, "1.5"]);
        assert!(e.contains(flag) && e.contains("between 0 and 1"), "{e}");
    }
    // A share of random pairs means nothing in a random round, or in a plain plan.
    let e = usage(&["--select", "random", "--budget", "5", "--random-mix", "0.5"]);
    assert!(e.contains("draws every pair at random already"), "{e}");
    let e = usage(&["--random-mix", "0.5"]);
    assert!(e.contains("--select"), "{e}");
    let e = usage(&["--budget", "5"]);
    assert!(e.contains("--select"), "{e}");
    // Without a round, --model would be ignored.
    let e = usage(&["--model", s(&missing)]);
    assert!(e.contains("--select"), "{e}");
    let e = usage(&[
        "--select",
        "random",
        "--budget",
        "5",
        "--model",
        s(&missing),
    ]);
    assert!(e.contains("only used by --select active"), "{e}");
    assert_eq!(std::fs::read(&plan_path).unwrap(), before);
}

#[cfg(feature = "train")]
#[test]
fn select_active_scores_with_a_trained_run_and_differs_from_random() {
    let t = tempfile::tempdir().unwrap();
    let labels = t.path().join("labels.json");
    let settings = wrizz::labels::plan::PlanSettings {
        seed: 3,
        intra_per_image: 6,
        cross_per_image_pair: 3,
        ..Default::default()
    };
    let (images, _) = wrizz::train::demo::make_labeled_set(
        &t.path().join("set"),
        &labels,
        10,
        (48, 32),
        3,
        settings,
    )
    .unwrap();
    let run = t.path().join("run");
    ok(&[
        "train",
        "--images",
        s(&images),
        "--labels",
        s(&labels),
        "--out",
        s(&run),
        "--epochs",
        "1",
        "--size",
        "32x48",
        "--batch",
        "2",
    ]);
    let base = t.path().join("base.json");
    ok(&["plan", s(&images), "-o", s(&base), "--seed", "4"]);
    let old = Plan::load(&base).unwrap();
    let (active, random) = (t.path().join("active.json"), t.path().join("random.json"));
    for p in [&active, &random] {
        std::fs::copy(&base, p).unwrap();
    }
    let out = ok(&[
        "plan",
        s(&images),
        "-o",
        s(&active),
        "--select",
        "active",
        "--budget",
        "20",
        "--model",
        s(&run),
        "--labels",
        s(&labels),
    ]);
    assert!(out.contains("active round of 20 pairs"), "{out}");
    ok(&[
        "plan",
        s(&images),
        "-o",
        s(&random),
        "--select",
        "random",
        "--budget",
        "20",
    ]);
    let (a, r) = (Plan::load(&active).unwrap(), Plan::load(&random).unwrap());
    // 10 images: 2:1 is 14 intra and 6 cross.
    assert_eq!(check_round(&old, &a), (14, 6));
    assert_eq!(check_round(&old, &r), (14, 6));
    assert_ne!(a.pairs[old.pairs.len()..], r.pairs[old.pairs.len()..]);
    ok(&["validate", s(&active), "--images", s(&images)]);
    // The same request gives the same round; without --labels the run's own labels are used.
    let again = t.path().join("again.json");
    std::fs::copy(&base, &again).unwrap();
    ok(&[
        "plan",
        s(&images),
        "-o",
        s(&again),
        "--select",
        "active",
        "--budget",
        "20",
        "--model",
        s(&run),
    ]);
    assert_eq!(Plan::load(&again).unwrap(), a);
    // A file that is not a checkpoint is named.
    let bogus = t.path().join("bogus.safetensors");
    std::fs::write(&bogus, b"not a model").unwrap();
    let e = fails(&[
        "plan",
        s(&images),
        "-o",
        s(&again),
        "--select",
        "active",
        "--budget",
        "20",
        "--model",
        s(&bogus),
    ]);
    assert!(e.contains("bogus.safetensors"), "{e}");
}

fn fails_owned(args: &[String]) -> String {
    fails(&args.iter().map(String::as_str).collect::<Vec<_>>())
}
