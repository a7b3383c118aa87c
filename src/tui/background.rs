//! The session's background work, driven from the run loop (and the benches, the same way):
//! images decoded ahead by the prefetcher, protocol pictures encoded ahead by the encoder, both
//! asked for what `screen` says is wanted, and their results handed to `State::update`.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use ratatui::layout::Rect;

use crate::tui::app::{Clock, Event, State, LOOKAHEAD};
use crate::tui::graphics::detect::Setup;
use crate::tui::graphics::encode::{encode, Encoder, ProtoSlot};
use crate::tui::prefetch::{Expected, Prefetcher};
use crate::tui::screen::{picture_rects, protocol_wants};

pub struct Background {
    pub prefetch: Prefetcher,
    /// None with half-blocks.
    pub encoder: Option<Encoder>,
}

impl Background {
    /// `threads` decode workers, and as many encode workers when `graphics` is a protocol.
    pub fn new(
        expected: HashMap<String, Expected>,
        graphics: Option<Setup>,
        threads: usize,
    ) -> Self {
        Background {
            prefetch: Prefetcher::new(expected, threads),
            encoder: graphics.map(|g| Encoder::new(g, threads)),
        }
    }

    /// Asks for what the screen at `area` and the next pairs want, and hands what is ready to
    /// `state`.
    pub fn pump(&mut self, state: &mut State, area: Rect, clock: &Clock) {
        // What the state lacks, not what was asked for before: the look-ahead window moves
        // between pumps (a claim settled, a repeat queued), and an image it dropped and wants
        // again in that time must be decoded again.
        let missing: Vec<String> = state
            .wanted_images(LOOKAHEAD)
            .into_iter()
            .filter(|n| !state.images.contains_key(n))
            .collect();
        self.prefetch
            .request(&missing, &picture_rects(area, state.loupe));
        for (name, slot) in self.prefetch.ready() {
            state.update(Event::ImageReady(name, slot), clock);
        }
        if let Some(encoder) = &mut self.encoder {
            let wanted = protocol_wants(state, area, LOOKAHEAD);
            encoder.request(&wanted, |name| state.picture(name));
            for (key, slot) in encoder.finished() {
                state.update(Event::PictureEncoded(key, slot), clock);
            }
            state.update(Event::PicturesWanted(wanted), clock);
        }
    }

    /// Waits up to `timeout` for one decoded image and hands it to `state`. False if none came.
    pub fn wait_image(&mut self, state: &mut State, timeout: Duration, clock: &Clock) -> bool {
        match self.prefetch.wait(timeout) {
            Some((name, slot)) => {
                state.update(Event::ImageReady(name, slot), clock);
                true
            }
            None => false,
        }
    }

    /// Whether the pair on screen still waits for an image or a picture.
    pub fn loading(&self, state: &State) -> bool {
        state
            .wanted_images(0)
            .iter()
            .any(|n| !state.images.contains_key(n))
            || self
                .encoder
                .as_ref()
                .is_some_and(|e| e.busy(&state.protocols))
    }
}

/// Encodes, on this thread, every picture `screen::protocol_wants` lists for `area` whose image
/// is decoded, and hands them to `state` (tests and benches; the run loop uses [`Background`]).
pub fn prepare_now(state: &mut State, area: Rect) {
    let Some(setup) = state.graphics else { return };
    let clock = Clock {
        ms: state.now_ms,
        utc: String::new(),
    };
    for (i, key) in protocol_wants(state, area, 0).into_iter().enumerate() {
        let Some(pic) = state.picture(&key.image) else {
            continue;
        };
        let slot = match encode(&setup, &pic, &key, 1 + i as u32) {
            Ok(p) => ProtoSlot::Ready(Arc::new(p)),
            Err(e) => ProtoSlot::Failed(e),
        };
        state.update(Event::PictureEncoded(key, slot), &clock);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind, PlannedPair};
    use crate::tui::app::Effect;
    use crate::tui::claims::store::ClaimStore;
    use crate::tui::keys::Action;
    use image::{Rgb, RgbImage};
    use std::time::Instant;

    /// A team session (claims) with every pair shown twice (repeats): settling a claim moves
    /// the look-ahead window between two pumps, so an image it had just dropped is wanted
    /// again at once. Every pair shown must still get its images, and so take an answer.
    #[test]
    fn every_pair_shown_gets_its_images_as_claims_and_repeats_move_the_window() {
        let dir = tempfile::tempdir().unwrap();
        let ep = |n: u32, x: u32| {
            let path = dir.path().join(format!("img{n}.png"));
            if !path.exists() {
                RgbImage::from_pixel(40, 30, Rgb([9, 9, 9 + n as u8]))
                    .save(&path)
                    .unwrap();
            }
            Endpoint {
                image: format!("img{n}.png"),
                x,
                y: 5,
                w: 40,
                h: 30,
                fp: crate::images::fingerprint_file(&path).unwrap(),
            }
        };
        let mut pairs = Vec::new();
        for (a, b) in [(2, 2), (1, 1), (2, 1), (0, 0), (3, 3), (0, 3)] {
            let kind = if a == b {
                PairKind::Intra
            } else {
                PairKind::Cross
            };
            let mut p = PlannedPair::new(kind, ep(a, 3), ep(b, 30));
            p.repeat = true;
            pairs.push(p);
        }
        let expected = crate::tui::prefetch::Expected::for_pairs(&pairs, dir.path());
        let t0 = Instant::now();
        let clock = || Clock {
            ms: t0.elapsed().as_millis() as u64,
            utc: "2026-12-18T20:00:00.000Z".into(),
        };
        let shards = tempfile::tempdir().unwrap();
        let mut claims = ClaimStore::open(shards.path(), "me").unwrap();
        let mut state = State::new("me", pairs, 0, &clock()).claiming();
        let mut background = Background::new(expected, None, 2);
        let area = Rect::new(0, 0, 120, 40);
        let mut answered = 0;
        loop {
            // As the run loop: claims settled, then a pump, until the pair on screen is whole.
            let deadline = Instant::now() + Duration::from_secs(20);
            loop {
                while let Some((id, key)) = state.to_claim() {
                    let outcome = claims.claim(&key).unwrap();
                    state.update(Event::Claimed(id, outcome), &clock());
                }
                background.pump(&mut state, area, &clock());
                if !background.loading(&state) {
                    break;
                }
                assert!(
                    Instant::now() < deadline,
                    "pair {answered}: its images never arrived"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
            if state.shown().is_none() {
                break;
            }
            // As a person would: a moment to look (MIN_VIEW_MS).
            std::thread::sleep(Duration::from_millis(crate::tui::app::MIN_VIEW_MS + 10));
            let action = Action::Answer(Answer::Ordinal(Ordinal::BMore));
            let effects = state.update(action, &clock());
            assert!(
                effects.iter().any(|e| matches!(e, Effect::Append(_))),
                "pair {answered} took no answer: {:?}",
                state.message
            );
            for e in effects {
                if let Effect::FinishClaim(key) = e {
                    claims.finish(&key).unwrap();
                }
            }
            answered += 1;
        }
        assert_eq!(answered, 12, "6 pairs, each shown twice");
    }
}
