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
//! With a header row, columns are found by name, as the reference reads its CSVs with pandas:
//! any order, other columns (such as the unnamed index pandas writes) ignored. With
//! `ImportOptions::clamp`, points on or past the border (x >= width, y >= height, or negative)
//! are clamped into the image as the reference's loader does, and counted.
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
    /// Clamp points on or past the border into the image (the reference's reading; `wrizz
    /// import` without `--strict`) instead of rejecting them.
    pub clamp: bool,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            annotator: "import".to_string(),
            clamp: false,
        }
    }
}

/// What import read: the labels and the points it clamped into their images.
#[derive(Debug, Clone, Default)]
pub struct Imported {
    pub labels: Vec<PairLabel>,
    /// Points clamped into their image (`ImportOptions::clamp`).
    pub clamped: usize,
    /// `file:line` of the first row with a clamped point.
    pub first_clamped: Option<String>,
    /// Intra pairs left out because clamping moved their two points onto one pixel (a pair the
    /// CSV gave as two points on the border row, say), which no label can hold.
    pub merged_by_clamp: usize,
    /// `file:line` of the first such pair.
    pub first_merged: Option<String>,
}

/// Where each column is: positions of imageA_name, imageB_name, width, height and labels, and
/// whether labels is the last column (so an unquoted cell split at its commas is rejoined).
#[derive(Debug, Clone, Copy)]
struct Columns {
    at: [usize; 5],
    labels_last: bool,
}

impl Columns {
    const POSITIONAL: Columns = Columns {
        at: [0, 1, 2, 3, 4],
        labels_last: true,
    };

    /// The columns of a header row, or `None` if the row is not a header (no imageA_name).
    fn of_header(fields: &[&str], at: &dyn Fn() -> String) -> Result<Option<Columns>> {
        let find = |name: &str| fields.iter().position(|f| f.eq_ignore_ascii_case(name));
        if find(HEADER[0]).is_none() {
            return Ok(None);
        }
        let mut cols = [0; 5];
        for (slot, name) in cols.iter_mut().zip(HEADER) {
            *slot = find(name).ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: header lacks column {name} (needs {})",
                    at(),
                    HEADER.join(",")
                )
            })?;
        }
        Ok(Some(Columns {
            at: cols,
            labels_last: cols[4] + 1 == fields.len(),
        }))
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
    Ok(import_csv_counted(path, bytes, opts, images)?.labels)
}

/// `import_csv`, also saying which points were clamped.
pub fn import_csv_counted(
    path: &Path,
    bytes: &[u8],
    opts: &ImportOptions,
    images: Option<&ImageTable>,
) -> Result<Imported> {
    let mut rdr = ::csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(::csv::Trim::All)
        .from_reader(bytes);
    let mut out = Imported::default();
    let mut columns = Columns::POSITIONAL;
    for (n, rec) in rdr.records().enumerate() {
        let rec =
            rec.with_context(|| format!("{}: row {}: not valid CSV", path.display(), n + 1))?;
        let line = rec.position().map_or(n as u64 + 1, |p| p.line());
        let at = || format!("{}:{line}", path.display());
        let fields: Vec<&str> = rec.iter().collect();
        if fields.iter().all(|f| f.is_empty()) {
            continue;
        }
        if n == 0 {
            if let Some(c) = Columns::of_header(&fields, &at)? {
                columns = c;
                continue;
            }
        }
        let needed = columns.at.iter().max().expect("five columns") + 1;
        if fields.len() < needed {
            bail!(
                "{}: expected {needed} columns ({}), found {}",
                at(),
                HEADER.join(","),
                fields.len()
            );
        }
        let field = |k: usize| fields[columns.at[k]];
        // An unquoted labels column was split at its commas: put it back together.
        let labels_field = if columns.labels_last {
            fields[columns.at[4]..].join(",")
        } else {
            field(4).to_string()
        };
        let (a_name, b_name) = (field(0), field(1));
        if a_name.is_empty() || b_name.is_empty() {
            bail!("{}: empty image name", at());
        }
        let num = |s: &str, what: &str| -> Result<u32> {
            s.parse::<u32>()
                .ok()
                .filter(|&v| v > 0)
                .ok_or_else(|| anyhow::anyhow!("{}: {what} {s:?} is not a positive integer", at()))
        };
        let (width, height) = (num(field(2), "width")?, num(field(3), "height")?);
        let tuples = parse_tuples(&labels_field).map_err(|e| anyhow::anyhow!("{}: {e}", at()))?;
        let mut clamped_here = 0;
        // The endpoint, and whether clamping moved it.
        let endpoint = |k: usize, idx: u8, x: i64, y: i64| -> Result<(Endpoint, bool)> {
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
            let inside = |v: i64, size: u32| v.clamp(0, size as i64 - 1);
            let (cx, cy) = (inside(x, width), inside(y, height));
            let moved = opts.clamp && (cx, cy) != (x, y);
            let (x, y) = if opts.clamp {
                (cx, cy)
            } else if x < 0 || y < 0 {
                bail!("{}: label {k}: pixel ({x}, {y}) is negative", at());
            } else {
                (x, y)
            };
            // Past u32 only when not clamping; validation below names it as outside.
            let px = |v: i64| u32::try_from(v).unwrap_or(u32::MAX);
            Ok((
                Endpoint {
                    image: image.to_string(),
                    x: px(x),
                    y: px(y),
                    w: width,
                    h: height,
                    fp,
                },
                moved,
            ))
        };
        for (k, t) in tuples.iter().enumerate() {
            let (a, a_moved) = endpoint(k + 1, t.i, t.x1, t.y1)?;
            let (b, b_moved) = endpoint(k + 1, t.j, t.x2, t.y2)?;
            clamped_here += a_moved as usize + b_moved as usize;
            let kind = if a.image == b.image {
                PairKind::Intra
            } else {
                PairKind::Cross
            };
            if kind == PairKind::Intra && a.point() == b.point() && (a_moved || b_moved) {
                out.merged_by_clamp += 1;
                out.first_merged.get_or_insert_with(at);
                continue;
            }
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
            out.labels.push(label);
        }
        if clamped_here > 0 {
            out.clamped += clamped_here;
            out.first_clamped.get_or_insert_with(at);
        }
    }
    Ok(out)
}

/// One `(i,x,y,j,x,y,t)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CsvTuple {
    pub i: u8,
    pub x1: i64,
    pub y1: i64,
    pub j: u8,
    pub x2: i64,
    pub y2: i64,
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
    // Pixels may be fractional (floored, as the reference reads them); t must be whole.
    let t_text = parts[6];
    let t = t_text
        .parse::<f64>()
        .ok()
        .filter(|t| t.fract() == 0.0)
        .and_then(|t| Ordinal::from_t(t as i8))
        .ok_or_else(|| format!("t must be -1, 0 or 1, got {t_text} in label ({inner})"))?;
    Ok(CsvTuple {
        i: image(parts[0])?,
        x1: int(parts[1])?,
        y1: int(parts[2])?,
        j: image(parts[3])?,
        x2: int(parts[4])?,
        y2: int(parts[5])?,
        t,
    })
}

#[cfg(test)]
mod tests;
