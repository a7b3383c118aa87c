//! The labeler's state and its one transition function. No I/O: `update` returns the records to
//! append as effects, and the run loop writes (and fsyncs) them before drawing the next frame.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;

use crate::labels::format::{Answer, PairLabel, PlannedPair, Record, Retraction};
use crate::tui::graphics::{ProtoKey, ProtoSlot, Setup};
use crate::tui::halfblock::{ColorMode, Picture};
use crate::tui::keys::Action;

/// The time as `update` needs it, given by the caller so tests can fake it.
#[derive(Clone, Debug)]
pub struct Clock {
    /// Monotonic milliseconds since any fixed start.
    pub ms: u64,
    /// Wall-clock UTC, RFC 3339 (`format::now_utc`).
    pub utc: String,
}

/// What the run loop must do after an update, in order.
// One effect per key press: boxing the record would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Effect {
    /// Append and fsync this record to the session's shard before anything else is shown.
    Append(Record),
    Quit,
}

/// A pair waiting to be shown. `previous` is the answer an undo retracted, shown in the paper's
/// colours as a reminder.
#[derive(Clone, Debug, PartialEq)]
pub struct Pending {
    pub pair: PlannedPair,
    pub previous: Option<Answer>,
}

/// One of this session's effective labels.
#[derive(Clone, Debug, PartialEq)]
pub struct Done {
    pub pair: PlannedPair,
    pub answer: Answer,
}

/// Which pair is on screen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    /// The next unlabeled pair (front of the pending queue).
    Next,
    /// Reviewing this session's label number `i` (index into `history`).
    Review(usize),
}

/// An image as the prefetcher delivers it.
#[derive(Clone, Debug)]
pub enum ImageSlot {
    Loading,
    Ready(Arc<Picture>),
    /// Unreadable, corrupt or changed since planning: the reason, shown in a placeholder.
    Failed(String),
}

/// The pair on screen and how to mark it.
#[derive(Debug, Clone, Copy)]
pub struct Shown<'a> {
    pub pair: &'a PlannedPair,
    /// An answer already given (review, or retracted by undo): drawn in the paper's colours.
    pub answer: Option<Answer>,
    pub reviewing: Option<usize>,
}

#[derive(Debug)]
pub struct State {
    pub annotator: String,
    pending: VecDeque<Pending>,
    history: Vec<Done>,
    view: View,
    /// When the pair on screen appeared (Clock::ms).
    shown_at_ms: u64,
    started_ms: u64,
    /// Plan pairs this annotator had done before this session.
    done_before: usize,
    /// Plan pairs for this annotator in all: done before + pending at start.
    pub total: usize,
    pub loupe: bool,
    pub help: bool,
    /// A one-line note for the status bar ("nothing to undo", ...).
    pub message: Option<String>,
    pub images: HashMap<String, ImageSlot>,
    /// Images that could not be shown, with why; printed at quit.
    pub bad_images: BTreeMap<String, String>,
    /// Records this session appended (labels and retractions).
    pub records_written: usize,
    pub quitting: bool,
    /// Rendering settings kept here so `render::draw` is a function of the state alone.
    pub color_mode: ColorMode,
    /// Clock::ms of the latest tick, for the rate shown on the status line.
    pub now_ms: u64,
    /// A graphics protocol for full-resolution images; None: half-blocks.
    pub graphics: Option<Setup>,
    /// Encoded protocol images (made off the main thread by `graphics::Encoder`). An image
    /// without one is drawn in half-blocks. The one impurity render inherits from
    /// ratatui-image: a kitty image marks itself transmitted the first time it is drawn.
    pub protocols: HashMap<ProtoKey, ProtoSlot>,
}

impl State {
    pub fn new(
        annotator: &str,
        pending: Vec<PlannedPair>,
        done_before: usize,
        clock: &Clock,
    ) -> Self {
        let total = done_before + pending.len();
        State {
            annotator: annotator.to_string(),
            pending: pending
                .into_iter()
                .map(|pair| Pending {
                    pair,
                    previous: None,
                })
                .collect(),
            history: Vec::new(),
            view: View::Next,
            shown_at_ms: clock.ms,
            started_ms: clock.ms,
            done_before,
            total,
            loupe: false,
            help: false,
            message: None,
            images: HashMap::new(),
            bad_images: BTreeMap::new(),
            records_written: 0,
            quitting: false,
            color_mode: ColorMode::TrueColor,
            now_ms: clock.ms,
            graphics: None,
            protocols: HashMap::new(),
        }
    }

    pub fn view(&self) -> View {
        self.view
    }

    /// This session's effective labels, oldest first.
    pub fn history(&self) -> &[Done] {
        &self.history
    }

    pub fn pending(&self) -> impl Iterator<Item = &Pending> {
        self.pending.iter()
    }

    /// Plan pairs done for this annotator, this session included.
    pub fn done(&self) -> usize {
        self.done_before + self.history.len()
    }

    /// Labels per minute this session, once there is something to measure.
    pub fn rate_per_min(&self, now_ms: u64) -> Option<f64> {
        let minutes = now_ms.saturating_sub(self.started_ms) as f64 / 60_000.0;
        (!self.history.is_empty() && minutes > 0.0).then(|| self.history.len() as f64 / minutes)
    }

    /// Minutes left at this session's rate.
    pub fn eta_min(&self, now_ms: u64) -> Option<f64> {
        let left = self.total.saturating_sub(self.done()) as f64;
        self.rate_per_min(now_ms)
            .filter(|r| *r > 0.0)
            .map(|r| left / r)
    }

    /// The pair on screen, or None when every pair is done and nothing is under review.
    pub fn shown(&self) -> Option<Shown<'_>> {
        match self.view {
            View::Next => self.pending.front().map(|p| Shown {
                pair: &p.pair,
                answer: p.previous,
                reviewing: None,
            }),
            View::Review(i) => self.history.get(i).map(|d| Shown {
                pair: &d.pair,
                answer: Some(d.answer),
                reviewing: Some(i),
            }),
        }
    }

    /// Images to have decoded: the pair on screen first, then the next `lookahead` pending pairs.
    pub fn wanted_images(&self, lookahead: usize) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        let mut add = |p: &PlannedPair| {
            for name in [&p.a.image, &p.b.image] {
                if !out.contains(name) {
                    out.push(name.clone());
                }
            }
        };
        if let Some(s) = self.shown() {
            add(s.pair);
        }
        let skip_front = usize::from(self.view == View::Next);
        for p in self.pending.iter().skip(skip_front).take(lookahead) {
            add(&p.pair);
        }
        out
    }

    /// Drops pending pairs that `done_elsewhere` says need not be shown any more (another
    /// annotator labeled them meanwhile in the same shard directory). The pair on screen and
    /// pairs brought back by undo stay. Returns how many were dropped.
    pub fn drop_pending(&mut self, done_elsewhere: impl Fn(&PlannedPair) -> bool) -> usize {
        let keep_front = self.view == View::Next;
        let before = self.pending.len();
        let mut index = 0;
        self.pending.retain(|p| {
            index += 1;
            (keep_front && index == 1) || p.previous.is_some() || !done_elsewhere(&p.pair)
        });
        let dropped = before - self.pending.len();
        self.done_before += dropped;
        dropped
    }

    /// Stores a decoded (or failed) image; failures are remembered for the quit summary.
    pub fn set_image(&mut self, name: &str, slot: ImageSlot) {
        if let ImageSlot::Failed(why) = &slot {
            self.bad_images.insert(name.to_string(), why.clone());
        }
        self.images.insert(name.to_string(), slot);
    }

    /// Drops decoded images not in `keep` (memory stays bounded on long sessions).
    pub fn retain_images(&mut self, keep: &[String]) {
        self.images.retain(|k, _| keep.contains(k));
    }

    fn label_record(&self, pair: &PlannedPair, answer: Answer, clock: &Clock) -> Record {
        Record::Label(PairLabel {
            pair: pair.id.clone(),
            kind: pair.kind,
            a: pair.a.clone(),
            b: pair.b.clone(),
            answer,
            annotator: self.annotator.clone(),
            time: clock.utc.clone(),
            shown_ms: clock.ms.saturating_sub(self.shown_at_ms),
        })
    }

    fn retraction(&self, pair: &PlannedPair, clock: &Clock) -> Record {
        Record::Retract(Retraction {
            pair: pair.id.clone(),
            annotator: self.annotator.clone(),
            time: clock.utc.clone(),
        })
    }

    fn show(&mut self, view: View, clock: &Clock) {
        self.view = view;
        self.shown_at_ms = clock.ms;
    }

    /// The one state transition. Returns what the run loop must do, in order.
    pub fn update(&mut self, action: Action, clock: &Clock) -> Vec<Effect> {
        self.message = None;
        self.now_ms = clock.ms;
        let effects = match action {
            Action::Answer(answer) => self.answer(answer, clock),
            Action::Undo => self.undo(clock),
            Action::Back => {
                let to = match self.view {
                    View::Next => self.history.len().checked_sub(1),
                    View::Review(i) => Some(i.saturating_sub(1)),
                };
                match to {
                    Some(i) => self.show(View::Review(i), clock),
                    None => self.message = Some("no labels this session yet".into()),
                }
                vec![]
            }
            Action::Forward => {
                match self.view {
                    View::Review(i) if i + 1 < self.history.len() => {
                        self.show(View::Review(i + 1), clock)
                    }
                    View::Review(_) => self.show(View::Next, clock),
                    View::Next => {}
                }
                vec![]
            }
            Action::ToggleLoupe => {
                self.loupe = !self.loupe;
                vec![]
            }
            Action::ToggleHelp => {
                self.help = !self.help;
                vec![]
            }
            Action::Quit => {
                self.quitting = true;
                vec![Effect::Quit]
            }
        };
        self.records_written += effects
            .iter()
            .filter(|e| matches!(e, Effect::Append(_)))
            .count();
        effects
    }

    fn answer(&mut self, answer: Answer, clock: &Clock) -> Vec<Effect> {
        // Any answer closes the help screen rather than labeling a pair the user could not see.
        if self.help {
            self.help = false;
            return vec![];
        }
        match self.view {
            View::Next => {
                let Some(front) = self.pending.front() else {
                    self.message = Some("all pairs are labeled: q quits".into());
                    return vec![];
                };
                let record = self.label_record(&front.pair, answer, clock);
                let done = self.pending.pop_front().expect("front exists");
                self.history.push(Done {
                    pair: done.pair,
                    answer,
                });
                self.show(View::Next, clock);
                vec![Effect::Append(record)]
            }
            View::Review(i) => {
                let old = &self.history[i];
                let effects = if old.answer == answer {
                    vec![]
                } else {
                    let pair = old.pair.clone();
                    vec![
                        Effect::Append(self.retraction(&pair, clock)),
                        Effect::Append(self.label_record(&pair, answer, clock)),
                    ]
                };
                self.history[i].answer = answer;
                let next = if i + 1 < self.history.len() {
                    View::Review(i + 1)
                } else {
                    View::Next
                };
                self.show(next, clock);
                effects
            }
        }
    }

    fn undo(&mut self, clock: &Clock) -> Vec<Effect> {
        let Some(last) = self.history.pop() else {
            self.message = Some("nothing to undo this session".into());
            return vec![];
        };
        let record = self.retraction(&last.pair, clock);
        self.pending.push_front(Pending {
            pair: last.pair,
            previous: Some(last.answer),
        });
        self.show(View::Next, clock);
        vec![Effect::Append(record)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::Ordinal;
    use crate::tui::resume::tests::pair;

    fn at(ms: u64) -> Clock {
        Clock {
            ms,
            utc: format!("2026-12-13T06:00:00.{:03}Z", ms % 1000),
        }
    }

    const A: Action = Action::Answer(Answer::Ordinal(Ordinal::AMore));
    const B: Action = Action::Answer(Answer::Ordinal(Ordinal::BMore));
    const EQ: Action = Action::Answer(Answer::Ordinal(Ordinal::Equal));

    fn state(n: u32) -> State {
        State::new("me", (0..n).map(|i| pair(i, false)).collect(), 2, &at(0))
    }

    fn appended(effects: &[Effect]) -> Vec<&Record> {
        effects
            .iter()
            .filter_map(|e| match e {
                Effect::Append(r) => Some(r),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn answering_appends_a_label_with_shown_ms_and_advances() {
        let mut s = state(3);
        let first = s.shown().unwrap().pair.id.clone();
        let fx = s.update(B, &at(1500));
        let recs = appended(&fx);
        assert_eq!(recs.len(), 1);
        let Record::Label(l) = recs[0] else {
            panic!("expected a label")
        };
        assert_eq!(l.pair, first);
        assert_eq!(l.answer, Answer::Ordinal(Ordinal::BMore));
        assert_eq!(l.shown_ms, 1500);
        assert_eq!(l.annotator, "me");
        assert_eq!(l.time, "2026-12-13T06:00:00.500Z");
        assert_ne!(s.shown().unwrap().pair.id, first);
        assert_eq!(s.done(), 3);
        assert_eq!(s.total, 5);
        // The second pair's shown_ms counts from when it appeared.
        let fx = s.update(Action::Answer(Answer::Skip), &at(1700));
        let Record::Label(l) = appended(&fx)[0] else {
            panic!()
        };
        assert_eq!(l.shown_ms, 200);
        assert_eq!(l.answer, Answer::Skip);
        assert_eq!(s.records_written, 2);
    }

    #[test]
    fn undo_is_repeatable_and_brings_pairs_back_with_their_old_answer() {
        let mut s = state(3);
        let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
        s.update(A, &at(10));
        s.update(EQ, &at(20));
        let fx = s.update(Action::Undo, &at(30));
        assert!(matches!(appended(&fx)[..], [Record::Retract(r)] if r.pair == ids[1]));
        let shown = s.shown().unwrap();
        assert_eq!(shown.pair.id, ids[1]);
        assert_eq!(shown.answer, Some(Answer::Ordinal(Ordinal::Equal)));
        let fx = s.update(Action::Undo, &at(40));
        assert!(matches!(appended(&fx)[..], [Record::Retract(r)] if r.pair == ids[0]));
        assert_eq!(s.shown().unwrap().pair.id, ids[0]);
        assert_eq!(s.done(), 2);
        // Nothing left to undo: no record, a message.
        assert!(s.update(Action::Undo, &at(50)).is_empty());
        assert!(s.message.is_some());
        // Labeling again goes through the original order.
        s.update(B, &at(60));
        assert_eq!(s.shown().unwrap().pair.id, ids[1]);
        assert_eq!(
            s.shown().unwrap().answer,
            Some(Answer::Ordinal(Ordinal::Equal))
        );
    }

    #[test]
    fn back_and_forward_review_and_relabel_with_a_retraction() {
        let mut s = state(3);
        let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
        s.update(A, &at(10));
        s.update(B, &at(20));
        assert!(s.update(Action::Back, &at(30)).is_empty());
        assert_eq!(s.view(), View::Review(1));
        s.update(Action::Back, &at(31));
        s.update(Action::Back, &at(32)); // clamps at the first
        assert_eq!(s.view(), View::Review(0));
        let shown = s.shown().unwrap();
        assert_eq!(shown.pair.id, ids[0]);
        assert_eq!(shown.answer, Some(Answer::Ordinal(Ordinal::AMore)));
        // The same answer again writes nothing and moves on.
        assert!(s.update(A, &at(40)).is_empty());
        assert_eq!(s.view(), View::Review(1));
        // A different answer: retraction then the new label, and the history follows.
        let fx = s.update(EQ, &at(50));
        let recs = appended(&fx);
        assert!(matches!(recs[0], Record::Retract(r) if r.pair == ids[1]));
        assert!(
            matches!(recs[1], Record::Label(l) if l.pair == ids[1] && l.answer == Answer::Ordinal(Ordinal::Equal))
        );
        assert_eq!(s.history()[1].answer, Answer::Ordinal(Ordinal::Equal));
        assert_eq!(s.view(), View::Next);
        assert_eq!(s.shown().unwrap().pair.id, ids[2]);
        assert_eq!(s.done(), 4, "re-labeling does not count twice");
        // Forward from review returns to the next new pair.
        s.update(Action::Back, &at(60));
        s.update(Action::Forward, &at(61));
        assert_eq!(s.view(), View::Next);
        assert_eq!(s.shown().unwrap().pair.id, ids[2]);
    }

    #[test]
    fn undo_while_reviewing_retracts_the_latest_label() {
        let mut s = state(3);
        let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
        s.update(A, &at(10));
        s.update(B, &at(20));
        s.update(Action::Back, &at(30));
        s.update(Action::Back, &at(31));
        let fx = s.update(Action::Undo, &at(40));
        assert!(matches!(appended(&fx)[..], [Record::Retract(r)] if r.pair == ids[1]));
        assert_eq!(s.view(), View::Next);
        assert_eq!(s.shown().unwrap().pair.id, ids[1]);
    }

    #[test]
    fn finishing_help_and_quit() {
        let mut s = state(1);
        s.update(Action::ToggleHelp, &at(1));
        // An answer key while help is open only closes help.
        assert!(s.update(A, &at(2)).is_empty());
        assert!(!s.help);
        s.update(A, &at(3));
        assert!(s.shown().is_none());
        assert!(s.update(B, &at(4)).is_empty());
        assert_eq!(s.update(Action::Quit, &at(5)), vec![Effect::Quit]);
        assert!(s.quitting);
    }

    #[test]
    fn pairs_labeled_elsewhere_are_dropped_but_not_the_one_on_screen() {
        let mut s = state(4);
        let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
        let all = |_: &PlannedPair| true;
        assert_eq!(s.drop_pending(all), 3);
        assert_eq!(s.shown().unwrap().pair.id, ids[0]);
        assert_eq!(s.done(), 5);
        assert_eq!(s.total, 6);
    }

    #[test]
    fn rate_eta_and_wanted_images() {
        let mut s = state(4);
        assert_eq!(s.rate_per_min(1000), None);
        s.update(A, &at(30_000));
        s.update(A, &at(60_000));
        assert_eq!(s.rate_per_min(60_000), Some(2.0));
        assert_eq!(s.eta_min(60_000), Some(1.0));
        assert_eq!(s.wanted_images(1), vec!["img2.png", "img3.png"]);
        s.set_image("img2.png", ImageSlot::Failed("corrupt".into()));
        s.retain_images(&["img3.png".to_string()]);
        assert!(s.images.is_empty());
        assert_eq!(s.bad_images["img2.png"], "corrupt");
    }
}
