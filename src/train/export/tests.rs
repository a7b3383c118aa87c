use super::*;
use crate::train::checkpoint::{self, Loaded};
use crate::train::model::TravNet;

/// A random model whose BatchNorm statistics have moved and whose head is steep enough that
/// its maps span [0, 1] (a fresh head gives 0.5 everywhere, which would hide a wrong map).
fn loaded_model(dir: &Path) -> Loaded {
    let _rng = crate::train::torch_rng::seeded(3);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::new(&vs.root());
    let x = Tensor::randn([2, 3, 32, 48], (Kind::Float, Device::Cpu));
    let _ = net.forward_t(&x, true);
    tch::no_grad(|| {
        let mut head = vs.variables()["head.weight"].shallow_clone();
        let _ = head.g_mul_scalar_(40.0);
    });
    Loaded {
        vs,
        net,
        sidecar: checkpoint::tests::sidecar(),
        path: dir.join("m.safetensors"),
    }
}

fn normalised(x: &Tensor) -> Tensor {
    let (mean, std) = mean_std(&checkpoint::Normalization::default());
    (x - mean) / std
}

#[test]
fn the_saved_torchscript_module_gives_the_networks_map_at_any_batch_size() {
    let dir = tempfile::tempdir().unwrap();
    let mut loaded = loaded_model(dir.path());
    let module = traced(&mut loaded).unwrap();
    assert!(check_trace(&module, &loaded).unwrap() <= TRACE_TOLERANCE);
    let path = dir.path().join("travnet.pt");
    save_torchscript(&module, &path).unwrap();
    drop(module);

    let module = CModule::load(&path).unwrap();
    let _rng = crate::train::torch_rng::seeded(4);
    // Traced on one image; three here, RGB in [0, 1] (the module normalises).
    let x = Tensor::rand([3, 3, 32, 48], (Kind::Float, Device::Cpu));
    let (got, want) = tch::no_grad(|| {
        (
            module.forward_ts(&[x.shallow_clone()]).unwrap(),
            loaded.net.forward_t(&normalised(&x), false),
        )
    });
    assert_eq!(got.size(), [3, 1, 32, 48]);
    let spread = want.max().double_value(&[]) - want.min().double_value(&[]);
    assert!(
        spread > 0.5,
        "the test model's maps should span most of [0, 1]: {spread}"
    );
    let diff = (&got - &want).abs().max().double_value(&[]);
    assert!(diff <= TRACE_TOLERANCE, "{diff}");
    // The graph holds the model's size: another one is an error, not a wrong map. 31 x 47
    // passes the strides to the same shapes as 32 x 48, so only the explicit check stops it.
    for (h, w) in [(64, 96), (31, 47), (32, 47)] {
        let other = Tensor::rand([1, 3, h, w], (Kind::Float, Device::Cpu));
        assert!(
            tch::no_grad(|| module.forward_ts(&[other])).is_err(),
            "{h}x{w}"
        );
    }
    // The archive inside is named after the file, not after a temp file.
    let zip = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
    assert!(
        zip.file_names().all(|n| n.starts_with("travnet/")),
        "{:?}",
        zip.file_names().collect::<Vec<_>>()
    );
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".wrizz-"))
        .collect();
    assert!(left.is_empty(), "temp files left: {left:?}");
    assert!(crate::train::pth::is_torchscript(&path));
    let err = format!("{:#}", checkpoint::read_tensors(&path).unwrap_err());
    assert!(err.contains("a TorchScript module"), "{err}");
}

#[test]
fn reference_state_dicts_load_back_as_the_same_model() {
    let dir = tempfile::tempdir().unwrap();
    let loaded = loaded_model(dir.path());
    let tensors = reference_state_dict(&loaded.vs).unwrap();
    let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names.len(), loaded.vs.variables().len());
    for name in [
        "block1.0.weight",
        "block1.1.num_batches_tracked",
        "block2.1.0.conv1.weight",
        "bottleneck.2.weight",
        "convUp5B.1.running_var",
        "final.bias",
    ] {
        assert!(names.contains(&name), "{name} missing from {names:?}");
    }
    assert!(
        names.windows(2).all(|w| w[0] < w[1]),
        "sorted, so the bytes are the same each time"
    );

    let _rng = crate::train::torch_rng::seeded(5);
    let x = normalised(&Tensor::rand([2, 3, 32, 48], (Kind::Float, Device::Cpu)));
    let want = tch::no_grad(|| loaded.net.forward_t(&x, false));
    for (format, file) in [
        (ModelFormat::Pth, "travnet.pth"),
        (ModelFormat::Safetensors, "travnet.safetensors"),
    ] {
        let path = dir.path().join(file);
        let written = save_reference_state_dict(&loaded.vs, format, &path).unwrap();
        assert_eq!(written, names.len());
        let back = checkpoint::load(&path, Device::Cpu).unwrap();
        let got = tch::no_grad(|| back.net.forward_t(&x, false));
        assert_eq!((&got - &want).abs().max().double_value(&[]), 0.0, "{file}");
        let counter = &back.vs.variables()["layer1.0.bn1.num_batches_tracked"];
        assert_eq!(counter.int64_value(&[]), 1, "{file}");
    }
}

#[test]
fn torch_save_files_keep_each_storage_on_a_64_byte_boundary() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.pth");
    let odd = Tensor::arange(3, (Kind::Float, Device::Cpu));
    let more = Tensor::arange(5, (Kind::Int64, Device::Cpu));
    crate::train::pth::write::write_state_dict(&path, &[("a".into(), odd), ("b".into(), more)])
        .unwrap();
    let mut zip = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
    for name in ["archive/data/0", "archive/data/1"] {
        let entry = zip.by_name(name).unwrap();
        assert_eq!(entry.data_start() % 64, 0, "{name}");
    }
}

#[test]
fn formats_follow_the_file_name() {
    let f = |name: &str| ModelFormat::from_extension(Path::new(name));
    assert_eq!(f("a/travnet.pt"), Some(ModelFormat::Torchscript));
    assert_eq!(f("travnet.PTH"), Some(ModelFormat::Pth));
    assert_eq!(f("w.safetensors"), Some(ModelFormat::Safetensors));
    assert_eq!(f("model.onnx"), None);
    assert_eq!(f("model"), None);
}

#[test]
fn a_segmentation_model_exports_its_logits() {
    let dir = tempfile::tempdir().unwrap();
    let _rng = crate::train::torch_rng::seeded(6);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = TravNet::with_classes(&vs.root(), 4);
    let mut loaded = Loaded {
        vs,
        net,
        sidecar: checkpoint::tests::sidecar(),
        path: dir.path().join("seg.safetensors"),
    };
    let module = traced(&mut loaded).unwrap();
    assert!(check_trace(&module, &loaded).unwrap() <= TRACE_TOLERANCE);
    let x = Tensor::rand([2, 3, 32, 48], (Kind::Float, Device::Cpu));
    let logits = tch::no_grad(|| module.forward_ts(&[x]).unwrap());
    assert_eq!(logits.size(), [2, 4, 32, 48]);
    // Logits, not a sigmoid's output: some fall outside [0, 1].
    let outside = logits.lt(0.0).logical_or(&logits.gt(1.0));
    assert!(outside.any().int64_value(&[]) == 1);
    let tensors = reference_state_dict(&loaded.vs).unwrap();
    let head = tensors.iter().find(|(n, _)| n == "final.weight").unwrap();
    assert_eq!(head.1.size(), [4, 32, 1, 1]);
}
