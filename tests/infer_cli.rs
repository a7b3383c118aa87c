//! `wrizz eval` and `wrizz predict` with `--precision`: the BatchNorm-folded network in fp32 and
//! in bf16 give the same scores and maps, up to bf16 rounding.
#![cfg(feature = "train")]

mod common;

use common::{ok, s, stderr, wrizz};
use std::path::Path;
use wrizz::labels::plan::PlanSettings;
use wrizz::train::config::Precision;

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
    reference_keys_match_ours(&run, &images, &labels);
    for (f, h) in full.iter().zip(&half) {
        // A few pairs near a threshold may flip under bf16 rounding, not more.
        assert!((f - h).abs() <= 0.1, "fp32 HDR {full:?} vs bf16 {half:?}");
    }

    let img = images.join("scene_0001.png");
    let map = |precision: &str| -> image::GrayImage {
        let out = dir.path().join(format!("pred-{precision}"));
        let args = [
            "predict",
            "--model",
            s(&run),
            s(&img),
            "-o",
            s(&out),
            "--precision",
            precision,
        ];
        let o = wrizz(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        // bf16 is warned of exactly where this CPU multiplies it on the slow fallback.
        let slow = precision == "bf16" && !Precision::cpu_multiplies_bf16();
        let warned = stderr(&o).contains("Drop --precision bf16");
        assert_eq!(warned, slow, "{precision}: {}", stderr(&o));
        image::open(out.join("scene_0001.trav.png"))
            .unwrap()
            .to_luma8()
    };
    let (full, half) = (map("fp32"), map("bf16"));
    npy_is_the_float_map(&run, &img, &full, &dir.path().join("pred-npy"));
    an_unreadable_image_costs_only_its_own_map(&run, &images, &dir.path().join("mixed"));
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

/// A folder with one corrupt image among good ones: every good image gets its maps, then the run
/// fails naming the bad one.
fn an_unreadable_image_costs_only_its_own_map(run: &Path, images: &Path, dir: &Path) {
    let folder = dir.join("frames");
    std::fs::create_dir_all(&folder).unwrap();
    for name in ["scene_0001.png", "scene_0002.png"] {
        std::fs::copy(images.join(name), folder.join(name)).unwrap();
    }
    std::fs::write(folder.join("scene_0000.png"), b"not a png").unwrap();
    let out = dir.join("out");
    let o = wrizz(&["predict", "--model", s(run), s(&folder), "-o", s(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("1 of 3 images could not be read") && err.contains("scene_0000.png"),
        "{err}"
    );
    for stem in ["scene_0001", "scene_0002"] {
        assert!(
            out.join(format!("{stem}.trav.png")).exists(),
            "{stem}: {err}"
        );
    }
    assert!(!out.join("scene_0000.trav.png").exists());
    assert!(err.contains("the other 2 images do"), "{err}");
    // One other image: the singular.
    std::fs::remove_file(folder.join("scene_0002.png")).unwrap();
    let o = wrizz(&["predict", "--model", s(run), s(&folder), "-o", s(&out)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("they have no maps; the other image does"),
        "{err}"
    );
    // A missing image among the paths given is skipped the same way; the others get maps.
    let out = dir.join("out-missing");
    let gone = folder.join("gone.png");
    let o = wrizz(&[
        "predict",
        "--model",
        s(run),
        s(&folder.join("scene_0001.png")),
        s(&gone),
        "-o",
        s(&out),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("gone.png"), "{err}");
    assert!(out.join("scene_0001.trav.png").exists(), "{err}");
}

/// `eval --json` carries the reference test.py's keys, equal to our HDR, HDR= and HDR≠ at each
/// tau; the text tables show HDR= and HDR≠ at every tau.
fn reference_keys_match_ours(run: &Path, images: &Path, labels: &Path) {
    let args = [
        "eval",
        "--model",
        s(run),
        "--images",
        s(images),
        "--labels",
        s(labels),
    ];
    let json = ok(&[&args[..], &["--json"]].concat());
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let model = &v["models"][0];
    let table_ii = model["hdr"]["table_ii"].as_array().unwrap();
    for (h, tau) in table_ii.iter().zip(["0.10", "0.25", "0.50"]) {
        for (mode, ours) in [("", "all"), (",eq", "equal"), (",neq", "unequal")] {
            let key = format!("disagreement{mode}(t={tau})");
            assert_eq!(model[&key], h[ours], "{key} in {json}");
            assert!(model[&key].is_f64(), "{key} in {json}");
        }
    }
    let text = ok(&args);
    assert!(text.contains("HDR= and HDR≠ (%) by threshold"), "{text}");
    assert!(text.contains("HDR≠ 0.5"), "{text}");
}

/// `predict --format npy` writes `<stem>.npy`: numpy's v1 header with the network's H x W, and
/// float32 values that round to the 8-bit map of the PNG run; `png,npy` writes both.
fn npy_is_the_float_map(run: &Path, img: &Path, trav: &image::GrayImage, out: &Path) {
    ok(&[
        "predict",
        "--model",
        s(run),
        s(img),
        "-o",
        s(out),
        "--format",
        "npy",
    ]);
    assert!(
        !out.join("scene_0001.trav.png").exists(),
        "npy alone writes no PNG"
    );
    let bytes = std::fs::read(out.join("scene_0001.npy")).unwrap();
    assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    assert!(
        header.contains("'descr': '<f4'")
            && header.contains("'fortran_order': False")
            && header.contains("'shape': (32, 48)"),
        "{header}"
    );
    let values: Vec<f32> = bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(values.len(), 32 * 48);
    for (v, p) in values.iter().zip(trav.pixels()) {
        assert!((0.0..=1.0).contains(v), "{v}");
        assert_eq!((v * 255.0).round() as u8, p[0], "npy {v} vs PNG {}", p[0]);
    }
    let both = out.join("both");
    ok(&[
        "predict",
        "--model",
        s(run),
        s(img),
        "-o",
        s(&both),
        "--format",
        "png,npy",
    ]);
    assert!(both.join("scene_0001.npy").exists() && both.join("scene_0001.trav.png").exists());
}

/// An untrained checkpoint at 32x48 in `dir` (with its sidecar): enough to run predict and eval.
fn untrained(dir: &Path) -> std::path::PathBuf {
    let model = dir.join("untrained.safetensors");
    let size = wrizz::train::config::Size {
        height: 32,
        width: 48,
    };
    wrizz::train::demo::save_untrained(&model, size, 1).unwrap();
    model
}

#[test]
fn predict_again_into_its_input_folder_skips_its_own_maps() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    let photos = dir.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    common::write_png(&photos.join("x.png"), 48, 32, 1);
    common::write_png(&photos.join("y.png"), 48, 32, 2);
    // -o inside the input folder, and -o the input folder itself, each run twice.
    for out in [photos.join("pred"), photos.clone()] {
        for _ in 0..2 {
            ok(&["predict", "--model", s(&model), s(&photos), "-o", s(&out)]);
        }
        // Said, with their count: 2 images x 3 maps in the output folder (and, once it is
        // the input folder itself, the first loop's in pred/ too).
        let o = common::wrizz(&["predict", "--model", s(&model), s(&photos), "-o", s(&out)]);
        let err = common::stderr(&o);
        let maps = if out == photos { 12 } else { 6 };
        assert!(
            err.contains(&format!("note: left out {maps} earlier maps")),
            "{err}"
        );
        assert!(out.join("x.heatmap.png").is_file());
        let mut maps: Vec<String> = walkdir::WalkDir::new(&photos)
            .into_iter()
            .map(|e| {
                e.unwrap()
                    .path()
                    .strip_prefix(&photos)
                    .unwrap()
                    .display()
                    .to_string()
            })
            .filter(|p| p.ends_with(".png"))
            .collect();
        maps.sort();
        assert!(
            !maps
                .iter()
                .any(|m| m.contains(".heatmap.heatmap") || m.contains("pred/pred")),
            "maps of maps: {maps:?}"
        );
    }
}

#[test]
fn predict_keeps_subfolders_and_refuses_clashing_names() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    let coll = dir.path().join("coll");
    for sub in ["a", "b"] {
        std::fs::create_dir_all(coll.join(sub)).unwrap();
        common::write_png(&coll.join(sub).join("x.png"), 48, 32, sub.len() as u8);
    }
    common::write_png(&coll.join("top.png"), 48, 32, 9);
    let out = dir.path().join("out");
    let text = ok(&["predict", "--model", s(&model), s(&coll), "-o", s(&out)]);
    for f in ["a/x.heatmap.png", "b/x.trav.png", "top.overlay.png"] {
        assert!(out.join(f).is_file(), "no {f}: {text}");
    }
    assert!(!out.join("x.heatmap.png").exists());
    // Each image's line names every file written for it, the 8-bit map too.
    assert!(text.contains("top.trav.png"), "{text}");

    // x.png and x.PNG, or x.png of two folders given apart, would write the same files.
    let flat = dir.path().join("flat");
    std::fs::create_dir_all(&flat).unwrap();
    common::write_png(&flat.join("x.png"), 48, 32, 1);
    common::write_png(&flat.join("x.PNG"), 48, 32, 2);
    let none = dir.path().join("none");
    for inputs in [vec![s(&flat)], vec![s(&coll.join("a")), s(&coll.join("b"))]] {
        let mut args = vec!["predict", "--model", s(&model), "-o", s(&none)];
        args.extend(inputs);
        let err = common::fails(&args);
        assert!(
            err.contains("would both write x.*") && err.contains("nothing was written"),
            "{err}"
        );
        assert!(!none.exists(), "{err}");
    }
    assert!(
        common::fails(&["predict", "--model", s(&model), "-o", s(&none), s(&flat)])
            .contains(&format!("{}", flat.join("x.PNG").display()))
    );
    // A file where the output folder goes: refused before the model is loaded.
    let err = common::fails(&["predict", "--model", s(&model), "-o", s(&model), s(&flat)]);
    assert!(
        err.contains("is a file, not a folder; give -o a folder"),
        "{err}"
    );
    // X.png and x.png write X.* and x.*: one file where the file system ignores case.
    let cased = dir.path().join("cased");
    std::fs::create_dir_all(&cased).unwrap();
    common::write_png(&cased.join("X.png"), 48, 32, 1);
    common::write_png(&cased.join("x.png"), 48, 32, 2);
    let err = common::fails(&["predict", "--model", s(&model), "-o", s(&none), s(&cased)]);
    assert!(err.contains("case-insensitive file system"), "{err}");
    assert!(!none.exists(), "{err}");
}

/// A WayFAST-shaped folder (colour frames beside depth images of the same names) and its index:
/// only the listed frames get maps, named by their path in the folder.
#[test]
fn an_image_list_predicts_only_the_frames_it_names() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    let root = dir.path().join("wayfast");
    for sub in ["rgb", "depth"] {
        common::write_pngs(&root.join(sub), 3, 48, 32);
    }
    let index = dir.path().join("test.csv");
    std::fs::write(
        &index,
        "color,depth\nrgb/img00.png,depth/img00.png\nrgb/img02.png,depth/img02.png\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let args = ["predict", "--model", s(&model), s(&root), "-o", s(&out)];
    let text = ok(&[&args[..], &["--image-list", s(&index)]].concat());
    for f in ["rgb/img00.heatmap.png", "rgb/img02.trav.png"] {
        assert!(out.join(f).is_file(), "no {f}: {text}");
    }
    assert!(!out.join("rgb/img01.heatmap.png").exists() && !out.join("depth").exists());
    // The list names images in one folder.
    let err = common::usage_error(&[&args[..], &[s(&root), "--image-list", s(&index)]].concat());
    assert!(err.contains("give that folder alone"), "{err}");
}

#[test]
fn show_draws_nothing_where_standard_output_is_not_a_terminal() {
    // Before, --show sent a terminal query into the pipe and waited for an answer forever.
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    let img = dir.path().join("one.png");
    common::write_png(&img, 48, 32, 3);
    let out = dir.path().join("shown");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_wrizz"))
        .args([
            "predict",
            "--model",
            s(&model),
            s(&img),
            "-o",
            s(&out),
            "--show",
        ])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(120);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("predict --show still runs after 120 s");
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let o = child.wait_with_output().unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "{stderr}");
    assert!(
        !stdout.contains('\x1b'),
        "escape codes in a pipe: {stdout:?}"
    );
    assert!(stderr.contains("not a terminal"), "{stderr}");
    assert!(out.join("one.heatmap.png").exists());

    // Nothing to show without the PNG: a wrong command line, refused before any map is made.
    let npy_only = dir.path().join("npy-only");
    let err = common::usage_error(&[
        "predict",
        "--model",
        s(&model),
        s(&img),
        "-o",
        s(&npy_only),
        "--show",
        "--format",
        "npy",
    ]);
    assert!(err.contains("add png to --format"), "{err}");
    assert!(!npy_only.exists());
}

/// `wrizz predict --model MODEL` on one small image in `dir`: its stderr, the run failing.
fn predict_fails(dir: &Path, model: &Path) -> String {
    let img = dir.join("one.png");
    if !img.exists() {
        common::write_png(&img, 48, 32, 3);
    }
    let out = dir.join("pred-out");
    common::fails(&["predict", "--model", s(model), s(&img), "-o", s(&out)])
}

#[test]
fn unreadable_model_files_say_what_they_are() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    // What `python3 -c "import pickle; open('old.pth','wb').write(pickle.dumps({'a':1}))"` writes.
    let old = dir.path().join("old.pth");
    std::fs::write(
        &old,
        b"\x80\x04\x95\x0a\x00\x00\x00\x00\x00\x00\x00}\x94\x8c\x01a\x94K\x01s.",
    )
    .unwrap();
    let err = predict_fails(dir.path(), &old);
    assert!(
        err.contains("before PyTorch 1.6") && err.contains("re-save"),
        "{err}"
    );
    assert!(!err.contains("HeaderTooLarge"), "{err}");
    let mut args = vec![
        "train",
        "--images",
        s(dir.path()),
        "--labels",
        "x.json",
        "--dry-run",
    ];
    args.extend(["--init", s(&old)]);
    let err = common::fails(&args);
    assert!(err.contains("before PyTorch 1.6"), "{err}");
    // A run refused for its --init makes no run directory.
    let run = dir.path().join("run");
    args.pop();
    args.extend([s(&old), "--out", s(&run)]);
    args.retain(|a| *a != "--dry-run");
    let err = common::fails(&args);
    assert!(err.contains("before PyTorch 1.6"), "{err}");
    assert!(!run.exists(), "{err}");
    let sidecar = dir.path().join("untrained.json");
    let err = predict_fails(dir.path(), &sidecar);
    assert!(err.contains("sidecar") && err.contains(s(&model)), "{err}");
    let text = dir.path().join("notes.txt");
    std::fs::write(&text, b"hello").unwrap();
    let err = predict_fails(dir.path(), &text);
    assert!(
        err.contains("neither .safetensors nor a torch.save .pth"),
        "{err}"
    );
}

#[test]
fn foreign_model_files_are_described_as_what_they_hold() {
    let dir = tempfile::tempdir().unwrap();
    let t = || tch::Tensor::zeros([2], (tch::Kind::Float, tch::Device::Cpu));
    let foo = dir.path().join("foo.safetensors");
    tch::Tensor::write_safetensors(&[("foo", t())], &foo).unwrap();
    let err = predict_fails(dir.path(), &foo);
    assert!(
        err.contains("none of its 1 tensors") && err.contains("foo"),
        "{err}"
    );
    assert!(!err.contains("torchvision ResNet-18 names only"), "{err}");
    let resume = dir.path().join("last.resume.safetensors");
    let tensors = [("student/conv1.weight", t()), ("position", t())];
    tch::Tensor::write_safetensors(&tensors, &resume).unwrap();
    let err = predict_fails(dir.path(), &resume);
    assert!(err.contains("a wrizz resume file"), "{err}");
}

#[test]
fn a_model_with_an_extra_tensor_is_refused_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    let mut tensors = tch::Tensor::read_safetensors(&model).unwrap();
    tensors.push((
        "extra.weight".into(),
        tch::Tensor::zeros([3], (tch::Kind::Float, tch::Device::Cpu)),
    ));
    let extra = dir.path().join("extra.safetensors");
    tch::Tensor::write_safetensors(&tensors, &extra).unwrap();
    std::fs::copy(
        dir.path().join("untrained.json"),
        dir.path().join("extra.json"),
    )
    .unwrap();
    let err = predict_fails(dir.path(), &extra);
    assert!(
        err.contains("1 tensors the model does not have") && err.contains("extra.weight"),
        "{err}"
    );
}

#[test]
fn eval_refuses_table_iv_flags_without_tiers() {
    // They were accepted and ignored: no maps written, exit 0.
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    for flag in ["--save-maps", "--masks"] {
        let o = wrizz(&[
            "eval",
            "--model",
            s(&model),
            "--labels",
            "labels.json",
            flag,
            s(dir.path()),
        ]);
        let err = stderr(&o);
        // A usage error: Table IV's flags go with --tiers, not with --labels.
        assert_eq!(o.status.code(), Some(2), "{flag}: {err}");
        assert!(
            err.contains(flag) && err.contains("cannot be used with"),
            "{flag}: {err}"
        );
    }
}

/// The float map `predict --format npy` writes for `img` with `extra` flags.
fn npy_map(model: &Path, img: &Path, out: &Path, extra: &[&str]) -> Vec<f32> {
    let mut args = vec!["predict", "--model", s(model), s(img), "-o", s(out)];
    args.extend(["--format", "npy"]);
    args.extend(extra);
    ok(&args);
    let bytes = std::fs::read(out.join("photo.npy")).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn predict_resizes_as_the_model_was_trained_unless_told() {
    let dir = tempfile::tempdir().unwrap();
    let model = untrained(dir.path());
    // Twice the model's 48x32, with detail finer than a pixel of the input: the reference's
    // anti-aliasing and a plain bilinear resize give different inputs.
    let img = dir.path().join("photo.png");
    image::RgbImage::from_fn(96, 64, |x, y| {
        image::Rgb([
            ((x * 37 + y * 91) % 256) as u8,
            ((x * y) % 256) as u8,
            (x * 8) as u8,
        ])
    })
    .save(&img)
    .unwrap();
    let out = |name: &str| dir.path().join(name);
    let default = npy_map(&model, &img, &out("default"), &[]);
    let reference = npy_map(&model, &img, &out("reference"), &["--resize", "reference"]);
    let bilinear = npy_map(&model, &img, &out("bilinear"), &["--resize", "bilinear"]);
    assert_eq!(default.len(), 32 * 48);
    // The checkpoint records the reference resize (what `train` does by default).
    assert_eq!(default, reference);
    assert_ne!(
        default, bilinear,
        "the two resizes fed the network the same input"
    );
    // A sidecar from before --resize: that run trained on bilinear, so predict resizes so.
    let sidecar = model.with_extension("json");
    let mut side: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&sidecar).unwrap()).unwrap();
    assert_eq!(side["resize"], "reference");
    side.as_object_mut().unwrap().remove("resize");
    std::fs::write(&sidecar, serde_json::to_vec_pretty(&side).unwrap()).unwrap();
    assert_eq!(npy_map(&model, &img, &out("old"), &[]), bilinear);
}
