//! Tests of the .pth reader, and a writer of torch.save's format for other modules' tests.

use super::*;
use tch::Device;

/// Writes `tensors` as `torch.save(state_dict)` does (see `write::write_state_dict`).
pub(crate) fn write_torch_save(path: &Path, tensors: &[(String, Tensor)]) {
    super::write::write_state_dict(path, tensors).unwrap();
}

pub(crate) fn write_zip(path: &Path, entries: &[(String, Vec<u8>)]) {
    super::write::write_zip(path, entries).unwrap();
}

#[test]
fn reads_what_torch_save_writes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.pth");
    let w = Tensor::arange(24, (Kind::Float, Device::Cpu)).view([2, 3, 2, 2]) / 8.0;
    let n = Tensor::scalar_tensor(7, (Kind::Int64, Device::Cpu));
    write_torch_save(
        &path,
        &[
            ("conv.weight".into(), w.shallow_clone()),
            ("bn.n".into(), n),
        ],
    );
    let got = read_state_dict(&path).unwrap();
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["conv.weight", "bn.n"]);
    assert_eq!(got[0].1.size(), [2, 3, 2, 2]);
    assert_eq!(got[0].1.kind(), Kind::Float);
    assert_eq!((&got[0].1 - &w).abs().max().double_value(&[]), 0.0);
    assert_eq!(got[1].1.kind(), Kind::Int64);
    assert_eq!(got[1].1.size(), Vec::<i64>::new());
    assert_eq!(got[1].1.int64_value(&[]), 7);
}

fn pickle_zip(dir: &Path, pickle: &[u8]) -> std::path::PathBuf {
    let path = dir.join("evil.pth");
    write_zip(&path, &[("archive/data.pkl".into(), pickle.to_vec())]);
    path
}

#[test]
fn a_pickle_that_calls_os_system_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("ran");
    // GLOBAL 'os system', the command as a 1-tuple, REDUCE: os.system("touch <marker>").
    let cmd = format!("touch {}", marker.display());
    let mut p = vec![0x80, 2];
    p.extend_from_slice(b"cos\nsystem\n");
    p.push(b'X');
    p.extend_from_slice(&(cmd.len() as u32).to_le_bytes());
    p.extend_from_slice(cmd.as_bytes());
    p.extend_from_slice(&[0x85, b'R', b'.']);
    let path = pickle_zip(dir.path(), &p);
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(err.contains("`os.system`"), "{err}");
    assert!(err.contains("evil.pth"), "{err}");
    assert!(!marker.exists(), "the command ran");
    // The same through STACK_GLOBAL (protocol 4), and a builtin.
    let mut p = vec![0x80, 4];
    for s in ["builtins", "eval"] {
        p.push(0x8c);
        p.push(s.len() as u8);
        p.extend_from_slice(s.as_bytes());
    }
    p.extend_from_slice(&[0x93, b')', b'R', b'.']);
    let path = pickle_zip(dir.path(), &p);
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(err.contains("`builtins.eval`"), "{err}");
}

#[test]
fn views_outside_their_storage_are_refused() {
    // One 4-element storage, a tensor claiming 3x3.
    let dir = tempfile::tempdir().unwrap();
    let mut p = vec![0x80, 2, b'}', b'(', b'X', 1, 0, 0, 0, b'w'];
    p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((X\x07\x00\x00\x00storage");
    p.extend_from_slice(b"ctorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x04tQ");
    p.extend_from_slice(b"K\x00K\x03K\x03\x86K\x03K\x01\x86\x89)tRu.");
    let path = dir.path().join("bad.pth");
    write_zip(
        &path,
        &[
            ("archive/data.pkl".into(), p),
            ("archive/data/0".into(), vec![0u8; 16]),
        ],
    );
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(
        err.contains("tensor w") && err.contains("4-element storage"),
        "{err}"
    );
}

#[test]
fn a_file_that_is_not_a_zip_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.pth");
    std::fs::write(&path, [0x80, 2, b'.']).unwrap();
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(err.contains("old.pth") && err.contains("zip"), "{err}");
}

#[test]
fn a_dict_holding_itself_is_refused_not_followed() {
    // d = {}; d["model"] = d
    let dir = tempfile::tempdir().unwrap();
    let p = b"\x80\x02}q\x00X\x05\x00\x00\x00modelh\x00s.";
    let path = pickle_zip(dir.path(), p);
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(err.contains("no state_dict found"), "{err}");
}

/// A file of tests/fixtures/pth/, written by real PyTorch (scripts/make-pth-fixture.py).
fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pth")
        .join(name)
}

/// A tensor's values as f64, row-major.
fn values(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(t.to_kind(Kind::Double).flatten(0, -1)).unwrap()
}

/// What scripts/make-pth-fixture.py's `tensors()` holds, checked value by value.
fn assert_is_the_fixture_state_dict(got: &[(String, Tensor)]) {
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "conv.weight",
            "base",
            "base.slice",
            "base.t",
            "half",
            "bf16",
            "f64",
            "bn.num_batches_tracked",
            "i32",
            "i16",
            "i8",
            "u8",
            "mask",
            "empty",
            "tied.a",
            "tied.b",
            "param",
        ]
    );
    let by_name: HashMap<&str, &Tensor> = got.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let check = |name: &str, kind: Kind, size: &[i64], want: &[f64]| {
        let t = by_name[name];
        assert_eq!(t.kind(), kind, "{name}");
        assert_eq!(t.size(), size, "{name}");
        assert_eq!(values(t), want, "{name}");
    };
    let conv: Vec<f64> = (0..24).map(|i| i as f64 / 8.0).collect();
    check("conv.weight", Kind::Float, &[2, 3, 2, 2], &conv);
    let base: Vec<f64> = (0..12).map(f64::from).collect();
    check("base", Kind::Float, &[3, 4], &base);
    check("base.slice", Kind::Float, &[2, 2], &[5.0, 6.0, 9.0, 10.0]);
    let transposed = [0.0, 4.0, 8.0, 1.0, 5.0, 9.0, 2.0, 6.0, 10.0, 3.0, 7.0, 11.0];
    check("base.t", Kind::Float, &[4, 3], &transposed);
    check("half", Kind::Half, &[6], &[-1.0, -0.5, 0.0, 0.5, 1.0, 1.5]);
    check("bf16", Kind::BFloat16, &[2, 2], &[0.0, 0.25, 0.5, 0.75]);
    check("f64", Kind::Double, &[3], &[0.0, 1.0 / 3.0, 2.0 / 3.0]);
    check("bn.num_batches_tracked", Kind::Int64, &[], &[7.0]);
    check("i32", Kind::Int, &[4], &[-2.0, -1.0, 0.0, 1.0]);
    check("i16", Kind::Int16, &[2], &[-300.0, 300.0]);
    check("i8", Kind::Int8, &[3], &[-128.0, 0.0, 127.0]);
    check("u8", Kind::Uint8, &[3], &[0.0, 128.0, 255.0]);
    check("mask", Kind::Bool, &[3], &[1.0, 0.0, 1.0]);
    check("empty", Kind::Float, &[0, 3], &[]);
    check("tied.a", Kind::Float, &[4], &[-2.0, -1.0, 0.0, 1.0]);
    check("tied.b", Kind::Float, &[4], &[-2.0, -1.0, 0.0, 1.0]);
    check("param", Kind::Float, &[3], &[0.0, 1.0, 2.0]);
}

fn zip_entry_names(path: &Path) -> Vec<String> {
    let zip = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut names: Vec<String> = zip.file_names().map(str::to_owned).collect();
    names.sort();
    names
}

#[test]
fn reads_a_state_dict_that_pytorch_wrote() {
    let path = fixture("tensors.pth");
    // The archive as torch 2.13 lays it out: entries under the file's stem, views sharing
    // their base's storage (17 tensors, 14 storages), the bookkeeping entries beside them.
    let names = zip_entry_names(&path);
    assert!(names.contains(&"tensors/data.pkl".to_owned()), "{names:?}");
    assert!(
        names.contains(&"tensors/.data/serialization_id".to_owned()),
        "{names:?}"
    );
    let storages = names
        .iter()
        .filter(|n| n.starts_with("tensors/data/"))
        .count();
    assert_eq!(storages, 14, "{names:?}");
    assert_is_the_fixture_state_dict(&read_state_dict(&path).unwrap());
}

#[test]
fn storages_saved_on_a_gpu_are_read_onto_the_cpu() {
    let path = fixture("tensors-cuda.pth");
    let mut zip = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
    let mut pickle = Vec::new();
    zip.by_name("tensors-cuda/data.pkl")
        .unwrap()
        .read_to_end(&mut pickle)
        .unwrap();
    assert!(
        memchr::memmem::find(&pickle, b"cuda:0").is_some()
            && memchr::memmem::find(&pickle, b"cpu").is_none(),
        "the fixture's storages should say cuda:0"
    );
    let got = read_state_dict(&path).unwrap();
    assert!(got.iter().all(|(_, t)| t.device() == Device::Cpu));
    assert_is_the_fixture_state_dict(&got);
}

#[test]
fn entries_saved_without_crc32_are_read() {
    // torch.utils.serialization.config.save.compute_crc32 = False records a CRC-32 of 0,
    // which torch.load accepts.
    let path = fixture("tensors-nocrc.pth");
    let mut zip = zip::ZipArchive::new(std::fs::File::open(&path).unwrap()).unwrap();
    assert_eq!(zip.by_name("tensors-nocrc/data.pkl").unwrap().crc32(), 0);
    assert_is_the_fixture_state_dict(&read_state_dict(&path).unwrap());
}

#[test]
fn a_storage_that_fails_its_recorded_crc32_is_refused_as_damaged() {
    let mut bytes = std::fs::read(fixture("tensors.pth")).unwrap();
    // conv.weight's storage starts 0.0f32, 0.125f32: change the second.
    let start: Vec<u8> = [0.0f32, 0.125]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let at = memchr::memmem::find(&bytes, &start).expect("conv.weight's bytes");
    bytes[at + 4] ^= 1;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tensors.pth");
    std::fs::write(&path, bytes).unwrap();
    let err = format!("{:#}", read_state_dict(&path).unwrap_err());
    assert!(
        err.contains("tensors/data/0") && err.contains("damaged"),
        "{err}"
    );
}

#[test]
fn a_training_checkpoint_gives_the_state_dict_under_model_state_dict() {
    // {'epoch': 3, 'model_state_dict': ..., 'optimizer_state_dict': Adam's, 'loss': 0.25}
    let got = read_state_dict(&fixture("checkpoint-dict.pth")).unwrap();
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["weight", "bias"]);
    assert_eq!(values(&got[0].1), [0.5, -0.25]);
    assert_eq!(got[0].1.size(), [1, 2]);
    assert_eq!(values(&got[1].1), [0.125]);
}

#[test]
fn a_whole_pickled_module_is_refused_saying_how_to_save_its_state_dict() {
    let err = format!(
        "{:#}",
        read_state_dict(&fixture("whole-module.pth")).unwrap_err()
    );
    assert!(err.contains("`torch.nn.modules.linear.Linear`"), "{err}");
    assert!(
        err.contains("torch.save(model)") && err.contains(".state_dict()"),
        "{err}"
    );
    assert!(err.contains("whole-module.pth"), "{err}");
}

#[test]
fn the_format_before_pytorch_1_6_is_refused_saying_how_to_re_save() {
    let path = fixture("tensors-legacy.pth");
    let err = format!(
        "{:#}",
        crate::train::checkpoint::read_tensors(&path).unwrap_err()
    );
    assert!(err.contains("before PyTorch 1.6"), "{err}");
    // Their files come from a GPU: a CPU-only PyTorch re-saves them only with map_location.
    assert!(err.contains("map_location='cpu'"), "{err}");
}
