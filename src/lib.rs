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
pub mod tui;

/// Only `train::config` builds without the `train` feature (the CLI parses into it).
pub mod train;
