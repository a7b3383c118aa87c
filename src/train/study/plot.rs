//! `scaling.png`: HDR against labels on a log axis, one line per arm (the mean over seeds) over a
//! band from the seeds' lowest to highest HDR, with each seed's point.
//!
//! Drawn by plotters into a pixel buffer and written as PNG through `image` and `fsio`. Text
//! needs a TrueType font, read at run time (`WRIZZ_FONT`, else a few usual system paths) so no
//! font ships in the binary; without one the plot is drawn without text.

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

use super::results::{Scaling, HEADLINE_TAU};

const WIDTH: u32 = 800;
const HEIGHT: u32 = 500;
const FONT_PATHS: [&str; 5] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a font for plotters once; whether text can be drawn.
fn have_font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let from_env = std::env::var_os("WRIZZ_FONT").map(std::path::PathBuf::from);
        let candidates: Vec<std::path::PathBuf> = match from_env {
            Some(p) => vec![p],
            None => FONT_PATHS.iter().map(Into::into).collect(),
        };
        candidates.iter().any(|p| match std::fs::read(p) {
            Ok(bytes) => {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            }
            Err(_) => false,
        })
    })
}

fn arm_colour(arm: &str) -> RGBColor {
    match arm {
        "random" => RGBColor(31, 119, 180),
        "active" => RGBColor(214, 39, 40),
        _ => RGBColor(90, 90, 90),
    }
}

/// Writes the plot to `path` (atomically). Returns whether it has text.
pub fn write_png(path: &Path, s: &Scaling) -> Result<bool> {
    let text = have_font();
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    draw(&mut buf, s, text).map_err(|e| anyhow!("drawing {}: {e}", path.display()))?;
    let img = image::RgbImage::from_raw(WIDTH, HEIGHT, buf).expect("the buffer is W x H x 3");
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .with_context(|| format!("encoding {}", path.display()))?;
    crate::fsio::write_atomic(path, &png)?;
    Ok(text)
}

fn draw(buf: &mut [u8], s: &Scaling, text: bool) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::with_buffer(buf, (WIDTH, HEIGHT)).into_drawing_area();
    root.fill(&WHITE)?;
    let budgets = s.budgets();
    let (lo, hi) = match (budgets.first(), budgets.last()) {
        (Some(&lo), Some(&hi)) => (lo as f64, hi as f64),
        _ => (1.0, 2.0),
    };
    let pct = |p: &super::results::Point| 100.0 * p.hdr[HEADLINE_TAU];
    let top = s.arms.values().flatten().map(pct).fold(1.0f64, f64::max);
    let mut builder = ChartBuilder::on(&root);
    builder.margin(16);
    if text {
        builder
            .caption(
                "Scaling study: held-out HDR against labels",
                ("sans-serif", 22),
            )
            .x_label_area_size(44)
            .y_label_area_size(56);
    }
    // Ticks at the budgets themselves: a log axis alone labels only powers of ten.
    let x = (lo / 1.25..hi * 1.25)
        .log_scale()
        .with_key_points(budgets.iter().map(|&b| b as f64).collect());
    let mut chart = builder.build_cartesian_2d(x, 0.0..(top * 1.1).ceil())?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("labels (log scale)")
            .y_desc(format!("HDR at tau {HEADLINE_TAU} (%)"))
            .x_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;

    for (arm, points) in &s.arms {
        let colour = arm_colour(arm);
        let at =
            |b: usize| -> Vec<f64> { points.iter().filter(|p| p.labels == b).map(pct).collect() };
        let present: Vec<usize> = budgets
            .iter()
            .copied()
            .filter(|&b| !at(b).is_empty())
            .collect();
        let mins: Vec<(f64, f64)> = present
            .iter()
            .map(|&b| (b as f64, at(b).into_iter().fold(f64::INFINITY, f64::min)))
            .collect();
        let maxs: Vec<(f64, f64)> = present
            .iter()
            .map(|&b| (b as f64, at(b).into_iter().fold(0.0, f64::max)))
            .collect();
        let band: Vec<(f64, f64)> = mins.iter().chain(maxs.iter().rev()).copied().collect();
        chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.18))))?;
        let means: Vec<(f64, f64)> = present
            .iter()
            .map(|&b| {
                let v = at(b);
                (b as f64, v.iter().sum::<f64>() / v.len() as f64)
            })
            .collect();
        let line = chart.draw_series(LineSeries::new(means.clone(), colour.stroke_width(3)))?;
        if text {
            line.label(arm.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3))
            });
        }
        chart.draw_series(
            points
                .iter()
                .map(|p| Circle::new((p.labels as f64, pct(p)), 3, colour.filled())),
        )?;
    }
    if text {
        chart
            .configure_series_labels()
            // HDR falls with labels, so the top right is where no data is.
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font(("sans-serif", 15))
            .draw()?;
    }
    root.present()?;
    Ok(())
}
