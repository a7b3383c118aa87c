//! W-RIZZ labels from the WayFAST dataset's traction images (Gasparino et al., RA-L 2022). Each
//! colour frame comes with the robot's driven path projected into it and the traction
//! coefficient μ estimated along that path. μ is known on the path only, so points are drawn
//! there (as the planner draws them, `Plan::new_filtered`), and t compares μ: equal within
//! `equal_band`, else the point with more traction is the more traversable.
//!
//! The index is WayFAST's CSV, read by position as the dataset's own loader reads it, after a
//! header row: colour frame, depth, path, μ, ν, then numbers per sample; paths are relative to
//! the dataset folder. A path image is a mask (non-zero on the path); a traction image is grey,
//! μ = value / max (255 for 8-bit). Both may be smaller than the frame (same aspect ratio): a
//! frame pixel reads the pixel under its centre.

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

use crate::labels::plan::{PlanImage, PlanSettings};
use crate::tiers::autolabel::{sampled_labels, usable_or_stop, Autolabeled, MaskFailures};

/// The annotator of traction labels.
pub const ANNOTATOR: &str = "auto:traction";

/// Traction differences up to this are equal: half of the 0.2-wide μ bins WayFAST's own loader
/// weights its loss by, so the noise of one traction estimate does not decide a label.
pub const DEFAULT_EQUAL_BAND: f64 = 0.1;

/// Columns of WayFAST's index (0-based), as its loader reads them.
const COLOUR_COLUMN: usize = 0;
const PATH_COLUMN: usize = 2;
const TRACTION_COLUMN: usize = 3;

/// A path covering less of its frame than this gets no pairs: the planner's rejection sampling
/// would need thousands of draws per point and could give up mid-run.
const MIN_PATH_SHARE: f64 = 1e-3;

/// One sample of the index: its colour frame and that frame's path and traction images.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexRow {
    /// Line of the index file, for messages.
    pub line: usize,
    /// The colour frame, relative to the dataset folder, as the planner stores it.
    pub image: String,
    pub path: String,
    pub traction: String,
}

/// The rows of a WayFAST index CSV (header row first). Errors name the file and line: a row
/// with fewer than 4 columns, an empty colour, path or traction cell, a path outside the
/// folder, a colour frame listed twice.
pub fn read_index(file: &Path) -> Result<Vec<IndexRow>> {
    let bytes =
        std::fs::read(file).with_context(|| format!("cannot read the index {}", file.display()))?;
    let mut rows: Vec<IndexRow> = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    for (line, record) in crate::images::list::csv_rows(file, &bytes)? {
        let at = || format!("{} line {line}", file.display());
        let cell = |column: usize, what: &str| -> Result<String> {
            match record.get(column).map(str::trim) {
                Some(v) if !v.is_empty() => crate::images::list::relative_path(v).with_context(at),
                _ => bail!(
                    "{}: column {} (the {what}) is empty; a WayFAST index lists the colour \
                     frame, depth, path and traction images first",
                    at(),
                    column + 1
                ),
            }
        };
        let row = IndexRow {
            line,
            image: cell(COLOUR_COLUMN, "colour frame")?,
            path: cell(PATH_COLUMN, "path image")?,
            traction: cell(TRACTION_COLUMN, "traction image")?,
        };
        if let Some(first) = seen.insert(row.image.clone(), line) {
            bail!(
                "{}: {} is listed again (first on line {first})",
                at(),
                row.image
            );
        }
        rows.push(row);
    }
    if rows.is_empty() {
        bail!("{} lists no samples", file.display());
    }
    Ok(rows)
}

/// One frame's path and traction, on the path only (a path is a strip of the image, so a frame
/// costs kilobytes, not a dense map).
#[derive(Debug, Clone)]
pub struct Traction {
    /// Size of the path and traction images.
    w: u32,
    h: u32,
    /// Size of the colour frame the points are drawn on.
    frame_w: u32,
    frame_h: u32,
    /// Row-major indices of the on-path pixels, ascending, and μ at each, scaled to 0..=65535.
    on_path: Vec<u32>,
    mu: Vec<u16>,
}

impl Traction {
    /// Reads a frame's path and traction images for a `frame_w` x `frame_h` colour frame.
    pub fn read(
        path_file: &Path,
        traction_file: &Path,
        frame_w: u32,
        frame_h: u32,
    ) -> Result<Self> {
        let path = crate::images::load_dynamic(path_file)?.into_rgb16();
        let traction = crate::images::load_dynamic(traction_file)?.into_rgb16();
        let (w, h) = path.dimensions();
        if traction.dimensions() != (w, h) {
            bail!(
                "{}: the traction image is {}x{} but the path image {} is {w}x{h}",
                traction_file.display(),
                traction.width(),
                traction.height(),
                path_file.display()
            );
        }
        // Smaller maps are fine (a network-size label image), another shape is another camera.
        let (frame_aspect, aspect) = (frame_w as f64 / frame_h as f64, w as f64 / h as f64);
        if (aspect / frame_aspect - 1.0).abs() > 0.02 {
            bail!(
                "{}: the path image is {w}x{h}, not the shape of its {frame_w}x{frame_h} frame",
                path_file.display()
            );
        }
        let mut on_path = Vec::new();
        let mut mu = Vec::new();
        for (i, (p, t)) in path.pixels().zip(traction.pixels()).enumerate() {
            if t[0] != t[1] || t[1] != t[2] {
                let (x, y) = (i as u32 % w, i as u32 / w);
                bail!(
                    "{}: pixel ({x}, {y}) is ({}, {}, {}), not grey; a traction image holds one \
                     value per pixel, μ = value / max",
                    traction_file.display(),
                    t[0] >> 8,
                    t[1] >> 8,
                    t[2] >> 8
                );
            }
            if p.0.iter().any(|&c| c != 0) {
                on_path.push(i as u32);
                mu.push(t[0]);
            }
        }
        Ok(Traction {
            w,
            h,
            frame_w,
            frame_h,
            on_path,
            mu,
        })
    }

    /// μ (scaled to 0..=65535) under frame pixel (x, y); None off the path.
    pub fn at(&self, x: u32, y: u32) -> Option<u16> {
        // The map pixel under the frame pixel's centre.
        let tx = ((x as u64 * 2 + 1) * self.w as u64 / (self.frame_w as u64 * 2)) as u32;
        let ty = ((y as u64 * 2 + 1) * self.h as u64 / (self.frame_h as u64 * 2)) as u32;
        let i = ty.min(self.h - 1) * self.w + tx.min(self.w - 1);
        self.on_path.binary_search(&i).ok().map(|k| self.mu[k])
    }

    /// Why this frame gets no pairs, if it does not: no path, or one too small to sample on.
    fn unusable(&self, min_separation_px: f64) -> Option<String> {
        if self.on_path.is_empty() {
            return Some("its path image marks no pixel".into());
        }
        let share = self.on_path.len() as f64 / (self.w as f64 * self.h as f64);
        let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
        for &i in &self.on_path {
            let (x, y) = (i % self.w, i / self.w);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
        // The path's extent in frame pixels.
        let dx = (x1 - x0 + 1) as f64 * self.frame_w as f64 / self.w as f64;
        let dy = (y1 - y0 + 1) as f64 * self.frame_h as f64 / self.h as f64;
        if share < MIN_PATH_SHARE || (dx * dx + dy * dy).sqrt() < 2.0 * min_separation_px {
            return Some(format!(
                "its path covers {:.2}% of the frame over {dx:.0}x{dy:.0} px, too little to \
                 place points on (at least {:.1}% and twice --min-separation across)",
                share * 100.0,
                MIN_PATH_SHARE * 100.0
            ));
        }
        None
    }
}

/// t for points of traction `mu_a` and `mu_b` (scaled to 0..=65535): 0 when they differ by at
/// most `equal_band` (in μ), else 1 if B has more traction, -1 if A has.
pub fn compare(mu_a: u16, mu_b: u16, equal_band: f64) -> i8 {
    let d = (mu_b as f64 - mu_a as f64) / u16::MAX as f64;
    if d.abs() <= equal_band {
        0
    } else if d > 0.0 {
        1
    } else {
        -1
    }
}

/// Labels for the colour frames `scanned` (already read, from `rows`' colour column) of the
/// dataset folder `root`. `Autolabeled::all_ignored` names the frames whose path is empty or
/// too small, and `skipped_masks` (with `MaskFailures::Skip`) those whose path or traction
/// image could not be used. Calls `tick()` after each frame's images are read (for a progress
/// bar).
pub fn autolabel_traction(
    root: &Path,
    rows: &[IndexRow],
    scanned: Vec<PlanImage>,
    settings: PlanSettings,
    equal_band: f64,
    failures: MaskFailures,
    tick: &(dyn Fn() + Sync),
) -> Result<Autolabeled> {
    settings.check()?;
    if !(0.0..=1.0).contains(&equal_band) {
        bail!("the equal band must be between 0 and 1 (μ's range), got {equal_band}");
    }
    let by_image: HashMap<&str, &IndexRow> = rows.iter().map(|r| (r.image.as_str(), r)).collect();
    let read: Vec<Result<(PlanImage, Traction)>> = scanned
        .into_par_iter()
        .map(|im| {
            let row = by_image.get(im.path.as_str()).with_context(|| {
                format!("{}: not in the index", im.path) // scanned comes from rows
            })?;
            let traction = Traction::read(
                &crate::images::resolve(root, &row.path),
                &crate::images::resolve(root, &row.traction),
                im.w,
                im.h,
            );
            tick();
            Ok((im, traction?))
        })
        .collect();
    let (read, skipped) = usable_or_stop(read, "frames (their path or traction image)", failures)?;
    let mut unusable = Vec::new();
    let mut plan_images = Vec::new();
    let mut by_path: HashMap<String, Traction> = HashMap::new();
    for (im, traction) in read {
        let min_sep = settings.min_separation * im.w.min(im.h) as f64;
        if let Some(why) = traction.unusable(min_sep) {
            unusable.push(format!("{}: {why}", im.path));
            continue;
        }
        by_path.insert(im.path.clone(), traction);
        plan_images.push(im);
    }
    if plan_images.is_empty() {
        bail!(
            "{}: no frame has a path to label ({} without one or with too little, {} whose path \
             or traction image could not be used)",
            root.display(),
            unusable.len(),
            skipped.len()
        );
    }
    let mu_at = |image: &str, x: u32, y: u32| by_path[image].at(x, y);
    let allowed = |image: &str, x: u32, y: u32| mu_at(image, x, y).is_some();
    let compare_points = |a: &crate::labels::format::Endpoint,
                          b: &crate::labels::format::Endpoint| {
        let on_path = "points are drawn on the path only";
        compare(
            mu_at(&a.image, a.x, a.y).expect(on_path),
            mu_at(&b.image, b.x, b.y).expect(on_path),
            equal_band,
        )
    };
    let images = plan_images.len();
    let labels = sampled_labels(plan_images, settings, &allowed, &compare_points, ANNOTATOR)?;
    Ok(Autolabeled {
        labels,
        images,
        all_ignored: unusable,
        skipped_masks: skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::PairKind;
    use image::{GrayImage, Luma, RgbImage};

    #[test]
    fn compare_is_equal_within_the_band_and_favours_more_traction() {
        // μ = 0.5 against 0.55 and 0.7, in 8-bit steps scaled by 257 (65535 / 255).
        let mu = |v8: u16| v8 * 257;
        assert_eq!(compare(mu(128), mu(140), 0.1), 0); // Δμ = 12/255 = 0.047
        assert_eq!(compare(mu(128), mu(179), 0.1), 1); // Δμ = 51/255 = 0.2
        assert_eq!(compare(mu(179), mu(128), 0.1), -1);
        assert_eq!(compare(mu(128), mu(153), 0.1), 0); // 25/255 = 0.098, inside
        assert_eq!(compare(mu(128), mu(154), 0.1), 1); // 26/255 = 0.102, outside
        assert_eq!(compare(mu(10), mu(11), 0.0), 1);
        assert_eq!(compare(mu(10), mu(10), 0.0), 0);
    }

    /// A WayFAST-shaped folder of `n` frames (w x h), with path and traction images at half
    /// size: the path is the bottom half's middle columns, μ rises with x (value 8x at column
    /// x) and differs per frame.
    fn dataset(n: u32, w: u32, h: u32) -> (tempfile::TempDir, Vec<IndexRow>) {
        let dir = tempfile::tempdir().unwrap();
        for sub in ["rgb", "path", "mu"] {
            std::fs::create_dir(dir.path().join(sub)).unwrap();
        }
        let (tw, th) = (w / 2, h / 2);
        let mut rows = Vec::new();
        for i in 0..n {
            let name = format!("f{i}.png");
            RgbImage::from_fn(w, h, |x, y| image::Rgb([i as u8, x as u8, y as u8]))
                .save(dir.path().join("rgb").join(&name))
                .unwrap();
            GrayImage::from_fn(tw, th, |x, y| {
                Luma([if y >= th / 2 && x >= 2 && x < tw - 2 {
                    255
                } else {
                    0
                }])
            })
            .save(dir.path().join("path").join(&name))
            .unwrap();
            GrayImage::from_fn(tw, th, |x, _| Luma([(x * 8 + i * 3).min(255) as u8]))
                .save(dir.path().join("mu").join(&name))
                .unwrap();
            rows.push(IndexRow {
                line: i as usize + 2,
                image: format!("rgb/{name}"),
                path: format!("path/{name}"),
                traction: format!("mu/{name}"),
            });
        }
        (dir, rows)
    }

    fn scanned(root: &Path, rows: &[IndexRow]) -> Vec<PlanImage> {
        let listed = rows.iter().map(|r| r.image.clone()).collect();
        crate::labels::plan::scan_listed_with(root, listed, &|_| {}, &|| {})
            .unwrap()
            .images
    }

    #[test]
    fn points_lie_on_the_path_and_t_follows_the_traction_under_them() {
        let (d, rows) = dataset(6, 40, 24);
        let s = PlanSettings {
            intra_per_image: 20,
            cross_per_image_pair: 10,
            ..PlanSettings::default()
        };
        let out = autolabel_traction(
            d.path(),
            &rows,
            scanned(d.path(), &rows),
            s,
            0.1,
            MaskFailures::Stop,
            &|| {},
        )
        .unwrap();
        assert_eq!(out.images, 6);
        assert_eq!(out.labels.len(), 6 * 20 + 3 * 10);
        // By hand from `dataset`: frame pixel (x, y) reads map pixel (x / 2, y / 2); the path is
        // map rows >= 6 and columns 2..18; μ = (8 (x / 2) + 3 i) / 255.
        let mu = |image: &str, x: u32, y: u32| {
            let i: u32 = image[5..image.len() - 4].parse().unwrap();
            assert!(
                y / 2 >= 6 && (2..18).contains(&(x / 2)),
                "{image} ({x}, {y}) is off the path"
            );
            (8 * (x / 2) + 3 * i) as f64 / 255.0
        };
        for l in &out.labels {
            let d = mu(&l.b.image, l.b.x, l.b.y) - mu(&l.a.image, l.a.x, l.a.y);
            let want = if d.abs() <= 0.1 { 0 } else { d.signum() as i8 };
            assert_eq!(l.answer.ordinal().unwrap().t(), want, "{l:?}");
            assert_eq!(l.annotator, ANNOTATOR);
            l.validate().unwrap();
        }
        assert!(out.labels.iter().any(|l| l.kind == PairKind::Cross));
        assert!(
            out.t_counts().iter().all(|&c| c > 0),
            "{:?}",
            out.t_counts()
        );
    }

    #[test]
    fn frames_without_a_path_get_no_pairs_and_bad_maps_are_named() {
        let (d, rows) = dataset(4, 40, 24);
        GrayImage::new(20, 12)
            .save(d.path().join("path/f1.png"))
            .unwrap();
        let run = |failures| {
            autolabel_traction(
                d.path(),
                &rows,
                scanned(d.path(), &rows),
                PlanSettings::default(),
                0.1,
                failures,
                &|| {},
            )
        };
        let out = run(MaskFailures::Stop).unwrap();
        assert_eq!(out.all_ignored.len(), 1);
        assert!(out.all_ignored[0].starts_with("rgb/f1.png: its path image marks no pixel"));
        assert!(out
            .labels
            .iter()
            .all(|l| l.a.image != "rgb/f1.png" && l.b.image != "rgb/f1.png"));

        // Another shape, a colour traction image, a missing one: all named at once.
        for sub in ["path", "mu"] {
            GrayImage::new(20, 20)
                .save(d.path().join(sub).join("f0.png"))
                .unwrap();
        }
        RgbImage::from_pixel(20, 12, image::Rgb([1, 2, 3]))
            .save(d.path().join("mu/f2.png"))
            .unwrap();
        std::fs::remove_file(d.path().join("mu/f3.png")).unwrap();
        let e = format!("{:#}", run(MaskFailures::Stop).unwrap_err());
        assert!(
            e.contains("3 of 4 frames (their path or traction image) could not be used"),
            "{e}"
        );
        assert!(
            e.contains("path/f0.png: the path image is 20x20, not the shape"),
            "{e}"
        );
        assert!(
            e.contains("mu/f2.png: pixel (0, 0) is (1, 2, 3), not grey"),
            "{e}"
        );
        assert!(e.contains("mu/f3.png"), "{e}");
        let e = format!("{:#}", run(MaskFailures::Skip).unwrap_err());
        assert!(
            e.contains("no frame has a path to label (1 without one"),
            "{e}"
        );
    }

    #[test]
    fn a_tiny_path_is_set_aside_rather_than_sampled_for_ever() {
        // One path pixel of 200x120: 0.004% of the frame.
        let (d, rows) = dataset(2, 400, 240);
        GrayImage::from_fn(200, 120, |x, y| {
            Luma([if (x, y) == (90, 90) { 255 } else { 0 }])
        })
        .save(d.path().join("path/f0.png"))
        .unwrap();
        let out = autolabel_traction(
            d.path(),
            &rows,
            scanned(d.path(), &rows),
            PlanSettings::default(),
            0.1,
            MaskFailures::Stop,
            &|| {},
        )
        .unwrap();
        assert_eq!(out.images, 1);
        assert!(
            out.all_ignored[0].contains("too little"),
            "{:?}",
            out.all_ignored
        );
    }

    #[test]
    fn the_index_is_read_by_position_and_bad_rows_name_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("train.csv");
        let read = |text: &str| {
            std::fs::write(&file, text).unwrap();
            read_index(&file).map_err(|e| format!("{e:#}"))
        };
        let rows = read(
            "c,d,p,m,n,1,2,3,4,5,6\n\
             rgb/1.png,depth/1.png,path/1.png,mu/1.png,nu/1.png,0,0,0,0,0,0\n\
             ,,,,,,,,,,\n\
             ./rgb/2.png,depth/2.png,path/2.png,mu/2.png,nu/2.png,0,0,0,0,0,0\n",
        )
        .unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[1],
            IndexRow {
                line: 4,
                image: "rgb/2.png".into(),
                path: "path/2.png".into(),
                traction: "mu/2.png".into()
            }
        );
        let e = read("c,d,p,m\nrgb/1.png,d/1.png,p/1.png\n").unwrap_err();
        assert!(
            e.contains("train.csv line 2: column 4 (the traction image) is empty"),
            "{e}"
        );
        let e = read("c,d,p,m\nrgb/1.png,d,p,m\nrgb/1.png,d,p,m\n").unwrap_err();
        assert!(
            e.contains("line 3: rgb/1.png is listed again (first on line 2)"),
            "{e}"
        );
        let e = read("c,d,p,m\n../rgb/1.png,d,p,m\n").unwrap_err();
        assert!(e.contains("line 2") && e.contains("inside it"), "{e}");
        let e = read("c,d,p,m\n").unwrap_err();
        assert!(e.contains("lists no samples"), "{e}");
    }
}
