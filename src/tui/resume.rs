//! Which planned pairs a session still has to show, given every shard already in the shard dir.
//! Pure: the caller reads the shards.

use std::collections::{HashMap, HashSet};

use crate::labels::format::{PairId, PlannedPair, Record};
use crate::labels::shard::apply_retractions;

/// Who has effectively labeled each pair, over all shards.
pub fn labeled_by(shards: &[Vec<Record>]) -> HashMap<PairId, HashSet<String>> {
    let mut by: HashMap<PairId, HashSet<String>> = HashMap::new();
    for shard in shards {
        // Retractions apply within their shard only (labels::shard's rule).
        let (labels, _unmatched) = apply_retractions(shard.iter().cloned());
        for l in labels {
            by.entry(l.pair).or_default().insert(l.annotator);
        }
    }
    by
}

/// Whether `annotator` need not see `pair`: they labeled it, or someone else did and it is not
/// an overlap pair.
pub fn is_done_for(
    by: &HashMap<PairId, HashSet<String>>,
    pair: &PlannedPair,
    annotator: &str,
) -> bool {
    match by.get(&pair.id) {
        None => false,
        Some(who) if who.contains(annotator) => true,
        Some(_) => !pair.overlap,
    }
}

/// What a session starts from.
#[derive(Debug, Clone, PartialEq)]
pub struct Resume {
    /// Pairs still to show, in plan order.
    pub pending: Vec<PlannedPair>,
    /// Plan pairs this annotator need not see again.
    pub done: usize,
    /// Repeat pairs this annotator answered once but not yet a second time (the earlier
    /// session ended before their second showing): shown at the end of this one.
    pub repeats: Vec<PlannedPair>,
}

/// The resume rule: a pair labeled by this annotator is never shown again; a pair labeled by
/// someone else is not shown either, unless it is an overlap pair (those go to every annotator
/// who has not labeled them yet, for agreement statistics).
pub fn resume(plan: &[PlannedPair], shards: &[Vec<Record>], annotator: &str) -> Resume {
    let by = labeled_by(shards);
    let repeated = repeat_answers(shards, annotator);
    let mut repeats = Vec::new();
    let mut pending = Vec::new();
    let mut done = 0;
    let mut seen = HashSet::new();
    for pair in plan {
        // A plan lists a pair once; guard anyway so a duplicate cannot be labeled twice.
        if !seen.insert(pair.id.clone()) {
            continue;
        }
        if is_done_for(&by, pair, annotator) {
            done += 1;
            let answered = by.get(&pair.id).is_some_and(|who| who.contains(annotator));
            if pair.repeat && answered && !repeated.contains(&pair.id) {
                repeats.push(pair.clone());
            }
        } else {
            pending.push(pair.clone());
        }
    }
    Resume {
        pending,
        done,
        repeats,
    }
}

/// The pairs `annotator` has an effective repeat answer for.
fn repeat_answers(shards: &[Vec<Record>], annotator: &str) -> HashSet<PairId> {
    let mut out = HashSet::new();
    for shard in shards {
        let (labels, _unmatched) = apply_retractions(shard.iter().cloned());
        out.extend(
            labels
                .into_iter()
                .filter(|l| l.repeat && l.annotator == annotator)
                .map(|l| l.pair),
        );
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind, PairLabel, Retraction};

    pub fn pair(n: u32, overlap: bool) -> PlannedPair {
        let ep = |x: u32| Endpoint {
            image: format!("img{}.png", n),
            x,
            y: 1,
            w: 10,
            h: 10,
            fp: "sha256:00".into(),
        };
        let mut p = PlannedPair::new(PairKind::Intra, ep(1), ep(5));
        p.overlap = overlap;
        p
    }

    pub fn label(p: &PlannedPair, who: &str, t: i8) -> Record {
        Record::Label(PairLabel {
            pair: p.id.clone(),
            kind: p.kind,
            a: p.a.clone(),
            b: p.b.clone(),
            answer: Answer::Ordinal(Ordinal::from_t(t).unwrap()),
            annotator: who.into(),
            time: "2026-12-13T06:00:00.000Z".into(),
            shown_ms: 100,
            repeat: false,
        })
    }

    pub fn retract(p: &PlannedPair, who: &str) -> Record {
        Record::Retract(Retraction {
            pair: p.id.clone(),
            annotator: who.into(),
            time: "2026-12-13T06:00:01.000Z".into(),
            repeat: None,
        })
    }

    #[test]
    fn retraction_cancels_the_latest_label_in_its_shard_only() {
        let p = pair(0, false);
        let shard = vec![
            label(&p, "ann", -1),
            label(&p, "ann", 1),
            retract(&p, "ann"),
        ];
        assert!(labeled_by(&[shard])[&p.id].contains("ann"));
        // A retraction in another shard does not reach this one.
        let by = labeled_by(&[vec![label(&p, "ann", 1)], vec![retract(&p, "ann")]]);
        assert!(by[&p.id].contains("ann"));
        let gone = labeled_by(&[vec![label(&p, "ann", 1), retract(&p, "ann")]]);
        assert!(!gone.contains_key(&p.id));
    }

    #[test]
    fn resume_hides_own_and_others_labels_but_not_overlap_pairs() {
        let plan = vec![
            pair(0, false),
            pair(1, false),
            pair(2, true),
            pair(3, true),
            pair(4, false),
        ];
        let shards = vec![
            vec![label(&plan[0], "me", 1), label(&plan[2], "other", 0)],
            vec![label(&plan[1], "other", -1), label(&plan[3], "me", 1)],
            // Retracted: comes back.
            vec![label(&plan[4], "me", 1), retract(&plan[4], "me")],
        ];
        let r = resume(&plan, &shards, "me");
        let ids: Vec<_> = r.pending.iter().map(|p| p.id.clone()).collect();
        // 0: mine; 1: other's, not overlap; 2: other's but overlap -> shown; 3: mine (overlap);
        // 4: retracted -> shown.
        assert_eq!(ids, vec![plan[2].id.clone(), plan[4].id.clone()]);
        assert!(r.repeats.is_empty());
        assert_eq!(r.done, 3);
        // The other annotator sees the overlap pair 3 but not 2, which they labeled.
        let r2 = resume(&plan, &shards, "other");
        let ids2: Vec<_> = r2.pending.iter().map(|p| p.id.clone()).collect();
        assert_eq!(ids2, vec![plan[3].id.clone(), plan[4].id.clone()]);
    }

    #[test]
    fn a_repeat_answered_once_is_queued_again_and_one_answered_twice_is_not() {
        let mut plan: Vec<PlannedPair> = (0..3).map(|n| pair(n, false)).collect();
        for p in &mut plan {
            p.repeat = true;
        }
        let mut second = label(&plan[1], "me", 1);
        if let Record::Label(l) = &mut second {
            l.repeat = true;
        }
        let shards = vec![vec![
            label(&plan[0], "me", 1),
            label(&plan[1], "me", 1),
            second,
            label(&plan[2], "other", 0),
        ]];
        let r = resume(&plan, &shards, "me");
        // 0: once -> again at the end; 1: twice -> done; 2: someone else's -> not mine to repeat.
        assert_eq!(r.repeats, vec![plan[0].clone()]);
        assert_eq!(r.done, 3);
        assert!(r.pending.is_empty());
    }
}
