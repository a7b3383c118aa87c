//! Labeler speed: time from the answer key to the next pair on screen (update, shard append with
//! fsync, draw and terminal output) with the prefetcher working ahead, and bytes written to the
//! terminal per pair change at 160x48 cells. Sources: generated 1920x1080 JPEGs, and the RUGD
//! sample (688x550 PNG photos) when present.
//!
//! `cargo bench --no-default-features --bench tui` prints p50/p95 latency and bytes per pair
//! (recorded in docs/benchmarks.md, "Labeler"), the same with kitty and sixel images and the
//! graphics detection time ("Labeler: graphics protocols"), then criterion's medians.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, Criterion};
use image::{Rgb, RgbImage};
use ratatui::backend::CrosstermBackend;
use ratatui::layout::Rect;
use ratatui::{Terminal, TerminalOptions, Viewport};
use ratatui_image::picker::ProtocolType;
use wrizz::tui::graphics::{Marker, ProtoKey};

use wrizz::images::fingerprint_file;
use wrizz::labels::format::{now_utc, Answer, Endpoint, Ordinal, PairKind, PlannedPair};
use wrizz::labels::shard::ShardWriter;
use wrizz::tui::app::{Clock, Effect, Event, State};
use wrizz::tui::background::Background;
use wrizz::tui::graphics::{self, Setup};
use wrizz::tui::halfblock::ColorMode;
use wrizz::tui::keys::Action;
use wrizz::tui::prefetch::Expected;
use wrizz::tui::render;
use wrizz::tui::screen;

/// The test code's pseudo-terminal (the terminal side plays a silent or a kitty terminal).
#[path = "../tests/common/pty.rs"]
mod testpty;

mod common;

const AREA: Rect = Rect::new(0, 0, 160, 48);

/// Counts bytes, as a terminal would receive them.
#[derive(Clone, Default)]
struct Counter(Arc<AtomicUsize>);

impl Write for Counter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.fetch_add(buf.len(), Ordering::Relaxed);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// Photo-like content: sky gradient, textured ground, noise, so JPEG decode and colour runs
/// are realistic rather than flat.
fn synthetic_frame(seed: u32) -> RgbImage {
    let mut state = seed.wrapping_mul(2_654_435_761).max(1);
    let mut noise = move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        (state % 24) as i32 - 12
    };
    RgbImage::from_fn(1920, 1080, |x, y| {
        let n = noise();
        let c = |v: i32| v.clamp(0, 255) as u8;
        if y < 420 + (x as i32 / 40 % 30) as u32 {
            Rgb([
                c(90 + y as i32 / 8 + n),
                c(140 + y as i32 / 10 + n),
                c(230 - y as i32 / 12 + n),
            ])
        } else {
            let t = ((x / 7 + y / 5 + seed * 13) % 60) as i32;
            Rgb([c(70 + t + n), c(110 + t / 2 + n), c(40 + n)])
        }
    })
}

fn endpoint(name: &str, dir: &Path, (w, h): (u32, u32), x: u32, y: u32) -> Endpoint {
    Endpoint {
        image: name.to_string(),
        x,
        y,
        w,
        h,
        fp: fingerprint_file(&dir.join(name)).unwrap(),
    }
}

/// Alternating intra and cross pairs over `names`.
fn pairs(names: &[String], dir: &Path, size: (u32, u32)) -> Vec<PlannedPair> {
    let (w, h) = size;
    let mut out = Vec::new();
    for i in 0..names.len() {
        let a = endpoint(&names[i], dir, size, w / 5 + i as u32, h * 3 / 4);
        let b = endpoint(&names[i], dir, size, w * 3 / 4, h / 2 + i as u32);
        out.push(PlannedPair::new(PairKind::Intra, a, b));
        let j = (i + 1) % names.len();
        let a = endpoint(&names[i], dir, size, w / 2, h * 2 / 3);
        let b = endpoint(&names[j], dir, size, w / 3, h * 5 / 6);
        out.push(PlannedPair::new(PairKind::Cross, a, b));
    }
    out
}

struct Measured {
    p50_ms: f64,
    p95_ms: f64,
    max_ms: f64,
    median_bytes: usize,
    max_bytes: usize,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Labels every pair once, the way the run loop does, with the prefetcher given `think` of
/// annotator time per pair (not timed), and times key -> frame written.
fn label_session(
    pairs: Vec<PlannedPair>,
    dir: &Path,
    mode: ColorMode,
    loupe: bool,
    think: Duration,
    graphics: Option<Setup>,
) -> Measured {
    let shards = tempfile::tempdir_in(".").unwrap();
    let mut writer = ShardWriter::create(shards.path(), "bench").unwrap();
    let expected = Expected::for_pairs(&pairs, dir);
    let t0 = Instant::now();
    let clock = || Clock {
        ms: t0.elapsed().as_millis() as u64,
        utc: now_utc(),
    };
    let n = pairs.len();
    // Keys come on the bench's clock, not a person's: no minimum view time (MIN_VIEW_MS).
    let mut state = State::new("bench", pairs, 0, &clock())
        .answering_unseen()
        .drawn_with(mode, graphics);
    let mut background = Background::new(expected, graphics, 2);
    if loupe {
        state.update(Action::ToggleLoupe, &clock());
    }
    let counter = Counter::default();
    let mut term = Terminal::with_options(
        CrosstermBackend::new(counter.clone()),
        TerminalOptions {
            viewport: Viewport::Fixed(AREA),
        },
    )
    .unwrap();
    // With a protocol, the pair on screen waits for its encoded images (counted, as the run
    // loop would show half-blocks meanwhile and the full image a moment later).
    let encoded = |state: &State| {
        screen::protocol_wants(state, AREA, 0)
            .iter()
            .all(|k| state.protocols.contains_key(k))
    };
    // The first pair: wait for it, draw once (not measured: nothing to prefetch it behind).
    let deadline = Instant::now() + Duration::from_secs(30);
    while state
        .wanted_images(0)
        .iter()
        .any(|n| !state.images.contains_key(n))
        || !encoded(&state)
    {
        background.pump(&mut state, AREA, &clock());
        std::thread::sleep(Duration::from_millis(1));
        assert!(Instant::now() < deadline, "first images never arrived");
    }
    state.update(Event::Tick, &clock());
    term.draw(|f| render::draw(&state, f)).unwrap();
    let mut times = Vec::new();
    let mut bytes = Vec::new();
    let answers = [Ordinal::AMore, Ordinal::BMore, Ordinal::Equal];
    for i in 0..n - 1 {
        // The annotator looks at the pair; the prefetcher works meanwhile.
        let until = Instant::now() + think;
        while Instant::now() < until {
            background.pump(&mut state, AREA, &clock());
            std::thread::sleep(Duration::from_millis(1));
        }
        let before = counter.0.load(Ordering::Relaxed);
        let key = Instant::now();
        let action = Action::Answer(Answer::Ordinal(answers[i % 3]));
        for e in state.update(action, &clock()) {
            if let Effect::Append(r) = e {
                writer.append(&r).unwrap();
            }
        }
        background.pump(&mut state, AREA, &clock());
        // What the run loop does if an image is not decoded yet: wait for it (counted).
        while state
            .wanted_images(0)
            .iter()
            .any(|n| !state.images.contains_key(n))
        {
            background.wait_image(&mut state, Duration::from_millis(100), &clock());
        }
        while !encoded(&state) {
            background.pump(&mut state, AREA, &clock());
            std::thread::sleep(Duration::from_millis(1));
        }
        state.update(Event::Tick, &clock());
        term.draw(|f| render::draw(&state, f)).unwrap();
        times.push(key.elapsed().as_secs_f64() * 1e3);
        bytes.push(counter.0.load(Ordering::Relaxed) - before);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    bytes.sort();
    Measured {
        p50_ms: percentile(&times, 0.5),
        p95_ms: percentile(&times, 0.95),
        max_ms: *times.last().unwrap(),
        median_bytes: bytes[bytes.len() / 2],
        max_bytes: *bytes.last().unwrap(),
    }
}

fn jpeg_dataset(dir: &Path, count: u32) -> Vec<String> {
    (0..count)
        .map(|i| {
            let name = format!("frame{i:02}.jpg");
            synthetic_frame(i + 1).save(dir.join(&name)).unwrap();
            name
        })
        .collect()
}

fn rugd_dir() -> Option<PathBuf> {
    let d = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/rugd-sample/images");
    d.is_dir().then_some(d)
}

fn report(what: &str, m: &Measured) {
    println!(
        "{what}: key->frame p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms; bytes/pair median {:.0} KB, max {:.0} KB",
        m.p50_ms,
        m.p95_ms,
        m.max_ms,
        m.median_bytes as f64 / 1024.0,
        m.max_bytes as f64 / 1024.0
    );
}

fn latency_and_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let images = common::scaled(12, 3);
    let names = jpeg_dataset(tmp.path(), images as u32);
    let jpeg_pairs = pairs(&names, tmp.path(), (1920, 1080));
    let think = Duration::from_millis(common::scaled(400, 20) as u64);
    for (mode, label) in [
        (ColorMode::TrueColor, "truecolor"),
        (ColorMode::Indexed, "256-colour"),
    ] {
        let m = label_session(jpeg_pairs.clone(), tmp.path(), mode, false, think, None);
        report(&format!("1920x1080 JPEG, {label}, 160x48"), &m);
    }
    let m = label_session(
        jpeg_pairs.clone(),
        tmp.path(),
        ColorMode::TrueColor,
        true,
        think,
        None,
    );
    report("1920x1080 JPEG, truecolor, loupe on, 160x48", &m);
    for setup in protocol_setups() {
        let m = label_session(
            jpeg_pairs.clone(),
            tmp.path(),
            ColorMode::TrueColor,
            false,
            think,
            Some(setup),
        );
        report(
            &format!("1920x1080 JPEG, {}, 160x48", setup_name(&setup)),
            &m,
        );
    }
    match rugd_dir() {
        Some(dir) => {
            let mut names = wrizz::images::find_images(&dir).unwrap();
            names.truncate(images);
            let rugd_pairs = pairs(&names, &dir, (688, 550));
            for (mode, label) in [
                (ColorMode::TrueColor, "truecolor"),
                (ColorMode::Indexed, "256-colour"),
            ] {
                let m = label_session(rugd_pairs.clone(), &dir, mode, false, think, None);
                report(&format!("RUGD 688x550 PNG, {label}, 160x48"), &m);
            }
            for setup in protocol_setups() {
                let m = label_session(
                    rugd_pairs.clone(),
                    &dir,
                    ColorMode::TrueColor,
                    false,
                    think,
                    Some(setup),
                );
                report(
                    &format!("RUGD 688x550 PNG, {}, 160x48", setup_name(&setup)),
                    &m,
                );
            }
        }
        None => println!("RUGD sample not found at ../shared/data/rugd-sample: skipping it"),
    }
}

/// Kitty (raw and zlib) and sixel at a 10x20 font (160x48 cells = 1600x960 pixels).
fn protocol_setups() -> Vec<Setup> {
    [
        (ProtocolType::Kitty, false),
        (ProtocolType::Kitty, true),
        (ProtocolType::Sixel, false),
    ]
    .into_iter()
    .map(|(protocol, kitty_compression)| Setup {
        protocol,
        font: (10, 20),
        tmux_passthrough: false,
        kitty_compression,
    })
    .collect()
}

fn setup_name(s: &Setup) -> String {
    if s.kitty_compression {
        format!("{} (zlib)", s.name())
    } else {
        s.name().to_string()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Start-up cost of `--graphics auto` outside tmux: the real query against a pty that stays
/// silent (the worst case: the timeout) and one that answers like kitty at once.
fn detection() {
    let silent: Vec<f64> = (0..7)
        .map(|_| {
            let (_master, i, o) = testpty::open();
            let t0 = Instant::now();
            assert!(graphics::query_terminal(graphics::QUERY_TIMEOUT, Some((i, o))).is_none());
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let answering: Vec<f64> = (0..7)
        .map(|_| {
            let (mut master, i, o) = testpty::open();
            let term = std::thread::spawn(move || {
                let mut got = Vec::new();
                let mut buf = [0u8; 256];
                while !got.windows(4).any(|w| w == b"\x1b[5n") {
                    let n = std::io::Read::read(&mut master, &mut buf).unwrap();
                    got.extend_from_slice(&buf[..n]);
                }
                master
                    .write_all(b"\x1b_Gi=31;OK\x1b\\\x1b[?62;4c\x1b[6;20;10t\x1b[0n")
                    .unwrap();
                master
            });
            let t0 = Instant::now();
            let d = graphics::query_terminal(graphics::QUERY_TIMEOUT, Some((i, o)));
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            assert!(d.is_some_and(|d| d.protocol == Some(ProtocolType::Kitty)));
            drop(term.join());
            ms
        })
        .collect();
    println!(
        "graphics detection (auto, outside tmux): silent terminal {:.1} ms (the timeout), kitty answering {:.2} ms; medians of 7",
        median(silent),
        median(answering)
    );
}

/// Encoded size of one intra pair's image (bytes the terminal gets for it).
fn encoded_bytes(setup: &Setup, pic: &wrizz::tui::halfblock::Picture, key: &ProtoKey) -> usize {
    let p = graphics::encode(setup, pic, key, 7).unwrap();
    let mut t = Terminal::with_options(
        ratatui::backend::TestBackend::new(AREA.width, AREA.height),
        TerminalOptions {
            viewport: Viewport::Fixed(AREA),
        },
    )
    .unwrap();
    let mut n = 0;
    t.draw(|f| {
        f.render_widget(ratatui_image::Image::new(&p.protocol), p.rect);
        n = f
            .buffer_mut()
            .content()
            .iter()
            .map(|c| c.symbol().len())
            .sum();
    })
    .unwrap();
    n
}

/// Criterion medians of the parts: drawing a new pair's frame, and the background work per
/// image (decode + resize) that the prefetcher hides.
fn parts(c: &mut Criterion) {
    let tmp = tempfile::tempdir().unwrap();
    let names = jpeg_dataset(tmp.path(), 2);
    let ps = pairs(&names, tmp.path(), (1920, 1080));
    let e = &ps[0].a;
    let expected = Expected {
        path: tmp.path().join(&e.image),
        w: e.w,
        h: e.h,
        fp: e.fp.clone(),
    };
    let rects = screen::picture_rects(AREA, false);
    c.bench_function("prefetch: decode+check+resize one 1920x1080 JPEG", |b| {
        b.iter(|| wrizz::tui::prefetch::load_picture(&expected, &rects).unwrap())
    });
    let clock = Clock {
        ms: 0,
        utc: now_utc(),
    };
    let states: Vec<State> = (0..2)
        .map(|i| {
            let mut s = State::new("bench", vec![ps[i * 2].clone()], 0, &clock);
            let pic = wrizz::tui::prefetch::load_picture(
                &Expected {
                    path: tmp.path().join(&ps[i * 2].a.image),
                    w: 1920,
                    h: 1080,
                    fp: ps[i * 2].a.fp.clone(),
                },
                &rects,
            )
            .unwrap();
            s.set_image(
                &ps[i * 2].a.image,
                wrizz::tui::app::ImageSlot::Ready(Arc::new(pic)),
            );
            s
        })
        .collect();
    let mut term = Terminal::with_options(
        CrosstermBackend::new(Counter::default()),
        TerminalOptions {
            viewport: Viewport::Fixed(AREA),
        },
    )
    .unwrap();
    let mut i = 0;
    c.bench_function("draw + output a new pair's frame, 160x48 truecolor", |b| {
        b.iter(|| {
            i += 1;
            term.draw(|f| render::draw(&states[i % 2], f)).unwrap();
        })
    });
    // Encoding one intra pair's image (the whole 159x44-cell picture, 1590x880 px at 10x20)
    // with its two markers, on an encoder thread ahead of the key press.
    let jpeg = match &states[0].images[&ps[0].a.image] {
        wrizz::tui::app::ImageSlot::Ready(p) => (**p).clone(),
        other => panic!("{other:?}"),
    };
    let mut sources = vec![("1920x1080 JPEG", jpeg)];
    if let Some(dir) = rugd_dir() {
        let names = wrizz::images::find_images(&dir).unwrap();
        let img = image::open(dir.join(&names[0])).unwrap().into_rgb8();
        sources.push(("RUGD 688x550 PNG", wrizz::tui::halfblock::Picture::new(img)));
    }
    let panel = screen::picture_rects(AREA, false)[0];
    for (what, pic) in &sources {
        let (w, h) = pic.src.dimensions();
        let key = ProtoKey {
            image: "x".into(),
            panel,
            markers: vec![
                Marker {
                    x: w / 5,
                    y: h * 3 / 4,
                    color: screen::OPEN_A.0,
                    letter: 'A',
                },
                Marker {
                    x: w * 3 / 4,
                    y: h / 2,
                    color: screen::OPEN_B.0,
                    letter: 'B',
                },
            ],
        };
        for setup in protocol_setups().into_iter().chain([Setup {
            protocol: ProtocolType::Iterm2,
            font: (10, 20),
            tmux_passthrough: false,
            kitty_compression: false,
        }]) {
            println!(
                "{what}, {}: {} KB to the terminal per intra pair at 160x48",
                setup_name(&setup),
                encoded_bytes(&setup, pic, &key) / 1024
            );
            c.bench_function(
                &format!(
                    "encode an intra pair, {what}, {}, 160x48 @ 10x20",
                    setup_name(&setup)
                ),
                |b| b.iter(|| graphics::encode(&setup, pic, &key, 7).unwrap()),
            );
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(Duration::from_secs(3));
    targets = parts
}

fn main() {
    detection();
    latency_and_bytes();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
