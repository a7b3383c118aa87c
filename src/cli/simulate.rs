//! `wrizz simulate`: answer a plan's pairs with the simulated annotator (`crate::simulate`).

use anyhow::{bail, Result};
use std::path::PathBuf;

use crate::labels::files::{check_labels_output, write_labels_file};
use crate::labels::format::{Answer, Ordinal};
use crate::labels::plan::Plan;
use crate::simulate::{answer_plan, seconds, Annotator, GroundTruth, Source};
use crate::tiers::TierMap;

/// Arguments of `wrizz simulate`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Ground truth is a `wrizz synth` folder (--scenes: its traversability maps; its images are checked \
against the plan's fingerprints) or class masks with a tier map (--masks, --tiers: a point's value \
is its tier / (tiers - 1); points on ignored classes get \"skip\"). Differences up to --equal-band \
are \"equal\". Mistakes follow a psychometric curve: probability --noise at the band's edge, \
falling off away from it; response times (shown_ms) are longer near the edge. The output is an \
ordinary labels file, annotator sim:<seed>; the same seed gives the same bytes.")]
pub struct Args {
    /// A folder written by `wrizz synth` (images/, traversability/); the plan may be made on
    /// DIR/images or on DIR itself (as for its --wayfast layout).
    #[arg(long, value_name = "DIR", required_unless_present = "masks")]
    pub scenes: Option<PathBuf>,
    /// Class masks laid out as the plan's images (with --tiers), instead of --scenes.
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "scenes",
        requires = "tiers"
    )]
    pub masks: Option<PathBuf>,
    /// The masks' tier map: a file, or a built-in name (rugd, ycor, ycor-ranked).
    #[arg(long, value_name = "MAP", requires = "masks")]
    pub tiers: Option<PathBuf>,
    /// The plan whose pairs to answer.
    #[arg(long, value_name = "PLAN")]
    pub plan: PathBuf,
    /// Labels file to write.
    #[arg(short, long, value_name = "LABELS.json")]
    pub output: PathBuf,
    /// Probability of a mistake on a pair right at the equal band's edge.
    #[arg(allow_negative_numbers = true, long, value_name = "F", default_value_t = 0.1, value_parser = crate::train::config::ranges::probability)]
    pub noise: f64,
    /// Ground-truth differences up to this are answered "equal".
    #[arg(allow_negative_numbers = true, long, value_name = "D", default_value_t = 0.1, value_parser = crate::train::config::ranges::fraction)]
    pub equal_band: f64,
    /// Seed of the simulated annotator's mistakes (its annotator name is sim:<seed>).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

pub fn run(args: Args) -> Result<()> {
    check_labels_output(&args.output)?;
    let who = Annotator {
        noise: args.noise,
        equal_band: args.equal_band,
        seed: args.seed,
    };
    who.check()?;
    let source = match (&args.scenes, &args.masks, &args.tiers) {
        (Some(dir), _, _) => {
            if !dir.is_dir() {
                bail!("--scenes {}: no such folder", dir.display());
            }
            Source::Scenes(dir.clone())
        }
        (None, Some(dir), Some(map)) => Source::Masks {
            dir: dir.clone(),
            map: Box::new(TierMap::open(map)?),
        },
        _ => bail!("give --scenes DIR, or --masks DIR with --tiers MAP"),
    };
    let plan = Plan::load(&args.plan)?;
    let labels = answer_plan(&plan, &args.plan, &mut GroundTruth::new(source), &who)?;
    write_labels_file(&args.output, &labels)?;
    let count = |o: Ordinal| {
        labels
            .iter()
            .filter(|l| l.answer == Answer::Ordinal(o))
            .count()
    };
    let skips = labels.iter().filter(|l| l.answer == Answer::Skip).count();
    println!(
        "{} by {} (t = -1: {}, 0: {}, 1: {}, skip: {skips}), {:.0} s of simulated answering",
        crate::count(labels.len(), "label", "labels"),
        who.name(),
        count(Ordinal::AMore),
        count(Ordinal::Equal),
        count(Ordinal::BMore),
        seconds(&labels)
    );
    println!("wrote {}", args.output.display());
    Ok(())
}
