//! Augmentation and batches: geometry (flip, crop) that moves the labeled points with the
//! pixels, colour jitter, normalisation, and one batch of items with the student's and the
//! teacher's views.
//!
//! Plain Rust on `u8`/`f32` buffers, so workers run on rayon threads without touching libtorch.

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::data::{ImageCache, Item, Size, MEAN, STD};

/// A pair's endpoints placed in a batch: (slot, x, y) of A and of B, and t.
type PlacedPair = ((usize, u32, u32), (usize, u32, u32), i8);

/// Maps a source pixel to continuous model-pixel coordinates (pixel centres at integers).
pub fn to_model(p: (u32, u32), source: (u32, u32), size: Size) -> (f32, f32) {
    (
        (p.0 as f32 + 0.5) * size.width as f32 / source.0 as f32 - 0.5,
        (p.1 as f32 + 0.5) * size.height as f32 / source.1 as f32 - 0.5,
    )
}

/// The nearest model pixel to continuous coordinates, clamped inside the image.
pub fn nearest_pixel(p: (f32, f32), size: Size) -> (u32, u32) {
    (
        p.0.round().clamp(0.0, size.width as f32 - 1.0) as u32,
        p.1.round().clamp(0.0, size.height as f32 - 1.0) as u32,
    )
}

/// The geometric part of an augmentation, shared by the student's and teacher's views.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geometry {
    pub flip: bool,
    /// Crop box in model pixels: x0, y0, width, height (the whole image when not cropping).
    pub crop: (u32, u32, u32, u32),
}

impl Geometry {
    pub fn identity(size: Size) -> Geometry {
        Geometry {
            flip: false,
            crop: (0, 0, size.width, size.height),
        }
    }

    /// Draws a flip (p 0.5) and a crop (p 0.5) as the reference does: each of the four sides
    /// independently moves in by up to `CROP_SIDE` of its axis, never past a point in `points`
    /// (model pixels; the caller passes the labelled points of both images of the item).
    pub fn random(rng: &mut impl Rng, size: Size, points: &[(f32, f32)]) -> Geometry {
        let mut g = Geometry::identity(size);
        g.flip = rng.random_bool(0.5);
        if rng.random_bool(0.5) {
            let (xs, ys): (Vec<f32>, Vec<f32>) = points.iter().copied().unzip();
            let (x0, w) = crop_axis(rng, size.width, &xs);
            let (y0, h) = crop_axis(rng, size.height, &ys);
            g.crop = (x0, y0, w, h);
        }
        g
    }

    /// Where a model-pixel point lands after this geometry.
    pub fn map_point(&self, p: (f32, f32), size: Size) -> (f32, f32) {
        let (x0, y0, w, h) = self.crop;
        let x = (p.0 - x0 as f32 + 0.5) * size.width as f32 / w as f32 - 0.5;
        let y = (p.1 - y0 as f32 + 0.5) * size.height as f32 / h as f32 - 0.5;
        let x = if self.flip {
            size.width as f32 - 1.0 - x
        } else {
            x
        };
        (x, y)
    }

    /// Applies this geometry to an image of the model size.
    pub fn apply(&self, img: &RgbImage) -> RgbImage {
        let (w, h) = img.dimensions();
        let (x0, y0, cw, ch) = self.crop;
        let mut out = if (x0, y0, cw, ch) == (0, 0, w, h) {
            img.clone()
        } else {
            let cropped = image::imageops::crop_imm(img, x0, y0, cw, ch).to_image();
            crate::images::resize_rgb(&cropped, w, h)
        };
        if self.flip {
            image::imageops::flip_horizontal_in_place(&mut out);
        }
        out
    }
}

/// The most a crop takes off each side, as a fraction of the axis (the reference's factor 0.25,
/// halved per side).
pub const CROP_SIDE: f32 = 0.125;

/// One axis of a crop: (start, length). The first kept pixel is drawn from
/// [0, min(floor(CROP_SIDE x full), lowest point)], the last from
/// [max(floor((1 - CROP_SIDE) x full), highest point), full - 1], each uniformly (so the right
/// and bottom sides lose a pixel less than the left and top when the fraction is not whole).
fn crop_axis(rng: &mut impl Rng, full: u32, coords: &[f32]) -> (u32, u32) {
    let last_pixel = full - 1;
    let side = (CROP_SIDE * full as f32) as u32;
    let lowest = coords
        .iter()
        .map(|c| c.floor().clamp(0.0, last_pixel as f32) as u32)
        .min()
        .unwrap_or(last_pixel);
    let highest = coords
        .iter()
        .map(|c| c.ceil().clamp(0.0, last_pixel as f32) as u32)
        .max()
        .unwrap_or(0);
    let first = rng.random_range(0..=side.min(lowest));
    let upper_min = ((1.0 - CROP_SIDE) * full as f32) as u32;
    let last = rng.random_range(upper_min.min(last_pixel).max(highest).max(first)..=last_pixel);
    (first, last - first + 1)
}

/// One of the four colour-jitter operations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum JitterOp {
    Brightness,
    Contrast,
    Saturation,
    Hue,
}

/// Colour jitter like torchvision's ColorJitter(brightness=(0.75, 1.75), contrast=0.5,
/// saturation=0.5, hue=0.1): the four factors and the order they are applied in, which is drawn
/// afresh for every call as torchvision does.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
    pub order: [JitterOp; 4],
}

impl Jitter {
    /// The order the factors are listed in (torchvision's before it shuffles).
    pub const LISTED: [JitterOp; 4] = [
        JitterOp::Brightness,
        JitterOp::Contrast,
        JitterOp::Saturation,
        JitterOp::Hue,
    ];

    /// With probability 0.5 a random jitter (factors and order), else none.
    pub fn random(rng: &mut impl Rng) -> Option<Jitter> {
        use rand::seq::SliceRandom;
        rng.random_bool(0.5).then(|| {
            let mut order = Self::LISTED;
            order.shuffle(rng);
            Jitter {
                brightness: rng.random_range(0.75..=1.75),
                contrast: rng.random_range(0.5..=1.5),
                saturation: rng.random_range(0.5..=1.5),
                hue: rng.random_range(-0.1..=0.1),
                order,
            }
        })
    }

    /// Jitters RGB values in [0, 1], in place, one whole-image operation at a time in `order`.
    pub fn apply(&self, rgb: &mut [[f32; 3]]) {
        let gray = |p: &[f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        let blend = |c: f32, with: f32, factor: f32| (with + factor * (c - with)).clamp(0.0, 1.0);
        for op in self.order {
            match op {
                JitterOp::Brightness => rgb
                    .iter_mut()
                    .flatten()
                    .for_each(|c| *c = blend(*c, 0.0, self.brightness)),
                JitterOp::Contrast => {
                    // Against the mean grey of the image as it is at this point.
                    let mean = rgb.iter().map(gray).sum::<f32>() / rgb.len().max(1) as f32;
                    rgb.iter_mut()
                        .flatten()
                        .for_each(|c| *c = blend(*c, mean, self.contrast));
                }
                JitterOp::Saturation => rgb.iter_mut().for_each(|p| {
                    let g = gray(p);
                    p.iter_mut()
                        .for_each(|c| *c = blend(*c, g, self.saturation));
                }),
                JitterOp::Hue if self.hue != 0.0 => {
                    rgb.iter_mut().for_each(|p| *p = shift_hue(*p, self.hue))
                }
                JitterOp::Hue => {}
            }
        }
    }
}

/// Rotates the hue of an RGB colour by `shift` turns.
fn shift_hue([r, g, b]: [f32; 3], shift: f32) -> [f32; 3] {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let delta = max - min;
    if delta <= 1e-6 {
        return [r, g, b];
    }
    let h = if max == r {
        ((g - b) / delta).rem_euclid(6.0)
    } else if max == g {
        (b - r) / delta + 2.0
    } else {
        (r - g) / delta + 4.0
    } / 6.0;
    let h = (h + shift).rem_euclid(1.0) * 6.0;
    let (s, v) = (delta / max, max);
    let i = h.floor();
    let f = h - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// An image as normalised CHW floats, optionally jittered.
pub fn normalise(img: &RgbImage, jitter: Option<Jitter>) -> Vec<f32> {
    let mut px: Vec<[f32; 3]> = img
        .pixels()
        .map(|p| {
            [
                p[0] as f32 / 255.0,
                p[1] as f32 / 255.0,
                p[2] as f32 / 255.0,
            ]
        })
        .collect();
    if let Some(j) = jitter {
        j.apply(&mut px);
    }
    let n = px.len();
    let mut out = vec![0f32; 3 * n];
    for (i, p) in px.iter().enumerate() {
        for c in 0..3 {
            out[c * n + i] = (p[c] - MEAN[c]) / STD[c];
        }
    }
    out
}

/// One batch, ready to become tensors: images in slots (two per item), the student's and the
/// teacher's views, and pairs as flat indices into the stacked N x H x W prediction.
pub struct Batch {
    pub size: Size,
    pub images: usize,
    pub student: Vec<f32>,
    pub teacher: Option<Vec<f32>>,
    pub index_a: Vec<i64>,
    pub index_b: Vec<i64>,
    pub t: Vec<f32>,
}

/// One view pair of one item, and where its pairs land.
struct ItemViews {
    student: [Vec<f32>; 2],
    teacher: Option<[Vec<f32>; 2]>,
    /// (slot, x, y) of A and B, and t.
    pairs: Vec<PlacedPair>,
}

fn augment_item(
    cache: &ImageCache,
    item: &Item,
    augment: bool,
    teacher: bool,
    rng: &mut ChaCha8Rng,
) -> ItemViews {
    let size = cache.size;
    let mut geometries = [Geometry::identity(size); 2];
    let slot_of = |img: usize| if img == item.images[0] { 0 } else { 1 };
    if augment {
        // As the reference: each image's crop keeps the labelled points of both images.
        let points: Vec<(f32, f32)> = item
            .pairs
            .iter()
            .flat_map(|p| [(p.a_image, p.a), (p.b_image, p.b)])
            .map(|(i, pt)| to_model(pt, cache.source_sizes[i], size))
            .collect();
        for g in geometries.iter_mut() {
            *g = Geometry::random(rng, size, &points);
        }
    }
    let geo_images: [RgbImage; 2] =
        std::array::from_fn(|s| geometries[s].apply(&cache.images[item.images[s]]));
    let view = |rng: &mut ChaCha8Rng| -> [Vec<f32>; 2] {
        std::array::from_fn(|s| {
            let jitter = if augment { Jitter::random(rng) } else { None };
            normalise(&geo_images[s], jitter)
        })
    };
    let student = view(rng);
    let teacher = teacher.then(|| view(rng));
    let place = |img: usize, pt: (u32, u32)| {
        let s = slot_of(img);
        let m = geometries[s].map_point(to_model(pt, cache.source_sizes[img], size), size);
        let (x, y) = nearest_pixel(m, size);
        (s, x, y)
    };
    let pairs = item
        .pairs
        .iter()
        .map(|p| (place(p.a_image, p.a), place(p.b_image, p.b), p.t))
        .collect();
    ItemViews {
        student,
        teacher,
        pairs,
    }
}

/// Builds one batch from `items` (augmenting in parallel); `seed` fixes every random choice.
pub fn make_batch(
    cache: &ImageCache,
    items: &[&Item],
    augment: bool,
    teacher: bool,
    seed: u64,
) -> Batch {
    let views: Vec<ItemViews> = items
        .par_iter()
        .enumerate()
        .map(|(k, item)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(k as u64 * 0x9E37_79B9));
            augment_item(cache, item, augment, teacher, &mut rng)
        })
        .collect();
    let size = cache.size;
    let hw = (size.height * size.width) as i64;
    let mut batch = Batch {
        size,
        images: 2 * items.len(),
        student: Vec::with_capacity(2 * items.len() * 3 * hw as usize),
        teacher: teacher.then(Vec::new),
        index_a: Vec::new(),
        index_b: Vec::new(),
        t: Vec::new(),
    };
    for (k, v) in views.into_iter().enumerate() {
        for s in v.student {
            batch.student.extend_from_slice(&s);
        }
        if let (Some(dst), Some(src)) = (batch.teacher.as_mut(), v.teacher) {
            for s in src {
                dst.extend_from_slice(&s);
            }
        }
        let flat = |(s, x, y): (usize, u32, u32)| {
            (2 * k + s) as i64 * hw + y as i64 * size.width as i64 + x as i64
        };
        for (a, b, t) in v.pairs {
            batch.index_a.push(flat(a));
            batch.index_b.push(flat(b));
            batch.t.push(t as f32);
        }
    }
    batch
}

#[cfg(test)]
mod tests {
    use super::super::data::Pair;
    use super::*;

    const SIZE: Size = Size {
        height: 40,
        width: 60,
    };

    /// A grey image with one red mark at (x, y).
    fn marked(x: u32, y: u32) -> RgbImage {
        let mut img = RgbImage::from_pixel(SIZE.width, SIZE.height, image::Rgb([90, 90, 90]));
        for dy in 0..3 {
            for dx in 0..3 {
                let (px, py) = ((x + dx).saturating_sub(1), (y + dy).saturating_sub(1));
                if px < SIZE.width && py < SIZE.height {
                    img.put_pixel(px, py, image::Rgb([255, 0, 0]));
                }
            }
        }
        img
    }

    #[test]
    fn geometry_keeps_labels_on_their_marks() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (mut flips, mut crops) = (0, 0);
        for i in 0..200 {
            let mark = (
                rng.random_range(2..SIZE.width - 2),
                rng.random_range(2..SIZE.height - 2),
            );
            let other = (
                rng.random_range(0..SIZE.width),
                rng.random_range(0..SIZE.height),
            );
            let img = marked(mark.0, mark.1);
            let pts = [
                (mark.0 as f32, mark.1 as f32),
                (other.0 as f32, other.1 as f32),
            ];
            let g = Geometry::random(&mut rng, SIZE, &pts);
            flips += g.flip as u32;
            let (x0, y0, w, h) = g.crop;
            if (w, h) != (SIZE.width, SIZE.height) {
                crops += 1;
                assert!(
                    w * 4 >= SIZE.width * 3 && h * 4 >= SIZE.height * 3,
                    "crop {w}x{h}"
                );
            }
            for p in pts {
                assert!(
                    p.0 >= x0 as f32
                        && p.0 < (x0 + w) as f32
                        && p.1 >= y0 as f32
                        && p.1 < (y0 + h) as f32,
                    "case {i}: point {p:?} cut off by crop {:?}",
                    g.crop
                );
            }
            let out = g.apply(&img);
            let (x, y) = nearest_pixel(g.map_point(pts[0], SIZE), SIZE);
            let px = out.get_pixel(x, y);
            assert!(
                px[0] > 150 && px[1] < 100,
                "case {i}: {g:?} moved the mark away from its label ({x}, {y}): {px:?}"
            );
        }
        assert!(flips > 60 && crops > 40, "flips {flips} crops {crops}");
    }

    #[test]
    fn crop_sides_stay_within_an_eighth_and_keep_every_point() {
        // At 240x424: at most floor(0.125 x 424) = 53 px off the left, the last kept column at
        // least floor(0.875 x 424) = 371; 30 off the top, the last kept row at least 210.
        let size = Size {
            height: 240,
            width: 424,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut lefts, mut rights) = (std::collections::BTreeSet::new(), Vec::new());
        let mut corners = [false; 4];
        let mut cropped = 0;
        for i in 0..4000 {
            // Half the draws without points (the bounds alone), half with points anywhere.
            let pts: Vec<(f32, f32)> = if i % 2 == 0 {
                vec![]
            } else {
                (0..3)
                    .map(|_| (rng.random_range(0.0..423.0), rng.random_range(0.0..239.0)))
                    .collect()
            };
            let g = Geometry::random(&mut rng, size, &pts);
            let (x0, y0, w, h) = g.crop;
            if (w, h) == (size.width, size.height) {
                continue;
            }
            cropped += 1;
            let (x1, y1) = (x0 + w - 1, y0 + h - 1);
            assert!(
                x0 <= 53 && (371..=423).contains(&x1),
                "case {i}: x {x0}..={x1}"
            );
            assert!(
                y0 <= 30 && (210..=239).contains(&y1),
                "case {i}: y {y0}..={y1}"
            );
            for p in &pts {
                assert!(
                    p.0 >= x0 as f32 && p.0 <= x1 as f32 && p.1 >= y0 as f32 && p.1 <= y1 as f32,
                    "case {i}: point {p:?} cut off by {:?}",
                    g.crop
                );
            }
            if pts.is_empty() {
                lefts.insert(x0);
                rights.push(x1);
                // Each side is drawn on its own: a small or large left cut with a small or
                // large right cut, all four.
                corners[(x0 < 27) as usize * 2 + (x1 > 397) as usize] = true;
            }
        }
        assert!(cropped > 1700, "p 0.5: {cropped} of 4000 cropped");
        assert_eq!(lefts.len(), 54, "every left offset 0..=53 is drawn");
        assert!(rights.contains(&371) && rights.contains(&423));
        assert!(corners.iter().all(|&c| c), "{corners:?}");
    }

    #[test]
    fn jitter_order_is_drawn_per_call_and_followed() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let orders: std::collections::HashSet<String> = (0..2000)
            .filter_map(|_| Jitter::random(&mut rng))
            .map(|j| format!("{:?}", j.order))
            .collect();
        assert_eq!(
            orders.len(),
            24,
            "every order of the four operations occurs"
        );
        // Two greys, brightness 1.5 and contrast 0.5, by hand. Brightness first: 1.0 (clipped
        // from 1.2) and 0.3, mean 0.65, then 0.825 and 0.475. Contrast first: mean 0.5, 0.65 and
        // 0.35, then 0.975 and 0.525.
        let jitter = |order: [JitterOp; 4]| {
            let mut px = vec![[0.8f32; 3], [0.2; 3]];
            Jitter {
                brightness: 1.5,
                contrast: 0.5,
                saturation: 1.0,
                hue: 0.0,
                order,
            }
            .apply(&mut px);
            [px[0][0], px[1][0]]
        };
        use JitterOp::*;
        let close =
            |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5;
        let b_first = jitter([Brightness, Contrast, Saturation, Hue]);
        assert!(close(b_first, [0.825, 0.475]), "{b_first:?}");
        let c_first = jitter([Hue, Contrast, Saturation, Brightness]);
        assert!(close(c_first, [0.975, 0.525]), "{c_first:?}");
    }

    #[test]
    fn batch_indices_follow_flip_to_the_marks() {
        // Two images with marks; the whole augmented batch keeps the labels on the red pixels.
        let cache = ImageCache {
            names: vec!["a".into(), "b".into()],
            images: vec![marked(10, 10), marked(50, 30)],
            source_sizes: vec![(120, 80), (120, 80)],
            size: SIZE,
            resize: Default::default(),
        };
        let item = Item {
            images: [0, 1],
            pairs: vec![Pair {
                a_image: 0,
                a: (21, 21),
                b_image: 1,
                b: (101, 61),
                t: 1,
            }],
        };
        for seed in 0..20 {
            let b = make_batch(&cache, &[&item], true, true, seed);
            assert_eq!(b.images, 2);
            let hw = (SIZE.width * SIZE.height) as usize;
            for idx in [b.index_a[0] as usize, b.index_b[0] as usize] {
                let slot = idx / hw;
                // Undo the normalisation: jitter keeps grey grey (r = g) but red stays redder.
                let red = b.student[slot * 3 * hw + idx % hw] * STD[0] + MEAN[0];
                let green = b.student[slot * 3 * hw + hw + idx % hw] * STD[1] + MEAN[1];
                assert!(
                    red > green + 0.05,
                    "seed {seed}: label left its mark ({red}, {green})"
                );
            }
            assert_eq!(b.teacher.as_ref().unwrap().len(), b.student.len());
        }
    }

    #[test]
    fn jitter_keeps_range_and_hue_shift_round_trips() {
        let mut px = vec![[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]];
        Jitter {
            brightness: 1.7,
            contrast: 1.5,
            saturation: 1.5,
            hue: 0.1,
            order: Jitter::LISTED,
        }
        .apply(&mut px);
        assert!(px.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
        let c = [0.2, 0.5, 0.9];
        let back = shift_hue(shift_hue(c, 0.3), -0.3);
        assert!(c.iter().zip(back).all(|(a, b)| (a - b).abs() < 1e-5));
    }
}
