//! One module per subcommand: its clap `Args` and a `run` that calls into the library.
//! main.rs only dispatches.

pub mod autolabel;
pub mod bench_train;
pub mod demo;
pub mod eval;
pub mod eval_tiers;
pub mod export;
pub mod export_model;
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

/// Says at the start when bf16 was asked of a CPU that runs it on the slow fallback.
#[cfg(feature = "train")]
fn warn_of_bf16_fallback(
    precision: crate::train::config::Precision,
    device: crate::train::config::DeviceChoice,
) {
    use crate::train::config::Precision;
    if let Some(warning) = precision.fallback_warning(device, Precision::cpu_multiplies_bf16()) {
        eprintln!("{warning}");
    }
}
