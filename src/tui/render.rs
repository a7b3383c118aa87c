//! The screen as a pure function of the state: `draw(&State, &mut Frame)`.

use image::Rgb;
use ratatui::layout::{Alignment, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Clear, Paragraph, Wrap};
use ratatui::Frame;

use ratatui_image::Image;

use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind, PlannedPair};
use crate::tui::app::{ImageSlot, Shown, State};
use crate::tui::graphics::{Marker, ProtoKey, ProtoSlot};
use crate::tui::halfblock::{self, Fit, Half};
use crate::tui::keys::KEYS;

/// Smallest usable terminal, in cells.
pub const MIN_WIDTH: u16 = 60;
pub const MIN_HEIGHT: u16 = 16;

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

fn answer_text(a: Answer) -> &'static str {
    match a {
        Answer::Ordinal(Ordinal::AMore) => "A more traversable",
        Answer::Ordinal(Ordinal::BMore) => "B more traversable",
        Answer::Ordinal(Ordinal::Equal) => "equal",
        Answer::Skip => "skipped",
    }
}

/// An image panel: a caption row and the picture below it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Panel {
    pub caption: Rect,
    pub picture: Rect,
}

fn panel(r: Rect) -> Panel {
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

pub fn draw(state: &State, frame: &mut Frame) {
    let area = frame.area();
    if area.width < MIN_WIDTH || area.height < MIN_HEIGHT {
        draw_too_small(frame, area);
        return;
    }
    let shown = state.shown();
    let kind = shown.map_or(PairKind::Intra, |s| s.pair.kind);
    let lay = layout(area, kind, state.loupe);
    draw_title(state, shown, frame, lay.title);
    draw_status(state, shown, frame, lay.status, lay.hints);
    match shown {
        Some(s) => draw_pair(state, s, frame, &lay),
        None => {
            let text = format!(
                "All {} pairs are done. [ reviews this session's labels, u undoes the last, q quits.",
                state.total
            );
            let mid = Rect::new(
                lay.body.x,
                lay.body.y + lay.body.height / 2,
                lay.body.width,
                1,
            );
            frame.render_widget(Paragraph::new(text).alignment(Alignment::Center), mid);
        }
    }
    if state.help {
        draw_help(frame, lay.body);
    }
}

fn draw_too_small(frame: &mut Frame, area: Rect) {
    let text = vec![
        Line::from(format!(
            "Terminal too small: {} x {}.",
            area.width, area.height
        )),
        Line::from(format!("Enlarge to at least {MIN_WIDTH} x {MIN_HEIGHT}.")),
        Line::from("(q quits; labels so far are saved)"),
    ];
    let y = area.y + area.height.saturating_sub(3) / 2;
    let r = Rect::new(area.x, y, area.width, area.height.min(3));
    frame.render_widget(
        Paragraph::new(text)
            .alignment(Alignment::Center)
            .wrap(Wrap { trim: true }),
        r,
    );
}

fn draw_title(state: &State, shown: Option<Shown>, frame: &mut Frame, r: Rect) {
    let bold = Style::default().add_modifier(Modifier::BOLD);
    let mut spans = vec![
        Span::styled(" wrizz label ", bold.fg(Color::Black).bg(Color::Cyan)),
        Span::raw(format!(" {} ", state.annotator)),
    ];
    if let Some(s) = shown {
        spans.push(Span::raw(format!("· {} pair {} ", s.pair.kind, s.pair.id)));
        if s.pair.overlap {
            spans.push(Span::raw("· overlap "));
        }
        if let Some(i) = s.reviewing {
            spans.push(Span::styled(
                format!(
                    " REVIEW {}/{}: {} (answer again to re-label) ",
                    i + 1,
                    state.history().len(),
                    answer_text(s.answer.unwrap_or(Answer::Skip))
                ),
                bold.fg(Color::Black).bg(Color::Yellow),
            ));
        } else if let Some(prev) = s.answer {
            spans.push(Span::styled(
                format!(" UNDONE: was {} ", answer_text(prev)),
                bold.fg(Color::Black).bg(Color::Yellow),
            ));
        }
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), r);
}

fn fmt_minutes(m: f64) -> String {
    let m = m.round() as u64;
    if m >= 60 {
        format!("{}h{:02}m", m / 60, m % 60)
    } else {
        format!("{m}m")
    }
}

fn draw_status(state: &State, shown: Option<Shown>, frame: &mut Frame, r: Rect, hints: Rect) {
    let rate = state
        .rate_per_min(state.now_ms)
        .map_or("-".to_string(), |r| format!("{r:.1}"));
    let eta = state
        .eta_min(state.now_ms)
        .map_or("-".to_string(), fmt_minutes);
    let mut text = format!(
        " {}/{} done · {} labels/min · ETA {} ",
        state.done(),
        state.total,
        rate,
        eta
    );
    if let Some(s) = shown {
        text.push_str(&format!("· {} ", s.pair.kind));
    }
    let mut spans = vec![Span::styled(
        text,
        Style::default().fg(Color::Black).bg(Color::Gray),
    )];
    if let Some(m) = &state.message {
        spans.push(Span::styled(
            format!(" {m} "),
            Style::default()
                .fg(Color::Yellow)
                .add_modifier(Modifier::BOLD),
        ));
    }
    frame.render_widget(Paragraph::new(Line::from(spans)), r);
    let hint_text: Vec<&str> = KEYS.iter().filter_map(|b| b.hint).collect();
    frame.render_widget(
        Paragraph::new(format!(" {}", hint_text.join("  ")))
            .style(Style::default().fg(Color::DarkGray)),
        hints,
    );
}

/// A point to mark: its endpoint, crosshair colour and letter.
type Mark<'a> = (&'a Endpoint, Rgb<u8>, &'static str);

/// The image panels of `pair` in `lay`, each with the points marked on it: one panel with A and
/// B for an intra pair, A's and B's panels for a cross pair.
fn image_groups<'a>(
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

fn proto_key(name: &str, picture: Rect, marks: &[Mark]) -> ProtoKey {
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
    if state.graphics.is_none() || area.width < MIN_WIDTH || area.height < MIN_HEIGHT {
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

fn draw_pair(state: &State, s: Shown, frame: &mut Frame, lay: &Layout) {
    let groups = image_groups(s.pair, s.answer, lay);
    for (panel, marks) in &groups {
        let name = &marks[0].0.image;
        let caption = match s.pair.kind {
            PairKind::Intra => name.clone(),
            PairKind::Cross => format!("{} · {}", marks[0].2, name),
        };
        frame.render_widget(
            Paragraph::new(caption).style(Style::default().fg(Color::Gray)),
            panel.caption,
        );
        draw_image(state, frame, panel.picture, name, marks);
    }
    if let Some(loupes) = &lay.loupes {
        let (color_a, color_b) = marker_colors(s.answer);
        let points = [(&s.pair.a, color_a, "A"), (&s.pair.b, color_b, "B")];
        for (panel, (ep, color, letter)) in loupes.iter().zip(points) {
            frame.render_widget(
                Paragraph::new(format!("{letter} zoom")).style(Style::default().fg(Color::Gray)),
                panel.caption,
            );
            draw_loupe(state, frame, panel.picture, ep, color);
        }
    }
}

fn placeholder(frame: &mut Frame, r: Rect, lines: Vec<Line>) {
    let y = r.y + r.height.saturating_sub(lines.len() as u16) / 2;
    let rr = Rect::new(r.x, y, r.width, (lines.len() as u16).min(r.height));
    frame.render_widget(
        Paragraph::new(lines)
            .alignment(Alignment::Center)
            .wrap(Wrap { trim: true }),
        rr,
    );
}

fn draw_image(state: &State, frame: &mut Frame, r: Rect, name: &str, marks: &[Mark]) {
    let pic = match state.images.get(name) {
        Some(ImageSlot::Ready(p)) => p,
        Some(ImageSlot::Failed(why)) => {
            placeholder(
                frame,
                r,
                vec![
                    Line::styled(
                        format!("cannot show {name}"),
                        Style::default().fg(Color::Red).add_modifier(Modifier::BOLD),
                    ),
                    Line::from(why.clone()),
                    Line::from("press x to skip this pair"),
                ],
            );
            return;
        }
        Some(ImageSlot::Loading) | None => {
            placeholder(frame, r, vec![Line::from(format!("loading {name} ..."))]);
            return;
        }
    };
    // Full resolution when a protocol image is ready (not under the help screen: sixel and
    // iTerm2 pixels would cover it); half-blocks until then.
    if state.graphics.is_some() && !state.help {
        if let Some(ProtoSlot::Ready(p)) = state.protocols.get(&proto_key(name, r, marks)) {
            frame.render_widget(Image::new(&p.protocol), p.rect);
            return;
        }
    }
    let Some(fit) = Fit::new(pic.src.width(), pic.src.height(), r) else {
        return;
    };
    let mut img = pic.fitted(&fit).into_owned();
    let arm = halfblock::arm_for(fit.px_w, fit.px_h);
    let points: Vec<_> = marks
        .iter()
        .map(|(ep, color, _)| {
            let (px, py) = fit.point_to_pixel(ep.point());
            halfblock::draw_crosshair(&mut img, px, py, *color, arm);
            (px, py)
        })
        .collect();
    halfblock::paint(frame.buffer_mut(), &fit, &img, state.color_mode);
    // Letters beside the crosshairs, up and to the right (or down-left near the edge).
    for ((px, py), (_, color, letter)) in points.into_iter().zip(marks) {
        let (col, row, _) = fit.pixel_to_cell(px, py);
        let step = (arm as u16 / 2).max(1) + 1;
        let (lx, ly) = if col + step < r.right() && row >= r.y + step {
            (col + step, row - step)
        } else {
            (
                col.saturating_sub(step).max(r.x),
                (row + step).min(r.bottom() - 1),
            )
        };
        if let Some(cell) = frame.buffer_mut().cell_mut((lx, ly)) {
            cell.set_symbol(letter)
                .set_fg(Color::Black)
                .set_bg(state.color_mode.color(*color))
                .modifier = Modifier::BOLD;
        }
    }
}

fn draw_loupe(state: &State, frame: &mut Frame, r: Rect, ep: &Endpoint, color: Rgb<u8>) {
    let Some(ImageSlot::Ready(pic)) = state.images.get(&ep.image) else {
        return;
    };
    if r.width == 0 || r.height == 0 {
        return;
    }
    let (w, h) = (r.width as u32, 2 * r.height as u32);
    let (mut img, (px, py)) = halfblock::loupe(&pic.src, ep.point(), w, h);
    halfblock::draw_crosshair(&mut img, px, py, color, halfblock::arm_for(w, h).max(5));
    let fit = Fit {
        area: r,
        src_w: w,
        src_h: h,
        px_w: w,
        px_h: h,
        off_x: 0,
        off_y: 0,
    };
    halfblock::paint(frame.buffer_mut(), &fit, &img, state.color_mode);
}

/// The help text, generated from the key table.
pub fn help_lines() -> Vec<Line<'static>> {
    let mut lines = vec![Line::styled(
        "Which point is more traversable (easier and safer to drive over)?",
        Style::default().add_modifier(Modifier::BOLD),
    )];
    lines.push(Line::from(""));
    for b in KEYS {
        lines.push(Line::from(vec![
            Span::styled(
                format!("  {:<14}", b.label),
                Style::default().fg(Color::Cyan),
            ),
            Span::raw(b.help),
        ]));
    }
    lines.push(Line::from(""));
    lines.push(Line::from(
        "Open pair: A and B crosshairs in cyan and magenta. A labeled pair (review, undo):",
    ));
    lines.push(Line::from(
        "blue = more traversable, red = less, both yellow = equal.",
    ));
    lines.push(Line::from(
        "Every label is on disk (fsync'd) before the next pair shows.",
    ));
    lines
}

/// Whether a half-block pixel for a point is where the mapping says; used by tests and kept
/// here so the rule lives next to the drawing.
pub fn half_color(cell: &ratatui::buffer::Cell, half: Half) -> Color {
    match half {
        Half::Upper => cell.fg,
        Half::Lower => cell.bg,
    }
}

fn draw_help(frame: &mut Frame, body: Rect) {
    let lines = help_lines();
    let h = (lines.len() as u16 + 2).min(body.height);
    let w = 90.min(body.width);
    let r = Rect::new(
        body.x + (body.width - w) / 2,
        body.y + (body.height - h) / 2,
        w,
        h,
    );
    frame.render_widget(Clear, r);
    frame.render_widget(
        Paragraph::new(lines).wrap(Wrap { trim: false }).block(
            Block::default()
                .borders(Borders::ALL)
                .title(" help (? closes) "),
        ),
        r,
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tui::app::Clock;
    use crate::tui::halfblock::{rgb_to_ansi256, ColorMode, Picture};
    use crate::tui::keys::Action;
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
        let cell =
            &t.backend().buffer()[(lay.images[0].picture.x + 40, lay.images[0].picture.y + 12)];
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
        assert!(text.contains("Enlarge to at least 60 x 16"), "{text}");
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
                !(panel.y..panel.bottom())
                    .any(|y| buf[(panel.x + panel.width / 2, y)].symbol() == "▀"),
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
            assert!(format!("{}", t.backend()).contains("Enlarge to at least 60 x 16"));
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
}
