//! Images in terminal cells: each cell shows two stacked pixels as '▀' with fg = upper pixel and
//! bg = lower pixel. Works in any terminal with colour (SSH, tmux), no graphics protocol needed.
//!
//! The image is first resized to the cell grid (keeping its aspect ratio, letterboxed), then the
//! crosshairs are drawn at that resolution, so they stay one pixel sharp.

use std::borrow::Cow;

use fast_image_resize::FilterType;
use image::{Rgb, RgbImage};
use ratatui::buffer::Buffer;
use ratatui::layout::Rect;
use ratatui::style::Color;

use crate::images::{resize_rgb, resize_rgb_with};
use crate::labels::format::Point;

/// How colours reach the terminal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorMode {
    /// 24-bit `Color::Rgb`.
    TrueColor,
    /// The xterm 256-colour palette (`Color::Indexed`), for terminals without truecolor.
    Indexed,
}

impl ColorMode {
    /// Truecolor when COLORTERM says so (`truecolor` or `24bit`), else 256 colours.
    pub fn from_env() -> Self {
        Self::from_colorterm(std::env::var("COLORTERM").ok().as_deref())
    }

    pub fn from_colorterm(value: Option<&str>) -> Self {
        match value.map(|v| v.to_ascii_lowercase()) {
            Some(v) if v.contains("truecolor") || v.contains("24bit") => ColorMode::TrueColor,
            _ => ColorMode::Indexed,
        }
    }

    pub fn color(self, p: Rgb<u8>) -> Color {
        let [r, g, b] = p.0;
        match self {
            ColorMode::TrueColor => Color::Rgb(r, g, b),
            ColorMode::Indexed => Color::Indexed(rgb_to_ansi256(r, g, b)),
        }
    }
}

/// Nearest xterm-256 colour: the 6x6x6 cube (16..=231) or the grey ramp (232..=255).
pub fn rgb_to_ansi256(r: u8, g: u8, b: u8) -> u8 {
    const LEVELS: [u8; 6] = [0, 95, 135, 175, 215, 255];
    let nearest_level = |v: u8| {
        (0..6)
            .min_by_key(|&i| (LEVELS[i] as i32 - v as i32).abs())
            .expect("six levels") as u8
    };
    let (ri, gi, bi) = (nearest_level(r), nearest_level(g), nearest_level(b));
    let cube = [
        LEVELS[ri as usize],
        LEVELS[gi as usize],
        LEVELS[bi as usize],
    ];
    let dist = |c: [u8; 3]| -> i32 {
        [(c[0], r), (c[1], g), (c[2], b)]
            .iter()
            .map(|&(a, b)| (a as i32 - b as i32).pow(2))
            .sum()
    };
    let mean = (r as u32 + g as u32 + b as u32) / 3;
    let grey_index = ((mean.saturating_sub(8)) / 10).min(23) as u8;
    let grey = 8 + 10 * grey_index;
    if dist([grey, grey, grey]) < dist(cube) {
        232 + grey_index
    } else {
        16 + 36 * ri + 6 * gi + bi
    }
}

/// Which half of a cell a pixel is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Half {
    /// The '▀' glyph: foreground colour.
    Upper,
    /// The cell's background colour.
    Lower,
}

/// Where an image of `src_w` x `src_h` lands in a cell area: a pixel grid of `area.width` x
/// `2 * area.height`, the image scaled to fit and centred.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Fit {
    pub area: Rect,
    pub src_w: u32,
    pub src_h: u32,
    /// Size of the resized image in half-block pixels.
    pub px_w: u32,
    pub px_h: u32,
    /// Offset of the image inside the pixel grid (letterbox), off_y even so it starts on a cell.
    pub off_x: u32,
    pub off_y: u32,
}

impl Fit {
    pub fn new(src_w: u32, src_h: u32, area: Rect) -> Option<Fit> {
        let grid_w = area.width as u32;
        let grid_h = 2 * area.height as u32;
        if src_w == 0 || src_h == 0 || grid_w == 0 || grid_h == 0 {
            return None;
        }
        let scale = (grid_w as f64 / src_w as f64).min(grid_h as f64 / src_h as f64);
        let px_w = ((src_w as f64 * scale).round() as u32).clamp(1, grid_w);
        let px_h = ((src_h as f64 * scale).round() as u32).clamp(1, grid_h);
        let off_x = (grid_w - px_w) / 2;
        let off_y = ((grid_h - px_h) / 2) & !1;
        Some(Fit {
            area,
            src_w,
            src_h,
            px_w,
            px_h,
            off_x,
            off_y,
        })
    }

    /// The resized-image pixel that source point `p` falls in.
    pub fn point_to_pixel(&self, p: Point) -> (u32, u32) {
        let map = |v: u32, src: u32, dst: u32| ((v as u64 * dst as u64) / src as u64) as u32;
        (
            map(p.x, self.src_w, self.px_w).min(self.px_w - 1),
            map(p.y, self.src_h, self.px_h).min(self.px_h - 1),
        )
    }

    /// The terminal cell (column, row) and half holding resized-image pixel (px, py).
    pub fn pixel_to_cell(&self, px: u32, py: u32) -> (u16, u16, Half) {
        let gy = self.off_y + py;
        let half = if gy.is_multiple_of(2) {
            Half::Upper
        } else {
            Half::Lower
        };
        (
            self.area.x + (self.off_x + px) as u16,
            self.area.y + (gy / 2) as u16,
            half,
        )
    }

    /// Source point -> cell and half, the mapping the crosshair uses.
    pub fn point_to_cell(&self, p: Point) -> (u16, u16, Half) {
        let (px, py) = self.point_to_pixel(p);
        self.pixel_to_cell(px, py)
    }
}

/// A decoded image, with copies already resized for the layouts in use (made by the prefetcher so
/// that showing the next pair costs no resize).
#[derive(Debug, Clone)]
pub struct Picture {
    pub src: RgbImage,
    pub fitted: Vec<RgbImage>,
}

impl Picture {
    pub fn new(src: RgbImage) -> Self {
        Picture {
            src,
            fitted: Vec::new(),
        }
    }

    /// Adds a copy resized to `fit` unless one is there already.
    pub fn prepare(&mut self, fit: &Fit) {
        if !self
            .fitted
            .iter()
            .any(|f| f.dimensions() == (fit.px_w, fit.px_h))
        {
            self.fitted.push(resize_rgb(&self.src, fit.px_w, fit.px_h));
        }
    }

    /// The image at `fit`'s size: the prepared copy, or a fresh resize (first frame after a
    /// terminal resize).
    pub fn fitted(&self, fit: &Fit) -> Cow<'_, RgbImage> {
        match self
            .fitted
            .iter()
            .find(|f| f.dimensions() == (fit.px_w, fit.px_h))
        {
            Some(f) => Cow::Borrowed(f),
            None => Cow::Owned(resize_rgb(&self.src, fit.px_w, fit.px_h)),
        }
    }
}

/// Marks pixel (px, py): the pixel itself and four arms with a one-pixel gap, so the exact point
/// stays visible between them.
pub fn draw_crosshair(img: &mut RgbImage, px: u32, py: u32, color: Rgb<u8>, arm: u32) {
    let (w, h) = img.dimensions();
    let mut put = |x: i64, y: i64| {
        if x >= 0 && y >= 0 && (x as u32) < w && (y as u32) < h {
            img.put_pixel(x as u32, y as u32, color);
        }
    };
    let (cx, cy) = (px as i64, py as i64);
    put(cx, cy);
    for r in 2..=arm as i64 {
        put(cx - r, cy);
        put(cx + r, cy);
        put(cx, cy - r);
        put(cx, cy + r);
    }
}

/// Arm length in pixels for an image of this size: visible, never swamping a small image.
pub fn arm_for(px_w: u32, px_h: u32) -> u32 {
    (px_w.min(px_h) / 14).clamp(2, 6)
}

/// A cell whose two pixels are each within this much (per channel, of 255) of the cell to its
/// left takes that cell's colours. Invisible, but the terminal then gets no colour escape for
/// it: a third less output on photos (docs/benchmarks.md). Crosshair colours differ far more.
pub const RUN_TOLERANCE: i16 = 6;

/// Paints `img` (already `fit.px_w` x `fit.px_h`) into the buffer at `fit`; letterbox cells are
/// left blank with the terminal's default colours.
pub fn paint(buf: &mut Buffer, fit: &Fit, img: &RgbImage, mode: ColorMode) {
    let area = fit.area.intersection(buf.area);
    let pixel = |gx: u32, gy: u32| -> Option<Rgb<u8>> {
        let x = gx.checked_sub(fit.off_x)?;
        let y = gy.checked_sub(fit.off_y)?;
        (x < img.width() && y < img.height()).then(|| *img.get_pixel(x, y))
    };
    let close =
        |a: Rgb<u8>, b: Rgb<u8>| (0..3).all(|i| (a[i] as i16 - b[i] as i16).abs() <= RUN_TOLERANCE);
    for row in area.top()..area.bottom() {
        let mut prev: Option<(Rgb<u8>, Rgb<u8>)> = None;
        for col in area.left()..area.right() {
            let gx = (col - fit.area.x) as u32;
            let gy = 2 * (row - fit.area.y) as u32;
            let mut upper = pixel(gx, gy);
            let mut lower = pixel(gx, gy + 1);
            if let (Some(u), Some(l)) = (upper, lower) {
                match prev {
                    Some((pu, pl)) if close(u, pu) && close(l, pl) => {
                        upper = Some(pu);
                        lower = Some(pl);
                    }
                    _ => prev = Some((u, l)),
                }
            } else {
                prev = None;
            }
            let Some(cell) = buf.cell_mut((col, row)) else {
                continue;
            };
            match (upper, lower) {
                (None, None) => {
                    cell.reset();
                }
                (u, l) => {
                    cell.set_char('▀');
                    cell.set_fg(u.map_or(Color::Reset, |p| mode.color(p)));
                    cell.set_bg(l.map_or(Color::Reset, |p| mode.color(p)));
                }
            }
        }
    }
}

/// How many half-block pixels one source pixel becomes in the loupe.
pub const LOUPE_ZOOM: u32 = 2;

/// A crop of `src` around `p` magnified to `out_w` x `out_h` pixels (nearest neighbour, so source
/// pixels show as blocks), and where `p` lands in it. The window is shifted, not shrunk, at the
/// image borders.
pub fn loupe(src: &RgbImage, p: Point, out_w: u32, out_h: u32) -> (RgbImage, (u32, u32)) {
    let (sw, sh) = src.dimensions();
    let out_w = out_w.max(1);
    let out_h = out_h.max(1);
    // Magnified LOUPE_ZOOM times (at least 8 source pixels tall, at most the whole image).
    let win_h = (out_h / LOUPE_ZOOM).max(8).min(sh);
    let win_w = ((win_h as u64 * out_w as u64 / out_h as u64) as u32).clamp(1, sw);
    let x0 = p.x.saturating_sub(win_w / 2).min(sw - win_w);
    let y0 = p.y.saturating_sub(win_h / 2).min(sh - win_h);
    let crop = image::imageops::crop_imm(src, x0, y0, win_w, win_h).to_image();
    let out = resize_rgb_with(&crop, out_w, out_h, FilterType::Box);
    let px = (((p.x - x0) as u64 * out_w as u64 + out_w as u64 / 2) / win_w as u64) as u32;
    let py = (((p.y - y0) as u64 * out_h as u64 + out_h as u64 / 2) / win_h as u64) as u32;
    (out, (px.min(out_w - 1), py.min(out_h - 1)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_keeps_aspect_and_letterboxes() {
        // 200x100 into 40 cols x 10 rows = 40x20 pixels: width-bound, 40x20 exactly.
        let f = Fit::new(200, 100, Rect::new(0, 0, 40, 10)).unwrap();
        assert_eq!((f.px_w, f.px_h, f.off_x, f.off_y), (40, 20, 0, 0));
        // A tall image into the same area: height-bound, centred horizontally.
        let f = Fit::new(100, 200, Rect::new(0, 0, 40, 10)).unwrap();
        assert_eq!((f.px_w, f.px_h, f.off_x, f.off_y), (10, 20, 15, 0));
        // A wide image: letterboxed top and bottom, offset even.
        let f = Fit::new(400, 50, Rect::new(0, 0, 40, 10)).unwrap();
        assert_eq!((f.px_w, f.px_h), (40, 5));
        assert_eq!(f.off_y, 6);
        assert!(Fit::new(10, 10, Rect::new(0, 0, 0, 5)).is_none());
    }

    #[test]
    fn point_maps_to_cell_and_half() {
        // 80x40 source into 40x10 cells (40x20 px): 2 source px per pixel.
        let f = Fit::new(80, 40, Rect::new(5, 3, 40, 10)).unwrap();
        assert_eq!(f.point_to_pixel(Point::new(0, 0)), (0, 0));
        assert_eq!(f.point_to_cell(Point::new(0, 0)), (5, 3, Half::Upper));
        // y = 3 -> pixel row 1 -> lower half of cell row 0.
        assert_eq!(f.point_to_cell(Point::new(11, 3)), (10, 3, Half::Lower));
        // y = 5 -> pixel row 2 -> upper half of cell row 1.
        assert_eq!(f.point_to_cell(Point::new(11, 5)), (10, 4, Half::Upper));
        assert_eq!(f.point_to_cell(Point::new(79, 39)), (44, 12, Half::Lower));
    }

    #[test]
    fn paint_puts_upper_pixel_in_fg_and_lower_in_bg() {
        let img = RgbImage::from_fn(2, 2, |x, y| Rgb([x as u8 * 100, y as u8 * 100, 7]));
        let f = Fit::new(2, 2, Rect::new(0, 0, 2, 1)).unwrap();
        let mut buf = Buffer::empty(Rect::new(0, 0, 2, 1));
        paint(&mut buf, &f, &img, ColorMode::TrueColor);
        let c = &buf[(1, 0)];
        assert_eq!(c.symbol(), "▀");
        assert_eq!(c.fg, Color::Rgb(100, 0, 7));
        assert_eq!(c.bg, Color::Rgb(100, 100, 7));
        paint(&mut buf, &f, &img, ColorMode::Indexed);
        assert!(matches!(buf[(0, 0)].fg, Color::Indexed(_)));
    }

    #[test]
    fn near_equal_neighbours_share_colours_but_a_crosshair_does_not() {
        let mut img = RgbImage::from_fn(6, 2, |x, _| Rgb([100 + x as u8, 50, 50]));
        img.put_pixel(4, 0, Rgb([0, 230, 255]));
        let f = Fit::new(6, 2, Rect::new(0, 0, 6, 1)).unwrap();
        let mut buf = Buffer::empty(Rect::new(0, 0, 6, 1));
        paint(&mut buf, &f, &img, ColorMode::TrueColor);
        // Cells 1..=3 are within the tolerance of cell 0 and repeat its colours.
        for x in 1..4 {
            assert_eq!(buf[(x, 0)].fg, Color::Rgb(100, 50, 50), "cell {x}");
        }
        assert_eq!(buf[(4, 0)].fg, Color::Rgb(0, 230, 255));
        assert_eq!(buf[(4, 0)].bg, Color::Rgb(104, 50, 50));
        // After the crosshair the run restarts from the true colour.
        assert_eq!(buf[(5, 0)].fg, Color::Rgb(105, 50, 50));
    }

    #[test]
    fn ansi256_picks_cube_and_grey() {
        assert_eq!(rgb_to_ansi256(0, 0, 0), 16);
        assert_eq!(rgb_to_ansi256(255, 0, 0), 196);
        assert_eq!(rgb_to_ansi256(255, 255, 255), 231);
        assert_eq!(rgb_to_ansi256(128, 128, 128), 244);
        assert_eq!(
            ColorMode::from_colorterm(Some("truecolor")),
            ColorMode::TrueColor
        );
        assert_eq!(
            ColorMode::from_colorterm(Some("24bit")),
            ColorMode::TrueColor
        );
        assert_eq!(ColorMode::from_colorterm(None), ColorMode::Indexed);
    }

    #[test]
    fn crosshair_marks_the_point_and_keeps_a_gap() {
        let mut img = RgbImage::new(20, 20);
        let red = Rgb([255, 0, 0]);
        draw_crosshair(&mut img, 10, 10, red, 4);
        assert_eq!(*img.get_pixel(10, 10), red);
        assert_eq!(*img.get_pixel(11, 10), Rgb([0, 0, 0]));
        assert_eq!(*img.get_pixel(14, 10), red);
        assert_eq!(*img.get_pixel(10, 6), red);
        assert_eq!(*img.get_pixel(15, 10), Rgb([0, 0, 0]));
        // At the border nothing panics.
        draw_crosshair(&mut img, 0, 19, red, 4);
    }

    #[test]
    fn loupe_magnifies_around_the_point() {
        let src = RgbImage::from_fn(100, 100, |x, y| {
            if (x, y) == (50, 50) {
                Rgb([255, 255, 255])
            } else {
                Rgb([0, 0, 0])
            }
        });
        let (out, (px, py)) = loupe(&src, Point::new(50, 50), 48, 48);
        assert_eq!(out.dimensions(), (48, 48));
        assert_eq!(*out.get_pixel(px, py), Rgb([255, 255, 255]));
        // Near a corner the window shifts and the point is still inside.
        let (out, (px, py)) = loupe(&src, Point::new(0, 99), 30, 20);
        assert!(px < 4 && py >= out.height() - 4);
    }
}
