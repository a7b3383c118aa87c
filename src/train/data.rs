//! From label files and images to training items: an in-memory image cache, labels resolved to
//! pairs, the validation split by image, image-pair items and their rebalancing. Augmentation
//! and batches are in `augment`.
//!
//! Plain Rust on `u8` buffers, so decoding runs on rayon threads without touching libtorch.

use anyhow::{bail, Result};
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::labels::format::{PairKind, PairLabel};

/// ImageNet normalisation, as the torchvision encoder expects.
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];

pub use super::config::Size;
pub use crate::images::Resize;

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
    /// How the images were resized to `size` (images decoded later, streamed, are resized so too).
    pub resize: Resize,
}

impl ImageCache {
    /// Decodes and resizes `names` (relative to `root`) in parallel.
    pub fn load(root: &Path, names: Vec<String>, size: Size, resize: Resize) -> Result<ImageCache> {
        let paths: Vec<_> = names
            .iter()
            .map(|n| crate::images::resolve(root, n))
            .collect();
        Self::load_paths(&paths, names, size, resize)
    }

    /// As `load`, from full paths; `names` label them.
    pub fn load_paths(
        paths: &[std::path::PathBuf],
        names: Vec<String>,
        size: Size,
        resize: Resize,
    ) -> Result<ImageCache> {
        // Each image resized, with its size on disk; or why it could not be read.
        type Decoded = Result<(RgbImage, (u32, u32)), String>;
        let loaded: Vec<Decoded> = paths
            .par_iter()
            .map(|path| {
                let img = crate::images::load_rgb(path).map_err(|e| format!("{e:#}"))?;
                let src = img.dimensions();
                Ok((resize.apply(&img, size.width, size.height), src))
            })
            .collect();
        // Every unreadable image in one error, so that fixing them takes one pass, not one run
        // per file.
        let mut unreadable: Vec<String> = loaded
            .iter()
            .filter_map(|r| r.as_ref().err().cloned())
            .collect();
        // By path, as plan lists them (the callers' order is the labels', not the folder's).
        unreadable.sort();
        match unreadable.len() {
            0 => {}
            1 => anyhow::bail!("{}", unreadable[0]),
            _ => anyhow::bail!(
                "{}",
                crate::images::unreadable_report(&unreadable, paths.len())
            ),
        }
        let (images, source_sizes) = loaded.into_iter().filter_map(Result::ok).unzip();
        Ok(ImageCache {
            names,
            images,
            source_sizes,
            size,
            resize,
        })
    }

    /// A cache of images already decoded (at any size), resized to `size`; `names` label them.
    pub fn from_photos<'a>(
        names: Vec<String>,
        photos: impl IntoIterator<Item = &'a RgbImage>,
        size: Size,
        resize: Resize,
    ) -> ImageCache {
        let photos: Vec<&RgbImage> = photos.into_iter().collect();
        let (images, source_sizes) = photos
            .par_iter()
            .map(|img| (resize.apply(img, size.width, size.height), img.dimensions()))
            .unzip();
        ImageCache {
            names,
            images,
            source_sizes,
            size,
            resize,
        }
    }

    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// A resolved pair with the source sizes its label states for A and B.
pub type StatedPair = (Pair, (u32, u32), (u32, u32));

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

/// Checks that the labels' stated image sizes match the decoded images (under `images`, the
/// folder the cache was read from, to tell a plan older than EXIF orientation from a change).
pub fn check_sizes(cache: &ImageCache, stated: &[StatedPair], images: &Path) -> Result<()> {
    for (p, sa, sb) in stated {
        for (img, s) in [(p.a_image, sa), (p.b_image, sb)] {
            let file = cache.source_sizes[img];
            if file == *s {
                continue;
            }
            let name = &cache.names[img];
            let path = crate::images::resolve(images, name);
            let why = crate::images::sideways_record_note(&path, *s, file).unwrap_or_else(|| {
                "the image changed since it was labeled (re-plan, or point --images at the labeled copy)".into()
            });
            bail!(
                "a label says {name} is {}x{} but {} is {}x{}; {why}",
                s.0,
                s.1,
                path.display(),
                file.0,
                file.1
            );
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

/// Image pairs (items) by the class of their labels, as the reference counts its CSV rows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct RowCounts {
    /// Items whose labels are mostly equalities (a tie counts as equal).
    pub equal: usize,
    /// Items whose labels are mostly inequalities.
    pub inequal: usize,
}

/// What rebalancing did: the items by class before it and in one epoch after it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct RebalanceCounts {
    pub before: RowCounts,
    pub after: RowCounts,
}

/// One epoch's items before shuffling (indices into the items, repeats included) and the counts.
#[derive(Clone, Debug, PartialEq)]
pub struct Rebalanced {
    pub order: Vec<usize>,
    pub counts: RebalanceCounts,
}

/// Whether an item counts as an equality item: the mode of its labels' equality, ties equal
/// (the reference takes the smallest mode, and equality is its class 0).
pub fn is_equal_item(item: &Item) -> bool {
    let equal = item.pairs.iter().filter(|p| p.t == 0).count();
    2 * equal >= item.pairs.len()
}

/// Oversamples the minority class of items up to exactly the majority's count, as the
/// reference does once at load: the minority items are stacked ceil(excess / minority) times
/// and `excess` of those copies drawn without replacement (so no item is repeated more than once
/// beyond any other). Nothing is added when a class is empty. `seed` fixes the draw.
pub fn rebalance(items: &[Item], seed: u64) -> Rebalanced {
    let (equal, inequal): (Vec<usize>, Vec<usize>) =
        (0..items.len()).partition(|&i| is_equal_item(&items[i]));
    let before = RowCounts {
        equal: equal.len(),
        inequal: inequal.len(),
    };
    let mut order: Vec<usize> = (0..items.len()).collect();
    let minority = if equal.len() < inequal.len() {
        &equal
    } else {
        &inequal
    };
    let excess = equal.len().abs_diff(inequal.len());
    if !minority.is_empty() && excess > 0 {
        let copies = excess.div_ceil(minority.len());
        let stacked: Vec<usize> = std::iter::repeat_n(minority, copies)
            .flatten()
            .copied()
            .collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        order.extend(
            rand::seq::index::sample(&mut rng, stacked.len(), excess)
                .into_iter()
                .map(|k| stacked[k]),
        );
    }
    let after_equal = order.iter().filter(|&&i| is_equal_item(&items[i])).count();
    Rebalanced {
        counts: RebalanceCounts {
            before,
            after: RowCounts {
                equal: after_equal,
                inequal: order.len() - after_equal,
            },
        },
        order,
    }
}

/// Reads every label file given (shards, merged labels files, directories of shards).
pub fn load_label_files(paths: &[std::path::PathBuf]) -> Result<Vec<PairLabel>> {
    crate::labels::files::load_labels(paths)
}

/// The labels trained on, intra and cross, and the skips (recorded, never trained on), for the
/// log and the dry run.
pub fn count_kinds(labels: &[PairLabel]) -> (usize, usize, usize) {
    let judged = || labels.iter().filter(|l| l.answer.ordinal().is_some());
    let intra = judged().filter(|l| l.kind == PairKind::Intra).count();
    let judged = judged().count();
    (intra, judged - intra, labels.len() - judged)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_of_a_plan_older_than_exif_orientation_say_so() {
        let dir = tempfile::tempdir().unwrap();
        crate::images::write_sideways(&dir.path().join("s.png"), "png");
        let size = Size {
            height: 16,
            width: 16,
        };
        let cache =
            ImageCache::load(dir.path(), vec!["s.png".into()], size, Resize::Bilinear).unwrap();
        let pair = Pair {
            a_image: 0,
            a: (1, 1),
            b_image: 0,
            b: (2, 2),
            t: 1,
        };
        let stated = |s: (u32, u32)| [(pair, s, s)];
        // Labeled on the stored (sideways) 32x16: said so, with what to do.
        let err = check_sizes(&cache, &stated((32, 16)), dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("label says s.png is 32x16 but ")
                && err.contains("s.png is 16x32; it is stored sideways")
                && err.contains("plan the images again"),
            "{err}"
        );
        // Any other size: the image changed.
        let err = check_sizes(&cache, &stated((40, 30)), dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("the image changed since it was labeled"),
            "{err}"
        );
        check_sizes(&cache, &stated((16, 32)), dir.path()).unwrap();
    }

    #[test]
    fn skips_are_counted_apart_from_the_labels_trained_on() {
        use crate::labels::format::{Answer, Endpoint, Ordinal, PairId};
        let ep = |image: &str, x| Endpoint {
            image: image.into(),
            x,
            y: 1,
            w: 8,
            h: 8,
            fp: String::new(),
        };
        let label = |kind, a: Endpoint, b: Endpoint, answer| PairLabel {
            pair: PairId::of(&a.image, a.point(), &b.image, b.point()),
            kind,
            a,
            b,
            answer,
            annotator: "x".into(),
            time: String::new(),
            shown_ms: 0,
            repeat: false,
        };
        let labels = [
            label(
                PairKind::Intra,
                ep("a.png", 1),
                ep("a.png", 2),
                Answer::Ordinal(Ordinal::AMore),
            ),
            label(
                PairKind::Intra,
                ep("a.png", 3),
                ep("a.png", 4),
                Answer::Skip,
            ),
            label(
                PairKind::Cross,
                ep("a.png", 1),
                ep("b.png", 2),
                Answer::Ordinal(Ordinal::Equal),
            ),
            label(
                PairKind::Cross,
                ep("a.png", 5),
                ep("b.png", 6),
                Answer::Skip,
            ),
        ];
        assert_eq!(count_kinds(&labels), (1, 1, 2));
    }

    #[test]
    fn every_unreadable_image_is_named_in_one_error() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.png");
        RgbImage::new(6, 4).save(&good).unwrap();
        let corrupt = dir.path().join("corrupt.png");
        std::fs::write(&corrupt, b"not a png").unwrap();
        let missing = dir.path().join("missing.png");
        let size = Size {
            height: 4,
            width: 6,
        };
        let load = |paths: &[&std::path::Path]| {
            let paths: Vec<std::path::PathBuf> = paths.iter().map(|p| p.to_path_buf()).collect();
            let names = paths.iter().map(|p| p.display().to_string()).collect();
            ImageCache::load_paths(&paths, names, size, Resize::Reference)
                .err()
                .map(|e| e.to_string())
        };
        let e = load(&[&good, &corrupt, &missing]).unwrap();
        assert!(
            e.starts_with("2 of 3 images could not be read")
                && e.contains("corrupt.png")
                && e.contains("missing.png")
                && !e.contains("good.png"),
            "{e}"
        );
        let one = load(&[&missing, &good]).unwrap();
        assert!(
            one.starts_with("cannot open image") && one.contains("missing.png"),
            "{one}"
        );
        assert_eq!(load(&[&good, &good]), None);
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
        // Item 0 holds one inequality and two equalities: mostly equal, like the other two.
        // Every item is in the majority, so nothing is added.
        let r = rebalance(&items, 0);
        assert_eq!(r.order, vec![0, 1, 2]);
        assert_eq!(
            r.counts.before,
            RowCounts {
                equal: 3,
                inequal: 0
            }
        );
        assert_eq!(r.counts.after, r.counts.before);
    }

    /// Items of a small reference CSV, one item per row (each row is its own image couple).
    fn csv_items(text: &str) -> Vec<Item> {
        let labels = crate::labels::csv::import_csv(
            Path::new("small.csv"),
            text.as_bytes(),
            &Default::default(),
            None,
        )
        .unwrap();
        let (mut names, mut index) = (Vec::new(), HashMap::new());
        let pairs: Vec<Pair> = resolve_pairs(&labels, &mut names, &mut index)
            .into_iter()
            .map(|s| s.0)
            .collect();
        make_items(&pairs)
    }

    #[test]
    fn rebalance_counts_rows_by_mode_and_fills_the_minority() {
        // Row classes by hand: 1 = two equalities of three (equal); 2 = two inequalities
        // (inequal); 3 = one of each, a tie (equal); 4 = all equal; 5 = one inequality.
        let items = csv_items(
            "imageA_name,imageB_name,width,height,labels
a.png,b.png,10,10,\"(0,1,1,0,2,2,0);(1,1,1,1,2,2,1);(0,3,3,1,4,4,0)\"
c.png,d.png,10,10,\"(0,1,1,0,2,2,1);(1,1,1,1,2,2,-1);(0,3,3,1,4,4,0)\"
e.png,f.png,10,10,\"(0,1,1,0,2,2,0);(0,3,3,1,4,4,-1)\"
g.png,h.png,10,10,\"(0,1,1,0,2,2,0);(1,1,1,1,2,2,0);(0,3,3,1,4,4,0)\"
i.png,j.png,10,10,\"(0,3,3,1,4,4,1)\"
",
        );
        assert_eq!(items.len(), 5);
        let inequal: Vec<bool> = items.iter().map(|i| !is_equal_item(i)).collect();
        assert_eq!(inequal.iter().filter(|&&x| x).count(), 2);
        for seed in 0..10 {
            let r = rebalance(&items, seed);
            assert_eq!(
                r.counts.before,
                RowCounts {
                    equal: 3,
                    inequal: 2
                }
            );
            assert_eq!(
                r.counts.after,
                RowCounts {
                    equal: 3,
                    inequal: 3
                }
            );
            assert_eq!(&r.order[..5], &[0, 1, 2, 3, 4], "every row once first");
            assert!(
                inequal[r.order[5]],
                "the one added row is an inequality row"
            );
        }
        // Draws without replacement from the stacked copies: 5 equal against 2 inequal rows adds
        // 3 from two copies of each, so each inequal row comes 2 or 3 times, never 1 or 4.
        let p = |t: i8| Pair {
            a_image: 0,
            a: (0, 0),
            b_image: 0,
            b: (1, 1),
            t,
        };
        let item = |t: i8| Item {
            images: [0, 0],
            pairs: vec![p(t)],
        };
        let items: Vec<Item> = [0, 0, 1, 0, 0, -1, 0].into_iter().map(item).collect();
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..50 {
            let r = rebalance(&items, seed);
            assert_eq!(
                r.counts.after,
                RowCounts {
                    equal: 5,
                    inequal: 5
                }
            );
            let times = |i: usize| r.order.iter().filter(|&&k| k == i).count();
            assert!((2..=3).contains(&times(2)) && (2..=3).contains(&times(5)));
            assert_eq!(times(2) + times(5), 5);
            seen.insert(r.order[7..].to_vec());
        }
        assert!(seen.len() > 1, "the draw depends on the seed");
        // One class empty: nothing to oversample from.
        let r = rebalance(&items[..2], 1);
        assert_eq!(
            (r.order.len(), r.counts.after),
            (
                2,
                RowCounts {
                    equal: 2,
                    inequal: 0
                }
            )
        );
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
}
