//! A run's data: its label files loaded and resolved, the images decoded once, the validation
//! split, and the training items with the rebalanced order of an epoch (drawn once, at load).
//! Past the cache budget the training images are streamed instead (`stream`).

use anyhow::{bail, Result};
use std::collections::HashMap;

use super::checkpoint::{self, LabelFile};
use super::config::TrainConfig;
use super::data::{self, ImageCache, ImageSplit, Item, Pair, RebalanceCounts, Rebalanced};
use super::seeds::{self, derive_seed};
use super::stream::{self, Source};
use crate::labels::format::PairLabel;

pub struct Dataset {
    /// Every image the labels name, decoded at network size; when `source` is `Streamed`, only
    /// the validation images are decoded here (the others are 0x0 placeholders), but every
    /// image's source size is known.
    pub cache: ImageCache,
    /// Where the training batches' images come from.
    pub source: Source,
    pub train_items: Vec<Item>,
    /// `train_items` rebalanced as the reference does (whether or not the run rebalances).
    pub rebalanced: Rebalanced,
    pub val_pairs: Vec<Pair>,
    /// The label files and their hashes, for the sidecars (and the resume check).
    pub label_files: Vec<LabelFile>,
    pub val_files: Vec<LabelFile>,
}

impl Dataset {
    /// Loads the labels of `cfg`, decodes their images at `cfg.size` and splits off validation.
    /// `say` gets the start-up lines.
    pub fn prepare(cfg: &TrainConfig, say: &dyn Fn(String)) -> Result<Dataset> {
        let labels = data::load_label_files(&cfg.labels)?;
        let val_labels: Vec<PairLabel> = if cfg.val_labels.is_empty() {
            vec![]
        } else {
            data::load_label_files(&cfg.val_labels)?
        };
        let mut names = Vec::new();
        let mut index = HashMap::new();
        let train = data::resolve_pairs(&labels, &mut names, &mut index);
        let val = data::resolve_pairs(&val_labels, &mut names, &mut index);
        if train.is_empty() {
            bail!(
                "the label files hold no usable pairs (every answer is a skip, or they are empty): {}",
                cfg.labels
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        let (intra, cross, skips) = data::count_kinds(&labels);
        let skipped = match skips {
            0 => String::new(),
            n => format!("; {} left out", crate::count(n, "skip", "skips")),
        };
        say(format!(
            "loading {} at {} ({}: {intra} intra, {cross} cross{skipped})",
            crate::count(names.len(), "image", "images"),
            cfg.size,
            crate::count(intra + cross, "label", "labels")
        ));
        let budget = cfg.cache_budget.unwrap_or_else(stream::default_budget);
        let need = stream::cache_bytes(names.len(), cfg.size);
        let streamed = need > budget;
        let started = std::time::Instant::now();
        let paths: Vec<_> = names
            .iter()
            .map(|n| crate::images::resolve(&cfg.images, n))
            .collect();
        let mut cache = if streamed {
            headers_only(&paths, names, cfg.size, cfg.resize)?
        } else {
            ImageCache::load_paths(&paths, names, cfg.size, cfg.resize)?
        };
        data::check_sizes(&cache, &train, &cfg.images)?;
        data::check_sizes(&cache, &val, &cfg.images)?;
        if let Some(line) = transposed_size_warning(cfg.size, &cache.source_sizes, &cache.names) {
            say(line);
        }
        let mut train_pairs: Vec<Pair> = train.iter().map(|t| t.0).collect();
        let mut val_pairs: Vec<Pair> = val.iter().map(|t| t.0).collect();
        if cfg.val_labels.is_empty() && cfg.val_fraction > 0.0 {
            let split = data::split_by_image(
                &train_pairs,
                &cache.names,
                cfg.val_fraction,
                derive_seed(cfg.seed, &[seeds::SPLIT]),
            );
            for line in split_summary(&split, cfg.val_fraction) {
                say(line);
            }
            if !split.val_images.is_empty() && split.train.is_empty() {
                bail!(
                    "holding out {} of {} images for validation leaves no training labels (every label touches a held-out image): lower --val-fraction, or pass --val-labels",
                    split.val_images.len(),
                    split.images
                );
            }
            train_pairs = split.train;
            val_pairs = split.val;
        } else if cfg.val_labels.is_empty() {
            say(NO_VALIDATION.into());
        }
        let label_files = checkpoint::hash_label_files(&cfg.labels)?;
        let val_files = checkpoint::hash_label_files(&cfg.val_labels)?;
        let given = ValLabels {
            paths: &cfg.val_labels,
            files: &val_files,
            train_files: &label_files,
        };
        for line in data_warnings(&train_pairs, &val_pairs, &given) {
            say(line);
        }
        let bytes = super::budget::show_bytes;
        let source = if streamed {
            let held = decode_validation(&mut cache, &paths, &val_pairs)?;
            say(format!(
                "streaming training images from disk (decoded and given the {} resize per batch on worker threads, {} batches ahead): caching the {} at {} would take {}, over the {} budget (--cache-budget); {} cached",
                cfg.resize,
                stream::DECODE_AHEAD,
                crate::count(cache.names.len(), "image", "images"),
                cfg.size,
                bytes(need),
                bytes(budget),
                if held == 1 {
                    "the 1 validation image is".to_string()
                } else {
                    format!("the {held} validation images are")
                }
            ));
            Source::Streamed(paths)
        } else {
            // A budget past any machine's memory (the benchmark's "always cache") is no budget.
            let of_budget = if budget >= 1 << 60 {
                "no budget".to_string()
            } else {
                format!("of the {} budget, --cache-budget", bytes(budget))
            };
            say(format!(
                "cached {} at {} ({} resize) in {:.1} s ({} {of_budget})",
                crate::count(cache.names.len(), "image", "images"),
                cfg.size,
                cfg.resize,
                started.elapsed().as_secs_f64(),
                bytes(need),
            ));
            Source::Cached
        };
        let train_items = data::make_items(&train_pairs);
        let rebalanced = data::rebalance(&train_items, derive_seed(cfg.seed, &[seeds::REBALANCE]));
        Ok(Dataset {
            cache,
            source,
            train_items,
            rebalanced,
            val_pairs,
            label_files,
            val_files,
        })
    }

    /// One epoch's items before shuffling, as indices into `train_items`: each once, or with
    /// `rebalance` the minority class's items oversampled to the majority's count.
    pub fn epoch_items(&self, rebalance: bool) -> Vec<usize> {
        if rebalance {
            self.rebalanced.order.clone()
        } else {
            (0..self.train_items.len()).collect()
        }
    }

    /// Image pairs (items) by class before and after rebalancing; without `rebalance` the after
    /// counts are the before counts.
    pub fn rebalance_counts(&self, rebalance: bool) -> RebalanceCounts {
        let counts = self.rebalanced.counts;
        if rebalance {
            counts
        } else {
            RebalanceCounts {
                after: counts.before,
                ..counts
            }
        }
    }
}

/// A cache of 0x0 placeholders with every image's source size read from its header, for the
/// streamed path (read in parallel; an unreadable file is an error naming it).
fn headers_only(
    paths: &[std::path::PathBuf],
    names: Vec<String>,
    size: data::Size,
    resize: data::Resize,
) -> Result<ImageCache> {
    use rayon::prelude::*;
    let source_sizes = paths
        .par_iter()
        .map(|p| crate::images::image_size(p))
        .collect::<Result<Vec<_>>>()?;
    Ok(ImageCache {
        images: vec![image::RgbImage::new(0, 0); names.len()],
        names,
        source_sizes,
        size,
        resize,
    })
}

/// Decodes the images of `val_pairs` into the placeholder cache; returns how many.
fn decode_validation(
    cache: &mut ImageCache,
    paths: &[std::path::PathBuf],
    val_pairs: &[Pair],
) -> Result<usize> {
    let mut wanted: Vec<usize> = val_pairs
        .iter()
        .flat_map(|p| [p.a_image, p.b_image])
        .collect();
    wanted.sort_unstable();
    wanted.dedup();
    let chosen: Vec<_> = wanted.iter().map(|&i| paths[i].clone()).collect();
    let names = wanted.iter().map(|&i| cache.names[i].clone()).collect();
    let decoded = ImageCache::load_paths(&chosen, names, cache.size, cache.resize)?;
    for (image, &i) in decoded.images.into_iter().zip(&wanted) {
        cache.images[i] = image;
    }
    Ok(wanted.len())
}

/// A warning when `--size` (height x width) has the images' shape turned sideways: `synth
/// --size` and most image tools say width x height, so `--size 424x240` for 424-wide frames is
/// an easy slip that squashes every image into portrait without an error.
pub fn transposed_size_warning(
    size: super::config::Size,
    sources: &[(u32, u32)],
    names: &[String],
) -> Option<String> {
    // Landscape or portrait by more than this ratio counts; near-square shapes never warn.
    const CLEARLY: f64 = 1.2;
    let mut aspects: Vec<f64> = sources.iter().map(|&(w, h)| w as f64 / h as f64).collect();
    if aspects.is_empty() {
        return None;
    }
    aspects.sort_by(f64::total_cmp);
    let images = aspects[aspects.len() / 2];
    let net = size.width as f64 / size.height as f64;
    let sideways =
        (images > CLEARLY && net < 1.0 / CLEARLY) || (images < 1.0 / CLEARLY && net > CLEARLY);
    if !sideways {
        return None;
    }
    let shape = |a: f64| if a > 1.0 { "landscape" } else { "portrait" };
    let at = (0..sources.len())
        .min_by(|&i, &j| {
            let d = |k: usize| ((sources[k].0 as f64 / sources[k].1 as f64) - images).abs();
            d(i).total_cmp(&d(j))
        })
        .expect("not empty");
    Some(format!(
        "warning: --size {size} is height x width ({} high, {} wide: {}), but the images are {} (e.g. {} is {} wide, {} high), so each is squashed sideways. Did you mean --size {}x{}?",
        size.height,
        size.width,
        shape(net),
        shape(images),
        names[at],
        sources[at].0,
        sources[at].1,
        size.width,
        size.height
    ))
}

/// The start-up line of a run told to validate on nothing (`--val-fraction 0` without
/// `--val-labels`): a choice, but one that changes what `best` means.
pub const NO_VALIDATION: &str = "note: --val-fraction 0 and no --val-labels: training without validation, so `best` is the latest epoch and no HDR is shown per epoch. Pass --val-labels, or a --val-fraction above 0, to choose `best` on held-out pairs";

/// The start-up lines about a `--val-fraction` split: what was held out, what was left out, and
/// a warning with what to do when validation came out empty.
pub fn split_summary(split: &ImageSplit, fraction: f64) -> Vec<String> {
    if split.val_images.is_empty() {
        return vec![format!(
            "warning: {}: too few to hold any out for validation (--val-fraction {fraction}); training without validation, `best` is the latest epoch. Label more images or pass --val-labels",
            crate::count(split.images, "labeled image", "labeled images")
        )];
    }
    let mut lines = vec![format!(
        "held out {} of {} images ({}) for validation (--val-fraction {fraction}); {} between held-out and training images left out of both",
        split.val_images.len(),
        split.images,
        crate::count(split.val.len(), "label", "labels"),
        crate::count(split.straddling, "cross label", "cross labels")
    )];
    if split.val.is_empty() {
        lines.push(format!(
            "warning: the {} no labels among themselves (intra pairs, or cross pairs between them), so there is nothing to validate on; training without validation, `best` is the latest epoch. Raise --val-fraction, plan intra pairs, or pass --val-labels",
            crate::count(split.val_images.len(), "held-out image has", "held-out images have")
        ));
    }
    lines
}

/// The `--val-labels` of a run, for `data_warnings`: the paths given (none without the flag),
/// the files read from them and the training label files, each with its hash.
pub struct ValLabels<'a> {
    pub paths: &'a [std::path::PathBuf],
    pub files: &'a [LabelFile],
    pub train_files: &'a [LabelFile],
}

/// The warnings, each a line saying what it means and what to do, about data a run would train
/// and validate on without complaint although the result misleads: `--val-labels` holding no
/// pair (nothing is validated, so `best` is the latest epoch), `--val-labels` that are (a copy
/// of) a training file or share pairs with the training labels (validation then scores fit, not
/// generalisation), and training labels that are all "equal" (a constant map fits them).
pub fn data_warnings(train: &[Pair], val: &[Pair], given: &ValLabels) -> Vec<String> {
    let mut lines = Vec::new();
    let shown = |paths: &[std::path::PathBuf]| {
        paths
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    if !given.paths.is_empty() && val.is_empty() {
        lines.push(format!(
            "warning: --val-labels {} hold no usable pairs (empty, or every answer is a skip), so nothing is validated and `best` is the latest epoch. Pass validation labels with answers, or leave out --val-labels to hold out --val-fraction of the labeled images",
            shown(given.paths)
        ));
    } else if !given.paths.is_empty() {
        let copies: Vec<&str> = given
            .files
            .iter()
            .filter(|v| given.train_files.iter().any(|t| t.sha256 == v.sha256))
            .map(|v| v.path.as_str())
            .collect();
        let key = |p: &Pair| {
            let (a, b) = ((p.a_image, p.a), (p.b_image, p.b));
            if a <= b {
                (a, b)
            } else {
                (b, a)
            }
        };
        let trained: std::collections::HashSet<_> = train.iter().map(key).collect();
        let shared = val.iter().filter(|p| trained.contains(&key(p))).count();
        if !copies.is_empty() {
            lines.push(format!(
                "warning: --val-labels {} is also a training label file (--labels, the same file or a copy), so validation scores pairs the model trains on: its HDR measures fit, not generalisation, and `best` is chosen on it. Pass labels kept out of --labels, or leave out --val-labels to hold out --val-fraction of the images",
                copies.join(", ")
            ));
        } else if shared > 0 {
            lines.push(format!(
                "warning: {shared} of the {} (--val-labels) {} (the same points of the same images), so validation partly scores what the model trains on: its HDR overstates generalisation, and `best` is chosen on it. Remove those pairs from one of the two, or leave out --val-labels to hold out --val-fraction of the images",
                crate::count(val.len(), "validation pair", "validation pairs"),
                if shared == 1 {
                    "is also a training pair"
                } else {
                    "are also training pairs"
                }
            ));
        }
    }
    if !train.is_empty() && train.iter().all(|p| p.t == 0) {
        lines.push(format!(
            "warning: {} \"equal\": a constant map fits them perfectly, so training can learn no ranking (a flat map, HDR≠ cannot improve). Add labels where one point is more traversable than the other, or check the annotator's answers",
            if train.len() == 1 {
                "the one training label is".to_string()
            } else {
                format!("all {} training labels are", train.len())
            }
        ));
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair(a_image: usize, a: (u32, u32), b_image: usize, b: (u32, u32), t: i8) -> Pair {
        Pair {
            a_image,
            a,
            b_image,
            b,
            t,
        }
    }

    fn file(path: &str, sha256: &str) -> LabelFile {
        LabelFile {
            path: path.into(),
            sha256: sha256.into(),
        }
    }

    #[test]
    fn empty_copied_or_overlapping_validation_and_all_equal_labels_are_warned_about() {
        let train = vec![pair(0, (1, 1), 0, (5, 5), 1), pair(1, (2, 2), 1, (3, 3), 0)];
        let other = vec![pair(2, (1, 1), 2, (5, 5), -1)];
        let train_files = vec![file("labels.json", "aa")];
        let paths = vec![std::path::PathBuf::from("val.json")];
        let val_file = vec![file("val.json", "bb")];
        let given = ValLabels {
            paths: &paths,
            files: &val_file,
            train_files: &train_files,
        };
        // Disjoint validation, mixed training labels: nothing to say.
        assert!(data_warnings(&train, &other, &given).is_empty());
        // No --val-labels (the held-out split warns on its own): nothing to say here either.
        let none = ValLabels {
            paths: &[],
            files: &[],
            train_files: &train_files,
        };
        assert!(data_warnings(&train, &[], &none).is_empty());

        let w = data_warnings(&train, &[], &given);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].starts_with("warning: --val-labels val.json hold no usable pairs")
                && w[0].contains("`best` is the latest epoch"),
            "{w:?}"
        );

        // The same pair, its ends swapped, counts as shared.
        let val = vec![pair(0, (5, 5), 0, (1, 1), -1), other[0]];
        let w = data_warnings(&train, &val, &given);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].starts_with(
                "warning: 1 of the 2 validation pairs (--val-labels) is also a training pair ("
            ),
            "{w:?}"
        );

        let same = vec![file("val.json", "aa")];
        let copy = ValLabels {
            files: &same,
            ..given
        };
        let w = data_warnings(&train, &train, &copy);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].contains("--val-labels val.json is also a training label file"),
            "{w:?}"
        );

        let equal = vec![pair(0, (1, 1), 0, (5, 5), 0), pair(1, (2, 2), 1, (3, 3), 0)];
        let w = data_warnings(&equal, &other, &given);
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(
            w[0].starts_with("warning: all 2 training labels are \"equal\": a constant map"),
            "{w:?}"
        );
    }

    #[test]
    fn a_size_with_the_images_turned_sideways_is_warned_about() {
        let size = |height, width| super::super::config::Size { height, width };
        let names = vec!["a.png".to_string(), "b.png".to_string()];
        let wide = [(424, 240), (640, 360)];
        let said = transposed_size_warning(size(424, 240), &wide, &names).unwrap();
        assert!(
            said.contains("--size 424x240 is height x width")
                && said.contains("the images are landscape (e.g. b.png is 640 wide, 360 high)")
                && said.contains("Did you mean --size 240x424?"),
            "{said}"
        );
        assert_eq!(transposed_size_warning(size(240, 424), &wide, &names), None);
        // Near-square images or sizes: either way is plausible, so no warning.
        assert_eq!(transposed_size_warning(size(100, 90), &wide, &names), None);
        assert_eq!(
            transposed_size_warning(size(424, 240), &[(100, 95), (100, 95)], &names),
            None
        );
        // Portrait images trained at a landscape size.
        let tall = [(240, 424), (240, 424)];
        assert!(transposed_size_warning(size(240, 424), &tall, &names).is_some());
    }

    #[test]
    fn split_summary_reports_dropped_labels_and_warns_when_empty() {
        let split = ImageSplit {
            train: vec![],
            val: vec![],
            val_images: vec![3],
            images: 6,
            straddling: 9,
        };
        let lines = split_summary(&split, 0.1);
        assert!(
            lines[0].contains("held out 1 of 6 images (0 labels)"),
            "{lines:?}"
        );
        assert!(lines[0].contains("9 cross labels"), "{lines:?}");
        assert!(
            lines[1].starts_with("warning:") && lines[1].contains("--val-labels"),
            "{lines:?}"
        );
        let none = ImageSplit {
            val_images: vec![],
            images: 1,
            ..split
        };
        let lines = split_summary(&none, 0.1);
        assert!(
            lines.len() == 1 && lines[0].starts_with("warning:"),
            "{lines:?}"
        );
    }
}
