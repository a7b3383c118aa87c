//! `wrizz label`: label point pairs in the terminal.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use crate::labels::plan::{Plan, PlanSettings};
use crate::tui::graphics::Graphics;
use crate::tui::run::{run as run_session, Session};

/// Arguments of `wrizz label`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Keys: Left/a = A more traversable, Right/d = B more, Down/s/= = equal, \
x = skip, u = undo, [ ] = review, z = zoom, ? = help, q = quit. See docs/labeling.md."
)]
pub struct Args {
    /// A plan file (from `wrizz plan`), or a directory of images to plan on the fly with the
    /// default settings (the same images always give the same pairs, so sessions resume).
    pub input: PathBuf,

    /// Your name; it goes into every label and into the shard file's name.
    #[arg(long, short = 'n')]
    pub annotator: String,

    /// Directory of label shards. Pairs already labeled in any shard here are not shown again;
    /// this session writes its own new shard here.
    #[arg(long, default_value = "labels")]
    pub shard_dir: PathBuf,

    /// Where the plan's image paths are relative to [default: the plan file's directory, or
    /// INPUT itself when it is a directory].
    #[arg(long)]
    pub images: Option<PathBuf>,

    /// How images are drawn. auto (the default): half-blocks inside tmux/screen (graphics
    /// there need passthrough and break on re-attach), elsewhere a terminal query of at most
    /// 200 ms and full-resolution kitty, sixel or iTerm2 images if the terminal speaks one,
    /// else half-blocks. halfblocks: always half-blocks (any colour terminal). kitty, sixel,
    /// iterm2: force that protocol without detection.
    #[arg(long, value_enum, env = "WRIZZ_GRAPHICS", default_value = "auto")]
    pub graphics: Graphics,

    /// A run trained on the labels so far (`wrizz train`): when you have labeled every pair of
    /// the plan, the plan file first gets the next active round (`wrizz plan --select active`),
    /// fitted on the labels in --shard-dir. Needs a plan file.
    #[arg(long, value_name = "RUN")]
    pub model: Option<PathBuf>,

    /// Pairs in that round (with --model).
    #[arg(long, value_name = "N", requires = "model", default_value_t = DEFAULT_ROUND)]
    pub budget: usize,
}

/// Pairs `label --model` adds to a finished plan: about ten minutes at a few seconds a pair.
pub const DEFAULT_ROUND: usize = 200;

/// The default plan of a folder given to `label` directly. Unreadable images stop it, all named,
/// with the way to label the rest.
fn plan_on_the_fly(dir: &Path) -> Result<Plan> {
    let scan = crate::labels::plan::scan_images_with(dir, &|_| {}, &|| {})?;
    if !scan.unreadable.is_empty() {
        bail!(
            "{}\nfix or remove them, or plan the others with `wrizz plan {} -o plan.json --skip-unreadable` and label plan.json",
            crate::images::unreadable_report(&scan.unreadable, scan.total()),
            dir.display()
        );
    }
    Plan::new(scan.images, PlanSettings::default())
}

pub fn run(args: Args) -> Result<()> {
    if args.annotator.trim().is_empty() {
        bail!("--annotator is empty; pass your name, e.g. --annotator alice");
    }
    if args.model.is_some() && !args.input.is_file() {
        bail!(
            "--model extends a plan file, but {} is not one; make one with `wrizz plan {} -o plan.json --select random --budget N`",
            args.input.display(),
            args.input.display()
        );
    }
    let (plan, default_root) = if args.input.is_dir() {
        (plan_on_the_fly(&args.input)?, args.input.clone())
    } else if args.input.is_file() {
        let parent = args
            .input
            .parent()
            .map(|p| {
                if p.as_os_str().is_empty() {
                    PathBuf::from(".")
                } else {
                    p.to_path_buf()
                }
            })
            .unwrap_or_else(|| PathBuf::from("."));
        let plan = Plan::load(&args.input)?;
        // The folder the plan remembers; older plans fall back to the plan's own folder.
        let root = plan.images_dir_from(&args.input).unwrap_or(parent);
        (plan, root)
    } else if !args.input.exists() {
        bail!(
            "{} does not exist: give a plan file (wrizz plan writes one) or a folder of images",
            args.input.display()
        );
    } else {
        bail!(
            "{} is neither a plan file nor a directory of images",
            args.input.display()
        );
    };
    let images_root = args.images.clone().unwrap_or(default_root);
    if !images_root.is_dir() {
        bail!("image directory {} does not exist", images_root.display());
    }
    // A wrong root would show every pair as a placeholder; say so up front instead.
    let found = plan
        .images
        .iter()
        .any(|im| crate::images::resolve(&images_root, &im.path).is_file());
    if !plan.images.is_empty() && !found {
        bail!(
            "none of the plan's images (e.g. {}) is under {}; pass --images DIR",
            plan.images[0].path,
            images_root.display()
        );
    }
    let plan = match &args.model {
        Some(model) => next_round_if_done(plan, &args, model, &images_root)?,
        None => plan,
    };
    let summary = run_session(Session {
        pairs: plan.pairs,
        images_root,
        shard_dir: args.shard_dir,
        annotator: args.annotator,
        graphics: args.graphics,
    })?;
    summary.print(&mut std::io::stderr());
    Ok(())
}

/// The plan, with the next active round added and saved when this annotator has none left.
fn next_round_if_done(
    plan: Plan,
    args: &Args,
    model: &std::path::Path,
    images_root: &std::path::Path,
) -> Result<Plan> {
    if !model.exists() {
        bail!(
            "--model {}: no such run directory or checkpoint (give a run directory from `wrizz train`)",
            model.display()
        );
    }
    let shards = crate::labels::shard::read_shard_dir(&args.shard_dir)?;
    let records: Vec<_> = shards.into_iter().map(|s| s.records).collect();
    let left = crate::tui::resume::resume(&plan.pairs, &records, &args.annotator);
    if !left.pending.is_empty() || !left.repeats.is_empty() {
        eprintln!(
            "{} pairs of the plan are still to label; the next active round comes after them",
            left.pending.len() + left.repeats.len()
        );
        return Ok(plan);
    }
    let labels = if args.shard_dir.exists() {
        crate::labels::files::load_labels(&[&args.shard_dir])?
    } else {
        Vec::new()
    };
    let seed = plan.settings.seed;
    let round = super::plan::active_round(
        &plan,
        images_root,
        model,
        &labels,
        args.budget,
        crate::labels::plan::DEFAULT_RANDOM_MIX,
        seed,
    )?;
    let mut plan = plan;
    let added = round.len();
    plan.pairs.extend(round);
    plan.check()?;
    plan.save(&args.input)?;
    eprintln!(
        "the plan was done: added an active round of {added} pairs to {} (from {})",
        args.input.display(),
        model.display()
    );
    Ok(plan)
}

#[cfg(all(test, feature = "train"))]
mod tests {
    use super::*;
    use crate::labels::format::{Answer, Ordinal, PairLabel, Record};

    fn args(plan: &std::path::Path, shards: &std::path::Path, model: &std::path::Path) -> Args {
        Args {
            input: plan.to_path_buf(),
            annotator: "ann".into(),
            shard_dir: shards.to_path_buf(),
            images: None,
            graphics: Graphics::Halfblocks,
            model: Some(model.to_path_buf()),
            budget: 9,
        }
    }

    #[test]
    fn a_finished_plan_gets_the_next_active_round_before_labeling() {
        let t = tempfile::tempdir().unwrap();
        let images = crate::synth::write_dataset(&t.path().join("set"), 6, 48, 32, 1).unwrap();
        let model = t.path().join("untrained.safetensors");
        let size = crate::train::config::Size {
            height: 32,
            width: 48,
        };
        crate::train::demo::save_untrained(&model, size, 1).unwrap();
        let plan_path = t.path().join("plan.json");
        let mut plan = Plan::for_directory(&images, PlanSettings::default()).unwrap();
        plan.set_images_dir(&images, &plan_path).unwrap();
        plan.save(&plan_path).unwrap();
        let shards = t.path().join("labels");
        let a = args(&plan_path, &shards, &model);

        // Pairs left: the plan is labeled first, unchanged.
        let same = next_round_if_done(plan.clone(), &a, &model, &images).unwrap();
        assert_eq!(same, plan);

        let mut w = crate::labels::shard::ShardWriter::create(&shards, "ann").unwrap();
        for p in &plan.pairs {
            w.append(&Record::Label(PairLabel {
                pair: p.id.clone(),
                kind: p.kind,
                a: p.a.clone(),
                b: p.b.clone(),
                answer: Answer::Ordinal(Ordinal::BMore),
                annotator: "ann".into(),
                time: crate::labels::format::now_utc(),
                shown_ms: 900,
                repeat: false,
            }))
            .unwrap();
        }
        drop(w);
        let next = next_round_if_done(plan.clone(), &a, &model, &images).unwrap();
        assert_eq!(next.pairs.len(), plan.pairs.len() + 9);
        assert_eq!(next.pairs[..plan.pairs.len()], plan.pairs[..]);
        assert_eq!(
            Plan::load(&plan_path).unwrap(),
            next,
            "saved before labeling"
        );

        let bad = args(&plan_path, &shards, &t.path().join("nothing-here"));
        let e = next_round_if_done(next, &bad, bad.model.as_deref().unwrap(), &images)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("nothing-here") && e.contains("no such run"),
            "{e}"
        );
    }
}
