//! Reading any label file wrizz writes, and the merged-labels file format.
//!
//! A labels file (`kind: "wrizz-labels"`, schema 1) is what `wrizz merge` and `wrizz import`
//! write: a JSON object whose `labels` array holds `PairLabel`s sorted by (pair, annotator,
//! answer, time), one per line so diffs stay readable, and, when a merge set any aside, a
//! `set_aside` array of the labels it read but did not keep (those its conflict policy dropped,
//! and repeat answers), so that merging the file again with new shards sees every vote:
//!
//! ```text
//! {"schema":1,"kind":"wrizz-labels","labels":[
//! {"pair":"…","kind":"intra","a":{…},"b":{…},"answer":1,"annotator":"ann","time":"…","shown_ms":830},
//! …
//! ],"set_aside":[
//! …
//! ]}
//! ```
//!
//! `load_label_files` takes shards (`*.jsonl`), directories of shards (searched recursively)
//! and labels files, and gives each source's effective labels (retractions applied per shard).
//! Training reads `labels` only.

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Deserialize;
use std::path::{Path, PathBuf};

use super::format::{PairLabel, SCHEMA_VERSION};
use super::io;
use super::shard::{self, SHARD_EXTENSION};

mod kind;

pub use kind::{check_output, sniff, sniff_bytes, FileKind};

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
    /// A labels file's `set_aside` labels (empty for a shard): votes to merge, not to train on.
    pub set_aside: Vec<PairLabel>,
    /// A shard's label lines no longer in effect (retracted or superseded within the shard):
    /// a merge leaves copies of them in labels files out.
    pub withdrawn: Vec<PairLabel>,
    /// Non-fatal findings, each "file:line: what" (torn last lines, empty retractions).
    pub warnings: Vec<String>,
}

/// Reads shards, directories of shards and labels files, in parallel. Any unreadable or
/// malformed file is an error naming it (and the line). Sources come back in a stable order:
/// the arguments in order, a directory's shards sorted by path.
pub fn load_label_files<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<LabelSource>> {
    let mut files = Vec::new();
    let mut empty_dirs = Vec::new();
    for p in paths {
        let p = p.as_ref();
        if p.is_dir() {
            let shards = shard::list_shards(p)?;
            if shards.is_empty() {
                empty_dirs.push(p.to_path_buf());
            }
            files.extend(shards);
        } else if p.exists() {
            files.push(p.to_path_buf());
        } else {
            bail!("{}: no such file or directory", p.display());
        }
    }
    let mut sources: Vec<LabelSource> = files
        .par_iter()
        .map(|p| load_one(p))
        .collect::<Result<_>>()?;
    // Said, not refused: a script merging a team's folder before anyone has labeled is fine, but
    // a wrong folder (the images, say) should not pass as "0 labels" without a word.
    sources.extend(empty_dirs.into_iter().map(|dir| LabelSource {
        warnings: vec![format!(
            "{}: no shards (*.jsonl) in this directory, so nothing was read from it",
            dir.display()
        )],
        path: dir,
        kind: SourceKind::Shard,
        labels: Vec::new(),
        set_aside: Vec::new(),
        withdrawn: Vec::new(),
    }));
    Ok(sources)
}

/// All effective labels of `load_label_files` to train on, concatenated (no dedup: see `merge`
/// for that). Repeat answers are left out: they check an annotator against themself and would
/// otherwise count a pair twice.
pub fn load_labels<P: AsRef<Path>>(paths: &[P]) -> Result<Vec<PairLabel>> {
    Ok(load_label_files(paths)?
        .into_iter()
        .flat_map(|s| s.labels)
        .filter(|l| !l.repeat)
        .collect())
}

/// Whether `bytes` begin as a labels file does: a first line that opens a JSON object naming
/// `LABELS_KIND`. No shard line does (a shard line's `kind` is `intra` or `cross`), so this
/// tells apart a labels file that was given a shard's `.jsonl` name.
pub fn starts_as_labels_file(bytes: &[u8]) -> bool {
    let bytes = shard::strip_bom(bytes);
    let first = bytes.split(|&b| b == b'\n').next().unwrap_or_default();
    let first = first.trim_ascii();
    first.starts_with(b"{")
        && memchr::memmem::find(first, format!("\"{LABELS_KIND}\"").as_bytes()).is_some()
}

/// `starts_as_labels_file` on the first bytes of the file at `path` (false if unreadable: the
/// caller's own read then reports why).
fn opens_as_labels_file(path: &Path) -> bool {
    use std::io::Read;
    let mut head = [0u8; 512];
    let Ok(mut f) = std::fs::File::open(path) else {
        return false;
    };
    let n = f.read(&mut head).unwrap_or(0);
    starts_as_labels_file(&head[..n])
}

fn is_shard_name(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case(SHARD_EXTENSION))
}

/// Whether a label file given by path is read as a shard: a `.jsonl` name that is not a labels
/// file under that name. Every reader of label files decides by this.
pub fn reads_as_shard(path: &Path) -> bool {
    is_shard_name(path) && !opens_as_labels_file(path)
}

/// Whether a labels file may be written at `path`: not under a shard's `.jsonl` name, and not
/// over a file of another kind. What `write_labels_file` checks; commands call it first too, to
/// refuse before any work.
pub fn check_labels_output(path: &Path) -> Result<()> {
    if is_shard_name(path) {
        // The name alone decides, so it is the command line that must change (exit status 2).
        crate::bail_usage!(
            "{}: .{SHARD_EXTENSION} names a label shard (one record per line), and a labels file is one JSON document; name it .json, e.g. {}",
            path.display(),
            path.with_extension("json").display()
        );
    }
    check_output(path, FileKind::Labels)
}

fn load_one(path: &Path) -> Result<LabelSource> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        _ if reads_as_shard(path) => {
            let mut s = shard::read_shard(path)?;
            let warnings = std::mem::take(&mut s.warnings);
            let (labels, withdrawn) = s.into_effective_and_withdrawn();
            Ok(LabelSource {
                path: path.to_path_buf(),
                kind: SourceKind::Shard,
                labels,
                set_aside: Vec::new(),
                withdrawn,
                warnings,
            })
        }
        Some("csv") => bail!(
            "{}: a CSV file; convert it first with `wrizz import {} -o labels.json`",
            path.display(),
            path.display()
        ),
        _ => {
            let file = read_labels_file_full(path)?;
            Ok(LabelSource {
                path: path.to_path_buf(),
                kind: SourceKind::LabelsFile,
                labels: file.labels,
                set_aside: file.set_aside,
                withdrawn: Vec::new(),
                warnings: Vec::new(),
            })
        }
    }
}

/// A labels file as read: the labels to train on, and those a merge set aside.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelsFile {
    pub labels: Vec<PairLabel>,
    pub set_aside: Vec<PairLabel>,
}

// (No serde flatten: it buffers the whole document.)
#[derive(Deserialize)]
struct LabelsFileIn {
    schema: u32,
    kind: String,
    labels: Vec<PairLabel>,
    #[serde(default)]
    set_aside: Vec<PairLabel>,
}

/// Reads and validates a labels file: its `labels`, the ones to train on. Errors name the file,
/// and the line or label.
pub fn read_labels_file(path: &Path) -> Result<Vec<PairLabel>> {
    Ok(read_labels_file_full(path)?.labels)
}

/// As `read_labels_file`, with the `set_aside` labels too.
pub fn read_labels_file_full(path: &Path) -> Result<LabelsFile> {
    let bytes = crate::fsio::read_named(path)?;
    parse_labels_file_full(path, &bytes)
}

/// `read_labels_file` on bytes in memory (`path` is for messages).
pub fn parse_labels_file(path: &Path, bytes: &[u8]) -> Result<Vec<PairLabel>> {
    Ok(parse_labels_file_full(path, bytes)?.labels)
}

/// `read_labels_file_full` on bytes in memory (`path` is for messages).
pub fn parse_labels_file_full(path: &Path, bytes: &[u8]) -> Result<LabelsFile> {
    let bytes = shard::strip_bom(bytes);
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
    let file = LabelsFile {
        labels: file.labels,
        set_aside: file.set_aside,
    };
    for (i, l) in file.labels.iter().enumerate() {
        l.validate().map_err(|e| {
            anyhow::anyhow!(
                "{}: label {} (pair {}{}): {e}",
                path.display(),
                i + 1,
                l.pair,
                line_hint(i + 2)
            )
        })?;
    }
    // The set-aside labels follow the labels and the line that opens their array.
    let first = file.labels.len() + 3;
    for (i, l) in file.set_aside.iter().enumerate() {
        l.validate().map_err(|e| {
            anyhow::anyhow!(
                "{}: set-aside label {} (pair {}{}): {e}",
                path.display(),
                i + 1,
                l.pair,
                line_hint(first + i)
            )
        })?;
    }
    Ok(file)
}

// Files wrizz writes have label i on line i + 2; say so, it is usually right.
fn line_hint(line: usize) -> String {
    format!(", line {line} if written by wrizz")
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
    encode_labels_file_parts(labels).concat()
}

/// A labels file as consecutive byte blocks (header, label chunks, footer), encoded in
/// parallel; written one after another they are the file. Serializing is a third of a big
/// merge, and joining the blocks would copy the whole file once more. The `set_aside` array is
/// written only when it has labels, so files without any keep their bytes.
pub fn encode_labels_file_parts(labels: &[PairLabel]) -> Vec<Vec<u8>> {
    encode_labels_file_parts_with(labels, &[])
}

/// As `encode_labels_file_parts`, with the labels a merge set aside.
pub fn encode_labels_file_parts_with(
    labels: &[PairLabel],
    set_aside: &[PairLabel],
) -> Vec<Vec<u8>> {
    let header = format!("{{\"schema\":{SCHEMA_VERSION},\"kind\":\"{LABELS_KIND}\",\"labels\":[\n");
    let mut parts = vec![header.into_bytes()];
    encode_array(&mut parts, labels);
    if !set_aside.is_empty() {
        parts.push(b"],\"set_aside\":[\n".to_vec());
        encode_array(&mut parts, set_aside);
    }
    parts.push(b"]}\n".to_vec());
    parts
}

// The labels one per line, comma-separated, as blocks encoded in parallel.
fn encode_array(parts: &mut Vec<Vec<u8>>, labels: &[PairLabel]) {
    let n = labels.len();
    parts.par_extend(labels.par_chunks(8192).enumerate().map(|(c, chunk)| {
        let mut out = Vec::with_capacity(chunk.len() * 400);
        for (i, l) in chunk.iter().enumerate() {
            encode_label(&mut out, l);
            // Every label but the last is followed by a comma.
            out.extend_from_slice(if c * 8192 + i + 1 < n { b",\n" } else { b"\n" });
        }
        out
    }));
}

/// Appends `l` as JSON, byte for byte what `serde_json::to_writer(out, l)` writes (a test checks
/// that), without serde's per-byte string escaping: serializing was a third of a big merge.
pub fn encode_label(out: &mut Vec<u8>, l: &PairLabel) {
    fn string(out: &mut Vec<u8>, s: &str) {
        // No early exit: a branch-free scan of these short strings vectorizes.
        let needs_escape = s.bytes().fold(false, |acc, b| {
            acc | (b < 0x20) | (b == b'"') | (b == b'\\')
        });
        if needs_escape {
            serde_json::to_writer(&mut *out, s).expect("strings always serialize");
        } else {
            out.push(b'"');
            out.extend_from_slice(s.as_bytes());
            out.push(b'"');
        }
    }
    fn number(out: &mut Vec<u8>, v: impl std::fmt::Display) {
        use std::io::Write;
        write!(out, "{v}").expect("writing to a Vec cannot fail");
    }
    fn endpoint(out: &mut Vec<u8>, e: &super::format::Endpoint) {
        out.extend_from_slice(b"{\"image\":");
        string(out, &e.image);
        out.extend_from_slice(b",\"x\":");
        number(out, e.x);
        out.extend_from_slice(b",\"y\":");
        number(out, e.y);
        out.extend_from_slice(b",\"w\":");
        number(out, e.w);
        out.extend_from_slice(b",\"h\":");
        number(out, e.h);
        out.extend_from_slice(b",\"fp\":");
        string(out, &e.fp);
        out.push(b'}');
    }
    out.extend_from_slice(b"{\"pair\":");
    string(out, &l.pair.0);
    out.extend_from_slice(b",\"kind\":");
    out.extend_from_slice(match l.kind {
        super::format::PairKind::Intra => b"\"intra\"",
        super::format::PairKind::Cross => b"\"cross\"",
    });
    out.extend_from_slice(b",\"a\":");
    endpoint(out, &l.a);
    out.extend_from_slice(b",\"b\":");
    endpoint(out, &l.b);
    out.extend_from_slice(b",\"answer\":");
    match l.answer {
        super::format::Answer::Ordinal(o) => number(out, o.t()),
        super::format::Answer::Skip => out.extend_from_slice(b"\"skip\""),
    }
    out.extend_from_slice(b",\"annotator\":");
    string(out, &l.annotator);
    out.extend_from_slice(b",\"time\":");
    string(out, &l.time);
    out.extend_from_slice(b",\"shown_ms\":");
    number(out, l.shown_ms);
    if l.repeat {
        // Only set-aside labels can be repeats; serde skips the field when false.
        out.extend_from_slice(b",\"repeat\":true");
    }
    out.push(b'}');
}

/// Writes a labels file atomically. A `.jsonl` name is refused: wrizz reads `.jsonl` files as
/// shards, one record per line, and a labels file is one JSON document. So is a path that holds
/// a file of another kind (`check_output`).
pub fn write_labels_file(path: &Path, labels: &[PairLabel]) -> Result<()> {
    write_labels_file_with(path, labels, &[])
}

/// As `write_labels_file`, with the labels a merge set aside (see the module docs).
pub fn write_labels_file_with(
    path: &Path,
    labels: &[PairLabel],
    set_aside: &[PairLabel],
) -> Result<()> {
    check_labels_output(path)?;
    crate::fsio::write_atomic_parts(path, &encode_labels_file_parts_with(labels, set_aside))
        .with_context(|| format!("writing labels to {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::{Answer, Endpoint, Ordinal, PairId, PairKind, Point, Record};

    #[test]
    fn hand_encoder_writes_exactly_what_serde_writes() {
        let ep = |image: &str, x: u32| Endpoint {
            image: image.into(),
            x,
            y: 4_000_000_000,
            w: u32::MAX,
            h: u32::MAX,
            fp: "sha256:0f".into(),
        };
        for (image, annotator, answer, kind, repeat) in [
            (
                "plain.png",
                "ann",
                Answer::Ordinal(Ordinal::AMore),
                PairKind::Intra,
                false,
            ),
            (
                "quo\"te\\back.png",
                "tab\there",
                Answer::Skip,
                PairKind::Cross,
                true,
            ),
            (
                "ünïcödé/ctrl\u{1}.png",
                "new\nline",
                Answer::Ordinal(Ordinal::BMore),
                PairKind::Cross,
                false,
            ),
        ] {
            let l = PairLabel {
                pair: PairId::of(image, Point::new(0, 1), image, Point::new(2, 3)),
                kind,
                a: ep(image, 0),
                b: ep("b.png", 12345),
                answer,
                annotator: annotator.into(),
                time: "2026-12-13T06:00:00.123Z".into(),
                shown_ms: u64::MAX,
                repeat,
            };
            let mut ours = Vec::new();
            encode_label(&mut ours, &l);
            assert_eq!(
                String::from_utf8(ours).unwrap(),
                serde_json::to_string(&l).unwrap()
            );
        }
    }

    #[test]
    fn labels_file_round_trips_and_rejects_plans_and_other_schemas() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.json");
        write_labels_file(&p, &[]).unwrap();
        assert!(read_labels_file(&p).unwrap().is_empty());
        std::fs::write(&p, br#"{"schema":1,"kind":"wrizz-plan","settings":{}}"#).unwrap();
        let e = read_labels_file(&p).unwrap_err().to_string();
        assert!(e.contains("m.json") && e.contains("is a plan"), "{e}");
        std::fs::write(
            &p,
            br#"{"schema":3,"kind":"wrizz-labels","labels":[{"x":1}]}"#,
        )
        .unwrap();
        let e = read_labels_file(&p).unwrap_err().to_string();
        assert!(e.contains("schema 3"), "{e}");
    }

    #[test]
    fn a_labels_file_named_like_a_shard_is_read_as_what_it_is() {
        let dir = tempfile::tempdir().unwrap();
        let label = sample_label();
        let json = dir.path().join("merged.json");
        write_labels_file(&json, std::slice::from_ref(&label)).unwrap();

        // Writing one under a shard's name is refused, naming the fix.
        let jsonl = dir.path().join("merged.jsonl");
        let e = write_labels_file(&jsonl, &[]).unwrap_err().to_string();
        assert!(
            e.contains("merged.jsonl") && e.ends_with("merged.json"),
            "{e}"
        );
        assert!(!jsonl.exists());

        // One that got such a name anyway (renamed, or from an older wrizz) still loads as a
        // labels file...
        std::fs::copy(&json, &jsonl).unwrap();
        let sources = load_label_files(&[&jsonl]).unwrap();
        assert_eq!(sources[0].kind, SourceKind::LabelsFile);
        assert_eq!(sources[0].labels, vec![label]);
        // ...and where only shards belong (the labeler's shard directory) it is named for what
        // it is, not reported as a bad shard line.
        let e = super::shard::read_shard(&jsonl).unwrap_err().to_string();
        assert!(
            e.contains("a labels file") && e.contains(".json name"),
            "{e}"
        );
        // A shard still reads as a shard.
        let mut w = super::shard::ShardWriter::create(dir.path(), "ann").unwrap();
        w.append(&Record::Label(sample_label())).unwrap();
        let shard = w.path().to_path_buf();
        drop(w);
        assert_eq!(
            load_label_files(&[&shard]).unwrap()[0].kind,
            SourceKind::Shard
        );
    }

    fn sample_label() -> PairLabel {
        let ep = |x: u32| Endpoint {
            image: "a.png".into(),
            x,
            y: 1,
            w: 8,
            h: 8,
            fp: "sha256:0f".into(),
        };
        PairLabel {
            pair: PairId::of("a.png", Point::new(0, 1), "a.png", Point::new(5, 1)),
            kind: PairKind::Intra,
            a: ep(0),
            b: ep(5),
            answer: Answer::Ordinal(Ordinal::AMore),
            annotator: "ann".into(),
            time: "2026-12-13T06:00:00.123Z".into(),
            shown_ms: 900,
            repeat: false,
        }
    }

    #[test]
    fn training_labels_leave_repeat_answers_out() {
        let dir = tempfile::tempdir().unwrap();
        let first = sample_label();
        let again = PairLabel {
            answer: Answer::Ordinal(Ordinal::Equal),
            time: "2026-12-13T06:01:00.123Z".into(),
            repeat: true,
            ..first.clone()
        };
        let mut w = super::shard::ShardWriter::create(dir.path(), "ann").unwrap();
        w.append(&Record::Label(first.clone())).unwrap();
        w.append(&Record::Label(again)).unwrap();
        drop(w);
        assert_eq!(load_labels(&[dir.path()]).unwrap(), vec![first]);
    }
}
