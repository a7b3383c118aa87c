//! What is on screen and which pictures are wanted, as pure functions of the state and the
//! terminal size: the layout, the marker colours, the points marked on each image panel, and
//! the protocol pictures the encoder should make. `render` draws from it; the run loop asks the
//! encoder for `protocol_wants`. Neither decides this on its own.

use image::Rgb;
use ratatui::layout::Rect;

use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind, PlannedPair};
use crate::tui::app::State;
use crate::tui::graphics::markers::{Marker, ProtoKey};

pub use crate::tui::app::{too_small, MIN_HEIGHT, MIN_WIDTH};

/// Crosshair colours while a pair is open: two distinct ones, neither of the paper's three.
pub const OPEN_A: Rgb<u8> = Rgb([0, 230, 255]);
pub const OPEN_B: Rgb<u8> = Rgb([255, 70, 255]);
/// The paper's colours for a labeled pair.
pub const EQUAL_YELLOW: Rgb<u8> = Rgb([255, 225, 0]);
pub const MORE_BLUE: Rgb<u8> = Rgb([40, 110, 255]);
pub const LESS_RED: Rgb<u8> = Rgb([255, 40, 40]);

/// Crosshair colours for A and B: open colours, or the paper's for an answered pair.
pub fn marker_colors(answer: Option<Answer>) -> (Rgb<u8>, Rgb<u8>) {
    match answer {
        Some(Answer::Ordinal(Ordinal::Equal)) => (EQUAL_YELLOW, EQUAL_YELLOW),
        Some(Answer::Ordinal(Ordinal::AMore)) => (MORE_BLUE, LESS_RED),
        Some(Answer::Ordinal(Ordinal::BMore)) => (LESS_RED, MORE_BLUE),
        Some(Answer::Skip) | None => (OPEN_A, OPEN_B),
    }
}

/// An image panel: a caption row and the picture below it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Panel {
    pub caption: Rect,
    pub picture: Rect,
}

/// A panel in `r`: its first row for the caption.
pub fn panel(r: Rect) -> Panel {
    Panel {
        caption: Rect::new(r.x, r.y, r.width, 1.min(r.height)),
        picture: Rect::new(r.x, r.y + 1, r.width, r.height.saturating_sub(1)),
    }
}

/// Where everything goes for a terminal of `area`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    pub title: Rect,
    pub status: Rect,
    pub hints: Rect,
    pub body: Rect,
    /// One panel for an intra pair, two (A then B) for a cross pair.
    pub images: Vec<Panel>,
    /// The loupes for A and B when the loupe is on.
    pub loupes: Option<[Panel; 2]>,
}

pub fn layout(area: Rect, kind: PairKind, loupe: bool) -> Layout {
    let title = Rect::new(area.x, area.y, area.width, 1);
    let status = Rect::new(area.x, area.bottom() - 2, area.width, 1);
    let hints = Rect::new(area.x, area.bottom() - 1, area.width, 1);
    let body = Rect::new(
        area.x,
        area.y + 1,
        area.width,
        area.height.saturating_sub(3),
    );
    let (images_area, loupes) = if loupe {
        let w = (body.width / 4).clamp(16, 48).min(body.width / 2);
        let images = Rect::new(body.x, body.y, body.width - w - 1, body.height);
        let col = Rect::new(body.right() - w, body.y, w, body.height);
        let top = col.height / 2;
        let a = Rect::new(col.x, col.y, w, top);
        let b = Rect::new(col.x, col.y + top, w, col.height - top);
        (images, Some([panel(a), panel(b)]))
    } else {
        (body, None)
    };
    let images = match kind {
        PairKind::Intra => vec![panel(images_area)],
        PairKind::Cross => {
            let half = images_area.width.saturating_sub(1) / 2;
            let a = Rect::new(images_area.x, images_area.y, half, images_area.height);
            let b = Rect::new(
                images_area.right() - half,
                images_area.y,
                half,
                images_area.height,
            );
            vec![panel(a), panel(b)]
        }
    };
    Layout {
        title,
        status,
        hints,
        body,
        images,
        loupes,
    }
}

/// The picture rectangles an image may be drawn into at this terminal size, for the prefetcher
/// to resize ahead: the intra panel and a cross panel.
pub fn picture_rects(area: Rect, loupe: bool) -> Vec<Rect> {
    [PairKind::Intra, PairKind::Cross]
        .iter()
        .map(|k| layout(area, *k, loupe).images[0].picture)
        .collect()
}

/// A point to mark: its endpoint, crosshair colour and letter.
pub type Mark<'a> = (&'a Endpoint, Rgb<u8>, &'static str);

/// The image panels of `pair` in `lay`, each with the points marked on it: one panel with A and
/// B for an intra pair, A's and B's panels for a cross pair.
pub fn image_groups<'a>(
    pair: &'a PlannedPair,
    answer: Option<Answer>,
    lay: &Layout,
) -> Vec<(Panel, Vec<Mark<'a>>)> {
    let (color_a, color_b) = marker_colors(answer);
    let a = (&pair.a, color_a, "A");
    let b = (&pair.b, color_b, "B");
    match pair.kind {
        PairKind::Intra => vec![(lay.images[0], vec![a, b])],
        PairKind::Cross => vec![(lay.images[0], vec![a]), (lay.images[1], vec![b])],
    }
}

/// The picture `name` drawn in `picture` with `marks`, as the encoder makes it.
pub fn proto_key(name: &str, picture: Rect, marks: &[Mark]) -> ProtoKey {
    ProtoKey {
        image: name.to_string(),
        panel: picture,
        markers: marks
            .iter()
            .map(|(ep, color, letter)| {
                let p = ep.point();
                Marker {
                    x: p.x,
                    y: p.y,
                    color: color.0,
                    letter: letter.chars().next().unwrap_or('A'),
                }
            })
            .collect(),
    }
}

/// The protocol images the screen needs at `area` (the pair on screen, as `draw` shows it), then
/// those of the next `lookahead` pending pairs (with open colours), for the encoder to make
/// ahead. Empty with half-blocks or when the terminal is too small. The help screen hides the
/// pictures but keeps them wanted, so closing it costs no new encode.
pub fn protocol_wants(state: &State, area: Rect, lookahead: usize) -> Vec<ProtoKey> {
    if state.graphics.is_none() || too_small(area.width, area.height) {
        return vec![];
    }
    let mut out: Vec<ProtoKey> = Vec::new();
    let add = |pair: &PlannedPair, answer: Option<Answer>, out: &mut Vec<ProtoKey>| {
        let lay = layout(area, pair.kind, state.loupe);
        for (panel, marks) in image_groups(pair, answer, &lay) {
            let key = proto_key(&marks[0].0.image, panel.picture, &marks);
            if !out.contains(&key) {
                out.push(key);
            }
        }
    };
    let shown = state.shown();
    if let Some(s) = shown {
        add(s.pair, s.answer, &mut out);
    }
    let skip_front = usize::from(shown.is_some_and(|s| s.reviewing.is_none()));
    for p in state.pending().skip(skip_front).take(lookahead) {
        add(&p.pair, p.previous, &mut out);
    }
    out
}
