//! Small file helpers shared by every label file writer: atomic replace and named reads.

use anyhow::{Context, Result};
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically: a temp file in the same directory, fsync, rename, fsync
/// of the directory. A reader sees the old file or the new one, never a half-written one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_parts(path, &[bytes])
}

/// As `write_atomic`, the file being `parts` one after another.
pub fn write_atomic_parts<B: AsRef<[u8]>>(path: &Path, parts: &[B]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let tmp = tempfile::Builder::new()
        .prefix(".wrizz-")
        .suffix(".tmp")
        .tempfile_in(dir)
        .with_context(|| format!("creating a temp file in {}", dir.display()))?;
    let mut buffered = std::io::BufWriter::with_capacity(1 << 20, tmp.as_file());
    parts
        .iter()
        .try_for_each(|p| buffered.write_all(p.as_ref()))
        .and_then(|_| buffered.flush())
        .and_then(|_| {
            drop(buffered);
            tmp.as_file().sync_all()
        })
        .with_context(|| format!("writing {}", tmp.path().display()))?;
    tmp.persist(path)
        .map_err(|e| e.error)
        .with_context(|| format!("replacing {}", path.display()))?;
    sync_dir(dir);
    Ok(())
}

/// Makes a rename or create in `dir` durable. Best effort: some file systems refuse to fsync a
/// directory, and the data itself is already synced.
pub fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Reads a whole file; the error names it.
pub fn read_named(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

/// "FILE: line L column C: what" for a serde_json error inside `path`.
pub fn json_error(path: &Path, e: &serde_json::Error) -> String {
    if e.line() > 0 {
        format!(
            "{}: line {} column {}: {}",
            path.display(),
            e.line(),
            e.column(),
            strip_position(&e.to_string())
        )
    } else {
        format!("{}: {}", path.display(), e)
    }
}

// serde_json appends " at line L column C"; we already put the position first.
fn strip_position(msg: &str) -> &str {
    match msg.rfind(" at line ") {
        Some(i) => &msg[..i],
        None => msg,
    }
}
