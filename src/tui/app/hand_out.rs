//! The team hand-out and repeats, as `State` sees them: which pair to claim before it is shown,
//! what a claim found, pairs other sessions hold, and second showings of repeat pairs. Pure,
//! like the rest of `app`; the claim files are `claims::store`'s.

use super::{Clock, Pending, State, View};
use crate::labels::format::{PairId, PlannedPair};
use crate::tui::claims::{claim_key, ClaimOutcome};

impl State {
    /// The same state, claiming each pair before it is shown (`to_claim`, `Event::Claimed`).
    pub fn claiming(mut self) -> Self {
        self.claims = true;
        self
    }

    /// The same state, with second showings of repeat pairs answered once in an earlier
    /// session queued at the end.
    pub fn with_repeats(mut self, repeats: Vec<PlannedPair>) -> Self {
        self.pending
            .extend(repeats.into_iter().map(|p| Pending::new(p, true)));
        self
    }

    /// Pairs waiting because another session holds them.
    pub fn held_elsewhere(&self) -> usize {
        self.held_elsewhere.len()
    }

    /// The pair to claim before anything else is shown, with its claim key: the front pending
    /// pair when it is the next on screen and not yet claimed. Only what is shown is claimed;
    /// the look-ahead decodes images of unclaimed pairs.
    pub fn to_claim(&self) -> Option<(PairId, String)> {
        if !self.claims || self.view != View::Next {
            return None;
        }
        let p = self.pending.front().filter(|p| !p.claimed)?;
        Some((p.pair.id.clone(), self.key_of(&p.pair, p.repeat)))
    }

    pub(super) fn key_of(&self, pair: &PlannedPair, repeat: bool) -> String {
        claim_key(pair, &self.annotator, repeat)
    }

    /// Puts the pairs other sessions held back at the end of the queue, to be claimed again
    /// (a session that quit without labeling them released them). False if there were none.
    pub fn retry_held(&mut self) -> bool {
        if self.held_elsewhere.is_empty() {
            return false;
        }
        self.pending.extend(self.held_elsewhere.drain(..));
        self.refresh_held_note();
        true
    }

    pub(super) fn claimed(&mut self, id: PairId, outcome: ClaimOutcome, clock: &Clock) -> bool {
        if self
            .pending
            .front()
            .is_none_or(|p| p.pair.id != id || p.claimed)
        {
            return false;
        }
        match outcome {
            ClaimOutcome::Mine => {
                self.pending[0].claimed = true;
                // The pair appears now: its time on screen starts here.
                self.shown_at_ms = clock.ms;
                self.visible_at_ms = clock.ms;
            }
            ClaimOutcome::Held => {
                let p = self.pending.pop_front().expect("front exists");
                self.held_elsewhere.push(p);
            }
            ClaimOutcome::Done => {
                let p = self.pending.pop_front().expect("front exists");
                if !p.repeat {
                    self.done_before += 1;
                }
            }
        }
        self.refresh_held_note();
        true
    }

    /// Queues the second showing of a repeat pair being answered, due `repeat_gap` labels
    /// after this one (or at the end; `place_repeats` puts it there); with nothing else left it
    /// waits for a later session (resume), as back to back would be no test.
    pub(super) fn schedule_repeat(&mut self, pair: &PlannedPair) {
        if self.pending.is_empty() {
            return;
        }
        let mut second = Pending::new(pair.clone(), true);
        // This label is about to join the history: the gap counts from it.
        second.due = Some(self.history.len() + 1 + repeat_gap(pair));
        self.pending.push_back(second);
    }

    /// Puts each second showing queued this session where its `due` says, counting this
    /// session's labels: inserting one by index would push those queued earlier further back
    /// each time (with every pair a repeat pair, the first never came back).
    pub(super) fn place_repeats(&mut self) {
        if self.pending.iter().all(|p| p.due.is_none()) {
            return;
        }
        let now = self.history.len();
        let (mut due, rest): (Vec<Pending>, Vec<Pending>) =
            self.pending.drain(..).partition(|p| p.due.is_some());
        due.sort_by_key(|p| p.due);
        let mut rest = rest.into_iter();
        for second in due {
            let at = second.due.unwrap_or(0).saturating_sub(now);
            while self.pending.len() < at {
                match rest.next() {
                    Some(p) => self.pending.push_back(p),
                    None => break,
                }
            }
            self.pending.push_back(second);
        }
        self.pending.extend(rest);
    }
}

/// How many pairs come between a repeat pair's two showings: 5 to 15, fixed per pair (from its
/// id) so a session is reproducible.
pub fn repeat_gap(pair: &PlannedPair) -> usize {
    let seed = pair
        .id
        .0
        .bytes()
        .fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b)));
    5 + (seed % 11) as usize
}
