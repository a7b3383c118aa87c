//! What a merge reports: agreement statistics and the summary table `merge` and `stats` print.

use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::{ConflictPolicy, Summary};

/// Inter-annotator agreement over rating pairs (see the module doc).
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct Agreement {
    /// Rating pairs compared.
    pub pairs: usize,
    /// Of which the two answers were equal.
    pub agree: usize,
    /// 100 * agree / pairs; None without rating pairs.
    pub percent: Option<f64>,
    /// Cohen's kappa over {-1, 0, 1}; None without rating pairs or when chance agreement is 1.
    pub kappa: Option<f64>,
    /// Rows: first rater's t (-1, 0, 1); columns: second rater's.
    pub confusion: [[usize; 3]; 3],
}

/// An annotator's repeat answers against their first answers to the same pairs.
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct SelfAgreement {
    /// Over every annotator's (first, repeat) rating pairs.
    pub overall: Agreement,
    /// Per annotator who has a repeat answer to a pair they answered before.
    pub annotators: BTreeMap<String, Agreement>,
}

/// Percent agreement and Cohen's kappa of rating pairs (classes 0..3).
pub fn agreement(ratings: &[(usize, usize)]) -> Agreement {
    let mut confusion = [[0usize; 3]; 3];
    for &(a, b) in ratings {
        confusion[a][b] += 1;
    }
    let n = ratings.len();
    if n == 0 {
        return Agreement::default();
    }
    let agree: usize = (0..3).map(|k| confusion[k][k]).sum();
    let nf = n as f64;
    let po = agree as f64 / nf;
    let pe: f64 = (0..3)
        .map(|k| {
            let row: usize = confusion[k].iter().sum();
            let col: usize = (0..3).map(|r| confusion[r][k]).sum();
            (row as f64 / nf) * (col as f64 / nf)
        })
        .sum();
    let kappa = if (1.0 - pe).abs() < 1e-12 {
        None
    } else {
        Some((po - pe) / (1.0 - pe))
    };
    Agreement {
        pairs: n,
        agree,
        percent: Some(100.0 * po),
        kappa,
        confusion,
    }
}

/// The summary as the table `wrizz merge` and `wrizz stats` print.
pub fn render_summary(s: &Summary) -> String {
    let mut out = String::new();
    let v = |k: &str| s.by_value.get(k).copied().unwrap_or(0);
    let k = |k: &str| s.by_kind.get(k).copied().unwrap_or(0);
    let _ = writeln!(
        out,
        "labels            {:>8}   (skipped excluded)",
        s.labels
    );
    let _ = writeln!(out, "  A more (t=-1)   {:>8}", v("-1"));
    let _ = writeln!(out, "  equal  (t=0)    {:>8}", v("0"));
    let _ = writeln!(out, "  B more (t=1)    {:>8}", v("1"));
    let _ = writeln!(out, "  intra-image     {:>8}", k("intra"));
    let _ = writeln!(out, "  cross-image     {:>8}", k("cross"));
    let _ = writeln!(out, "skipped           {:>8}", s.skipped);
    let _ = writeln!(out, "duplicates        {:>8}   (collapsed)", s.duplicates);
    let _ = writeln!(
        out,
        "conflicts         {:>8}   {}, policy {}{}",
        s.conflicts,
        if s.conflicts == 1 { "pair" } else { "pairs" },
        policy_name(s.policy),
        if s.dropped > 0 {
            format!(", {} dropped", crate::count(s.dropped, "label", "labels"))
        } else {
            String::new()
        }
    );
    for (who, n) in &s.conflicts_by_annotators {
        let _ = writeln!(out, "  {who:<24} {n:>6}");
    }
    let a = &s.agreement;
    match (a.percent, a.kappa) {
        (Some(p), kappa) => {
            let _ = writeln!(
                out,
                "agreement         {p:>7.1}%   over {}, Cohen's kappa {}",
                crate::count(a.pairs, "rating pair", "rating pairs"),
                kappa.map_or("n/a".to_string(), |k| format!("{k:.3}"))
            );
        }
        (None, _) => {
            let _ = writeln!(
                out,
                "agreement              n/a   (no pair labeled by two annotators)"
            );
        }
    }
    if s.repeats > 0 {
        render_self_agreement(&mut out, s);
    }
    let _ = writeln!(out, "annotator              labels  skipped");
    for (who, c) in &s.annotators {
        let _ = writeln!(out, "  {who:<20} {:>6}  {:>7}", c.labels, c.skipped);
    }
    out
}

fn kappa_text(a: &Agreement) -> String {
    a.kappa.map_or("n/a".to_string(), |k| format!("{k:.3}"))
}

fn render_self_agreement(out: &mut String, s: &Summary) {
    let _ = writeln!(
        out,
        "repeats           {:>8}   (second answers, not in the output)",
        s.repeats
    );
    let sa = &s.self_agreement;
    let Some(p) = sa.overall.percent else {
        let _ = writeln!(
            out,
            "self-agreement         n/a   (no repeat answer to a pair answered before)"
        );
        return;
    };
    let _ = writeln!(
        out,
        "self-agreement    {p:>7.1}%   over {} repeat pairs, Cohen's kappa {}",
        sa.overall.pairs,
        kappa_text(&sa.overall)
    );
    for (who, a) in &sa.annotators {
        let _ = writeln!(
            out,
            "  {who:<16}{:>7.1}%   over {}, kappa {}",
            a.percent.unwrap_or(0.0),
            a.pairs,
            kappa_text(a)
        );
    }
}

pub fn policy_name(p: ConflictPolicy) -> &'static str {
    match p {
        ConflictPolicy::Drop => "drop",
        ConflictPolicy::Majority => "majority",
        ConflictPolicy::KeepAll => "keep-all",
    }
}
