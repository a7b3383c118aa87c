//! Reading any label file wrizz writes, and the merged-labels file format.
//!
//! A labels file (`kind: "wrizz-labels"`, schema 1) is what `wrizz merge` and `wrizz import`
//! write: a JSON object whose `labels` array holds `PairLabel`s sorted by (pair, annotator,
//! answer, time), one per line so diffs stay readable:
//!
//! ```text
//! {"schema":1,"kind":"wrizz-labels","labels":[
//! {"pair":"…","kind":"intra","a":{…},"b":{…},"answer":1,"annotator":"ann","time":"…","shown_ms":830},
//! …
//! ]}
//! ```
//!
//! `load_label_files` takes shards (`*.jsonl`), directories of shards (searched recursively)
//! and labels files, and gives each source's effective labels (retractions applied per shard).

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Deserialize;
use std::path::{Path, PathBuf};

use super::format::{PairLabel, SCHEMA_VERSION};
use super::io;
use super::shard::{self, SHARD_EXTENSION};

/// The `kind` field of a labels file.
pub const LABELS_KIND: &str = "wrizz-labels";

/// Which kind of file a source was.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SourceKind {
    Shard,
    LabelsFile,
}

/// One file's effective labels.
#[derive(Debug, Clone)]
pub struct LabelSource {
    pub path: PathBuf,
    pub kind: SourceKind,
    pub labels: Vec<PairLabel>,
    /// Non-fatal findings, each "file:line: what" (torn last lines, empty retractions).
    pub warnings: Vec<String>,
}

/// Reads shards, directories of shards and labels files, in parallel. Any unreadable or
/// malformed file is an error naming it (and the line). Sources come back in a stable order:
/// the arguments in order, a directory's shards sorted by path.
pub fn load_label_files<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<LabelSource>> {
    let mut files = Vec::new();
    for p in paths {
        let p = p.as_ref();
        if p.is_dir() {
            let shards = shard::list_shards(p)?;
            files.extend(shards);
        } else if p.exists() {
            files.push(p.to_path_buf());
        } else {
            bail!("{}: no such file or directory", p.display());
        }
    }
    files.par_iter().map(|p| load_one(p)).collect()
}

/// All effective labels of `load_label_files`, concatenated (no dedup: see `merge` for that).
pub fn load_labels<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<PairLabel>> {
    Ok(load_label_files(paths)?
        .into_iter()
        .flat_map(|s| s.labels)
        .collect())
}

fn load_one(path: &Path) -> Result<LabelSource> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some(SHARD_EXTENSION) => {
            let mut s = shard::read_shard(path)?;
            let warnings = std::mem::take(&mut s.warnings);
            Ok(LabelSource {
                path: path.to_path_buf(),
                kind: SourceKind::Shard,
                labels: s.into_effective_labels(),
                warnings,
            })
        }
        Some("csv") => bail!(
            "{}: a CSV file; convert it first with `wrizz import {} -o labels.json`",
            path.display(),
            path.display()
        ),
        _ => Ok(LabelSource {
            path: path.to_path_buf(),
            kind: SourceKind::LabelsFile,
            labels: read_labels_file(path)?,
            warnings: Vec::new(),
        }),
    }
}

#[derive(Deserialize)]
struct LabelsFileIn {
    schema: u32,
    kind: String,
    labels: Vec<PairLabel>,
}

/// Reads and validates a labels file. Errors name the file, and the line or label.
pub fn read_labels_file(path: &Path) -> Result<Vec<PairLabel>> {
    let bytes = io::read_named(path)?;
    parse_labels_file(path, &bytes)
}

/// `read_labels_file` on bytes in memory (`path` is for messages).
pub fn parse_labels_file(path: &Path, bytes: &[u8]) -> Result<Vec<PairLabel>> {
    let file: LabelsFileIn = match serde_json::from_slice(bytes) {
        Ok(f) => f,
        Err(e) => {
            check_kind(path, bytes)?;
            bail!("{}", io::json_error(path, &e));
        }
    };
    if file.schema != SCHEMA_VERSION || file.kind != LABELS_KIND {
        check_kind(path, bytes)?;
    }
    for (i, l) in file.labels.iter().enumerate() {
        l.validate().map_err(|e| {
            anyhow::anyhow!(
                "{}: label {} (pair {}{}): {e}",
                path.display(),
                i + 1,
                l.pair,
                line_hint(i)
            )
        })?;
    }
    Ok(file.labels)
}

// Files wrizz writes have label i on line i + 2; say so, it is usually right.
fn line_hint(i: usize) -> String {
    format!(", line {} if written by wrizz", i + 2)
}

fn check_kind(path: &Path, bytes: &[u8]) -> Result<()> {
    // A plan given where labels were expected deserves its own message.
    #[derive(Deserialize)]
    struct Kind {
        kind: Option<serde_json::Value>,
    }
    let kind = serde_json::from_slice::<Kind>(bytes)
        .ok()
        .and_then(|k| k.kind);
    if kind.as_ref().and_then(|k| k.as_str()) == Some(super::plan::PLAN_KIND) {
        bail!(
            "{}: this is a plan (pairs to label), not a labels file",
            path.display()
        );
    }
    super::plan::check_header(path, bytes, LABELS_KIND)
}

/// The bytes of a labels file holding `labels` in the given order (callers sort them).
pub fn encode_labels_file(labels: &[PairLabel]) -> Vec<u8> {
    // Chunks are encoded in parallel, then joined: serialization is a third of a big merge.
    let chunks: Vec<Vec<u8>> = labels
        .par_chunks(8192)
        .map(|chunk| {
            let mut out = Vec::with_capacity(chunk.len() * 400);
            for l in chunk {
                serde_json::to_writer(&mut out, l).expect("labels always serialize");
                out.extend_from_slice(b",\n");
            }
            out
        })
        .collect();
    let header = format!("{{\"schema\":{SCHEMA_VERSION},\"kind\":\"{LABELS_KIND}\",\"labels\":[\n");
    let mut out = Vec::with_capacity(header.len() + chunks.iter().map(Vec::len).sum::<usize>() + 4);
    out.extend_from_slice(header.as_bytes());
    for c in &chunks {
        out.extend_from_slice(c);
    }
    // The last label has no comma after it.
    if !labels.is_empty() {
        out.truncate(out.len() - 2);
        out.push(b'\n');
    }
    out.extend_from_slice(b"]}\n");
    out
}

/// Writes a labels file atomically.
pub fn write_labels_file(path: &Path, labels: &[PairLabel]) -> Result<()> {
    io::write_atomic(path, &encode_labels_file(labels))
        .with_context(|| format!("writing labels to {}", path.display()))
}
