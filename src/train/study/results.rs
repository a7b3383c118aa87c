//! The study's numbers: `scaling.json`'s shape, the terminal table, and the label ratio with its
//! paired bootstrap interval. Plain arithmetic on the recorded points.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// The thresholds recorded for each point (the paper's Table II).
pub const TAUS: [&str; 3] = ["0.1", "0.25", "0.5"];
/// The threshold the ratio and the plot use (the paper's headline figure).
pub const HEADLINE_TAU: &str = "0.25";
/// Bootstrap resamples of the seeds.
pub const RESAMPLES: usize = 2000;

/// One trained model: its arm's labels so far, the seed, HDR on the test pairs and the simulated
/// seconds the labels took.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Point {
    pub labels: usize,
    pub seed: u64,
    pub hdr: BTreeMap<String, f64>,
    pub seconds: f64,
}

/// `scaling.json`: `{"arms": {"random": [Point, ..], "active": [..]}}`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct Scaling {
    pub arms: BTreeMap<String, Vec<Point>>,
}

impl Scaling {
    /// The budgets any arm has points at, ascending.
    pub fn budgets(&self) -> Vec<usize> {
        let set: BTreeSet<usize> = self.arms.values().flatten().map(|p| p.labels).collect();
        set.into_iter().collect()
    }

    fn seeds(&self) -> Vec<u64> {
        let set: BTreeSet<u64> = self.arms.values().flatten().map(|p| p.seed).collect();
        set.into_iter().collect()
    }

    pub(super) fn point(&self, arm: &str, seed: u64, labels: usize) -> Option<&Point> {
        self.arms
            .get(arm)?
            .iter()
            .find(|p| p.seed == seed && p.labels == labels)
    }

    /// The terminal table: per arm and budget, mean HDR (± the seeds' standard deviation) and
    /// mean simulated minutes.
    pub fn table(&self) -> String {
        let mut out = format!("{:<8} {:>7}", "arm", "labels");
        for tau in TAUS {
            out += &format!(" {:>15}", format!("HDR@{tau}"));
        }
        out += &format!(" {:>9}\n", "sim. min");
        for (arm, points) in &self.arms {
            for b in self.budgets() {
                let at: Vec<&Point> = points.iter().filter(|p| p.labels == b).collect();
                if at.is_empty() {
                    continue;
                }
                out += &format!("{arm:<8} {b:>7}");
                for tau in TAUS {
                    let v: Vec<f64> = at.iter().map(|p| 100.0 * p.hdr[tau]).collect();
                    let (m, sd) = mean_sd(&v);
                    let cell = match sd {
                        Some(sd) => format!("{m:.1} ± {sd:.1}%"),
                        None => format!("{m:.1}%"),
                    };
                    out += &format!(" {cell:>15}");
                }
                let secs: Vec<f64> = at.iter().map(|p| p.seconds).collect();
                out += &format!(" {:>9.1}\n", mean_sd(&secs).0 / 60.0);
            }
        }
        out
    }
}

fn mean_sd(v: &[f64]) -> (f64, Option<f64>) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (m, None);
    }
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, Some(var.sqrt()))
}

/// An estimate and its bootstrap 95% interval; infinite where the active arm did not reach the
/// target within its budgets.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Interval {
    #[serde(with = "finite_or_null")]
    pub estimate: f64,
    #[serde(with = "finite_or_null")]
    pub low: f64,
    #[serde(with = "finite_or_null")]
    pub high: f64,
}

/// The label ratio (`ratio.json`): what share of the random arm's labels (and simulated
/// seconds) the active arm needs for the random arm's HDR at its two largest budgets (both
/// read off the mean curves by `reach`); the estimate is the geometric mean of the two.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LabelRatio {
    pub tau: String,
    pub target_budgets: Vec<usize>,
    pub seeds: usize,
    pub labels: Interval,
    pub seconds: Interval,
    /// True only when the labels interval's upper bound is at most 0.5.
    pub half_the_labels: bool,
}

/// Mean over the seeds (with repeats, for a resample) of one arm: per budget, (HDR, seconds).
fn mean_curve(s: &Scaling, arm: &str, seeds: &[u64], budgets: &[usize]) -> Option<Vec<(f64, f64)>> {
    budgets
        .iter()
        .map(|&b| {
            let mut h = 0.0;
            let mut t = 0.0;
            for &seed in seeds {
                let p = s.point(arm, seed, b)?;
                h += p.hdr[HEADLINE_TAU];
                t += p.seconds;
            }
            let n = seeds.len() as f64;
            Some((h / n, t / n))
        })
        .collect()
}

/// Where a curve of (HDR, seconds) at `budgets` first gets down to `target`: (labels, seconds),
/// interpolated linearly in log labels and log seconds; the first budget if it starts there,
/// None if it never does.
pub fn reach(curve: &[(f64, f64)], budgets: &[usize], target: f64) -> Option<(f64, f64)> {
    let i = curve.iter().position(|&(h, _)| h <= target)?;
    if i == 0 {
        return Some((budgets[0] as f64, curve[0].1));
    }
    let ((h0, t0), (h1, t1)) = (curve[i - 1], curve[i]);
    let f = (h0 - target) / (h0 - h1);
    let lerp_log = |a: f64, b: f64| (a.ln() + f * (b.ln() - a.ln())).exp();
    Some((
        lerp_log(budgets[i - 1] as f64, budgets[i] as f64),
        lerp_log(t0.max(1e-9), t1.max(1e-9)),
    ))
}

/// (labels ratio, seconds ratio) for one set of seeds; infinite where not reached.
fn ratio_for(s: &Scaling, seeds: &[u64], budgets: &[usize]) -> Option<(f64, f64)> {
    let random = mean_curve(s, "random", seeds, budgets)?;
    let active = mean_curve(s, "active", seeds, budgets)?;
    let (mut log_l, mut log_t) = (0.0, 0.0);
    let top = &budgets[budgets.len() - 2..];
    for k in 0..top.len() {
        let (target, _) = random[budgets.len() - 2 + k];
        // Both arms are read the same way, so two equal curves give exactly 1 even where they
        // are flat (the random arm may reach its own value before that budget).
        let own = reach(&random, budgets, target).expect("a curve reaches its own value");
        match reach(&active, budgets, target) {
            Some((l, t)) => {
                log_l += (l / own.0).ln();
                log_t += (t / own.1).ln();
            }
            None => return Some((f64::INFINITY, f64::INFINITY)),
        }
    }
    Some(((log_l / 2.0).exp(), (log_t / 2.0).exp()))
}

/// The label ratio with a bootstrap over seeds (paired: a resampled seed brings both arms'
/// points). None without both arms at two or more shared budgets.
pub fn label_ratio(s: &Scaling, bootstrap_seed: u64) -> Option<LabelRatio> {
    let budgets = s.budgets();
    let seeds = s.seeds();
    if budgets.len() < 2 || seeds.is_empty() {
        return None;
    }
    let (l, t) = ratio_for(s, &seeds, &budgets)?;
    let mut rng = ChaCha8Rng::seed_from_u64(bootstrap_seed);
    let mut ls = Vec::with_capacity(RESAMPLES);
    let mut ts = Vec::with_capacity(RESAMPLES);
    for _ in 0..RESAMPLES {
        let pick: Vec<u64> = (0..seeds.len())
            .map(|_| seeds[rng.random_range(0..seeds.len())])
            .collect();
        let (rl, rt) = ratio_for(s, &pick, &budgets)?;
        ls.push(rl);
        ts.push(rt);
    }
    let interval = |estimate: f64, v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((q * (v.len() - 1) as f64).round()) as usize];
        Interval {
            estimate,
            low: at(0.025),
            high: at(0.975),
        }
    };
    let labels = interval(l, &mut ls);
    Some(LabelRatio {
        tau: HEADLINE_TAU.into(),
        target_budgets: budgets[budgets.len() - 2..].to_vec(),
        seeds: seeds.len(),
        half_the_labels: labels.high <= 0.5,
        labels,
        seconds: interval(t, &mut ts),
    })
}

impl LabelRatio {
    /// What the terminal says about it.
    pub fn summary(&self) -> String {
        let f = |v: f64| {
            if v.is_finite() {
                format!("{v:.2}")
            } else {
                "not reached".into()
            }
        };
        let line = |what: &str, i: &Interval| {
            format!(
                "{what}: {} (95% bootstrap interval {} to {})",
                f(i.estimate),
                f(i.low),
                f(i.high)
            )
        };
        format!(
            "label ratio, active / random, for the random arm's HDR@{} at {:?} labels ({})\n  {}\n  {}\n  {}",
            self.tau,
            self.target_budgets,
            crate::count(self.seeds, "seed", "seeds"),
            line("labels", &self.labels),
            line("simulated seconds", &self.seconds),
            if self.half_the_labels {
                "half the labels: yes (the interval's upper bound is at most 0.5)"
            } else {
                "half the labels: not shown (the interval's upper bound is above 0.5)"
            }
        )
    }
}

/// JSON has no infinity: "not reached" is written as null.
mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::INFINITY))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(labels: usize, seed: u64, hdr: f64) -> Point {
        Point {
            labels,
            seed,
            hdr: TAUS.iter().map(|t| (t.to_string(), hdr)).collect(),
            seconds: labels as f64 * 2.0,
        }
    }

    /// HDR falling by 0.1 per doubling from 0.5 at 16 labels; `shift` doublings ahead.
    fn arm(shift: f64, seeds: u64) -> Vec<Point> {
        let mut v = vec![];
        for seed in 0..seeds {
            for k in 0..5 {
                let jitter = 0.002 * seed as f64;
                v.push(point(
                    16 << k,
                    seed,
                    0.5 - 0.1 * (k as f64 + shift) + jitter,
                ));
            }
        }
        v
    }

    #[test]
    fn ratio_of_an_arm_one_doubling_ahead_is_one_half() {
        let s = Scaling {
            arms: [
                ("random".into(), arm(0.0, 5)),
                ("active".into(), arm(1.0, 5)),
            ]
            .into(),
        };
        let r = label_ratio(&s, 1).unwrap();
        assert_eq!(r.target_budgets, vec![128, 256]);
        assert!((r.labels.estimate - 0.5).abs() < 1e-9, "{r:?}");
        assert!(r.labels.low <= 0.5 && r.labels.high >= 0.5 - 1e-9);
        // Seconds scale with labels here, so their ratio is the same.
        assert!((r.seconds.estimate - 0.5).abs() < 1e-9);
        assert!(r.half_the_labels);
    }

    #[test]
    fn equal_arms_give_one_and_a_worse_arm_is_not_reached() {
        let same = Scaling {
            arms: [
                ("random".into(), arm(0.0, 3)),
                ("active".into(), arm(0.0, 3)),
            ]
            .into(),
        };
        let r = label_ratio(&same, 1).unwrap();
        assert!((r.labels.estimate - 1.0).abs() < 1e-9);
        assert!(!r.half_the_labels);
        assert!(r.summary().contains(" labels (3 seeds)"), "{}", r.summary());
        let one = LabelRatio { seeds: 1, ..r };
        assert!(
            one.summary().contains(" labels (1 seed)"),
            "{}",
            one.summary()
        );
        let worse = Scaling {
            arms: [
                ("random".into(), arm(0.0, 3)),
                ("active".into(), arm(-0.5, 3)),
            ]
            .into(),
        };
        let r = label_ratio(&worse, 1).unwrap();
        assert!(r.labels.estimate.is_infinite());
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["labels"]["estimate"].is_null());
    }

    #[test]
    fn flat_equal_curves_give_one() {
        let flat = |seed| (0..3).map(move |k| point(16 << k, seed, 0.4));
        let arm = || flat(0).chain(flat(1)).collect::<Vec<_>>();
        let s = Scaling {
            arms: [("random".into(), arm()), ("active".into(), arm())].into(),
        };
        let r = label_ratio(&s, 1).unwrap();
        assert!((r.labels.estimate - 1.0).abs() < 1e-9, "{r:?}");
        assert!((r.labels.high - 1.0).abs() < 1e-9 && !r.half_the_labels);
    }

    #[test]
    fn reach_interpolates_in_log_labels() {
        let curve = [(0.4, 10.0), (0.2, 40.0)];
        let (l, t) = reach(&curve, &[16, 64], 0.3).unwrap();
        assert!((l - 32.0).abs() < 1e-9 && (t - 20.0).abs() < 1e-9);
        assert_eq!(reach(&curve, &[16, 64], 0.5), Some((16.0, 10.0)));
        assert_eq!(reach(&curve, &[16, 64], 0.1), None);
    }

    #[test]
    fn json_has_the_documented_shape() {
        let s = Scaling {
            arms: [("random".into(), vec![point(16, 1, 0.25)])].into(),
        };
        let v = serde_json::to_value(&s).unwrap();
        let p = &v["arms"]["random"][0];
        assert_eq!(p["labels"], 16);
        assert_eq!(p["seed"], 1);
        assert_eq!(p["hdr"]["0.25"], 0.25);
        assert_eq!(p["seconds"], 32.0);
        assert!(s.table().contains("random"));
    }
}
