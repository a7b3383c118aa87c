//! The screen as a pure function of the state: `draw(&State, &mut Frame)`. Where things go and
//! what is marked comes from `screen`.

use image::Rgb;
use ratatui::layout::{Alignment, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Clear, Paragraph, Wrap};
use ratatui::Frame;

use ratatui_image::Image;

use crate::labels::format::{Answer, Endpoint, Ordinal, PairKind};
use crate::tui::app::{ImageSlot, Shown, State};
use crate::tui::graphics::encode::ProtoSlot;
use crate::tui::halfblock::{self, Fit, Half};
use crate::tui::keys::KEYS;
use crate::tui::screen::{image_groups, layout, marker_colors, proto_key, Layout, Mark};
use crate::tui::screen::{too_small, MIN_HEIGHT, MIN_WIDTH};

fn answer_text(a: Answer) -> &'static str {
    match a {
        Answer::Ordinal(Ordinal::AMore) => "A more traversable",
        Answer::Ordinal(Ordinal::BMore) => "B more traversable",
        Answer::Ordinal(Ordinal::Equal) => "equal",
        Answer::Skip => "skipped",
    }
}

pub fn draw(state: &State, frame: &mut Frame) {
    let area = frame.area();
    if too_small(area.width, area.height) {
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
            let text = match state.held_elsewhere() {
                0 if state.total == 1 => "The pair is done. [ reviews this session's labels, u undoes the last, q quits.".to_string(),
                0 => format!(
                    "All {} pairs are done. [ reviews this session's labels, u undoes the last, q quits.",
                    state.total
                ),
                1 => "1 pair left, held by another session: it comes here if that session quits without it. q quits.".to_string(),
                n => format!(
                    "{n} pairs left, held by other sessions: they come here if a session quits without them. q quits."
                ),
            };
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
    // The size to aim for comes first, so the smallest terminals still show it.
    let lines = [
        format!("Too small: {} x {}.", area.width, area.height),
        format!("Enlarge to {MIN_WIDTH} x {MIN_HEIGHT}."),
        "Only q works; labels so far are saved.".to_string(),
    ];
    let width = usize::from(area.width.max(1));
    let rows: usize = lines
        .iter()
        .map(|l| l.chars().count().div_ceil(width).max(1))
        .sum();
    let rows = (rows as u16).min(area.height);
    let y = area.y + area.height.saturating_sub(rows) / 2;
    frame.render_widget(
        Paragraph::new(lines.map(Line::from).to_vec())
            .alignment(Alignment::Center)
            .wrap(Wrap { trim: true }),
        // Word wrapping may take a row more than the estimate: the rest of the screen is free.
        Rect::new(area.x, y, area.width, area.height - (y - area.y)),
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
    frame.render_widget(
        Paragraph::new(hint_line(hints.width)).style(Style::default().fg(Color::DarkGray)),
        hints,
    );
}

/// The key hints that fit in `width`: the answers come first and help and quit last, and
/// what lies between (undo, review, zoom) gives way from the right; the help screen lists all.
fn hint_line(width: u16) -> String {
    let mut hints: Vec<&str> = KEYS.iter().filter_map(|b| b.hint).collect();
    let line = |h: &[&str]| format!(" {}", h.join("  "));
    const ANSWERS: usize = 4;
    const LAST: usize = 2;
    while line(&hints).chars().count() > usize::from(width) && hints.len() > ANSWERS + LAST {
        hints.remove(hints.len() - LAST - 1);
    }
    line(&hints)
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
        None => {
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
    let all = help_lines();
    // The key table matters most (the hint line leaves keys out in narrow terminals and points
    // here): when the whole text does not fit over the pair, it may cover the whole screen,
    // and then the text around the table goes.
    let keys: Vec<Line> = all.iter().filter(|l| l.spans.len() == 2).cloned().collect();
    let full = frame.area();
    let rows = |lines: &[Line], r: Rect| -> u16 {
        let inner = usize::from(90.min(r.width).saturating_sub(2).max(1));
        let wrapped: usize = lines.iter().map(|l| l.width().div_ceil(inner).max(1)).sum();
        wrapped as u16 + 2
    };
    let (lines, area) = [(&all, body), (&all, full), (&keys, body), (&keys, full)]
        .into_iter()
        .find(|(l, r)| rows(l, *r) <= r.height)
        .unwrap_or((&keys, full));
    let h = rows(lines, area).min(area.height);
    let w = 90.min(area.width);
    let r = Rect::new(
        area.x + (area.width - w) / 2,
        area.y + (area.height - h) / 2,
        w,
        h,
    );
    frame.render_widget(Clear, r);
    frame.render_widget(
        Paragraph::new(lines.clone())
            .wrap(Wrap { trim: false })
            .block(
                Block::default()
                    .borders(Borders::ALL)
                    .title(" help (? closes) "),
            ),
        r,
    );
}

#[cfg(test)]
#[path = "render_tests.rs"]
mod tests;
