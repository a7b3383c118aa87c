//! Checking label files and plans, optionally against the images: what `wrizz validate` reports.
//!
//! Every input is read in full and every problem is collected (bad lines as file:line), not just
//! the first. With an images folder, each image a file refers to must exist there with the size
//! and fingerprint the file claims (an empty fingerprint, from a CSV import, checks size only).

use anyhow::{bail, Result};
use rayon::prelude::*;
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::format::{Endpoint, PairId, PairLabel};
use super::plan::{Plan, PLAN_KIND};
use super::{csv as wcsv, files, shard};
use crate::images::{self, ImageInfo};

/// What `validate` found. Nothing is wrong when `problems` is empty.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Everything wrong, sorted; each names its file (and line).
    pub problems: Vec<String>,
    /// Not wrong, worth knowing (a torn last line after a crash).
    pub warnings: Vec<String>,
    /// Each file read, in input order, and what it holds ("12 labels", "39 planned pairs").
    pub files: Vec<(PathBuf, String)>,
    /// The images the files were checked against, when there were any.
    pub images: Option<ImagesChecked>,
}

/// Which images folder was used, where it came from and how many distinct images were looked at.
#[derive(Debug, Clone, PartialEq)]
pub struct ImagesChecked {
    pub root: PathBuf,
    /// The plan whose remembered `images_dir` gave `root` (None: given explicitly).
    pub from_plan: Option<PathBuf>,
    pub count: usize,
}

/// What one file says about one image.
#[derive(Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Claim {
    image: String,
    w: u32,
    h: u32,
    fp: String,
}

impl From<&Endpoint> for Claim {
    fn from(e: &Endpoint) -> Claim {
        Claim {
            image: e.image.clone(),
            w: e.w,
            h: e.h,
            fp: e.fp.clone(),
        }
    }
}

#[derive(Default)]
struct Checked {
    problems: Vec<String>,
    warnings: Vec<String>,
    /// How many endpoints of this file claim each (image, size, fp).
    claims: BTreeMap<Claim, usize>,
    what: String,
    /// For a plan that remembers its images: that folder, resolved against the plan's folder.
    images_dir: Option<PathBuf>,
    /// A plan's pairs.
    planned: Vec<PairId>,
    /// A label file's pairs, each with its A image.
    labeled: Vec<(PairId, String)>,
}

/// Checks `inputs` (shards, directories of shards, labels files, plans, CSVs). The images folder
/// is `images` when given, else the one remembered by the first plan among the inputs that
/// remembers one, else none (then only the files themselves are checked). An `images` that is
/// not a directory is an error, not a problem.
pub fn validate(inputs: &[PathBuf], images: Option<&Path>) -> Result<Report> {
    let mut report = Report::default();
    let mut paths = Vec::new();
    for p in inputs {
        if p.is_dir() {
            match shard::list_shards(p) {
                Ok(found) if found.is_empty() => report.problems.push(format!(
                    "{}: no shards (*.jsonl) in this directory",
                    p.display()
                )),
                Ok(found) => paths.extend(found),
                Err(e) => report.problems.push(format!("{e:#}")),
            }
        } else if p.exists() {
            paths.push(p.clone());
        } else {
            report
                .problems
                .push(format!("{}: no such file or directory", p.display()));
        }
    }
    let checked: Vec<(PathBuf, Checked)> = paths
        .par_iter()
        .map(|p| (p.clone(), check_file(p)))
        .collect();

    let root = match images {
        Some(dir) => Some((dir.to_path_buf(), None)),
        None => checked.iter().find_map(|(path, c)| {
            c.images_dir
                .as_ref()
                .map(|dir| (dir.clone(), Some(path.clone())))
        }),
    };
    if let Some((root, from_plan)) = root {
        if !root.is_dir() {
            match &from_plan {
                None => bail!("--images {}: not a directory", root.display()),
                Some(plan) => bail!(
                    "{} remembers its images in {}, which is not a directory; pass --images DIR",
                    plan.display(),
                    root.display()
                ),
            }
        }
        let count = check_against_images(&root, &checked, &mut report.problems);
        report.images = Some(ImagesChecked {
            root,
            from_plan,
            count,
        });
    }
    // Labels of pairs no given plan has: right points on the wrong plan, or points moved.
    let planned: HashSet<&PairId> = checked.iter().flat_map(|(_, c)| &c.planned).collect();
    if checked.iter().any(|(_, c)| !c.planned.is_empty()) {
        for (path, c) in &checked {
            let outside: Vec<_> = c
                .labeled
                .iter()
                .filter(|(id, _)| !planned.contains(id))
                .collect();
            if let Some((id, image)) = outside.first() {
                report.warnings.push(format!(
                    "{}: {} of {} labels are of pairs no given plan has (first: pair {id} on {image}); labels of another plan, or of points that moved",
                    path.display(),
                    outside.len(),
                    c.labeled.len()
                ));
            }
        }
    }
    for (path, c) in checked {
        report.problems.extend(c.problems);
        report.warnings.extend(c.warnings);
        report.files.push((path, c.what));
    }
    report.problems.sort();
    Ok(report)
}

/// Compares every claim with the image under `root`; returns how many distinct images it read.
fn check_against_images(
    root: &Path,
    checked: &[(PathBuf, Checked)],
    out: &mut Vec<String>,
) -> usize {
    let names: BTreeSet<&str> = checked
        .iter()
        .flat_map(|(_, c)| c.claims.keys().map(|k| k.image.as_str()))
        .collect();
    let facts: HashMap<&str, Result<ImageInfo, String>> = names
        .par_iter()
        .map(|&name| {
            let path = images::resolve(root, name);
            let info = if path.is_file() {
                images::image_info(&path).map_err(|e| format!("{e:#}"))
            } else {
                Err(format!("missing from {}", root.display()))
            };
            (name, info)
        })
        .collect();
    for (path, c) in checked {
        let file = path.display();
        // The file's own name, for "plan.json records ...": its path already leads the line.
        let name = path
            .file_name()
            .map_or(file.to_string(), |n| n.to_string_lossy().into());
        for (claim, uses) in &c.claims {
            let used = if *uses == 1 {
                "1 use".to_string()
            } else {
                format!("{uses} uses")
            };
            let image = &claim.image;
            match &facts[image.as_str()] {
                Err(why) => out.push(format!("{file}: image {image} {why} ({used})")),
                Ok(info) if (info.width, info.height) != (claim.w, claim.h) => {
                    let now = (info.width, info.height);
                    let path = images::resolve(root, image);
                    let note = images::sideways_record_note(&path, (claim.w, claim.h), now)
                        .map_or(String::new(), |n| format!(": {n}"));
                    out.push(format!(
                        "{file}: image {image} is {}x{} now, and {name} records {}x{} ({used}){note}",
                        now.0, now.1, claim.w, claim.h
                    ))
                }
                Ok(info) if !claim.fp.is_empty() && info.fingerprint != claim.fp => {
                    out.push(format!(
                    "{file}: image {image} changed: its fingerprint is {} now, and {name} records {} ({used})",
                    info.fingerprint, claim.fp
                ))
                }
                Ok(_) => {}
            }
        }
    }
    facts.len()
}

fn check_file(path: &Path) -> Checked {
    let mut out = Checked::default();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        _ if files::reads_as_shard(path) => match shard::check_shard(path) {
            Ok((contents, errors)) => {
                out.problems.extend(errors);
                out.warnings.extend(contents.warnings.iter().cloned());
                add_labels(&mut out, Ok(contents.effective_labels()));
            }
            Err(e) => out.problems.push(format!("{e:#}")),
        },
        Some("csv") => {
            // Read as `wrizz import` reads it by default: border points clamped, and told.
            let opts = wcsv::ImportOptions {
                clamp: true,
                ..Default::default()
            };
            let parsed = crate::fsio::read_named(path)
                .and_then(|b| wcsv::import_csv_counted(path, &b, &opts, None));
            if let Ok(read) = &parsed {
                if let Some(first) = &read.first_clamped {
                    out.warnings.push(format!(
                        "{}: {} on or past the border, which `wrizz import` clamps into their images as the reference's loader does (first at {first}; `wrizz import --strict` rejects them)",
                        path.display(),
                        crate::count(read.clamped, "point", "points")
                    ));
                }
                if let Some(first) = &read.first_merged {
                    out.warnings.push(format!(
                        "{}: {} whose two points clamping puts on one pixel, which `wrizz import` leaves out (first at {first})",
                        path.display(),
                        crate::count(read.merged_by_clamp, "intra pair", "intra pairs")
                    ));
                }
            }
            add_labels(&mut out, parsed.map(|read| read.labels));
        }
        _ if is_plan(path) => match Plan::load(path) {
            Ok(plan) => {
                out.what = format!("{} planned pairs", plan.pairs.len());
                out.images_dir = plan.images_dir_from(path);
                for im in &plan.images {
                    let c = Claim {
                        image: im.path.clone(),
                        w: im.w,
                        h: im.h,
                        fp: im.fp.clone(),
                    };
                    // Listed images are checked even if no pair uses them.
                    out.claims.entry(c).or_default();
                }
                for p in &plan.pairs {
                    for e in [&p.a, &p.b] {
                        *out.claims.entry(e.into()).or_default() += 1;
                    }
                    out.planned.push(p.id.clone());
                }
            }
            Err(e) => out.problems.push(format!("{e:#}")),
        },
        _ => match files::read_labels_file_full(path) {
            Ok(file) => {
                // Set-aside labels name images too; they are checked alike.
                let (kept, aside) = (file.labels.len(), file.set_aside.len());
                let mut all = file.labels;
                all.extend(file.set_aside);
                add_labels(&mut out, Ok(all));
                if aside > 0 {
                    out.what = format!(
                        "{}, {aside} set aside",
                        crate::count(kept, "label", "labels")
                    );
                }
            }
            Err(e) => add_labels(&mut out, Err(e)),
        },
    }
    out
}

// Every label file kind ends the same way: count its labels and claim both endpoints.
fn add_labels(out: &mut Checked, labels: Result<Vec<PairLabel>>) {
    match labels {
        Ok(labels) => {
            out.what = crate::count(labels.len(), "label", "labels");
            for l in &labels {
                for e in [&l.a, &l.b] {
                    *out.claims.entry(e.into()).or_default() += 1;
                }
                out.labeled.push((l.pair.clone(), l.a.image.clone()));
            }
        }
        Err(e) => out.problems.push(format!("{e:#}")),
    }
}

fn is_plan(path: &Path) -> bool {
    #[derive(serde::Deserialize)]
    struct Kind {
        kind: Option<String>,
    }
    std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice::<Kind>(&b).ok())
        .and_then(|k| k.kind)
        .is_some_and(|k| k == PLAN_KIND)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::plan::PlanSettings;

    fn write_images(dir: &Path, n: u8) {
        std::fs::create_dir_all(dir).unwrap();
        for i in 0..n {
            let img =
                image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([i * 40, x as u8, y as u8]));
            img.save(dir.join(format!("im{i}.png"))).unwrap();
        }
    }

    #[test]
    fn labels_off_the_plan_and_border_points_of_a_csv_are_told() {
        use crate::labels::format::{Answer, Ordinal};
        let t = tempfile::tempdir().unwrap();
        let images = t.path().join("images");
        write_images(&images, 4);
        let plan_path = t.path().join("plan.json");
        let plan = Plan::for_directory(&images, PlanSettings::default()).unwrap();
        plan.save(&plan_path).unwrap();
        let p = &plan.pairs[0];
        let label = |a: &Endpoint, b: &Endpoint| PairLabel {
            pair: PairId::of(&a.image, a.point(), &b.image, b.point()),
            kind: p.kind,
            a: a.clone(),
            b: b.clone(),
            answer: Answer::Ordinal(Ordinal::BMore),
            annotator: "x".into(),
            time: String::new(),
            shown_ms: 0,
            repeat: false,
        };
        // The second label's B point moved one pixel: a pair the plan does not have.
        let mut moved = p.b.clone();
        moved.y = (moved.y + 1) % moved.h;
        let labels_path = t.path().join("labels.json");
        crate::labels::files::write_labels_file(
            &labels_path,
            &[label(&p.a, &p.b), label(&p.a, &moved)],
        )
        .unwrap();
        let report = validate(&[plan_path.clone(), labels_path.clone()], Some(&images)).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        assert!(
            report
                .warnings
                .iter()
                .any(|w| w.contains("labels.json: 1 of 2 labels are of pairs no given plan has")),
            "{:?}",
            report.warnings
        );
        // Without a plan there is nothing to compare with.
        let report = validate(std::slice::from_ref(&labels_path), Some(&images)).unwrap();
        assert!(report.warnings.is_empty(), "{:?}", report.warnings);

        // A CSV point on the border: what import clamps is a warning, not a problem.
        let csv = t.path().join("x.csv");
        std::fs::write(
            &csv,
            "imageA_name,imageB_name,width,height,labels\nim0.png,im1.png,16,12,\"(0,16,3,1,2,2,1)\"\n",
        )
        .unwrap();
        let report = validate(std::slice::from_ref(&csv), Some(&images)).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        assert!(
            report
                .warnings
                .iter()
                .any(|w| w.contains("1 point on or past the border") && w.contains("x.csv:2")),
            "{:?}",
            report.warnings
        );
    }

    #[test]
    fn a_plan_that_remembers_its_images_is_checked_against_them() {
        let t = tempfile::tempdir().unwrap();
        let images = t.path().join("data/images");
        write_images(&images, 4);
        let plan_path = t.path().join("plans/plan.json");
        let mut plan = Plan::for_directory(&images, PlanSettings::default()).unwrap();
        plan.set_images_dir(&images, &plan_path).unwrap();
        plan.save(&plan_path).unwrap();

        let report = validate(std::slice::from_ref(&plan_path), None).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        let checked = report.images.expect("images checked");
        assert_eq!(checked.count, 4);
        assert_eq!(checked.from_plan.as_deref(), Some(plan_path.as_path()));
        assert_eq!(
            report.files,
            vec![(plan_path.clone(), "6 planned pairs".to_string())]
        );

        // A changed image is found without --images.
        std::fs::remove_file(images.join("im1.png")).unwrap();
        let report = validate(std::slice::from_ref(&plan_path), None).unwrap();
        assert_eq!(report.problems.len(), 1, "{:?}", report.problems);
        assert!(
            report.problems[0].contains("im1.png missing"),
            "{:?}",
            report.problems
        );

        // An explicit folder wins over the remembered one.
        let other = t.path().join("other");
        write_images(&other, 4);
        let report = validate(std::slice::from_ref(&plan_path), Some(&other)).unwrap();
        assert!(report.problems.is_empty(), "{:?}", report.problems);
        assert_eq!(report.images.unwrap().from_plan, None);
    }

    #[test]
    fn a_plan_older_than_exif_orientation_is_told_from_a_changed_image() {
        let t = tempfile::tempdir().unwrap();
        let images = t.path().join("images");
        std::fs::create_dir_all(&images).unwrap();
        // Planned at their stored size, as before wrizz turned images upright.
        let planned = ["a.png", "b.png"].map(|name| {
            let path = images.join(name);
            crate::images::write_sideways(&path, "png");
            crate::labels::plan::PlanImage {
                path: name.into(),
                w: 32,
                h: 16,
                fp: crate::images::fingerprint_file(&path).unwrap(),
            }
        });
        let plan_path = t.path().join("plan.json");
        Plan::new(planned.to_vec(), PlanSettings::default())
            .unwrap()
            .save(&plan_path)
            .unwrap();
        let report = validate(std::slice::from_ref(&plan_path), Some(&images)).unwrap();
        assert_eq!(report.problems.len(), 2, "{:?}", report.problems);
        for p in &report.problems {
            assert!(
                p.contains("is 16x32 now, and plan.json records 32x16")
                    && p.contains("stored sideways (32x16) with an EXIF orientation"),
                "{p}"
            );
        }
    }

    #[test]
    fn without_a_remembered_folder_only_the_files_are_checked() {
        let t = tempfile::tempdir().unwrap();
        let images = t.path().join("images");
        write_images(&images, 2);
        let plan_path = t.path().join("plan.json");
        Plan::for_directory(&images, PlanSettings::default())
            .unwrap()
            .save(&plan_path)
            .unwrap();
        let report = validate(std::slice::from_ref(&plan_path), None).unwrap();
        assert!(report.problems.is_empty() && report.images.is_none());

        let missing = t.path().join("gone.json");
        let report = validate(&[plan_path, missing], None).unwrap();
        assert_eq!(report.problems.len(), 1);
        assert!(
            report.problems[0].contains("gone.json: no such file"),
            "{:?}",
            report.problems
        );
        let err = validate(&[], Some(&t.path().join("nowhere"))).unwrap_err();
        assert!(err.to_string().contains("nowhere"), "{err}");
    }
}
