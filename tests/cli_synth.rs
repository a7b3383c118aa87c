//! `wrizz synth` through the real binary: layout, sizes, determinism.

use std::process::Command;

fn synth(dir: &std::path::Path, seed: &str) {
    let out = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args([
            "synth",
            "-o",
            dir.to_str().unwrap(),
            "--count",
            "3",
            "--size",
            "40x24",
            "--seed",
            seed,
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn synth_writes_images_and_ground_truth_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    synth(&a, "4");
    synth(&b, "4");
    synth(&c, "5");
    for name in ["scene_0000.png", "scene_0002.png"] {
        for sub in ["images", "traversability"] {
            let pa = a.join(sub).join(name);
            assert_eq!(
                image::image_dimensions(&pa).unwrap(),
                (40, 24),
                "{}",
                pa.display()
            );
            assert_eq!(
                std::fs::read(&pa).unwrap(),
                std::fs::read(b.join(sub).join(name)).unwrap()
            );
        }
        assert_ne!(
            std::fs::read(a.join("images").join(name)).unwrap(),
            std::fs::read(c.join("images").join(name)).unwrap()
        );
    }
    let gt = image::open(a.join("traversability/scene_0000.png")).unwrap();
    assert_eq!(gt.color(), image::ColorType::L8);
}

#[test]
fn synth_rejects_a_bad_size() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["synth", "-o", dir.path().to_str().unwrap(), "--size", "big"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("WxH"));
    // A bad size is a usage error (exit 2), as for `train --size`, naming the format.
    for bad in ["96", "4x4", "96x64x3"] {
        let out = Command::new(env!("CARGO_BIN_EXE_wrizz"))
            .args(["synth", "-o", dir.path().to_str().unwrap(), "--size", bad])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{bad}: {err}");
        assert!(
            err.contains("--size") && err.contains("size must be WxH") && err.contains("424x240"),
            "{err}"
        );
    }
    // No scenes is a usage error, not "wrote 0 scenes", saying the minimum in words.
    let out = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["synth", "-o", dir.path().to_str().unwrap(), "--count", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--count")
            && err.contains("at least 1")
            && !err.contains("18446744073709551615"),
        "{err}"
    );
}

#[test]
fn synth_refuses_a_folder_that_already_holds_files() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    synth(&scenes, "4");
    let listing = |sub: &str| {
        let mut names: Vec<_> = std::fs::read_dir(scenes.join(sub))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        names.sort();
        names
    };
    let images = listing("images");
    let tiers = std::fs::read(scenes.join("tiers.json")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args(["synth", "-o", scenes.to_str().unwrap(), "--count", "2"])
        .args(["--size", "16x8", "--seed", "9"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("scenes already holds files (images/, masks/")
            && e.contains("new or empty folder"),
        "{e}"
    );
    assert_eq!(listing("images"), images);
    assert_eq!(
        image::image_dimensions(scenes.join("images/scene_0000.png")).unwrap(),
        (40, 24)
    );
    assert_eq!(std::fs::read(scenes.join("tiers.json")).unwrap(), tiers);
}
