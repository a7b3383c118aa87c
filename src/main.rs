//! CLI glue only: parse arguments, dispatch to `wrizz::cli::*`, map errors to exit codes.

use clap::{Parser, Subcommand};
use std::process::ExitCode;
use wrizz::cli;

#[derive(Parser, Debug)]
#[command(
    name = "wrizz",
    version,
    about = "W-RIZZ relative traversability: plan point pairs, label them in a terminal, merge shards, train and evaluate",
    long_about = None,
    propagate_version = true
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Sample point pairs on a folder of images into a plan (3 pairs per 2 images by default).
    Plan(cli::plan::Args),
    /// Label pairs in the terminal (works over SSH and in tmux).
    Label(cli::label::Args),
    /// Merge label shards into one deduplicated, sorted label file.
    Merge(cli::merge::Args),
    /// Print label counts, conflicts and inter-annotator agreement.
    Stats(cli::stats::Args),
    /// Check label files and plans against the images.
    Validate(cli::validate::Args),
    /// Export labels to the paper's reference CSV format.
    Export(cli::export::Args),
    /// Import labels from the paper's reference CSV format.
    Import(cli::import::Args),
    /// Label pairs automatically from class masks and a tier map (the paper's automatic labels).
    Autolabel(cli::autolabel::Args),
    /// Generate synthetic outdoor scenes with ground-truth traversability.
    Synth(cli::synth::Args),
    /// Train a traversability network on pairwise labels.
    Train(cli::train::Args),
    /// Score checkpoints by human disagreement rate (HDR) on labeled pairs.
    Eval(cli::eval::Args),
    /// Write traversability heatmaps for images.
    Predict(cli::predict::Args),
    /// Answer a plan's pairs from ground truth with a simulated annotator.
    Simulate(cli::simulate::Args),
    /// Learning curves with the simulated annotator: HDR against labels, random vs active pairs.
    Study(cli::study::Args),
    /// Run the built-in demo: synthetic scenes, simulated labels, training, HDR table.
    Demo(cli::demo::Args),
    /// Measure trainer and inference throughput (for docs/benchmarks.md).
    #[command(hide = true)]
    BenchTrain(cli::bench_train::Args),
    /// The labeler's watchdog: restores the terminal if the labeler is killed (-9).
    #[command(name = "__tty-watchdog", hide = true)]
    TtyWatchdog,
}

fn main() -> ExitCode {
    let cli = Cli::try_parse().unwrap_or_else(|e| exit_usage(e));
    // Before any tensor exists: large libtorch tensors reuse freed heap memory instead of fresh
    // zeroed pages (src/train/malloc.rs). The labeler and its watchdog make no tensors.
    #[cfg(feature = "train")]
    if !matches!(cli.command, Command::Label(_) | Command::TtyWatchdog) {
        wrizz::train::malloc::keep_freed_memory();
    }
    let result = match cli.command {
        Command::Plan(a) => cli::plan::run(a),
        Command::Label(a) => cli::label::run(a),
        Command::Merge(a) => cli::merge::run(a),
        Command::Stats(a) => cli::stats::run(a),
        Command::Validate(a) => cli::validate::run(a),
        Command::Export(a) => cli::export::run(a),
        Command::Import(a) => cli::import::run(a),
        Command::Autolabel(a) => cli::autolabel::run(a),
        Command::Synth(a) => cli::synth::run(a),
        Command::Train(a) => cli::train::run(a),
        Command::Eval(a) => cli::eval::run(a),
        Command::Predict(a) => cli::predict::run(a),
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Study(a) => cli::study::run(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::BenchTrain(a) => cli::bench_train::run(a),
        Command::TtyWatchdog => wrizz::tui::watchdog::run(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// Flags whose value may come from the environment: a bad value there is named as the
/// variable's, since clap's own message names only the flag, which the user never typed.
const FLAGS_FROM_ENV: &[(&str, &str)] = &[("graphics", "WRIZZ_GRAPHICS")];

fn exit_usage(e: clap::Error) -> ! {
    use clap::error::{ContextKind, ContextValue, ErrorKind};
    if e.kind() == ErrorKind::InvalidValue {
        if let Some(ContextValue::String(arg)) = e.get(ContextKind::InvalidArg) {
            let typed = |flag: &str| {
                std::env::args()
                    .any(|a| a == format!("--{flag}") || a.starts_with(&format!("--{flag}=")))
            };
            for (flag, var) in FLAGS_FROM_ENV {
                if arg.starts_with(&format!("--{flag}")) && !typed(flag) {
                    if let Ok(value) = std::env::var(var) {
                        let _ = e.print();
                        eprintln!(
                            "note: that value ({value:?}) came from the environment variable {var}; \
                             set it to one of the values above, or unset it"
                        );
                        std::process::exit(2);
                    }
                }
            }
        }
    }
    e.exit()
}

/// The error and its causes joined with ": ", like anyhow's `{:#}`, but without a cause whose
/// text the message before it already ends with: some library errors (the image crate's
/// decoding errors) print their source inside their own message.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain().map(|c| c.to_string()) {
        if out.is_empty() {
            out = cause;
        } else if !out.ends_with(&cause) {
            out.push_str(": ");
            out.push_str(&cause);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::error_chain;
    use anyhow::Context;

    #[test]
    fn a_cause_already_in_its_message_is_not_repeated() {
        #[derive(Debug)]
        struct Inner;
        impl std::fmt::Display for Inner {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("Invalid PNG signature.")
            }
        }
        impl std::error::Error for Inner {}
        #[derive(Debug)]
        struct Outer(Inner);
        impl std::fmt::Display for Outer {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "Format error decoding Png: {}", self.0)
            }
        }
        impl std::error::Error for Outer {
            fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
                Some(&self.0)
            }
        }
        let e = Err::<(), _>(Outer(Inner))
            .context("a.png: corrupt or unsupported image")
            .unwrap_err();
        assert_eq!(
            error_chain(&e),
            "a.png: corrupt or unsupported image: Format error decoding Png: Invalid PNG signature."
        );
        let plain = Err::<(), _>(std::io::Error::other("disk full"))
            .context("writing x")
            .unwrap_err();
        assert_eq!(error_chain(&plain), format!("{plain:#}"));
    }
}
