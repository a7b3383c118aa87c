//! `app`'s tests: the transitions, without a terminal.

use super::*;
use crate::labels::format::Ordinal;
use crate::tui::claims::ClaimOutcome;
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
    State::new("me", (0..n).map(|i| pair(i, false)).collect(), 2, &at(0)).answering_unseen()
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
fn undo_after_a_relabel_in_review_undoes_that_relabel() {
    let mut s = state(3);
    let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
    for key in [B, B, B] {
        s.update(key, &at(10));
    }
    for _ in 0..3 {
        s.update(Action::Back, &at(20));
    }
    assert_eq!(s.shown().unwrap().pair.id, ids[0]);
    // Re-label the first pair: on to the second under review, which slides into its place.
    assert_eq!(appended(&s.update(A, &at(30))).len(), 2);
    assert_eq!(s.view(), View::Review(0));
    assert_eq!(s.shown().unwrap().pair.id, ids[1]);
    // u undoes the latest label, the re-label, not the third pair's.
    let fx = s.update(Action::Undo, &at(40));
    assert!(matches!(appended(&fx)[..], [Record::Retract(r)] if r.pair == ids[0]));
    let shown = s.shown().unwrap();
    assert_eq!(shown.pair.id, ids[0]);
    assert_eq!(shown.answer, Some(Answer::Ordinal(Ordinal::AMore)));
    assert_eq!(s.history().len(), 2);
    assert!(s.history().iter().all(|d| d.pair.id != ids[0]));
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
fn a_pair_whose_image_failed_takes_only_a_skip() {
    let mut s = state(3);
    s.set_image("img0.png", ImageSlot::Failed("img0.png: corrupt".into()));
    for key in [A, B, EQ] {
        assert!(appended(&s.update(key, &at(500))).is_empty());
        assert!(s.message.as_deref().unwrap().contains("x skips this pair"));
    }
    assert_eq!(s.shown().unwrap().pair.a.image, "img0.png");
    let fx = s.update(Action::Answer(Answer::Skip), &at(900));
    match appended(&fx)[..] {
        [Record::Label(l)] => {
            assert_eq!((l.answer, l.a.image.as_str()), (Answer::Skip, "img0.png"))
        }
        ref other => panic!("{other:?}"),
    }
    // The next pair's images are fine, so it takes any answer; reviewing the skipped pair
    // cannot turn the skip into a judgement either.
    assert_eq!(appended(&s.update(A, &at(1500))).len(), 1);
    s.update(Action::Back, &at(1600));
    s.update(Action::Back, &at(1700));
    assert_eq!(s.shown().unwrap().pair.a.image, "img0.png");
    assert!(appended(&s.update(B, &at(1800))).is_empty());
}

#[test]
fn a_pair_still_loading_takes_no_judgement_only_a_skip() {
    // A labeling session's state: answers wait for the pictures.
    let mut s = State::new("me", (0..2).map(|i| pair(i, false)).collect(), 0, &at(0));
    for key in [A, B, EQ] {
        assert!(appended(&s.update(key, &at(100))).is_empty());
        let msg = s.message.clone().unwrap();
        assert!(msg.contains("img0.png is still loading"), "{msg}");
    }
    let picture = || {
        ImageSlot::Ready(Arc::new(crate::tui::halfblock::Picture::new(
            image::RgbImage::new(10, 10),
        )))
    };
    s.set_image("img0.png", picture());
    assert_eq!(appended(&s.update(B, &at(900))).len(), 1);
    // The next pair is not decoded yet: no judgement, but a skip is always taken.
    assert!(appended(&s.update(A, &at(1000))).is_empty());
    assert_eq!(s.shown().unwrap().pair.a.image, "img1.png");
    let fx = s.update(Action::Answer(Answer::Skip), &at(1100));
    assert!(matches!(appended(&fx)[..], [Record::Label(l)] if l.answer == Answer::Skip));
}

#[test]
fn relabeling_a_first_answer_leaves_its_repeat_answer_standing() {
    let pairs: Vec<PlannedPair> = (0..2)
        .map(|i| {
            let mut p = pair(i, false);
            p.repeat = true;
            p
        })
        .collect();
    let mut s = State::new("me", pairs.clone(), 0, &at(0)).answering_unseen();
    let mut records = Vec::new();
    let mut press = |s: &mut State, key: Action, ms: u64| {
        let fx = s.update(key, &at(ms));
        records.extend(appended(&fx).into_iter().cloned());
    };
    // Both first answers, then the first pair's repeat: A, A, then B as its repeat.
    press(&mut s, A, 10);
    press(&mut s, A, 20);
    assert!(s.pending().next().unwrap().repeat);
    press(&mut s, B, 30);
    // Back to the first pair's first answer, and change it.
    for ms in [40, 41, 42] {
        press(&mut s, Action::Back, ms);
    }
    assert_eq!(s.view(), View::Review(0));
    press(&mut s, EQ, 50);
    let Some(Record::Retract(r)) = records.iter().rev().nth(1) else {
        panic!("{records:?}")
    };
    assert_eq!(r.repeat, Some(false), "it names the first answer");
    let (effective, _) = crate::labels::shard::apply_retractions(records.clone());
    let of_first: Vec<_> = effective
        .iter()
        .filter(|l| l.pair == pairs[0].id)
        .map(|l| (l.repeat, l.answer))
        .collect();
    assert!(
        of_first.contains(&(false, Answer::Ordinal(Ordinal::Equal))),
        "{of_first:?}"
    );
    assert!(
        of_first.contains(&(true, Answer::Ordinal(Ordinal::BMore))),
        "{of_first:?}"
    );
    assert_eq!(of_first.len(), 2);
}

#[test]
fn keys_quicker_than_anyone_looks_are_not_taken() {
    let mut s = State::new("me", (0..3).map(|i| pair(i, false)).collect(), 0, &at(0));
    let picture = || {
        ImageSlot::Ready(Arc::new(crate::tui::halfblock::Picture::new(
            image::RgbImage::new(10, 10),
        )))
    };
    // The first pair's picture arrives at 1000 ms: it is in full view from then.
    s.update(Event::ImageReady("img0.png".into(), picture()), &at(1000));
    s.update(Event::ImageReady("img1.png".into(), picture()), &at(1000));
    assert!(appended(&s.update(B, &at(1000 + MIN_VIEW_MS - 1))).is_empty());
    assert!(s.message.as_deref().unwrap().contains("key not taken"));
    assert_eq!(appended(&s.update(B, &at(1000 + MIN_VIEW_MS))).len(), 1);
    // A key held down: the repeats that follow within the next pair's first moments, skips
    // too, label nothing.
    let t = 1000 + MIN_VIEW_MS;
    for (i, key) in [B, B, Action::Answer(Answer::Skip)].into_iter().enumerate() {
        assert!(appended(&s.update(key, &at(t + 30 * (i as u64 + 1)))).is_empty());
    }
    assert_eq!(s.shown().unwrap().pair.a.image, "img1.png");
    assert_eq!(appended(&s.update(A, &at(t + MIN_VIEW_MS))).len(), 1);
}

#[test]
fn a_terminal_too_small_to_show_a_pair_takes_only_quit() {
    let mut s = state(3);
    let first = s.shown().unwrap().pair.id.clone();
    s.update(Event::Resized(40, 10), &at(0));
    for key in [
        A,
        B,
        EQ,
        Action::Answer(Answer::Skip),
        Action::Undo,
        Action::Back,
    ] {
        assert!(s.update(key, &at(100)).is_empty());
    }
    assert_eq!(s.shown().unwrap().pair.id, first);
    assert_eq!(s.records_written, 0);
    // Big enough again: keys act.
    s.update(Event::Resized(80, 24), &at(200));
    assert_eq!(appended(&s.update(A, &at(300))).len(), 1);
    s.update(Event::Resized(59, 16), &at(400));
    assert!(s.update(A, &at(500)).is_empty());
    assert!(matches!(
        s.update(Action::Quit, &at(600))[..],
        [Effect::Quit]
    ));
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

#[test]
fn background_results_shard_refreshes_and_ticks_arrive_as_events() {
    use crate::tui::halfblock::Picture;
    use crate::tui::resume::tests::label;
    let mut s = state(8);
    let picture = || ImageSlot::Ready(Arc::new(Picture::new(image::RgbImage::new(10, 10))));
    // An image of the pair on screen is stored and redraws; one far beyond the lookahead is not.
    let r0 = s.revision();
    s.update(Event::ImageReady("img0.png".into(), picture()), &at(1));
    assert!(s.picture("img0.png").is_some());
    assert!(s.revision() > r0);
    let r1 = s.revision();
    s.update(Event::ImageReady("img7.png".into(), picture()), &at(2));
    assert!(s.picture("img7.png").is_none());
    assert_eq!(s.revision(), r1, "an unwanted image changes nothing");
    // A tick moves the clock for the status line and nothing else.
    s.update(Action::Undo, &at(3));
    assert!(s.message.is_some());
    s.update(Event::Tick, &at(9_000));
    assert_eq!(s.now_ms, 9_000);
    assert!(
        s.message.is_some(),
        "a tick keeps the message of the last key"
    );
    // Another annotator labeled pairs 1 and 2 meanwhile: they leave the queue.
    let pending: Vec<PlannedPair> = s.pending().map(|p| p.pair.clone()).collect();
    let other = vec![vec![
        label(&pending[1], "other", 1),
        label(&pending[2], "other", -1),
    ]];
    let r2 = s.revision();
    s.update(Event::ShardsRefreshed(other), &at(9_100));
    assert!(s.revision() > r2);
    assert_eq!(s.pending().count(), 6);
    assert_eq!(s.done(), 4);
    // After an answer the old pair's image is no longer wanted and is dropped.
    s.update(A, &at(9_200));
    assert!(s.picture("img0.png").is_none());
}

#[test]
fn the_held_note_goes_once_the_held_pair_is_labeled_elsewhere() {
    let mut s = state(1).claiming();
    let (id, _) = s.to_claim().unwrap();
    s.update(Event::Claimed(id, ClaimOutcome::Held), &at(2));
    s.update(A, &at(1000));
    assert_eq!(
        s.message.as_deref(),
        Some("1 pair is held by another session: wait, or q quits")
    );
    // The other session labels it; the next re-read of the shards drops it here.
    assert_eq!(s.drop_pending(|_| true), 1);
    assert_eq!(s.message.as_deref(), Some("all pairs are labeled: q quits"));
}

fn claimed_ids(fx: &[Effect]) -> Vec<String> {
    fx.iter()
        .filter_map(|e| match e {
            Effect::FinishClaim(k) | Effect::ReopenClaim(k) => Some(k.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn with_claims_only_a_claimed_pair_is_shown_and_held_ones_wait_their_turn() {
    let mut s = state(3).claiming();
    let ids: Vec<_> = s.pending().map(|p| p.pair.id.clone()).collect();
    // Nothing is on screen, and answers do nothing, until the front is claimed.
    assert!(s.shown().is_none());
    assert!(s.update(A, &at(1)).is_empty());
    let (id, key) = s.to_claim().unwrap();
    assert_eq!(
        (id.clone(), key.as_str()),
        (ids[0].clone(), ids[0].0.as_str())
    );
    // Someone else holds pair 0; pair 1 was labeled already: both leave the front.
    s.update(Event::Claimed(id, ClaimOutcome::Held), &at(2));
    let (id, _) = s.to_claim().unwrap();
    assert_eq!(id, ids[1]);
    s.update(Event::Claimed(id, ClaimOutcome::Done), &at(3));
    assert_eq!(s.done(), 3);
    let (id, _) = s.to_claim().unwrap();
    s.update(Event::Claimed(id, ClaimOutcome::Mine), &at(1000));
    assert_eq!(s.shown().unwrap().pair.id, ids[2]);
    assert!(s.to_claim().is_none(), "the look-ahead claims nothing");
    // The label says how long the pair was on screen since its claim; the claim is finished.
    let fx = s.update(B, &at(1400));
    assert!(matches!(appended(&fx)[..], [Record::Label(l)] if l.shown_ms == 400));
    assert_eq!(claimed_ids(&fx), vec![ids[2].0.clone()]);
    // Undo reopens the claim and shows the pair again, claimed.
    let fx = s.update(Action::Undo, &at(1500));
    assert_eq!(claimed_ids(&fx), vec![ids[2].0.clone()]);
    assert_eq!(s.shown().unwrap().pair.id, ids[2]);
    s.update(B, &at(1600));
    // Pair 0 is held elsewhere: the screen says so, and a retry claims it again.
    assert!(s.shown().is_none());
    assert_eq!(s.held_elsewhere(), 1);
    s.update(A, &at(1700));
    assert_eq!(
        s.message.as_deref(),
        Some("1 pair is held by another session: wait, or q quits")
    );
    assert!(s.retry_held());
    assert_eq!(s.message, None, "the held note outlived the hold");
    let (id, _) = s.to_claim().unwrap();
    assert_eq!(id, ids[0]);
    s.update(Event::Claimed(id, ClaimOutcome::Done), &at(1800));
    assert_eq!((s.done(), s.total), (5, 5));
}

#[test]
fn second_showings_keep_their_gap_when_every_pair_is_a_repeat_pair() {
    // Each second showing queued by index used to push the earlier ones back: with every pair
    // a repeat pair, the first one had not come back after 26 labels.
    let pairs: Vec<PlannedPair> = (0..30)
        .map(|i| {
            let mut p = pair(i, false);
            p.repeat = true;
            p
        })
        .collect();
    let mut s = State::new("me", pairs.clone(), 0, &at(0)).answering_unseen();
    let mut first_at = std::collections::HashMap::new();
    let mut between = Vec::new();
    let mut n = 0;
    while let Some(shown) = s.shown() {
        let id = shown.pair.id.clone();
        match first_at.get(&id) {
            None => {
                first_at.insert(id, n);
            }
            Some(&f) => between.push((id.clone(), n, n - f - 1)),
        }
        s.update(B, &at(10 * n as u64 + 10));
        n += 1;
    }
    assert_eq!(n, 60, "every pair twice");
    // Once the new pairs run out, the second showings left come one after another, sooner.
    let last_new = *first_at.values().max().unwrap();
    for (id, second, got) in &between {
        let gap = repeat_gap(pairs.iter().find(|p| &p.id == id).unwrap());
        // Exactly the gap, or a few more when several fall due at once.
        assert!(*got <= gap + 3, "{id}: {got} between, gap {gap}");
        if *second < last_new {
            assert!(*got >= gap, "{id}: {got} between, gap {gap}");
        }
    }
}

#[test]
fn a_repeat_pair_comes_back_later_marked_and_does_not_count_twice() {
    let mut pairs: Vec<PlannedPair> = (0..30).map(|i| pair(i, false)).collect();
    pairs[0].repeat = true;
    let gap = repeat_gap(&pairs[0]);
    assert!((5..=15).contains(&gap));
    let mut s = State::new("me", pairs.clone(), 0, &at(0)).answering_unseen();
    let fx = s.update(A, &at(10));
    assert!(matches!(appended(&fx)[..], [Record::Label(l)] if !l.repeat));
    let mut shown_after = None;
    for i in 1..30 {
        let front = s.shown().unwrap();
        if front.pair.id == pairs[0].id {
            shown_after = Some(i);
            let fx = s.update(EQ, &at(100 + i as u64));
            assert!(matches!(appended(&fx)[..], [Record::Label(l)] if l.repeat));
            break;
        }
        s.update(B, &at(100 + i as u64));
    }
    assert_eq!(shown_after, Some(gap + 1), "{gap} pairs come between");
    assert_eq!(s.done(), gap + 1, "the repeat answer is no new pair");
    // Undo of the repeat retracts it and shows it again as a repeat.
    s.update(Action::Undo, &at(500));
    assert_eq!(s.shown().unwrap().pair.id, pairs[0].id);
    let fx = s.update(A, &at(510));
    assert!(matches!(appended(&fx)[..], [Record::Label(l)] if l.repeat));
    // The last pair of a session is not repeated back to back; a later session does it.
    let mut last = vec![pair(40, false)];
    last[0].repeat = true;
    let mut s = State::new("me", last.clone(), 0, &at(0)).answering_unseen();
    s.update(A, &at(1));
    assert!(s.shown().is_none());
    let mut later = State::new("me", vec![], 1, &at(0))
        .answering_unseen()
        .with_repeats(last.clone());
    assert_eq!(later.shown().unwrap().pair.id, last[0].id);
    let fx = later.update(B, &at(5));
    assert!(matches!(appended(&fx)[..], [Record::Label(l)] if l.repeat));
    assert_eq!((later.done(), later.total), (1, 1));
}

#[test]
fn undoing_a_repeat_pairs_first_answer_unschedules_its_second_showing() {
    let mut pairs: Vec<PlannedPair> = (0..20).map(|i| pair(i, false)).collect();
    pairs[0].repeat = true;
    let mut s = State::new("me", pairs.clone(), 0, &at(0)).answering_unseen();
    s.update(A, &at(1));
    s.update(Action::Undo, &at(2));
    s.update(A, &at(3));
    let repeats = s.pending().filter(|p| p.pair.id == pairs[0].id).count();
    assert_eq!(repeats, 1);
}
