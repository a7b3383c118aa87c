//! Merging labels from many shards: union, duplicate collapse, conflicts, agreement.
//!
//! Labels are sorted by (pair, annotator, answer, time, shown_ms, endpoints), a total order, so
//! the output does not depend on the order of the inputs; merging a merged file again with the
//! shards it came from gives the same bytes.
//!
//! - An exact duplicate is the same pair, annotator and answer given twice (in two shards, say);
//!   only the earliest is kept. The same label read twice (from a merged file and the shard it
//!   came from) collapses too, but is one answer: it is not counted as a duplicate.
//! - A conflict is a pair with two or more different ordinal answers, from different annotators
//!   or from one annotator in different shards. "skip" answers never conflict.
//! - Agreement is computed on the labels before conflicts are resolved: for every pair labeled
//!   by two or more annotators, each two of them is one rating pair (an annotator who answered
//!   the pair twice counts with their latest answer). Percent agreement and Cohen's kappa over
//!   the three classes, the first rater being the name that sorts first.
//! - A `repeat` label is an annotator's second answer to a pair the plan marked `repeat`. It is
//!   neither a duplicate nor a conflict of their first answer and is not among the labels to
//!   train on: it only feeds self-agreement, (first answer, repeat answer) per pair and
//!   annotator, each side the latest such answer, both ordinal.
//! - Incremental merges: what the policy dropped and the repeat answers are the output's
//!   `set_aside`, which a labels file keeps; merging that file later with new shards (or with
//!   its shards after more labeling, undo included) gives what merging all the shards gives.

use anyhow::Result;
use rayon::prelude::*;
use serde::Serialize;
use std::cmp::Ordering;
use std::collections::BTreeMap;
use std::path::Path;

use super::files::{load_label_files, LabelSource, SourceKind};
use super::format::{not_earlier, time_order, Answer, Ordinal, PairId, PairKind, PairLabel};

mod repeats;
mod report;

pub use report::{agreement, policy_name, render_summary, Agreement, SelfAgreement};

/// What to do with a pair whose annotators disagree.
#[derive(clap::ValueEnum, Serialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ConflictPolicy {
    /// Drop every ordinal label of the pair.
    Drop,
    /// Keep the labels with the answer most labels gave; on a tie drop the pair.
    #[default]
    Majority,
    /// Keep every label (the trainer sees both answers).
    KeepAll,
}

/// One conflicting pair and who answered what (sorted by annotator, then answer).
#[derive(Serialize, Clone, Debug, PartialEq, Eq)]
pub struct Conflict {
    pub pair: PairId,
    pub kind: PairKind,
    pub answers: Vec<(String, i8)>,
}

/// Per-annotator counts in the merged output.
#[derive(Serialize, Clone, Debug, PartialEq, Eq, Default)]
pub struct AnnotatorCounts {
    pub labels: usize,
    pub skipped: usize,
}

/// What a merge found and kept. Counts of `labels`, `skipped`, `annotators`, `by_kind` and
/// `by_value` are of the output; `duplicates`, `conflicts` and `agreement` of the input.
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct Summary {
    /// Ordinal labels kept (skips excluded).
    pub labels: usize,
    /// "can't tell" labels kept.
    pub skipped: usize,
    /// Exact duplicates collapsed: second answers, not one label read twice (a merged file
    /// and its shard).
    pub duplicates: usize,
    /// Pairs with conflicting answers.
    pub conflicts: usize,
    /// Ordinal labels removed by the conflict policy.
    pub dropped: usize,
    pub policy: ConflictPolicy,
    pub annotators: BTreeMap<String, AnnotatorCounts>,
    /// Ordinal labels by pair kind ("intra", "cross").
    pub by_kind: BTreeMap<String, usize>,
    /// Ordinal labels by t ("-1": A more, "0": equal, "1": B more).
    pub by_value: BTreeMap<String, usize>,
    /// Conflicting pairs by who disagreed: "alice vs bob" (or "alice vs alice" for one
    /// annotator in two shards).
    pub conflicts_by_annotators: BTreeMap<String, usize>,
    pub agreement: Agreement,
    pub conflict_list: Vec<Conflict>,
    /// Repeat answers read (second answers for self-agreement); none is in the output.
    pub repeats: usize,
    pub self_agreement: SelfAgreement,
}

/// Merge output: the labels to write (sorted) and the summary.
#[derive(Debug, Clone)]
pub struct Merged {
    pub labels: Vec<PairLabel>,
    /// What the merge read but did not keep, sorted: the ordinal labels the conflict policy
    /// dropped and the repeat answers. A labels file keeps them (`set_aside`), so a later merge
    /// of it with new shards sees every vote, as a merge of all the shards would.
    pub set_aside: Vec<PairLabel>,
    pub summary: Summary,
    /// Warnings from reading the sources ("file:line: what").
    pub warnings: Vec<String>,
    /// Things a merge did that the user should know of (no problem): labels of a labels file
    /// left out because their shard has since retracted or relabeled them.
    pub notes: Vec<String>,
}

/// The total order merged files are sorted in. Copies of one answer (same pair, annotator and
/// answer) come in the order a merge prefers them, the first being kept: the earliest instant,
/// untimed copies (from a CSV import) last, then a copy with both fingerprints before one
/// without.
pub fn label_order(x: &PairLabel, y: &PairLabel) -> Ordering {
    let unknown_fp = |l: &PairLabel| l.a.fp.is_empty() || l.b.fp.is_empty();
    x.pair
        .cmp(&y.pair)
        .then_with(|| x.annotator.cmp(&y.annotator))
        .then_with(|| x.answer.cmp(&y.answer))
        .then_with(|| time_order(&x.time, &y.time))
        .then_with(|| unknown_fp(x).cmp(&unknown_fp(y)))
        .then_with(|| y.shown_ms.min(1).cmp(&x.shown_ms.min(1)))
        .then_with(|| x.shown_ms.cmp(&y.shown_ms))
        .then_with(|| x.kind.cmp(&y.kind))
        .then_with(|| x.a.cmp(&y.a))
        .then_with(|| x.b.cmp(&y.b))
}

/// Reads the given shards, directories and labels files and merges them.
pub fn merge_paths<P: AsRef<Path> + Sync>(paths: &[P], policy: ConflictPolicy) -> Result<Merged> {
    Ok(merge_sources(load_label_files(paths)?, policy))
}

/// Merges already-loaded sources. A labels file gives its labels and its set-aside labels, so
/// a merged file merged again with new shards sees every vote; a label it copied from a shard
/// that has since withdrawn it (retracted, or relabeled in the same shard) is left out when
/// that shard is among the sources, so the shard's undo reaches the merged copy.
pub fn merge_sources(sources: Vec<LabelSource>, policy: ConflictPolicy) -> Merged {
    let mut warnings = Vec::new();
    let mut notes = Vec::new();
    let withdrawn: std::collections::HashSet<Identity> = sources
        .iter()
        .flat_map(|s| &s.withdrawn)
        .map(identity)
        .collect();
    let total = sources
        .iter()
        .map(|s| s.labels.len() + s.set_aside.len())
        .sum();
    let mut all = Vec::with_capacity(total);
    for s in sources {
        warnings.extend(s.warnings);
        if s.set_aside.is_empty() && (withdrawn.is_empty() || s.kind == SourceKind::Shard) {
            all.extend(s.labels);
            continue;
        }
        let mut left_out = 0;
        for l in s.labels.into_iter().chain(s.set_aside) {
            if !withdrawn.is_empty() && withdrawn.contains(&identity(&l)) {
                left_out += 1;
            } else {
                all.push(l);
            }
        }
        if left_out > 0 {
            notes.push(format!(
                "{}: {} left out: their shard, given too, has since retracted or relabeled them",
                s.path.display(),
                crate::count(left_out, "label", "labels")
            ));
        }
    }
    let mut merged = merge(all, policy);
    merged.warnings = warnings;
    merged.notes = notes;
    merged
}

// What makes a label the same label line: a shard's withdrawn line and its copy in a labels
// file agree on all of it (times have milliseconds, so no two lines of a session share one).
type Identity = (String, String, Answer, String, bool);

fn identity(l: &PairLabel) -> Identity {
    (
        l.pair.0.clone(),
        l.annotator.clone(),
        l.answer,
        l.time.clone(),
        l.repeat,
    )
}

/// Merges effective labels (retractions already applied per shard).
pub fn merge(labels: Vec<PairLabel>, policy: ConflictPolicy) -> Merged {
    let (labels, repeats) = if labels.iter().any(|l| l.repeat) {
        labels.into_iter().partition(|l| !l.repeat)
    } else {
        (labels, Vec::new())
    };
    // A repeat read twice (from a merged file and its shard) is one answer.
    let mut repeats = repeats;
    repeats.sort_by(label_order);
    repeats.dedup();
    let self_agreement = repeats::self_agreement(&labels, &repeats);
    let mut merged = merge_firsts(labels, policy);
    merged.summary.repeats = repeats.len();
    merged.summary.self_agreement = self_agreement;
    if !repeats.is_empty() {
        merged.set_aside.extend(repeats);
        merged
            .set_aside
            .sort_by(|x, y| label_order(x, y).then_with(|| x.repeat.cmp(&y.repeat)));
    }
    merged
}

// Merges labels none of which is a repeat.
fn merge_firsts(labels: Vec<PairLabel>, policy: ConflictPolicy) -> Merged {
    // Everything below works on compact sorted keys; each label is moved once, at the end.
    let (mut keys, annotators) = sorted_keys(&labels);
    let copies = copies_of_one_label(&keys, &labels);
    let before = keys.len();
    // Sorted: duplicates (same pair, annotator, answer) are neighbours; the first is earliest.
    keys.dedup_by(|later, earlier| {
        (later.0, later.1, later.2) == (earlier.0, earlier.1, earlier.2)
    });
    let mut summary = Summary {
        duplicates: before - keys.len() - copies,
        policy,
        ..Summary::default()
    };

    let mut keep = vec![true; keys.len()];
    let mut ratings: Vec<(usize, usize)> = Vec::new();
    let mut start = 0;
    while start < keys.len() {
        let mut end = start + 1;
        while end < keys.len() && keys[end].0 == keys[start].0 {
            end += 1;
        }
        let range = start..end;
        start = end;
        if range.len() == 1 {
            continue;
        }
        let group: Vec<&PairLabel> = keys[range.clone()]
            .iter()
            .map(|k| &labels[k.3 as usize])
            .collect();
        collect_ratings(&group, &mut ratings);
        let mut seen = [false; 3];
        for o in group.iter().filter_map(|l| l.answer.ordinal()) {
            seen[class(o)] = true;
        }
        if seen.iter().filter(|&&x| x).count() < 2 {
            continue;
        }
        record_conflict(&group, &mut summary);
        let keep_answer = match policy {
            ConflictPolicy::KeepAll => continue,
            ConflictPolicy::Drop => None,
            ConflictPolicy::Majority => majority(&group),
        };
        for (l, k) in group.iter().zip(&mut keep[range]) {
            if let Answer::Ordinal(o) = l.answer {
                if Some(o) != keep_answer {
                    *k = false;
                    summary.dropped += 1;
                }
            }
        }
    }
    summary.agreement = agreement(&ratings);
    let kept_keys: Vec<&Key> = keys
        .iter()
        .zip(&keep)
        .filter(|(_, k)| **k)
        .map(|(key, _)| key)
        .collect();
    let kept_ranks: Vec<u32> = kept_keys.iter().map(|k| k.1).collect();
    let mut slots: Vec<Option<PairLabel>> = labels.into_iter().map(Some).collect();
    let kept: Vec<PairLabel> = kept_keys
        .iter()
        .map(|key| slots[key.3 as usize].take().expect("each index once"))
        .collect();
    // Dropped by the policy: set aside, in the same order.
    let set_aside: Vec<PairLabel> = if summary.dropped == 0 {
        Vec::new()
    } else {
        keys.iter()
            .zip(&keep)
            .filter(|(_, k)| !**k)
            .map(|(key, _)| slots[key.3 as usize].take().expect("each index once"))
            .collect()
    };
    count_output(&kept, &kept_ranks, &annotators, &mut summary);
    Merged {
        labels: kept,
        set_aside,
        summary,
        warnings: Vec::new(),
        notes: Vec::new(),
    }
}

/// How many labels of `keys` (sorted) are another copy of the label before them: the same label
/// read twice, from a merged file and the shard it came from. They collapse as duplicates do but
/// are no second answer, so a merged file merged with its shards reports the shards' duplicates.
fn copies_of_one_label(keys: &[Key], labels: &[PairLabel]) -> usize {
    // Equal labels sort next to each other: `label_order` compares every field but `repeat`,
    // and none of these is a repeat.
    keys.windows(2)
        .filter(|w| {
            (w[0].0, w[0].1, w[0].2) == (w[1].0, w[1].1, w[1].2)
                && labels[w[0].3 as usize] == labels[w[1].3 as usize]
        })
        .count()
}

// Counts per annotator (by rank, as in the keys), kind and value: arrays, no lookups.
fn count_output(kept: &[PairLabel], ranks: &[u32], annotators: &[String], summary: &mut Summary) {
    let mut per = vec![AnnotatorCounts::default(); annotators.len()];
    let mut by_kind = [0usize; 2];
    let mut by_value = [0usize; 3];
    for (l, &r) in kept.iter().zip(ranks) {
        let i = r as usize;
        match l.answer {
            Answer::Skip => per[i].skipped += 1,
            Answer::Ordinal(o) => {
                per[i].labels += 1;
                by_kind[(l.kind == PairKind::Cross) as usize] += 1;
                by_value[class(o)] += 1;
            }
        }
    }
    summary.labels = by_value.iter().sum();
    summary.skipped = per.iter().map(|c| c.skipped).sum();
    summary.annotators = annotators
        .iter()
        .zip(per)
        .filter(|(_, c)| c.labels + c.skipped > 0)
        .map(|(a, c)| (a.clone(), c))
        .collect();
    summary.by_kind = [("intra", by_kind[0]), ("cross", by_kind[1])]
        .into_iter()
        .map(|(k, n)| (k.to_string(), n))
        .collect();
    summary.by_value = [("-1", by_value[0]), ("0", by_value[1]), ("1", by_value[2])]
        .into_iter()
        .map(|(k, n)| (k.to_string(), n))
        .collect();
}

/// A label's sort key: (pair, annotator rank, answer rank, index into the labels).
type Key = (u64, u32, u8, u32);

/// (pair, annotator, answer, index) per label, sorted as `label_order` sorts the labels:
/// pair and annotator as ranks (the pair id's value, or its rank among the ids), answer as
/// -1, 0, 1, skip = 0..4. Also the distinct annotators, sorted. Sorting these 24-byte keys rather
/// than the ~200-byte labels saves moving every label ~20 times.
fn sorted_keys(labels: &[PairLabel]) -> (Vec<Key>, Vec<String>) {
    let mut names: Vec<&str> = {
        let mut set: std::collections::HashSet<&str> = std::collections::HashSet::new();
        let mut last: Option<&str> = None;
        for l in labels {
            if last != Some(l.annotator.as_str()) {
                set.insert(&l.annotator);
                last = Some(&l.annotator);
            }
        }
        set.into_iter().collect()
    };
    names.sort_unstable();
    let annotators: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let rank: std::collections::HashMap<&str, u32> = names
        .iter()
        .enumerate()
        .map(|(i, a)| (*a, i as u32))
        .collect();
    let answer_rank = |a: Answer| -> u8 {
        match a {
            Answer::Ordinal(o) => class(o) as u8,
            Answer::Skip => 3,
        }
    };
    // Valid pair ids are 16 lower-case hex digits, whose numeric order is their text order.
    let hex_key = |id: &PairId| -> Option<u64> {
        let s = id.0.as_bytes();
        (s.len() == 16 && s.iter().all(|c| matches!(c, b'0'..=b'9' | b'a'..=b'f')))
            .then(|| u64::from_str_radix(&id.0, 16).ok())
            .flatten()
    };
    let all_hex = labels.par_iter().all(|l| hex_key(&l.pair).is_some());
    let mut keys: Vec<Key> = labels
        .par_iter()
        .enumerate()
        .map(|(i, l)| {
            let pair = if all_hex {
                hex_key(&l.pair).expect("checked")
            } else {
                0
            };
            (
                pair,
                rank[l.annotator.as_str()],
                answer_rank(l.answer),
                i as u32,
            )
        })
        .collect();
    let full = |x: &Key, y: &Key| {
        (x.0, x.1, x.2)
            .cmp(&(y.0, y.1, y.2))
            .then_with(|| label_order(&labels[x.3 as usize], &labels[y.3 as usize]))
    };
    keys.par_sort_unstable_by(full);
    if !all_hex {
        // Ids that are not ours: the sort above compared them as text; number them in order.
        let mut rank = 0u64;
        for i in 1..keys.len() {
            if labels[keys[i].3 as usize].pair != labels[keys[i - 1].3 as usize].pair {
                rank += 1;
            }
            keys[i].0 = rank;
        }
    }
    (keys, annotators)
}

fn class(o: Ordinal) -> usize {
    (o.t() + 1) as usize
}

// The answer more labels gave than any other, if there is one.
fn majority(group: &[&PairLabel]) -> Option<Ordinal> {
    let mut counts = [0usize; 3];
    for o in group.iter().filter_map(|l| l.answer.ordinal()) {
        counts[class(o)] += 1;
    }
    let best = *counts.iter().max().expect("three classes");
    let mut winners = counts.iter().enumerate().filter(|(_, &c)| c == best);
    let (i, _) = winners.next().expect("a max exists");
    if winners.next().is_some() {
        return None;
    }
    Ordinal::from_t(i as i8 - 1)
}

fn record_conflict(group: &[&PairLabel], summary: &mut Summary) {
    summary.conflicts += 1;
    let answers: Vec<(String, i8)> = group
        .iter()
        .filter_map(|l| l.answer.ordinal().map(|o| (l.annotator.clone(), o.t())))
        .collect();
    // Every two labels with different answers name a disagreeing couple; count each couple once
    // per pair.
    let mut couples: Vec<String> = Vec::new();
    for (i, (ai, ti)) in answers.iter().enumerate() {
        for (aj, tj) in &answers[i + 1..] {
            if ti != tj {
                let (x, y) = if ai <= aj { (ai, aj) } else { (aj, ai) };
                couples.push(format!("{x} vs {y}"));
            }
        }
    }
    couples.sort();
    couples.dedup();
    for c in couples {
        *summary.conflicts_by_annotators.entry(c).or_default() += 1;
    }
    summary.conflict_list.push(Conflict {
        pair: group[0].pair.clone(),
        kind: group[0].kind,
        answers,
    });
}

// One (first rater's class, second rater's class) per two annotators of the pair.
fn collect_ratings(group: &[&PairLabel], out: &mut Vec<(usize, usize)>) {
    // Per annotator (the group is sorted by annotator) the answer given latest.
    let mut per: Vec<(&str, &str, Ordinal)> = Vec::new();
    for l in group {
        let Some(o) = l.answer.ordinal() else {
            continue;
        };
        match per.last_mut() {
            Some(last) if last.0 == l.annotator => {
                if not_earlier(&l.time, last.1) {
                    *last = (&l.annotator, &l.time, o);
                }
            }
            _ => per.push((&l.annotator, &l.time, o)),
        }
    }
    for i in 0..per.len() {
        for j in i + 1..per.len() {
            out.push((class(per[i].2), class(per[j].2)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::files::{encode_labels_file, parse_labels_file};
    use crate::labels::format::{Endpoint, Point};

    pub(super) fn lab(x: u32, answer: Option<i8>, who: &str, time: &str) -> PairLabel {
        let ep = |x: u32| Endpoint {
            image: "a.png".into(),
            x,
            y: 1,
            w: 100,
            h: 10,
            fp: "sha256:00".into(),
        };
        PairLabel {
            pair: PairId::of("a.png", Point::new(x, 1), "a.png", Point::new(99, 1)),
            kind: PairKind::Intra,
            a: ep(x),
            b: ep(99),
            answer: answer.map_or(Answer::Skip, |t| {
                Answer::Ordinal(Ordinal::from_t(t).unwrap())
            }),
            annotator: who.into(),
            time: time.into(),
            shown_ms: 100,
            repeat: false,
        }
    }

    pub(super) const T0: &str = "2026-01-01T00:00:00.000Z";
    pub(super) const T1: &str = "2026-01-01T00:00:01.000Z";

    #[test]
    fn exact_duplicates_collapse_to_the_earliest() {
        let m = merge(
            vec![
                lab(1, Some(1), "ann", T1),
                lab(1, Some(1), "ann", T0),
                lab(2, None, "ann", T0),
            ],
            ConflictPolicy::Drop,
        );
        assert_eq!(m.labels.len(), 2);
        assert_eq!(m.summary.duplicates, 1);
        assert_eq!(m.summary.conflicts, 0);
        assert_eq!((m.summary.labels, m.summary.skipped), (1, 1));
        assert!(m
            .labels
            .iter()
            .any(|l| l.time == T0 && l.answer != Answer::Skip));
    }

    #[test]
    fn a_label_read_twice_is_no_duplicate_but_a_second_answer_is() {
        // The shards: one answer given twice (a duplicate) and another label.
        let shards = vec![
            lab(1, Some(1), "ann", T0),
            lab(1, Some(1), "ann", T1),
            lab(2, Some(0), "ann", T0),
        ];
        let alone = merge(shards.clone(), ConflictPolicy::KeepAll);
        assert_eq!(alone.summary.duplicates, 1);
        // Their merged file given with them: every kept label is read twice, and the summary
        // is still the shards' (not 3 duplicates).
        let mut with_merged = alone.labels.clone();
        with_merged.extend(shards);
        let again = merge(with_merged, ConflictPolicy::KeepAll);
        assert_eq!(again.summary, alone.summary);
        assert_eq!(again.labels, alone.labels);
    }

    #[test]
    fn a_duplicate_keeps_the_earliest_instant_and_full_metadata() {
        // 07:45+01:00 is 06:45Z: earlier than 07:30Z, though it sorts after it as text.
        let east = lab(1, Some(1), "ann", "2026-01-01T07:45:00.000+01:00");
        let utc = lab(1, Some(1), "ann", "2026-01-01T07:30:00.000Z");
        // A CSV import of the same answer: no time, no fingerprints, no shown_ms.
        let mut imported = lab(1, Some(1), "ann", "");
        imported.a.fp.clear();
        imported.b.fp.clear();
        imported.shown_ms = 0;
        for input in [
            vec![utc.clone(), east.clone(), imported.clone()],
            vec![imported.clone(), utc.clone(), east.clone()],
        ] {
            let m = merge(input, ConflictPolicy::Majority);
            assert_eq!(m.labels, vec![east.clone()]);
            assert_eq!(m.summary.duplicates, 2);
        }
        let m = merge(
            vec![imported.clone(), utc.clone()],
            ConflictPolicy::Majority,
        );
        assert_eq!(m.labels, vec![utc]);
        // Same instant, one copy without fingerprints: the one with them is kept.
        let mut bare = east.clone();
        bare.a.fp.clear();
        let m = merge(vec![bare, east.clone()], ConflictPolicy::Majority);
        assert_eq!(m.labels, vec![east]);
    }

    #[test]
    fn conflicts_follow_the_policy() {
        let input = || {
            vec![
                lab(1, Some(1), "ann", T0),
                lab(1, Some(-1), "bob", T0),
                lab(1, None, "cat", T0),
                lab(2, Some(0), "ann", T0),
                lab(2, Some(0), "bob", T0),
                lab(2, Some(1), "cat", T0),
                lab(3, Some(1), "ann", T0),
                lab(3, Some(0), "ann", T1),
            ]
        };
        let answers = |m: &Merged, x: u32| -> Vec<(String, Answer)> {
            let id = lab(x, None, "", T0).pair;
            m.labels
                .iter()
                .filter(|l| l.pair == id)
                .map(|l| (l.annotator.clone(), l.answer))
                .collect()
        };
        let o = |t: i8| Answer::Ordinal(Ordinal::from_t(t).unwrap());

        let keep = merge(input(), ConflictPolicy::KeepAll);
        assert_eq!(keep.summary.conflicts, 3);
        assert_eq!(keep.labels.len(), 8);
        assert_eq!(keep.summary.conflicts_by_annotators["ann vs bob"], 1);
        assert_eq!(keep.summary.conflicts_by_annotators["ann vs cat"], 1);
        assert_eq!(keep.summary.conflicts_by_annotators["bob vs cat"], 1);
        assert_eq!(keep.summary.conflicts_by_annotators["ann vs ann"], 1);

        let drop = merge(input(), ConflictPolicy::Drop);
        assert_eq!(drop.summary.conflicts, 3);
        assert_eq!(drop.summary.dropped, 7);
        // Only cat's skip survives: skips never conflict and are not dropped.
        assert_eq!(drop.labels.len(), 1);
        assert_eq!(answers(&drop, 1), vec![("cat".to_string(), Answer::Skip)]);

        let maj = merge(input(), ConflictPolicy::Majority);
        assert_eq!(answers(&maj, 1), vec![("cat".to_string(), Answer::Skip)]); // 1-1 tie
        assert_eq!(
            answers(&maj, 2),
            vec![("ann".to_string(), o(0)), ("bob".to_string(), o(0))]
        );
        assert!(answers(&maj, 3).is_empty()); // ann against ann, 1-1
        assert_eq!(maj.summary.dropped, 5);
    }

    #[test]
    fn kappa_matches_a_hand_computed_example() {
        // alice rows, bob columns, classes -1, 0, 1:
        //   [3 1 0]
        //   [0 2 1]   po = 8/10, pe = (4*3 + 3*3 + 3*4)/100 = 0.33
        //   [0 0 3]   kappa = (0.8 - 0.33) / 0.67 = 0.70149
        let cells = [(-1, -1, 3), (-1, 0, 1), (0, 0, 2), (0, 1, 1), (1, 1, 3)];
        let mut labels = Vec::new();
        let mut x = 0;
        for (a, b, n) in cells {
            for _ in 0..n {
                labels.push(lab(x, Some(a), "alice", T0));
                labels.push(lab(x, Some(b), "bob", T0));
                x += 1;
            }
        }
        // A pair only alice labeled does not count.
        labels.push(lab(50, Some(1), "alice", T0));
        let m = merge(labels, ConflictPolicy::KeepAll);
        let a = &m.summary.agreement;
        assert_eq!((a.pairs, a.agree), (10, 8));
        assert!((a.percent.unwrap() - 80.0).abs() < 1e-9);
        assert!(
            (a.kappa.unwrap() - 0.47 / 0.67).abs() < 1e-9,
            "{:?}",
            a.kappa
        );
        assert_eq!(a.confusion, [[3, 1, 0], [0, 2, 1], [0, 0, 3]]);
        assert_eq!(m.summary.conflicts, 2);
        assert!(agreement(&[]).kappa.is_none());
        // All ratings in one class: chance agreement is 1, kappa undefined.
        assert!(agreement(&[(2, 2), (2, 2)]).kappa.is_none());
    }

    #[test]
    fn output_is_sorted_and_independent_of_input_order_and_remerge_is_a_no_op() {
        let labels: Vec<PairLabel> = (0..40)
            .map(|i| {
                let t = [Some(-1), Some(0), Some(1), None][i % 4];
                lab((i % 13) as u32, t, ["ann", "bob", "cat"][i % 3], T0)
            })
            .collect();
        let mut reversed = labels.clone();
        reversed.reverse();
        let a = merge(labels.clone(), ConflictPolicy::Majority);
        let b = merge(reversed, ConflictPolicy::Majority);
        let bytes = encode_labels_file(&a.labels);
        assert_eq!(bytes, encode_labels_file(&b.labels));
        assert!(a
            .labels
            .windows(2)
            .all(|w| label_order(&w[0], &w[1]).is_lt()));
        // Merging the merged file with its inputs again gives the same bytes.
        let back = parse_labels_file(Path::new("m.json"), &bytes).unwrap();
        let mut again_in = back;
        again_in.extend(labels);
        let again = merge(again_in, ConflictPolicy::Majority);
        assert_eq!(encode_labels_file(&again.labels), bytes);
    }

    #[test]
    fn a_merged_file_merged_again_with_new_and_changed_shards_is_the_full_merge() {
        use crate::labels::files::write_labels_file_with;
        use crate::labels::format::{Record, Retraction};
        use crate::labels::shard::ShardWriter;
        let dir = tempfile::tempdir().unwrap();
        let shards = dir.path().join("labels");
        let t = |s: u32| format!("2026-01-01T00:00:{s:02}.000Z");
        let write = |who: &str, labels: &[PairLabel]| {
            let mut w = ShardWriter::create(&shards, who).unwrap();
            for l in labels {
                w.append(&Record::Label(l.clone())).unwrap();
            }
            w
        };
        // Pair 1: alice 1, bob -1 (a tie the majority drops); pair 2: alice 1, bob 1; pair 3
        // a repeat pair alice answered twice.
        let mut alice = write(
            "alice",
            &[
                lab(1, Some(1), "alice", &t(1)),
                lab(2, Some(1), "alice", &t(2)),
                lab(3, Some(0), "alice", &t(3)),
                PairLabel {
                    repeat: true,
                    ..lab(3, Some(1), "alice", &t(4))
                },
            ],
        );
        write(
            "bob",
            &[
                lab(1, Some(-1), "bob", &t(1)),
                lab(2, Some(1), "bob", &t(2)),
            ],
        );
        let merged = dir.path().join("merged.json");
        let merge_into = |inputs: &[&Path], out: &Path| {
            let m = merge_paths(inputs, ConflictPolicy::Majority).unwrap();
            write_labels_file_with(out, &m.labels, &m.set_aside).unwrap();
            m
        };
        let first = merge_into(&[&shards], &merged);
        assert_eq!(first.summary.dropped, 2);
        assert_eq!(first.set_aside.len(), 3, "two dropped, one repeat");

        // Then: cat breaks the tie on pair 1, and alice undoes her pair-2 answer and gives -1
        // in the same session, which makes pair 2 a 1:1 tie.
        let cat_dir = dir.path().join("new");
        let mut cat = ShardWriter::create(&cat_dir, "cat").unwrap();
        cat.append(&Record::Label(lab(1, Some(1), "cat", &t(5))))
            .unwrap();
        alice
            .append(&Record::Retract(Retraction {
                pair: lab(2, None, "", T0).pair,
                annotator: "alice".into(),
                time: t(6),
                repeat: None,
            }))
            .unwrap();
        alice
            .append(&Record::Label(lab(2, Some(-1), "alice", &t(7))))
            .unwrap();
        let all = merge_into(&[&shards, &cat_dir], &dir.path().join("all.json"));
        // The merged file with every shard, and with only the new one (alice's change not
        // seen then): pair 1 is 2:1 for t = 1 either way, as in the full merge.
        let again = merge_into(
            &[&merged, &shards, &cat_dir],
            &dir.path().join("again.json"),
        );
        assert_eq!(again.labels, all.labels);
        assert_eq!(again.set_aside, all.set_aside);
        assert_eq!(again.summary.self_agreement, all.summary.self_agreement);
        assert_eq!(again.summary.conflicts, all.summary.conflicts);
        assert_eq!(
            std::fs::read(dir.path().join("again.json")).unwrap(),
            std::fs::read(dir.path().join("all.json")).unwrap()
        );
        assert_eq!(again.notes.len(), 1, "{:?}", again.notes);
        assert!(
            again.notes[0].contains("1 label left out"),
            "{:?}",
            again.notes
        );
        let pair1 = |m: &Merged| -> Vec<String> {
            let id = lab(1, None, "", T0).pair;
            m.labels
                .iter()
                .filter(|l| l.pair == id)
                .map(|l| l.annotator.clone())
                .collect()
        };
        assert_eq!(pair1(&all), ["alice", "cat"]);
        let only_new = merge_into(&[&merged, &cat_dir], &dir.path().join("new.json"));
        assert_eq!(pair1(&only_new), ["alice", "cat"]);
        assert_eq!(only_new.summary.repeats, 1);
        // Merging the merged file alone changes nothing.
        let alone = merge_into(&[&merged], &dir.path().join("alone.json"));
        assert_eq!(
            (alone.labels, alone.set_aside),
            (first.labels, first.set_aside)
        );
    }

    #[test]
    fn summary_counts_by_value_kind_and_annotator() {
        let m = merge(
            vec![
                lab(1, Some(-1), "ann", T0),
                lab(2, Some(-1), "ann", T0),
                lab(3, Some(1), "bob", T0),
                lab(4, None, "bob", T0),
            ],
            ConflictPolicy::Majority,
        );
        let s = &m.summary;
        assert_eq!(s.by_value["-1"], 2);
        assert_eq!(s.by_value["0"], 0);
        assert_eq!(s.by_value["1"], 1);
        assert_eq!(s.by_kind["intra"], 3);
        assert_eq!(
            s.annotators["bob"],
            AnnotatorCounts {
                labels: 1,
                skipped: 1
            }
        );
        let table = render_summary(s);
        assert!(table.contains("labels") && table.contains("bob"), "{table}");
    }
}
