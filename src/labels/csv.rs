//! The paper's reference CSV (`wrizz-csv`): one row per image couple with its three labels.
//!
//! ```text
//! imageA_name,imageB_name,width,height,labels
//! a.png,b.png,688,550,"(0,12,400,0,300,500,1);(1,40,410,1,600,520,0);(0,100,450,1,200,430,-1)"
//! ```
//!
//! `labels` is `;`-joined `(i,x,y,j,x,y,t)`: the first point is in image i, the second in
//! image j (0 = imageA, 1 = imageB), x, y in pixels of a width x height image, t as in wrizz
//! (1: the second point is more traversable). Import also takes `[..]` for `(..)`, a Python-like
//! list around the tuples, quoted or unquoted fields, fractional pixels (floored), and rows with
//! any number of tuples. A row whose two names are equal holds labels on that one image.
//!
//! What the CSV lacks, import fills in: annotator "import" (or `--annotator`), time "",
//! shown_ms 0, and fp "" (unknown; `wrizz validate` skips the fingerprint check of such labels)
//! unless the images are given, in which case their sizes are checked and fingerprints filled.

use anyhow::{bail, Context, Result};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::format::{Answer, Endpoint, Ordinal, PairId, PairKind, PairLabel};

/// The header export writes and import expects (if the first row looks like a header).
pub const HEADER: [&str; 5] = ["imageA_name", "imageB_name", "width", "height", "labels"];

/// What export did, for its message.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct ExportReport {
    pub rows: usize,
    /// Rows with intra A, intra B and their cross label.
    pub full_rows: usize,
    /// Rows with fewer labels (a cross label missing an intra one, or a lone intra label).
    pub partial_rows: usize,
    /// Labels written.
    pub labels: usize,
    /// "can't tell" labels, which the CSV cannot hold.
    pub skipped_not_written: usize,
    /// Cross labels between images of different sizes (one width/height per row).
    pub mixed_size_not_written: usize,
}

/// Options for import.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub annotator: String,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            annotator: "import".to_string(),
        }
    }
}

/// Writes `labels` as CSV text. Rows: for each cross label (in the given order) its images'
/// first unused intra labels join it; intra labels left over get rows of their own.
pub fn export_csv(labels: &[PairLabel]) -> Result<(Vec<u8>, ExportReport)> {
    let mut report = ExportReport::default();
    let ordinal: Vec<&PairLabel> = labels
        .iter()
        .filter(|l| {
            let keep = l.answer.ordinal().is_some();
            if !keep {
                report.skipped_not_written += 1;
            }
            keep
        })
        .collect();
    // Unused intra labels per image, in order.
    let mut intra: BTreeMap<&str, std::collections::VecDeque<&PairLabel>> = BTreeMap::new();
    for l in ordinal.iter().filter(|l| l.kind == PairKind::Intra) {
        intra.entry(l.a.image.as_str()).or_default().push_back(l);
    }
    let mut w = ::csv::Writer::from_writer(Vec::new());
    w.write_record(HEADER)?;
    for l in ordinal.iter().filter(|l| l.kind == PairKind::Cross) {
        if (l.a.w, l.a.h) != (l.b.w, l.b.h) {
            report.mixed_size_not_written += 1;
            continue;
        }
        let mut tuples = Vec::new();
        for (idx, image) in [(0, &l.a.image), (1, &l.b.image)] {
            if let Some(il) = intra.get_mut(image.as_str()).and_then(|q| q.pop_front()) {
                tuples.push(tuple(idx, il.a.x, il.a.y, idx, il.b.x, il.b.y, il));
            }
        }
        tuples.push(tuple(0, l.a.x, l.a.y, 1, l.b.x, l.b.y, l));
        if tuples.len() == 3 {
            report.full_rows += 1;
        } else {
            report.partial_rows += 1;
        }
        report.labels += tuples.len();
        write_row(&mut w, &l.a.image, &l.b.image, l.a.w, l.a.h, &tuples)?;
    }
    for (image, rest) in intra {
        for il in rest {
            let t = tuple(0, il.a.x, il.a.y, 0, il.b.x, il.b.y, il);
            write_row(&mut w, image, image, il.a.w, il.a.h, &[t])?;
            report.partial_rows += 1;
            report.labels += 1;
        }
    }
    report.rows = report.full_rows + report.partial_rows;
    let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok((bytes, report))
}

fn tuple(i: u8, x1: u32, y1: u32, j: u8, x2: u32, y2: u32, l: &PairLabel) -> String {
    let t = l
        .answer
        .ordinal()
        .expect("only ordinal labels are exported")
        .t();
    format!("({i},{x1},{y1},{j},{x2},{y2},{t})")
}

fn write_row(
    w: &mut ::csv::Writer<Vec<u8>>,
    a: &str,
    b: &str,
    width: u32,
    height: u32,
    tuples: &[String],
) -> Result<()> {
    w.write_record([
        a,
        b,
        &width.to_string(),
        &height.to_string(),
        &tuples.join(";"),
    ])?;
    Ok(())
}

/// Image facts import can use to fill fingerprints and check sizes: path -> (w, h, fp).
pub type ImageTable = HashMap<String, (u32, u32, String)>;

/// Parses CSV text into labels. `path` is for messages (which name file and line).
pub fn import_csv(
    path: &Path,
    bytes: &[u8],
    opts: &ImportOptions,
    images: Option<&ImageTable>,
) -> Result<Vec<PairLabel>> {
    let mut rdr = ::csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(::csv::Trim::All)
        .from_reader(bytes);
    let mut out = Vec::new();
    for (n, rec) in rdr.records().enumerate() {
        let rec =
            rec.with_context(|| format!("{}: row {}: not valid CSV", path.display(), n + 1))?;
        let line = rec.position().map_or(n as u64 + 1, |p| p.line());
        let at = || format!("{}:{line}", path.display());
        let fields: Vec<&str> = rec.iter().collect();
        if fields.iter().all(|f| f.is_empty()) {
            continue;
        }
        if n == 0 && fields[0].eq_ignore_ascii_case(HEADER[0]) {
            continue;
        }
        if fields.len() < 5 {
            bail!(
                "{}: expected 5 columns ({}), found {}",
                at(),
                HEADER.join(","),
                fields.len()
            );
        }
        // An unquoted labels column was split at its commas: put it back together.
        let labels_field = fields[4..].join(",");
        let (a_name, b_name) = (fields[0], fields[1]);
        if a_name.is_empty() || b_name.is_empty() {
            bail!("{}: empty image name", at());
        }
        let num = |s: &str, what: &str| -> Result<u32> {
            s.parse::<u32>()
                .ok()
                .filter(|&v| v > 0)
                .ok_or_else(|| anyhow::anyhow!("{}: {what} {s:?} is not a positive integer", at()))
        };
        let (width, height) = (num(fields[2], "width")?, num(fields[3], "height")?);
        let tuples = parse_tuples(&labels_field).map_err(|e| anyhow::anyhow!("{}: {e}", at()))?;
        let endpoint = |idx: u8, x: u32, y: u32| -> Result<Endpoint> {
            let image = if idx == 0 { a_name } else { b_name };
            let fp = match images {
                None => String::new(),
                Some(table) => match table.get(image) {
                    None => bail!("{}: image {image} is not in the images directory", at()),
                    Some((w, h, _)) if (*w, *h) != (width, height) => bail!(
                        "{}: image {image} is {w}x{h}, the row says {width}x{height}",
                        at()
                    ),
                    Some((_, _, fp)) => fp.clone(),
                },
            };
            Ok(Endpoint {
                image: image.to_string(),
                x,
                y,
                w: width,
                h: height,
                fp,
            })
        };
        for (k, t) in tuples.iter().enumerate() {
            let a = endpoint(t.i, t.x1, t.y1)?;
            let b = endpoint(t.j, t.x2, t.y2)?;
            let kind = if a.image == b.image {
                PairKind::Intra
            } else {
                PairKind::Cross
            };
            let label = PairLabel {
                pair: PairId::of(&a.image, a.point(), &b.image, b.point()),
                kind,
                a,
                b,
                answer: Answer::Ordinal(t.t),
                annotator: opts.annotator.clone(),
                time: String::new(),
                shown_ms: 0,
                repeat: false,
            };
            label
                .validate()
                .map_err(|e| anyhow::anyhow!("{}: label {}: {e}", at(), k + 1))?;
            out.push(label);
        }
    }
    Ok(out)
}

/// One `(i,x,y,j,x,y,t)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CsvTuple {
    pub i: u8,
    pub x1: u32,
    pub y1: u32,
    pub j: u8,
    pub x2: u32,
    pub y2: u32,
    pub t: Ordinal,
}

/// Parses a labels cell: the innermost `(..)`/`[..]` groups, each of 7 numbers; between them
/// only separators (`;`, `,`, spaces, quotes, outer brackets).
pub fn parse_tuples(cell: &str) -> std::result::Result<Vec<CsvTuple>, String> {
    let mut out = Vec::new();
    let mut open: Option<usize> = None;
    for (pos, c) in cell.char_indices() {
        match c {
            '(' | '[' => open = Some(pos),
            ')' | ']' => {
                if let Some(start) = open.take() {
                    out.push(parse_one(&cell[start + 1..pos])?);
                }
            }
            c if open.is_none() && !(c.is_whitespace() || ";,'\"".contains(c)) => {
                return Err(format!(
                    "unexpected {c:?} in labels {cell:?}: expected (i,x,y,j,x,y,t) tuples joined by ';'"
                ))
            }
            _ => {}
        }
    }
    if open.is_some() {
        return Err(format!("unclosed bracket in labels {cell:?}"));
    }
    Ok(out)
}

fn parse_one(inner: &str) -> std::result::Result<CsvTuple, String> {
    let parts: Vec<&str> = inner
        .split(',')
        .map(|p| p.trim().trim_matches(|c| c == '\'' || c == '"').trim())
        .collect();
    if parts.len() != 7 {
        return Err(format!(
            "label ({inner}) has {} numbers; expected 7: (i,x,y,j,x,y,t)",
            parts.len()
        ));
    }
    let int = |s: &str| -> std::result::Result<i64, String> {
        if let Ok(v) = s.parse::<i64>() {
            return Ok(v);
        }
        match s.parse::<f64>() {
            Ok(f) if f.is_finite() => Ok(f.floor() as i64),
            _ => Err(format!("{s:?} in label ({inner}) is not a number")),
        }
    };
    let image = |s: &str| -> std::result::Result<u8, String> {
        match int(s)? {
            0 => Ok(0),
            1 => Ok(1),
            v => Err(format!(
                "image index {v} in label ({inner}) must be 0 (imageA) or 1 (imageB)"
            )),
        }
    };
    let pixel = |s: &str| -> std::result::Result<u32, String> {
        u32::try_from(int(s)?).map_err(|_| format!("pixel {s} in label ({inner}) is negative"))
    };
    let t = int(parts[6])?;
    let t = i8::try_from(t)
        .ok()
        .and_then(Ordinal::from_t)
        .ok_or_else(|| format!("t must be -1, 0 or 1, got {t} in label ({inner})"))?;
    Ok(CsvTuple {
        i: image(parts[0])?,
        x1: pixel(parts[1])?,
        y1: pixel(parts[2])?,
        j: image(parts[3])?,
        x2: pixel(parts[4])?,
        y2: pixel(parts[5])?,
        t,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::Point;

    fn lab(kind: PairKind, a: (&str, u32, u32), b: (&str, u32, u32), t: i8) -> PairLabel {
        let ep = |(image, x, y): (&str, u32, u32)| Endpoint {
            image: image.into(),
            x,
            y,
            w: 688,
            h: 550,
            fp: "sha256:ab".into(),
        };
        PairLabel {
            pair: PairId::of(a.0, Point::new(a.1, a.2), b.0, Point::new(b.1, b.2)),
            kind,
            a: ep(a),
            b: ep(b),
            answer: Answer::Ordinal(Ordinal::from_t(t).unwrap()),
            annotator: "ann".into(),
            time: "2026-01-01T00:00:00.000Z".into(),
            shown_ms: 9,
            repeat: false,
        }
    }

    // The fields the CSV carries.
    fn csv_view(l: &PairLabel) -> (String, u32, u32, String, u32, u32, u32, u32, i8, PairKind) {
        (
            l.a.image.clone(),
            l.a.x,
            l.a.y,
            l.b.image.clone(),
            l.b.x,
            l.b.y,
            l.a.w,
            l.a.h,
            l.answer.ordinal().unwrap().t(),
            l.kind,
        )
    }

    #[test]
    fn round_trip_keeps_every_csv_field() {
        let labels = vec![
            lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 300, 400), 1),
            lab(PairKind::Intra, ("b.png", 5, 6), ("b.png", 7, 500), -1),
            lab(PairKind::Cross, ("a.png", 10, 20), ("b.png", 30, 40), 0),
            lab(PairKind::Intra, ("c.png", 0, 0), ("c.png", 687, 549), 1),
            lab(PairKind::Cross, ("c.png", 9, 9), ("d.png", 8, 8), -1),
        ];
        let (bytes, report) = export_csv(&labels).unwrap();
        let text = String::from_utf8(bytes.clone()).unwrap();
        assert!(text.starts_with("imageA_name,imageB_name,width,height,labels\n"));
        assert!(
            text.contains("a.png,b.png,688,550,\"(0,1,2,0,300,400,1);(1,5,6,1,7,500,-1);(0,10,20,1,30,40,0)\""),
            "{text}"
        );
        assert_eq!(
            (report.full_rows, report.partial_rows, report.labels),
            (1, 1, 5)
        );
        let back = import_csv(Path::new("x.csv"), &bytes, &ImportOptions::default(), None).unwrap();
        let mut want: Vec<_> = labels.iter().map(csv_view).collect();
        let mut got: Vec<_> = back.iter().map(csv_view).collect();
        want.sort();
        got.sort();
        assert_eq!(got, want);
        assert!(back
            .iter()
            .all(|l| l.annotator == "import" && l.a.fp.is_empty()));
        // Same pair ids: they depend only on what the CSV carries.
        let mut ids: Vec<_> = back.iter().map(|l| l.pair.clone()).collect();
        let mut orig: Vec<_> = labels.iter().map(|l| l.pair.clone()).collect();
        ids.sort();
        orig.sort();
        assert_eq!(ids, orig);
    }

    #[test]
    fn leftover_and_unwritable_labels_are_reported() {
        let mut skip = lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 3, 4), 1);
        skip.answer = Answer::Skip;
        let mut mixed = lab(PairKind::Cross, ("a.png", 1, 2), ("b.png", 3, 4), 1);
        mixed.b.w = 100;
        let labels = vec![
            lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 300, 400), 1),
            lab(PairKind::Intra, ("a.png", 2, 2), ("a.png", 300, 400), 0),
            lab(PairKind::Cross, ("c.png", 1, 2), ("d.png", 3, 4), 1),
            skip,
            mixed,
        ];
        let (bytes, r) = export_csv(&labels).unwrap();
        assert_eq!(r.skipped_not_written, 1);
        assert_eq!(r.mixed_size_not_written, 1);
        assert_eq!((r.full_rows, r.partial_rows, r.labels), (0, 3, 3));
        let text = String::from_utf8(bytes).unwrap();
        assert!(
            text.contains("a.png,a.png,688,550,\"(0,1,2,0,300,400,1)\""),
            "{text}"
        );
        let back = import_csv(
            Path::new("x.csv"),
            text.as_bytes(),
            &ImportOptions::default(),
            None,
        )
        .unwrap();
        assert_eq!(back.len(), 3);
    }

    #[test]
    fn import_accepts_brackets_quotes_and_unquoted_rows() {
        let text = "\
imageA_name,imageB_name,width,height,labels
a.png,b.png,10,10,\"[0,1,2,0,3,4,1];[1,1,1,1,5,5,0]\"
a.png,b.png,10,10,(0,1,2,1,3,4,-1);(1, 2.7, 3, 1, 4, 4, 1)
a.png,b.png,10,10,\"[(0,1,1,0,2,2,1), ('1','3','3','1','4','4','0')]\"
'a.png',b.png,10,10,
";
        let labels = import_csv(
            Path::new("x.csv"),
            text.as_bytes(),
            &ImportOptions::default(),
            None,
        );
        // A quoted-with-apostrophes name is taken literally by CSV; it is just a name.
        let labels = labels.unwrap();
        assert_eq!(labels.len(), 6);
        assert_eq!(labels[0].kind, PairKind::Intra);
        assert_eq!(labels[2].kind, PairKind::Cross);
        assert_eq!(labels[2].answer, Answer::Ordinal(Ordinal::AMore));
        assert_eq!((labels[3].a.image.as_str(), labels[3].a.x), ("b.png", 2)); // 2.7 floored
        assert_eq!(labels[5].b.point(), Point::new(4, 4));
    }

    #[test]
    fn import_errors_name_file_line_and_reason() {
        let cases = [
            ("a.png,b.png,10,10,\"(0,1,2,0,3,4,2)\"\n", "t must be"),
            ("a.png,b.png,10,10,\"(0,1,2,0,3,4)\"\n", "expected 7"),
            ("a.png,b.png,10,10,\"(0,11,2,0,3,4,1)\"\n", "outside"),
            ("a.png,b.png,10,10,\"(2,1,2,0,3,4,1)\"\n", "image index 2"),
            ("a.png,b.png,ten,10,\"(0,1,2,0,3,4,1)\"\n", "width"),
            ("a.png,b.png,10\n", "expected 5 columns"),
            ("a.png,b.png,10,10,\"(0,1,2,0,3,4,1) junk\"\n", "unexpected"),
        ];
        for (row, why) in cases {
            let text = format!("imageA_name,imageB_name,width,height,labels\n{row}");
            let e = import_csv(
                Path::new("x.csv"),
                text.as_bytes(),
                &ImportOptions::default(),
                None,
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.contains("x.csv:2") && e.contains(why),
                "{e} (wanted {why})"
            );
        }
    }

    #[test]
    fn import_with_images_fills_fingerprints_and_checks_sizes() {
        let mut table = ImageTable::new();
        table.insert("a.png".into(), (10, 10, "sha256:aa".into()));
        table.insert("b.png".into(), (10, 12, "sha256:bb".into()));
        let ok = "a.png,a.png,10,10,(0,1,2,0,3,4,1)\n";
        let l = import_csv(
            Path::new("x.csv"),
            ok.as_bytes(),
            &ImportOptions::default(),
            Some(&table),
        )
        .unwrap();
        assert_eq!(l[0].a.fp, "sha256:aa");
        let bad = "a.png,b.png,10,10,(0,1,2,1,3,4,1)\n";
        let e = import_csv(
            Path::new("x.csv"),
            bad.as_bytes(),
            &ImportOptions::default(),
            Some(&table),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("b.png is 10x12"), "{e}");
    }
}
