//! The lead's view of a labeling effort: each annotator's pace from `shown_ms` and `time`, and
//! progress against a plan. Pure: labels in, numbers out (`wrizz stats` prints them).
//!
//! - An *answer* is any effective label: an ordinal label, a skip or a repeat answer. Each one
//!   is a pair an annotator looked at, so every answer counts for timing.
//! - *Seconds per label*: median and p90 of `shown_ms` over an annotator's answers.
//! - *Labels per hour*: answers per hour of active labeling. An annotator's answers, sorted by
//!   `time`, form sessions; a pause of more than `IDLE_GAP_MS` between one answer and the
//!   moment the next pair was shown (its `time` minus its `shown_ms`) starts a new session. A
//!   session lasts from its first pair being shown to its last answer, so the time between
//!   pairs (loading, thinking after the key) counts, and lunch does not.
//! - The team's rate is the sum of the annotators' rates: the pace if all of them label at once.
//! - Answers without a parseable `time` (imported from CSV) are not timed.

use serde::Serialize;
use std::collections::{BTreeMap, HashMap, HashSet};

use super::format::{Answer, PairLabel, PlannedPair};

/// A pause longer than this between two answers ends a session.
pub const IDLE_GAP_MS: i64 = 5 * 60 * 1000;

/// Median and 90th percentile of seconds per answer; None without timed answers.
#[derive(Serialize, Clone, Copy, Debug, PartialEq, Default)]
pub struct Timing {
    pub median: Option<f64>,
    pub p90: Option<f64>,
}

/// One annotator's pace (or the team's, summed).
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct Pace {
    /// Timed answers.
    pub answers: usize,
    pub seconds_per_label: Timing,
    /// Hours spent in sessions (see the module doc).
    pub active_hours: f64,
    /// Answers per active hour; None without active time.
    pub labels_per_hour: Option<f64>,
}

/// Everyone's pace.
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct TeamPace {
    /// Over all timed answers; `labels_per_hour` is the sum of the annotators' rates.
    pub team: Pace,
    pub annotators: BTreeMap<String, Pace>,
    /// Answers not timed: no parseable time (a CSV import), or no time on screen (automatic
    /// labels, written with `shown_ms` 0, which no person answers in).
    pub untimed: usize,
}

/// Progress of the whole team against a plan.
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct Progress {
    /// Planned pairs with at least one ordinal label.
    pub done: usize,
    pub total: usize,
    /// Planned pairs answered, but only with "can't tell".
    pub skipped: usize,
    /// Planned pairs nobody has answered yet.
    pub remaining: usize,
    /// Overlap pairs answered by one annotator, waiting for a second.
    pub overlap_waiting: usize,
    /// Repeat pairs an annotator answered once and has still to answer again.
    pub repeats_waiting: usize,
    /// Answers still to give: remaining pairs (two for an overlap pair, one more for a repeat
    /// pair), second annotators of overlap pairs and second answers of repeat pairs.
    pub answers_left: usize,
    /// Pairs labeled that the plan does not have (another plan's labels among the inputs).
    pub not_in_plan: usize,
    /// `answers_left` at the team's rate, in hours; None without a rate.
    pub eta_hours: Option<f64>,
}

/// One annotator's share of a plan.
#[derive(Serialize, Clone, Debug, PartialEq, Default)]
pub struct AnnotatorProgress {
    /// Planned pairs this annotator labeled (ordinal, first answers).
    pub done: usize,
    pub total: usize,
    /// Planned pairs this annotator only skipped.
    pub skipped: usize,
}

/// Milliseconds since the epoch of an RFC 3339 time.
fn epoch_ms(time: &str) -> Option<i64> {
    let t =
        time::OffsetDateTime::parse(time, &time::format_description::well_known::Rfc3339).ok()?;
    i64::try_from(t.unix_timestamp_nanos() / 1_000_000).ok()
}

/// The q-quantile of sorted values, interpolating between the two nearest ranks.
fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    let last = sorted.len().checked_sub(1)?;
    let pos = q * last as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64))
}

fn timing(seconds: &mut [f64]) -> Timing {
    seconds.sort_by(f64::total_cmp);
    Timing {
        median: quantile(seconds, 0.5),
        p90: quantile(seconds, 0.9),
    }
}

// The same label read twice (a shard and a merged file holding it) counts once.
fn distinct<'a>(labels: &[&'a PairLabel]) -> Vec<&'a PairLabel> {
    let mut seen = HashSet::new();
    labels
        .iter()
        .copied()
        .filter(|l| seen.insert((&l.pair, &l.annotator, l.repeat, &l.time, l.answer)))
        .collect()
}

/// (shown, answered) in ms since the epoch, sorted by answer: one annotator's answers.
fn pace_of(mut spans: Vec<(i64, i64)>, seconds: &mut [f64]) -> Pace {
    spans.sort_by_key(|s| s.1);
    let mut active_ms: i64 = 0;
    let mut session: Option<(i64, i64)> = None;
    for (shown, answered) in spans {
        session = match session {
            Some((start, end)) if shown - end <= IDLE_GAP_MS => Some((start, answered.max(end))),
            Some((start, end)) => {
                active_ms += end - start;
                Some((shown, answered))
            }
            None => Some((shown, answered)),
        };
    }
    if let Some((start, end)) = session {
        active_ms += end - start;
    }
    let active_hours = active_ms.max(0) as f64 / 3_600_000.0;
    Pace {
        answers: seconds.len(),
        seconds_per_label: timing(seconds),
        active_hours,
        labels_per_hour: (active_hours > 0.0).then(|| seconds.len() as f64 / active_hours),
    }
}

/// An annotator's answers as (shown, answered) epoch-ms spans, and their seconds on screen.
type AnswerTimes = (Vec<(i64, i64)>, Vec<f64>);

/// Each annotator's pace and the team's, from effective labels of any sources.
pub fn team_pace(labels: &[&PairLabel]) -> TeamPace {
    let mut per: BTreeMap<&str, AnswerTimes> = BTreeMap::new();
    let mut untimed = 0;
    for l in distinct(labels) {
        let Some(answered) = epoch_ms(&l.time).filter(|_| l.shown_ms > 0) else {
            untimed += 1;
            continue;
        };
        let shown = answered - l.shown_ms.min(i64::MAX as u64) as i64;
        let (spans, seconds) = per.entry(&l.annotator).or_default();
        spans.push((shown, answered));
        seconds.push(l.shown_ms as f64 / 1000.0);
    }
    let mut all_seconds: Vec<f64> = per.values().flat_map(|p| p.1.iter().copied()).collect();
    let annotators: BTreeMap<String, Pace> = per
        .into_iter()
        .map(|(who, (spans, mut seconds))| (who.to_string(), pace_of(spans, &mut seconds)))
        .collect();
    let rates: Vec<f64> = annotators
        .values()
        .filter_map(|p| p.labels_per_hour)
        .collect();
    let team = Pace {
        answers: all_seconds.len(),
        seconds_per_label: timing(&mut all_seconds),
        // An empty f64 sum is -0.0, which JSON would print as such; adding 0.0 makes it 0.
        active_hours: annotators.values().map(|p| p.active_hours).sum::<f64>() + 0.0,
        labels_per_hour: (!rates.is_empty()).then(|| rates.iter().sum()),
    };
    TeamPace {
        team,
        annotators,
        untimed,
    }
}

#[derive(Default)]
struct PairAnswers<'a> {
    ordinal: HashSet<&'a str>,
    skipped: HashSet<&'a str>,
    repeated: HashSet<&'a str>,
}

/// The team's and each annotator's progress against the plan's pairs; `rate` (answers per
/// hour, the team's) gives the ETA.
pub fn progress(
    plan: &[PlannedPair],
    labels: &[&PairLabel],
    rate: Option<f64>,
) -> (Progress, BTreeMap<String, AnnotatorProgress>) {
    let planned: HashMap<&str, &PlannedPair> = plan.iter().map(|p| (p.id.0.as_str(), p)).collect();
    let mut by_pair: HashMap<&str, PairAnswers> = HashMap::new();
    let mut strangers: HashSet<&str> = HashSet::new();
    for l in labels {
        if !planned.contains_key(l.pair.0.as_str()) {
            strangers.insert(&l.pair.0);
            continue;
        }
        let a = by_pair.entry(&l.pair.0).or_default();
        let who = l.annotator.as_str();
        match (l.repeat, l.answer) {
            (true, _) => a.repeated.insert(who),
            (false, Answer::Skip) => a.skipped.insert(who),
            (false, Answer::Ordinal(_)) => a.ordinal.insert(who),
        };
    }
    let total = planned.len();
    let mut p = Progress {
        total,
        not_in_plan: strangers.len(),
        ..Progress::default()
    };
    let mut per: BTreeMap<String, AnnotatorProgress> = BTreeMap::new();
    let empty = PairAnswers::default();
    for pair in planned.values() {
        let a = by_pair.get(pair.id.0.as_str()).unwrap_or(&empty);
        let answered: HashSet<&str> = a.ordinal.union(&a.skipped).copied().collect();
        if !a.ordinal.is_empty() {
            p.done += 1;
        } else if !answered.is_empty() {
            p.skipped += 1;
        } else {
            p.remaining += 1;
        }
        let needed = if pair.overlap { 2 } else { 1 };
        let firsts_left = needed - answered.len().min(needed);
        if pair.overlap && answered.len() == 1 {
            p.overlap_waiting += 1;
        }
        let mut left = firsts_left;
        if pair.repeat {
            let waiting = answered.difference(&a.repeated).count();
            p.repeats_waiting += waiting;
            left += waiting + firsts_left;
        }
        p.answers_left += left;
        for who in &answered {
            let e = per.entry(who.to_string()).or_insert(AnnotatorProgress {
                total,
                ..AnnotatorProgress::default()
            });
            if a.ordinal.contains(who) {
                e.done += 1;
            } else {
                e.skipped += 1;
            }
        }
    }
    p.eta_hours = rate.filter(|r| *r > 0.0).map(|r| p.answers_left as f64 / r);
    (p, per)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::{Endpoint, Ordinal, PairKind};

    fn planned(x: u32, overlap: bool, repeat: bool) -> PlannedPair {
        let ep = |x: u32| Endpoint {
            image: "a.png".into(),
            x,
            y: 1,
            w: 100,
            h: 10,
            fp: "sha256:00".into(),
        };
        let mut p = PlannedPair::new(PairKind::Intra, ep(x), ep(99));
        p.overlap = overlap;
        p.repeat = repeat;
        p
    }

    fn answer(p: &PlannedPair, who: &str, t: Option<i8>, time: &str, ms: u64) -> PairLabel {
        PairLabel {
            pair: p.id.clone(),
            kind: p.kind,
            a: p.a.clone(),
            b: p.b.clone(),
            answer: t.map_or(Answer::Skip, |t| {
                Answer::Ordinal(Ordinal::from_t(t).unwrap())
            }),
            annotator: who.into(),
            time: time.into(),
            shown_ms: ms,
            repeat: false,
        }
    }

    #[test]
    fn quantiles_interpolate_between_ranks() {
        assert_eq!(quantile(&[], 0.5), None);
        assert_eq!(quantile(&[3.0], 0.9), Some(3.0));
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.5), Some(2.5));
        let ten: Vec<f64> = (1..=11).map(f64::from).collect();
        assert_eq!(quantile(&ten, 0.9), Some(10.0));
    }

    #[test]
    fn pace_counts_sessions_and_skips_idle_time() {
        let p = planned(1, false, false);
        // ann: three answers a minute apart (2 s on screen each), then an hour's break, then one
        // more: sessions of 2 min + 2 s and of 2 s. An import without time is not timed.
        let labels = [
            answer(&p, "ann", Some(1), "2026-01-01T10:00:00Z", 2000),
            answer(&p, "ann", Some(1), "2026-01-01T10:01:00Z", 2000),
            answer(&p, "ann", None, "2026-01-01T10:02:00Z", 2000),
            answer(&p, "ann", Some(0), "2026-01-01T11:02:00Z", 2000),
            answer(&p, "bob", Some(0), "2026-01-01T10:00:00Z", 4000),
            answer(&p, "imp", Some(0), "", 0),
            answer(&p, "auto:ycor", Some(0), "1970-01-01T00:00:00Z", 0),
        ];
        let refs: Vec<&PairLabel> = labels.iter().chain(&labels[..1]).collect();
        let team = team_pace(&refs);
        let ann = &team.annotators["ann"];
        assert_eq!(ann.answers, 4, "the label read twice counts once");
        let hours = (122.0 + 2.0) / 3600.0;
        assert!(
            (ann.active_hours - hours).abs() < 1e-9,
            "{}",
            ann.active_hours
        );
        assert!((ann.labels_per_hour.unwrap() - 4.0 / hours).abs() < 1e-6);
        assert_eq!(ann.seconds_per_label.median, Some(2.0));
        let bob = &team.annotators["bob"];
        assert!((bob.labels_per_hour.unwrap() - 900.0).abs() < 1e-6);
        assert_eq!(team.untimed, 2, "the import and the automatic label");
        assert!(!team.annotators.contains_key("imp"));
        assert!(!team.annotators.contains_key("auto:ycor"));
        let sum = ann.labels_per_hour.unwrap() + 900.0;
        assert!((team.team.labels_per_hour.unwrap() - sum).abs() < 1e-6);
        assert_eq!(team.team.answers, 5);
        assert_eq!(team.team.seconds_per_label.median, Some(2.0));
        assert!((team.team.seconds_per_label.p90.unwrap() - 3.2).abs() < 1e-9);
        assert_eq!(team_pace(&[]).team.labels_per_hour, None);
    }

    #[test]
    fn progress_counts_done_skipped_and_what_is_left() {
        let plan = [
            planned(1, false, false), // ann labels
            planned(2, false, false), // bob skips
            planned(3, true, false),  // overlap: ann only
            planned(4, false, true),  // repeat: ann once, bob once and again
            planned(5, true, true),   // overlap + repeat, untouched: 2 firsts + 2 repeats
            planned(6, false, false), // untouched
        ];
        let t = "2026-01-01T10:00:00Z";
        let mut again = answer(&plan[3], "bob", Some(1), t, 1);
        again.repeat = true;
        let stranger = answer(&planned(7, false, false), "ann", Some(1), t, 1);
        let labels = [
            answer(&plan[0], "ann", Some(1), t, 1),
            answer(&plan[1], "bob", None, t, 1),
            answer(&plan[2], "ann", Some(0), t, 1),
            answer(&plan[3], "ann", Some(-1), t, 1),
            answer(&plan[3], "bob", Some(1), t, 1),
            again,
            stranger,
        ];
        let refs: Vec<&PairLabel> = labels.iter().collect();
        let (p, per) = progress(&plan, &refs, Some(10.0));
        assert_eq!((p.done, p.skipped, p.remaining, p.total), (3, 1, 2, 6));
        assert_eq!((p.overlap_waiting, p.repeats_waiting), (1, 1));
        // pair 3: 1 second annotator; pair 4: ann's repeat; pair 5: 4; pair 6: 1.
        assert_eq!(p.answers_left, 7);
        assert_eq!(p.not_in_plan, 1);
        assert!((p.eta_hours.unwrap() - 0.7).abs() < 1e-9);
        assert_eq!(
            per["ann"],
            AnnotatorProgress {
                done: 3,
                total: 6,
                skipped: 0
            }
        );
        assert_eq!((per["bob"].done, per["bob"].skipped), (1, 1));
        assert_eq!(progress(&plan, &refs, None).0.eta_hours, None);
    }
}
