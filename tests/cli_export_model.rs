//! `wrizz export-model`: the files it writes give `wrizz predict`'s map outside wrizz (a
//! TorchScript module loaded by libtorch alone; the authors' state_dict names), and it refuses
//! an -o that would destroy something.
#![cfg(feature = "train")]

mod common;

use common::{fails, ok, s, usage_error};
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// An untrained checkpoint at 32x48 and one 48x32 photo, so predict does not resize.
fn model_and_photo(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let model = dir.join("m.safetensors");
    let size = wrizz::train::config::Size {
        height: 32,
        width: 48,
    };
    wrizz::train::demo::save_untrained(&model, size, 2).unwrap();
    let photo = dir.join("photo.png");
    let img = image::RgbImage::from_fn(48, 32, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 7) as u8, ((x * y) % 251) as u8])
    });
    img.save(&photo).unwrap();
    (model, photo)
}

/// `predict --format npy`'s map of `photo`, 32 x 48 values.
fn predicted(model: &Path, photo: &Path, out: &Path) -> Tensor {
    ok(&[
        "predict",
        "--model",
        s(model),
        s(photo),
        "-o",
        s(out),
        "--format",
        "npy",
    ]);
    let bytes = std::fs::read(out.join("photo.npy")).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let values: Vec<f32> = bytes[10 + header_len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Tensor::from_slice(&values).view([32, 48])
}

/// The photo as the TorchScript module takes it: 1 x 3 x H x W RGB in [0, 1].
fn rgb01(photo: &Path) -> Tensor {
    let img = image::open(photo).unwrap().to_rgb8();
    let (w, h) = img.dimensions();
    Tensor::from_slice(img.as_raw())
        .view([h as i64, w as i64, 3])
        .permute([2, 0, 1])
        .unsqueeze(0)
        .to_kind(Kind::Float)
        / 255.0
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// `wrizz export-model --model MODEL -o OUT` and `extra`, as arguments.
fn export_args<'a>(model: &'a Path, out: &'a Path, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec!["export-model", "--model", s(model), "-o", s(out)];
    args.extend(extra);
    args
}

#[test]
fn exported_files_give_predicts_map() {
    let dir = tempfile::tempdir().unwrap();
    let (model, photo) = model_and_photo(dir.path());
    let want = predicted(&model, &photo, &dir.path().join("maps"));
    let spread = want.max().double_value(&[]) - want.min().double_value(&[]);
    assert!(
        spread > 1e-3,
        "the map should vary for the comparison to mean anything: {spread}"
    );

    let pt = dir.path().join("travnet.pt");
    let said = ok(&["export-model", "--model", s(&model), "-o", s(&pt)]);
    assert!(
        said.contains("N x 3 x 32 x 48 float32, RGB in [0, 1]")
            && said.contains("torch.jit.load")
            && said.contains("resize to 32 x 48 (height x width) first"),
        "{said}"
    );
    let module = tch::CModule::load_on_device(&pt, Device::Cpu).unwrap();
    let got = tch::no_grad(|| module.forward_ts(&[rgb01(&photo)]).unwrap());
    assert_eq!(got.size(), [1, 1, 32, 48]);
    let d = max_diff(&got.view([32, 48]), &want);
    assert!(d < 1e-5, "TorchScript map vs predict: {d}");

    for file in ["travnet.pth", "travnet.safetensors"] {
        let path = dir.path().join(file);
        let said = ok(&["export-model", "--model", s(&model), "-o", s(&path)]);
        assert!(
            said.contains("tensors under the authors' names")
                && said.contains("output_size=(32, 48)"),
            "{said}"
        );
        // wrizz reads the authors' names back as their model; run at the photo's size.
        let back = wrizz::train::checkpoint::load(&path, Device::Cpu).unwrap();
        let norm = wrizz::train::checkpoint::Normalization::default();
        let (mean, std) = wrizz::train::export::mean_std(&norm);
        let x = (rgb01(&photo) - mean) / std;
        let got = tch::no_grad(|| back.net.forward_t(&x, false));
        let d = max_diff(&got.view([32, 48]), &want);
        assert!(d < 1e-5, "{file} map vs predict: {d}");
    }

    let json = ok(&["export-model", "--model", s(&model), "-o", s(&pt), "--json"]);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["format"], "torchscript");
    assert_eq!(v["input"]["shape"], serde_json::json!(["N", 3, 32, 48]));
    assert_eq!(v["output"]["shape"], serde_json::json!(["N", 1, 32, 48]));
    assert_eq!(v["normalization"]["mean"][0], 0.485);
    assert_eq!(v["resize"], "reference");
}

#[test]
fn export_model_refuses_what_it_would_destroy_or_cannot_tell() {
    let dir = tempfile::tempdir().unwrap();
    let (model, _) = model_and_photo(dir.path());
    let model_bytes = std::fs::read(&model).unwrap();

    let err = fails(&["export-model", "--model", s(&model), "-o", s(&model)]);
    assert!(err.contains("is the model being exported"), "{err}");
    // Another wrizz checkpoint (its sidecar beside it) is not replaced either.
    let other = dir.path().join("other.safetensors");
    std::fs::copy(&model, &other).unwrap();
    std::fs::copy(model.with_extension("json"), other.with_extension("json")).unwrap();
    let err = fails(&["export-model", "--model", s(&model), "-o", s(&other)]);
    assert!(err.contains("is a wrizz checkpoint"), "{err}");
    assert_eq!(std::fs::read(&model).unwrap(), model_bytes);
    // Weights in wrizz's names with no sidecar (a run's resume or student file) are kept too.
    let resume = dir.path().join("last.resume.safetensors");
    std::fs::copy(&model, &resume).unwrap();
    let err = fails(&["export-model", "--model", s(&model), "-o", s(&resume)]);
    assert!(err.contains("a wrizz checkpoint or resume file"), "{err}");
    assert_eq!(std::fs::read(&resume).unwrap(), model_bytes);
    // So is any file that is not this kind of export: an image, a TorchScript asked to be a .pth.
    let photo = dir.path().join("photo.png");
    let photo_bytes = std::fs::read(&photo).unwrap();
    let err = fails(&export_args(&model, &photo, &["--format", "torchscript"]));
    assert!(err.contains("not an export of this format"), "{err}");
    assert_eq!(std::fs::read(&photo).unwrap(), photo_bytes);
    // An earlier export of the same format is replaced.
    for file in ["again.pt", "again.pth", "again.safetensors"] {
        let path = dir.path().join(file);
        ok(&["export-model", "--model", s(&model), "-o", s(&path)]);
        ok(&["export-model", "--model", s(&model), "-o", s(&path)]);
    }
    let pt_as_pth = dir.path().join("again.pt");
    let err = fails(&export_args(&model, &pt_as_pth, &["--format", "pth"]));
    assert!(err.contains("names a torchscript file"), "{err}");

    let labels = dir.path().join("labels.json");
    std::fs::write(&labels, br#"{"kind": "wrizz-labels", "labels": []}"#).unwrap();
    let err = fails(&export_args(&model, &labels, &["--format", "pth"]));
    assert!(err.contains("is a labels file"), "{err}");

    let err = usage_error(&["export-model", "--model", s(&model), "-o", s(dir.path())]);
    assert!(err.contains("is a folder: give a file name"), "{err}");
    let under_a_file = labels.join("x.pt");
    let err = usage_error(&["export-model", "--model", s(&model), "-o", s(&under_a_file)]);
    assert!(err.contains("is a file, not a folder"), "{err}");
    let onnx = dir.path().join("m.onnx");
    let err = usage_error(&["export-model", "--model", s(&model), "-o", s(&onnx)]);
    assert!(
        err.contains("--format torchscript, pth or safetensors"),
        "{err}"
    );
    let pth = dir.path().join("m.pth");
    let err = usage_error(&export_args(&model, &pth, &["--format", "torchscript"]));
    assert!(err.contains("name the file .pt or drop --format"), "{err}");
    assert!(!onnx.exists() && !pth.exists());

    let err = fails(&[
        "export-model",
        "--model",
        s(&dir.path().join("nope")),
        "-o",
        s(&dir.path().join("x.pt")),
    ]);
    assert!(err.contains("no checkpoint at"), "{err}");
}
