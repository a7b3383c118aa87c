//! `wrizz import`: the paper's reference CSV to a wrizz labels file.

use anyhow::Result;
use std::path::PathBuf;

use crate::labels::csv::{import_csv_counted, ImageTable, ImportOptions};
use crate::labels::files::{check_labels_output, write_labels_file_with};
use crate::labels::merge::{merge, render_summary, ConflictPolicy};

/// Arguments of `wrizz import`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Accepts (..) or [..] tuples, quoted or not, and rows with any number of labels. With a header, \
columns are found by name (any order; others, such as pandas' index, ignored). Points on or past \
the border are clamped into the image as the reference's loader does, and counted; --strict \
rejects them instead. The CSV has no annotator, time or fingerprints: labels get --annotator, an \
empty time, shown_ms 0 and an empty fingerprint, unless --images is given, which fills \
fingerprints and checks every size.")]
pub struct Args {
    /// CSV file(s) to read.
    #[arg(required = true, value_name = "FILE.csv")]
    pub inputs: Vec<PathBuf>,
    /// Labels file to write.
    #[arg(short, long, value_name = "LABELS.json")]
    pub output: PathBuf,
    /// Annotator name given to the imported labels.
    #[arg(long, default_value = "import")]
    pub annotator: String,
    /// Images folder: fill fingerprints and check that every image exists with the row's size.
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
    /// Reject points on or past the border instead of clamping them into the image.
    #[arg(long)]
    pub strict: bool,
}

pub fn run(args: Args) -> Result<()> {
    check_labels_output(&args.output)?;
    let table: Option<ImageTable> = match &args.images {
        Some(root) => Some(
            crate::labels::plan::scan_images(root)?
                .into_iter()
                .map(|i| (i.path, (i.w, i.h, i.fp)))
                .collect(),
        ),
        None => None,
    };
    let opts = ImportOptions {
        annotator: args.annotator.clone(),
        clamp: !args.strict,
    };
    let mut labels = Vec::new();
    let (mut clamped, mut first_clamped) = (0, None);
    let (mut merged_points, mut first_merged) = (0, None);
    for path in &args.inputs {
        let bytes = crate::fsio::read_named(path)?;
        let read = import_csv_counted(path, &bytes, &opts, table.as_ref())?;
        labels.extend(read.labels);
        clamped += read.clamped;
        first_clamped = first_clamped.or(read.first_clamped);
        merged_points += read.merged_by_clamp;
        first_merged = first_merged.or(read.first_merged);
    }
    // Sorted and deduplicated like a merge; conflicts in the CSV are kept as they are.
    let merged = merge(labels, ConflictPolicy::KeepAll);
    write_labels_file_with(&args.output, &merged.labels, &merged.set_aside)?;
    print!("{}", render_summary(&merged.summary));
    if let Some(first) = first_clamped {
        // A note, like merge's and export's: on stderr, so stdout stays the summary.
        eprintln!(
            "note: clamped {} on or past the border into their images, as the reference's loader does (first at {first}; --strict rejects them)",
            crate::count(clamped, "point", "points")
        );
    }
    if let Some(first) = first_merged {
        eprintln!(
            "note: left out {} whose two points clamping put on one pixel, which no label can hold (first at {first})",
            crate::count(merged_points, "intra pair", "intra pairs")
        );
    }
    println!(
        "wrote {} to {}",
        crate::count(merged.labels.len(), "label", "labels"),
        args.output.display()
    );
    Ok(())
}
