//! The network input's resize per image: the reference's (skimage's Gaussian anti-aliasing +
//! bilinear, `--resize reference`, the default) against the bilinear convolution
//! (`--resize bilinear`), from RUGD's 688x550 and YCOR's 1024x544 to 424x240 (the paper's input).
//! Decoding is not timed. Results: docs/benchmarks.md, "Resize".

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use image::RgbImage;
use wrizz::images::Resize;

/// A frame-sized image with detail at every scale (a plain gradient would flatter neither).
fn frame(width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let v = |k: u32| ((x * (37 + k) + y * (91 - k) + (x * y) / (7 + k)) % 256) as u8;
        image::Rgb([v(0), v(5), v(11)])
    })
}

fn resize(c: &mut Criterion) {
    let mut group = c.benchmark_group("resize to 424x240");
    for (width, height) in [(688, 550), (1024, 544)] {
        let src = frame(width, height);
        for method in [Resize::Reference, Resize::Bilinear] {
            group.bench_with_input(
                BenchmarkId::new(method.name(), format!("{width}x{height}")),
                &src,
                |b, src| b.iter(|| method.apply(src, 424, 240)),
            );
        }
    }
    group.finish();
}

criterion_group!(benches, resize);
criterion_main!(benches);
