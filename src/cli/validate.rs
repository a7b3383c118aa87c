//! `wrizz validate`: check shards, labels files, plans and CSVs, optionally against the images.

use anyhow::{bail, Result};
use std::path::PathBuf;

use crate::labels::validate::validate;

/// Arguments of `wrizz validate`.
#[derive(clap::Args, Debug)]
#[command(after_help = "\
Every file is read in full and every problem is listed (bad lines with file:line). Against the \
images (--images, or else the folder the first plan among FILES remembers), each image a pair or \
label refers to must exist with the same size and fingerprint (labels imported from CSV without \
--images have no fingerprint; only their size is checked). Exits 1 if anything is wrong.")]
pub struct Args {
    /// Shards (*.jsonl), directories of shards, labels files, plans, CSV files.
    #[arg(required = true, value_name = "FILES")]
    pub inputs: Vec<PathBuf>,
    /// The images folder the labels and plans refer to [default: the one the first plan among
    /// FILES remembers].
    #[arg(long, value_name = "DIR")]
    pub images: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    let report = validate(&args.inputs, args.images.as_deref())?;
    for w in &report.warnings {
        eprintln!("warning: {w}");
    }
    for p in &report.problems {
        println!("{p}");
    }
    let plural = |n: usize| if n == 1 { "" } else { "s" };
    if !report.problems.is_empty() {
        let (n, inputs) = (report.problems.len(), args.inputs.len());
        bail!(
            "{n} problem{} in {inputs} input{}",
            plural(n),
            plural(inputs)
        );
    }
    for (path, what) in &report.files {
        println!("ok: {} ({what})", path.display());
    }
    if let Some(images) = &report.images {
        if let Some(plan) = &images.from_plan {
            println!(
                "images: {} (remembered by {})",
                images.root.display(),
                plan.display()
            );
        }
        println!(
            "all {} agree with {}",
            crate::count(report.files.len(), "file", "files"),
            crate::count(images.count, "image", "images")
        );
    }
    Ok(())
}
