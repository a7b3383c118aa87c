//! How each arm of the study picks its next round of pairs: the planner's random round, or
//! the active round `wrizz plan --select active` makes (`train::active::select_round`).

use anyhow::Result;
use std::path::Path;

use crate::labels::format::{PairLabel, PlannedPair};
use crate::labels::plan::{random_round, Plan};
use crate::train::active::{select_round, RoundRequest};

/// Which way an arm picks pairs after the shared first round.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum)]
pub enum Arm {
    Random,
    Active,
}

impl Arm {
    pub fn name(self) -> &'static str {
        match self {
            Arm::Random => "random",
            Arm::Active => "active",
        }
    }
}

/// The next `budget` pairs of `arm` for `plan`, given the model trained on `labels` (the
/// arguments of `train::active::RoundRequest`).
pub fn next_round(
    arm: Arm,
    plan: &Plan,
    model: &Path,
    images_dir: &Path,
    labels: &[PairLabel],
    budget: usize,
    random_mix: f64,
    seed: u64,
) -> Result<Vec<PlannedPair>> {
    match arm {
        Arm::Random => random_round(plan, budget, seed),
        Arm::Active => select_round(&RoundRequest {
            model,
            plan,
            images_dir,
            labels,
            budget,
            random_mix,
            seed,
        }),
    }
}
