//! Label shards: one append-only JSON Lines file per labeling session, written by one process.
//!
//! Line encoding (schema 1, one JSON object per line, `\n`-terminated):
//!
//! ```text
//! {"schema":1,"op":"label","pair":"…","kind":"intra","a":{…},"b":{…},"answer":1,"annotator":"ann","time":"…","shown_ms":830}
//! {"schema":1,"op":"retract","pair":"…","annotator":"ann","time":"…"}
//! ```
//!
//! A label line carries every field of `PairLabel`; a retract line those of `Retraction`.
//! Within one shard the effective label of a (pair, annotator) is the latest label line not
//! retracted; a retraction withdraws the latest effective one (so undo, undo walks back).
//!
//! Durability: `ShardWriter::append` returns only after the line is written and fsynced, so an
//! acknowledged label survives a crash. A crash mid-write leaves at most a torn last line with
//! no newline; readers skip it with a warning. Each writer creates its own new file
//! (`create_new`), so no two processes ever write one shard.

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::format::{PairId, PairLabel, Record};

mod line;

pub use line::{decode_record, encode_record, validate_record};

/// File extension of shards.
pub const SHARD_EXTENSION: &str = "jsonl";

/// Appends records to a shard file this process created and no one else writes.
#[derive(Debug)]
pub struct ShardWriter {
    path: PathBuf,
    file: File,
    annotator: String,
    /// Bytes acknowledged so far; a failed write is cut back to this.
    len: u64,
}

impl ShardWriter {
    /// Creates a new shard in `dir` (made if missing) named
    /// `<annotator>-<UTC yyyymmddThhmmss>Z-<pid>-<random>.jsonl`, opened with `create_new` so it
    /// can never be a file another process has.
    pub fn create(dir: &Path, annotator: &str) -> Result<ShardWriter> {
        if annotator.trim().is_empty() {
            bail!("the annotator name is empty; pass one (e.g. --annotator alice)");
        }
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create shard directory {}", dir.display()))?;
        let stamp = {
            let fmt =
                time::macros::format_description!("[year][month][day]T[hour][minute][second]Z");
            time::OffsetDateTime::now_utc()
                .format(&fmt)
                .expect("formatting a UTC time cannot fail")
        };
        let safe: String = annotator
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        let pid = std::process::id();
        for _ in 0..16 {
            let tag: u32 = rand::random();
            let path = dir.join(format!("{safe}-{stamp}-{pid}-{tag:08x}.{SHARD_EXTENSION}"));
            // Mode 0666 before the umask (std's default), like every file wrizz writes.
            match std::fs::OpenOptions::new()
                .append(true)
                .create_new(true)
                .open(&path)
            {
                Ok(file) => {
                    crate::fsio::sync_dir(dir);
                    return Ok(ShardWriter {
                        path,
                        file,
                        annotator: annotator.to_string(),
                        len: 0,
                    });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => {
                    return Err(e)
                        .with_context(|| format!("cannot create shard {}", path.display()))
                }
            }
        }
        bail!("cannot find a free shard name in {}", dir.display())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn annotator(&self) -> &str {
        &self.annotator
    }

    /// Validates the record, writes its line and fsyncs. When this returns Ok the record is
    /// durable ("acknowledged"). The record's annotator must be the writer's.
    pub fn append(&mut self, record: &Record) -> Result<()> {
        let who = match record {
            Record::Label(l) => &l.annotator,
            Record::Retract(r) => &r.annotator,
        };
        if *who != self.annotator {
            bail!(
                "record by annotator {who:?} cannot go into {}'s shard {}",
                self.annotator,
                self.path.display()
            );
        }
        validate_record(record)
            .with_context(|| format!("not appending to {}", self.path.display()))?;
        let line = encode_record(record);
        let written = self
            .file
            .write_all(&line)
            .and_then(|_| self.file.sync_data());
        if let Err(e) = written {
            // Cut a partial line away so the shard stays well-formed for later appends.
            let _ = self.file.set_len(self.len);
            return Err(e).with_context(|| format!("cannot append to {}", self.path.display()));
        }
        self.len += line.len() as u64;
        Ok(())
    }
}

/// A shard as read: its valid records in order, with their 1-based line numbers, and warnings
/// (a torn last line, retractions with nothing to retract).
#[derive(Debug, Clone, Default)]
pub struct ShardContents {
    pub path: PathBuf,
    pub records: Vec<Record>,
    pub line_numbers: Vec<usize>,
    pub warnings: Vec<String>,
}

impl ShardContents {
    /// The labels in effect after retractions (see `apply_retractions`).
    pub fn effective_labels(&self) -> Vec<PairLabel> {
        apply_retractions(self.records.iter().cloned()).0
    }

    /// As `effective_labels`, consuming the records (no copies).
    pub fn into_effective_labels(self) -> Vec<PairLabel> {
        apply_retractions(self.records).0
    }

    /// The effective labels and the labels the shard no longer has in effect (retracted, or
    /// superseded by a later answer of the same annotator): a merge leaves the latter out of
    /// labels files that copied them before the shard changed.
    pub fn into_effective_and_withdrawn(self) -> (Vec<PairLabel>, Vec<PairLabel>) {
        let (keep, _) = effective_indices(&self.records);
        let mut effective = Vec::with_capacity(self.records.len());
        let mut withdrawn = Vec::new();
        for (r, k) in self.records.into_iter().zip(keep) {
            if let Record::Label(l) = r {
                if k {
                    effective.push(l);
                } else {
                    withdrawn.push(l);
                }
            }
        }
        (effective, withdrawn)
    }
}

/// Reads one shard. Blank lines are ignored. A torn last line (no trailing newline and not
/// parseable, what a crash mid-append leaves) is skipped with a warning "file:line"; any other
/// bad line is an error naming file:line and the reason.
pub fn read_shard(path: &Path) -> Result<ShardContents> {
    let bytes = crate::fsio::read_named(path)?;
    parse_shard(path, &bytes)
}

/// `read_shard` on bytes already in memory (`path` is for messages).
pub fn parse_shard(path: &Path, bytes: &[u8]) -> Result<ShardContents> {
    parse_lines(path, bytes, None)
}

/// `bytes` without a UTF-8 byte order mark at the start (editors on Windows add one).
pub fn strip_bom(bytes: &[u8]) -> &[u8] {
    bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes)
}

/// Reads a shard and reports every bad line ("file:line: why"), not just the first: what
/// `wrizz validate` shows. The contents hold the good records.
pub fn check_shard(path: &Path) -> Result<(ShardContents, Vec<String>)> {
    let bytes = crate::fsio::read_named(path)?;
    let mut errors = Vec::new();
    let contents = parse_lines(path, &bytes, Some(&mut errors))?;
    Ok((contents, errors))
}

// With `errors`, bad lines are collected there; without, the first one is the error.
fn parse_lines(
    path: &Path,
    bytes: &[u8],
    mut errors: Option<&mut Vec<String>>,
) -> Result<ShardContents> {
    let bytes = strip_bom(bytes);
    let mut out = ShardContents {
        path: path.to_path_buf(),
        // Label lines are ~350 bytes; a close guess avoids regrowing big vectors.
        records: Vec::with_capacity(bytes.len() / 300 + 1),
        line_numbers: Vec::with_capacity(bytes.len() / 300 + 1),
        warnings: Vec::new(),
    };
    let mut start = 0usize;
    let mut line_no = 0usize;
    while start < bytes.len() {
        line_no += 1;
        let (line, terminated, next) = match memchr::memchr(b'\n', &bytes[start..]) {
            Some(i) => (&bytes[start..start + i], true, start + i + 1),
            None => (&bytes[start..], false, bytes.len()),
        };
        start = next;
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        match decode_record(line) {
            Ok(r) => {
                out.records.push(r);
                out.line_numbers.push(line_no);
            }
            Err(_) if !terminated => out.warnings.push(format!(
                "{}:{line_no}: torn last line (a write interrupted by a crash); skipped",
                path.display()
            )),
            Err(_) if line_no == 1 && super::files::starts_as_labels_file(bytes) => bail!(
                "{}: a labels file (as `wrizz merge` and `wrizz import` write), where a shard was expected; give it a .json name, and keep it out of shard directories",
                path.display()
            ),
            Err(why) => {
                let msg = format!("{}:{line_no}: {why}", path.display());
                match errors.as_deref_mut() {
                    Some(all) => all.push(msg),
                    None => bail!(msg),
                }
            }
        }
    }
    // Only undo can leave a retraction unmatched; most shards have none, skip the pass then.
    let unmatched = if out.records.iter().any(|r| matches!(r, Record::Retract(_))) {
        effective_indices(&out.records).1
    } else {
        Vec::new()
    };
    for line in unmatched.into_iter().map(|i| out.line_numbers[i]) {
        out.warnings.push(format!(
            "{}:{line}: retraction of a pair with no label to retract; ignored",
            path.display()
        ));
    }
    Ok(out)
}

/// Effective labels of one shard's records, in the order they were written: per
/// (pair, annotator) the latest label not retracted. Also returns how many retractions had no
/// label to retract (they are ignored).
pub fn apply_retractions(records: impl IntoIterator<Item = Record>) -> (Vec<PairLabel>, usize) {
    let records: Vec<Record> = records.into_iter().collect();
    let (keep, unmatched) = effective_indices(&records);
    let labels = records
        .into_iter()
        .zip(keep)
        .filter_map(|(r, k)| match r {
            Record::Label(l) if k => Some(l),
            _ => None,
        })
        .collect();
    (labels, unmatched.len())
}

/// A quick non-cryptographic hasher (FxHash's multiply-rotate) for keys no one picks to
/// collide: SipHash showed up in merge profiles.
#[derive(Clone, Copy, Default)]
struct FastHash;

impl std::hash::BuildHasher for FastHash {
    type Hasher = FxHasher;
    fn build_hasher(&self) -> FxHasher {
        FxHasher(0)
    }
}

struct FxHasher(u64);

impl std::hash::Hasher for FxHasher {
    fn write(&mut self, bytes: &[u8]) {
        const K: u64 = 0x517c_c1b7_2722_0a95;
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            let v = u64::from_le_bytes(c.try_into().expect("8 bytes"));
            self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(K);
        }
        for &b in chunks.remainder() {
            self.0 = (self.0.rotate_left(5) ^ b as u64).wrapping_mul(K);
        }
    }
    fn write_u8(&mut self, v: u8) {
        self.write(&[v]);
    }
    fn write_usize(&mut self, v: usize) {
        self.write(&v.to_le_bytes());
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

/// Which records are effective labels, and the indices of retractions with nothing to retract.
fn effective_indices(records: &[Record]) -> (Vec<bool>, Vec<usize>) {
    // Per (pair, annotator) a stack of label indices, kept as a linked list through `below`
    // so that a key costs no allocation of its own (shards can hold a million labels).
    const NONE: usize = usize::MAX;
    let mut below = vec![NONE; records.len()];
    // A repeat answer has a stack of its own: it does not supersede the first answer.
    let mut top: HashMap<(&str, &str, bool), usize, FastHash> =
        HashMap::with_capacity_and_hasher(records.len(), FastHash);
    let mut unmatched = Vec::new();
    for (i, record) in records.iter().enumerate() {
        match record {
            Record::Label(l) => {
                let t = top
                    .entry((&l.pair.0, &l.annotator, l.repeat))
                    .or_insert(NONE);
                below[i] = std::mem::replace(t, i);
            }
            Record::Retract(r) => {
                // The latest label of the pair and annotator of the answer it names (first or
                // repeat); of either when it names none (shards from before the field).
                let key = |repeat| (r.pair.0.as_str(), r.annotator.as_str(), repeat);
                let latest = |repeat| top.get(&key(repeat)).copied().filter(|&t| t != NONE);
                let target = match r.repeat {
                    Some(repeat) => latest(repeat),
                    None => latest(false).max(latest(true)),
                };
                match target {
                    Some(t) => {
                        let repeat = matches!(&records[t], Record::Label(l) if l.repeat);
                        top.insert(key(repeat), below[t]);
                    }
                    None => unmatched.push(i),
                }
            }
        }
    }
    // Only the top of each stack is in effect; retracted ones were popped, the rest superseded.
    let mut keep = vec![false; records.len()];
    for &t in top.values() {
        if t != NONE {
            keep[t] = true;
        }
    }
    (keep, unmatched)
}

/// The shard files in `dir` and its subdirectories (`*.jsonl`), sorted.
pub fn list_shards(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    // Hidden folders are not walked: the labeler's `.claims/` holds thousands of names and no
    // shard.
    let walk = walkdir::WalkDir::new(dir)
        .follow_links(true)
        .into_iter()
        .filter_entry(|e| e.depth() == 0 || !e.file_name().to_string_lossy().starts_with('.'));
    for entry in walk {
        let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
        let p = entry.path();
        if entry.file_type().is_file()
            && p.extension().and_then(|e| e.to_str()) == Some(SHARD_EXTENSION)
        {
            found.push(p.to_path_buf());
        }
    }
    found.sort();
    Ok(found)
}

/// Reads every shard under `dir` (in parallel). A missing directory holds no shards.
pub fn read_shard_dir(dir: &Path) -> Result<Vec<ShardContents>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    list_shards(dir)?
        .par_iter()
        .map(|p| read_shard(p))
        .collect()
}

/// The pairs that already have an effective label (any answer, skip included) in the shards
/// under `dir`, by `annotator` or by anyone when `None`. What a labeler resumes from.
pub fn done_pairs(
    dir: &Path,
    annotator: Option<&str>,
) -> Result<std::collections::HashSet<PairId>> {
    let mut done = std::collections::HashSet::new();
    for shard in read_shard_dir(dir)? {
        for l in shard.into_effective_labels() {
            if annotator.is_none_or(|a| a == l.annotator) {
                done.insert(l.pair);
            }
        }
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind, Point, Retraction};

    pub(crate) fn label(pair_x: u32, t: i8, annotator: &str) -> PairLabel {
        let ep = |x: u32| Endpoint {
            image: "a.png".into(),
            x,
            y: 3,
            w: 100,
            h: 50,
            fp: "sha256:00".into(),
        };
        PairLabel {
            pair: PairId::of("a.png", Point::new(pair_x, 3), "a.png", Point::new(99, 3)),
            kind: PairKind::Intra,
            a: ep(pair_x),
            b: ep(99),
            answer: Answer::Ordinal(Ordinal::from_t(t).unwrap()),
            annotator: annotator.into(),
            time: "2026-12-13T06:00:00.000Z".into(),
            shown_ms: 500,
            repeat: false,
        }
    }

    fn retract(l: &PairLabel) -> Record {
        Record::Retract(Retraction {
            pair: l.pair.clone(),
            annotator: l.annotator.clone(),
            time: "2026-12-13T06:00:01.000Z".into(),
            repeat: None,
        })
    }

    #[test]
    fn write_then_read_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = ShardWriter::create(dir.path(), "ann").unwrap();
        let recs = vec![
            Record::Label(label(1, 1, "ann")),
            Record::Label(label(2, -1, "ann")),
            retract(&label(2, -1, "ann")),
        ];
        for r in &recs {
            w.append(r).unwrap();
        }
        let name = w.path().file_name().unwrap().to_str().unwrap().to_string();
        assert!(
            name.starts_with("ann-") && name.ends_with(".jsonl"),
            "{name}"
        );
        let read = read_shard(w.path()).unwrap();
        assert_eq!(read.records, recs);
        assert_eq!(read.line_numbers, vec![1, 2, 3]);
        assert!(read.warnings.is_empty());
        assert_eq!(read.effective_labels(), vec![label(1, 1, "ann")]);
        let text = std::fs::read_to_string(w.path()).unwrap();
        assert!(
            text.lines().all(|l| l.starts_with("{\"schema\":1,\"op\":")),
            "{text}"
        );
    }

    #[test]
    fn two_writers_never_share_a_file() {
        let dir = tempfile::tempdir().unwrap();
        let a = ShardWriter::create(dir.path(), "ann").unwrap();
        let b = ShardWriter::create(dir.path(), "ann").unwrap();
        assert_ne!(a.path(), b.path());
    }

    #[test]
    fn writer_refuses_other_annotators_and_invalid_records() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = ShardWriter::create(dir.path(), "ann").unwrap();
        assert!(w.append(&Record::Label(label(1, 1, "bob"))).is_err());
        let mut bad = label(1, 1, "ann");
        bad.a.x = 500;
        assert!(w.append(&Record::Label(bad)).is_err());
        assert_eq!(std::fs::read(w.path()).unwrap().len(), 0);
        assert!(ShardWriter::create(dir.path(), " ").is_err());
    }

    #[test]
    fn torn_last_line_is_a_warning_other_bad_lines_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.jsonl");
        let good = encode_record(&Record::Label(label(1, 0, "ann")));
        let mut bytes = good.clone();
        bytes.extend_from_slice(&good[..good.len() / 2]);
        std::fs::write(&p, &bytes).unwrap();
        let read = read_shard(&p).unwrap();
        assert_eq!(read.records.len(), 1);
        assert_eq!(read.warnings.len(), 1);
        assert!(
            read.warnings[0].contains("s.jsonl:2"),
            "{:?}",
            read.warnings
        );

        // The same torn bytes followed by a newline are a corrupt line, not a crash artefact.
        bytes.push(b'\n');
        bytes.extend_from_slice(&good);
        std::fs::write(&p, &bytes).unwrap();
        let e = read_shard(&p).unwrap_err().to_string();
        assert!(e.contains("s.jsonl:2"), "{e}");
    }

    #[test]
    fn invalid_records_name_file_line_and_reason() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.jsonl");
        let good = String::from_utf8(encode_record(&Record::Label(label(1, 1, "ann")))).unwrap();
        let cases = [
            (
                good.replace("\"answer\":1", "\"answer\":2"),
                "t must be -1, 0 or 1",
            ),
            (good.replace("\"x\":1,", "\"x\":100,"), "outside"),
            (
                good.replace("2026-12-13T06:00:00.000Z", "yesterday"),
                "time \"yesterday\" is not an RFC 3339 time",
            ),
            (good.replace("\"schema\":1", "\"schema\":9"), "schema 9"),
            (good.replace("\"schema\":1,", ""), "schema"),
            ("not json\n".to_string(), "expected"),
        ];
        for (line, why) in cases {
            std::fs::write(&p, format!("{good}{line}")).unwrap();
            let e = read_shard(&p).unwrap_err().to_string();
            assert!(
                e.contains("s.jsonl:2:") && e.contains(why),
                "{e} (wanted {why})"
            );
        }
    }

    #[test]
    fn a_byte_order_mark_is_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.jsonl");
        let mut bytes = b"\xEF\xBB\xBF".to_vec();
        bytes.extend(encode_record(&Record::Label(label(1, 1, "ann"))));
        std::fs::write(&p, &bytes).unwrap();
        let read = read_shard(&p).unwrap();
        assert_eq!(read.effective_labels(), vec![label(1, 1, "ann")]);
        assert!(read.warnings.is_empty());
        // A labels file too.
        let json = dir.path().join("m.json");
        let mut file = b"\xEF\xBB\xBF".to_vec();
        file.extend(crate::labels::files::encode_labels_file(&[label(
            1, 1, "ann",
        )]));
        std::fs::write(&json, &file).unwrap();
        assert_eq!(
            crate::labels::files::read_labels_file(&json).unwrap(),
            vec![label(1, 1, "ann")]
        );
    }

    #[test]
    fn a_retraction_naming_the_first_answer_leaves_the_repeat_answer() {
        let first = label(1, -1, "ann");
        let mut repeat = label(1, 1, "ann");
        repeat.repeat = true;
        let relabel = label(1, 0, "ann");
        let withdraw = |which: Option<bool>| {
            let Record::Retract(mut r) = retract(&first) else {
                unreachable!()
            };
            r.repeat = which;
            Record::Retract(r)
        };
        let recs = |which| {
            vec![
                Record::Label(first.clone()),
                Record::Label(repeat.clone()),
                withdraw(which),
                Record::Label(relabel.clone()),
            ]
        };
        let (eff, _) = apply_retractions(recs(Some(false)));
        assert_eq!(eff.len(), 2);
        assert!(eff.contains(&repeat) && eff.contains(&relabel));
        // Naming none (older shards): the latest of the two goes, the repeat here.
        let (eff, _) = apply_retractions(recs(None));
        assert!(!eff.contains(&repeat) && eff.contains(&relabel));
        // The field survives a shard line round trip, and is absent when unnamed.
        for which in [Some(false), Some(true), None] {
            let line = line::encode_record(&withdraw(which));
            assert_eq!(
                String::from_utf8_lossy(&line).contains("\"repeat\""),
                which.is_some()
            );
            let back = line::decode_record(&line[..line.len() - 1]).unwrap();
            assert_eq!(back, withdraw(which));
        }
    }

    #[test]
    fn retractions_walk_back_and_relabels_supersede() {
        let l1 = label(1, 1, "ann");
        let l1b = label(1, -1, "ann");
        let l2 = label(2, 0, "ann");
        let recs = vec![
            Record::Label(l1.clone()),
            Record::Label(l2.clone()),
            Record::Label(l1b.clone()),
            retract(&l1b),
        ];
        // Undoing the relabel brings the first answer back.
        let (eff, unmatched) = apply_retractions(recs.clone());
        assert_eq!(eff, vec![l1.clone(), l2.clone()]);
        assert_eq!(unmatched, 0);
        // Without the undo, the later answer wins.
        let (eff, _) = apply_retractions(recs[..3].to_vec());
        assert_eq!(eff, vec![l2.clone(), l1b]);
        // Retracting more than was labeled is counted, not an error.
        let mut more = recs.clone();
        more.push(retract(&l1));
        more.push(retract(&l1));
        let (eff, unmatched) = apply_retractions(more);
        assert_eq!(eff, vec![l2]);
        assert_eq!(unmatched, 1);
    }

    #[test]
    fn withdrawn_labels_are_the_retracted_and_the_superseded() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.jsonl");
        let l1 = label(1, 1, "ann");
        let l1b = PairLabel {
            time: "2026-12-13T06:00:05.000Z".into(),
            ..label(1, -1, "ann")
        };
        let l2 = label(2, 0, "ann");
        let l3 = label(3, 0, "ann");
        let recs = [
            Record::Label(l1.clone()),
            Record::Label(l2.clone()),
            Record::Label(l1b.clone()),
            Record::Label(l3.clone()),
            retract(&l3),
        ];
        let bytes: Vec<u8> = recs.iter().flat_map(encode_record).collect();
        std::fs::write(&p, &bytes).unwrap();
        let (effective, withdrawn) = read_shard(&p).unwrap().into_effective_and_withdrawn();
        assert_eq!(effective, vec![l2.clone(), l1b]);
        assert_eq!(withdrawn, vec![l1, l3]);
        // A shard of first answers only withdraws nothing.
        std::fs::write(&p, encode_record(&Record::Label(l2.clone()))).unwrap();
        let (effective, withdrawn) = read_shard(&p).unwrap().into_effective_and_withdrawn();
        assert_eq!((effective, withdrawn), (vec![l2], vec![]));
    }

    #[test]
    fn dir_reading_and_done_pairs() {
        let dir = tempfile::tempdir().unwrap();
        let mut a = ShardWriter::create(dir.path(), "ann").unwrap();
        let mut b = ShardWriter::create(&dir.path().join("sub"), "bob").unwrap();
        a.append(&Record::Label(label(1, 1, "ann"))).unwrap();
        a.append(&Record::Label(label(2, 1, "ann"))).unwrap();
        a.append(&retract(&label(2, 1, "ann"))).unwrap();
        b.append(&Record::Label(label(3, 1, "bob"))).unwrap();
        // Hidden folders (the labeler's .claims/) are not walked, even if a shard is there.
        let mut hidden = ShardWriter::create(&dir.path().join(".claims"), "eve").unwrap();
        hidden.append(&Record::Label(label(4, 1, "eve"))).unwrap();
        assert_eq!(read_shard_dir(dir.path()).unwrap().len(), 2);
        let ann = done_pairs(dir.path(), Some("ann")).unwrap();
        assert_eq!(ann.len(), 1);
        assert!(ann.contains(&label(1, 1, "ann").pair));
        assert_eq!(done_pairs(dir.path(), None).unwrap().len(), 2);
        assert!(done_pairs(&dir.path().join("none"), None)
            .unwrap()
            .is_empty());
    }
}
