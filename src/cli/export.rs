//! `wrizz export`: labels to the paper's reference CSV.

use anyhow::{bail, Result};
use std::path::PathBuf;

use crate::labels::csv::export_csv;
use crate::labels::files::{check_output, FileKind};
use crate::labels::merge::{merge_paths, ConflictPolicy};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// imageA_name,imageB_name,width,height,labels with `(i,x,y,j,x,y,t)` tuples, 3 per row.
    WrizzCsv,
}

/// Arguments of `wrizz export`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Rows hold an image couple's intra A, intra B and cross label. Labels that cannot join such a \
row get rows of their own (partial rows); 'skip' answers and cross labels between images of \
different sizes cannot be written and are counted. Annotator, time and fingerprints are not in \
the CSV.")]
pub struct Args {
    /// Output format.
    #[arg(long, value_enum, default_value_t = Format::WrizzCsv)]
    pub format: Format,
    /// Labels files, shards or directories of shards (merged first).
    #[arg(required = true, value_name = "MERGED.json")]
    pub inputs: Vec<PathBuf>,
    /// CSV file to write.
    #[arg(short, long, value_name = "FILE.csv")]
    pub output: PathBuf,
    /// How conflicts are resolved when the inputs have any (as in `wrizz merge`).
    #[arg(long, value_enum, default_value_t = ConflictPolicy::Majority)]
    pub conflicts: ConflictPolicy,
}

pub fn run(args: Args) -> Result<()> {
    check_output(&args.output, FileKind::Csv)?;
    let merged = merge_paths(&args.inputs, args.conflicts)?;
    for w in &merged.warnings {
        eprintln!("warning: {w}");
    }
    if merged.summary.conflicts > 0 {
        eprintln!(
            "note: {} resolved by --conflicts {}",
            crate::count(
                merged.summary.conflicts,
                "conflicting pair",
                "conflicting pairs"
            ),
            crate::labels::merge::policy_name(args.conflicts)
        );
    }
    let (bytes, r) = export_csv(&merged.labels)?;
    if r.labels == 0 && !merged.labels.is_empty() {
        bail!(
            "none of the {} labels can be written as CSV",
            merged.labels.len()
        );
    }
    check_output(&args.output, FileKind::Csv)?;
    crate::fsio::write_atomic(&args.output, &bytes)?;
    println!(
        "wrote {} in {} to {} ({} of 3, {})",
        crate::count(r.labels, "label", "labels"),
        crate::count(r.rows, "row", "rows"),
        args.output.display(),
        crate::count(r.full_rows, "full row", "full rows"),
        crate::count(r.partial_rows, "partial row", "partial rows")
    );
    if r.partial_rows > 0 {
        println!(
            "note: {} fewer than 3 labels: labels without an intra/cross partner got rows of their own",
            if r.partial_rows == 1 {
                "1 row holds".to_string()
            } else {
                format!("{} rows hold", r.partial_rows)
            }
        );
    }
    if r.skipped_not_written > 0 {
        println!(
            "note: {} not written (the CSV has no skip)",
            crate::count(r.skipped_not_written, "'skip' answer", "'skip' answers")
        );
    }
    if r.mixed_size_not_written > 0 {
        println!(
            "note: {} between images of different sizes not written (one width/height per row)",
            crate::count(r.mixed_size_not_written, "cross label", "cross labels")
        );
    }
    Ok(())
}
