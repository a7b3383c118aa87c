//! `wrizz train`: train TravNet on pairwise labels.

use std::path::PathBuf;

use crate::images::Resize;
use crate::train::config::{
    ranges, BestBy, DeviceChoice, LossKind, Precision, Size, TeacherNorm, TrainConfig,
};

/// The message for commands that need libtorch in a build without it.
pub const NO_TRAIN_FEATURE: &str =
    "this wrizz was built without the `train` feature; rebuild with default features (make build)";

/// `--images DIR` or `--plan PLAN`: the folder the labels' image paths are relative to.
#[derive(clap::Args, Debug)]
pub struct ImagesArgs {
    /// Directory the labels' image paths are relative to [default: the images folder of --plan].
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
    /// A plan made by `wrizz plan`: without --images, the images folder it records is used.
    #[arg(long, value_name = "PLAN")]
    pub plan: Option<PathBuf>,
}

impl ImagesArgs {
    /// The images folder: --images, else the one the plan records. It must be a folder: a
    /// missing one would fail once per labeled image.
    pub fn dir(&self) -> anyhow::Result<PathBuf> {
        use anyhow::Context;
        let dir =
            crate::labels::plan::resolve_images_dir(self.images.as_deref(), self.plan.as_deref())?;
        match (&self.images, &self.plan) {
            (None, Some(plan)) => crate::images::check_images_dir(&dir).with_context(|| {
                format!(
                    "the images folder recorded in {} is not there (moved?); pass --images DIR",
                    plan.display()
                )
            })?,
            _ => crate::images::check_images_dir(&dir).context("--images")?,
        }
        Ok(dir)
    }
}

/// What `wrizz train` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Task {
    Wrizz,
    Segment,
}

/// The help of a `--tiers` flag: `what`, then "(a file, or a built-in name: ...)" naming every
/// built-in map (`tiers::BUILT_IN`).
pub fn tiers_help(what: &str) -> String {
    let names: Vec<&str> = crate::tiers::BUILT_IN.iter().map(|(n, _)| *n).collect();
    format!("{what} (a file, or a built-in name: {})", names.join(", "))
}

/// The defaults shown in `--help`: the library's, so there is one copy.
fn defaults() -> TrainConfig {
    TrainConfig::default()
}

/// Arguments of `wrizz train`: its flags, and which of the W-RIZZ-only ones were given on the
/// command line (a default value is no choice, so `--task segment` refuses only those given).
#[derive(Debug)]
pub struct Args {
    pub flags: Flags,
    /// The flags of `WRIZZ_ONLY` given, as the command line spells them (`--loss`).
    pub wrizz_only: Vec<&'static str>,
}

/// The flags that shape a W-RIZZ run only, by clap id and as spelt: a segmentation run trains
/// on cross-entropy against masks, without labels, mean teacher, rebalancing or image cache.
pub const WRIZZ_ONLY: &[(&str, &str)] = &[
    ("labels", "--labels"),
    ("val_labels", "--val-labels"),
    ("loss", "--loss"),
    ("margin", "--margin"),
    ("snow_clamp", "--snow-clamp"),
    ("no_mean_teacher", "--no-mean-teacher"),
    ("alpha", "--alpha"),
    ("beta", "--beta"),
    ("ramp_epochs", "--ramp-epochs"),
    ("teacher_norm", "--teacher-norm"),
    ("no_ema_warmup", "--no-ema-warmup"),
    ("best_by", "--best-by"),
    ("cache_budget", "--cache-budget"),
    ("no_rebalance", "--no-rebalance"),
];

fn wrizz_only_given(m: &clap::ArgMatches) -> Vec<&'static str> {
    WRIZZ_ONLY
        .iter()
        .filter(|(id, _)| m.value_source(id) == Some(clap::parser::ValueSource::CommandLine))
        .map(|&(_, flag)| flag)
        .collect()
}

impl clap::FromArgMatches for Args {
    fn from_arg_matches(m: &clap::ArgMatches) -> Result<Self, clap::Error> {
        Ok(Args {
            flags: Flags::from_arg_matches(m)?,
            wrizz_only: wrizz_only_given(m),
        })
    }

    fn update_from_arg_matches(&mut self, m: &clap::ArgMatches) -> Result<(), clap::Error> {
        self.flags.update_from_arg_matches(m)?;
        for flag in wrizz_only_given(m) {
            if !self.wrizz_only.contains(&flag) {
                self.wrizz_only.push(flag);
            }
        }
        Ok(())
    }
}

impl clap::Args for Args {
    fn augment_args(cmd: clap::Command) -> clap::Command {
        Flags::augment_args(cmd)
    }

    fn augment_args_for_update(cmd: clap::Command) -> clap::Command {
        Flags::augment_args_for_update(cmd)
    }
}

impl std::ops::Deref for Args {
    type Target = Flags;
    fn deref(&self) -> &Flags {
        &self.flags
    }
}

impl Args {
    /// For `--task segment`: an error naming the W-RIZZ-only flags given, which such a run
    /// would ignore.
    pub fn check_task(&self) -> anyhow::Result<()> {
        if self.task != Task::Segment && (self.masks.is_some() || self.tiers.is_some()) {
            crate::bail_usage!("--masks and --tiers are for --task segment");
        }
        if self.task == Task::Segment && !self.wrizz_only.is_empty() {
            crate::bail_usage!(
                "{} {} for --task wrizz: a segmentation run learns from --masks by per-pixel cross-entropy, so {} would change nothing; drop {}",
                self.wrizz_only.join(", "),
                if self.wrizz_only.len() == 1 { "is" } else { "are" },
                if self.wrizz_only.len() == 1 { "it" } else { "they" },
                if self.wrizz_only.len() == 1 { "it" } else { "them" },
            );
        }
        Ok(())
    }
}

/// The flags of `wrizz train`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  wrizz train --images data/images --labels labels/ --out runs/first\n\nWrites RUN_DIR/best.safetensors (the best validation result, per --best-by) and RUN_DIR/last.safetensors, each with a .json sidecar. Ctrl-C writes a checkpoint and stops; continue with --resume RUN_DIR (with the same flags). --dry-run shows the plan of a run without training."
)]
pub struct Flags {
    #[command(flatten)]
    pub images: ImagesArgs,
    /// Label shards, directories of shards, or merged label files (--task wrizz).
    #[arg(long, value_name = "FILES", num_args = 1..)]
    pub labels: Vec<PathBuf>,
    /// wrizz: traversability from pairwise --labels. segment: the segmentation baseline, a
    /// C-class head on cross-entropy against --masks read through --tiers (docs/tiers.md).
    #[arg(long, value_enum, default_value_t = Task::Wrizz)]
    pub task: Task,
    /// --task segment: the class masks of --images (same relative path, .png preferred).
    #[arg(long, value_name = "DIR")]
    pub masks: Option<PathBuf>,
    // The help names the built-in maps from their list (`tiers_help`).
    #[arg(long, value_name = "MAP", help = tiers_help("--task segment: the masks' tier map"))]
    pub tiers: Option<PathBuf>,
    /// Validation labels; without them a fraction of the training images is held out.
    #[arg(long, value_name = "FILES", num_args = 1..)]
    pub val_labels: Vec<PathBuf>,
    /// Fraction of the labeled images held out for validation when no --val-labels are given:
    /// validation gets the labels among held-out images, training those touching none (cross
    /// labels between the two sets are left out of both).
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().val_fraction, value_parser = ranges::fraction)]
    pub val_fraction: f64,
    /// Run directory for checkpoints (created if missing). One that already holds a run is
    /// refused: continue that run with --resume RUN_DIR, or replace it with --overwrite.
    #[arg(
        short = 'o',
        long,
        value_name = "RUN_DIR",
        required_unless_present_any = ["resume", "dry_run"]
    )]
    pub out: Option<PathBuf>,
    /// With --out: when RUN_DIR already holds a run, delete its checkpoints, sidecars, resume
    /// file and (segmentation) run.tiers.json first, so that nothing of the old run stays beside the
    /// new one.
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// Continue the run in RUN_DIR exactly where it stopped: weights, Adam state, epoch and
    /// step (pass the same other flags; --epochs may change).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "out")]
    pub resume: Option<PathBuf>,
    /// Initialise from torchvision ResNet-18 weights (the encoder), a wrizz checkpoint or the
    /// authors' TravNet (all but the final layer), as .safetensors or a torch.save .pth. For a
    /// new run only: --resume continues from the run's own weights.
    #[arg(long, value_name = "FILE", conflicts_with = "resume")]
    pub init: Option<PathBuf>,
    /// Pairwise loss.
    #[arg(long, value_enum, default_value_t = defaults().loss)]
    pub loss: LossKind,
    /// Margin L of the hinge losses (rizz, rizz-l1).
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().margin, value_parser = ranges::non_negative)]
    pub margin: f64,
    /// SNOW's clamp c: d is clamped to [-c, c] in its ranking term.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().snow_clamp, value_parser = ranges::positive)]
    pub snow_clamp: f64,
    /// Train the student alone (the paper's INIT variant) instead of with a mean teacher.
    #[arg(long)]
    pub no_mean_teacher: bool,
    /// Weight of the ranking loss.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().alpha, value_parser = ranges::non_negative)]
    pub alpha: f64,
    /// Final weight of the student-teacher consistency (MSE) loss.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().beta, value_parser = ranges::non_negative)]
    pub beta: f64,
    /// Epochs R of the consistency ramp: beta * exp(-5 (1 - e/R)^2) at epoch e = 1..R with EMA
    /// decay 0.99, then beta and decay 0.999 (the authors' rule and default).
    #[arg(long, value_name = "R", default_value_t = defaults().ramp_epochs)]
    pub ramp_epochs: usize,
    /// How the teacher's BatchNorm runs in a training step.
    #[arg(long, value_enum, default_value_t = defaults().teacher_norm)]
    pub teacher_norm: TeacherNorm,
    /// Use the EMA decay from the first step instead of torch-ema's warm-up
    /// min(decay, (1 + n) / (10 + n)) at update n.
    #[arg(long)]
    pub no_ema_warmup: bool,
    /// Which validation result makes RUN_DIR/best.
    #[arg(long, value_enum, default_value_t = defaults().best_by)]
    pub best_by: BestBy,
    /// Epochs to train. With --resume it may differ from the run's: a larger value trains a
    /// finished run further.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().epochs, value_parser = ranges::at_least_one)]
    pub epochs: usize,
    /// Image pairs per batch (each pair is two images); with --task segment, images per batch.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().batch, value_parser = ranges::at_least_one)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().lr, value_parser = ranges::positive)]
    pub lr: f64,
    /// Multiply the learning rate by --lr-gamma every this many epochs.
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().lr_step, value_parser = ranges::at_least_one)]
    pub lr_step: usize,
    /// Factor the learning rate is multiplied by every --lr-step epochs (StepLR).
    #[arg(allow_negative_numbers = true, long, default_value_t = defaults().lr_gamma, value_parser = ranges::positive)]
    pub lr_gamma: f64,
    /// Network input size, HxW.
    #[arg(long, default_value_t = defaults().size, value_name = "HxW")]
    pub size: Size,
    /// How images of another size become the network's input: reference, the authors' loader
    /// (skimage.transform.resize: Gaussian anti-aliasing, then bilinear; byte for byte), or
    /// bilinear (wrizz's earlier resize). Recorded in the checkpoints, so eval and predict resize
    /// as the run did; a run from before this flag trained on bilinear.
    #[arg(long, value_enum, default_value_t = defaults().resize)]
    pub resize: Resize,
    /// Seed for initialisation, shuffling and augmentation (repeatable on CPU).
    #[arg(long, default_value_t = defaults().seed)]
    pub seed: u64,
    /// Where to train: cpu, or cuda (needs a CUDA build of libtorch: make build-cuda).
    #[arg(long, value_enum, default_value_t = defaults().device)]
    pub device: DeviceChoice,
    /// Training arithmetic. bf16 computes in bf16 channels-last with fp32 master weights and
    /// loss: about 2.4x faster on CPUs with AMX-BF16, with held-out HDR within 0.003 of fp32's in a
    /// 3-seed comparison (docs/benchmarks.md). Evaluation is always fp32. [default: fp32]
    // Written by hand: a clap default would make the flag always given, and the bf16 tip is only
    // for runs where it was not.
    #[arg(long, value_enum)]
    pub precision: Option<Precision>,
    /// Memory the image cache may take (e.g. 2G, 512M); past it, training images are decoded
    /// per batch from disk on worker threads instead [default: half the available memory].
    #[arg(long, value_name = "BYTES", value_parser = crate::train::budget::parse_bytes)]
    pub cache_budget: Option<u64>,
    /// Do not oversample image pairs holding inequality labels.
    #[arg(long)]
    pub no_rebalance: bool,
    /// Turn off flip, crop and colour jitter.
    #[arg(long)]
    pub no_augment: bool,
    /// Load and check the labels and images, print the run's plan (image pairs, rebalancing,
    /// steps, beta, EMA decay and learning rate per epoch) and stop without training.
    #[arg(long)]
    pub dry_run: bool,
    /// With --dry-run: print the plan as JSON.
    #[arg(long, requires = "dry_run")]
    pub json: bool,
}

impl Flags {
    /// The run these flags ask for (the only place flags become a `TrainConfig`).
    pub fn config(&self) -> anyhow::Result<TrainConfig> {
        // Before any label or image is loaded: a file at --out would fail only when the run
        // starts (a dry run would pass).
        if let Some(out) = &self.out {
            crate::fsio::check_out_folder(out, "--out", "a folder for the run")?;
        }
        if let Some(run) = &self.resume {
            crate::fsio::check_out_folder(run, "--resume", "the run folder to continue")?;
        }
        let (out, resume) = match (&self.out, &self.resume) {
            (_, Some(r)) => (r.clone(), true),
            (Some(o), None) => (o.clone(), false),
            (None, None) if self.dry_run => (PathBuf::new(), false),
            (None, None) => anyhow::bail!("give --out RUN_DIR (or --resume RUN_DIR)"),
        };
        Ok(TrainConfig {
            images: self.images.dir()?,
            labels: self.labels.clone(),
            val_labels: self.val_labels.clone(),
            val_fraction: self.val_fraction,
            out,
            resume,
            overwrite: self.overwrite,
            init: self.init.clone(),
            loss: self.loss,
            margin: self.margin,
            snow_clamp: self.snow_clamp,
            mean_teacher: !self.no_mean_teacher,
            alpha: self.alpha,
            beta: self.beta,
            ramp_epochs: self.ramp_epochs,
            teacher_norm: self.teacher_norm,
            ema_warmup: !self.no_ema_warmup,
            best_by: self.best_by,
            epochs: self.epochs,
            batch: self.batch,
            lr: self.lr,
            lr_step: self.lr_step,
            lr_gamma: self.lr_gamma,
            size: self.size,
            resize: self.resize,
            seed: self.seed,
            device: self.device,
            rebalance: !self.no_rebalance,
            augment: !self.no_augment,
            precision: self.precision.unwrap_or(defaults().precision),
            progress: true,
            cache_budget: self.cache_budget,
            checkpoint_each_epoch: true,
        })
    }
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(NO_TRAIN_FEATURE)
}

/// Raises the returned flag on the first Ctrl-C, SIGTERM or SIGHUP (the terminal closed or the
/// SSH session dropped: the run checkpoints as after Ctrl-C); a second one exits at once.
#[cfg(feature = "train")]
pub fn stop_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM, SIGHUP] {
        // Order matters: the conditional shutdown fires only once `stop` is already set.
        signal_hook::flag::register_conditional_shutdown(sig, 130, stop.clone())?;
        signal_hook::flag::register(sig, stop.clone())?;
    }
    Ok(stop)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    args.check_task()?;
    let cfg = args.config()?;
    if args.dry_run {
        let say = |m| eprintln!("{m}");
        let (json, text) = if args.task == Task::Segment {
            let plan = crate::train::dry_run::segment_plan(&cfg, &segment_task(&args)?, &say)?;
            (serde_json::to_string_pretty(&plan)?, plan.text())
        } else {
            let plan = crate::train::dry_run::plan(&cfg, &say)?;
            (serde_json::to_string_pretty(&plan)?, plan.text())
        };
        if args.json {
            println!("{json}");
        } else {
            print!("{text}");
        }
        return Ok(());
    }
    if cfg.init.is_none() && !cfg.resume {
        eprintln!("{}", crate::train::checkpoint::RANDOM_INIT_WARNING);
    }
    if let Some(tip) = bf16_tip(args.precision, cfg.device, Precision::cpu_has_amx()) {
        eprintln!("{tip}");
    }
    super::warn_of_bf16_fallback(cfg.precision, cfg.device);
    let stop = stop_flag()?;
    if args.task == Task::Segment {
        return run_segment(&args, &cfg, stop);
    }
    let summary = crate::train::trainer::train(&cfg, stop, &say)?;
    if !summary.interrupted && !summary.nothing_to_do {
        say(format!(
            "done: {}; best checkpoint {}",
            crate::count(summary.epochs_done, "epoch", "epochs"),
            summary.best_path.display()
        ));
    }
    Ok(())
}

#[cfg(feature = "train")]
use super::progress::say;

/// Where fp32 trains by default on a CPU with AMX-BF16, bf16 would be about 2.4x faster: say so.
/// Not when `--precision` was given: then the choice was made.
#[cfg(feature = "train")]
fn bf16_tip(given: Option<Precision>, device: DeviceChoice, amx: bool) -> Option<&'static str> {
    (amx && device == DeviceChoice::Cpu && given.is_none()).then_some(
        "tip: this CPU has AMX-BF16, where --precision bf16 trains about 2.4x faster; in a 3-seed comparison its held-out HDR was within 0.003 of fp32's (docs/benchmarks.md)",
    )
}

/// What `--task segment` learns from: `--masks` read through `--tiers`.
#[cfg(feature = "train")]
fn segment_task(args: &Args) -> anyhow::Result<crate::train::segment::SegmentTask> {
    let (Some(masks), Some(tiers)) = (&args.masks, &args.tiers) else {
        crate::bail_usage!("--task segment needs --masks DIR and --tiers MAP");
    };
    Ok(crate::train::segment::SegmentTask {
        masks: masks.clone(),
        tiers: tiers.clone(),
    })
}

/// `--task segment`: the segmentation baseline.
#[cfg(feature = "train")]
fn run_segment(
    args: &Args,
    cfg: &TrainConfig,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<()> {
    let task = segment_task(args)?;
    let summary = crate::train::segment::train(cfg, &task, stop, &say)?;
    if !summary.interrupted {
        println!(
            "done: {}; best checkpoint {}",
            crate::count(summary.epochs_done, "epoch", "epochs"),
            summary.best_path.display()
        );
    }
    Ok(())
}

#[cfg(all(test, feature = "train"))]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(clap::Parser)]
    struct Train {
        #[command(flatten)]
        args: Args,
    }

    fn config(flags: &str) -> TrainConfig {
        let dir = tempfile::tempdir().unwrap();
        let line = format!(
            "train --images {} --labels x --out y {flags}",
            dir.path().display()
        );
        Train::try_parse_from(line.split_whitespace())
            .unwrap()
            .args
            .config()
            .unwrap()
    }

    fn parse(line: &str) -> Args {
        Train::try_parse_from(line.split_whitespace()).unwrap().args
    }

    #[test]
    fn the_tiers_help_names_every_built_in_map() {
        use clap::Args as _;
        let cmd = Flags::augment_args(clap::Command::new("train"));
        let tiers = cmd.get_arguments().find(|a| a.get_id() == "tiers").unwrap();
        let help = tiers.get_help().unwrap().to_string();
        for (name, _) in crate::tiers::BUILT_IN {
            assert!(help.contains(name), "{help}");
        }
        assert!(help.contains("ycor-ranked"), "{help}");
    }

    #[test]
    fn every_wrizz_only_flag_is_a_flag_of_train() {
        use clap::Args as _;
        let cmd = Flags::augment_args(clap::Command::new("train"));
        for (id, flag) in WRIZZ_ONLY {
            let arg = cmd
                .get_arguments()
                .find(|a| a.get_id() == id)
                .unwrap_or_else(|| panic!("no flag with id {id}"));
            assert_eq!(format!("--{}", arg.get_long().unwrap()), *flag);
        }
    }

    #[test]
    fn a_segment_run_refuses_the_wrizz_only_flags_given_even_at_their_defaults() {
        let seg = "train --task segment --images i --masks m --tiers t --out o";
        assert!(parse(seg).check_task().is_ok());
        // At its default value, --loss rizz is still a choice the run would ignore.
        let args = parse(&format!(
            "{seg} --loss rizz --val-labels v.json --no-mean-teacher --best-by hdr0.25 --beta 3 --no-rebalance --cache-budget 1G"
        ));
        let err = args.check_task().unwrap_err().to_string();
        assert!(
            err.starts_with(
                "--val-labels, --loss, --no-mean-teacher, --beta, --best-by, --cache-budget, --no-rebalance are for --task wrizz"
            ),
            "{err}"
        );
        let err = parse(&format!("{seg} --labels l.json"))
            .check_task()
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--labels is for --task wrizz"), "{err}");
        // A W-RIZZ run takes them, and refuses the segment flags.
        let wrizz = "train --images i --labels l --out o --loss diw --beta 3";
        assert!(parse(wrizz).check_task().is_ok());
        let err = parse(&format!("{wrizz} --masks m"))
            .check_task()
            .unwrap_err()
            .to_string();
        assert!(err.contains("--task segment"), "{err}");
    }

    #[test]
    fn precision_defaults_to_fp32_on_every_device_and_follows_the_flag() {
        assert_eq!(config("--device cuda").precision, Precision::Fp32);
        assert_eq!(config("").precision, Precision::Fp32);
        assert_eq!(
            config("--device cuda --precision bf16").precision,
            Precision::Bf16
        );
    }

    #[test]
    fn the_bf16_tip_comes_only_for_a_default_fp32_run_on_an_amx_cpu() {
        use DeviceChoice::{Cpu, Cuda};
        assert!(bf16_tip(None, Cpu, true)
            .unwrap()
            .contains("--precision bf16"));
        assert_eq!(bf16_tip(None, Cpu, false), None);
        assert_eq!(bf16_tip(None, Cuda, true), None);
        assert_eq!(bf16_tip(Some(Precision::Fp32), Cpu, true), None);
        assert_eq!(bf16_tip(Some(Precision::Bf16), Cpu, true), None);
    }
}
