//! `wrizz merge`: union of shards and label files into one sorted, deduplicated labels file.

use anyhow::Result;
use std::path::PathBuf;

use crate::labels::files::{check_labels_output, write_labels_file_with};
use crate::labels::merge::{merge_paths, render_summary, ConflictPolicy, Merged};

/// Arguments of `wrizz merge`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Exact duplicates (same pair, annotator and answer) collapse to one. A pair with different \
answers is a conflict, resolved by --conflicts. The output is sorted, so merging again with \
nothing new gives the same bytes; the output may be one of the inputs. The labels file keeps what \
the policy dropped and the repeat answers apart (set_aside, not trained on), so merging it later \
with new shards, or with its shards after more labeling or undo, gives what merging all the \
shards gives.")]
pub struct Args {
    /// Shards (*.jsonl), directories of shards (searched recursively) and labels files.
    #[arg(required = true, value_name = "SHARDS_OR_DIRS")]
    pub inputs: Vec<PathBuf>,
    /// Labels file to write.
    #[arg(short, long, value_name = "MERGED.json")]
    pub output: PathBuf,
    /// What to do with a pair whose answers differ. The default, majority, keeps the answer
    /// most labels gave and drops the pair on a tie: two disagreeing annotators lose the pair
    /// (an unreliable label), while a 2-to-1 vote keeps the consensus rather than wasting it.
    #[arg(long, value_enum, default_value_t = ConflictPolicy::Majority)]
    pub conflicts: ConflictPolicy,
}

/// Prints warnings and the first conflicts, as merge and stats do.
pub fn print_findings(merged: &Merged) {
    for w in &merged.warnings {
        eprintln!("warning: {w}");
    }
    for n in &merged.notes {
        eprintln!("note: {n}");
    }
    let list = &merged.summary.conflict_list;
    const SHOWN: usize = 10;
    for c in list.iter().take(SHOWN) {
        let who: Vec<String> = c.answers.iter().map(|(a, t)| format!("{a}={t}")).collect();
        println!("conflict: pair {} ({}): {}", c.pair, c.kind, who.join(" "));
    }
    if list.len() > SHOWN {
        println!("... and {} more conflicting pairs", list.len() - SHOWN);
    }
}

pub fn run(args: Args) -> Result<()> {
    check_labels_output(&args.output)?;
    let merged = merge_paths(&args.inputs, args.conflicts)?;
    write_labels_file_with(&args.output, &merged.labels, &merged.set_aside)?;
    print!("{}", render_summary(&merged.summary));
    print_findings(&merged);
    println!(
        "wrote {} to {}",
        crate::count(merged.labels.len(), "label", "labels"),
        args.output.display()
    );
    // The process ends now: freeing a million labels one by one would only add time.
    std::mem::forget(merged);
    Ok(())
}
