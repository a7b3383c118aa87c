//! Ordinal BALD: how much a committee disagrees about a pair at the HDR thresholds.
//!
//! A member that predicts d = p_b - p_a answers, at threshold τ and scale s,
//! +1 with probability σ((d − τ)/s), −1 with σ((−d − τ)/s), 0 with the rest (never negative:
//! the two arguments sum to −2τ/s < 0). A pair's score is the entropy of the members' mean
//! answer minus the members' mean entropy (the mutual information between answer and member),
//! averaged over τ ∈ {0.1, 0.25, 0.5}. Pure numbers: plain f64, no tensors.

/// The HDR thresholds the score averages over.
pub const TAUS: [f64; 3] = [0.1, 0.25, 0.5];
/// The scale when there are no labels to fit it on.
pub const DEFAULT_SCALE: f64 = 0.1;
/// The range `fit_scale` searches.
const SCALE_RANGE: (f64, f64) = (0.002, 2.0);

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Probabilities of the answers [−1, 0, +1] for a predicted difference `d`.
pub fn answer_probs(d: f64, tau: f64, s: f64) -> [f64; 3] {
    let more = sigmoid((d - tau) / s);
    let less = sigmoid((-d - tau) / s);
    [less, (1.0 - more - less).max(0.0), more]
}

fn entropy(p: &[f64; 3]) -> f64 {
    -p.iter()
        .filter(|&&q| q > 0.0)
        .map(|&q| q * q.ln())
        .sum::<f64>()
}

/// The BALD score at one threshold for members' differences `ds`.
pub fn bald_at(ds: &[f64], tau: f64, s: f64) -> f64 {
    let n = ds.len() as f64;
    let mut mean = [0.0; 3];
    let mut mean_entropy = 0.0;
    for &d in ds {
        let p = answer_probs(d, tau, s);
        for (m, q) in mean.iter_mut().zip(p) {
            *m += q / n;
        }
        mean_entropy += entropy(&p) / n;
    }
    // Rounding can take a tiny disagreement below zero.
    (entropy(&mean) - mean_entropy).max(0.0)
}

/// The pair's score: `bald_at` averaged over `TAUS`.
pub fn bald(ds: &[f64], s: f64) -> f64 {
    TAUS.iter().map(|&t| bald_at(ds, t, s)).sum::<f64>() / TAUS.len() as f64
}

/// Mean log-likelihood of the labels `ts` (−1, 0, 1) under the committee's mean answer, over
/// `TAUS`, at scale `s`. `ds[i]` holds the members' differences for label i.
pub fn log_likelihood(ds: &[Vec<f64>], ts: &[i8], s: f64) -> f64 {
    let mut total = 0.0;
    for (members, &t) in ds.iter().zip(ts) {
        for &tau in &TAUS {
            let p: f64 = members
                .iter()
                .map(|&d| answer_probs(d, tau, s)[(t + 1) as usize])
                .sum::<f64>()
                / members.len() as f64;
            total += p.max(1e-12).ln();
        }
    }
    total / (ds.len() * TAUS.len()).max(1) as f64
}

/// The scale s that makes the labels likeliest (`log_likelihood`), searched on a log grid in
/// `SCALE_RANGE` and refined by golden section; `DEFAULT_SCALE` without labels.
pub fn fit_scale(ds: &[Vec<f64>], ts: &[i8]) -> f64 {
    if ds.is_empty() {
        return DEFAULT_SCALE;
    }
    let f = |log_s: f64| log_likelihood(ds, ts, log_s.exp());
    let (lo, hi) = (SCALE_RANGE.0.ln(), SCALE_RANGE.1.ln());
    let steps = 60;
    let at = |i: usize| lo + (hi - lo) * i as f64 / steps as f64;
    let best = (0..=steps)
        .max_by(|&a, &b| f(at(a)).total_cmp(&f(at(b))))
        .expect("the grid is not empty");
    let (mut a, mut b) = (at(best.saturating_sub(1)), at((best + 1).min(steps)));
    let g = (5f64.sqrt() - 1.0) / 2.0;
    for _ in 0..40 {
        let (c, d) = (b - g * (b - a), a + g * (b - a));
        if f(c) >= f(d) {
            b = d;
        } else {
            a = c;
        }
    }
    ((a + b) / 2.0).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answer_probabilities_sum_to_one() {
        for d in [-1.0, -0.3, 0.0, 0.2, 0.9] {
            for tau in TAUS {
                let p = answer_probs(d, tau, 0.07);
                assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                assert!(p.iter().all(|&q| q >= 0.0));
            }
        }
        // At d = τ, +1 is a coin flip.
        assert!((answer_probs(0.25, 0.25, 0.1)[2] - 0.5).abs() < 1e-12);
    }

    #[test]
    fn bald_by_hand() {
        // s = 0.5 / ln 3 makes σ(−2τ/s) = σ(−ln 3) = 1/4 at τ = 0.25. Member d = +τ answers
        // [1/4, 1/4, 1/2], member d = −τ [1/2, 1/4, 1/4]; their mean is [3/8, 1/4, 3/8].
        // H(mean) = 3/4 ln(8/3) + 1/4 ln 4; each member's H = 1/2 ln 2 + 1/2 ln 4 = 3/2 ln 2.
        let s = 0.5 / 3f64.ln();
        let p = answer_probs(0.25, 0.25, s);
        assert!((p[0] - 0.25).abs() < 1e-12 && (p[1] - 0.25).abs() < 1e-12);
        let want = 0.75 * (8.0f64 / 3.0).ln() + 0.25 * 4f64.ln() - 1.5 * 2f64.ln();
        assert!((want - 0.042475).abs() < 1e-6, "{want}");
        assert!((bald_at(&[0.25, -0.25], 0.25, s) - want).abs() < 1e-12);
        // A committee that agrees has no disagreement, however unsure each member is.
        assert!(bald(&[0.3, 0.3, 0.3], 0.2).abs() < 1e-12);
        // Two sure members answering opposite ways: ln 2 at every τ.
        assert!((bald(&[1.0, -1.0], 0.002) - 2f64.ln()).abs() < 1e-9);
        // More disagreement scores higher.
        assert!(bald(&[0.4, -0.4], 0.1) > bald(&[0.1, -0.1], 0.1));
    }

    #[test]
    fn fitted_scale_maximises_the_likelihood() {
        // Labels that follow d's sign when |d| is large and are noisy near 0.
        let ds: Vec<Vec<f64>> = (0..200)
            .map(|i| {
                let d = (i as f64 / 100.0) - 1.0;
                vec![d, d + 0.02]
            })
            .collect();
        let ts: Vec<i8> = ds
            .iter()
            .enumerate()
            .map(|(i, d)| match d[0] {
                d if d > 0.3 => 1,
                d if d < -0.3 => -1,
                _ => [-1, 0, 1][i % 3],
            })
            .collect();
        let s = fit_scale(&ds, &ts);
        assert!(s > SCALE_RANGE.0 && s < SCALE_RANGE.1, "{s}");
        let l = log_likelihood(&ds, &ts, s);
        for f in [0.8, 1.25] {
            assert!(
                l >= log_likelihood(&ds, &ts, s * f),
                "s {s} is not a maximum"
            );
        }
        // Labels that contradict d entirely want a flat answer: a large scale.
        let against: Vec<i8> = ts.iter().map(|t| -t).collect();
        assert!(fit_scale(&ds, &against) > s);
        assert_eq!(fit_scale(&[], &[]), DEFAULT_SCALE);
    }
}
