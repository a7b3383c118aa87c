//! How each arm of the study picks its next round of pairs: the planner's random round, or
//! the active round `wrizz plan --select active` makes (`train::active::select_round`).

use anyhow::Result;

use crate::labels::format::PlannedPair;
use crate::labels::plan::random_round;
use crate::train::active::select_round;
pub use crate::train::active::RoundRequest;

/// Which way an arm picks pairs after the shared first round.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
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

/// The next `req.budget` pairs of `arm` for `req.plan`; the random arm uses only the plan,
/// budget and seed, the active arm the model trained on `req.labels` too.
pub fn next_round(arm: Arm, req: &RoundRequest) -> Result<Vec<PlannedPair>> {
    match arm {
        Arm::Random => random_round(req.plan, req.budget, req.seed),
        Arm::Active => select_round(req),
    }
}
