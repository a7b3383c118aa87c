//! CLI glue only: parse arguments, dispatch to `wrizz::cli::*`, map errors to exit codes.

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use std::ffi::OsString;
use std::process::ExitCode;
use wrizz::cli;

#[derive(Parser, Debug)]
#[command(
    name = "wrizz",
    version,
    about = "W-RIZZ relative traversability: plan point pairs, label them in a terminal, merge shards, train and evaluate",
    long_about = None,
    propagate_version = true,
    after_help = "Exit status: 0 on success; 1 when the work failed (bad input, a missing file); 2 for a \
                  wrong command line, found before any work starts; 141 when the output pipe closed."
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
    /// Label pairs automatically from class masks and a tier map (the paper's automatic labels),
    /// or from WayFAST's traction images.
    Autolabel(cli::autolabel::Args),
    /// Generate synthetic outdoor scenes with ground-truth traversability.
    Synth(cli::synth::Args),
    /// Train a traversability network on pairwise labels.
    Train(cli::train::Args),
    /// Score checkpoints by human disagreement rate (HDR) on labeled pairs.
    Eval(cli::eval::Args),
    /// Write traversability heatmaps for images.
    Predict(cli::predict::Args),
    /// Write a trained model as TorchScript, or as the authors' PyTorch state_dict.
    ExportModel(cli::export_model::Args),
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

/// Whether this binary links libtorch (the default `train` feature).
const HAS_TRAIN: bool = cfg!(feature = "train");

/// The subcommands that run libtorch; a build without the `train` feature marks them in its help
/// and refuses them at once.
const TRAIN_COMMANDS: &[&str] = &[
    "train",
    "eval",
    "predict",
    "export-model",
    "study",
    "demo",
    "bench-train",
];

/// What a build without libtorch appends to those commands' one-line help.
const NOT_IN_THIS_BUILD: &str = "(not in this build: needs libtorch; `make build`)";

/// The libtorch subcommand `argv` runs when this build has none, so it fails before clap asks
/// for its required flags (which could not be used anyway). None parses as usual: any other
/// command, a build with libtorch, or the command's --help (which shows it is not in this build).
fn unavailable_command(argv: &[OsString], has_train: bool) -> Option<&'static str> {
    if has_train {
        return None;
    }
    // The top level takes no options besides --help and --version, so the command comes first.
    let name = argv.get(1)?.to_str()?;
    let known = TRAIN_COMMANDS.iter().find(|c| **c == name)?;
    let asks_help = argv[2..]
        .iter()
        .take_while(|a| *a != "--")
        .any(|a| a == "--help" || a == "-h");
    (!asks_help).then_some(*known)
}

/// The CLI, with the libtorch commands' help marked as missing when this build has no libtorch.
fn command(has_train: bool) -> clap::Command {
    let mut cmd = Cli::command();
    if !has_train {
        for name in TRAIN_COMMANDS {
            cmd = cmd.mut_subcommand(*name, |sub| {
                let about = sub.get_about().map(|a| a.to_string()).unwrap_or_default();
                sub.about(format!("{about} {NOT_IN_THIS_BUILD}"))
            });
        }
    }
    cmd
}

fn parse(argv: Vec<OsString>) -> Result<Cli, clap::Error> {
    let mut cmd = command(HAS_TRAIN);
    let mut matches = cmd.try_get_matches_from_mut(argv)?;
    Cli::from_arg_matches_mut(&mut matches).map_err(|e| e.format(&mut cmd))
}

fn main() -> ExitCode {
    let argv: Vec<OsString> = std::env::args_os().collect();
    if let Some(name) = unavailable_command(&argv, HAS_TRAIN) {
        eprintln!(
            "error: wrizz {name} needs libtorch: {}",
            cli::train::NO_TRAIN_FEATURE
        );
        return ExitCode::FAILURE;
    }
    unset_empty_env_flags();
    let cli = parse(argv).unwrap_or_else(|e| exit_usage(e));
    end_quietly_when_output_fails();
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
        Command::ExportModel(a) => cli::export_model::run(a),
        Command::Simulate(a) => cli::simulate::run(a),
        Command::Study(a) => cli::study::run(a),
        Command::Demo(a) => cli::demo::run(a),
        Command::BenchTrain(a) => cli::bench_train::run(a),
        Command::TtyWatchdog => wrizz::tui::watchdog::run(),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        // A command that writes its output with `?` (`stats --watch`) ends as `println!` does
        // on a closed pipe: quietly (see `end_quietly_when_output_fails`).
        Err(e) if is_closed_pipe(&e) => ExitCode::from(141),
        Err(e) if e.is::<wrizz::UsageError>() => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("error: {}", error_chain(&e));
            ExitCode::FAILURE
        }
    }
}

/// Flags whose value may come from the environment: a bad value there is named as the
/// variable's, since clap's own message names only the flag, which the user never typed.
const FLAGS_FROM_ENV: &[(&str, &str)] = &[("graphics", "WRIZZ_GRAPHICS")];

/// A variable of `FLAGS_FROM_ENV` set to nothing (`WRIZZ_GRAPHICS=`) counts as unset, the usual
/// convention: clap would take it for a missing value. Called before any thread starts, as
/// changing the environment needs.
fn unset_empty_env_flags() {
    for (_, var) in FLAGS_FROM_ENV {
        if std::env::var_os(var).is_some_and(|v| v.is_empty()) {
            std::env::remove_var(var);
        }
    }
}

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

/// `println!` panics when standard output fails. A closed pipe (`wrizz stats | head -1`) then
/// ends the command quietly with status 141, as SIGPIPE ends other Unix tools; any other failure
/// (a full disk behind `>`) is one line on stderr and status 1, not a panic and a backtrace.
/// Commands write their files before their summaries, and long runs (train, demo, study) print
/// their progress without panicking (`cli::progress::say`), so nothing is lost here.
fn end_quietly_when_output_fails() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let payload = info.payload();
        let text = payload
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| payload.downcast_ref::<&str>().copied())
            .unwrap_or_default();
        match output_failure(text) {
            Some(OutputFailure::ClosedPipe) => std::process::exit(141),
            Some(OutputFailure::Other(why)) => {
                use std::io::Write;
                let _ = writeln!(std::io::stderr(), "error: cannot write the output: {why}");
                std::process::exit(1);
            }
            None => default(info),
        }
    }));
}

fn is_closed_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

#[derive(Debug, PartialEq)]
enum OutputFailure<'a> {
    ClosedPipe,
    Other(&'a str),
}

/// What a panic message of `println!`/`eprintln!` says failed, if it is one.
fn output_failure(panic: &str) -> Option<OutputFailure<'_>> {
    let why = panic
        .strip_prefix("failed printing to stdout: ")
        .or_else(|| panic.strip_prefix("failed printing to stderr: "))?;
    Some(if why.starts_with("Broken pipe") {
        OutputFailure::ClosedPipe
    } else {
        OutputFailure::Other(why)
    })
}

/// The error and its causes joined with ": ", like anyhow's `{:#}`, but without a cause whose
/// text the message before it already ends with: some library errors (the image crate's
/// decoding errors) print their source inside their own message.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain().map(|c| tidy_io_debug(&c.to_string())) {
        if out.is_empty() {
            out = cause;
        } else if !out.ends_with(&cause) {
            out.push_str(": ");
            out.push_str(&cause);
        }
    }
    out
}

/// An OS error that a library printed in Rust's debug form (safetensors 0.3, under tch, shows
/// `IoError(Os { code: 28, kind: StorageFull, message: "No space left on device" })`) as it
/// reads elsewhere: `No space left on device (os error 28)`.
fn tidy_io_debug(text: &str) -> String {
    let mut out = text.to_string();
    while let Some(at) = out.find("Os { code: ") {
        let rest = &out[at..];
        let (Some(code_end), Some(msg_at)) = (rest.find(','), rest.find("message: \"")) else {
            break;
        };
        let code = &rest["Os { code: ".len()..code_end];
        let msg_start = msg_at + "message: \"".len();
        let Some(msg_len) = rest[msg_start..].find("\" }") else {
            break;
        };
        let message = &rest[msg_start..msg_start + msg_len];
        let mut start = at;
        let mut end = at + msg_start + msg_len + "\" }".len();
        // The wrapper around it, if any: `IoError(...)`.
        if out[..start].ends_with("IoError(") && out[end..].starts_with(')') {
            start -= "IoError(".len();
            end += 1;
        }
        out = format!(
            "{}{message} (os error {code}){}",
            &out[..start],
            &out[end..]
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn os_errors_in_debug_form_read_as_os_errors() {
        assert_eq!(
            tidy_io_debug(
                "writing x: IoError(Os { code: 28, kind: StorageFull, message: \"No space left on device\" })"
            ),
            "writing x: No space left on device (os error 28)"
        );
        assert_eq!(tidy_io_debug("plain text"), "plain text");
    }

    #[test]
    fn an_error_from_a_closed_pipe_is_told_apart() {
        let pipe = anyhow::Error::new(std::io::Error::from(std::io::ErrorKind::BrokenPipe))
            .context("drawing the report");
        assert!(is_closed_pipe(&pipe));
        let full = anyhow::Error::new(std::io::Error::from(std::io::ErrorKind::StorageFull));
        assert!(!is_closed_pipe(&full));
    }

    #[test]
    fn print_failures_are_told_apart_from_other_panics() {
        assert_eq!(
            output_failure("failed printing to stdout: Broken pipe (os error 32)"),
            Some(OutputFailure::ClosedPipe)
        );
        assert_eq!(
            output_failure("failed printing to stdout: No space left on device (os error 28)"),
            Some(OutputFailure::Other(
                "No space left on device (os error 28)"
            ))
        );
        assert_eq!(output_failure("index out of bounds"), None);
    }
    use anyhow::Context;

    fn argv(words: &[&str]) -> Vec<OsString> {
        std::iter::once("wrizz")
            .chain(words.iter().copied())
            .map(OsString::from)
            .collect()
    }

    #[test]
    fn libtorch_commands_fail_at_once_in_a_build_without_it() {
        for words in [
            &["train"][..],
            &["train", "--labels", "l", "--out", "r"],
            &["eval", "runs/r1"],
            &["predict"],
            &["study", "--", "--help"],
            &["demo"],
            &["bench-train", "--steps", "3"],
        ] {
            let name = unavailable_command(&argv(words), false);
            assert_eq!(name, Some(words[0]), "{words:?}");
            assert_eq!(unavailable_command(&argv(words), true), None, "{words:?}");
        }
        for words in [
            &[][..],
            &["--help"],
            &["--version"],
            &["label", "plan.json", "-n", "a"],
            &["plan", "train"],
            &["help", "train"],
            &["train", "--help"],
            &["eval", "-h"],
        ] {
            assert_eq!(unavailable_command(&argv(words), false), None, "{words:?}");
        }
    }

    #[test]
    fn the_help_gives_the_exit_statuses_scripts_rely_on() {
        let help = command(true).term_width(1000).render_help().to_string();
        for status in [
            "0 on success",
            "1 when the work failed",
            "2 for a wrong command line",
        ] {
            assert!(help.contains(status), "{status}: {help}");
        }
    }

    #[test]
    fn the_help_of_a_build_without_libtorch_marks_its_commands() {
        let help = |has_train| {
            command(has_train)
                .term_width(1000)
                .render_help()
                .to_string()
        };
        let without = help(false);
        for line in without.lines().filter(|l| {
            let name = l.split_whitespace().next().unwrap_or("");
            TRAIN_COMMANDS.contains(&name)
        }) {
            assert!(line.contains("not in this build"), "{without}");
        }
        // Every libtorch command but the hidden bench-train.
        assert_eq!(
            without.matches("not in this build").count(),
            TRAIN_COMMANDS.len() - 1,
            "{without}"
        );
        assert!(!help(true).contains("not in this build"));
        let train = command(false)
            .find_subcommand_mut("train")
            .unwrap()
            .render_help()
            .to_string();
        assert!(train.contains(NOT_IN_THIS_BUILD), "{train}");
        // The mark is added to what each command says, not put in its place.
        let bench = command(false);
        let about = bench.find_subcommand("bench-train").unwrap().get_about();
        assert!(
            about.unwrap().to_string().starts_with("Measure trainer"),
            "{about:?}"
        );
    }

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
