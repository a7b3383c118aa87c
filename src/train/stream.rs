//! Training images streamed from disk instead of cached: when every image at network size would
//! not fit the memory budget (`--cache-budget`), each batch's images are decoded and resized on
//! rayon worker threads a few batches ahead of the augmenter, through a bounded queue, and
//! dropped after use. A batch's images get local indices, so `augment::make_batch` sees the same
//! pixels, points and seeds as with the cache and makes the same batch.

use anyhow::{bail, Result};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};

use super::data::{ImageCache, Item, Pair, Size};

pub use super::budget::{cache_bytes, default_budget};

/// Batches decoded ahead of the augmenter: enough to hide a slow file, few enough to stay small.
pub const DECODE_AHEAD: usize = 4;

/// Where training images come from.
pub enum Source {
    /// All of them decoded once, in `Dataset::cache`.
    Cached,
    /// Decoded per batch from these paths (indexed like the cache's names).
    Streamed(Vec<PathBuf>),
}

/// A batch's images decoded, and its items renumbered to index them.
pub struct Decoded {
    pub cache: ImageCache,
    pub items: Vec<Item>,
}

/// Renumbers the images of `items` 0, 1, ... in order of first use; returns the global index of
/// each local one and the renumbered items.
pub fn localise(items: &[&Item]) -> (Vec<usize>, Vec<Item>) {
    let mut local: HashMap<usize, usize> = HashMap::new();
    let mut globals = Vec::new();
    let mut id = |g: usize| {
        *local.entry(g).or_insert_with(|| {
            globals.push(g);
            globals.len() - 1
        })
    };
    let items = items
        .iter()
        .map(|item| Item {
            images: item.images.map(&mut id),
            pairs: item
                .pairs
                .iter()
                .map(|p| Pair {
                    a_image: id(p.a_image),
                    b_image: id(p.b_image),
                    ..*p
                })
                .collect(),
        })
        .collect();
    (globals, items)
}

/// Decodes and resizes the images of `items` (in parallel, as the cache does), checking each
/// against the source size the labels were resolved with.
pub fn decode(
    paths: &[PathBuf],
    full: &ImageCache,
    items: &[&Item],
    size: Size,
) -> Result<Decoded> {
    let (globals, items) = localise(items);
    let batch_paths: Vec<PathBuf> = globals.iter().map(|&g| paths[g].clone()).collect();
    let names = globals.iter().map(|&g| full.names[g].clone()).collect();
    let cache = ImageCache::load_paths(&batch_paths, names, size, full.resize)?;
    for (k, &g) in globals.iter().enumerate() {
        if cache.source_sizes[k] != full.source_sizes[g] {
            bail!(
                "{} changed during training: it was {}x{} at start-up, now {}x{}",
                paths[g].display(),
                full.source_sizes[g].0,
                full.source_sizes[g].1,
                cache.source_sizes[k].0,
                cache.source_sizes[k].1
            );
        }
    }
    Ok(Decoded { cache, items })
}

/// Decodes the batches `batches` (item indices into `items`) one after another into `tx`, until
/// the end, `stop`, an error (sent, then the end) or the receiver is gone.
pub fn decode_batches(
    paths: &[PathBuf],
    full: &ImageCache,
    items: &[Item],
    batches: &[&[usize]],
    stop: &AtomicBool,
    tx: SyncSender<Result<Decoded>>,
) {
    for chunk in batches {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let refs: Vec<&Item> = chunk.iter().map(|&i| &items[i]).collect();
        let decoded = decode(paths, full, &refs, full.size);
        let failed = decoded.is_err();
        if tx.send(decoded).is_err() || failed {
            break;
        }
    }
}

/// A queue of `DECODE_AHEAD` decoded batches.
pub fn queue() -> (SyncSender<Result<Decoded>>, Receiver<Result<Decoded>>) {
    std::sync::mpsc::sync_channel(DECODE_AHEAD)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn localise_renumbers_images_and_keeps_pairs_apart() {
        let p = |a: usize, b: usize| Pair {
            a_image: a,
            a: (1, 2),
            b_image: b,
            b: (3, 4),
            t: 1,
        };
        let first = Item {
            images: [7, 3],
            pairs: vec![p(7, 3), p(3, 3)],
        };
        let second = Item {
            images: [3, 9],
            pairs: vec![p(9, 9)],
        };
        let (globals, items) = localise(&[&first, &second]);
        assert_eq!(globals, vec![7, 3, 9]);
        assert_eq!(items[0].images, [0, 1]);
        assert_eq!(items[0].pairs, vec![p(0, 1), p(1, 1)]);
        assert_eq!(items[1].images, [1, 2]);
        assert_eq!(items[1].pairs, vec![p(2, 2)]);
    }
}
