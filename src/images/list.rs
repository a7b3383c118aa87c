//! Image lists: the images of a folder that a file names, for datasets whose folder holds more
//! than camera frames. The WayFAST dataset, for one, keeps depth, path and traction images beside
//! its colour frames, and its index CSV names each sample's files with the colour frame first.

use anyhow::{bail, Context, Result};
use std::path::Path;

/// The image paths `file` lists, relative to the images folder with `/` separators, sorted and
/// without repeats. A `.csv` file gives the first column of each row after its header row (as
/// WayFAST's index, read as pandas reads it); any other file gives one path per line, skipping
/// blank lines and `#` comments. Errors name the file and line.
pub fn read_image_list(file: &Path) -> Result<Vec<String>> {
    let text = std::fs::read(file)
        .with_context(|| format!("cannot read the image list {}", file.display()))?;
    let is_csv = file
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("csv"));
    let listed = if is_csv {
        csv_first_column(file, &text)?
    } else {
        let text = String::from_utf8(text)
            .map_err(|_| anyhow::anyhow!("{}: not UTF-8 text", file.display()))?;
        text.lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
            .map(|(line, l)| (line, l.to_string()))
            .collect()
    };
    let mut paths = listed
        .into_iter()
        .map(|(line, path)| {
            relative_path(&path).with_context(|| format!("{} line {line}", file.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    if paths.is_empty() {
        bail!(
            "{} lists no images (one path per line, relative to the images folder; a .csv gives \
             its first column)",
            file.display()
        );
    }
    paths.sort();
    paths.dedup();
    Ok(paths)
}

/// (line, first field) of each row after the header.
fn csv_first_column(file: &Path, bytes: &[u8]) -> Result<Vec<(usize, String)>> {
    let mut out = Vec::new();
    for (line, record) in csv_rows(file, bytes)? {
        match record.get(0).map(str::trim) {
            Some(path) if !path.is_empty() => out.push((line, path.to_string())),
            _ => bail!(
                "{} line {line}: the first column (the image) is empty",
                file.display()
            ),
        }
    }
    Ok(out)
}

/// (line, fields) of each row of a CSV after its header row, rows of empty fields skipped.
/// Rows may differ in length (pandas writes what it was given).
pub(crate) fn csv_rows(file: &Path, bytes: &[u8]) -> Result<Vec<(usize, csv::StringRecord)>> {
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .from_reader(bytes);
    let mut out = Vec::new();
    for record in reader.records() {
        let record = record.with_context(|| format!("{}: not a readable CSV", file.display()))?;
        if record.iter().all(|f| f.trim().is_empty()) {
            continue;
        }
        let line = record.position().map_or(0, |p| p.line() as usize);
        out.push((line, record));
    }
    Ok(out)
}

/// `path` as the planner stores it: relative, `/`-separated, inside the folder.
pub(crate) fn relative_path(path: &str) -> Result<String> {
    let path = path.replace('\\', "/");
    let parts: Vec<&str> = path
        .split('/')
        .filter(|p| !p.is_empty() && *p != ".")
        .collect();
    if path.starts_with('/') || parts.is_empty() || parts.contains(&"..") {
        bail!("{path:?}: list paths relative to the images folder, inside it");
    }
    Ok(parts.join("/"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listed(name: &str, text: &str) -> Result<Vec<String>> {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join(name);
        std::fs::write(&file, text).unwrap();
        read_image_list(&file).map_err(|e| anyhow::anyhow!("{e:#}"))
    }

    #[test]
    fn a_csv_gives_its_first_column_after_the_header() {
        let got = listed(
            "index.csv",
            "colour,depth,path,mu,nu,x,y\n\
             rgb/002.png,depth/002.png,path/002.png,mu/002.png,nu/002.png,1,2\n\
             rgb/001.png,depth/001.png,path/001.png,mu/001.png,nu/001.png,1,2\n\
             ,,,,,,\n\
             ./rgb/001.png,depth/001.png,path/001.png,mu/001.png,nu/001.png,1,2\n",
        )
        .unwrap();
        assert_eq!(got, ["rgb/001.png", "rgb/002.png"]);
    }

    #[test]
    fn a_text_list_skips_blank_lines_and_comments() {
        let got = listed("frames.txt", "# the test split\nb/2.jpg\n\n  a/1.jpg  \n").unwrap();
        assert_eq!(got, ["a/1.jpg", "b/2.jpg"]);
    }

    #[test]
    fn paths_outside_the_folder_and_empty_lists_are_refused_naming_the_line() {
        let e = listed("l.txt", "a.png\n../other/b.png\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("l.txt line 2") && e.contains("inside it"), "{e}");
        let e = listed("l.txt", "/abs/c.png\n").unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
        let e = listed("i.csv", "colour,depth\n,depth/1.png\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("i.csv line 2") && e.contains("first column"),
            "{e}"
        );
        let e = listed("i.csv", "colour,depth\n").unwrap_err().to_string();
        assert!(e.contains("lists no images"), "{e}");
    }
}
