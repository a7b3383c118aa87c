//! `wrizz validate`: check shards, labels files, plans and CSVs, optionally against the images.

use anyhow::{bail, Result};
use rayon::prelude::*;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use crate::labels::format::{Endpoint, PairLabel};
use crate::labels::plan::Plan;
use crate::labels::{csv as wcsv, files, shard};

/// Arguments of `wrizz validate`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Every file is read in full and every problem is listed (bad lines with file:line). With \
--images, each image a pair or label refers to must exist there with the same size and \
fingerprint (labels imported from CSV without --images have no fingerprint; only their size is \
checked). Exits 1 if anything is wrong.")]
pub struct Args {
    /// Shards (*.jsonl), directories of shards, labels files, plans, CSV files.
    #[arg(required = true, value_name = "FILES")]
    pub inputs: Vec<PathBuf>,
    /// The images folder the labels and plans refer to.
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
}

/// What one file says about one image.
#[derive(Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Claim {
    image: String,
    w: u32,
    h: u32,
    fp: String,
}

#[derive(Default)]
struct Checked {
    problems: Vec<String>,
    /// Not wrong, worth knowing (a torn last line after a crash).
    warnings: Vec<String>,
    /// How many endpoints of this file claim each (image, size, fp).
    claims: BTreeMap<Claim, usize>,
    what: String,
}

fn claim(e: &Endpoint) -> Claim {
    Claim {
        image: e.image.clone(),
        w: e.w,
        h: e.h,
        fp: e.fp.clone(),
    }
}

fn check_file(path: &Path) -> Checked {
    let mut out = Checked::default();
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    let add = |out: &mut Checked, e: &Endpoint| *out.claims.entry(claim(e)).or_default() += 1;
    // Every label file kind ends the same way: count its labels and claim both endpoints.
    let add_labels = |out: &mut Checked, labels: Result<Vec<PairLabel>>| match labels {
        Ok(labels) => {
            out.what = format!("{} labels", labels.len());
            for l in &labels {
                add(out, &l.a);
                add(out, &l.b);
            }
        }
        Err(e) => out.problems.push(format!("{e:#}")),
    };
    match ext.as_deref() {
        Some(shard::SHARD_EXTENSION) => match shard::check_shard(path) {
            Ok((contents, errors)) => {
                out.problems.extend(errors);
                out.warnings.extend(contents.warnings.iter().cloned());
                add_labels(&mut out, Ok(contents.effective_labels()));
            }
            Err(e) => out.problems.push(format!("{e:#}")),
        },
        Some("csv") => {
            let parsed = crate::labels::io::read_named(path)
                .and_then(|b| wcsv::import_csv(path, &b, &wcsv::ImportOptions::default(), None));
            add_labels(&mut out, parsed);
        }
        _ if is_plan(path) => match Plan::load(path) {
            Ok(plan) => {
                out.what = format!("{} planned pairs", plan.pairs.len());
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
                    add(&mut out, &p.a);
                    add(&mut out, &p.b);
                }
            }
            Err(e) => out.problems.push(format!("{e:#}")),
        },
        _ => add_labels(&mut out, files::read_labels_file(path)),
    }
    out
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
        .is_some_and(|k| k == crate::labels::plan::PLAN_KIND)
}

pub fn run(args: Args) -> Result<()> {
    let mut paths = Vec::new();
    let mut problems = Vec::new();
    for p in &args.inputs {
        if p.is_dir() {
            match shard::list_shards(p) {
                Ok(found) if found.is_empty() => problems.push(format!(
                    "{}: no shards (*.jsonl) in this directory",
                    p.display()
                )),
                Ok(found) => paths.extend(found),
                Err(e) => problems.push(format!("{e:#}")),
            }
        } else if p.exists() {
            paths.push(p.clone());
        } else {
            problems.push(format!("{}: no such file or directory", p.display()));
        }
    }
    let checked: Vec<(PathBuf, Checked)> = paths
        .par_iter()
        .map(|p| (p.clone(), check_file(p)))
        .collect();

    let mut images_checked = 0;
    if let Some(root) = &args.images {
        if !root.is_dir() {
            bail!("--images {}: not a directory", root.display());
        }
        let names: BTreeSet<&str> = checked
            .iter()
            .flat_map(|(_, c)| c.claims.keys().map(|k| k.image.as_str()))
            .collect();
        let facts: HashMap<&str, Result<crate::images::ImageInfo, String>> = names
            .par_iter()
            .map(|&name| {
                let path = crate::images::resolve(root, name);
                let info = if path.is_file() {
                    crate::images::image_info(&path).map_err(|e| format!("{e:#}"))
                } else {
                    Err(format!("missing from {}", root.display()))
                };
                (name, info)
            })
            .collect();
        images_checked = facts.len();
        for (path, c) in &checked {
            for (claim, uses) in &c.claims {
                let used = if *uses == 1 {
                    "1 use".to_string()
                } else {
                    format!("{uses} uses")
                };
                let file = path.display();
                match &facts[claim.image.as_str()] {
                    Err(why) => problems.push(format!("{file}: image {} {why} ({used})", claim.image)),
                    Ok(info) if (info.width, info.height) != (claim.w, claim.h) => problems.push(format!(
                        "{file}: image {} is {}x{} but the file says {}x{} ({used})",
                        claim.image, info.width, info.height, claim.w, claim.h
                    )),
                    Ok(info) if !claim.fp.is_empty() && info.fingerprint != claim.fp => {
                        problems.push(format!(
                            "{file}: image {} changed: fingerprint {} but the file says {} ({used})",
                            claim.image, info.fingerprint, claim.fp
                        ))
                    }
                    Ok(_) => {}
                }
            }
        }
    }
    for (_, c) in &checked {
        problems.extend(c.problems.iter().cloned());
        for w in &c.warnings {
            eprintln!("warning: {w}");
        }
    }
    problems.sort();
    for p in &problems {
        println!("{p}");
    }
    if !problems.is_empty() {
        bail!(
            "{} problem{} in {} input{}",
            problems.len(),
            if problems.len() == 1 { "" } else { "s" },
            args.inputs.len(),
            if args.inputs.len() == 1 { "" } else { "s" }
        );
    }
    for (path, c) in &checked {
        println!("ok: {} ({})", path.display(), c.what);
    }
    if args.images.is_some() {
        println!(
            "all {} files agree with {images_checked} images",
            checked.len()
        );
    }
    Ok(())
}
