//! PyTorch `torch.save(model.state_dict(), "x.pth")` files, read without running them.
//!
//! Since PyTorch 1.6 such a file is a zip archive: `<name>/data.pkl` (a pickle of the
//! state_dict, tensors referring to their storages by key), `<name>/data/<key>` (each storage's
//! raw little-endian bytes), and `<name>/byteorder`, `<name>/version`.
//!
//! Why a pickle reader of our own rather than libtorch's `torch::pickle_load`: a pickle is a
//! program, and libtorch's unpickler resolves the globals it names (TorchScript classes, ...);
//! auditing what it will and will not call means auditing libtorch. Here the whole surface is
//! the opcode loop in `pickle.rs`: it knows the opcodes a state_dict uses, builds plain values,
//! and the only callables that exist are the few in `Callable` (an ordered dict, a storage
//! type, the tensor and parameter rebuild functions), each of which only builds data. Any other
//! global, `os.system` included, stops the load at the GLOBAL opcode, before anything could be
//! called. Storages are copied only after their sizes and strides are checked against their
//! bytes.

use anyhow::{anyhow, bail, Context, Result};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use std::rc::Rc;
use tch::{Kind, Tensor};

mod pickle;
#[cfg(test)]
pub(crate) mod tests;
pub mod write;

use pickle::Value;

/// Largest `data.pkl` read (a ResNet state_dict's is about 30 KB).
const MAX_PICKLE_BYTES: u64 = 64 << 20;

/// Whether `path` starts like a zip archive (what `torch.save` writes).
pub fn is_zip(path: &Path) -> bool {
    let mut magic = [0u8; 4];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .is_ok()
        && magic == *b"PK\x03\x04"
}

/// Whether a zip entry belongs to a TorchScript archive: its constants or its code, which a
/// `torch.save` state_dict never has.
fn is_torchscript_entry(name: &str) -> bool {
    name.ends_with("/constants.pkl") || name.contains("/code/")
}

/// Whether `path` is a TorchScript archive (`torch.jit.save`, `wrizz export-model`).
pub fn is_torchscript(path: &Path) -> bool {
    is_zip(path)
        && std::fs::File::open(path)
            .ok()
            .and_then(|f| Archive::open(f).ok())
            .is_some_and(|a| a.names().any(is_torchscript_entry))
}

/// Reads the tensors of a `torch.save`d state_dict, in file order, onto the CPU.
pub fn read_state_dict(path: &Path) -> Result<Vec<(String, Tensor)>> {
    read(path).with_context(|| format!("reading PyTorch file {}", path.display()))
}

fn read(path: &Path) -> Result<Vec<(String, Tensor)>> {
    if !is_zip(path) {
        bail!("not a zip archive: only the zip format of torch.save (PyTorch 1.6 and later, the default) is read; re-save the state_dict with a recent PyTorch, or as .safetensors");
    }
    let file = std::fs::File::open(path)?;
    let mut zip = Archive::open(file)?;
    if zip.names().any(is_torchscript_entry) {
        bail!("a TorchScript module (what `wrizz export-model` and torch.jit.save write), which wrizz does not load back: give the checkpoint or run directory it was exported from, or a state_dict (.pth, .safetensors)");
    }
    let pickles: Vec<String> = zip
        .names()
        .filter(|n| *n == "data.pkl" || n.ends_with("/data.pkl"))
        .map(str::to_owned)
        .collect();
    let pkl = match pickles.as_slice() {
        [one] => one.clone(),
        [] => bail!("no data.pkl inside: not a torch.save archive"),
        _ => bail!(
            "several data.pkl inside ({}): not a torch.save archive",
            pickles.join(", ")
        ),
    };
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    if let Some(mut f) = zip.entry(&format!("{prefix}byteorder"))? {
        let mut order = String::new();
        f.by_ref().take(16).read_to_string(&mut order)?;
        if order.trim() != "little" {
            bail!(
                "byteorder {:?}: only little-endian files are read",
                order.trim()
            );
        }
    }
    let mut bytes = Vec::new();
    zip.entry(&pkl)?
        .expect("listed above")
        .take(MAX_PICKLE_BYTES + 1)
        .read_to_end(&mut bytes)
        .with_context(|| damaged(&pkl))?;
    if bytes.len() as u64 > MAX_PICKLE_BYTES {
        bail!("{pkl} is over {MAX_PICKLE_BYTES} bytes: not a state_dict");
    }
    let top = pickle::run(&bytes).with_context(|| format!("in {pkl}"))?;
    let entries = state_dict_entries(&top, 0)?;
    let mut storages: HashMap<String, Rc<Tensor>> = HashMap::new();
    let mut out = Vec::with_capacity(entries.len());
    for (name, t) in entries {
        let storage = match storages.get(&t.storage.key) {
            Some(s) => s.clone(),
            None => {
                let s = Rc::new(read_storage(&mut zip, prefix, &t.storage)?);
                storages.insert(t.storage.key.clone(), s.clone());
                s
            }
        };
        let tensor = t
            .view_of(&storage)
            .with_context(|| format!("tensor {name}"))?;
        out.push((name, tensor));
    }
    Ok(out)
}

/// The name -> tensor pairs of the unpickled top object: a state_dict, or a dict holding one
/// under `state_dict` / `model_state_dict` / `model` (common training-checkpoint layouts).
fn state_dict_entries(top: &Value, depth: usize) -> Result<Vec<(String, Rc<TensorRef>)>> {
    // A pickle can make a dict that holds itself; one level of nesting is all that is looked at.
    if depth > 1 {
        bail!("no state_dict found (a dict of tensors, or one under state_dict/model_state_dict/model)");
    }
    let Value::Dict(d) = top else {
        bail!(
            "the pickle holds {}, not a state_dict (a dict of tensors)",
            top.describe()
        );
    };
    let d = d.borrow();
    let all_tensors = d.iter().all(|(_, v)| matches!(v, Value::Tensor(_)));
    if !all_tensors {
        for (k, v) in d.iter() {
            if let (Value::Str(k), Value::Dict(_)) = (k, v) {
                if ["state_dict", "model_state_dict", "model"].contains(&k.as_str()) {
                    return state_dict_entries(v, depth + 1);
                }
            }
        }
    }
    let mut out = Vec::with_capacity(d.len());
    for (k, v) in d.iter() {
        match (k, v) {
            (Value::Str(k), Value::Tensor(t)) => out.push((k.clone(), t.clone())),
            (Value::Str(k), other) => bail!(
                "entry {k:?} is {}, not a tensor: not a state_dict",
                other.describe()
            ),
            (other, _) => bail!(
                "a key is {}, not a name: not a state_dict",
                other.describe()
            ),
        }
    }
    Ok(out)
}

fn read_storage(zip: &mut Archive, prefix: &str, s: &StorageRef) -> Result<Tensor> {
    let name = format!("{prefix}data/{}", s.key);
    let want = s
        .numel
        .checked_mul(s.dtype.elt_size())
        .ok_or_else(|| anyhow!("storage {}: {} elements is too many", s.key, s.numel))?;
    let mut f = zip
        .entry(&name)?
        .ok_or_else(|| anyhow!("storage {name} is missing"))?;
    if f.size() != want as u64 {
        bail!(
            "storage {name} holds {} bytes, {} {:?} elements need {want}",
            f.size(),
            s.numel,
            s.dtype.kind()
        );
    }
    let mut bytes = Vec::with_capacity(want);
    f.read_to_end(&mut bytes).with_context(|| damaged(&name))?;
    if bytes.len() != want {
        bail!("storage {name}: read {} of {want} bytes", bytes.len());
    }
    Ok(Tensor::f_from_data_size(
        &bytes,
        &[s.numel as i64],
        s.dtype.kind(),
    )?)
}

/// The entries of a torch.save archive by name, each read with its CRC-32 checked where one is
/// recorded. torch.save with `torch.utils.serialization.config.save.compute_crc32 = False`
/// records 0 for every entry and torch.load accepts that, so a stored (uncompressed) entry whose
/// CRC-32 is 0 is read unchecked, as its raw bytes.
struct Archive {
    zip: zip::ZipArchive<std::fs::File>,
    /// name -> (index, read unchecked)
    entries: HashMap<String, (usize, bool)>,
}

impl Archive {
    fn open(file: std::fs::File) -> Result<Archive> {
        let mut zip = zip::ZipArchive::new(file).context("not a readable zip archive")?;
        let mut entries = HashMap::with_capacity(zip.len());
        for i in 0..zip.len() {
            let e = zip.by_index_raw(i).context("not a readable zip archive")?;
            let unchecked = e.crc32() == 0 && e.compression() == zip::CompressionMethod::Stored;
            entries.insert(e.name().to_owned(), (i, unchecked));
        }
        Ok(Archive { zip, entries })
    }

    fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    fn entry(&mut self, name: &str) -> Result<Option<zip::read::ZipFile<'_>>> {
        let Some(&(i, unchecked)) = self.entries.get(name) else {
            return Ok(None);
        };
        let e = match unchecked {
            true => self.zip.by_index_raw(i),
            false => self.zip.by_index(i),
        };
        Ok(Some(e.with_context(|| format!("reading {name}"))?))
    }
}

/// The error context of an entry that does not read back whole (a CRC-32 mismatch, mostly).
fn damaged(entry: &str) -> String {
    format!("reading {entry}: the file is damaged (a cut-off download or copy?); copy it again")
}

/// Element types of `torch.<Name>Storage`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Dtype {
    F32,
    F64,
    F16,
    Bf16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl Dtype {
    pub(super) fn from_storage_name(name: &str) -> Option<Dtype> {
        Some(match name {
            "FloatStorage" => Dtype::F32,
            "DoubleStorage" => Dtype::F64,
            "HalfStorage" => Dtype::F16,
            "BFloat16Storage" => Dtype::Bf16,
            "LongStorage" => Dtype::I64,
            "IntStorage" => Dtype::I32,
            "ShortStorage" => Dtype::I16,
            "CharStorage" => Dtype::I8,
            "ByteStorage" => Dtype::U8,
            "BoolStorage" => Dtype::Bool,
            _ => return None,
        })
    }

    fn kind(self) -> Kind {
        match self {
            Dtype::F32 => Kind::Float,
            Dtype::F64 => Kind::Double,
            Dtype::F16 => Kind::Half,
            Dtype::Bf16 => Kind::BFloat16,
            Dtype::I64 => Kind::Int64,
            Dtype::I32 => Kind::Int,
            Dtype::I16 => Kind::Int16,
            Dtype::I8 => Kind::Int8,
            Dtype::U8 => Kind::Uint8,
            Dtype::Bool => Kind::Bool,
        }
    }

    fn elt_size(self) -> usize {
        self.kind().elt_size_in_bytes()
    }
}

#[derive(Debug)]
pub(super) struct StorageRef {
    pub(super) dtype: Dtype,
    pub(super) key: String,
    pub(super) numel: usize,
}

#[derive(Debug)]
pub(super) struct TensorRef {
    pub(super) storage: Rc<StorageRef>,
    pub(super) offset: i64,
    pub(super) size: Vec<i64>,
    pub(super) stride: Vec<i64>,
}

impl TensorRef {
    /// Copies this view out of its storage after checking that it stays inside it.
    fn view_of(&self, storage: &Tensor) -> Result<Tensor> {
        let numel = self.storage.numel as i64;
        if self.size.len() != self.stride.len() {
            bail!(
                "{} sizes but {} strides",
                self.size.len(),
                self.stride.len()
            );
        }
        if self.offset < 0 || self.size.iter().chain(&self.stride).any(|&v| v < 0) {
            bail!("negative offset, size or stride");
        }
        let empty = self.size.contains(&0);
        if !empty {
            let mut last = self.offset;
            for (&n, &s) in self.size.iter().zip(&self.stride) {
                last = (n - 1)
                    .checked_mul(s)
                    .and_then(|x| last.checked_add(x))
                    .ok_or_else(|| anyhow!("sizes and strides overflow"))?;
            }
            if last >= numel {
                bail!(
                    "size {:?} stride {:?} offset {} reach element {last} of a {numel}-element storage",
                    self.size,
                    self.stride,
                    self.offset
                );
            }
        }
        Ok(storage
            .as_strided(&self.size[..], &self.stride[..], self.offset)
            .contiguous()
            .copy())
    }
}
