//! `wrizz label`: label point pairs in the terminal.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use crate::labels::format::PlannedPair;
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

    /// Where the plan's image paths are relative to [default: the images folder the plan
    /// records (its images_dir, relative to the plan file), or the plan file's folder for older
    /// plans without one; INPUT itself when it is a directory].
    #[arg(long)]
    pub images: Option<PathBuf>,

    /// With a folder INPUT: label only the images FILE lists, one path per line relative to
    /// INPUT, or a .csv's first column after a header row (the WayFAST dataset's index). The same
    /// list always gives the same pairs.
    #[arg(long, value_name = "FILE")]
    pub image_list: Option<PathBuf>,

    /// How images are drawn. auto (the default): half-blocks inside tmux/screen (graphics
    /// there need passthrough and break on re-attach), elsewhere a terminal query of at most
    /// 200 ms and full-resolution kitty, sixel or iTerm2 images if the terminal speaks one,
    /// else half-blocks. halfblocks: always half-blocks (any colour terminal). kitty, sixel,
    /// iterm2: force that protocol without detection.
    #[arg(long, value_enum, env = "WRIZZ_GRAPHICS", default_value = "auto")]
    pub graphics: Graphics,

    /// A run trained on the labels so far (`wrizz train`): a session that starts on a plan
    /// whose every pair you have labeled first appends the next active round to the plan file
    /// (`wrizz plan --select active`), fitted on the labels in --shard-dir. Needs a plan file and
    /// a build with libtorch.
    #[arg(long, value_name = "RUN")]
    pub model: Option<PathBuf>,

    /// Pairs in that round (with --model).
    #[arg(long, value_name = "N", requires = "model", default_value_t = DEFAULT_ROUND)]
    pub budget: usize,
}

/// Pairs `label --model` adds to a finished plan: about ten minutes at a few seconds a pair.
pub const DEFAULT_ROUND: usize = 200;

/// The default plan of a folder given to `label` directly (of the images `image_list` names,
/// when given). Unreadable images stop it, all named, with the way to label the rest.
fn plan_on_the_fly(dir: &Path, image_list: Option<&Path>) -> Result<Plan> {
    let scan = match image_list {
        Some(file) => crate::labels::plan::scan_listed_with(
            dir,
            crate::images::list::read_image_list(file)?,
            &|_| {},
            &|| {},
        )?,
        None => crate::labels::plan::scan_images_with(dir, &|_| {}, &|| {})?,
    };
    if !scan.unreadable.is_empty() {
        let list = image_list.map_or(String::new(), |f| format!(" --image-list {}", f.display()));
        bail!(
            "{}\nfix or remove them, or plan the others with `wrizz plan {}{list} -o plan.json --skip-unreadable` and label plan.json",
            crate::images::unreadable_report(&scan.unreadable, scan.total()),
            dir.display()
        );
    }
    Plan::new(scan.images, PlanSettings::default())
}

/// `--model` needs libtorch to score pairs; a build without it says so before any labeling,
/// with what this build can do instead.
fn check_model_buildable(args: &Args, has_train: bool) -> Result<()> {
    if args.model.is_none() || has_train {
        return Ok(());
    }
    bail!(
        "this wrizz cannot score pairs with a model (--model): it was built without the `train` \
         feature, so without libtorch. Drop --model to label the plan as it is, add a random \
         round to it with `wrizz plan IMAGES -o {} --select random --budget N`, or rebuild with \
         default features (make build) for active rounds",
        args.input.display()
    )
}

/// Whether `path` is an image rather than a plan: by its name, or by its first bytes.
fn looks_like_image(path: &Path) -> bool {
    if crate::images::is_image_path(path) {
        return true;
    }
    let mut head = [0u8; 16];
    let n = std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read(&mut f, &mut head))
        .unwrap_or(0);
    image::guess_format(&head[..n]).is_ok()
}

/// What `--model` promises when a session ends with the whole plan labeled: the round is
/// appended when the next session starts, not now.
fn next_round_note(plan: &Path, budget: usize) -> String {
    format!(
        "the plan is done: run the same command again to add the next active round of {} \
         chosen by the model to {} (--budget sets how many)",
        crate::count(budget, "pair", "pairs"),
        plan.display()
    )
}

/// Pairs of `pairs` this annotator has still to label, repeats included, by the shards so far.
fn pairs_left(pairs: &[PlannedPair], shard_dir: &Path, annotator: &str) -> Result<usize> {
    let shards = crate::labels::shard::read_shard_dir(shard_dir)?;
    let records: Vec<_> = shards.into_iter().map(|s| s.records).collect();
    let left = crate::tui::resume::resume(pairs, &records, annotator);
    Ok(left.pending.len() + left.repeats.len())
}

pub fn run(args: Args) -> Result<()> {
    if args.annotator.trim().is_empty() {
        crate::bail_usage!("--annotator is empty; pass your name, e.g. --annotator alice");
    }
    check_model_buildable(&args, cfg!(feature = "train"))?;
    if args.model.is_some() && !args.input.is_file() {
        bail!(
            "--model extends a plan file, but {} is not one; make one with `wrizz plan {} -o plan.json --select random --budget N`",
            args.input.display(),
            args.input.display()
        );
    }
    if args.image_list.is_some() && !args.input.is_dir() {
        crate::bail_usage!(
            "--image-list picks images of a folder, and {} is not one; a plan made with `wrizz \
             plan DIR --image-list FILE` holds only the listed images already: drop --image-list",
            args.input.display()
        );
    }
    let (plan, default_root) = if args.input.is_dir() {
        (
            plan_on_the_fly(&args.input, args.image_list.as_deref())?,
            args.input.clone(),
        )
    } else if args.input.is_file() && looks_like_image(&args.input) {
        bail!(
            "{} is an image, not a plan: give its folder to label the images there \
             (`wrizz label {} -n NAME`), or a plan file from `wrizz plan`",
            args.input.display(),
            crate::fsio::parent_dir(&args.input).display()
        );
    } else if args.input.is_file() {
        let parent = crate::fsio::parent_dir(&args.input);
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
    // Kept to tell, after the session, whether it finished the plan (--model only).
    let pairs = args.model.as_ref().map(|_| plan.pairs.clone());
    let summary = run_session(Session {
        pairs: plan.pairs,
        images_root,
        shard_dir: args.shard_dir.clone(),
        annotator: args.annotator.clone(),
        graphics: args.graphics,
    })?;
    summary.print(&mut std::io::stderr());
    if let Some(pairs) = pairs {
        // Counted as the next session will count it, so the note promises only what it does;
        // the labels are saved already, so a shard unreadable now just leaves the note out.
        if pairs_left(&pairs, &args.shard_dir, &args.annotator).ok() == Some(0) {
            eprintln!("{}", next_round_note(&args.input, args.budget));
        }
    }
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
    let left = pairs_left(&plan.pairs, &args.shard_dir, &args.annotator)?;
    if left > 0 {
        eprintln!(
            "{} of the plan still to label; the next active round comes after them",
            crate::count(left, "pair", "pairs")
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
        "the plan was done: added an active round of {} to {} (from {})",
        crate::count(added, "pair", "pairs"),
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
            image_list: None,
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

#[cfg(test)]
mod checks {
    use super::*;

    #[test]
    fn a_folder_with_an_image_list_plans_only_the_listed_images() {
        let t = tempfile::tempdir().unwrap();
        let dir = t.path().join("wayfast");
        for sub in ["rgb", "depth"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
            for i in 0..3 {
                image::RgbImage::from_pixel(16, 12, image::Rgb([i * 40, 9, 9]))
                    .save(dir.join(format!("{sub}/{i}.png")))
                    .unwrap();
            }
        }
        let list = t.path().join("index.csv");
        std::fs::write(
            &list,
            "color,depth\nrgb/0.png,depth/0.png\nrgb/2.png,depth/2.png\n",
        )
        .unwrap();
        let plan = plan_on_the_fly(&dir, Some(&list)).unwrap();
        let images: Vec<&str> = plan.images.iter().map(|i| i.path.as_str()).collect();
        assert_eq!(images, ["rgb/0.png", "rgb/2.png"]);
        // The same list gives the same pairs, so a session resumes; without it, all six images.
        assert_eq!(plan, plan_on_the_fly(&dir, Some(&list)).unwrap());
        assert_eq!(plan_on_the_fly(&dir, None).unwrap().images.len(), 6);
        std::fs::write(&list, "color\nrgb/0.png\nrgb/gone.png\n").unwrap();
        let e = format!("{:#}", plan_on_the_fly(&dir, Some(&list)).unwrap_err());
        assert!(
            e.contains("gone.png") && e.contains("--image-list") && e.contains("--skip-unreadable"),
            "{e}"
        );
    }

    fn args(model: Option<&str>) -> Args {
        Args {
            input: PathBuf::from("work/plan.json"),
            annotator: "ann".into(),
            shard_dir: PathBuf::from("labels"),
            images: None,
            image_list: None,
            graphics: Graphics::Halfblocks,
            model: model.map(PathBuf::from),
            budget: DEFAULT_ROUND,
        }
    }

    #[test]
    fn a_build_without_libtorch_refuses_model_and_says_what_works() {
        let e = check_model_buildable(&args(Some("runs/r1")), false)
            .unwrap_err()
            .to_string();
        for part in [
            "--model",
            "without the `train` feature",
            "Drop --model",
            "wrizz plan IMAGES -o work/plan.json --select random --budget N",
        ] {
            assert!(e.contains(part), "{part:?} in {e}");
        }
        assert!(check_model_buildable(&args(Some("runs/r1")), true).is_ok());
        assert!(check_model_buildable(&args(None), false).is_ok());
    }

    #[test]
    fn images_are_told_from_plans_by_name_or_content() {
        let t = tempfile::tempdir().unwrap();
        let png = t.path().join("frame.PNG");
        std::fs::write(&png, b"not even an image").unwrap();
        assert!(looks_like_image(&png));
        let renamed = t.path().join("frame.data");
        image::RgbImage::new(2, 2)
            .save_with_format(&renamed, image::ImageFormat::Png)
            .unwrap();
        assert!(looks_like_image(&renamed));
        let plan = t.path().join("plan.json");
        std::fs::write(&plan, b"{\"schema\": 1}").unwrap();
        assert!(!looks_like_image(&plan));
    }

    #[test]
    fn the_end_note_says_the_round_comes_with_the_next_session() {
        assert_eq!(
            next_round_note(Path::new("work/plan.json"), 200),
            "the plan is done: run the same command again to add the next active round of \
             200 pairs chosen by the model to work/plan.json (--budget sets how many)"
        );
    }
}
