//! What an existing file holds, and the one rule every command that writes a label file keeps:
//! it never replaces a file of another kind (a plan, a labels file, a shard, a CSV, or a file
//! wrizz does not recognise). Replacing a file of the kind it writes stays allowed (`wrizz merge
//! -o` onto its own input, `wrizz plan -o` over the plan it extends).
//!
//! The kind is told from the first bytes, never from the name: a labels file named `.jsonl` is
//! still a labels file, a CSV named `.json` still a CSV.

use anyhow::{bail, Result};
use std::io::Read;
use std::path::Path;

use crate::labels::files::LABELS_KIND;
use crate::labels::plan::PLAN_KIND;

/// What a file holds (or what a command writes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// `kind: "wrizz-plan"`.
    Plan,
    /// `kind: "wrizz-labels"` (what merge, import, simulate and autolabel write).
    Labels,
    /// JSON Lines records with an `op` (what the labeler appends).
    Shard,
    /// Comma-separated text (the paper's reference CSV, or any other).
    Csv,
    /// A folder.
    Folder,
    /// Anything else that is not empty: other JSON, images, text.
    Other,
}

impl FileKind {
    /// "a plan (pairs to label)", for messages.
    pub fn describe(self) -> &'static str {
        match self {
            FileKind::Plan => "a plan (pairs to label)",
            FileKind::Labels => "a labels file",
            FileKind::Shard => "a label shard (an annotator's session)",
            FileKind::Csv => "a CSV file",
            FileKind::Folder => "a folder",
            FileKind::Other => "a file wrizz does not recognise",
        }
    }
}

/// How many bytes of a file `sniff` reads.
const HEAD: usize = 64 * 1024;

/// What the file at `path` holds; `None` when there is no such file or it is empty (only
/// whitespace). An unreadable file is an error naming it.
pub fn sniff(path: &Path) -> Result<Option<FileKind>> {
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(anyhow::Error::new(e).context(format!("cannot read {}", path.display())))
        }
    };
    if meta.is_dir() {
        return Ok(Some(FileKind::Folder));
    }
    let mut head = Vec::with_capacity(HEAD.min(meta.len() as usize));
    std::fs::File::open(path)
        .and_then(|f| f.take(HEAD as u64).read_to_end(&mut head))
        .map_err(|e| anyhow::Error::new(e).context(format!("cannot read {}", path.display())))?;
    Ok(sniff_bytes(&head))
}

/// `sniff` on the first bytes of a file (up to 64 KiB are enough).
pub fn sniff_bytes(head: &[u8]) -> Option<FileKind> {
    let head = head.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(head);
    let head = head.trim_ascii_start();
    if head.is_empty() {
        return None;
    }
    let first_line = head.split(|&b| b == b'\n').next().unwrap_or_default();
    if head[0] == b'{' {
        // A shard's first line is a whole record with an "op"; a labels file's first line
        // opens its object, and a plan is pretty-printed.
        #[derive(serde::Deserialize)]
        struct Line {
            op: Option<serde_json::Value>,
        }
        if serde_json::from_slice::<Line>(first_line).is_ok_and(|l| l.op.is_some()) {
            return Some(FileKind::Shard);
        }
        return Some(match top_kind(head) {
            Some(k) if k == PLAN_KIND => FileKind::Plan,
            Some(k) if k == LABELS_KIND => FileKind::Labels,
            _ => FileKind::Other,
        });
    }
    // Text whose first line has a comma; a head cut inside a character is still text.
    let text = match std::str::from_utf8(head) {
        Ok(_) => true,
        Err(e) => e.error_len().is_none(),
    };
    if text && first_line.contains(&b',') {
        return Some(FileKind::Csv);
    }
    Some(FileKind::Other)
}

// The string value of the first `"kind"` key: wrizz writes it before any array, so in its files
// the first is the top-level one.
fn top_kind(head: &[u8]) -> Option<&str> {
    let at = memchr::memmem::find(head, b"\"kind\"")?;
    let rest = head[at + 6..].trim_ascii_start().strip_prefix(b":")?;
    let rest = rest.trim_ascii_start().strip_prefix(b"\"")?;
    let end = memchr::memchr(b'"', rest)?;
    std::str::from_utf8(&rest[..end]).ok()
}

/// The rule: refuses to write `writes` at `path` when something else is there, naming the file,
/// what it holds and what to do. A missing or empty file, or one of the same kind, is fine.
pub fn check_output(path: &Path, writes: FileKind) -> Result<()> {
    match sniff(path)? {
        None => Ok(()),
        Some(held) if held == writes => Ok(()),
        Some(held) => bail!(
            "{} already holds {}, and this would replace it with {}; \
             give the output another name, or move {} away first if you mean to replace it",
            path.display(),
            held.describe(),
            writes.describe(),
            path.display()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_told_from_the_first_bytes() {
        let k = |b: &[u8]| sniff_bytes(b);
        assert_eq!(k(b""), None);
        assert_eq!(k(b" \n\t\n"), None);
        assert_eq!(
            k(b"{\n  \"schema\": 1,\n  \"kind\": \"wrizz-plan\",\n  \"settings\": {"),
            Some(FileKind::Plan)
        );
        assert_eq!(
            k(b"{\"schema\":1,\"kind\":\"wrizz-labels\",\"labels\":[\n{\"pair\":"),
            Some(FileKind::Labels)
        );
        // With a BOM too.
        assert_eq!(
            k(b"\xEF\xBB\xBF{\"schema\":1,\"kind\":\"wrizz-labels\",\"labels\":[\n]}\n"),
            Some(FileKind::Labels)
        );
        assert_eq!(
            k(b"{\"schema\":1,\"op\":\"label\",\"pair\":\"00\",\"kind\":\"intra\"}\n{\"sch"),
            Some(FileKind::Shard)
        );
        assert_eq!(
            k(b"imageA_name,imageB_name,width,height,labels\na.png,a.png,8,8,\"(0,1,1,0,2,2,1)\"\n"),
            Some(FileKind::Csv)
        );
        assert_eq!(k(b"{\"name\":\"rugd\",\"kind\":3}"), Some(FileKind::Other));
        assert_eq!(k(b"\x89PNG\r\n\x1a\n\0\0"), Some(FileKind::Other));
        assert_eq!(k(b"just some notes\n"), Some(FileKind::Other));
    }

    #[test]
    fn the_rule_refuses_another_kind_and_allows_the_same_or_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.csv");
        check_output(&p, FileKind::Labels).unwrap();
        std::fs::write(&p, "").unwrap();
        check_output(&p, FileKind::Labels).unwrap();
        std::fs::write(&p, "imageA_name,imageB_name,width,height,labels\n").unwrap();
        check_output(&p, FileKind::Csv).unwrap();
        let e = check_output(&p, FileKind::Labels).unwrap_err().to_string();
        assert!(
            e.contains("x.csv already holds a CSV file")
                && e.contains("replace it with a labels file")
                && e.contains("another name"),
            "{e}"
        );
        let e = check_output(dir.path(), FileKind::Plan)
            .unwrap_err()
            .to_string();
        assert!(e.contains("holds a folder"), "{e}");
    }
}
