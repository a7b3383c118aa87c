//! How each arm of the study picks its next round of pairs.
//!
//! TODO(lead): replace with crate::labels::plan::random_round / train::active::select_round at
//! merge. Until the `active` branch lands, both arms draw random rounds from this stand-in with
//! the interface's contract (2:1 intra:cross, the plan's separation and bottom bias, no pair
//! repeated), from different streams: the study then measures the spread of two random arms
//! (an A/A check of the protocol), not active selection.

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;
use std::path::Path;

use crate::labels::format::{Endpoint, PairKind, PairLabel, PlannedPair};
use crate::labels::plan::{Plan, PlanImage};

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
    _model: &Path,
    _images_dir: &Path,
    _labels: &[PairLabel],
    budget: usize,
    _random_mix: f64,
    seed: u64,
) -> Result<Vec<PlannedPair>> {
    match arm {
        Arm::Random => random_round(plan, budget, seed),
        // Stand-in: another random stream (see the module docs).
        Arm::Active => random_round(plan, budget, seed ^ 0xAC71_5E1E_C7ED),
    }
}

/// `budget` new random pairs for `plan`: two thirds intra, the rest cross, points as the plan
/// samples them, none repeating the plan's pairs.
pub fn random_round(plan: &Plan, budget: usize, seed: u64) -> Result<Vec<PlannedPair>> {
    if plan.images.len() < 2 {
        bail!(
            "a round needs at least two images, the plan has {}",
            plan.images.len()
        );
    }
    let s = &plan.settings;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut known: HashSet<_> = plan.pairs.iter().map(|p| p.id.clone()).collect();
    let intra = (budget * 2).div_ceil(3);
    let mut out = Vec::with_capacity(budget);
    let mut tries = 0usize;
    while out.len() < budget {
        tries += 1;
        if tries > 1000 * budget.max(1) {
            bail!(
                "cannot find {budget} new pairs on {} images",
                plan.images.len()
            );
        }
        let pick = |rng: &mut ChaCha8Rng| &plan.images[rng.random_range(0..plan.images.len())];
        let pair = if out.len() < intra {
            let im = pick(&mut rng);
            let (a, b) = (
                point(&mut rng, im, s.bottom_bias),
                point(&mut rng, im, s.bottom_bias),
            );
            let min_sep = (s.min_separation * im.w.min(im.h) as f64).max(1.0);
            let (dx, dy) = (a.x as f64 - b.x as f64, a.y as f64 - b.y as f64);
            if (dx * dx + dy * dy).sqrt() < min_sep {
                continue;
            }
            PlannedPair::new(PairKind::Intra, a, b)
        } else {
            let (ia, ib) = (pick(&mut rng), pick(&mut rng));
            if ia.path == ib.path {
                continue;
            }
            let a = point(&mut rng, ia, s.bottom_bias);
            PlannedPair::new(PairKind::Cross, a, point(&mut rng, ib, s.bottom_bias))
        };
        if known.insert(pair.id.clone()) {
            out.push(pair);
        }
    }
    Ok(out)
}

fn point(rng: &mut ChaCha8Rng, im: &PlanImage, bottom_bias: f64) -> Endpoint {
    let forced = rng.random::<f64>() < bottom_bias;
    let x = rng.random_range(0..im.w);
    let y = if forced {
        rng.random_range(im.h / 2..im.h)
    } else {
        rng.random_range(0..im.h)
    };
    Endpoint {
        image: im.path.clone(),
        x,
        y,
        w: im.w,
        h: im.h,
        fp: im.fp.clone(),
    }
}
