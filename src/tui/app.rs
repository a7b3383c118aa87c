//! The labeler's state and its one transition function. Every change comes in as an [`Event`]
//! (a key's action, an image decoded, a picture encoded, the shards re-read, a tick) through
//! `State::update`. No I/O: `update` returns the records to append as effects, and the run loop
//! writes (and fsyncs) them before drawing the next frame.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::Arc;

use crate::labels::format::{Answer, PairId, PairLabel, PlannedPair, Record, Retraction};
use crate::tui::claims::ClaimOutcome;
use crate::tui::graphics::detect::Setup;
use crate::tui::graphics::encode::ProtoSlot;
use crate::tui::graphics::markers::ProtoKey;
use crate::tui::halfblock::{ColorMode, Picture};
use crate::tui::keys::Action;
use crate::tui::resume::{is_done_for, labeled_by};

/// Pairs decoded (and pictures encoded) ahead of the one on screen.
pub const LOOKAHEAD: usize = 4;

/// Smallest usable terminal, in cells (`screen` lays out in it; smaller shows only a notice).
pub const MIN_WIDTH: u16 = 60;
pub const MIN_HEIGHT: u16 = 16;

/// Whether a terminal of `width` x `height` cells is too small to show a pair.
pub fn too_small(width: u16, height: u16) -> bool {
    width < MIN_WIDTH || height < MIN_HEIGHT
}

/// The least time a pair is in full view (shown, both pictures decoded) before an answer counts.
/// Nobody judges a pair faster; keys that come quicker were typed ahead, held down and
/// repeating, or bunched up by a stalled connection, and would label pairs unseen.
pub const MIN_VIEW_MS: u64 = 150;

/// The time as `update` needs it, given by the caller so tests can fake it.
#[derive(Clone, Debug)]
pub struct Clock {
    /// Monotonic milliseconds since any fixed start.
    pub ms: u64,
    /// Wall-clock UTC, RFC 3339 (`format::now_utc`).
    pub utc: String,
}

/// Everything that changes the state.
#[derive(Debug)]
pub enum Event {
    /// A key's action.
    Key(Action),
    /// The prefetcher decoded (or failed to decode) an image.
    ImageReady(String, ImageSlot),
    /// The encoder made a protocol picture (or gave up on it).
    PictureEncoded(ProtoKey, ProtoSlot),
    /// The protocol pictures the screen wants now (`screen::protocol_wants`); others are dropped.
    PicturesWanted(Vec<ProtoKey>),
    /// Every shard of the directory, re-read: pairs other sessions labeled meanwhile leave the
    /// queue.
    ShardsRefreshed(Vec<Vec<Record>>),
    /// Time passes (the rate and ETA on the status line).
    Tick,
    /// What claiming the pair `State::to_claim` named found (team hand-out, `claims`).
    Claimed(PairId, ClaimOutcome),
    /// The terminal's size in cells, before each draw.
    Resized(u16, u16),
}

impl From<Action> for Event {
    fn from(action: Action) -> Self {
        Event::Key(action)
    }
}

/// What the run loop must do after an update, in order.
// One effect per key press: boxing the record would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum Effect {
    /// Append and fsync this record to the session's shard before anything else is shown.
    Append(Record),
    /// The label of the pair with this claim key is appended: its claim becomes a done marker.
    FinishClaim(String),
    /// An undo brought the pair with this claim key back: claim it again.
    ReopenClaim(String),
    Quit,
}

/// A pair waiting to be shown. `previous` is the answer an undo retracted, shown in the paper's
/// colours as a reminder.
#[derive(Clone, Debug, PartialEq)]
pub struct Pending {
    pub pair: PlannedPair,
    pub previous: Option<Answer>,
    /// This session holds the pair's claim (always true without claims).
    pub claimed: bool,
    /// The second showing of a repeat pair (self-agreement): its label says `repeat: true`.
    pub repeat: bool,
    /// For a second showing queued this session: after how many of this session's labels it
    /// is due (`State::place_repeats` keeps it there).
    pub due: Option<usize>,
}

impl Pending {
    fn new(pair: PlannedPair, repeat: bool) -> Self {
        Pending {
            pair,
            previous: None,
            claimed: false,
            repeat,
            due: None,
        }
    }
}

/// One of this session's effective labels.
#[derive(Clone, Debug, PartialEq)]
pub struct Done {
    pub pair: PlannedPair,
    pub answer: Answer,
    /// A repeat answer: not a new pair done.
    pub repeat: bool,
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
    /// Pairs another live session holds: tried again by `retry_held`.
    held_elsewhere: Vec<Pending>,
    /// Whether pairs are claimed before they are shown (the run loop's sessions; tests may
    /// leave it off).
    claims: bool,
    /// Whether an answer waits for the pair's pictures (always, but in logic tests).
    answers_need_pictures: bool,
    history: Vec<Done>,
    view: View,
    /// When the pair on screen appeared (Clock::ms).
    shown_at_ms: u64,
    /// When the pair on screen came into full view: shown, and its pictures decoded.
    visible_at_ms: u64,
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
    /// Bumped by every update that changes what is drawn.
    revision: u64,
    /// The terminal's size in cells, once the run loop told it (`Event::Resized`).
    screen: Option<(u16, u16)>,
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
                .map(|pair| Pending::new(pair, false))
                .collect(),
            held_elsewhere: Vec::new(),
            claims: false,
            answers_need_pictures: true,
            history: Vec::new(),
            view: View::Next,
            shown_at_ms: clock.ms,
            visible_at_ms: clock.ms,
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
            revision: 0,
            screen: None,
        }
    }

    /// The same state, taking answers before the pair's images arrive and however soon after
    /// it appears (`MIN_VIEW_MS`): for tests and benches of the logic alone, which feed no
    /// images and no real time. A labeling session never does this.
    pub fn answering_unseen(mut self) -> Self {
        self.answers_need_pictures = false;
        self
    }

    /// The same state, drawn in `color_mode` and with `graphics` (set up before the first frame).
    pub fn drawn_with(mut self, color_mode: ColorMode, graphics: Option<Setup>) -> Self {
        self.color_mode = color_mode;
        self.graphics = graphics;
        self
    }

    /// Changes whenever an update changed what is drawn: the run loop redraws then.
    pub fn revision(&self) -> u64 {
        self.revision
    }

    /// A decoded image, if `name` is decoded.
    pub fn picture(&self, name: &str) -> Option<Arc<Picture>> {
        match self.images.get(name) {
            Some(ImageSlot::Ready(p)) => Some(Arc::clone(p)),
            _ => None,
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

    /// Plan pairs done for this annotator, this session included (repeat answers are not
    /// new pairs).
    pub fn done(&self) -> usize {
        self.done_before + self.new_labels()
    }

    /// This session's labels of pairs new to this annotator.
    pub fn new_labels(&self) -> usize {
        self.history.iter().filter(|d| !d.repeat).count()
    }

    /// New pairs labeled per minute this session, once there is something to measure.
    pub fn rate_per_min(&self, now_ms: u64) -> Option<f64> {
        let minutes = now_ms.saturating_sub(self.started_ms) as f64 / 60_000.0;
        let labels = self.new_labels();
        (labels > 0 && minutes > 0.0).then(|| labels as f64 / minutes)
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
            View::Next => self.front().map(|p| Shown {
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

    /// The first image of the pair on screen that failed to load (corrupt, missing, changed
    /// since planning), if any: failed now, or failed before and not shown since (a reviewed
    /// pair's image is decoded again, and until then only its earlier failure is known).
    fn unshowable_image(&self) -> Option<String> {
        let shown = self.shown()?;
        [&shown.pair.a.image, &shown.pair.b.image]
            .into_iter()
            .find(|name| match self.images.get(name.as_str()) {
                Some(ImageSlot::Failed(_)) => true,
                Some(ImageSlot::Ready(_)) => false,
                None => self.bad_images.contains_key(name.as_str()),
            })
            .cloned()
    }

    /// The first image of the pair on screen not decoded yet (nor known to have failed).
    fn loading_image(&self) -> Option<String> {
        let shown = self.shown()?;
        [&shown.pair.a.image, &shown.pair.b.image]
            .into_iter()
            .find(|name| {
                !self.images.contains_key(name.as_str())
                    && !self.bad_images.contains_key(name.as_str())
            })
            .cloned()
    }

    /// The front pending pair once it may be shown: claimed, or claims are off.
    fn front(&self) -> Option<&Pending> {
        self.pending.front().filter(|p| p.claimed || !self.claims)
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
        let skip_front = usize::from(self.view == View::Next && self.front().is_some());
        for p in self.pending.iter().skip(skip_front).take(lookahead) {
            add(&p.pair);
        }
        out
    }

    /// What an answer key says when no pair is on screen.
    fn nothing_to_answer_note(&self) -> String {
        match self.held_elsewhere.len() {
            0 => "all pairs are labeled: q quits".into(),
            1 => "1 pair is held by another session: wait, or q quits".into(),
            n => format!("{n} pairs are held by other sessions: wait, or q quits"),
        }
    }

    /// Keeps that note true as held pairs are labeled elsewhere or come back: a count of held
    /// pairs left on the status line after they are gone would have the annotator wait for
    /// nothing.
    pub(super) fn refresh_held_note(&mut self) {
        let said = [
            "all pairs are labeled",
            "1 pair is held by another session",
            "pairs are held by other sessions",
        ];
        if self
            .message
            .as_deref()
            .is_some_and(|m| said.iter().any(|s| m.contains(s)))
        {
            // Pending but not yet claimed is neither held nor done: the next claim shows it.
            let waiting = self.held_elsewhere.is_empty() && !self.pending.is_empty();
            self.message =
                (self.front().is_none() && !waiting).then(|| self.nothing_to_answer_note());
        }
    }

    /// Drops pending pairs that `done_elsewhere` says need not be shown any more (another
    /// annotator labeled them meanwhile in the same shard directory). The pair on screen and
    /// pairs brought back by undo stay, and so do repeats (this annotator's own second
    /// showings). Returns how many were dropped.
    pub fn drop_pending(&mut self, done_elsewhere: impl Fn(&PlannedPair) -> bool) -> usize {
        let keep_front = self.view == View::Next;
        let before = self.pending.len() + self.held_elsewhere.len();
        let mut index = 0;
        self.pending.retain(|p| {
            index += 1;
            (keep_front && index == 1)
                || p.previous.is_some()
                || p.repeat
                || !done_elsewhere(&p.pair)
        });
        self.held_elsewhere
            .retain(|p| p.repeat || !done_elsewhere(&p.pair));
        let dropped = before - self.pending.len() - self.held_elsewhere.len();
        self.done_before += dropped;
        self.refresh_held_note();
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

    fn label_record(
        &self,
        pair: &PlannedPair,
        answer: Answer,
        repeat: bool,
        clock: &Clock,
    ) -> Record {
        Record::Label(PairLabel {
            pair: pair.id.clone(),
            kind: pair.kind,
            a: pair.a.clone(),
            b: pair.b.clone(),
            answer,
            annotator: self.annotator.clone(),
            time: clock.utc.clone(),
            shown_ms: clock.ms.saturating_sub(self.shown_at_ms),
            repeat,
        })
    }

    /// Withdraws this annotator's latest first answer to `pair`, or with `repeat` its latest
    /// repeat answer: always named, so re-labeling a first answer never withdraws the repeat.
    fn retraction(&self, pair: &PlannedPair, repeat: bool, clock: &Clock) -> Record {
        Record::Retract(Retraction {
            pair: pair.id.clone(),
            annotator: self.annotator.clone(),
            time: clock.utc.clone(),
            repeat: Some(repeat),
        })
    }

    fn show(&mut self, view: View, clock: &Clock) {
        self.view = view;
        self.shown_at_ms = clock.ms;
        self.visible_at_ms = clock.ms;
    }

    /// The one state transition. Returns what the run loop must do, in order.
    pub fn update(&mut self, event: impl Into<Event>, clock: &Clock) -> Vec<Effect> {
        let changed = match event.into() {
            Event::Key(action) => {
                let effects = self.key(action, clock);
                self.retain_images(&self.wanted_images(LOOKAHEAD));
                self.revision += 1;
                return effects;
            }
            Event::ImageReady(name, slot) => {
                let wanted = self.wanted_images(LOOKAHEAD).contains(&name);
                if wanted {
                    let was_loading = self.loading_image().is_some();
                    self.set_image(&name, slot);
                    if was_loading && self.loading_image().is_none() {
                        self.visible_at_ms = clock.ms;
                    }
                }
                wanted
            }
            Event::PictureEncoded(key, slot) => {
                self.protocols.insert(key, slot);
                true
            }
            Event::PicturesWanted(wanted) => {
                let before = self.protocols.len();
                self.protocols.retain(|k, _| wanted.contains(k));
                self.protocols.len() != before
            }
            Event::ShardsRefreshed(records) => {
                let by = labeled_by(&records);
                let annotator = self.annotator.clone();
                let dropped = self.drop_pending(|p| is_done_for(&by, p, &annotator));
                self.retain_images(&self.wanted_images(LOOKAHEAD));
                dropped > 0
            }
            Event::Tick => {
                self.now_ms = clock.ms;
                false
            }
            Event::Claimed(id, outcome) => self.claimed(id, outcome, clock),
            Event::Resized(w, h) => self.screen.replace((w, h)) != Some((w, h)),
        };
        if changed {
            self.revision += 1;
        }
        vec![]
    }

    fn key(&mut self, action: Action, clock: &Clock) -> Vec<Effect> {
        // A terminal too small shows no pair, only a notice: no key may act on what is unseen.
        if self.screen.is_some_and(|(w, h)| too_small(w, h)) && action != Action::Quit {
            return vec![];
        }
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
        // A pair with an image that cannot be shown cannot be judged: only a skip labels it.
        if let (Answer::Ordinal(_), Some(bad)) = (answer, self.unshowable_image()) {
            self.message = Some(format!("{bad} cannot be shown: x skips this pair"));
            return vec![];
        }
        // Nor can a pair still loading: a key typed ahead (or a key repeat) would label it
        // unseen.
        if self.answers_need_pictures {
            if let (Answer::Ordinal(_), Some(name)) = (answer, self.loading_image()) {
                self.message = Some(format!(
                    "{name} is still loading: answer once both pictures are on screen"
                ));
                return vec![];
            }
            // Nor a skip or a judgement quicker than anyone looks: keys typed ahead or held.
            if clock.ms.saturating_sub(self.visible_at_ms) < MIN_VIEW_MS {
                self.message = Some(format!(
                    "key not taken: on screen under {MIN_VIEW_MS} ms (typed ahead? held down?)"
                ));
                return vec![];
            }
        }
        match self.view {
            View::Next => {
                let Some(front) = self.front() else {
                    self.message = Some(self.nothing_to_answer_note());
                    return vec![];
                };
                let record = self.label_record(&front.pair, answer, front.repeat, clock);
                let done = self.pending.pop_front().expect("front exists");
                let mut effects = vec![Effect::Append(record)];
                if self.claims {
                    effects.push(Effect::FinishClaim(self.key_of(&done.pair, done.repeat)));
                }
                if done.pair.repeat && !done.repeat {
                    self.schedule_repeat(&done.pair);
                }
                self.history.push(Done {
                    pair: done.pair,
                    answer,
                    repeat: done.repeat,
                });
                self.place_repeats();
                self.show(View::Next, clock);
                effects
            }
            View::Review(i) => {
                let old = &self.history[i];
                if old.answer == answer {
                    // Nothing to write: on to the next label under review.
                    let next = if i + 1 < self.history.len() {
                        View::Review(i + 1)
                    } else {
                        View::Next
                    };
                    self.show(next, clock);
                    return vec![];
                }
                let (pair, repeat) = (old.pair.clone(), old.repeat);
                let effects = vec![
                    Effect::Append(self.retraction(&pair, repeat, clock)),
                    Effect::Append(self.label_record(&pair, answer, repeat, clock)),
                ];
                // The changed answer is this session's latest label now: it moves to the end
                // of the history, where undo looks, and the label after it slides into i.
                let mut relabeled = self.history.remove(i);
                relabeled.answer = answer;
                self.history.push(relabeled);
                let next = if i + 1 < self.history.len() {
                    View::Review(i)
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
        let record = self.retraction(&last.pair, last.repeat, clock);
        let mut effects = vec![Effect::Append(record)];
        if self.claims {
            effects.push(Effect::ReopenClaim(self.key_of(&last.pair, last.repeat)));
        }
        if last.pair.repeat && !last.repeat {
            // Its second showing waits for the answer given again.
            let id = last.pair.id.clone();
            self.pending.retain(|p| !(p.repeat && p.pair.id == id));
        }
        self.pending.push_front(Pending {
            pair: last.pair,
            previous: Some(last.answer),
            claimed: true,
            repeat: last.repeat,
            due: None,
        });
        self.show(View::Next, clock);
        effects
    }
}

mod hand_out;
pub use hand_out::repeat_gap;

#[cfg(test)]
#[path = "app_tests.rs"]
mod tests;
