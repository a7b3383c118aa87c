//! Repeat answers: each annotator's second answer to a pair against their first (self-agreement).

use std::collections::{BTreeMap, HashMap};

use super::{agreement, class, SelfAgreement};
use crate::labels::format::{not_earlier, Ordinal, PairLabel};

/// Self-agreement of the repeat answers against the same annotators' first answers.
pub(super) fn self_agreement(firsts: &[PairLabel], repeats: &[PairLabel]) -> SelfAgreement {
    type Latest<'a> = HashMap<(&'a str, &'a str), (&'a str, Ordinal)>;
    // Per (pair, annotator) the ordinal answer given latest.
    fn latest<'a>(
        labels: impl Iterator<Item = &'a PairLabel>,
        only: Option<&Latest>,
    ) -> Latest<'a> {
        let mut out: Latest<'a> = HashMap::new();
        for l in labels {
            let Some(o) = l.answer.ordinal() else {
                continue;
            };
            let key = (l.pair.0.as_str(), l.annotator.as_str());
            if only.is_some_and(|m| !m.contains_key(&key)) {
                continue;
            }
            match out.get(&key) {
                Some((time, _)) if !not_earlier(&l.time, time) => {}
                _ => {
                    out.insert(key, (l.time.as_str(), o));
                }
            }
        }
        out
    }
    if repeats.is_empty() {
        return SelfAgreement::default();
    }
    let second = latest(repeats.iter(), None);
    let first = latest(firsts.iter(), Some(&second));
    let mut per: BTreeMap<&str, Vec<(usize, usize)>> = BTreeMap::new();
    for (key, (_, again)) in &second {
        if let Some((_, once)) = first.get(key) {
            per.entry(key.1)
                .or_default()
                .push((class(*once), class(*again)));
        }
    }
    let all: Vec<(usize, usize)> = per.values().flatten().copied().collect();
    SelfAgreement {
        overall: agreement(&all),
        annotators: per
            .into_iter()
            .map(|(who, r)| (who.to_string(), agreement(&r)))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{lab, T0, T1};
    use super::super::{merge, render_summary, ConflictPolicy};
    use crate::labels::format::PairLabel;

    #[test]
    fn repeats_are_no_duplicates_or_conflicts_and_give_self_agreement() {
        let again = |x: u32, t: Option<i8>, who: &str| PairLabel {
            repeat: true,
            ..lab(x, t, who, T1)
        };
        let m = merge(
            vec![
                // ann: same answer twice on 1, changed her mind on 2, first answer skipped on 3.
                lab(1, Some(1), "ann", T0),
                again(1, Some(1), "ann"),
                lab(2, Some(-1), "ann", T0),
                again(2, Some(0), "ann"),
                lab(3, None, "ann", T0),
                again(3, Some(1), "ann"),
                // bob agrees with himself; a repeat with no first answer counts for nothing.
                lab(1, Some(1), "bob", T0),
                again(1, Some(1), "bob"),
                again(4, Some(1), "bob"),
            ],
            ConflictPolicy::Majority,
        );
        let s = &m.summary;
        assert!(m.labels.iter().all(|l| !l.repeat));
        assert_eq!(m.labels.len(), 4);
        assert_eq!((s.duplicates, s.conflicts, s.dropped), (0, 0, 0));
        assert_eq!(s.repeats, 5);
        let sa = &s.self_agreement;
        assert_eq!((sa.overall.pairs, sa.overall.agree), (3, 2));
        assert_eq!(
            (sa.annotators["ann"].pairs, sa.annotators["ann"].agree),
            (2, 1)
        );
        assert_eq!(sa.annotators["bob"].pairs, 1);
        assert_eq!(sa.overall.confusion[0][1], 1); // ann: -1 first, 0 again
                                                   // Inter-annotator agreement sees first answers only.
        assert_eq!((s.agreement.pairs, s.agreement.agree), (1, 1));
        let table = render_summary(s);
        assert!(table.contains("self-agreement       66.7%"), "{table}");
        assert!(table.contains("repeats                  5"), "{table}");
        assert!(!render_summary(
            &merge(vec![lab(1, Some(1), "ann", T0)], ConflictPolicy::Majority).summary
        )
        .contains("self-agreement"));
    }
}
