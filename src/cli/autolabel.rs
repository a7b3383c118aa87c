//! `wrizz autolabel`: W-RIZZ labels from class masks and a tier map (the paper's automatic labels),
//! or from the WayFAST dataset's traction images.

use anyhow::Result;
use std::path::PathBuf;

use crate::labels::files::{check_labels_output, write_labels_file};
use crate::labels::plan::{scan_images_with, scan_listed_with, PlanSettings};
use crate::tiers::{
    autolabel::{autolabel_scanned, MaskFailures},
    TierMap,
};
use crate::traction::{autolabel_traction, read_index, IndexRow, DEFAULT_EQUAL_BAND};
use crate::train::config::ranges;

/// Arguments of `wrizz autolabel`.
#[derive(clap::Args, Debug)]
#[command(override_usage = "\
wrizz autolabel --images <DIR> --masks <DIR> --tiers <MAP> --output <LABELS.json> [OPTIONS]
       wrizz autolabel --images <DIR> --traction <INDEX.csv> --output <LABELS.json> [OPTIONS]")]
#[command(after_help = "\
Pairs are sampled as `wrizz plan` samples them (by default one intra pair per image and one \
cross pair per two images: 3 pairs per 2 images), never on a pixel of an ignored class, and each \
gets t by comparing the tiers of its two points (equal tiers give 0, unless the map ranks classes \
within a tier). Each image's mask is the file under --masks with the same relative path and a \
.png (or other image) extension. The output is an ordinary labels file, annotator \
auto:<map name>: validate, merge, export and train read it. The same inputs and seed give the \
same bytes. Map format: docs/tiers.md.

With --traction INDEX.csv (the WayFAST dataset), --images is the dataset folder and the index \
names each sample's colour frame, path image and traction image (columns 1, 3 and 4, after a \
header row). Points are drawn on the driven path only, and t compares the traction μ under them: \
0 within --equal-band, else the point with more traction is the more traversable. Annotator \
auto:traction. docs/tiers.md has the details.")]
pub struct Args {
    /// Folder of images (searched recursively); with --traction, the dataset folder the index's
    /// paths are relative to.
    #[arg(long, value_name = "DIR")]
    pub images: PathBuf,
    /// Folder of class masks, laid out as the images are.
    #[arg(long, value_name = "DIR", required_unless_present = "traction")]
    pub masks: Option<PathBuf>,
    /// Tier map file, or a built-in map: rugd, ycor, ycor-ranked.
    #[arg(long, value_name = "MAP", required_unless_present = "traction")]
    pub tiers: Option<PathBuf>,
    /// Label from traction instead of masks: a WayFAST index CSV (colour frame, depth, path
    /// image, traction image, ...), paths relative to --images.
    #[arg(long, value_name = "INDEX.csv", conflicts_with_all = ["masks", "tiers"])]
    pub traction: Option<PathBuf>,
    /// With --traction: traction differences up to this (μ is 0 to 1) are labeled equal
    /// [default: 0.1].
    // An Option, not a default_value: clap's `requires` would not see a flag that always has
    // one. The conflicts too: clap drops a `requires` whose target conflicts with an argument
    // given, so `--masks M --equal-band F` would pass and ignore the band.
    #[arg(allow_negative_numbers = true,
        long,
        value_name = "F",
        value_parser = ranges::probability,
        requires = "traction",
        conflicts_with_all = ["masks", "tiers"]
    )]
    pub equal_band: Option<f64>,
    /// Labels file to write.
    #[arg(short, long, value_name = "LABELS.json")]
    pub output: PathBuf,
    /// Seed of the pair sampling: the same images, masks, map and seed give the same labels.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fraction of points forced into the bottom half of the image; the rest are uniform (the
    /// paper's RUGD setting).
    #[arg(long, value_name = "F", default_value_t = 0.9)]
    pub bottom_bias: f64,
    /// Intra-image pairs per image.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub intra_per_image: u32,
    /// Cross-image pairs per randomly paired couple of images.
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub cross_per_image_pair: u32,
    /// Minimum distance between an intra pair's points, as a fraction of min(W, H).
    #[arg(long, value_name = "F", default_value_t = 0.05)]
    pub min_separation: f64,
    /// Label the readable images when some cannot be read (corrupt, truncated, not an image),
    /// or their masks (or path and traction images) can't be (missing, unreadable, not the
    /// image's size), naming each; without it they stop autolabel. A mask with classes the map does not list stops it either way.
    /// `wrizz autolabel` again labels them too once they are fixed.
    #[arg(long)]
    pub skip_unreadable: bool,
}

pub fn run(args: Args) -> Result<()> {
    check_labels_output(&args.output)?;
    // Before the images are read: a mistake in the map or the index should not wait for them.
    let source = match (&args.traction, &args.masks, &args.tiers) {
        (Some(index), _, _) => Source::Traction(read_index(index)?),
        (None, Some(masks), Some(tiers)) => {
            Source::Masks(masks.clone(), Box::new(TierMap::open(tiers)?))
        }
        _ => unreachable!("clap requires --masks and --tiers without --traction"),
    };
    let settings = PlanSettings {
        seed: args.seed,
        intra_per_image: args.intra_per_image,
        cross_per_image_pair: args.cross_per_image_pair,
        min_separation: args.min_separation,
        bottom_bias: args.bottom_bias,
        overlap: 0.0,
        repeat: 0.0,
    };
    settings.check()?;
    let bar = crate::cli::progress::bar("reading images");
    let (found, tick) = (|n| bar.set_length(n as u64), || bar.inc(1));
    let scan = match &source {
        Source::Traction(rows) => {
            let listed = rows.iter().map(|r| r.image.clone()).collect();
            scan_listed_with(&args.images, listed, &found, &tick)?
        }
        Source::Masks(..) => scan_images_with(&args.images, &found, &tick)?,
    };
    bar.finish_and_clear();
    let images = super::plan::readable_images(
        scan,
        args.skip_unreadable,
        "label the others",
        "they get no labels (--skip-unreadable); once they are fixed, `wrizz autolabel` again labels them too",
    )?;
    let failures = if args.skip_unreadable {
        MaskFailures::Skip
    } else {
        MaskFailures::Stop
    };
    let bar = crate::cli::progress::bar(match source {
        Source::Masks(..) => "reading masks",
        Source::Traction(_) => "reading path and traction images",
    });
    bar.set_length(images.len() as u64);
    let tick = || bar.inc(1);
    let (out, from, files) = match &source {
        Source::Masks(masks, map) => (
            autolabel_scanned(&args.images, images, masks, map, settings, failures, &tick)?,
            format!("tier map {}", map.name),
            ("mask", "masks", "the masks"),
        ),
        Source::Traction(rows) => {
            let band = args.equal_band.unwrap_or(DEFAULT_EQUAL_BAND);
            (
                autolabel_traction(&args.images, rows, images, settings, band, failures, &tick)?,
                format!("traction (equal within {band})"),
                ("frame", "frames", "their path and traction images"),
            )
        }
    };
    bar.finish_and_clear();
    if !out.skipped_masks.is_empty() {
        let (one, many, fixed) = files;
        eprintln!(
            "warning: {}\ntheir images get no labels (--skip-unreadable); once {fixed} are \
             fixed, `wrizz autolabel` again labels them too",
            crate::images::listed_report(
                &format!(
                    "{} could not be used:",
                    crate::count(out.skipped_masks.len(), one, many)
                ),
                &out.skipped_masks
            )
        );
    }
    for image in &out.all_ignored {
        match source {
            Source::Masks(..) => {
                eprintln!("warning: the mask of {image} is all ignored classes; it gets no pairs")
            }
            // "frame: why".
            Source::Traction(_) => eprintln!("warning: {image}; it gets no pairs"),
        }
    }
    write_labels_file(&args.output, &out.labels)?;
    let [worse, equal, better] = out.t_counts();
    println!(
        "{}, {} from {from} (t = -1: {worse}, 0: {equal}, 1: {better})",
        crate::count(out.images, "image", "images"),
        crate::count(out.labels.len(), "label", "labels"),
    );
    println!("wrote {}", args.output.display());
    Ok(())
}

/// Where t comes from.
enum Source {
    Masks(PathBuf, Box<TierMap>),
    Traction(Vec<IndexRow>),
}
