//! W-RIZZ labels drawn from class masks, the paper's automatic labels: the planner samples the
//! pairs (its defaults: 3 pairs per 2 images; `bottom_bias`), never on an ignored pixel, and each
//! pair's t compares the tiers (then ranks, if the map has them) of its two points.
//!
//! The labels are ordinary labels (annotator `auto:<map name>`), sorted as `wrizz merge` sorts,
//! with a fixed time and `shown_ms` 0, so the same images, masks, map and seed give the same bytes.

use anyhow::{bail, Result};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

use super::mask::{mask_path, read_mask, ClassRuns, UnlistedClasses};
use super::TierMap;
use crate::labels::format::{Answer, Endpoint, Ordinal, PairLabel};
use crate::labels::merge::label_order;
use crate::labels::plan::{scan_images, Plan, PlanImage, PlanSettings, PointFilter};

/// The `time` of every automatic label: they record no moment of labeling, and a fixed value
/// keeps the output reproducible.
pub const AUTO_TIME: &str = "1970-01-01T00:00:00.000Z";

/// What `autolabel` made.
#[derive(Debug, Clone)]
pub struct Autolabeled {
    /// Sorted by `label_order`.
    pub labels: Vec<PairLabel>,
    /// Images that got pairs.
    pub images: usize,
    /// Images whose mask is all ignored classes (they get no pairs).
    pub all_ignored: Vec<String>,
    /// Why each image left out by `MaskFailures::Skip` was (its mask missing, unreadable, or
    /// not its image's size): one "path: why" each.
    pub skipped_masks: Vec<String>,
}

/// What a missing, unreadable or mis-sized mask does. A mask with classes its map does not
/// list stops autolabel either way.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MaskFailures {
    /// Stop, naming every such mask.
    Stop,
    /// Leave their images out, named in `Autolabeled::skipped_masks`.
    Skip,
}

impl Autolabeled {
    /// Labels with t = -1, 0, 1.
    pub fn t_counts(&self) -> [usize; 3] {
        let mut n = [0; 3];
        for l in &self.labels {
            if let Some(o) = l.answer.ordinal() {
                n[(o.t() + 1) as usize] += 1;
            }
        }
        n
    }
}

/// Labels for the images under `images` from their masks under `masks` (same relative path,
/// `.png` preferred; see `mask::mask_path`). Errors name the file: an unreadable image, a missing
/// or unreadable mask, a mask whose size differs from its image, colours or indices the map does
/// not list.
pub fn autolabel(
    images: &Path,
    masks: &Path,
    map: &TierMap,
    settings: PlanSettings,
) -> Result<Autolabeled> {
    settings.check()?;
    autolabel_scanned(
        images,
        scan_images(images)?,
        masks,
        map,
        settings,
        MaskFailures::Stop,
        &|| {},
    )
}

/// As `autolabel`, on `scanned`, the images of `images` already read (`wrizz autolabel
/// --skip-unreadable` leaves out those that could not be, and those whose masks can't be read).
/// Calls `tick()` after each mask is read (for a progress bar).
pub fn autolabel_scanned(
    images: &Path,
    scanned: Vec<PlanImage>,
    masks: &Path,
    map: &TierMap,
    settings: PlanSettings,
    mask_failures: MaskFailures,
    tick: &(dyn Fn() + Sync),
) -> Result<Autolabeled> {
    settings.check()?;
    let total = scanned.len();
    let read: Vec<Result<(PlanImage, ClassRuns, u64)>> = scanned
        .into_par_iter()
        .map(|im| {
            let path = mask_path(masks, &im.path)?;
            let mask = read_mask(map, &path);
            tick();
            let mask = mask?;
            if (mask.w, mask.h) != (im.w, im.h) {
                bail!(
                    "{}: the mask is {}x{} but its image {} is {}x{}",
                    path.display(),
                    mask.w,
                    mask.h,
                    crate::images::resolve(images, &im.path).display(),
                    im.w,
                    im.h
                );
            }
            let usable = mask
                .classes
                .iter()
                .filter(|&&c| map.tier(c).is_some())
                .count() as u64;
            Ok((im, ClassRuns::new(&mask), usable))
        })
        .collect();
    // A map that doesn't fit its masks stops it even with --skip-unreadable: skipping would
    // hide that they don't belong together.
    let unlisted: Vec<String> = read
        .iter()
        .filter_map(|r| r.as_ref().err())
        .filter(|e| e.is::<UnlistedClasses>())
        .map(|e| format!("{e:#}"))
        .collect();
    if !unlisted.is_empty() {
        bail!(
            "{}\nuse the tier map these masks were made for, or add the classes to it",
            crate::images::listed_report(
                &format!(
                    "{} of {total} masks use classes the tier map {} does not list:",
                    unlisted.len(),
                    map.name
                ),
                &unlisted
            )
        );
    }
    let (runs, skipped_masks) = usable_or_stop(read, "masks", mask_failures)?;
    let mut all_ignored = Vec::new();
    let mut plan_images = Vec::new();
    let mut by_path: HashMap<String, ClassRuns> = HashMap::new();
    for (im, r, usable) in runs {
        if usable == 0 {
            all_ignored.push(im.path);
            continue;
        }
        by_path.insert(im.path.clone(), r);
        plan_images.push(im);
    }
    if plan_images.is_empty() {
        if !skipped_masks.is_empty() {
            bail!(
                "{}: no image has a usable mask ({} could not be used, {} are all ignored \
                 classes); no pixel can be labeled",
                masks.display(),
                skipped_masks.len(),
                all_ignored.len()
            );
        }
        bail!(
            "{}: every mask is all ignored classes; no pixel can be labeled",
            masks.display()
        );
    }
    let class_at = |image: &str, x: u32, y: u32| by_path[image].class_at(x, y);
    let allowed = |image: &str, x: u32, y: u32| map.tier(class_at(image, x, y)).is_some();
    let n_images = plan_images.len();
    let labels = sampled_labels(
        plan_images,
        settings,
        &allowed,
        &|a, b| map.compare(class_at(&a.image, a.x, a.y), class_at(&b.image, b.x, b.y)),
        &map.annotator(),
    )?;
    Ok(Autolabeled {
        labels,
        images: n_images,
        all_ignored,
        skipped_masks,
    })
}

/// Splits what was read per image into the usable and the failures ("path: why" each). Every
/// failure is named at once, so a large set is fixed in one pass, not one rerun per file; with
/// `Stop` any failure stops it. `what` names the files in the message ("masks").
pub(crate) fn usable_or_stop<T>(
    read: Vec<Result<T>>,
    what: &str,
    failures: MaskFailures,
) -> Result<(Vec<T>, Vec<String>)> {
    let total = read.len();
    let (usable, failed): (Vec<_>, Vec<_>) = read.into_iter().partition(Result::is_ok);
    let usable: Vec<T> = usable.into_iter().map(Result::unwrap).collect();
    let failed: Vec<String> = failed
        .into_iter()
        .map(|e| format!("{:#}", e.err().expect("partitioned")))
        .collect();
    if !failed.is_empty() && failures == MaskFailures::Stop {
        bail!(
            "{}\nfix or remove them, or pass --skip-unreadable to label the others",
            crate::images::listed_report(
                &format!("{} of {total} {what} could not be used:", failed.len()),
                &failed
            )
        );
    }
    Ok((usable, failed))
}

/// The planner's pairs on `images` (points only where `allowed`), each answered by `compare`
/// (t of points A and B: -1, 0 or 1), as automatic labels of `annotator`, sorted as `wrizz merge`
/// sorts.
pub(crate) fn sampled_labels(
    images: Vec<PlanImage>,
    settings: PlanSettings,
    allowed: PointFilter,
    compare: &(dyn Fn(&Endpoint, &Endpoint) -> i8 + Sync),
    annotator: &str,
) -> Result<Vec<PairLabel>> {
    let plan = Plan::new_filtered(images, settings, allowed)?;
    let mut labels: Vec<PairLabel> = plan
        .pairs
        .into_iter()
        .map(|p| PairLabel {
            answer: Answer::Ordinal(
                Ordinal::from_t(compare(&p.a, &p.b)).expect("compare gives -1, 0 or 1"),
            ),
            pair: p.id,
            kind: p.kind,
            a: p.a,
            b: p.b,
            annotator: annotator.to_string(),
            time: AUTO_TIME.to_string(),
            shown_ms: 0,
            repeat: false,
        })
        .collect();
    labels.sort_by(label_order);
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::PairKind;
    use image::{Rgb, RgbImage};

    const MAP: &str = r#"{"schema":1,"kind":"wrizz-tiers","name":"tiny","encoding":"rgb","tiers":3,
"classes":[{"name":"void","rgb":[0,0,0],"ignore":true},{"name":"road","rgb":[200,200,200],"tier":2},
{"name":"grass","rgb":[0,150,0],"tier":1},{"name":"tree","rgb":[0,60,0],"tier":0}]}"#;

    const COLOURS: [[u8; 3]; 4] = [[0, 0, 0], [200, 200, 200], [0, 150, 0], [0, 60, 0]];

    /// Image i's mask: vertical bands of classes, shifted by i, the top rows void.
    fn class_of(i: u32, x: u32, y: u32) -> usize {
        if y < 3 {
            0
        } else {
            1 + ((x / 4 + i) % 3) as usize
        }
    }

    fn dataset(n: u32, w: u32, h: u32) -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        for sub in ["images", "masks"] {
            std::fs::create_dir(dir.path().join(sub)).unwrap();
        }
        for i in 0..n {
            let img = RgbImage::from_fn(w, h, |x, y| Rgb([i as u8 * 20, x as u8, y as u8]));
            img.save(dir.path().join(format!("images/f{i}.png")))
                .unwrap();
            let mask = RgbImage::from_fn(w, h, |x, y| Rgb(COLOURS[class_of(i, x, y)]));
            mask.save(dir.path().join(format!("masks/f{i}.png")))
                .unwrap();
        }
        dir
    }

    fn map() -> TierMap {
        TierMap::parse(Path::new("tiny.json"), MAP.as_bytes()).unwrap()
    }

    fn settings(seed: u64) -> PlanSettings {
        PlanSettings {
            seed,
            bottom_bias: 0.9,
            ..PlanSettings::default()
        }
    }

    #[test]
    fn labels_agree_with_the_mask_tiers_and_avoid_ignored_pixels() {
        let d = dataset(6, 24, 16);
        let m = map();
        let s = PlanSettings {
            intra_per_image: 30,
            cross_per_image_pair: 20,
            ..settings(3)
        };
        let out = autolabel(&d.path().join("images"), &d.path().join("masks"), &m, s).unwrap();
        assert_eq!(out.images, 6);
        assert_eq!(out.labels.len(), 6 * 30 + 3 * 20);
        let tier = |image: &str, x: u32, y: u32| {
            let i: u32 = image[1..image.len() - 4].parse().unwrap();
            [None, Some(2), Some(1), Some(0)][class_of(i, x, y)]
        };
        for l in &out.labels {
            let ta = tier(&l.a.image, l.a.x, l.a.y).expect("no point on a void pixel");
            let tb = tier(&l.b.image, l.b.x, l.b.y).expect("no point on a void pixel");
            let t = l.answer.ordinal().unwrap().t();
            assert_eq!(t, (tb as i8 - ta as i8).signum(), "{l:?}");
            assert_eq!(l.annotator, "auto:tiny");
            l.validate().unwrap();
        }
        assert!(out.labels.iter().any(|l| l.kind == PairKind::Cross));
        let n = out.t_counts();
        assert!(n.iter().all(|&c| c > 0), "{n:?}");
    }

    #[test]
    fn default_density_and_same_seed_same_labels() {
        let d = dataset(5, 20, 12);
        let run = |seed| {
            autolabel(
                &d.path().join("images"),
                &d.path().join("masks"),
                &map(),
                settings(seed),
            )
            .unwrap()
            .labels
        };
        let a = run(1);
        // 1 intra per image, 1 cross per 2 images.
        assert_eq!(a.iter().filter(|l| l.kind == PairKind::Intra).count(), 5);
        assert_eq!(a.iter().filter(|l| l.kind == PairKind::Cross).count(), 2);
        assert_eq!(a, run(1));
        assert_ne!(a, run(2));
    }

    #[test]
    fn size_mismatch_and_all_void_masks() {
        let d = dataset(3, 20, 12);
        let (images, masks) = (d.path().join("images"), d.path().join("masks"));
        RgbImage::from_pixel(20, 12, Rgb([0, 0, 0]))
            .save(masks.join("f1.png"))
            .unwrap();
        let out = autolabel(&images, &masks, &map(), settings(0)).unwrap();
        assert_eq!(out.all_ignored, vec!["f1.png"]);
        assert!(out
            .labels
            .iter()
            .all(|l| l.a.image != "f1.png" && l.b.image != "f1.png"));

        RgbImage::new(19, 12).save(masks.join("f2.png")).unwrap();
        let e = format!(
            "{:#}",
            autolabel(&images, &masks, &map(), settings(0)).unwrap_err()
        );
        assert!(
            e.contains("f2.png") && e.contains("19x12") && e.contains("20x12"),
            "{e}"
        );
        std::fs::remove_file(masks.join("f2.png")).unwrap();
        let e = format!(
            "{:#}",
            autolabel(&images, &masks, &map(), settings(0)).unwrap_err()
        );
        assert!(e.contains("no mask for image f2.png"), "{e}");
    }
}
