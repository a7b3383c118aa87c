//! Full-resolution images through a terminal graphics protocol (kitty, sixel, iTerm2), an option
//! beside the half-block renderer, which stays the default under tmux and the fallback
//! everywhere else.
//!
//! Three parts, kept apart:
//! - choosing: [`choose`] is a pure function of the request, the environment and the answer to
//!   a bounded terminal query; [`select`] runs the query (ratatui-image's) and calls it;
//! - drawing: [`PixelFit`] places an image in a panel at the terminal's font size and
//!   [`paint_markers`] draws the crosshairs and A/B letters into the full-resolution pixels
//!   before encoding, so they are exact for every protocol;
//! - encoding: [`Encoder`] turns (image, panel, markers) into ratatui-image `Protocol`s on worker
//!   threads, ahead of the key press; the run loop moves them into `State::protocols`, and
//!   `render::draw` shows one when it is ready (half-blocks until then).

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
use image::{DynamicImage, Rgb, RgbImage};
use ratatui::layout::{Rect, Size};
use ratatui_image::picker::cap_parser::{Parser, QueryStdioOptions};
use ratatui_image::picker::{Capability, Picker, ProtocolType};
use ratatui_image::protocol::iterm2::Iterm2;
use ratatui_image::protocol::kitty::Kitty;
use ratatui_image::protocol::sixel::Sixel;
use ratatui_image::protocol::Protocol;

use crate::images::resize_rgb;
use crate::labels::format::Point;
use crate::tui::app::{ImageSlot, State};
use crate::tui::halfblock::{arm_for, Picture};

/// The longest the start-up terminal query may take: a terminal that has not answered by then
/// gets half-blocks.
pub const QUERY_TIMEOUT: Duration = Duration::from_millis(200);

/// Font size assumed when a protocol is forced and the terminal does not say its own.
pub const DEFAULT_FONT: (u16, u16) = (10, 20);

/// What `--graphics` asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Graphics {
    /// Half-blocks under tmux/screen; elsewhere ask the terminal (at most 200 ms) and use the
    /// protocol it speaks, else half-blocks.
    Auto,
    /// Always half-blocks (two pixels per cell, works everywhere).
    Halfblocks,
    /// Force the kitty graphics protocol with Unicode placeholders (kitty, Ghostty).
    Kitty,
    /// Force sixel (foot, WezTerm, mlterm, xterm -ti vt340, Windows Terminal...).
    Sixel,
    /// Force iTerm2's inline images (iTerm2, WezTerm, mintty...).
    Iterm2,
}

/// The environment variables the choice depends on.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TermEnv {
    /// `TMUX` is set and not empty.
    pub tmux: bool,
    pub term: Option<String>,
    pub term_program: Option<String>,
}

impl TermEnv {
    pub fn from_env() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        TermEnv {
            tmux: var("TMUX").is_some(),
            term: var("TERM"),
            term_program: var("TERM_PROGRAM"),
        }
    }

    /// Inside tmux or screen, where graphics need passthrough that is off by default and breaks
    /// on detach/attach: half-blocks are the safe default there.
    pub fn is_multiplexer(&self) -> bool {
        let term = self.term.as_deref().unwrap_or("");
        self.tmux
            || term.starts_with("screen")
            || term.starts_with("tmux")
            || self.term_program.as_deref() == Some("tmux")
    }
}

/// What the terminal said to the query: the protocol it speaks (None: none found) and its cell
/// size in pixels (None: not reported).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Detected {
    pub protocol: Option<ProtocolType>,
    pub font: Option<(u16, u16)>,
    /// The terminal inflates zlib-compressed kitty images (`o=z`).
    pub kitty_compression: bool,
}

/// How images are drawn for this session.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    Halfblocks { why: &'static str },
    Protocol { setup: Setup, why: &'static str },
}

impl Choice {
    pub fn setup(&self) -> Option<Setup> {
        match self {
            Choice::Protocol { setup, .. } => Some(*setup),
            Choice::Halfblocks { .. } => None,
        }
    }

    pub fn why(&self) -> &'static str {
        match self {
            Choice::Protocol { why, .. } | Choice::Halfblocks { why } => why,
        }
    }
}

/// A protocol and what encoding for it needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Setup {
    /// Never `ProtocolType::Halfblocks`: half-blocks are wrizz's own renderer.
    pub protocol: ProtocolType,
    /// Cell size in pixels (width, height).
    pub font: (u16, u16),
    /// Wrap escapes in tmux passthrough (only when a protocol is forced inside tmux).
    pub tmux_passthrough: bool,
    /// Send kitty images zlib-compressed (fewer bytes for photos, the cost is on the encoder
    /// threads); only where the terminal said it can inflate them.
    pub kitty_compression: bool,
}

impl Setup {
    /// From a ratatui-image picker (its protocol must not be half-blocks).
    pub fn from_picker(picker: &Picker) -> Option<Setup> {
        let protocol = picker.protocol_type();
        let fs = picker.font_size();
        (protocol != ProtocolType::Halfblocks && fs.width > 0 && fs.height > 0).then_some(Setup {
            protocol,
            font: (fs.width, fs.height),
            tmux_passthrough: picker.tmux_detected(),
            kitty_compression: picker
                .capabilities()
                .contains(&Capability::KittyCompression),
        })
    }

    pub fn name(&self) -> &'static str {
        protocol_name(self.protocol)
    }
}

pub fn protocol_name(p: ProtocolType) -> &'static str {
    match p {
        ProtocolType::Halfblocks => "half-blocks",
        ProtocolType::Kitty => "kitty",
        ProtocolType::Sixel => "sixel",
        ProtocolType::Iterm2 => "iTerm2",
    }
}

fn forced(g: Graphics) -> Option<ProtocolType> {
    match g {
        Graphics::Kitty => Some(ProtocolType::Kitty),
        Graphics::Sixel => Some(ProtocolType::Sixel),
        Graphics::Iterm2 => Some(ProtocolType::Iterm2),
        Graphics::Auto | Graphics::Halfblocks => None,
    }
}

/// The choice, as a pure function. `window_font` is the cell size from the window-size ioctl
/// (None if the terminal leaves its pixel fields at zero); `query` asks the terminal (bounded;
/// None: no answer in time, or no terminal) and is called only where it matters: auto outside
/// tmux/screen, or a forced protocol whose cell size the ioctl did not give.
pub fn choose(
    requested: Graphics,
    env: &TermEnv,
    window_font: Option<(u16, u16)>,
    query: impl FnOnce() -> Option<Detected>,
) -> Choice {
    let in_tmux = env.is_multiplexer();
    if let Some(protocol) = forced(requested) {
        let font = window_font
            .or_else(|| query().and_then(|d| d.font))
            .unwrap_or(DEFAULT_FONT);
        return Choice::Protocol {
            setup: Setup {
                protocol,
                font,
                tmux_passthrough: in_tmux,
                kitty_compression: false,
            },
            why: "forced by --graphics",
        };
    }
    if requested == Graphics::Halfblocks {
        return Choice::Halfblocks {
            why: "forced by --graphics",
        };
    }
    if in_tmux {
        return Choice::Halfblocks {
            why: "inside tmux/screen",
        };
    }
    match query() {
        None => Choice::Halfblocks {
            why: "the terminal did not answer the graphics query",
        },
        Some(Detected {
            protocol: Some(protocol),
            font: Some(font),
            kitty_compression,
        }) if protocol != ProtocolType::Halfblocks && font.0 > 0 && font.1 > 0 => {
            Choice::Protocol {
                setup: Setup {
                    protocol,
                    font,
                    tmux_passthrough: false,
                    kitty_compression: kitty_compression && protocol == ProtocolType::Kitty,
                },
                why: "detected",
            }
        }
        Some(Detected { font: None, .. }) => Choice::Halfblocks {
            why: "the terminal did not report its cell size",
        },
        Some(_) => Choice::Halfblocks {
            why: "the terminal speaks no graphics protocol",
        },
    }
}

/// Cell size from the window-size ioctl, if the terminal fills in the pixel fields.
pub fn window_font() -> Option<(u16, u16)> {
    let ws = crossterm::terminal::window_size().ok()?;
    if ws.width == 0 || ws.height == 0 || ws.columns == 0 || ws.rows == 0 {
        return None;
    }
    Some((ws.width / ws.columns, ws.height / ws.rows)).filter(|(w, h)| *w > 0 && *h > 0)
}

/// Asks the terminal on `stdio` (stdin/stdout when None) with ratatui-image's query, waiting at
/// most `timeout`. None: no terminal, or no answer in time.
pub fn query_terminal(
    timeout: Duration,
    stdio: Option<(std::os::fd::OwnedFd, std::os::fd::OwnedFd)>,
) -> Option<Detected> {
    let options = QueryStdioOptions {
        timeout_ms: timeout.as_millis().min(i32::MAX as u128) as i32,
        kitty_compression: true,
        stdio,
        ..QueryStdioOptions::default()
    };
    let picker = Picker::from_query_stdio_with_options(options).ok()?;
    // The picker falls back to half-blocks (and an ioctl font size) when nothing answered; a
    // reported cell size is what tells an answer apart.
    let font = picker.capabilities().iter().find_map(|c| match c {
        Capability::CellSize(Some((w, h))) => Some((*w, *h)),
        _ => None,
    });
    let answered = font.is_some()
        || picker
            .capabilities()
            .iter()
            .any(|c| matches!(c, Capability::Kitty | Capability::Sixel));
    answered.then(|| Detected {
        protocol: Some(picker.protocol_type()).filter(|p| *p != ProtocolType::Halfblocks),
        font,
        kitty_compression: picker
            .capabilities()
            .contains(&Capability::KittyCompression),
    })
}

/// The choice for this terminal and a record of whether a query went unanswered (its late reply
/// may still arrive as input: see [`LateReplies`]).
pub struct Selected {
    pub choice: Choice,
    pub late_replies: LateReplies,
}

/// Picks the graphics mode for this session. Call before raw mode and before reading events.
pub fn select(requested: Graphics) -> Selected {
    let env = TermEnv::from_env();
    let wf = window_font();
    let mut unanswered = false;
    let choice = choose(requested, &env, wf, || {
        let d = query_terminal(QUERY_TIMEOUT, None);
        unanswered = d.is_none();
        d
    });
    Selected {
        choice,
        late_replies: LateReplies::new(unanswered),
    }
}

/// A terminal that answers the query after the timeout (a slow SSH link) delivers the answer as
/// input. Its kitty part (`ESC _ G ... ESC \`) would reach the key table as Alt+'_', 'G', 'i',
/// '=' (equal!) ...: this drops everything from Alt+'_' to Alt+'\'. The other answers (device
/// attributes, cell size, status) are escape sequences crossterm already drops.
#[derive(Clone, Debug, Default)]
pub struct LateReplies {
    active: bool,
    inside: usize,
}

impl LateReplies {
    pub fn new(active: bool) -> Self {
        LateReplies { active, inside: 0 }
    }

    /// True when `key` belongs to a late reply and must be ignored.
    pub fn swallow(&mut self, key: &KeyEvent) -> bool {
        if !self.active {
            return false;
        }
        let alt = key.modifiers.contains(KeyModifiers::ALT);
        if self.inside > 0 {
            self.inside += 1;
            // The reply is short; a missing terminator must not eat the session's keys.
            if (alt && key.code == KeyCode::Char('\\')) || self.inside > 64 {
                self.inside = 0;
            }
            return true;
        }
        if alt && key.code == KeyCode::Char('_') {
            self.inside = 1;
            return true;
        }
        false
    }
}

/// Where an image lands in a panel at full resolution: the panel's pixel grid is
/// `area.width * font.0` x `area.height * font.1`; the image is scaled to fit, centred, and
/// drawn on a canvas of whole cells (`rect`), padded inside by less than a cell.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PixelFit {
    pub area: Rect,
    pub font: (u16, u16),
    pub src_w: u32,
    pub src_h: u32,
    /// The scaled image, in pixels.
    pub img_w: u32,
    pub img_h: u32,
    /// The cells the canvas covers.
    pub rect: Rect,
    /// The image's offset inside the canvas, in pixels.
    pub pad_x: u32,
    pub pad_y: u32,
}

impl PixelFit {
    pub fn new(src_w: u32, src_h: u32, area: Rect, font: (u16, u16)) -> Option<PixelFit> {
        let (fw, fh) = (font.0 as u32, font.1 as u32);
        let gw = area.width as u32 * fw;
        let gh = area.height as u32 * fh;
        if src_w == 0 || src_h == 0 || gw == 0 || gh == 0 {
            return None;
        }
        let scale = (gw as f64 / src_w as f64).min(gh as f64 / src_h as f64);
        let img_w = ((src_w as f64 * scale).round() as u32).clamp(1, gw);
        let img_h = ((src_h as f64 * scale).round() as u32).clamp(1, gh);
        let cells_w = img_w.div_ceil(fw).min(area.width as u32) as u16;
        let cells_h = img_h.div_ceil(fh).min(area.height as u32) as u16;
        let rect = Rect::new(
            area.x + (area.width - cells_w) / 2,
            area.y + (area.height - cells_h) / 2,
            cells_w,
            cells_h,
        );
        Some(PixelFit {
            area,
            font,
            src_w,
            src_h,
            img_w,
            img_h,
            rect,
            pad_x: (cells_w as u32 * fw - img_w) / 2,
            pad_y: (cells_h as u32 * fh - img_h) / 2,
        })
    }

    pub fn canvas_size(&self) -> (u32, u32) {
        (
            self.rect.width as u32 * self.font.0 as u32,
            self.rect.height as u32 * self.font.1 as u32,
        )
    }

    /// The canvas pixel at the centre of source pixel `p` (one source pixel spans several
    /// canvas pixels when the image is enlarged).
    pub fn point_to_pixel(&self, p: Point) -> (u32, u32) {
        let map = |v: u32, src: u32, dst: u32| {
            (((2 * v as u64 + 1) * dst as u64) / (2 * src as u64)) as u32
        };
        (
            self.pad_x + map(p.x, self.src_w, self.img_w).min(self.img_w - 1),
            self.pad_y + map(p.y, self.src_h, self.img_h).min(self.img_h - 1),
        )
    }
}

/// A point to mark on a protocol image: source coordinates, colour, letter.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Marker {
    pub x: u32,
    pub y: u32,
    pub color: [u8; 3],
    pub letter: char,
}

/// One protocol image: an image in a panel with its markers. Equal keys give equal pixels.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct ProtoKey {
    pub image: String,
    pub panel: Rect,
    pub markers: Vec<Marker>,
}

/// An encoded image, ready for ratatui-image's `Image` widget at `rect`.
pub struct ProtoImage {
    pub protocol: Protocol,
    pub rect: Rect,
    /// The kitty image id, so the image can be deleted from the terminal's memory.
    pub kitty_id: Option<u32>,
}

impl std::fmt::Debug for ProtoImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ProtoImage")
            .field("rect", &self.rect)
            .field("kitty_id", &self.kitty_id)
            .finish_non_exhaustive()
    }
}

/// A protocol image as the encoder delivers it. Failed: the image is drawn with half-blocks.
#[derive(Clone, Debug)]
pub enum ProtoSlot {
    Ready(Arc<ProtoImage>),
    Failed(String),
}

const GLYPH_A: [u8; 7] = [
    0b01110, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001,
];
const GLYPH_B: [u8; 7] = [
    0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110,
];

fn fill(img: &mut RgbImage, x0: i64, y0: i64, w: i64, h: i64, color: Rgb<u8>) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..(y0 + h).min(ih) {
        for x in x0.max(0)..(x0 + w).min(iw) {
            img.put_pixel(x as u32, y as u32, color);
        }
    }
}

/// Crosshair geometry at full resolution, in pixels: the half-block crosshair's shape scaled to
/// the cell size (arms `arm` long starting `gap` from the point, `thick` wide).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CrossGeometry {
    pub thick: u32,
    pub gap: u32,
    pub arm: u32,
}

impl CrossGeometry {
    pub fn for_fit(fit: &PixelFit) -> Self {
        let fw = fit.font.0 as u32;
        // The half-block arm is counted in half-block pixels, one column (one cell width) wide.
        let cols = fit.img_w.div_ceil(fw);
        let half_rows = (2 * fit.img_h).div_ceil(fit.font.1 as u32);
        CrossGeometry {
            thick: (fw / 4).max(1),
            gap: fw.max(2),
            arm: arm_for(cols, half_rows) * fw,
        }
    }
}

/// Draws a crosshair (a dot on the point, four arms with a gap, a one-pixel dark outline so it
/// shows on any ground) at canvas pixel (px, py).
pub fn draw_crosshair_full(img: &mut RgbImage, px: u32, py: u32, color: Rgb<u8>, g: CrossGeometry) {
    let (cx, cy) = (px as i64, py as i64);
    let t = g.thick as i64;
    let lo = -(t - 1) / 2;
    let (gap, arm) = (g.gap as i64, g.arm.max(g.gap + 1) as i64);
    let outline = Rgb([0, 0, 0]);
    for (c, grow) in [(outline, 1), (color, 0)] {
        fill(
            img,
            cx + lo - grow,
            cy + lo - grow,
            t + 2 * grow,
            t + 2 * grow,
            c,
        );
        let len = arm - gap + 1;
        fill(
            img,
            cx + gap - grow,
            cy + lo - grow,
            len + 2 * grow,
            t + 2 * grow,
            c,
        );
        fill(
            img,
            cx - arm - grow,
            cy + lo - grow,
            len + 2 * grow,
            t + 2 * grow,
            c,
        );
        fill(
            img,
            cx + lo - grow,
            cy + gap - grow,
            t + 2 * grow,
            len + 2 * grow,
            c,
        );
        fill(
            img,
            cx + lo - grow,
            cy - arm - grow,
            t + 2 * grow,
            len + 2 * grow,
            c,
        );
    }
}

/// Draws a one-cell label (black letter on `color`) whose box is centred at (cx, cy), moved
/// inside the canvas if it would cross an edge.
fn draw_letter(
    img: &mut RgbImage,
    cx: i64,
    cy: i64,
    letter: char,
    color: Rgb<u8>,
    font: (u16, u16),
) {
    let (bw, bh) = (font.0 as i64, font.1 as i64);
    let x0 = (cx - bw / 2).clamp(0, (img.width() as i64 - bw).max(0));
    let y0 = (cy - bh / 2).clamp(0, (img.height() as i64 - bh).max(0));
    fill(img, x0, y0, bw, bh, color);
    let glyph = match letter {
        'A' => GLYPH_A,
        _ => GLYPH_B,
    };
    let s = ((bw - 2) / 5).min((bh - 2) / 7).max(1);
    let gx = x0 + (bw - 5 * s) / 2;
    let gy = y0 + (bh - 7 * s) / 2;
    for (row, bits) in glyph.iter().enumerate() {
        for col in 0..5 {
            if bits & (1 << (4 - col)) != 0 {
                fill(img, gx + col * s, gy + row as i64 * s, s, s, Rgb([0, 0, 0]));
            }
        }
    }
}

/// Paints the markers into a canvas laid out by `fit`: a crosshair on each point and its letter
/// beside it, up and to the right (down and to the left near the edge), as the half-block path.
pub fn paint_markers(canvas: &mut RgbImage, fit: &PixelFit, markers: &[Marker]) {
    let g = CrossGeometry::for_fit(fit);
    let points: Vec<_> = markers
        .iter()
        .map(|m| {
            let (px, py) = fit.point_to_pixel(Point::new(m.x, m.y));
            draw_crosshair_full(canvas, px, py, Rgb(m.color), g);
            (px, py)
        })
        .collect();
    // Letters last, so one point's crosshair never hides the other's letter.
    let (fw, fh) = (fit.font.0 as i64, fit.font.1 as i64);
    let arm_cells = (g.arm as i64 / fw).max(1);
    let step = (arm_cells / 2).max(1) + 1;
    for (m, (px, py)) in markers.iter().zip(points) {
        let (px, py) = (px as i64, py as i64);
        let (w, _) = fit.canvas_size();
        let (cx, cy) = if px + step * fw + fw / 2 <= w as i64 && py - step * fh - fh / 2 >= 0 {
            (px + step * fw, py - step * fh)
        } else {
            (px - step * fw, py + step * fh)
        };
        draw_letter(canvas, cx, cy, m.letter, Rgb(m.color), fit.font);
    }
}

/// The full-resolution canvas for `key`: the image resized into its panel, markers painted.
pub fn canvas_for(pic: &Picture, key: &ProtoKey, font: (u16, u16)) -> Option<(RgbImage, PixelFit)> {
    let fit = PixelFit::new(pic.src.width(), pic.src.height(), key.panel, font)?;
    let (w, h) = fit.canvas_size();
    let mut canvas = RgbImage::new(w, h);
    let resized = resize_rgb(&pic.src, fit.img_w, fit.img_h);
    image::imageops::replace(&mut canvas, &resized, fit.pad_x as i64, fit.pad_y as i64);
    paint_markers(&mut canvas, &fit, &key.markers);
    Some((canvas, fit))
}

/// The pixels per cell to draw a kitty canvas at. Kitty scales an image to the cells it is
/// given, so a source smaller than the panel need not be enlarged before sending: the canvas is
/// drawn at a smaller cell size of exactly the same aspect (`font` times k/gcd), no smaller than
/// the source's own resolution nor than 8 pixels wide (the A/B letters need that).
pub fn kitty_font(font: (u16, u16), src_w: u32, src_h: u32, panel: Rect) -> (u16, u16) {
    let Some(full) = PixelFit::new(src_w, src_h, panel, font) else {
        return font;
    };
    let need = (src_w as f64 / full.img_w as f64).max(src_h as f64 / full.img_h as f64);
    if need >= 1.0 {
        return font;
    }
    let (fw, fh) = (font.0 as u32, font.1 as u32);
    let gcd = {
        let (mut a, mut b) = (fw, fh);
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a.max(1)
    };
    let step_w = fw / gcd;
    let k_source = (gcd as f64 * need).ceil() as u32;
    let k_letters = 8u32.min(fw).div_ceil(step_w);
    let k = k_source.max(k_letters).clamp(1, gcd);
    ((step_w * k) as u16, (fh / gcd * k) as u16)
}

/// Encodes `key`'s canvas for `setup`'s protocol. `kitty_id` names a kitty image (non-zero).
pub fn encode(
    setup: &Setup,
    pic: &Picture,
    key: &ProtoKey,
    kitty_id: u32,
) -> Result<ProtoImage, String> {
    let font = match setup.protocol {
        ProtocolType::Kitty => kitty_font(setup.font, pic.src.width(), pic.src.height(), key.panel),
        _ => setup.font,
    };
    let (canvas, fit) =
        canvas_for(pic, key, font).ok_or_else(|| "the panel is empty".to_string())?;
    let size = Size::new(fit.rect.width, fit.rect.height);
    let img = DynamicImage::ImageRgb8(canvas);
    let tmux = setup.tmux_passthrough;
    let err = |e: ratatui_image::errors::Errors| format!("{} encoding failed: {e}", setup.name());
    let (protocol, kitty_id) = match setup.protocol {
        ProtocolType::Kitty => (
            Protocol::Kitty(
                Kitty::new(img, size, kitty_id, tmux, setup.kitty_compression, false)
                    .map_err(err)?,
            ),
            Some(kitty_id),
        ),
        ProtocolType::Sixel => (
            Protocol::Sixel(Sixel::new(img, size, tmux).map_err(err)?),
            None,
        ),
        ProtocolType::Iterm2 => (
            Protocol::ITerm2(Iterm2::new(img, size, tmux).map_err(err)?),
            None,
        ),
        ProtocolType::Halfblocks => return Err("half-blocks are not a protocol image".into()),
    };
    Ok(ProtoImage {
        protocol,
        rect: fit.rect,
        kitty_id,
    })
}

/// The escape that deletes kitty images `ids` and frees their data (`q=2`: no reply, which
/// would arrive as input).
pub fn kitty_delete(ids: &[u32], tmux_passthrough: bool) -> String {
    let (start, esc, end) = Parser::tmux_start_escape_end(tmux_passthrough);
    let mut out = String::new();
    for id in ids {
        out.push_str(start);
        out.push_str(&format!("{esc}_Ga=d,d=I,i={id},q=2;{esc}\\"));
        out.push_str(end);
    }
    out
}

/// Encodes protocol images synchronously for every key `render::protocol_wants` lists whose
/// image is decoded (tests and benches; the run loop uses [`Encoder`]).
pub fn prepare_now(state: &mut State, area: Rect) {
    let Some(setup) = state.graphics else { return };
    for (i, key) in crate::tui::render::protocol_wants(state, area, 0)
        .into_iter()
        .enumerate()
    {
        if let Some(ImageSlot::Ready(pic)) = state.images.get(&key.image) {
            let slot = match encode(&setup, pic, &key, 1 + i as u32) {
                Ok(p) => ProtoSlot::Ready(Arc::new(p)),
                Err(e) => ProtoSlot::Failed(e),
            };
            state.protocols.insert(key, slot);
        }
    }
}

struct Job {
    key: ProtoKey,
    picture: Arc<Picture>,
    kitty_id: u32,
}

/// Protocol images encoded on worker threads, in the order asked (the pair on screen first).
pub struct Encoder {
    setup: Setup,
    jobs: Option<Sender<Job>>,
    done: Receiver<(ProtoKey, ProtoSlot)>,
    requested: HashSet<ProtoKey>,
    next_id: u32,
    /// Kitty ids handed out and not yet deleted from the terminal.
    live_ids: HashMap<ProtoKey, u32>,
    /// Kitty ids to delete before the next frame.
    dead_ids: Vec<u32>,
}

impl Encoder {
    pub fn new(setup: Setup, threads: usize) -> Self {
        let (job_tx, job_rx) = mpsc::channel::<Job>();
        let (done_tx, done_rx) = mpsc::channel();
        let job_rx = Arc::new(Mutex::new(job_rx));
        for i in 0..threads.max(1) {
            let rx = Arc::clone(&job_rx);
            let tx = done_tx.clone();
            let spawned = std::thread::Builder::new()
                .name(format!("wrizz-encode-{i}"))
                .spawn(move || loop {
                    let job = match rx.lock() {
                        Ok(guard) => guard.recv(),
                        Err(_) => return,
                    };
                    let Ok(job) = job else { return };
                    let result = std::panic::catch_unwind(|| {
                        encode(&setup, &job.picture, &job.key, job.kitty_id)
                    })
                    .unwrap_or_else(|_| Err("the encoder crashed on this image".into()));
                    let slot = match result {
                        Ok(p) => ProtoSlot::Ready(Arc::new(p)),
                        Err(e) => ProtoSlot::Failed(e),
                    };
                    if tx.send((job.key, slot)).is_err() {
                        return;
                    }
                });
            // Without workers nothing is encoded and every image stays in half-blocks.
            if spawned.is_err() {
                break;
            }
        }
        Encoder {
            setup,
            jobs: Some(job_tx),
            done: done_rx,
            requested: HashSet::new(),
            // Random, so two sessions in one kitty window do not reuse each other's ids.
            next_id: rand::random::<u32>() % 0x7000_0000 + 0x0100_0000,
            live_ids: HashMap::new(),
            dead_ids: Vec::new(),
        }
    }

    /// Asks for the protocol images the screen and the next `lookahead` pairs need, moves
    /// finished ones into `state`, drops unwanted ones. True when `state` changed.
    pub fn sync(&mut self, state: &mut State, area: Rect, lookahead: usize) -> bool {
        let wanted = crate::tui::render::protocol_wants(state, area, lookahead);
        for key in &wanted {
            if self.requested.contains(key) {
                continue;
            }
            let Some(ImageSlot::Ready(pic)) = state.images.get(&key.image) else {
                continue;
            };
            let kitty_id = self.next_id;
            self.next_id = self.next_id.wrapping_add(1).max(1);
            if self.setup.protocol == ProtocolType::Kitty {
                self.live_ids.insert(key.clone(), kitty_id);
            }
            self.requested.insert(key.clone());
            if let Some(tx) = &self.jobs {
                let _ = tx.send(Job {
                    key: key.clone(),
                    picture: Arc::clone(pic),
                    kitty_id,
                });
            }
        }
        let wanted: HashSet<ProtoKey> = wanted.into_iter().collect();
        let mut changed = false;
        for (key, slot) in self.done.try_iter() {
            if wanted.contains(&key) {
                state.protocols.insert(key, slot);
                changed = true;
            }
        }
        let before = state.protocols.len();
        state.protocols.retain(|k, _| wanted.contains(k));
        changed |= state.protocols.len() != before;
        self.requested.retain(|k| wanted.contains(k));
        let dead: Vec<ProtoKey> = self
            .live_ids
            .keys()
            .filter(|k| !wanted.contains(*k))
            .cloned()
            .collect();
        for k in dead {
            if let Some(id) = self.live_ids.remove(&k) {
                self.dead_ids.push(id);
            }
        }
        changed
    }

    /// Whether an image the screen needs is still being encoded.
    pub fn busy(&self, state: &State) -> bool {
        self.requested
            .iter()
            .any(|k| !state.protocols.contains_key(k))
    }

    /// Writes the deletes for kitty images no longer wanted (frees the terminal's memory).
    pub fn write_deletes(&mut self, out: &mut impl Write) -> std::io::Result<()> {
        if self.dead_ids.is_empty() {
            return Ok(());
        }
        let seq = kitty_delete(&self.dead_ids, self.setup.tmux_passthrough);
        self.dead_ids.clear();
        out.write_all(seq.as_bytes())
    }

    /// At quit: deletes every kitty image this session made, so none stays in the terminal.
    pub fn cleanup(&mut self, out: &mut impl Write) -> std::io::Result<()> {
        self.dead_ids
            .extend(self.live_ids.drain().map(|(_, id)| id));
        self.write_deletes(out)?;
        out.flush()
    }
}

impl Drop for Encoder {
    fn drop(&mut self) {
        // Closing the channel ends the workers after their current image; not joined, so
        // quitting never waits on an encode.
        self.jobs.take();
    }
}

/// A pseudo-terminal for tests and benches: the slave side as the query's stdin/stdout, the
/// master side as the "terminal" (silent, or answering from a script).
#[doc(hidden)]
#[cfg(unix)]
pub mod testpty {
    use std::fs::File;
    use std::os::fd::{FromRawFd, OwnedFd};

    /// (master, slave stdin, slave stdout), with no window size.
    pub fn open() -> (File, OwnedFd, OwnedFd) {
        open_sized(0, 0, 0, 0)
    }

    /// As `open`, the window `cols` x `rows` cells and `px_w` x `px_h` pixels.
    pub fn open_sized(cols: u16, rows: u16, px_w: u16, px_h: u16) -> (File, OwnedFd, OwnedFd) {
        let (mut master, mut slave) = (0, 0);
        let ws = libc::winsize {
            ws_row: rows,
            ws_col: cols,
            ws_xpixel: px_w,
            ws_ypixel: px_h,
        };
        // SAFETY: openpty writes two new descriptors into the two ints; name and termios are
        // left at their defaults.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                std::ptr::null_mut(),
                std::ptr::null(),
                &ws,
            )
        };
        assert_eq!(rc, 0, "openpty failed");
        // SAFETY: both descriptors are fresh and owned by nothing else.
        let (master, slave) = unsafe { (File::from_raw_fd(master), OwnedFd::from_raw_fd(slave)) };
        let slave_out = slave.try_clone().expect("dup the pty slave");
        (master, slave, slave_out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crossterm::event::KeyEventKind;
    use std::io::Read;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::Instant;

    fn env(tmux: bool, term: &str) -> TermEnv {
        TermEnv {
            tmux,
            term: Some(term.to_string()),
            term_program: None,
        }
    }

    const KITTY_10X20: Detected = Detected {
        protocol: Some(ProtocolType::Kitty),
        font: Some((10, 20)),
        kitty_compression: false,
    };

    /// `choose` with a query that records whether it was asked.
    fn run(
        req: Graphics,
        e: &TermEnv,
        wf: Option<(u16, u16)>,
        answer: Option<Detected>,
    ) -> (Choice, bool) {
        let asked = AtomicBool::new(false);
        let c = choose(req, e, wf, || {
            asked.store(true, Ordering::SeqCst);
            answer
        });
        (c, asked.load(Ordering::SeqCst))
    }

    #[test]
    fn auto_under_tmux_or_screen_is_halfblocks_without_asking() {
        for e in [
            env(true, "xterm-256color"),
            env(false, "screen-256color"),
            env(false, "tmux-256color"),
            TermEnv {
                tmux: false,
                term: Some("xterm-kitty".into()),
                term_program: Some("tmux".into()),
            },
        ] {
            let (c, asked) = run(Graphics::Auto, &e, Some((10, 20)), Some(KITTY_10X20));
            assert_eq!(
                c,
                Choice::Halfblocks {
                    why: "inside tmux/screen"
                },
                "{e:?}"
            );
            assert!(
                !asked,
                "{e:?}: the terminal was queried under a multiplexer"
            );
        }
    }

    #[test]
    fn auto_outside_tmux_follows_the_query() {
        let e = env(false, "xterm-kitty");
        let (c, asked) = run(Graphics::Auto, &e, None, Some(KITTY_10X20));
        assert!(asked);
        let setup = c.setup().expect("kitty detected");
        assert_eq!(
            (setup.protocol, setup.font),
            (ProtocolType::Kitty, (10, 20))
        );
        assert!(!setup.tmux_passthrough);
        // No answer in time (or no terminal): half-blocks.
        let (c, _) = run(Graphics::Auto, &e, Some((10, 20)), None);
        assert!(matches!(c, Choice::Halfblocks { .. }), "{c:?}");
        assert!(c.why().contains("did not answer"));
        // An answer without a protocol, or without a cell size: half-blocks.
        for d in [
            Detected {
                protocol: None,
                font: Some((9, 18)),
                kitty_compression: false,
            },
            Detected {
                protocol: Some(ProtocolType::Sixel),
                font: None,
                kitty_compression: false,
            },
            Detected {
                protocol: Some(ProtocolType::Sixel),
                font: Some((0, 18)),
                kitty_compression: false,
            },
        ] {
            let (c, _) = run(Graphics::Auto, &e, None, Some(d));
            assert!(c.setup().is_none(), "{d:?} gave {c:?}");
        }
        let sixel = Detected {
            protocol: Some(ProtocolType::Sixel),
            font: Some((9, 18)),
            kitty_compression: false,
        };
        let (c, _) = run(Graphics::Auto, &e, None, Some(sixel));
        assert_eq!(c.setup().map(|s| s.protocol), Some(ProtocolType::Sixel));
    }

    #[test]
    fn forced_modes_skip_detection() {
        let e = env(false, "xterm");
        let (c, asked) = run(Graphics::Halfblocks, &e, None, Some(KITTY_10X20));
        assert!(c.setup().is_none() && !asked);
        // A forced protocol with a window font: no query at all.
        let (c, asked) = run(Graphics::Sixel, &e, Some((8, 16)), Some(KITTY_10X20));
        assert!(!asked);
        let s = c.setup().unwrap();
        assert_eq!((s.protocol, s.font), (ProtocolType::Sixel, (8, 16)));
        // Without one, the query's font, else the default; the protocol stays the forced one.
        let (c, asked) = run(Graphics::Iterm2, &e, None, Some(KITTY_10X20));
        assert!(asked);
        let s = c.setup().unwrap();
        assert_eq!((s.protocol, s.font), (ProtocolType::Iterm2, (10, 20)));
        let (c, _) = run(Graphics::Kitty, &e, None, None);
        assert_eq!(c.setup().unwrap().font, DEFAULT_FONT);
        // Forced inside tmux: the escapes go through passthrough.
        let (c, _) = run(Graphics::Kitty, &env(true, "screen"), Some((8, 16)), None);
        assert!(c.setup().unwrap().tmux_passthrough);
    }

    #[test]
    fn the_real_query_times_out_on_a_silent_terminal() {
        let (_master, stdin, stdout) = testpty::open();
        let t0 = Instant::now();
        assert_eq!(query_terminal(QUERY_TIMEOUT, Some((stdin, stdout))), None);
        // Not a speed goal: proof that our bound, not ratatui-image's 2 s default, applied.
        assert!(
            t0.elapsed() < Duration::from_millis(1500),
            "{:?}",
            t0.elapsed()
        );
    }

    #[test]
    fn the_real_query_detects_a_kitty_terminal() {
        let (mut master, stdin, stdout) = testpty::open();
        let term = std::thread::spawn(move || {
            // Read the query up to its final status request (ESC [ 5 n), then answer as kitty.
            let mut got = Vec::new();
            let mut buf = [0u8; 256];
            while !got.windows(4).any(|w| w == b"\x1b[5n") {
                let n = master.read(&mut buf).unwrap();
                got.extend_from_slice(&buf[..n]);
            }
            master
                .write_all(b"\x1b_Gi=31;OK\x1b\\\x1b_Gi=32;OK\x1b\\\x1b[?62;4c\x1b[6;20;10t\x1b[0n")
                .unwrap();
            (master, got)
        });
        let d = query_terminal(Duration::from_secs(5), Some((stdin, stdout)));
        let (_master, query) = term.join().unwrap();
        assert!(
            query.windows(3).any(|w| w == b"\x1b_G"),
            "no kitty query sent"
        );
        assert!(
            query.windows(3).any(|w| w == b"o=z"),
            "no compression probe"
        );
        let want = Detected {
            kitty_compression: true,
            ..KITTY_10X20
        };
        assert_eq!(d, Some(want));
        // A terminal that inflates zlib gets compressed kitty images.
        let c = choose(Graphics::Auto, &TermEnv::default(), None, || d);
        assert!(c.setup().unwrap().kitty_compression);
    }

    fn key(code: KeyCode, alt: bool) -> KeyEvent {
        let mods = if alt {
            KeyModifiers::ALT
        } else {
            KeyModifiers::NONE
        };
        KeyEvent::new_with_kind(code, mods, KeyEventKind::Press)
    }

    #[test]
    fn a_late_kitty_reply_is_not_taken_for_keys() {
        // ESC _ G i = 3 1 ; O K ESC \  as crossterm delivers it.
        let mut reply = vec![key(KeyCode::Char('_'), true)];
        reply.extend("Gi=31;OK".chars().map(|c| key(KeyCode::Char(c), false)));
        reply.push(key(KeyCode::Char('\\'), true));
        let mut f = LateReplies::new(true);
        assert!(
            !f.swallow(&key(KeyCode::Char('d'), false)),
            "a key before it"
        );
        for k in &reply {
            assert!(f.swallow(k), "{k:?} got through");
        }
        assert!(
            !f.swallow(&key(KeyCode::Char('='), false)),
            "a key after it"
        );
        // Without an unanswered query nothing is filtered.
        let mut f = LateReplies::new(false);
        assert!(reply.iter().all(|k| !f.swallow(k)));
    }

    #[test]
    fn fit_places_the_image_on_whole_cells() {
        // 64x48 into 40x12 cells of 10x20 px = 400x240 px: height-bound, 320x240, 32 cells.
        let f = PixelFit::new(64, 48, Rect::new(2, 3, 40, 12), (10, 20)).unwrap();
        assert_eq!((f.img_w, f.img_h), (320, 240));
        assert_eq!(f.rect, Rect::new(6, 3, 32, 12));
        assert_eq!((f.pad_x, f.pad_y, f.canvas_size()), (0, 0, (320, 240)));
        // Source pixels are 5x5 canvas pixels here: a point maps to its block's centre.
        assert_eq!(f.point_to_pixel(Point::new(0, 0)), (2, 2));
        assert_eq!(f.point_to_pixel(Point::new(10, 40)), (52, 202));
        assert_eq!(f.point_to_pixel(Point::new(63, 47)), (317, 237));
        // A size that is not a whole number of cells is padded inside its last cell.
        let f = PixelFit::new(100, 100, Rect::new(0, 0, 40, 10), (9, 17)).unwrap();
        assert_eq!((f.img_w, f.img_h), (170, 170));
        assert_eq!(f.rect.width, 19);
        assert_eq!(f.pad_x, (19 * 9 - 170) / 2);
        assert!(PixelFit::new(10, 10, Rect::new(0, 0, 0, 5), (10, 20)).is_none());
    }

    #[test]
    fn crosshairs_and_letters_are_painted_at_full_resolution() {
        let ground = Rgb([0, 60, 20]);
        let pic = Picture::new(RgbImage::from_pixel(64, 48, ground));
        let a = Marker {
            x: 10,
            y: 40,
            color: [0, 230, 255],
            letter: 'A',
        };
        let b = Marker {
            x: 50,
            y: 7,
            color: [255, 70, 255],
            letter: 'B',
        };
        let key = ProtoKey {
            image: "one.png".into(),
            panel: Rect::new(0, 1, 40, 12),
            markers: vec![a.clone(), b.clone()],
        };
        let (canvas, fit) = canvas_for(&pic, &key, (10, 20)).unwrap();
        let g = CrossGeometry::for_fit(&fit);
        for m in [&a, &b] {
            let (px, py) = fit.point_to_pixel(Point::new(m.x, m.y));
            let c = Rgb(m.color);
            assert_eq!(*canvas.get_pixel(px, py), c, "{m:?}: the point itself");
            // The gap keeps the ground visible right beside the point...
            let gap_px = px + g.thick.div_ceil(2) + 1;
            assert_ne!(*canvas.get_pixel(gap_px, py), c, "{m:?}: no gap");
            // ... and the arms are there, at full resolution, on all four sides.
            assert_eq!(*canvas.get_pixel(px + g.gap + 1, py), c, "{m:?}: right arm");
            assert_eq!(*canvas.get_pixel(px - g.gap - 1, py), c, "{m:?}: left arm");
            assert_eq!(
                *canvas.get_pixel(px, py.saturating_sub(g.gap + 1)),
                c,
                "{m:?}: up"
            );
        }
        // Far from both points the image is untouched.
        assert_eq!(*canvas.get_pixel(160, 120), ground);
        // Each letter is a cell-sized box of its colour with black glyph pixels in it.
        for m in [&a, &b] {
            let c = Rgb(m.color);
            let boxes = canvas.pixels().filter(|p| **p == c).count();
            assert!(boxes > 10 * 20 / 2, "{m:?}: no letter box ({boxes} px)");
        }
        // 'A' sits up-right of its point: its box is above and right of A.
        let (ax, ay) = fit.point_to_pixel(Point::new(a.x, a.y));
        let step = (g.arm / 10 / 2).max(1) + 1;
        assert_eq!(
            *canvas.get_pixel(ax + step * 10 - 4, ay - step * 20),
            Rgb(a.color)
        );
    }

    #[test]
    fn kitty_canvases_are_not_enlarged_past_the_source() {
        let panel = Rect::new(0, 1, 159, 44);
        // RUGD-sized 688x550 into 1590x880 px at 10x20 would be 1100x880: 7x14 cells suffice
        // for the source, 8x16 keeps letters legible.
        assert_eq!(kitty_font((10, 20), 688, 550, panel), (8, 16));
        // A source larger than the panel: full resolution.
        assert_eq!(kitty_font((10, 20), 1920, 1080, panel), (10, 20));
        // A big HiDPI font: 3129 px wide at 20x40, the source needs 0.61 of it: 13x26.
        assert_eq!(kitty_font((20, 40), 1920, 1080, panel), (13, 26));
        // No common step (9x17): left as it is.
        assert_eq!(kitty_font((9, 17), 688, 550, panel), (9, 17));
        // The encoded image keeps the cell rectangle of the full-resolution fit.
        let pic = Picture::new(RgbImage::from_pixel(688, 550, Rgb([9, 9, 9])));
        let key = ProtoKey {
            image: "x".into(),
            panel,
            markers: vec![],
        };
        let setup = Setup {
            protocol: ProtocolType::Kitty,
            font: (10, 20),
            tmux_passthrough: false,
            kitty_compression: false,
        };
        let full = PixelFit::new(688, 550, panel, (10, 20)).unwrap();
        let p = encode(&setup, &pic, &key, 5).unwrap();
        assert_eq!(p.rect, full.rect);
    }

    #[test]
    fn kitty_images_are_deleted_by_id_without_replies() {
        let seq = kitty_delete(&[7, 9], false);
        assert_eq!(
            seq,
            "\x1b_Ga=d,d=I,i=7,q=2;\x1b\\\x1b_Ga=d,d=I,i=9,q=2;\x1b\\"
        );
        let wrapped = kitty_delete(&[7], true);
        assert!(wrapped.starts_with("\x1bPtmux;\x1b\x1b_G") && wrapped.ends_with("\x1b\\"));
    }
}
