//! `wrizz plan`: sample point pairs on a folder of images into a plan file, or add one round of
//! pairs to a plan (`--select random|active --budget N`).

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

use crate::labels::format::{PairKind, PairLabel, PlannedPair};
use crate::labels::plan::{random_round, scan_images_with, scan_listed_with, Plan, PlanSettings};

/// How `--select` picks a round's pairs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Select {
    /// At random (the paper's protocol); the first round, before any model exists.
    Random,
    /// Where the --model run's committee (student, teacher, flipped images) disagrees most.
    Active,
}

/// Arguments of `wrizz plan`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Defaults follow the paper: per image one intra-image pair (points at least 5% of min(W, H) \
apart), per two images one cross-image pair: 3 pairs per 2 images. The same seed and images give \
a byte-identical plan. If -o already exists (or with --extend OLD), its pairs are kept exactly \
and only images it does not have are planned, with its settings.

Rounds: with --select and --budget N, the plan (-o, or --extend OLD; a new one when neither \
exists) keeps its pairs exactly and gets N new pairs, 2 intra : 1 cross, at most 2 intra pairs \
per image and 1 cross pair per image pair, with its separation and bottom bias. --select random \
draws them at random; --select active --model RUN scores random candidates by how much RUN's \
predictions disagree (ordinal BALD) and takes the best, with a --random-mix share at random. \
New images are added to the plan's list without pairs. The loop, in docs/labeling.md:
  wrizz plan images -o plan.json --select random --budget 200
  wrizz label plan.json -n alice --shard-dir labels
  wrizz train --plan plan.json --labels labels --out runs/r1
  wrizz plan images -o plan.json --select active --budget 200 --model runs/r1 --labels labels")]
pub struct Args {
    /// Folder of images (searched recursively for png, jpg, jpeg, tif, tiff).
    pub images: PathBuf,
    /// Plan file to write.
    #[arg(short, long, value_name = "PLAN.json")]
    pub output: PathBuf,
    /// Keep this plan's pairs and settings and add pairs for new images only [default: -o if it
    /// exists].
    #[arg(long, value_name = "OLD_PLAN")]
    pub extend: Option<PathBuf>,
    /// Plan from scratch even if -o exists (labels of the old pairs will match no planned pair).
    #[arg(long, conflicts_with = "extend")]
    pub overwrite: bool,
    /// Plan the readable images when some cannot be read (corrupt, truncated, not an image),
    /// naming each; without it they stop the plan. `wrizz plan` again adds their pairs once they
    /// are fixed.
    #[arg(long)]
    pub skip_unreadable: bool,
    /// Plan only the images FILE lists, relative to the folder: one path per line, or a .csv
    /// whose first column is the image (a header row first), as the WayFAST dataset's index
    /// lists its colour frames beside their depth and traction images.
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,
    /// Random seed [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Intra-image pairs per image [default: 1].
    #[arg(long, value_name = "N")]
    pub intra_per_image: Option<u32>,
    /// Cross-image pairs per randomly paired couple of images [default: 1].
    #[arg(long, value_name = "N")]
    pub cross_per_image_pair: Option<u32>,
    /// Minimum distance between an intra pair's points, as a fraction of min(W, H)
    /// [default: 0.05].
    #[arg(allow_negative_numbers = true, long, value_name = "F", value_parser = crate::train::config::ranges::probability)]
    pub min_separation: Option<f64>,
    /// Fraction of points forced into the bottom half of the image, where the ground is; the
    /// rest are uniform (the paper uses 0.9 on RUGD) [default: 0].
    #[arg(allow_negative_numbers = true, long, value_name = "F", value_parser = crate::train::config::ranges::probability)]
    pub bottom_bias: Option<f64>,
    /// Fraction of pairs marked `overlap`, to be labeled by a second annotator for agreement
    /// [default: 0].
    #[arg(allow_negative_numbers = true, long, value_name = "F", value_parser = crate::train::config::ranges::probability)]
    pub overlap: Option<f64>,
    /// Fraction of pairs marked `repeat`: `wrizz label` shows them a second time to the same
    /// annotator later in the session, and `wrizz stats` reports self-agreement [default: 0].
    #[arg(allow_negative_numbers = true, long, value_name = "F", value_parser = crate::train::config::ranges::probability)]
    pub repeat: Option<f64>,
    /// Add one round of --budget pairs to the plan instead of planning new images: random, or
    /// active (needs --model). --seed then seeds the round [default: the plan's seed].
    #[arg(long, value_enum, requires = "budget")]
    pub select: Option<Select>,
    /// Pairs to add in the round (with --select).
    #[arg(allow_negative_numbers = true, long, value_name = "N", requires = "select", value_parser = crate::train::config::ranges::at_least_one)]
    pub budget: Option<usize>,
    /// A trained run directory (or checkpoint) from `wrizz train`, for --select active.
    // Without a round nothing runs the model: a usage error, as --random-mix without --select.
    #[arg(long, value_name = "RUN", requires = "select")]
    pub model: Option<PathBuf>,
    /// Share of an active round drawn at random, so the labels stay representative
    /// [default: 0.25]. Only with --select active.
    #[arg(allow_negative_numbers = true, long, value_name = "F", requires = "select", value_parser = crate::train::config::ranges::probability)]
    pub random_mix: Option<f64>,
    /// Labels so far, to fit how sharply the annotators answer (shards, folders of shards,
    /// labels files) [default: the label files the --model run trained on, if still there].
    #[arg(long, value_name = "FILE", num_args = 1..)]
    pub labels: Vec<PathBuf>,
}

impl Args {
    fn settings(&self) -> PlanSettings {
        let d = PlanSettings::default();
        PlanSettings {
            seed: self.seed.unwrap_or(d.seed),
            intra_per_image: self.intra_per_image.unwrap_or(d.intra_per_image),
            cross_per_image_pair: self.cross_per_image_pair.unwrap_or(d.cross_per_image_pair),
            min_separation: self.min_separation.unwrap_or(d.min_separation),
            bottom_bias: self.bottom_bias.unwrap_or(d.bottom_bias),
            overlap: self.overlap.unwrap_or(d.overlap),
            repeat: self.repeat.unwrap_or(d.repeat),
        }
    }

    // Flags given that differ from the plan being extended: extending keeps its settings.
    fn clashes(&self, old: &PlanSettings, with_seed: bool) -> Vec<String> {
        let mut out = Vec::new();
        let mut check = |flag: &str, given: Option<String>, had: String| {
            if let Some(g) = given {
                if g != had {
                    out.push(format!("{flag} {g} (the plan has {had})"));
                }
            }
        };
        check(
            "--seed",
            self.seed.filter(|_| with_seed).map(|v| v.to_string()),
            old.seed.to_string(),
        );
        check(
            "--intra-per-image",
            self.intra_per_image.map(|v| v.to_string()),
            old.intra_per_image.to_string(),
        );
        check(
            "--cross-per-image-pair",
            self.cross_per_image_pair.map(|v| v.to_string()),
            old.cross_per_image_pair.to_string(),
        );
        check(
            "--min-separation",
            self.min_separation.map(|v| v.to_string()),
            old.min_separation.to_string(),
        );
        check(
            "--bottom-bias",
            self.bottom_bias.map(|v| v.to_string()),
            old.bottom_bias.to_string(),
        );
        check(
            "--overlap",
            self.overlap.map(|v| v.to_string()),
            old.overlap.to_string(),
        );
        check(
            "--repeat",
            self.repeat.map(|v| v.to_string()),
            old.repeat.to_string(),
        );
        out
    }
}

/// `--extend OLD -o OUT` writes OLD's extension to OUT: when OUT is another plan (one that
/// annotators may be labeling), that would silently swap its pairs for OLD's.
fn refuse_replacing_another_plan(old: &Path, out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    let same_file = match (old.canonicalize(), out.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    let same_bytes =
        || matches!((std::fs::read(old), std::fs::read(out)), (Ok(a), Ok(b)) if a == b);
    if same_file || same_bytes() {
        return Ok(());
    }
    bail!(
        "{out} already exists and is not {old}: extending {old} into it would replace the pairs \
         it holds; give -o a new file, or leave out --extend to extend {out} itself (an existing \
         -o is extended), or move {out} away first",
        out = out.display(),
        old = old.display(),
    )
}

pub fn run(args: Args) -> Result<()> {
    // Before the images are read: a labels file or CSV at -o is never replaced by a plan.
    crate::labels::files::check_output(&args.output, crate::labels::files::FileKind::Plan)?;
    if let Some(old) = &args.extend {
        refuse_replacing_another_plan(old, &args.output)?;
    }
    let base = match (&args.extend, args.overwrite) {
        (Some(old), _) => Some(old.clone()),
        (None, false) if args.output.exists() => Some(args.output.clone()),
        _ => None,
    };
    let old = match &base {
        Some(p) => Some(Plan::load(p)?),
        None => None,
    };
    if let (Some(old), Some(p)) = (&old, &base) {
        check_same_images_dir(old, p, &args.images)?;
        // A round's --seed seeds the round, not the plan.
        let clashes = args.clashes(&old.settings, args.select.is_none());
        if !clashes.is_empty() {
            bail!(
                "{} already exists and extending it keeps its settings, but you asked for {}; \
                 drop those flags, write a new plan with another -o, or pass --overwrite",
                p.display(),
                clashes.join(", ")
            );
        }
    } else {
        args.settings().check()?;
        // A round takes its pairs from --budget; planning images takes them from these.
        if args.select.is_none() {
            args.settings().check_gives_pairs()?;
        }
    }
    if let Some(select) = args.select {
        check_round_flags(&args, select)?;
    }

    let listed = match &args.image_list {
        Some(file) => Some(crate::images::list::read_image_list(file)?),
        None => None,
    };
    let bar = crate::cli::progress::bar("reading images");
    let (found, tick) = (|n| bar.set_length(n as u64), || bar.inc(1));
    let scan = match listed {
        Some(listed) => scan_listed_with(&args.images, listed, &found, &tick)?,
        None => scan_images_with(&args.images, &found, &tick)?,
    };
    bar.finish_and_clear();
    let images = readable_images(
        scan,
        args.skip_unreadable,
        "plan the others",
        "they get no pairs (--skip-unreadable); once they are fixed, `wrizz plan` again adds their pairs",
    )?;

    if let Some(select) = args.select {
        return run_round(&args, select, old, base.as_deref(), images);
    }
    let mut plan = match (old, &base) {
        (Some(old), Some(p)) => {
            let kept = old.pairs.len();
            let (plan, report) = old.extend(images)?;
            println!(
                "extending {}: kept {}, {}, {}",
                p.display(),
                crate::count(kept, "pair", "pairs"),
                crate::count(report.new_images.len(), "new image", "new images"),
                crate::count(report.new_pairs, "new pair", "new pairs")
            );
            warn_about(&report, &args.images);
            plan
        }
        _ => Plan::new(images, args.settings())?,
    };
    save_and_summarise(&mut plan, &args.images, &args.output)
}

/// Extending `old` (saved at `path`) from another folder than the one it was planned on would
/// mix image paths relative to two folders, and its old images would look missing. A folder
/// that no longer exists is not compared: the images may have moved without the plan.
fn check_same_images_dir(old: &Plan, path: &Path, images: &Path) -> Result<()> {
    let Some(planned) = old.images_dir_from(path) else {
        return Ok(());
    };
    let (Ok(was), Ok(now)) = (
        std::fs::canonicalize(&planned),
        std::fs::canonicalize(images),
    ) else {
        return Ok(());
    };
    if was != now {
        bail!(
            "{} was planned on the images in {}, not {}; extending it would mix paths relative \
             to two folders. Give {} again, write a new plan with another -o, or pass --overwrite",
            path.display(),
            planned.display(),
            images.display(),
            planned.display()
        );
    }
    Ok(())
}

/// The images of `scan` to work on. Unreadable ones stop the command, all named, unless
/// `skip_unreadable`: then they are named in a warning and left out. `instead` ends "pass
/// --skip-unreadable to ..."; `left_out` says what that costs them (plan's and autolabel's).
pub fn readable_images(
    scan: crate::labels::plan::Scan,
    skip_unreadable: bool,
    instead: &str,
    left_out: &str,
) -> Result<Vec<crate::labels::plan::PlanImage>> {
    if scan.unreadable.is_empty() {
        return Ok(scan.images);
    }
    let report = crate::images::unreadable_report(&scan.unreadable, scan.total());
    if !skip_unreadable {
        bail!("{report}\nfix or remove them, or pass --skip-unreadable to {instead}");
    }
    eprintln!("warning: {report}\n{left_out}");
    Ok(scan.images)
}

fn warn_about(report: &crate::labels::plan::ExtendReport, images: &Path) {
    for m in &report.missing_images {
        eprintln!(
            "warning: {m} is in the plan but not in {} (its pairs are kept)",
            images.display()
        );
    }
    for c in &report.changed_images {
        eprintln!(
            "warning: {c} changed since it was planned (its pairs are kept; run `wrizz validate` on your labels)"
        );
    }
}

fn save_and_summarise(plan: &mut Plan, images: &Path, output: &Path) -> Result<()> {
    // Remembered so `label`, `validate`, `train --plan` and `eval --plan` need no --images.
    plan.set_images_dir(images, output)?;
    plan.save(output)?;
    let (intra, cross) = plan.counts();
    println!(
        "{}, {} ({intra} intra, {cross} cross), {} marked overlap",
        crate::count(plan.images.len(), "image", "images"),
        crate::count(plan.pairs.len(), "pair", "pairs"),
        plan.overlap_count()
    );
    if plan.repeat_count() > 0 {
        println!(
            "{} marked repeat (shown again to the same annotator)",
            crate::count(plan.repeat_count(), "pair", "pairs")
        );
    }
    println!("wrote {}", output.display());
    Ok(())
}

/// Flag mistakes of a round, caught before the images are read. (--budget and --random-mix
/// are range-checked by their parsers.)
fn check_round_flags(args: &Args, select: Select) -> Result<()> {
    if args.random_mix.is_some() && select == Select::Random {
        crate::bail_usage!(
            "--random-mix is the share of an active round drawn at random; --select random \
             draws every pair at random already: drop it, or use --select active"
        );
    }
    // The command line first, so a wrong one is a usage error in every build.
    match (select, &args.model) {
        (Select::Active, None) => crate::bail_usage!(
            "--select active needs --model RUN, a run directory from `wrizz train` on the labels \
             so far; for a first round, before any model exists, use --select random"
        ),
        (Select::Random, Some(_)) => crate::bail_usage!(
            "--model is only used by --select active; drop it, or use --select active"
        ),
        _ => {}
    }
    if select == Select::Active && !cfg!(feature = "train") {
        bail!(
            "--select active runs the model, and {}; --select random works in this build",
            super::train::NO_TRAIN_FEATURE
        );
    }
    match &args.model {
        Some(m) if !m.exists() => bail!(
            "--model {}: no such run directory or checkpoint (give a run directory from \
             `wrizz train`, or its best.safetensors)",
            m.display()
        ),
        _ => Ok(()),
    }
}

/// `--select`: the plan (or a new one) with one more round of pairs.
fn run_round(
    args: &Args,
    select: Select,
    old: Option<Plan>,
    base: Option<&Path>,
    images: Vec<crate::labels::plan::PlanImage>,
) -> Result<()> {
    let budget = args.budget.expect("clap: --select requires --budget");
    let (mut plan, report) = match old {
        Some(old) => old.with_images(images)?,
        None => (
            Plan::without_pairs(images, args.settings())?,
            Default::default(),
        ),
    };
    warn_about(&report, &args.images);
    let seed = args.seed.unwrap_or(plan.settings.seed);
    let kept = plan.pairs.len();
    let round = match select {
        Select::Random => random_round(&selectable(&plan, &report), budget, seed)?,
        Select::Active => {
            let model = args.model.as_deref().expect("checked: active has --model");
            let labels = if args.labels.is_empty() {
                model_label_files(model)
            } else {
                args.labels.clone()
            };
            let labels = if labels.is_empty() {
                eprintln!(
                    "note: no labels to fit the answer scale on (pass --labels); using the default"
                );
                Vec::new()
            } else {
                crate::labels::files::load_labels(&labels)?
            };
            active_round(
                &selectable(&plan, &report),
                &args.images,
                model,
                &labels,
                budget,
                args.random_mix
                    .unwrap_or(crate::labels::plan::DEFAULT_RANDOM_MIX),
                seed,
            )?
        }
    };
    let (intra, cross) = kinds(&round);
    let what = format!(
        "{} round of {} ({intra} intra, {cross} cross)",
        match select {
            Select::Active => "an active",
            Select::Random => "a random",
        },
        crate::count(intra + cross, "pair", "pairs")
    );
    plan.pairs.extend(round);
    plan.check()?;
    match base {
        Some(p) => println!(
            "extending {}: kept {}, added {what}",
            p.display(),
            crate::count(kept, "pair", "pairs")
        ),
        None => println!("a new plan with {what}"),
    }
    save_and_summarise(&mut plan, &args.images, &args.output)
}

fn kinds(pairs: &[PlannedPair]) -> (usize, usize) {
    let intra = pairs.iter().filter(|p| p.kind == PairKind::Intra).count();
    (intra, pairs.len() - intra)
}

/// The plan a round picks from: only images found unchanged on disk (new pairs on a missing or
/// changed image could not be labeled as planned).
fn selectable(plan: &Plan, report: &crate::labels::plan::ExtendReport) -> Plan {
    let mut out = plan.clone();
    out.images.retain(|i| {
        !report.missing_images.contains(&i.path) && !report.changed_images.contains(&i.path)
    });
    out
}

#[cfg(feature = "train")]
fn model_label_files(model: &Path) -> Vec<PathBuf> {
    crate::train::active::training_label_files(model)
}

#[cfg(not(feature = "train"))]
fn model_label_files(_model: &Path) -> Vec<PathBuf> {
    Vec::new()
}

/// One active round for `plan` (shared with `wrizz label --model`).
#[cfg(feature = "train")]
pub fn active_round(
    plan: &Plan,
    images_dir: &Path,
    model: &Path,
    labels: &[PairLabel],
    budget: usize,
    random_mix: f64,
    seed: u64,
) -> Result<Vec<PlannedPair>> {
    crate::train::active::select_round(&crate::train::active::RoundRequest {
        model,
        plan,
        images_dir,
        labels,
        budget,
        random_mix,
        seed,
    })
}

/// Without `train` no model can score pairs.
#[cfg(not(feature = "train"))]
pub fn active_round(
    _plan: &Plan,
    _images_dir: &Path,
    _model: &Path,
    _labels: &[PairLabel],
    _budget: usize,
    _random_mix: f64,
    _seed: u64,
) -> Result<Vec<PlannedPair>> {
    bail!(
        "active selection runs the model, and {}; --select random works in this build",
        super::train::NO_TRAIN_FEATURE
    )
}
