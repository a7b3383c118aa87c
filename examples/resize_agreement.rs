//! How close wrizz's resizes come to the reference's on real frames (docs/results.md, "Resize").
//!
//! ```sh
//! python3 scripts/resize-reference.py REF 240 424 FRAMES...   # needs numpy, scipy, scikit-image
//! cargo run --release --example resize_agreement -- REF [FRAMES_DIR]
//! ```
//!
//! For every `<stem>.input.png` in REF (the pixels as skimage decoded them), compares
//! `--resize reference` and `--resize bilinear` with skimage's float output (`<stem>.float.npy`)
//! and its bytes (`<stem>.ref.png`), and prints a Markdown table. With FRAMES_DIR, also the frames
//! as wrizz decodes them from there (a JPEG decodes a little differently from skimage's PIL).

use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use wrizz::images::{load_rgb, resize::reference_f64, resize_reference, resize_rgb};

/// The float64 array of a `.npy` file numpy wrote (little-endian, C order).
fn read_npy_f64(path: &Path) -> Result<Vec<f64>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    ensure!(
        bytes.starts_with(b"\x93NUMPY"),
        "{} is not a .npy file",
        path.display()
    );
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len])?;
    ensure!(
        header.contains("'<f8'") && header.contains("False"),
        "{}: want little-endian float64 in C order, found {header}",
        path.display()
    );
    Ok(bytes[10 + header_len..]
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect())
}

/// One method's differences from skimage, over every value of every frame.
#[derive(Default)]
struct Tally {
    /// |ours - 255 x skimage's float|: sum, max, and each frame's mean.
    float_sum: f64,
    float_max: f64,
    frame_means: Vec<f64>,
    /// |ours - skimage's byte|: sum, max, how many values differ.
    byte_sum: u64,
    byte_max: u8,
    byte_differ: u64,
    values: u64,
}

impl Tally {
    fn add(&mut self, ours: &[u8], float: &[f64], bytes: &[u8]) {
        let mut frame_sum = 0.0;
        for ((&o, f), &r) in ours.iter().zip(float).zip(bytes) {
            let d = (o as f64 - 255.0 * f).abs();
            frame_sum += d;
            self.float_max = self.float_max.max(d);
            let db = o.abs_diff(r);
            self.byte_sum += db as u64;
            self.byte_max = self.byte_max.max(db);
            self.byte_differ += (db != 0) as u64;
        }
        self.float_sum += frame_sum;
        self.values += ours.len() as u64;
        self.frame_means.push(frame_sum / ours.len() as f64);
    }
}

/// The file in `dir` whose stem is `stem`, if any.
fn find_stem(dir: &Path, stem: &str) -> Result<Option<PathBuf>> {
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let path = entry?.path();
        if path.file_stem().and_then(|s| s.to_str()) == Some(stem) {
            return Ok(Some(path));
        }
    }
    Ok(None)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (dir, originals) = match args.as_slice() {
        [dir] => (PathBuf::from(dir), None),
        [dir, frames] => (PathBuf::from(dir), Some(PathBuf::from(frames))),
        _ => bail!("usage: resize_agreement REF_DIR [FRAMES_DIR] (REF_DIR from scripts/resize-reference.py)"),
    };
    let mut stems: Vec<String> = std::fs::read_dir(&dir)
        .with_context(|| format!("listing {}", dir.display()))?
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            name.strip_suffix(".input.png").map(str::to_string)
        })
        .collect();
    stems.sort();
    ensure!(
        !stems.is_empty(),
        "no <stem>.input.png in {}; run scripts/resize-reference.py first",
        dir.display()
    );
    let mut tallies: BTreeMap<&str, Tally> = BTreeMap::new();
    let mut f64_max = 0.0f64;
    for stem in &stems {
        let input = load_rgb(&dir.join(format!("{stem}.input.png")))?;
        let float = read_npy_f64(&dir.join(format!("{stem}.float.npy")))?;
        let bytes = load_rgb(&dir.join(format!("{stem}.ref.png")))?;
        let (w, h) = bytes.dimensions();
        ensure!(
            float.len() == (w * h * 3) as usize,
            "{stem}: float and bytes differ in size"
        );
        for (a, f) in reference_f64(&input, w, h).iter().zip(&float) {
            f64_max = f64_max.max((a - 255.0 * f).abs());
        }
        let mut methods = vec![
            ("reference", resize_reference(&input, w, h)),
            ("bilinear", resize_rgb(&input, w, h)),
        ];
        if let Some(root) = &originals {
            if let Some(path) = find_stem(root, stem)? {
                let decoded = load_rgb(&path)?;
                methods.push((
                    "reference, wrizz's decode",
                    resize_reference(&decoded, w, h),
                ));
                methods.push(("bilinear, wrizz's decode", resize_rgb(&decoded, w, h)));
            }
        }
        for (name, img) in methods {
            tallies
                .entry(name)
                .or_default()
                .add(img.as_raw(), &float, bytes.as_raw());
        }
    }
    println!(
        "{} frames in {}; wrizz's float resize vs 255 x skimage's: max difference {f64_max:.2e}\n",
        stems.len(),
        dir.display()
    );
    println!("| resize | vs 255 x skimage's float: mean (frames' range), max | vs skimage's bytes: mean, max, values differing |");
    println!("|---|---|---|");
    for (name, t) in &tallies {
        let lo = t.frame_means.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = t.frame_means.iter().copied().fold(0.0, f64::max);
        println!(
            "| {name} ({} frames) | {:.3} ({lo:.3}-{hi:.3}), {:.2} | {:.4}, {}, {} of {} ({:.4}%) |",
            t.frame_means.len(),
            t.float_sum / t.values as f64,
            t.float_max,
            t.byte_sum as f64 / t.values as f64,
            t.byte_max,
            t.byte_differ,
            t.values,
            100.0 * t.byte_differ as f64 / t.values as f64
        );
    }
    Ok(())
}
