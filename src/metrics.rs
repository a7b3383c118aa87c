//! Human disagreement rate (HDR): how often a model's predictions disagree with pairwise labels.
//! Plain numbers in, plain numbers out (no tensors), so it builds without libtorch.
//!
//! For a pair with predictions p_a, p_b and label t, d = p_b - p_a and the model's ordinal at
//! threshold tau is 1 if d > tau, -1 if d < -tau, else 0. HDR_tau is the fraction of pairs whose
//! model ordinal differs from t; HDR= and HDR≠ restrict it to equality / inequality labels.

use serde::{Deserialize, Serialize};

/// The thresholds of the paper's Table II.
pub const TABLE_II_TAUS: [f64; 3] = [0.1, 0.25, 0.5];
/// The threshold of the paper's Table I.
pub const DEFAULT_TAU: f64 = 0.25;

/// One scored pair: the two predictions and the label t in {-1, 0, 1}.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScoredPair {
    pub p_a: f64,
    pub p_b: f64,
    pub t: i8,
}

/// The model's ordinal for a difference d at threshold tau.
pub fn ordinal_at(d: f64, tau: f64) -> i8 {
    if d > tau {
        1
    } else if d < -tau {
        -1
    } else {
        0
    }
}

/// HDR over all, equality and inequality labels at one threshold. A rate is `None` when it has
/// no pairs to count.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hdr {
    pub tau: f64,
    pub all: Option<f64>,
    pub equal: Option<f64>,
    pub unequal: Option<f64>,
    pub pairs: usize,
    pub equal_pairs: usize,
    pub unequal_pairs: usize,
}

/// Scores `pairs` at threshold `tau`.
pub fn hdr(pairs: &[ScoredPair], tau: f64) -> Hdr {
    let (mut eq_n, mut eq_bad, mut ne_n, mut ne_bad) = (0usize, 0usize, 0usize, 0usize);
    for p in pairs {
        let wrong = ordinal_at(p.p_b - p.p_a, tau) != p.t;
        if p.t == 0 {
            eq_n += 1;
            eq_bad += wrong as usize;
        } else {
            ne_n += 1;
            ne_bad += wrong as usize;
        }
    }
    let rate = |bad: usize, n: usize| (n > 0).then(|| bad as f64 / n as f64);
    Hdr {
        tau,
        all: rate(eq_bad + ne_bad, eq_n + ne_n),
        equal: rate(eq_bad, eq_n),
        unequal: rate(ne_bad, ne_n),
        pairs: eq_n + ne_n,
        equal_pairs: eq_n,
        unequal_pairs: ne_n,
    }
}

/// Everything the tables show for one model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HdrReport {
    /// Table I: HDR, HDR= and HDR≠ at tau = 0.25.
    pub table_i: Hdr,
    /// Table II: HDR at tau 0.1, 0.25, 0.5.
    pub table_ii: Vec<Hdr>,
}

pub fn report(pairs: &[ScoredPair]) -> HdrReport {
    HdrReport {
        table_i: hdr(pairs, DEFAULT_TAU),
        table_ii: TABLE_II_TAUS.iter().map(|&t| hdr(pairs, t)).collect(),
    }
}

/// The reference's result keys (its test.py) and values for one model: HDR, HDR= and HDR≠ at
/// each Table II threshold, named `disagreement(t=0.10)`, `disagreement,eq(t=0.10)` and
/// `disagreement,neq(t=0.10)`; a rate with no pairs to count is null.
pub fn reference_keys(report: &HdrReport) -> serde_json::Map<String, serde_json::Value> {
    let mut keys = serde_json::Map::new();
    for (mode, rate) in [
        ("", (|h: &Hdr| h.all) as fn(&Hdr) -> Option<f64>),
        (",eq", |h: &Hdr| h.equal),
        (",neq", |h: &Hdr| h.unequal),
    ] {
        for h in &report.table_ii {
            keys.insert(
                format!("disagreement{mode}(t={:.2})", h.tau),
                rate(h).into(),
            );
        }
    }
    keys
}

fn pct(r: Option<f64>) -> String {
    r.map_or("-".to_string(), |r| format!("{:.1}", 100.0 * r))
}

/// Tables I and II as text, models side by side (columns), HDR in percent (lower is better).
pub fn format_tables(models: &[(String, HdrReport)]) -> String {
    let name_w = models
        .iter()
        .map(|(n, _)| n.chars().count())
        .max()
        .unwrap_or(5)
        .max(5);
    let mut out = String::new();
    let header = |out: &mut String, title: &str, cols: &[String]| {
        out.push_str(title);
        out.push('\n');
        out.push_str(&format!("{:<name_w$}", "model"));
        for c in cols {
            out.push_str(&format!("  {c:>9}"));
        }
        out.push('\n');
    };
    header(
        &mut out,
        &format!("Table I: HDR (%) at tau = {DEFAULT_TAU}, lower is better"),
        &["HDR".into(), "HDR=".into(), "HDR≠".into(), "pairs".into()],
    );
    for (name, r) in models {
        let h = &r.table_i;
        out.push_str(&format!(
            "{name:<name_w$}  {:>9}  {:>9}  {:>9}  {:>9}\n",
            pct(h.all),
            pct(h.equal),
            pct(h.unequal),
            h.pairs
        ));
    }
    out.push('\n');
    let taus: Vec<String> = TABLE_II_TAUS.iter().map(|t| format!("tau={t}")).collect();
    header(&mut out, "Table II: HDR (%) by threshold", &taus);
    for (name, r) in models {
        out.push_str(&format!("{name:<name_w$}"));
        for h in &r.table_ii {
            out.push_str(&format!("  {:>9}", pct(h.all)));
        }
        out.push('\n');
    }
    out.push('\n');
    // HDR= and HDR≠ at every threshold, as the reference's test.py reports them.
    let kinds: Vec<String> = TABLE_II_TAUS
        .iter()
        .flat_map(|t| [format!("HDR= {t}"), format!("HDR≠ {t}")])
        .collect();
    header(&mut out, "HDR= and HDR≠ (%) by threshold", &kinds);
    for (name, r) in models {
        out.push_str(&format!("{name:<name_w$}"));
        for h in &r.table_ii {
            out.push_str(&format!("  {:>9}  {:>9}", pct(h.equal), pct(h.unequal)));
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sp(p_a: f64, p_b: f64, t: i8) -> ScoredPair {
        ScoredPair { p_a, p_b, t }
    }

    #[test]
    fn ordinal_thresholds_are_strict() {
        assert_eq!(ordinal_at(0.3, 0.25), 1);
        assert_eq!(ordinal_at(-0.3, 0.25), -1);
        assert_eq!(ordinal_at(0.25, 0.25), 0);
        assert_eq!(ordinal_at(-0.1, 0.25), 0);
    }

    #[test]
    fn hdr_on_hand_made_predictions() {
        let pairs = [
            sp(0.1, 0.9, 1),  // d = 0.8 -> 1: agrees
            sp(0.9, 0.1, 1),  // d = -0.8 -> -1: disagrees
            sp(0.5, 0.6, 1),  // d = 0.1 -> 0 at 0.25: disagrees; agrees at 0.05
            sp(0.5, 0.54, 0), // d = 0.04 -> 0: agrees
            sp(0.1, 0.8, 0),  // d = 0.7 -> 1: disagrees
        ];
        let h = hdr(&pairs, 0.25);
        assert_eq!(h.pairs, 5);
        assert_eq!((h.equal_pairs, h.unequal_pairs), (2, 3));
        assert!((h.all.unwrap() - 3.0 / 5.0).abs() < 1e-12);
        assert!((h.equal.unwrap() - 0.5).abs() < 1e-12);
        assert!((h.unequal.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        let low = hdr(&pairs, 0.05);
        assert!((low.unequal.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        // d = 0.04 is within 0.05, so the equality still agrees.
        assert!((low.equal.unwrap() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn empty_kinds_have_no_rate() {
        let h = hdr(&[sp(0.0, 1.0, 1)], 0.25);
        assert_eq!(h.all, Some(0.0));
        assert_eq!(h.equal, None);
        assert_eq!(hdr(&[], 0.25).all, None);
    }

    #[test]
    fn reference_keys_carry_each_rate_at_each_threshold() {
        // d: 0.8 (t 1), 0.3 (t 1), 0.2 (t 0), 0.0 (t 0).
        let r = report(&[
            sp(0.1, 0.9, 1),
            sp(0.2, 0.5, 1),
            sp(0.4, 0.6, 0),
            sp(0.5, 0.5, 0),
        ]);
        let keys = reference_keys(&r);
        assert_eq!(keys.len(), 9);
        let k = |name: &str| keys[name].as_f64().unwrap();
        // tau 0.1: 0.3 > 0.1 agrees, 0.2 > 0.1 disagrees with its equality.
        assert_eq!(k("disagreement(t=0.10)"), 0.25);
        assert_eq!(k("disagreement,eq(t=0.10)"), 0.5);
        assert_eq!(k("disagreement,neq(t=0.10)"), 0.0);
        // tau 0.5: 0.8 still reads as an inequality, 0.3 as an equality.
        assert_eq!(k("disagreement(t=0.50)"), 0.25);
        assert_eq!(k("disagreement,eq(t=0.50)"), 0.0);
        assert_eq!(k("disagreement,neq(t=0.50)"), 0.5);
        assert_eq!(k("disagreement,neq(t=0.25)"), 0.0);
        let none = reference_keys(&report(&[sp(0.0, 1.0, 1)]));
        assert!(none["disagreement,eq(t=0.25)"].is_null());
        let text = format_tables(&[("m".into(), r)]);
        let row = text.lines().rev().find(|l| l.starts_with('m')).unwrap();
        let cells: Vec<&str> = row.split_whitespace().skip(1).collect();
        assert_eq!(
            cells,
            ["50.0", "0.0", "0.0", "0.0", "0.0", "50.0"],
            "{text}"
        );
    }

    #[test]
    fn tables_put_models_side_by_side() {
        let a = report(&[sp(0.0, 1.0, 1), sp(0.5, 0.5, 0)]);
        let b = report(&[sp(1.0, 0.0, 1), sp(0.5, 0.5, 0)]);
        let text = format_tables(&[("untrained".into(), b), ("trained".into(), a)]);
        assert!(text.contains("Table I"), "{text}");
        assert!(text.contains("Table II"), "{text}");
        let trained = text.lines().find(|l| l.starts_with("trained")).unwrap();
        assert!(trained.contains("0.0"), "{text}");
        let untrained = text.lines().find(|l| l.starts_with("untrained")).unwrap();
        assert!(untrained.contains("50.0"), "{text}");
    }
}
