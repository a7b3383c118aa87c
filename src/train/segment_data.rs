//! The data of a segmentation run (`wrizz train --task segment`): every image under `--images`
//! with its class mask under `--masks` (read through the tier map), both brought to the model
//! size once (the mask by nearest neighbour), a held-out block of images, and augmented batches
//! whose flip and crop move the mask with the pixels.
//!
//! Plain Rust on `u8`/`f32` buffers, so decoding and augmenting run on rayon threads.

use anyhow::{bail, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::Path;

use super::augment::{normalise, Geometry, Jitter};
use super::data::{ImageCache, Size};
use crate::tiers::mask::{mask_path, read_mask, ClassMask};
use crate::tiers::TierMap;

/// The class id of an ignored pixel in a resized mask (a map has at most 255 classes, 0..=254).
pub const IGNORED: u8 = 255;

/// The target cross-entropy skips (torch's default `ignore_index`).
pub const IGNORE_INDEX: i64 = -100;

/// Images and their masks at the model size, and the split.
pub struct SegmentData {
    pub cache: ImageCache,
    /// Per image, class ids at the model size, row-major; `IGNORED` on ignored classes.
    pub targets: Vec<Vec<u8>>,
    /// Cache indices of the training and the held-out images.
    pub train: Vec<usize>,
    pub val: Vec<usize>,
}

impl SegmentData {
    /// Loads every image under `images` and its mask under `masks` (`mask::mask_path`) at
    /// `size` (images resized by `resize`, masks by nearest class), holding out the last `val_fraction` of them in name order. Errors name the file:
    /// a missing mask, a mask of another size than its image, classes the map does not list.
    pub fn load(
        images: &Path,
        masks: &Path,
        map: &TierMap,
        size: Size,
        resize: crate::images::Resize,
        val_fraction: f64,
    ) -> Result<SegmentData> {
        let names = crate::images::find_images(images)?;
        if names.is_empty() {
            bail!("no images under {}", images.display());
        }
        let loaded: Vec<_> = names
            .par_iter()
            .map(|rel| {
                let path = crate::images::resolve(images, rel);
                let img = crate::images::load_rgb(&path)?;
                let mask = read_image_mask(map, masks, rel, img.dimensions())?;
                let small = resize.apply(&img, size.width, size.height);
                Ok((small, img.dimensions(), nearest_classes(&mask, map, size)))
            })
            .collect::<Result<_>>()?;
        let mut cache = ImageCache {
            names,
            images: Vec::with_capacity(loaded.len()),
            source_sizes: Vec::with_capacity(loaded.len()),
            size,
            resize,
        };
        let mut targets = Vec::with_capacity(loaded.len());
        for (img, source, target) in loaded {
            cache.images.push(img);
            cache.source_sizes.push(source);
            targets.push(target);
        }
        let (train, val) = split_blocks(cache.names.len(), val_fraction);
        Ok(SegmentData {
            cache,
            targets,
            train,
            val,
        })
    }
}

/// The mask of image `rel` under `masks`, checked to be `image_size` (width, height).
pub fn read_image_mask(
    map: &TierMap,
    masks: &Path,
    rel: &str,
    image_size: (u32, u32),
) -> Result<ClassMask> {
    let path = mask_path(masks, rel)?;
    let mask = read_mask(map, &path)?;
    if (mask.w, mask.h) != image_size {
        bail!(
            "{}: the mask is {}x{} but its image {rel} is {}x{}",
            path.display(),
            mask.w,
            mask.h,
            image_size.0,
            image_size.1
        );
    }
    Ok(mask)
}

/// The source index (0..src) nearest to output pixel `i` of `out` pixels spanning `src` pixels.
pub fn nearest_index(i: u32, out: u32, src: u32) -> u32 {
    (((i as u64 * 2 + 1) * src as u64) / (2 * out as u64)).min(src as u64 - 1) as u32
}

/// A mask's class ids at `size` by nearest neighbour, `IGNORED` on ignored classes.
pub fn nearest_classes(mask: &ClassMask, map: &TierMap, size: Size) -> Vec<u8> {
    let xs: Vec<u32> = (0..size.width)
        .map(|x| nearest_index(x, size.width, mask.w))
        .collect();
    let mut out = Vec::with_capacity((size.width * size.height) as usize);
    for y in 0..size.height {
        let sy = nearest_index(y, size.height, mask.h);
        out.extend(xs.iter().map(|&sx| {
            let c = mask.class_at(sx, sy);
            if map.tier(c).is_some() {
                c
            } else {
                IGNORED
            }
        }));
    }
    out
}

/// Training and held-out indices of `n` images in name order: the held-out set is the last
/// round(fraction x n) of them (at least one, at most n - 1; none for fraction 0 or one image),
/// one block, because neighbouring frames of a recording are near copies and a random choice
/// would leak them into training.
pub fn split_blocks(n: usize, fraction: f64) -> (Vec<usize>, Vec<usize>) {
    let k = if n < 2 || fraction <= 0.0 {
        0
    } else {
        ((n as f64 * fraction).round() as usize).clamp(1, n - 1)
    };
    ((0..n - k).collect(), (n - k..n).collect())
}

/// A class map (model size) under a geometry: the crop resized back by nearest neighbour, then
/// the flip, exactly where `Geometry::apply` moves the pixels.
pub fn apply_to_classes(g: &Geometry, classes: &[u8], size: Size) -> Vec<u8> {
    let (x0, y0, cw, ch) = g.crop;
    let (w, h) = (size.width, size.height);
    let xs: Vec<u32> = (0..w)
        .map(|x| {
            let x = if g.flip { w - 1 - x } else { x };
            x0 + nearest_index(x, w, cw)
        })
        .collect();
    let mut out = Vec::with_capacity(classes.len());
    for y in 0..h {
        let row = (y0 + nearest_index(y, h, ch)) * w;
        out.extend(xs.iter().map(|&sx| classes[(row + sx) as usize]));
    }
    out
}

/// One batch: normalised images (N x 3 x H x W) and per-pixel targets (N x H x W), ignored
/// pixels as `IGNORE_INDEX`.
pub struct SegmentBatch {
    pub size: Size,
    pub images: usize,
    pub pixels: Vec<f32>,
    pub targets: Vec<i64>,
}

/// The batch of images `indices`; `seed` fixes the flips, crops and jitter.
pub fn make_batch(data: &SegmentData, indices: &[usize], augment: bool, seed: u64) -> SegmentBatch {
    let size = data.cache.size;
    let views: Vec<(Vec<f32>, Vec<u8>)> = indices
        .par_iter()
        .enumerate()
        .map(|(k, &i)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_add(k as u64 * 0x9E37_79B9));
            let image = &data.cache.images[i];
            if !augment {
                return (normalise(image, None), data.targets[i].clone());
            }
            // Any crop keeping 75% of each side holds the centre, so asking for it costs nothing.
            let centre = [(size.width as f32 / 2.0, size.height as f32 / 2.0)];
            let g = Geometry::random(&mut rng, size, &centre);
            let jitter = Jitter::random(&mut rng);
            (
                normalise(&g.apply(image), jitter),
                apply_to_classes(&g, &data.targets[i], size),
            )
        })
        .collect();
    let mut batch = SegmentBatch {
        size,
        images: indices.len(),
        pixels: Vec::new(),
        targets: Vec::new(),
    };
    for (pixels, classes) in views {
        batch.pixels.extend_from_slice(&pixels);
        batch.targets.extend(classes.iter().map(|&c| {
            if c == IGNORED {
                IGNORE_INDEX
            } else {
                c as i64
            }
        }));
    }
    batch
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    const SIZE: Size = Size {
        height: 24,
        width: 40,
    };

    #[test]
    fn nearest_index_covers_the_source_evenly() {
        assert_eq!(nearest_index(0, 4, 8), 1);
        assert_eq!(nearest_index(3, 4, 8), 7);
        assert_eq!(nearest_index(0, 8, 4), 0);
        assert_eq!(nearest_index(7, 8, 4), 3);
        assert_eq!(
            (0..5).map(|i| nearest_index(i, 5, 5)).collect::<Vec<_>>(),
            [0, 1, 2, 3, 4]
        );
    }

    #[test]
    fn held_out_images_are_the_last_block() {
        assert_eq!(split_blocks(10, 0.2), ((0..8).collect(), vec![8, 9]));
        assert_eq!(split_blocks(3, 0.01), (vec![0, 1], vec![2]));
        assert_eq!(split_blocks(3, 0.99), (vec![0], vec![1, 2]));
        assert_eq!(split_blocks(1, 0.5), (vec![0], vec![]));
        assert_eq!(split_blocks(4, 0.0), ((0..4).collect(), vec![]));
    }

    #[test]
    fn flips_and_crops_move_the_mask_with_the_pixels() {
        // Each pixel's colour encodes its class: red = 10 x class, so the augmented image and
        // the augmented classes must agree at every pixel the crop keeps sharp.
        let classes: Vec<u8> = (0..SIZE.height)
            .flat_map(|y| (0..SIZE.width).map(move |x| ((x / 5 + 3 * (y / 6)) % 20) as u8))
            .collect();
        let img = RgbImage::from_fn(SIZE.width, SIZE.height, |x, y| {
            Rgb([10 * classes[(y * SIZE.width + x) as usize], 0, 0])
        });
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut flips, mut crops) = (0, 0);
        for case in 0..60 {
            let centre = [(20.0, 12.0)];
            let g = Geometry::random(&mut rng, SIZE, &centre);
            flips += g.flip as u32;
            crops += (g.crop != (0, 0, SIZE.width, SIZE.height)) as u32;
            let moved = apply_to_classes(&g, &classes, SIZE);
            let pixels = g.apply(&img);
            let agree = moved
                .iter()
                .zip(pixels.pixels())
                .filter(|(&c, p)| (p[0] as i32 - 10 * c as i32).abs() <= 2)
                .count();
            // Resampling blurs the edges between classes; the interiors must match.
            assert!(
                agree * 10 >= moved.len() * 6,
                "case {case}: {g:?}: only {agree} of {} pixels agree",
                moved.len()
            );
        }
        assert!(flips > 15 && crops > 15, "flips {flips} crops {crops}");
    }

    #[test]
    fn batches_mark_ignored_pixels_for_cross_entropy() {
        let data = SegmentData {
            cache: ImageCache {
                names: vec!["a.png".into()],
                images: vec![RgbImage::new(SIZE.width, SIZE.height)],
                source_sizes: vec![(SIZE.width, SIZE.height)],
                size: SIZE,
                resize: Default::default(),
            },
            targets: vec![(0..SIZE.width * SIZE.height)
                .map(|i| if i % 3 == 0 { IGNORED } else { (i % 7) as u8 })
                .collect()],
            train: vec![0],
            val: vec![],
        };
        let b = make_batch(&data, &[0, 0], false, 1);
        assert_eq!(b.images, 2);
        assert_eq!(b.pixels.len(), 2 * 3 * (SIZE.width * SIZE.height) as usize);
        assert_eq!(b.targets.len(), 2 * (SIZE.width * SIZE.height) as usize);
        assert_eq!(b.targets[0], IGNORE_INDEX);
        assert_eq!(b.targets[1], 1);
        let ignored = b.targets.iter().filter(|&&t| t == IGNORE_INDEX).count();
        assert_eq!(ignored, 2 * (SIZE.width * SIZE.height).div_ceil(3) as usize);
    }
}
