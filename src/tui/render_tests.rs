//! `render`'s tests: layout through ratatui's TestBackend, snapshots in src/tui/snapshots.

use super::*;
use crate::labels::format::PlannedPair;
use crate::tui::app::Clock;
use crate::tui::halfblock::{rgb_to_ansi256, ColorMode, Picture};
use crate::tui::keys::Action;
use crate::tui::screen::{protocol_wants, EQUAL_YELLOW, LESS_RED, MORE_BLUE, OPEN_A, OPEN_B};
use image::RgbImage;
use ratatui::backend::TestBackend;
use ratatui::Terminal;
use std::sync::Arc;

fn ep(image: &str, x: u32, y: u32) -> Endpoint {
    Endpoint {
        image: image.into(),
        x,
        y,
        w: 64,
        h: 48,
        fp: "sha256:00".into(),
    }
}

fn clock(ms: u64) -> Clock {
    Clock {
        ms,
        utc: "2026-12-13T06:00:00.000Z".into(),
    }
}

/// A state with an intra pair on `one.png` and a cross pair `one.png` / `two.png`, both
/// images decoded: a dark green ground so the crosshair colours stand out.
fn state(kind_first: PairKind) -> State {
    let intra = PlannedPair::new(PairKind::Intra, ep("one.png", 10, 40), ep("one.png", 50, 7));
    let cross = PlannedPair::new(PairKind::Cross, ep("one.png", 33, 21), ep("two.png", 5, 44));
    let pairs = match kind_first {
        PairKind::Intra => vec![intra, cross],
        PairKind::Cross => vec![cross, intra],
    };
    let mut s = State::new("alice", pairs, 3, &clock(0));
    for name in ["one.png", "two.png"] {
        let img = RgbImage::from_fn(64, 48, |x, y| {
            Rgb([0, 60 + (x % 2) as u8, 20 + (y % 2) as u8])
        });
        s.set_image(name, ImageSlot::Ready(Arc::new(Picture::new(img))));
    }
    s
}

fn render(s: &State, w: u16, h: u16) -> Terminal<TestBackend> {
    let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
    t.draw(|f| draw(s, f)).unwrap();
    t
}

fn color(c: Rgb<u8>) -> Color {
    Color::Rgb(c[0], c[1], c[2])
}

/// Asserts the cell and half the mapping gives for `e` carries `want`.
fn assert_marked(t: &Terminal<TestBackend>, panel: Rect, e: &Endpoint, want: Color) {
    let fit = Fit::new(e.w, e.h, panel).unwrap();
    let (col, row, half) = fit.point_to_cell(e.point());
    let cell = &t.backend().buffer()[(col, row)];
    assert_eq!(cell.symbol(), "▀", "({col}, {row}) is not an image cell");
    assert_eq!(
        half_color(cell, half),
        want,
        "{e:?} at ({col}, {row}) {half:?}"
    );
    // The other half of that cell is not the point (the crosshair's gap is around it, or
    // the arm runs through it horizontally only).
}

#[test]
fn intra_layout_snapshot_and_crosshairs_land_on_the_mapped_half() {
    let s = state(PairKind::Intra);
    let t = render(&s, 100, 30);
    insta::assert_snapshot!("intra_100x30", t.backend());
    let lay = layout(Rect::new(0, 0, 100, 30), PairKind::Intra, false);
    let pair = s.shown().unwrap().pair.clone();
    assert_marked(&t, lay.images[0].picture, &pair.a, color(OPEN_A));
    assert_marked(&t, lay.images[0].picture, &pair.b, color(OPEN_B));
    // A pixel away from both points keeps the image's colour.
    let cell = &t.backend().buffer()[(lay.images[0].picture.x + 40, lay.images[0].picture.y + 12)];
    assert!(
        matches!(cell.fg, Color::Rgb(0, 60..=61, _)),
        "{:?}",
        cell.fg
    );
}

#[test]
fn cross_layout_with_loupes_snapshot_and_markers() {
    let mut s = state(PairKind::Cross);
    s.update(Action::ToggleLoupe, &clock(0));
    let t = render(&s, 120, 36);
    insta::assert_snapshot!("cross_loupe_120x36", t.backend());
    let lay = layout(Rect::new(0, 0, 120, 36), PairKind::Cross, true);
    let pair = s.shown().unwrap().pair.clone();
    assert_marked(&t, lay.images[0].picture, &pair.a, color(OPEN_A));
    assert_marked(&t, lay.images[1].picture, &pair.b, color(OPEN_B));
    // Each loupe has its point's colour somewhere in it.
    for (panel, want) in lay.loupes.unwrap().iter().zip([OPEN_A, OPEN_B]) {
        let r = panel.picture;
        let found = (r.x..r.right())
            .flat_map(|x| (r.y..r.bottom()).map(move |y| (x, y)))
            .any(|p| {
                let c = &t.backend().buffer()[p];
                c.fg == color(want) || c.bg == color(want)
            });
        assert!(found, "loupe {r:?} has no {want:?}");
    }
}

#[test]
fn reviewed_pairs_use_the_papers_colours() {
    let lay = layout(Rect::new(0, 0, 100, 30), PairKind::Intra, false);
    let panel = lay.images[0].picture;
    for (action, ca, cb) in [
        (
            Action::Answer(Answer::Ordinal(Ordinal::Equal)),
            EQUAL_YELLOW,
            EQUAL_YELLOW,
        ),
        (
            Action::Answer(Answer::Ordinal(Ordinal::AMore)),
            MORE_BLUE,
            LESS_RED,
        ),
        (
            Action::Answer(Answer::Ordinal(Ordinal::BMore)),
            LESS_RED,
            MORE_BLUE,
        ),
    ] {
        let mut s = state(PairKind::Intra);
        let pair = s.shown().unwrap().pair.clone();
        s.update(action, &clock(1000));
        s.update(Action::Back, &clock(2000));
        let t = render(&s, 100, 30);
        assert_marked(&t, panel, &pair.a, color(ca));
        assert_marked(&t, panel, &pair.b, color(cb));
    }
    // After undo the pair is back with its old answer's colours.
    let mut s = state(PairKind::Intra);
    let pair = s.shown().unwrap().pair.clone();
    s.update(
        Action::Answer(Answer::Ordinal(Ordinal::AMore)),
        &clock(1000),
    );
    s.update(Action::Undo, &clock(2000));
    let t = render(&s, 100, 30);
    assert_marked(&t, panel, &pair.a, color(MORE_BLUE));
    assert!(format!("{}", t.backend()).contains("UNDONE: was A more traversable"));
}

#[test]
fn indexed_mode_uses_the_256_palette() {
    let mut s = state(PairKind::Intra);
    s.color_mode = ColorMode::Indexed;
    let t = render(&s, 100, 30);
    let lay = layout(Rect::new(0, 0, 100, 30), PairKind::Intra, false);
    let pair = s.shown().unwrap().pair.clone();
    let [r, g, b] = OPEN_A.0;
    assert_marked(
        &t,
        lay.images[0].picture,
        &pair.a,
        Color::Indexed(rgb_to_ansi256(r, g, b)),
    );
}

#[test]
fn too_small_terminal_says_how_big_and_recovers_on_resize() {
    let s = state(PairKind::Intra);
    let mut t = render(&s, 40, 10);
    insta::assert_snapshot!("too_small_40x10", t.backend());
    let text = format!("{}", t.backend());
    assert!(text.contains("Enlarge to 60 x 16"), "{text}");
    assert!(
        text.contains("Only q works; labels so far are saved."),
        "{text}"
    );
    // The smallest terminals still show the size to aim for, whole.
    for (w, h) in [(20, 6), (24, 4), (59, 3)] {
        let text = format!("{}", render(&s, w, h).backend());
        let flat: String = text
            .lines()
            .map(|l| l.trim_matches('"').trim())
            .collect::<Vec<_>>()
            .join(" ");
        assert!(flat.contains("60 x 16"), "{w}x{h}:\n{text}");
    }
    // At the smallest size that shows a pair, help and quit stay on the hint line.
    let text = format!("{}", render(&s, 60, 16).backend());
    let hints = text.lines().rev().find(|l| l.contains("←/a A")).unwrap();
    assert!(
        hints.contains("? help") && hints.contains("q quit"),
        "{hints}"
    );
    t.backend_mut().resize(100, 30);
    t.draw(|f| draw(&s, f)).unwrap();
    let text = format!("{}", t.backend());
    assert!(!text.contains("Enlarge"));
    assert!(text.contains("one.png"));
}

#[test]
fn help_placeholder_and_done_screens() {
    let mut s = state(PairKind::Intra);
    s.update(Action::ToggleHelp, &clock(0));
    let t = render(&s, 100, 30);
    insta::assert_snapshot!("help_100x30", t.backend());
    let text = format!("{}", t.backend());
    for b in KEYS {
        assert!(text.contains(b.help), "help lacks {}", b.help);
    }
    // At the smallest size that shows a pair, every key is still on the help screen.
    let t = render(&s, 60, 16);
    let text = format!("{}", t.backend());
    for b in KEYS {
        assert!(
            text.contains(b.label),
            "help at 60x16 lacks {}:\n{text}",
            b.label
        );
    }
    let mut s = state(PairKind::Intra);
    s.set_image(
        "one.png",
        ImageSlot::Failed("one.png: corrupt or unsupported image".into()),
    );
    let t = render(&s, 100, 30);
    insta::assert_snapshot!("bad_image_100x30", t.backend());
    assert!(format!("{}", t.backend()).contains("press x to skip this pair"));
    let mut s = state(PairKind::Intra);
    s.update(Action::Answer(Answer::Skip), &clock(60_000));
    s.update(
        Action::Answer(Answer::Ordinal(Ordinal::Equal)),
        &clock(120_000),
    );
    let t = render(&s, 100, 30);
    let text = format!("{}", t.backend());
    assert!(text.contains("All 5 pairs are done"), "{text}");
    assert!(text.contains("5/5 done · 1.0 labels/min"), "{text}");
}

/// A state drawn through `protocol` (a ratatui-image picker built from a font size, its
/// protocol forced), with the protocol images encoded for a 100x30 screen.
fn protocol_state(protocol: ratatui_image::picker::ProtocolType) -> State {
    #[allow(deprecated)] // the one way to a picker of a given font size without a terminal
    let mut picker = ratatui_image::picker::Picker::from_fontsize((10, 20).into());
    picker.set_protocol_type(protocol);
    let mut s = state(PairKind::Intra);
    s.color_mode = ColorMode::TrueColor;
    s.graphics = crate::tui::graphics::Setup::from_picker(&picker);
    assert!(s.graphics.is_some());
    crate::tui::graphics::prepare_now(&mut s, Rect::new(0, 0, 100, 30));
    s
}

#[test]
fn a_forced_protocol_draws_its_escape_in_the_image_area_and_keeps_the_rest() {
    use ratatui_image::picker::ProtocolType;
    let lay = layout(Rect::new(0, 0, 100, 30), PairKind::Intra, false);
    let panel = lay.images[0].picture;
    for (protocol, escape) in [
        (ProtocolType::Kitty, "\x1b_G"),
        (ProtocolType::Sixel, "\x1bP"),
        (ProtocolType::Iterm2, "\x1b]1337"),
    ] {
        let s = protocol_state(protocol);
        assert_eq!(
            s.protocols.len(),
            1,
            "{protocol:?}: one image for an intra pair"
        );
        let t = render(&s, 100, 30);
        let buf = t.backend().buffer();
        // The escape sits in the image area's cells (the first cell of the image).
        let cells_with = |r: Rect| {
            (r.y..r.bottom())
                .flat_map(|y| (r.x..r.right()).map(move |x| (x, y)))
                .filter(|&p| buf[p].symbol().contains(escape))
                .count()
        };
        assert_eq!(
            cells_with(panel),
            1,
            "{protocol:?}: no {escape:?} in {panel:?}"
        );
        assert_eq!(
            cells_with(buf.area),
            1,
            "{protocol:?}: escape outside the image"
        );
        // No half-block image under it, and the rest of the screen as usual.
        assert!(
            !(panel.y..panel.bottom()).any(|y| buf[(panel.x + panel.width / 2, y)].symbol() == "▀"),
            "{protocol:?}: half-blocks drawn too"
        );
        let text = format!("{}", t.backend());
        assert!(
            text.contains("3/5 done · - labels/min"),
            "{protocol:?}: status line\n{text}"
        );
        assert!(text.contains("one.png"), "{protocol:?}: caption");
        // Help covers the image: no protocol image under it (sixel would paint over it).
        let mut h = protocol_state(protocol);
        h.update(Action::ToggleHelp, &clock(0));
        let t = render(&h, 100, 30);
        let buf = t.backend().buffer();
        assert!(
            !buf.content().iter().any(|c| c.symbol().contains(escape)),
            "{protocol:?}: image drawn under help"
        );
        assert!(format!("{}", t.backend()).contains("help (? closes)"));
        // Too small: the message, no image.
        let t = render(&s, 40, 10);
        assert!(format!("{}", t.backend()).contains("Enlarge to 60 x 16"));
        // A bad image keeps its placeholder with a protocol on.
        let mut bad = protocol_state(protocol);
        bad.set_image("one.png", ImageSlot::Failed("one.png: corrupt".into()));
        let t = render(&bad, 100, 30);
        assert!(format!("{}", t.backend()).contains("press x to skip this pair"));
        assert!(
            !t.backend()
                .buffer()
                .content()
                .iter()
                .any(|c| c.symbol().contains(escape)),
            "{protocol:?}: a stale image over the placeholder"
        );
    }
}

#[test]
fn protocol_images_follow_the_pair_and_its_colours() {
    use ratatui_image::picker::ProtocolType;
    let area = Rect::new(0, 0, 100, 30);
    let mut s = protocol_state(ProtocolType::Kitty);
    let wants = protocol_wants(&s, area, 4);
    // The intra pair on screen (one image, A and B open colours), then the cross pair.
    assert_eq!(wants.len(), 3, "{wants:?}");
    assert_eq!(wants[0].markers.len(), 2);
    assert_eq!(wants[0].markers[0].color, OPEN_A.0);
    assert_eq!(wants[0].markers[1].color, OPEN_B.0);
    assert_eq!(wants[1].image, "one.png");
    assert_eq!(wants[2].image, "two.png");
    // Reviewed: the paper's colours, so a different image from the open one.
    s.update(
        Action::Answer(Answer::Ordinal(Ordinal::AMore)),
        &clock(1000),
    );
    s.update(Action::Back, &clock(2000));
    let wants = protocol_wants(&s, area, 0);
    assert_eq!(wants[0].markers[0].color, MORE_BLUE.0);
    assert_eq!(wants[0].markers[1].color, LESS_RED.0);
    // Not yet encoded: half-blocks meanwhile, with the paper's colours.
    let t = render(&s, 100, 30);
    let lay = layout(area, PairKind::Intra, false);
    let pair = s.shown().unwrap().pair.clone();
    assert_marked(&t, lay.images[0].picture, &pair.a, color(MORE_BLUE));
    // Help hides the picture but keeps it wanted (no re-encode when it closes).
    s.update(Action::ToggleHelp, &clock(3000));
    assert_eq!(protocol_wants(&s, area, 0), wants);
    // Too small: nothing wanted; half-blocks only: no key wanted.
    assert!(protocol_wants(&s, Rect::new(0, 0, 40, 10), 4).is_empty());
    s.graphics = None;
    assert!(protocol_wants(&s, area, 4).is_empty());
}
