//! One module per subcommand: its clap `Args` and a `run` that calls into the library.
//! main.rs only dispatches.

pub mod autolabel;
pub mod bench_train;
pub mod demo;
pub mod eval;
pub mod eval_tiers;
pub mod export;
pub mod import;
pub mod label;
pub mod merge;
pub mod plan;
pub mod predict;
pub mod progress;
pub mod simulate;
pub mod stats;
pub mod study;
pub mod synth;
pub mod train;
pub mod validate;
