//! Writing a state_dict as `torch.save(model.state_dict(), path)` does, for `wrizz export-model`
//! (and the reader's tests): PyTorch loads it with `torch.load`, `weights_only=True` included,
//! since it names only what such a file names (an ordered dict, storage types and
//! `torch._utils._rebuild_tensor_v2`).

use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use tch::{Device, Kind, Tensor};

/// Where torch.save puts each storage: 64-byte boundaries, so `torch.load(..., mmap=True)` can
/// map them in place.
const STORAGE_ALIGNMENT: u16 = 64;

/// Pickle protocol 2 as Python's pickler writes it: every object memoized (BINPUT, LONG_BINPUT
/// past 255), repeated globals and strings fetched back (BINGET, LONG_BINGET), the smallest
/// int opcode, TUPLE1..3 for short tuples.
#[derive(Default)]
pub(super) struct Pickler {
    pub(super) out: Vec<u8>,
    memo: HashMap<String, u32>,
    next: u32,
}

impl Pickler {
    pub(super) fn put(&mut self) -> u32 {
        let k = self.next;
        self.next += 1;
        if k < 256 {
            self.out.extend_from_slice(&[b'q', k as u8]);
        } else {
            self.out.push(b'r');
            self.out.extend_from_slice(&k.to_le_bytes());
        }
        k
    }

    /// Fetches a memoized object by its identity key; false when not memoized yet.
    fn get(&mut self, key: &str) -> bool {
        let Some(&k) = self.memo.get(key) else {
            return false;
        };
        if k < 256 {
            self.out.extend_from_slice(&[b'h', k as u8]);
        } else {
            self.out.push(b'j');
            self.out.extend_from_slice(&k.to_le_bytes());
        }
        true
    }

    pub(super) fn global(&mut self, module: &str, name: &str) {
        let key = format!("global {module}.{name}");
        if !self.get(&key) {
            self.out.push(b'c');
            self.out
                .extend_from_slice(format!("{module}\n{name}\n").as_bytes());
            let k = self.put();
            self.memo.insert(key, k);
        }
    }

    /// An interned string (Python shares "storage", "cpu", ...): memoized and fetched back.
    pub(super) fn string(&mut self, s: &str) {
        let key = format!("str {s}");
        if !self.get(&key) {
            self.out.push(b'X');
            self.out.extend_from_slice(&(s.len() as u32).to_le_bytes());
            self.out.extend_from_slice(s.as_bytes());
            let k = self.put();
            self.memo.insert(key, k);
        }
    }

    /// A non-negative int below 2^31 (sizes, strides, offsets, element counts).
    pub(super) fn int(&mut self, v: i64) {
        match v {
            0..=255 => self.out.extend_from_slice(&[b'K', v as u8]),
            256..=65535 => {
                self.out.push(b'M');
                self.out.extend_from_slice(&(v as u16).to_le_bytes());
            }
            _ => {
                self.out.push(b'J');
                self.out.extend_from_slice(&(v as i32).to_le_bytes());
            }
        }
    }

    pub(super) fn int_tuple(&mut self, items: &[i64]) {
        match items.len() {
            0 => self.out.push(b')'),
            n @ 1..=3 => {
                for &v in items {
                    self.int(v);
                }
                self.out.push(0x84 + n as u8);
                self.put();
            }
            _ => {
                self.out.push(b'(');
                for &v in items {
                    self.int(v);
                }
                self.out.push(b't');
                self.put();
            }
        }
    }

    pub(super) fn empty_ordered_dict(&mut self) {
        self.global("collections", "OrderedDict");
        self.out.extend_from_slice(b")R");
        self.put();
    }
}

/// The storage class torch.save names for a tensor of `kind`.
fn storage_type(kind: Kind) -> Option<&'static str> {
    Some(match kind {
        Kind::Float => "FloatStorage",
        Kind::Double => "DoubleStorage",
        Kind::Half => "HalfStorage",
        Kind::BFloat16 => "BFloat16Storage",
        Kind::Int64 => "LongStorage",
        Kind::Int => "IntStorage",
        Kind::Bool => "BoolStorage",
        _ => return None,
    })
}

/// The archive's entries: `data.pkl` (an OrderedDict built by REDUCE, one `_rebuild_tensor_v2`
/// per tensor with a BINPERSID storage id, the `_metadata` BUILD), then each storage's bytes.
fn entries(tensors: &[(String, Tensor)]) -> Result<Vec<(String, Vec<u8>)>> {
    let mut p = Pickler::default();
    p.out.extend_from_slice(&[0x80, 2]);
    p.empty_ordered_dict();
    p.out.push(b'(');
    let mut storages = Vec::with_capacity(tensors.len());
    for (i, (name, t)) in tensors.iter().enumerate() {
        let Some(storage) = storage_type(t.kind()) else {
            bail!(
                "tensor {name}: torch.save files of {:?} are not written",
                t.kind()
            );
        };
        let t = t.to_device(Device::Cpu).contiguous();
        if t.numel() > i32::MAX as usize {
            bail!(
                "tensor {name}: {} elements is more than this writer takes",
                t.numel()
            );
        }
        p.string(name);
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.out.extend_from_slice(b"((");
        p.string("storage");
        p.global("torch", storage);
        p.string(&i.to_string());
        p.string("cpu");
        p.int(t.numel() as i64);
        p.out.push(b't');
        p.put();
        p.out.push(b'Q');
        p.int(0);
        p.int_tuple(&t.size());
        p.int_tuple(&t.stride());
        p.out.push(0x89);
        p.empty_ordered_dict();
        p.out.push(b't');
        p.put();
        p.out.push(b'R');
        p.put();
        let mut bytes = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
        t.copy_data_u8(&mut bytes, t.numel());
        storages.push(bytes);
    }
    p.out.push(b'u');
    // state: {'_metadata': OrderedDict()}
    p.out.push(b'}');
    p.put();
    p.string("_metadata");
    p.empty_ordered_dict();
    p.out.extend_from_slice(b"sb.");
    let mut entries: Vec<(String, Vec<u8>)> = vec![
        ("archive/data.pkl".into(), p.out),
        ("archive/byteorder".into(), b"little".to_vec()),
    ];
    for (i, b) in storages.into_iter().enumerate() {
        entries.push((format!("archive/data/{i}"), b));
    }
    entries.push(("archive/version".into(), b"3\n".to_vec()));
    Ok(entries)
}

/// Writes `tensors` to `path` as `torch.save(state_dict)` does, atomically (src/fsio.rs).
pub fn write_state_dict(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let entries = entries(tensors)?;
    crate::fsio::write_atomic_with(path, |tmp| {
        write_zip(tmp, &entries).with_context(|| format!("writing {}", tmp.display()))
    })
}

/// A zip of stored (uncompressed) entries, each one's data on a 64-byte boundary.
pub(super) fn write_zip(path: &Path, entries: &[(String, Vec<u8>)]) -> Result<()> {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path)?);
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, bytes) in entries {
        z.start_file_aligned(name.as_str(), opts, STORAGE_ALIGNMENT)?;
        z.write_all(bytes)?;
    }
    z.finish()?.sync_all()?;
    Ok(())
}
