//! `wrizz stats`: label counts, conflicts and inter-annotator agreement of label files.

use anyhow::Result;
use std::path::PathBuf;

use crate::labels::merge::{merge_paths, render_summary, ConflictPolicy};

/// Arguments of `wrizz stats`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Counts are of effective labels: retracted (undone) labels are gone and exact duplicates count \
once; `labels` excludes skipped pairs. Conflicts are counted, not resolved, unless --conflicts \
says otherwise. With --json one object is printed with keys labels, skipped, duplicates, \
conflicts, dropped, policy, annotators, by_kind, by_value, conflicts_by_annotators, agreement, \
conflict_list.")]
pub struct Args {
    /// Shards (*.jsonl), directories of shards and labels files.
    #[arg(required = true, value_name = "FILE")]
    pub inputs: Vec<PathBuf>,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Count as if merged with this policy (default: keep everything).
    #[arg(long, value_enum, default_value_t = ConflictPolicy::KeepAll)]
    pub conflicts: ConflictPolicy,
}

pub fn run(args: Args) -> Result<()> {
    let merged = merge_paths(&args.inputs, args.conflicts)?;
    if args.json {
        for w in &merged.warnings {
            eprintln!("warning: {w}");
        }
        println!("{}", serde_json::to_string_pretty(&merged.summary)?);
    } else {
        print!("{}", render_summary(&merged.summary));
        crate::cli::merge::print_findings(&merged);
    }
    Ok(())
}
