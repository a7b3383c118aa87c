//! The paper's pair sampling: intra pairs per image, a random pairing of images for cross
//! pairs, points uniform or biased to the bottom half; every draw from a named ChaCha8 stream
//! (see the `plan` module docs).

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet};

use super::{PlanImage, PlanSettings};
use crate::labels::format::{Endpoint, PairKind, PlannedPair};

/// A ChaCha8 stream for one purpose: seeded by SHA-256 over the plan seed and the names involved,
/// so streams are independent of each other and of the order images are visited.
pub(super) fn stream(seed: u64, parts: &[&str]) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"wrizz-plan\n");
    h.update(seed.to_le_bytes());
    for p in parts {
        h.update(b"\n");
        h.update(p.as_bytes());
    }
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// A point uniform over the image, or over its bottom half with probability `bottom_bias`.
/// Which pixels may hold a point: (image path, x, y) -> allowed.
pub type PointFilter<'a> = &'a (dyn Fn(&str, u32, u32) -> bool + Sync);

/// `sample_point` drawn again until `allowed` accepts it (the first draw when all are allowed,
/// so unfiltered plans are unchanged).
pub(super) fn sample_allowed(
    rng: &mut ChaCha8Rng,
    im: &PlanImage,
    bottom_bias: f64,
    allowed: PointFilter,
) -> Result<(u32, u32)> {
    for _ in 0..100_000 {
        let (x, y) = sample_point(rng, im.w, im.h, bottom_bias);
        if allowed(&im.path, x, y) {
            return Ok((x, y));
        }
    }
    bail!(
        "image {}: no allowed pixel found in 100000 draws (is nearly all of it ignored?)",
        im.path
    )
}

pub(super) fn sample_point(rng: &mut ChaCha8Rng, w: u32, h: u32, bottom_bias: f64) -> (u32, u32) {
    let forced = rng.random::<f64>() < bottom_bias;
    let x = rng.random_range(0..w);
    let y = if forced {
        rng.random_range(h / 2..h)
    } else {
        rng.random_range(0..h)
    };
    (x, y)
}

pub(super) fn endpoint(im: &PlanImage, (x, y): (u32, u32)) -> Endpoint {
    Endpoint {
        image: im.path.clone(),
        x,
        y,
        w: im.w,
        h: im.h,
        fp: im.fp.clone(),
    }
}

/// Two points of `im` at least the plan's separation apart (and at least one pixel). `tries`
/// counts draws across calls, so one image's pairs give up together after 10000.
pub(super) fn separated_points(
    rng: &mut ChaCha8Rng,
    im: &PlanImage,
    s: &PlanSettings,
    allowed: PointFilter,
    tries: &mut u32,
) -> Result<((u32, u32), (u32, u32))> {
    // At least one pixel apart: a pair of identical points asks nothing.
    let min_sep = (s.min_separation * im.w.min(im.h) as f64).max(1.0);
    loop {
        let p = sample_allowed(rng, im, s.bottom_bias, allowed)?;
        let q = sample_allowed(rng, im, s.bottom_bias, allowed)?;
        let (dx, dy) = (p.0 as f64 - q.0 as f64, p.1 as f64 - q.1 as f64);
        *tries += 1;
        if (dx * dx + dy * dy).sqrt() >= min_sep {
            return Ok((p, q));
        }
        if *tries > 10_000 {
            bail!(
                "image {} ({}x{}): cannot place two points {:.1} px apart; lower --min-separation",
                im.path,
                im.w,
                im.h,
                min_sep
            );
        }
    }
}

/// The intra pairs of one image, from that image's own stream.
fn intra_pairs(im: &PlanImage, s: &PlanSettings, allowed: PointFilter) -> Result<Vec<PlannedPair>> {
    let mut rng = stream(s.seed, &["intra", &im.path]);
    let mut out = Vec::with_capacity(s.intra_per_image as usize);
    let mut tries = 0u32;
    while out.len() < s.intra_per_image as usize {
        let (p, q) = separated_points(&mut rng, im, s, allowed, &mut tries)?;
        let mut pair = PlannedPair::new(PairKind::Intra, endpoint(im, p), endpoint(im, q));
        pair.overlap = rng.random::<f64>() < s.overlap;
        if out.iter().all(|o: &PlannedPair| o.id != pair.id) {
            out.push(pair);
        }
    }
    Ok(out)
}

fn cross_pairs(
    a: &PlanImage,
    b: &PlanImage,
    s: &PlanSettings,
    allowed: PointFilter,
) -> Result<Vec<PlannedPair>> {
    let mut rng = stream(s.seed, &["cross", &a.path, &b.path]);
    (0..s.cross_per_image_pair)
        .map(|_| {
            let p = sample_allowed(&mut rng, a, s.bottom_bias, allowed)?;
            let q = sample_allowed(&mut rng, b, s.bottom_bias, allowed)?;
            let mut pair = PlannedPair::new(PairKind::Cross, endpoint(a, p), endpoint(b, q));
            pair.overlap = rng.random::<f64>() < s.overlap;
            Ok(pair)
        })
        .collect()
}

/// Intra pairs for every image of `intra_for`, cross pairs for a random pairing of `pool`
/// (both sorted by path). Order: per couple (A, B) of the pairing, A's intra pairs, B's, their
/// cross pairs; then the intra pairs of images left out of the pairing, by path.
pub(super) fn sample_pairs(
    intra_for: &[PlanImage],
    pool: &[&PlanImage],
    s: &PlanSettings,
    allowed: PointFilter,
) -> Result<Vec<PlannedPair>> {
    let intra: BTreeMap<&str, Vec<PlannedPair>> = intra_for
        .par_iter()
        .map(|im| Ok((im.path.as_str(), intra_pairs(im, s, allowed)?)))
        .collect::<Result<_>>()?;

    let mut order: Vec<&PlanImage> = pool.to_vec();
    if s.cross_per_image_pair == 0 {
        order.clear();
    }
    let names: Vec<&str> = order.iter().map(|i| i.path.as_str()).collect();
    let mut pool_rng = stream(s.seed, &["pairing", &names.join("\n")]);
    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut pool_rng);

    let mut pairs = Vec::new();
    let mut placed: BTreeSet<&str> = BTreeSet::new();
    for couple in order.chunks_exact(2) {
        let (a, b) = (couple[0], couple[1]);
        for im in [a, b] {
            if let Some(ps) = intra.get(im.path.as_str()) {
                pairs.extend(ps.iter().cloned());
                placed.insert(im.path.as_str());
            }
        }
        pairs.extend(cross_pairs(a, b, s, allowed)?);
    }
    for (path, ps) in &intra {
        if !placed.contains(path) {
            pairs.extend(ps.iter().cloned());
        }
    }
    mark_repeats(&mut pairs, s);
    Ok(pairs)
}

/// Marks each pair `repeat` with probability `s.repeat`, from a stream of its own (seed and
/// pair id): no other draw moves, so plans made before the setting existed keep their bytes,
/// and an extension marks its new pairs as a fresh plan would.
pub(super) fn mark_repeats(pairs: &mut [PlannedPair], s: &PlanSettings) {
    if s.repeat <= 0.0 {
        return;
    }
    for pair in pairs {
        pair.repeat = stream(s.seed, &["repeat", &pair.id.0]).random::<f64>() < s.repeat;
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{images, settings};
    use super::super::{Plan, PlanSettings};
    use crate::labels::format::PairKind;

    #[test]
    fn default_is_three_pairs_per_two_images() {
        let plan = Plan::new(images(26, 688, 550), settings()).unwrap();
        assert_eq!(plan.counts(), (26, 13));
        plan.check().unwrap();
        // Every image is in exactly one cross pair.
        let mut crossed: Vec<&str> = plan
            .pairs
            .iter()
            .filter(|p| p.kind == PairKind::Cross)
            .flat_map(|p| [p.a.image.as_str(), p.b.image.as_str()])
            .collect();
        crossed.sort();
        crossed.dedup();
        assert_eq!(crossed.len(), 26);
        let odd = Plan::new(images(5, 50, 40), settings()).unwrap();
        assert_eq!(odd.counts(), (5, 2));
    }

    #[test]
    fn intra_points_respect_min_separation() {
        let s = PlanSettings {
            min_separation: 0.4,
            intra_per_image: 20,
            ..settings()
        };
        let plan = Plan::new(images(10, 100, 60), s).unwrap();
        for p in plan.pairs.iter().filter(|p| p.kind == PairKind::Intra) {
            let d = ((p.a.x as f64 - p.b.x as f64).powi(2) + (p.a.y as f64 - p.b.y as f64).powi(2))
                .sqrt();
            assert!(d >= 24.0, "pair {} points only {d} apart", p.id);
        }
        assert_eq!(plan.counts().0, 200);
    }

    #[test]
    fn bottom_bias_moves_points_down() {
        let frac_bottom = |bias: f64| {
            let s = PlanSettings {
                bottom_bias: bias,
                intra_per_image: 50,
                ..settings()
            };
            let plan = Plan::new(images(40, 200, 100), s).unwrap();
            let ys: Vec<u32> = plan.pairs.iter().flat_map(|p| [p.a.y, p.b.y]).collect();
            ys.iter().filter(|&&y| y >= 50).count() as f64 / ys.len() as f64
        };
        let uniform = frac_bottom(0.0);
        let biased = frac_bottom(0.9);
        // Forced 90% plus half of the free 10%: 95% expected.
        assert!((uniform - 0.5).abs() < 0.03, "uniform: {uniform}");
        assert!((biased - 0.95).abs() < 0.02, "biased: {biased}");
        assert!((frac_bottom(1.0) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn same_seed_same_bytes_other_seed_other_points() {
        let a = serde_json::to_vec(&Plan::new(images(9, 64, 48), settings()).unwrap()).unwrap();
        let b = serde_json::to_vec(&Plan::new(images(9, 64, 48), settings()).unwrap()).unwrap();
        assert_eq!(a, b);
        let other = PlanSettings {
            seed: 8,
            ..settings()
        };
        let c = serde_json::to_vec(&Plan::new(images(9, 64, 48), other).unwrap()).unwrap();
        assert_ne!(a, c);
    }

    #[test]
    fn adding_images_keeps_intra_pairs_of_existing_ones() {
        let small = Plan::new(images(6, 64, 48), settings()).unwrap();
        let big = Plan::new(images(9, 64, 48), settings()).unwrap();
        for p in small.pairs.iter().filter(|p| p.kind == PairKind::Intra) {
            assert!(big.pairs.contains(p), "intra pair {} moved", p.id);
        }
    }

    #[test]
    fn repeat_marks_about_that_fraction_deterministically_and_moves_no_point() {
        let with = |repeat: f64| {
            let s = PlanSettings {
                repeat,
                intra_per_image: 10,
                ..settings()
            };
            Plan::new(images(40, 64, 48), s).unwrap()
        };
        let plan = with(0.2);
        let frac = plan.repeat_count() as f64 / plan.pairs.len() as f64;
        assert!((frac - 0.2).abs() < 0.06, "{frac}");
        assert_eq!(plan, with(0.2));
        // The same pairs in the same order as without repeats: only the marks differ.
        let plain = with(0.0);
        assert_eq!(plain.repeat_count(), 0);
        let ids = |p: &Plan| p.pairs.iter().map(|p| p.id.clone()).collect::<Vec<_>>();
        assert_eq!(ids(&plan), ids(&plain));
        assert_eq!(with(1.0).repeat_count(), plan.pairs.len());
        // An extension marks its new pairs as a plan of all the images would.
        let s = PlanSettings {
            repeat: 0.5,
            ..settings()
        };
        let all = images(12, 64, 48);
        let old = Plan::new(all[..6].to_vec(), s.clone()).unwrap();
        let (extended, _) = old.extend(all.clone()).unwrap();
        let marks = |p: &Plan| {
            p.pairs
                .iter()
                .map(|p| (p.id.clone(), p.repeat))
                .collect::<std::collections::BTreeMap<_, _>>()
        };
        let fresh = marks(&Plan::new(all, s).unwrap());
        for (id, r) in marks(&extended) {
            if let Some(f) = fresh.get(&id) {
                assert_eq!(*f, r, "pair {id}");
            }
        }
        assert!(extended.repeat_count() > 0);
    }

    #[test]
    fn overlap_marks_about_that_fraction() {
        let s = PlanSettings {
            overlap: 0.25,
            intra_per_image: 10,
            ..settings()
        };
        let plan = Plan::new(images(40, 64, 48), s).unwrap();
        let frac = plan.overlap_count() as f64 / plan.pairs.len() as f64;
        assert!((frac - 0.25).abs() < 0.06, "{frac}");
        assert_eq!(
            Plan::new(images(4, 64, 48), settings())
                .unwrap()
                .overlap_count(),
            0
        );
    }
}
