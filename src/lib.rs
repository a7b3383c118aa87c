//! wrizz: W-RIZZ weakly-supervised relative traversability estimation.
//!
//! Data flows one way (docs/architecture.md):
//! images -> `labels::plan` -> pairs -> `tui` (label) -> shards (`labels::shard`) -> `labels::merge`
//! -> dataset -> `train` -> checkpoint -> eval / predict.
//!
//! Everything outside `train` (and `train::config`, plain Rust) builds without libtorch.

pub mod cli;
pub mod fsio;
pub mod images;
pub mod labels;
pub mod metrics;
pub mod simulate;
pub mod synth;
pub mod tiers;
pub mod traction;
pub mod tui;

/// Only `train::config` builds without the `train` feature (the CLI parses into it).
pub mod train;

/// A flag mistake that clap's rules can't express (a combination, or a value that depends on
/// another flag), found before any work starts. main prints it as it prints clap's own and exits
/// with status 2, so scripts tell a wrong command line from a run that failed (status 1).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);

/// The error of a command line that has to change.
pub fn usage(message: impl Into<String>) -> anyhow::Error {
    UsageError(message.into()).into()
}

/// `bail!` for a `UsageError`: returns it, formatted as `format!` does.
#[macro_export]
macro_rules! bail_usage {
    ($($arg:tt)*) => {
        return Err($crate::usage(format!($($arg)*)))
    };
}

/// `n` and the noun for it: `one` when n is 1, else `many` ("1 epoch", "3 epochs", "0 labels").
pub fn count(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_count_of_one_takes_the_singular() {
        assert_eq!(super::count(1, "epoch", "epochs"), "1 epoch");
        assert_eq!(super::count(0, "label", "labels"), "0 labels");
        assert_eq!(
            super::count(3, "image pair", "image pairs"),
            "3 image pairs"
        );
    }
}
