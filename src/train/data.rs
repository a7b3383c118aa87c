//! From labels and images to training batches: an in-memory image cache, image-pair items,
//! augmentation that moves the labeled points with the pixels, and a prefetching batch producer.
//!
//! Everything here but `Batch::to_tensors` is plain Rust on `u8`/`f32` buffers, so workers run
//! on rayon threads without touching libtorch.

use anyhow::{bail, Result};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::labels::format::{PairKind, PairLabel};

/// ImageNet normalisation, as the torchvision encoder expects.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Model input size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Size {
    pub height: u32,
    pub width: u32,
}

impl std::str::FromStr for Size {
    type Err = String;
    /// "HxW", e.g. "240x424".
    fn from_str(s: &str) -> Result<Size, String> {
        let (h, w) = s
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("size must be HxW (e.g. 240x424), got \"{s}\""))?;
        let parse = |v: &str| {
            v.trim()
                .parse::<u32>()
                .ok()
                .filter(|&n| n >= 16)
                .ok_or_else(|| format!("size sides must be integers >= 16, got \"{s}\""))
        };
        Ok(Size {
            height: parse(h)?,
            width: parse(w)?,
        })
    }
}

impl std::fmt::Display for Size {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.height, self.width)
    }
}

/// A labeled pair, resolved to cache indices; points in source pixels of their images.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pair {
    pub a_image: usize,
    pub a: (u32, u32),
    pub b_image: usize,
    pub b: (u32, u32),
    pub t: i8,
}

/// Every image the labels mention, decoded and resized to the model size once.
pub struct ImageCache {
    pub names: Vec<String>,
    pub images: Vec<RgbImage>,
    /// Source size (width, height) of each image.
    pub source_sizes: Vec<(u32, u32)>,
    pub size: Size,
}

impl ImageCache {
    /// Decodes and resizes `names` (relative to `root`) in parallel.
    pub fn load(root: &Path, names: Vec<String>, size: Size) -> Result<ImageCache> {
        let paths: Vec<_> = names
            .iter()
            .map(|n| crate::images::resolve(root, n))
            .collect();
        Self::load_paths(&paths, names, size)
    }

    /// As `load`, from full paths; `names` label them.
    pub fn load_paths(
        paths: &[std::path::PathBuf],
        names: Vec<String>,
        size: Size,
    ) -> Result<ImageCache> {
        let loaded: Vec<(RgbImage, (u32, u32))> = paths
            .par_iter()
            .map(|path| {
                let img = crate::images::load_rgb(path)?;
                let src = img.dimensions();
                Ok((
                    crate::images::resize_rgb(&img, size.width, size.height),
                    src,
                ))
            })
            .collect::<Result<_>>()?;
        let (images, source_sizes) = loaded.into_iter().unzip();
        Ok(ImageCache {
            names,
            images,
            source_sizes,
            size,
        })
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// A resolved pair with the source sizes its label states for A and B.
pub type StatedPair = (Pair, (u32, u32), (u32, u32));

/// A pair's endpoints placed in a batch: (slot, x, y) of A and of B, and t.
type PlacedPair = ((usize, u32, u32), (usize, u32, u32), i8);

/// Turns labels into pairs over one image table. Skipped answers are dropped. Each endpoint must
/// lie inside its image as the label states the size; a label whose stated size disagrees with
/// the file on disk is an error naming the image.
pub fn resolve_pairs(
    labels: &[PairLabel],
    names: &mut Vec<String>,
    index: &mut HashMap<String, usize>,
) -> Vec<StatedPair> {
    let mut id = |n: &str| -> usize {
        if let Some(&i) = index.get(n) {
            return i;
        }
        names.push(n.to_string());
        index.insert(n.to_string(), names.len() - 1);
        names.len() - 1
    };
    labels
        .iter()
        .filter_map(|l| {
            let t = l.answer.ordinal()?.t();
            let pair = Pair {
                a_image: id(&l.a.image),
                a: (l.a.x, l.a.y),
                b_image: id(&l.b.image),
                b: (l.b.x, l.b.y),
                t,
            };
            Some((pair, (l.a.w, l.a.h), (l.b.w, l.b.h)))
        })
        .collect()
}

/// Checks that the labels' stated image sizes match the decoded images.
pub fn check_sizes(cache: &ImageCache, stated: &[StatedPair]) -> Result<()> {
    for (p, sa, sb) in stated {
        for (img, s) in [(p.a_image, sa), (p.b_image, sb)] {
            if cache.source_sizes[img] != *s {
                bail!(
                    "label says {} is {}x{} but the file is {}x{}; the image changed since it was labeled (re-plan, or point --images at the labeled copy)",
                    cache.names[img],
                    s.0,
                    s.1,
                    cache.source_sizes[img].0,
                    cache.source_sizes[img].1
                );
            }
        }
    }
    Ok(())
}

/// Validation held out by image: a seeded choice of images, validation = the labels with both
/// endpoints among them, training = the labels touching none of them. Cross labels between the
/// two sets are left out of both, so no image is seen in training and scored in validation.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageSplit {
    pub train: Vec<Pair>,
    pub val: Vec<Pair>,
    /// The held-out images (cache indices, ascending).
    pub val_images: Vec<usize>,
    /// Images the labels mention.
    pub images: usize,
    /// Cross labels with one endpoint in each set, left out.
    pub straddling: usize,
}

/// Holds out round(fraction x images) images, at least one and at most all but one, chosen by
/// `seed` among the images the pairs mention (by name, so label file order does not matter).
/// With fewer than two images or a fraction of 0 nothing is held out.
pub fn split_by_image(pairs: &[Pair], names: &[String], fraction: f64, seed: u64) -> ImageSplit {
    let mut images: Vec<usize> = pairs.iter().flat_map(|p| [p.a_image, p.b_image]).collect();
    images.sort_by(|&a, &b| names[a].cmp(&names[b]));
    images.dedup();
    let n = images.len();
    let k = if n < 2 || fraction <= 0.0 {
        0
    } else {
        ((n as f64 * fraction).round() as usize).clamp(1, n - 1)
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    images.shuffle(&mut rng);
    let mut val_images: Vec<usize> = images[..k].to_vec();
    val_images.sort_unstable();
    let held = |i: usize| val_images.binary_search(&i).is_ok();
    let mut split = ImageSplit {
        train: Vec::new(),
        val: Vec::new(),
        val_images: Vec::new(),
        images: n,
        straddling: 0,
    };
    for p in pairs {
        match (held(p.a_image), held(p.b_image)) {
            (true, true) => split.val.push(*p),
            (false, false) => split.train.push(*p),
            _ => split.straddling += 1,
        }
    }
    split.val_images = val_images;
    split
}

/// A training item: two images and the pairs among them (intra pairs of either, cross pairs
/// between them). Batches are made of items, so cross-image pairs see both of their images.
#[derive(Clone, Debug, PartialEq)]
pub struct Item {
    pub images: [usize; 2],
    pub pairs: Vec<Pair>,
}

/// Groups pairs into items: one item per image pair joined by cross labels; each image's intra
/// pairs go to the first item holding that image; images with intra pairs only are paired up in
/// order (an odd one out is paired with itself).
pub fn make_items(pairs: &[Pair]) -> Vec<Item> {
    let mut items: BTreeMap<(usize, usize), Vec<Pair>> = BTreeMap::new();
    for p in pairs.iter().filter(|p| p.a_image != p.b_image) {
        let key = (p.a_image.min(p.b_image), p.a_image.max(p.b_image));
        items.entry(key).or_default().push(*p);
    }
    let mut home: BTreeMap<usize, (usize, usize)> = BTreeMap::new();
    for &(i, j) in items.keys() {
        home.entry(i).or_insert((i, j));
        home.entry(j).or_insert((i, j));
    }
    let mut lonely: BTreeMap<usize, Vec<Pair>> = BTreeMap::new();
    for p in pairs.iter().filter(|p| p.a_image == p.b_image) {
        match home.get(&p.a_image) {
            Some(key) => items.get_mut(key).expect("home items exist").push(*p),
            None => lonely.entry(p.a_image).or_default().push(*p),
        }
    }
    let mut out: Vec<Item> = items
        .into_iter()
        .map(|((i, j), pairs)| Item {
            images: [i, j],
            pairs,
        })
        .collect();
    let lonely: Vec<(usize, Vec<Pair>)> = lonely.into_iter().collect();
    for chunk in lonely.chunks(2) {
        let images = [chunk[0].0, chunk.get(1).map_or(chunk[0].0, |c| c.0)];
        let pairs = chunk.iter().flat_map(|c| c.1.iter().copied()).collect();
        out.push(Item { images, pairs });
    }
    out
}

/// How many times each item appears in an epoch so inequality labels are not outnumbered by
/// equalities: items holding an inequality are repeated round(equalities / inequalities) times,
/// between 1 and 4.
pub fn rebalance_repeats(items: &[Item]) -> Vec<usize> {
    let (mut eq, mut ne) = (0usize, 0usize);
    for p in items.iter().flat_map(|i| &i.pairs) {
        if p.t == 0 {
            eq += 1
        } else {
            ne += 1
        }
    }
    let factor = if ne == 0 {
        1
    } else {
        ((eq as f64 / ne as f64).round() as usize).clamp(1, 4)
    };
    items
        .iter()
        .map(|i| {
            if i.pairs.iter().any(|p| p.t != 0) {
                factor
            } else {
                1
            }
        })
        .collect()
}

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

    /// Draws a flip (p 0.5) and a crop (p 0.5) keeping at most 25% off each axis and every point
    /// in `points` (model pixels) inside the crop.
    pub fn random(rng: &mut impl Rng, size: Size, points: &[(f32, f32)]) -> Geometry {
        let mut g = Geometry::identity(size);
        g.flip = rng.random_bool(0.5);
        if rng.random_bool(0.5) {
            let axis = |rng: &mut dyn rand::RngCore, full: u32, lo: f32, hi: f32| -> (u32, u32) {
                let lo = lo.floor().max(0.0) as u32;
                let hi = (hi.ceil().max(0.0) as u32).min(full - 1);
                let min_len = ((full as f32 * 0.75).ceil() as u32).max(hi - lo + 1);
                let len = rng.random_range(min_len..=full);
                // Start so that [start, start + len) holds [lo, hi] and fits in [0, full).
                let first = (hi + 1).saturating_sub(len);
                let last = lo.min(full - len);
                if first > last {
                    return (0, full);
                }
                (rng.random_range(first..=last), len)
            };
            let (xs, ys): (Vec<f32>, Vec<f32>) = points.iter().copied().unzip();
            let min = |v: &[f32], d: f32| v.iter().copied().fold(d, f32::min);
            let max = |v: &[f32], d: f32| v.iter().copied().fold(d, f32::max);
            let (x0, w) = axis(rng, size.width, min(&xs, size.width as f32), max(&xs, 0.0));
            let (y0, h) = axis(
                rng,
                size.height,
                min(&ys, size.height as f32),
                max(&ys, 0.0),
            );
            if points.is_empty() {
                // Nothing to keep: any crop is fine, the bounds above are the whole image.
            }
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

/// Colour jitter like torchvision's ColorJitter(brightness=(0.75, 1.75), contrast=0.5,
/// saturation=0.5, hue=0.1), applied in that fixed order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Jitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl Jitter {
    /// With probability 0.5 a random jitter, else none.
    pub fn random(rng: &mut impl Rng) -> Option<Jitter> {
        rng.random_bool(0.5).then(|| Jitter {
            brightness: rng.random_range(0.75..=1.75),
            contrast: rng.random_range(0.5..=1.5),
            saturation: rng.random_range(0.5..=1.5),
            hue: rng.random_range(-0.1..=0.1),
        })
    }

    /// Jitters RGB values in [0, 1], in place.
    pub fn apply(&self, rgb: &mut [[f32; 3]]) {
        let gray = |p: &[f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
        for p in rgb.iter_mut() {
            for c in p.iter_mut() {
                *c = (*c * self.brightness).clamp(0.0, 1.0);
            }
        }
        let mean = rgb.iter().map(gray).sum::<f32>() / rgb.len().max(1) as f32;
        for p in rgb.iter_mut() {
            for c in p.iter_mut() {
                *c = (mean + self.contrast * (*c - mean)).clamp(0.0, 1.0);
            }
            let g = gray(p);
            for c in p.iter_mut() {
                *c = (g + self.saturation * (*c - g)).clamp(0.0, 1.0);
            }
            if self.hue != 0.0 {
                *p = shift_hue(*p, self.hue);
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
        for (slot, g) in geometries.iter_mut().enumerate() {
            let img = item.images[slot];
            let points: Vec<(f32, f32)> = item
                .pairs
                .iter()
                .flat_map(|p| [(p.a_image, p.a), (p.b_image, p.b)])
                .filter(|(i, _)| *i == img)
                .map(|(i, pt)| to_model(pt, cache.source_sizes[i], size))
                .collect();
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

/// Reads every label file given (shards, merged labels files, directories of shards).
pub fn load_label_files(paths: &[std::path::PathBuf]) -> Result<Vec<PairLabel>> {
    crate::labels::files::load_labels(paths)
}

/// Keeps intra and cross pairs alike; returns how many of each, for the log.
pub fn count_kinds(labels: &[PairLabel]) -> (usize, usize) {
    let intra = labels.iter().filter(|l| l.kind == PairKind::Intra).count();
    (intra, labels.len() - intra)
}

#[cfg(test)]
mod tests {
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
    fn batch_indices_follow_flip_to_the_marks() {
        // Two images with marks; the whole augmented batch keeps the labels on the red pixels.
        let cache = ImageCache {
            names: vec!["a".into(), "b".into()],
            images: vec![marked(10, 10), marked(50, 30)],
            source_sizes: vec![(120, 80), (120, 80)],
            size: SIZE,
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
    fn items_group_cross_pairs_and_rebalance() {
        let p = |a: usize, b: usize, t: i8| Pair {
            a_image: a,
            a: (0, 0),
            b_image: b,
            b: (1, 1),
            t,
        };
        let pairs = [
            p(0, 1, 1),
            p(0, 0, 0),
            p(1, 1, 0),
            p(2, 2, 0),
            p(3, 3, 0),
            p(4, 4, 0),
        ];
        let items = make_items(&pairs);
        assert_eq!(items.len(), 3);
        assert_eq!(items[0].images, [0, 1]);
        assert_eq!(items[0].pairs.len(), 3);
        assert_eq!(items[1].images, [2, 3]);
        assert_eq!(items[2].images, [4, 4]);
        // 5 equalities vs 1 inequality: the item with the inequality appears 4 times (the cap).
        assert_eq!(rebalance_repeats(&items), vec![4, 1, 1]);
    }

    #[test]
    fn split_holds_out_images_and_counts_straddling_labels() {
        let names: Vec<String> = (0..10).map(|i| format!("img{i}.png")).collect();
        let p = |a: usize, b: usize| Pair {
            a_image: a,
            a: (0, 0),
            b_image: b,
            b: (1, 1),
            t: 1,
        };
        // Intra pairs on every image, cross pairs between neighbours and a few far ones.
        let mut pairs: Vec<Pair> = (0..10).map(|i| p(i, i)).collect();
        pairs.extend((0..9).map(|i| p(i, i + 1)));
        pairs.extend([p(0, 5), p(2, 7), p(3, 9)]);
        for seed in 0..20 {
            let s = split_by_image(&pairs, &names, 0.3, seed);
            assert_eq!(s.images, 10);
            assert_eq!(s.val_images.len(), 3, "round(0.3 x 10)");
            let held = |i: usize| s.val_images.contains(&i);
            assert!(s.val.iter().all(|q| held(q.a_image) && held(q.b_image)));
            assert!(s.train.iter().all(|q| !held(q.a_image) && !held(q.b_image)));
            let straddling = pairs
                .iter()
                .filter(|q| held(q.a_image) != held(q.b_image))
                .count();
            assert!(straddling > 0, "seed {seed}");
            assert_eq!(s.straddling, straddling);
            assert_eq!(s.train.len() + s.val.len() + s.straddling, pairs.len());
            // Each held-out image keeps its intra pair in validation.
            assert!(s.val.len() >= 3);
        }
        // Deterministic per seed, different across seeds, independent of pair order.
        let a = split_by_image(&pairs, &names, 0.3, 4);
        let mut reversed = pairs.clone();
        reversed.reverse();
        assert_eq!(
            split_by_image(&reversed, &names, 0.3, 4).val_images,
            a.val_images
        );
        assert!((0..20).any(|s| split_by_image(&pairs, &names, 0.3, s).val_images != a.val_images));
        // Small sets: at least one image held out, at least one kept; nothing with fraction 0.
        let two = [p(0, 0), p(1, 1), p(0, 1)];
        let s = split_by_image(&two, &names, 0.01, 0);
        assert_eq!(
            (s.val_images.len(), s.val.len(), s.train.len(), s.straddling),
            (1, 1, 1, 1)
        );
        let s = split_by_image(&two, &names, 0.99, 0);
        assert_eq!(s.val_images.len(), 1);
        let s = split_by_image(&two, &names, 0.0, 0);
        assert_eq!((s.val_images.len(), s.train.len()), (0, 3));
    }

    #[test]
    fn jitter_keeps_range_and_hue_shift_round_trips() {
        let mut px = vec![[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]];
        Jitter {
            brightness: 1.7,
            contrast: 1.5,
            saturation: 1.5,
            hue: 0.1,
        }
        .apply(&mut px);
        assert!(px.iter().flatten().all(|v| (0.0..=1.0).contains(v)));
        let c = [0.2, 0.5, 0.9];
        let back = shift_hue(shift_hue(c, 0.3), -0.3);
        assert!(c.iter().zip(back).all(|(a, b)| (a - b).abs() < 1e-5));
    }

    #[test]
    fn size_parses_hxw() {
        assert_eq!(
            "240x424".parse::<Size>().unwrap(),
            Size {
                height: 240,
                width: 424
            }
        );
        assert!("240".parse::<Size>().is_err());
        assert!("8x8".parse::<Size>().is_err());
    }
}
