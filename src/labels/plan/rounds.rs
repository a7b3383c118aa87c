//! Rounds: a plan extended by `budget` new pairs at a time, picked at random or by a score
//! (active selection, `train::active`), never repeating a pair the plan has.
//!
//! A round first draws candidates: random pairs on a random subset of the plan's images, with
//! the plan's separation and bottom bias. It then picks `budget` of them under the diversity
//! rules: 2 intra : 1 cross, at most `MAX_INTRA_PER_IMAGE` intra pairs per image and
//! `MAX_CROSS_PER_IMAGE_PAIR` cross pair per image pair. A `random_mix` share of each kind is
//! picked at random, the rest by falling score. The picks come back interleaved (random and
//! scored, intra and cross evenly spread, best scores first), so labeling part of a round
//! still gives its mix. All draws come from named ChaCha8 streams of the round's seed and the
//! plan's pair count: the same plan and seed give the same round.

use anyhow::{bail, Result};
use rand::seq::SliceRandom;
use rand::Rng;
use std::collections::{HashMap, HashSet};

use super::sampling::{endpoint, mark_repeats, sample_allowed, separated_points, stream};
use super::{Plan, PlanImage};
use crate::labels::format::{Endpoint, PairKind, PlannedPair};

/// Share of an active round picked at random (`--random-mix`).
pub const DEFAULT_RANDOM_MIX: f64 = 0.25;
/// Intra pairs one image may get in one round.
pub const MAX_INTRA_PER_IMAGE: usize = 2;
/// Cross pairs one couple of images may get in one round.
pub const MAX_CROSS_PER_IMAGE_PAIR: usize = 1;
/// Candidate intra pairs drawn per candidate image.
const INTRA_CANDIDATES_PER_IMAGE: usize = 8;
/// Candidate cross pairs drawn per candidate image.
const CROSS_CANDIDATES_PER_IMAGE: usize = 4;
/// Candidate images per pair of budget (and at least `MIN_CANDIDATE_IMAGES`): enough for the
/// limits, few enough that scoring a round of 20 on 13k images predicts 64 maps, not 13k.
const CANDIDATE_IMAGES_PER_PAIR: usize = 3;
const MIN_CANDIDATE_IMAGES: usize = 64;

/// `budget` new random pairs for `plan` (2:1 intra:cross, the plan's separation and bottom
/// bias), none repeating the plan's pairs.
pub fn random_round(plan: &Plan, budget: usize, seed: u64) -> Result<Vec<PlannedPair>> {
    let candidates = round_candidates(plan, budget, seed)?;
    pick_round(plan, &candidates, None, budget, 1.0, seed)
}

/// How many intra and cross pairs a round of `budget` on `images` images gets: 2:1 (rounded
/// towards intra), a kind the plan does not sample gets none, and what a kind cannot hold
/// under the per-round limits goes to the other. An error when the limits cannot hold it.
pub fn round_quotas(plan: &Plan, images: usize, budget: usize) -> Result<(usize, usize)> {
    if budget == 0 {
        bail!("--budget must be at least 1 (the number of pairs to add this round)");
    }
    let intra_cap = if plan.settings.intra_per_image == 0 {
        0
    } else {
        images * MAX_INTRA_PER_IMAGE
    };
    let cross_cap = if plan.settings.cross_per_image_pair == 0 {
        0
    } else {
        images * images.saturating_sub(1) / 2 * MAX_CROSS_PER_IMAGE_PAIR
    };
    if budget > intra_cap + cross_cap {
        let images = crate::count(images, "image", "images");
        bail!(
            "a round of {budget} pairs on {images} breaks the per-round limits (at most \
             {MAX_INTRA_PER_IMAGE} intra pairs per image and {MAX_CROSS_PER_IMAGE_PAIR} cross \
             pair per image pair: {} pairs); lower --budget and add more rounds",
            intra_cap + cross_cap
        );
    }
    let mut intra = (budget * 2).div_ceil(3).min(intra_cap);
    let mut cross = budget - intra;
    if cross > cross_cap {
        intra += cross - cross_cap;
        cross = cross_cap;
    }
    Ok((intra, cross))
}

/// Unordered endpoints: a pair and its swap ask the same question.
type PairKey = ((String, u32, u32), (String, u32, u32));

fn key(a: &Endpoint, b: &Endpoint) -> PairKey {
    let ka = (a.image.clone(), a.x, a.y);
    let kb = (b.image.clone(), b.x, b.y);
    if ka <= kb {
        (ka, kb)
    } else {
        (kb, ka)
    }
}

/// Candidate pairs for a round of `budget`: intra and cross pairs on a random subset of the
/// plan's images (all of them when there are few), none repeating a pair of the plan in either
/// orientation, none twice. Checks the budget against the limits first.
pub fn round_candidates(plan: &Plan, budget: usize, seed: u64) -> Result<Vec<PlannedPair>> {
    round_quotas(plan, plan.images.len(), budget)?;
    let round = plan.pairs.len().to_string();
    let mut rng = stream(seed, &["round", &round, "images"]);
    let mut chosen: Vec<&PlanImage> = plan.images.iter().collect();
    chosen.shuffle(&mut rng);
    chosen.truncate((budget * CANDIDATE_IMAGES_PER_PAIR).max(MIN_CANDIDATE_IMAGES));
    chosen.sort_by(|a, b| a.path.cmp(&b.path));

    let mut seen: HashSet<PairKey> = plan.pairs.iter().map(|p| key(&p.a, &p.b)).collect();
    let mut out = Vec::new();
    let mut push = |pair: PlannedPair, out: &mut Vec<PlannedPair>| {
        if seen.insert(key(&pair.a, &pair.b)) {
            out.push(pair);
        }
    };
    let any = &|_: &str, _: u32, _: u32| true;
    let s = &plan.settings;
    if s.intra_per_image > 0 {
        for im in &chosen {
            let mut rng = stream(seed, &["round", &round, "intra", &im.path]);
            let mut tries = 0;
            for _ in 0..INTRA_CANDIDATES_PER_IMAGE {
                let (p, q) = separated_points(&mut rng, im, s, any, &mut tries)?;
                push(
                    PlannedPair::new(PairKind::Intra, endpoint(im, p), endpoint(im, q)),
                    &mut out,
                );
            }
        }
    }
    if s.cross_per_image_pair > 0 && chosen.len() > 1 {
        let n = chosen.len();
        let mut rng = stream(seed, &["round", &round, "cross"]);
        let wanted = n * CROSS_CANDIDATES_PER_IMAGE;
        let couples = n * (n - 1) / 2;
        let draw = |a: &PlanImage, b: &PlanImage, rng: &mut rand_chacha::ChaCha8Rng| {
            // Which image is A is itself random.
            let (a, b) = if rng.random::<bool>() { (a, b) } else { (b, a) };
            let p = sample_allowed(rng, a, s.bottom_bias, any)?;
            let q = sample_allowed(rng, b, s.bottom_bias, any)?;
            Ok::<_, anyhow::Error>(PlannedPair::new(
                PairKind::Cross,
                endpoint(a, p),
                endpoint(b, q),
            ))
        };
        if couples <= wanted {
            // Few images: every couple, so a round can use all of them.
            let per = wanted.div_ceil(couples).min(CROSS_CANDIDATES_PER_IMAGE);
            for (i, a) in chosen.iter().enumerate() {
                for b in &chosen[i + 1..] {
                    for _ in 0..per {
                        let pair = draw(a, b, &mut rng)?;
                        push(pair, &mut out);
                    }
                }
            }
        } else {
            for _ in 0..wanted {
                let i = rng.random_range(0..n);
                let j = (i + rng.random_range(1..n)) % n;
                let pair = draw(chosen[i], chosen[j], &mut rng)?;
                push(pair, &mut out);
            }
        }
    }
    Ok(out)
}

/// Who picked a pair: the random share or the score.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum By {
    Random,
    Score,
}

/// Picks a round of `budget` pairs from `candidates` under the diversity rules: per kind, a
/// `random_mix` share at random, the rest by falling `scores` (all at random without scores).
/// Marks the picks `overlap` and `repeat` at the plan's rates. Errors if the candidates cannot
/// fill the round within the limits.
pub fn pick_round(
    plan: &Plan,
    candidates: &[PlannedPair],
    scores: Option<&[f64]>,
    budget: usize,
    random_mix: f64,
    seed: u64,
) -> Result<Vec<PlannedPair>> {
    if !(0.0..=1.0).contains(&random_mix) {
        bail!("--random-mix must be between 0 and 1, got {random_mix}");
    }
    if let Some(s) = scores {
        assert_eq!(s.len(), candidates.len(), "one score per candidate");
    }
    let mix = if scores.is_some() { random_mix } else { 1.0 };
    let (intra, cross) = round_quotas(plan, plan.images.len(), budget)?;
    let round = plan.pairs.len().to_string();
    let mut rng = stream(seed, &["round", &round, "pick"]);

    let mut limits = Limits::default();
    let mut groups: Vec<(By, Vec<usize>)> = Vec::new();
    for (kind, quota) in [(PairKind::Intra, intra), (PairKind::Cross, cross)] {
        let mut random: Vec<usize> = (0..candidates.len())
            .filter(|&i| candidates[i].kind == kind)
            .collect();
        let mut ranked = random.clone();
        random.shuffle(&mut rng);
        if let Some(s) = scores {
            // Highest first; ties keep candidate order, so the pick is deterministic.
            ranked.sort_by(|&a, &b| s[b].total_cmp(&s[a]).then(a.cmp(&b)));
        }
        let n_random = (quota as f64 * mix).round() as usize;
        let picked_random = limits.take(candidates, &random, n_random);
        let picked_scored = limits.take(candidates, &ranked, quota - picked_random.len());
        if picked_random.len() + picked_scored.len() < quota {
            bail!(
                "only {} of {quota} {kind} pairs fit the per-round limits among {} candidates; \
                 lower --budget",
                picked_random.len() + picked_scored.len(),
                random.len()
            );
        }
        groups.push((By::Random, picked_random));
        groups.push((By::Score, picked_scored));
    }
    let mut order: Vec<(f64, usize, usize)> = Vec::with_capacity(budget);
    for (g, (_, picked)) in groups.iter().enumerate() {
        for (rank, &i) in picked.iter().enumerate() {
            order.push(((rank as f64 + 0.5) / picked.len() as f64, g, i));
        }
    }
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out: Vec<PlannedPair> = order
        .into_iter()
        .map(|(_, _, i)| candidates[i].clone())
        .collect();
    let s = &plan.settings;
    for pair in &mut out {
        pair.overlap =
            s.overlap > 0.0 && stream(s.seed, &["overlap", &pair.id.0]).random::<f64>() < s.overlap;
        pair.repeat = false;
    }
    mark_repeats(&mut out, s);
    Ok(out)
}

/// What a round has used of the per-round limits so far.
#[derive(Default)]
struct Limits {
    intra: HashMap<String, usize>,
    cross: HashSet<(String, String)>,
    taken: HashSet<usize>,
}

impl Limits {
    /// Up to `n` of `order` (candidate indices) not taken yet that the limits allow.
    fn take(&mut self, candidates: &[PlannedPair], order: &[usize], n: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(n);
        for &i in order {
            if out.len() == n {
                break;
            }
            if self.taken.contains(&i) {
                continue;
            }
            let p = &candidates[i];
            let fits = match p.kind {
                PairKind::Intra => {
                    let used = self.intra.entry(p.a.image.clone()).or_default();
                    let fits = *used < MAX_INTRA_PER_IMAGE;
                    if fits {
                        *used += 1;
                    }
                    fits
                }
                PairKind::Cross => {
                    let (a, b) = (p.a.image.clone(), p.b.image.clone());
                    let couple = if a <= b { (a, b) } else { (b, a) };
                    // One cross pair per couple (MAX_CROSS_PER_IMAGE_PAIR).
                    self.cross.insert(couple)
                }
            };
            if fits {
                self.taken.insert(i);
                out.push(i);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{images, settings};
    use super::*;

    /// Checks the round's rules against `plan`; returns (intra, cross).
    pub(crate) fn check_round(plan: &Plan, round: &[PlannedPair]) -> (usize, usize) {
        let old: HashSet<PairKey> = plan.pairs.iter().map(|p| key(&p.a, &p.b)).collect();
        let mut per_image: HashMap<&str, usize> = HashMap::new();
        let mut couples = HashSet::new();
        let mut mine = HashSet::new();
        for p in round {
            p.validate().unwrap();
            assert!(
                !old.contains(&key(&p.a, &p.b)),
                "pair {} repeats the plan",
                p.id
            );
            assert!(mine.insert(key(&p.a, &p.b)), "pair {} twice", p.id);
            match p.kind {
                PairKind::Intra => {
                    let n = per_image.entry(p.a.image.as_str()).or_default();
                    *n += 1;
                    assert!(
                        *n <= MAX_INTRA_PER_IMAGE,
                        "image {} over the limit",
                        p.a.image
                    );
                    let min = plan.settings.min_separation * p.a.w.min(p.a.h) as f64;
                    let d = ((p.a.x as f64 - p.b.x as f64).powi(2)
                        + (p.a.y as f64 - p.b.y as f64).powi(2))
                    .sqrt();
                    assert!(d >= min, "pair {} only {d} apart", p.id);
                }
                PairKind::Cross => {
                    let mut c = [p.a.image.as_str(), p.b.image.as_str()];
                    c.sort();
                    assert!(couples.insert(c), "couple {c:?} twice");
                }
            }
        }
        let intra = round.iter().filter(|p| p.kind == PairKind::Intra).count();
        (intra, round.len() - intra)
    }

    fn plan(n: usize) -> Plan {
        Plan::new(images(n, 64, 48), settings()).unwrap()
    }

    #[test]
    fn random_round_keeps_the_rules_and_the_ratio() {
        let p = plan(30);
        let round = random_round(&p, 30, 1).unwrap();
        assert_eq!(round.len(), 30);
        assert_eq!(check_round(&p, &round), (20, 10));
        // The same plan and seed give the same round; another seed another.
        assert_eq!(round, random_round(&p, 30, 1).unwrap());
        assert_ne!(round, random_round(&p, 30, 2).unwrap());
        let mut extended = p.clone();
        extended.pairs.extend(round);
        extended.check().unwrap();
        // The next round on the extended plan repeats nothing of it.
        let next = random_round(&extended, 30, 1).unwrap();
        check_round(&extended, &next);
    }

    #[test]
    fn bottom_bias_and_separation_are_the_plans() {
        let mut s = settings();
        s.bottom_bias = 1.0;
        s.min_separation = 0.5;
        let p = Plan::new(images(40, 100, 80), s).unwrap();
        let round = random_round(&p, 60, 3).unwrap();
        check_round(&p, &round);
        assert!(round.iter().all(|q| q.a.y >= 40 && q.b.y >= 40));
    }

    #[test]
    fn small_plans_fill_every_limit_and_larger_budgets_are_refused() {
        // 4 images: 8 intra + 6 cross at most.
        let p = plan(4);
        let round = random_round(&p, 14, 5).unwrap();
        assert_eq!(check_round(&p, &round), (8, 6));
        let e = random_round(&p, 15, 5).unwrap_err().to_string();
        assert!(
            e.contains("15 pairs on 4 images") && e.contains("--budget"),
            "{e}"
        );
        let e = random_round(&p, 0, 5).unwrap_err().to_string();
        assert!(e.contains("--budget must be at least 1"), "{e}");
        // One image: intra only.
        let one = plan(1);
        assert_eq!(
            check_round(&one, &random_round(&one, 2, 5).unwrap()),
            (2, 0)
        );
        let e = random_round(&one, 3, 5).unwrap_err().to_string();
        assert!(e.contains("3 pairs on 1 image breaks"), "{e}");
    }

    #[test]
    fn scores_pick_the_best_and_the_random_share_is_kept() {
        let p = plan(40);
        let cands = round_candidates(&p, 30, 4).unwrap();
        // Score: the pair's A x coordinate, so the best candidates are known.
        let scores: Vec<f64> = cands.iter().map(|c| c.a.x as f64).collect();
        let all_scored = pick_round(&p, &cands, Some(&scores), 30, 0.0, 4).unwrap();
        check_round(&p, &all_scored);
        let best_intra = cands
            .iter()
            .zip(&scores)
            .filter(|(c, _)| c.kind == PairKind::Intra)
            .map(|(_, s)| *s)
            .fold(f64::MIN, f64::max);
        assert_eq!(all_scored[0].a.x as f64, best_intra, "best first");
        let mean_x = |r: &[PlannedPair]| r.iter().map(|q| q.a.x as f64).sum::<f64>() / 30.0;
        let random = pick_round(&p, &cands, None, 30, 0.0, 4).unwrap();
        assert!(mean_x(&all_scored) > mean_x(&random) + 10.0);
        // Half random: a different round, still within the rules.
        let half = pick_round(&p, &cands, Some(&scores), 30, 0.5, 4).unwrap();
        check_round(&p, &half);
        assert_ne!(half, all_scored);
        let e = pick_round(&p, &cands, Some(&scores), 30, 1.5, 4).unwrap_err();
        assert!(e.to_string().contains("--random-mix"), "{e}");
    }

    #[test]
    fn picks_get_the_plans_marks() {
        let mut s = settings();
        s.overlap = 0.5;
        s.repeat = 0.5;
        let p = Plan::new(images(30, 64, 48), s).unwrap();
        let round = random_round(&p, 40, 1).unwrap();
        let overlap = round.iter().filter(|q| q.overlap).count();
        let repeat = round.iter().filter(|q| q.repeat).count();
        assert!((8..=32).contains(&overlap), "{overlap}");
        assert!((8..=32).contains(&repeat), "{repeat}");
        assert_eq!(
            random_round(&plan(30), 40, 1)
                .unwrap()
                .iter()
                .filter(|q| q.overlap || q.repeat)
                .count(),
            0
        );
    }
}
