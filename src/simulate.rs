//! The simulated annotator: answers a plan's pairs from ground truth, as a careful but imperfect
//! person would, so studies (and the demo) need no one at a keyboard. Plain Rust, no torch.
//!
//! Ground truth is either a synth scene set's traversability maps (`DIR/traversability/`) or
//! class masks read through a tier map (a point's value is its tier / (tiers - 1); points on
//! ignored classes get "skip").
//!
//! For values `a` and `b` the true answer is "equal" when |b - a| <= the equal band, else the
//! side of the larger value. The annotator errs with a psychometric probability that is
//! `noise` at the band's edge and falls off with the distance m = ||b - a| - band| as
//! 2 / (1 + exp(m / EDGE_WIDTH)); a mistake gives the neighbouring answer across that edge.
//! Response times (`shown_ms`) grow on pairs near the edge, with log-normal jitter. Every draw
//! comes from a ChaCha8 stream of (seed, pair id), so the same seed gives the same file and a
//! pair gets the same answer whichever plan or order it comes in.

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::labels::format::{Answer, Endpoint, Ordinal, PairId, PairLabel, PlannedPair};
use crate::labels::plan::Plan;
use crate::tiers::TierMap;

/// Scale of the psychometric curve: a difference this far from the band's edge has its mistake
/// probability down to 2 / (1 + e), about 54% of the edge's.
pub const EDGE_WIDTH: f64 = 0.05;
/// Response time of an easy pair, in milliseconds.
pub const EASY_MS: f64 = 1400.0;
/// Extra milliseconds on a pair right at the band's edge.
pub const HARD_EXTRA_MS: f64 = 2600.0;
/// Standard deviation of the log of the response-time jitter.
pub const JITTER_SIGMA: f64 = 0.25;
/// Milliseconds between one answer and the next pair appearing.
pub const GAP_MS: u64 = 250;

/// How the simulated annotator answers.
#[derive(Clone, Debug, PartialEq)]
pub struct Annotator {
    /// Probability of a mistake for a pair right at the equal band's edge.
    pub noise: f64,
    /// Ground-truth differences up to this are "equal".
    pub equal_band: f64,
    pub seed: u64,
}

impl Annotator {
    /// Rejects settings that are not probabilities or traversability differences; the message
    /// names the flag.
    pub fn check(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.noise) {
            crate::bail_usage!("--noise must be between 0 and 1, got {}", self.noise);
        }
        if !(0.0..1.0).contains(&self.equal_band) {
            crate::bail_usage!(
                "--equal-band must be at least 0 and below 1, got {}",
                self.equal_band
            );
        }
        Ok(())
    }

    /// The name its labels carry.
    pub fn name(&self) -> String {
        format!("sim:{}", self.seed)
    }

    /// The error-free answer for a ground-truth difference d = b - a.
    pub fn truth(&self, d: f64) -> Ordinal {
        if d.abs() <= self.equal_band {
            Ordinal::Equal
        } else if d > 0.0 {
            Ordinal::BMore
        } else {
            Ordinal::AMore
        }
    }

    /// How hard a pair is, in (0, 1]: 1 at the band's edge, falling off away from it.
    pub fn hardness(&self, d: f64) -> f64 {
        let m = (d.abs() - self.equal_band).abs();
        2.0 / (1.0 + (m / EDGE_WIDTH).exp())
    }

    /// Probability of a wrong answer for difference d (the psychometric curve).
    pub fn mistake_probability(&self, d: f64) -> f64 {
        self.noise * self.hardness(d)
    }

    /// Median response time for difference d, in milliseconds.
    pub fn typical_ms(&self, d: f64) -> f64 {
        EASY_MS + HARD_EXTRA_MS * self.hardness(d)
    }

    /// The answer and response time for ground-truth values `a` and `b` of pair `pair`.
    pub fn answer(&self, a: f64, b: f64, pair: &PairId) -> (Ordinal, u64) {
        let mut rng = pair_stream(self.seed, pair);
        let d = b - a;
        let truth = self.truth(d);
        let answer = if rng.random::<f64>() < self.mistake_probability(d) {
            match truth {
                Ordinal::Equal if d > 0.0 => Ordinal::BMore,
                Ordinal::Equal if d < 0.0 => Ordinal::AMore,
                Ordinal::Equal if rng.random::<bool>() => Ordinal::BMore,
                Ordinal::Equal => Ordinal::AMore,
                _ => Ordinal::Equal,
            }
        } else {
            truth
        };
        let ms = self.typical_ms(d) * (JITTER_SIGMA * standard_normal(&mut rng)).exp();
        (answer, ms.round() as u64)
    }
}

/// A ChaCha8 stream for one pair under one seed.
fn pair_stream(seed: u64, pair: &PairId) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(b"wrizz-simulate\n");
    h.update(seed.to_le_bytes());
    h.update(pair.0.as_bytes());
    ChaCha8Rng::from_seed(h.finalize().into())
}

/// A standard normal draw (Box-Muller).
fn standard_normal(rng: &mut impl Rng) -> f64 {
    let u1 = 1.0 - rng.random::<f64>(); // in (0, 1]: ln stays finite
    let u2 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Where ground truth comes from.
pub enum Source {
    /// A synth scene set: `DIR/traversability/<image>` (v / 255), images in `DIR/images/`;
    /// plan images may be named relative to either folder (`NAME` or `images/NAME`).
    Scenes(PathBuf),
    /// Class masks laid out as the images are, and their tier map.
    /// (The map is boxed: it is large beside a path.)
    Masks { dir: PathBuf, map: Box<TierMap> },
}

/// Per-pixel ground truth of one image; None where there is none (an ignored class).
struct Map {
    w: u32,
    values: Vec<Option<f32>>,
}

/// Ground truth with each image read once. Errors name the file.
pub struct GroundTruth {
    source: Source,
    maps: HashMap<String, Map>,
}

impl GroundTruth {
    pub fn new(source: Source) -> GroundTruth {
        GroundTruth {
            source,
            maps: HashMap::new(),
        }
    }

    /// The ground truth at an endpoint, after checking that its image is the one planned.
    pub fn value(&mut self, e: &Endpoint) -> Result<Option<f32>> {
        if !self.maps.contains_key(&e.image) {
            let map = self.read(e)?;
            self.maps.insert(e.image.clone(), map);
        }
        let m = &self.maps[&e.image];
        Ok(m.values[(e.y * m.w + e.x) as usize])
    }

    /// The ground truth at both ends of pair `id`; an error names the pair and the point.
    pub fn pair(
        &mut self,
        id: &PairId,
        a: &Endpoint,
        b: &Endpoint,
    ) -> Result<(Option<f32>, Option<f32>)> {
        let mut at = |e: &Endpoint| {
            self.value(e)
                .with_context(|| format!("pair {id} point at ({}, {}) of {}", e.x, e.y, e.image))
        };
        Ok((at(a)?, at(b)?))
    }

    fn read(&self, e: &Endpoint) -> Result<Map> {
        let (path, w, h, values) = match &self.source {
            Source::Scenes(dir) => {
                // A plan made on the scene folder itself (its WayFAST layout, `wrizz plan DIR
                // --image-list DIR/index.csv`) names images/NAME; one made on DIR/images, NAME.
                let name = e.image.strip_prefix("images/").unwrap_or(&e.image);
                let image = crate::images::resolve(&dir.join("images"), name);
                if image.is_file() {
                    let fp = crate::images::fingerprint_file(&image)?;
                    if fp != e.fp {
                        bail!(
                            "{} is not the image the plan was made on (fingerprint {fp}, the plan has {}): was the plan made for other scenes?",
                            image.display(),
                            e.fp
                        );
                    }
                }
                let path = crate::images::resolve(&dir.join("traversability"), name);
                if !path.is_file() {
                    bail!(
                        "{}: no ground-truth map for plan image {} (is --scenes the folder `wrizz synth` wrote?)",
                        path.display(),
                        e.image
                    );
                }
                let (w, h, v) = crate::synth::load_traversability(&path)?;
                (path, w, h, v.into_iter().map(Some).collect())
            }
            Source::Masks { dir, map } => {
                let path = crate::tiers::mask::mask_path(dir, &e.image)?;
                let mask = crate::tiers::mask::read_mask(map, &path)?;
                let top = f32::from(map.tiers.max(2) - 1);
                let values = mask
                    .classes
                    .iter()
                    .map(|&c| map.tier(c).map(|t| f32::from(t) / top))
                    .collect();
                (path, mask.w, mask.h, values)
            }
        };
        if (w, h) != (e.w, e.h) {
            bail!(
                "{} is {w}x{h} but the plan's image {} is {}x{}: was the plan made for other scenes?",
                path.display(),
                e.image,
                e.w,
                e.h
            );
        }
        Ok(Map { w, values })
    }
}

/// Fixed start of the simulated session, so that the same seed gives the same bytes.
const SESSION_START: time::OffsetDateTime = time::macros::datetime!(2026-01-01 09:00 UTC);

fn rfc3339_ms(t: time::OffsetDateTime) -> String {
    let fmt = time::macros::format_description!(
        "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
    );
    t.format(&fmt).expect("formatting a UTC time cannot fail")
}

/// Answers `pairs` in order, as one session starting at a fixed time (each label's `time` is
/// when its key was pressed). Labels come back sorted by pair id, as merged files are.
pub fn answer_pairs(
    pairs: &[PlannedPair],
    truth: &mut GroundTruth,
    who: &Annotator,
) -> Result<Vec<PairLabel>> {
    who.check()?;
    let name = who.name();
    let mut clock_ms: u64 = 0;
    let mut out = Vec::with_capacity(pairs.len());
    for p in pairs {
        let (answer, shown_ms) = match truth.pair(&p.id, &p.a, &p.b)? {
            (Some(a), Some(b)) => {
                let (o, ms) = who.answer(f64::from(a), f64::from(b), &p.id);
                (Answer::Ordinal(o), ms)
            }
            _ => (Answer::Skip, EASY_MS as u64),
        };
        clock_ms += shown_ms;
        out.push(PairLabel {
            pair: p.id.clone(),
            kind: p.kind,
            a: p.a.clone(),
            b: p.b.clone(),
            answer,
            annotator: name.clone(),
            time: rfc3339_ms(SESSION_START + time::Duration::milliseconds(clock_ms as i64)),
            shown_ms,
            repeat: false,
        });
        clock_ms += GAP_MS;
    }
    out.sort_by(|x, y| x.pair.cmp(&y.pair));
    Ok(out)
}

/// Answers every pair of `plan` (errors name `plan_path` too).
pub fn answer_plan(
    plan: &Plan,
    plan_path: &Path,
    truth: &mut GroundTruth,
    who: &Annotator,
) -> Result<Vec<PairLabel>> {
    answer_pairs(&plan.pairs, truth, who).with_context(|| format!("plan {}", plan_path.display()))
}

/// Total simulated answering time of `labels`, in seconds.
pub fn seconds(labels: &[PairLabel]) -> f64 {
    labels.iter().map(|l| l.shown_ms as f64).sum::<f64>() / 1000.0
}

/// The ground truth itself scored against `labels` (skips left out): the HDR a perfect map would
/// get from this annotator, whose band and mistakes put a floor under every model's.
pub fn score_truth(
    labels: &[PairLabel],
    truth: &mut GroundTruth,
) -> Result<Vec<crate::metrics::ScoredPair>> {
    let mut out = Vec::with_capacity(labels.len());
    for l in labels {
        let Answer::Ordinal(o) = l.answer else {
            continue;
        };
        if let (Some(a), Some(b)) = truth.pair(&l.pair, &l.a, &l.b)? {
            out.push(crate::metrics::ScoredPair {
                p_a: f64::from(a),
                p_b: f64::from(b),
                t: o.t(),
            });
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn who(noise: f64) -> Annotator {
        Annotator {
            noise,
            equal_band: 0.1,
            seed: 3,
        }
    }

    fn id(i: u32) -> PairId {
        PairId::of(
            "s.png",
            crate::labels::format::Point::new(i, 0),
            "s.png",
            crate::labels::format::Point::new(0, i),
        )
    }

    #[test]
    fn mistakes_peak_at_the_band_edge_and_fall_off() {
        let w = who(0.3);
        assert!((w.mistake_probability(0.1) - 0.3).abs() < 1e-12);
        assert!((w.mistake_probability(-0.1) - 0.3).abs() < 1e-12);
        let near = w.mistake_probability(0.15);
        let far = w.mistake_probability(0.6);
        let inside = w.mistake_probability(0.0);
        assert!(near < 0.3 && far < near && far < 0.001, "{near} {far}");
        assert!(
            inside < near,
            "the band's middle is easier than near its edge"
        );
        assert_eq!(who(0.0).mistake_probability(0.1), 0.0);
    }

    #[test]
    fn noise_zero_answers_the_truth_with_the_band() {
        let w = who(0.0);
        for i in 0..200 {
            let d = i as f64 / 100.0 - 1.0;
            let (o, _) = w.answer(0.5, 0.5 + d, &id(i));
            assert_eq!(o, w.truth(d), "d = {d}");
        }
        assert_eq!(w.truth(0.1), Ordinal::Equal);
        assert_eq!(w.truth(0.1001), Ordinal::BMore);
        assert_eq!(w.truth(-0.2), Ordinal::AMore);
    }

    #[test]
    fn observed_mistake_rate_follows_the_curve() {
        let w = who(0.4);
        let rate = |d: f64| {
            let wrong = (0..4000)
                .filter(|&i| w.answer(0.0, d, &id(i)).0 != w.truth(d))
                .count();
            wrong as f64 / 4000.0
        };
        assert!((rate(0.1) - 0.4).abs() < 0.03, "{}", rate(0.1));
        assert!(rate(0.5) < 0.01);
    }

    #[test]
    fn hard_pairs_take_longer() {
        let w = who(0.1);
        assert!(w.typical_ms(0.1) > w.typical_ms(0.3) + 2000.0);
        let mean = |d: f64| {
            (0..500)
                .map(|i| w.answer(0.0, d, &id(i)).1 as f64)
                .sum::<f64>()
                / 500.0
        };
        let (hard, easy) = (mean(0.1), mean(0.6));
        assert!(hard > easy * 2.0, "hard {hard} ms, easy {easy} ms");
        assert!(easy > 1000.0 && easy < 2000.0, "{easy}");
    }

    #[test]
    fn same_seed_same_answers_other_seed_others() {
        let a: Vec<_> = (0..100)
            .map(|i| who(0.5).answer(0.3, 0.4, &id(i)))
            .collect();
        let b: Vec<_> = (0..100)
            .map(|i| who(0.5).answer(0.3, 0.4, &id(i)))
            .collect();
        assert_eq!(a, b);
        let other = Annotator {
            seed: 4,
            ..who(0.5)
        };
        let c: Vec<_> = (0..100).map(|i| other.answer(0.3, 0.4, &id(i))).collect();
        assert_ne!(a, c);
    }

    #[test]
    fn check_names_the_flag() {
        let e = Annotator {
            noise: 1.5,
            ..who(0.0)
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("--noise"));
        let e = Annotator {
            equal_band: -0.1,
            ..who(0.0)
        }
        .check()
        .unwrap_err();
        assert!(e.to_string().contains("--equal-band"));
    }

    #[test]
    fn a_plan_made_on_the_scene_folder_itself_reads_the_same_truth() {
        use crate::labels::plan::{scan_listed_with, PlanSettings};
        let dir = tempfile::tempdir().unwrap();
        crate::synth::write_dataset(dir.path(), 2, 48, 32, 5).unwrap();
        let index = crate::synth::write_wayfast(dir.path(), 2).unwrap();
        let listed = crate::images::list::read_image_list(&index).unwrap();
        let rooted = scan_listed_with(dir.path(), listed, &|_| {}, &|| {}).unwrap();
        let settings = PlanSettings {
            intra_per_image: 30,
            ..Default::default()
        };
        let plan = Plan::new(rooted.images, settings).unwrap();
        let mut truth = GroundTruth::new(Source::Scenes(dir.path().to_path_buf()));
        let labels = answer_pairs(&plan.pairs, &mut truth, &who(0.0)).unwrap();
        // By hand from the maps: noiseless answers are the sign of the difference past the band.
        let at = |image: &str, x: u32, y: u32| {
            let name = image
                .strip_prefix("images/")
                .expect("named from the scene folder");
            let (w, _, v) =
                crate::synth::load_traversability(&dir.path().join("traversability").join(name))
                    .unwrap();
            v[(y * w + x) as usize] as f64
        };
        for l in &labels {
            let d = at(&l.b.image, l.b.x, l.b.y) - at(&l.a.image, l.a.x, l.a.y);
            let t = if d.abs() <= 0.1 { 0 } else { d.signum() as i8 };
            assert_eq!(
                l.answer,
                Answer::Ordinal(Ordinal::from_t(t).unwrap()),
                "{l:?}"
            );
        }
    }

    #[test]
    fn a_noiseless_annotator_agrees_with_the_truth_at_its_band_and_not_wider() {
        use crate::labels::plan::PlanSettings;
        use crate::metrics::hdr;
        let dir = tempfile::tempdir().unwrap();
        let images = crate::synth::write_dataset(dir.path(), 3, 96, 64, 5).unwrap();
        let settings = PlanSettings {
            seed: 5,
            intra_per_image: 40,
            ..Default::default()
        };
        let plan = Plan::for_directory(&images, settings).unwrap();
        let mut truth = GroundTruth::new(Source::Scenes(dir.path().to_path_buf()));
        let labels = answer_pairs(&plan.pairs, &mut truth, &who(0.0)).unwrap();
        let scored = score_truth(&labels, &mut truth).unwrap();
        let answered = labels
            .iter()
            .filter(|l| matches!(l.answer, Answer::Ordinal(_)))
            .count();
        assert_eq!(scored.len(), answered);
        assert_eq!(hdr(&scored, 0.1).all, Some(0.0));
        // At a wider threshold, unequal pairs inside it count as disagreements, and only they.
        let inside = scored
            .iter()
            .filter(|p| (0.1..=0.25).contains(&(p.p_b - p.p_a).abs()) && p.t != 0)
            .count();
        assert!(inside > 0, "the scenes should have such pairs");
        let wider = hdr(&scored, 0.25);
        assert_eq!(wider.equal, Some(0.0));
        assert_eq!(
            wider.unequal,
            Some(inside as f64 / wider.unequal_pairs as f64)
        );
    }
}
