//! Table IV: models scored on traversability tiers against class masks (`wrizz eval --tiers`).
//!
//! A W-RIZZ model's scores become tiers through cutoffs computed on the training images
//! (`TierScoreStats::cutoffs`); a segmentation model's classes are remapped to their tiers. Each
//! network runs at its own input size and its output is brought to the mask's resolution by
//! nearest neighbour; pixels of ignored classes count nowhere. Per model: the confusion matrix
//! over all test images, the four metrics, and optionally each image's predicted tiers as an
//! 8-bit grey PNG (255 = ignored pixel).

use anyhow::{bail, Context, Result};
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use tch::Device;

use super::checkpoint::{self, Loaded};
use super::data::{ImageCache, Size};
use super::fold::FoldedNet;
use super::infer;
use super::model::Precision;
use super::segment::argmax_classes;
use super::segment_data::{nearest_index, read_image_mask};
use crate::tiers::mask::ClassMask;
use crate::tiers::metrics::{tier_of_score, ConfusionMatrix, TierMetrics, TierScoreStats};
use crate::tiers::TierMap;

/// The value of an ignored pixel in tier maps and saved PNGs.
pub const IGNORED_TIER: u8 = 255;

/// Images evaluated per forward pass.
const CHUNK: usize = 8;

/// What a model is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    Wrizz,
    Segment,
}

/// A folder of images and the folder of their masks.
#[derive(Clone, Debug)]
pub struct MaskedImages {
    pub images: PathBuf,
    pub masks: PathBuf,
}

/// What to evaluate on.
pub struct TierEval<'a> {
    pub map: &'a TierMap,
    /// For W-RIZZ models' cutoffs; not needed when every model is a segmentation model.
    pub train: Option<MaskedImages>,
    pub test: MaskedImages,
    /// `DIR/<model name>/<image stem>.png`, when given.
    pub save_maps: Option<PathBuf>,
    pub device: Device,
    pub precision: Precision,
    /// How images are resized to a model's input; none: the model's own (its sidecar's).
    pub resize: Option<crate::images::Resize>,
}

/// One model's row of Table IV.
#[derive(Clone, Debug, Serialize)]
pub struct ModelTiers {
    /// The path as given.
    pub model: String,
    /// Its folder name under `--save-maps`.
    #[serde(skip)]
    pub name: String,
    pub kind: ModelKind,
    /// cutoff_N for N = 1 .. tiers − 1 (W-RIZZ only; null where the tier is absent from the
    /// training masks).
    pub cutoffs: Vec<Option<f64>>,
    /// Training and test images used.
    pub train_images: usize,
    pub test_images: usize,
    #[serde(flatten)]
    pub metrics: TierMetrics,
}

/// Scores every model in order.
pub fn evaluate(
    models: &[PathBuf],
    eval: &TierEval,
    say: &dyn Fn(String),
) -> Result<Vec<ModelTiers>> {
    let names = save_names(models)?;
    let mut out = Vec::new();
    for (arg, name) in models.iter().zip(names) {
        let loaded = checkpoint::load_any(arg, eval.device)?;
        let kind = model_kind(&loaded, eval.map)?;
        let folded = FoldedNet::new(&loaded.net, eval.precision);
        let net = Net {
            folded: &folded,
            kind,
            classes: loaded.net.outputs() as usize,
            size: loaded.sidecar.size,
            resize: eval.resize.unwrap_or(loaded.sidecar.resize),
        };
        let (cutoffs, train_images) = match kind {
            ModelKind::Segment => (vec![], 0),
            ModelKind::Wrizz => {
                let Some(train) = &eval.train else {
                    bail!(
                        "{} is a W-RIZZ model: its tier cutoffs come from training images, so pass --train-images and --train-masks",
                        arg.display()
                    );
                };
                let mut stats = TierScoreStats::new(eval.map.tiers as usize);
                let n = for_each_output(&net, train, eval, &mut |_, scores, truth, _| {
                    stats.add_map(&scores, truth, IGNORED_TIER)
                })?;
                let cutoffs = stats.cutoffs();
                say(cutoff_line(&arg.display().to_string(), &cutoffs, n));
                (cutoffs[1..].to_vec(), n)
            }
        };
        let full_cutoffs: Vec<Option<f64>> = std::iter::once(None)
            .chain(cutoffs.iter().copied())
            .collect();
        let mut confusion = ConfusionMatrix::new(eval.map.tiers as usize);
        let dir = eval.save_maps.as_ref().map(|d| d.join(&name));
        let test_images = for_each_output(&net, &eval.test, eval, &mut |rel, out, truth, dims| {
            let predicted: Vec<u8> = match kind {
                ModelKind::Wrizz => out
                    .iter()
                    .map(|&s| tier_of_score(s as f64, &full_cutoffs))
                    .collect(),
                ModelKind::Segment => out.iter().map(|&t| t as u8).collect(),
            };
            confusion.add_maps(&predicted, truth, IGNORED_TIER)?;
            if let Some(dir) = &dir {
                save_map(dir, rel, dims, &predicted, truth)?;
            }
            Ok(())
        })?;
        out.push(ModelTiers {
            model: arg.display().to_string(),
            name,
            kind,
            cutoffs,
            train_images,
            test_images,
            metrics: confusion.metrics(),
        });
    }
    Ok(out)
}

/// A segmentation checkpoint must be of this map's classes.
fn model_kind(loaded: &Loaded, map: &TierMap) -> Result<ModelKind> {
    let Some(seg) = &loaded.sidecar.segment else {
        return Ok(ModelKind::Wrizz);
    };
    let ours: Vec<String> = map.classes.iter().map(|c| c.name.clone()).collect();
    let model_is = format!("the model (trained with tier map {})", seg.tier_map);
    let map_is = if seg.tier_map == map.name {
        "this map".to_string()
    } else {
        format!("this map ({})", map.name)
    };
    if let Some(d) = super::segment::classes_differ(&seg.classes, &ours, &model_is, &map_is) {
        bail!(
            "{}: a segmentation model of other classes than the tier map's: {d}; evaluate it with the map it was trained with",
            loaded.path.display(),
        );
    }
    Ok(ModelKind::Segment)
}

/// Folder names under `--save-maps`: a run directory's name, a file's stem (`best` and `last`
/// prefixed by their run's name); two models with one name are an error.
pub fn save_names(models: &[PathBuf]) -> Result<Vec<String>> {
    let file_name = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned());
    let mut names: Vec<String> = Vec::new();
    for m in models {
        let name = if m.is_dir() {
            file_name(m)
        } else {
            let stem = m.file_stem().map(|s| s.to_string_lossy().into_owned());
            match (stem.as_deref(), m.parent().and_then(file_name)) {
                (Some(s @ ("best" | "last")), Some(run)) => Some(format!("{run}-{s}")),
                _ => stem,
            }
        }
        .unwrap_or_else(|| "model".into());
        if names.contains(&name) {
            bail!(
                "two models would save their maps under the name {name}: pass them in separate runs, or copy one to another name"
            );
        }
        names.push(name);
    }
    Ok(names)
}

/// A network ready to run, and how to read its output.
struct Net<'a> {
    folded: &'a FoldedNet,
    kind: ModelKind,
    classes: usize,
    size: Size,
    resize: crate::images::Resize,
}

/// What `for_each_output` hands each image to: (relative path, output, mask tiers, mask size).
type OutputSink<'a> = dyn FnMut(&str, Vec<f32>, &[u8], (u32, u32)) -> Result<()> + 'a;

/// Runs `net` on every image of `set`; `f` gets the image's relative path, the output at the
/// mask's resolution (W-RIZZ: scores; segmentation: tiers) and the mask's tiers
/// (`IGNORED_TIER` on ignored pixels), and the mask's width and height. Returns the number of
/// images.
fn for_each_output(
    net: &Net,
    set: &MaskedImages,
    eval: &TierEval,
    f: &mut OutputSink<'_>,
) -> Result<usize> {
    let names = crate::images::find_images(&set.images)?;
    if names.is_empty() {
        bail!("no images under {}", set.images.display());
    }
    // Only plain data crosses into the decoding threads (tensors are not Sync).
    let (size, resize, map) = (net.size, net.resize, eval.map);
    for chunk in names.chunks(CHUNK) {
        let loaded: Vec<(image::RgbImage, ClassMask)> = chunk
            .par_iter()
            .map(|rel| {
                let img = crate::images::load_rgb(&crate::images::resolve(&set.images, rel))?;
                let mask = read_image_mask(map, &set.masks, rel, img.dimensions())?;
                Ok((resize.apply(&img, size.width, size.height), mask))
            })
            .collect::<Result<_>>()?;
        let (images, masks): (Vec<_>, Vec<_>) = loaded.into_iter().unzip();
        let cache = ImageCache {
            names: chunk.to_vec(),
            source_sizes: masks.iter().map(|m| (m.w, m.h)).collect(),
            images,
            size: net.size,
            resize,
        };
        let indices: Vec<usize> = (0..chunk.len()).collect();
        let outputs = infer::predict_cached(net.folded, &cache, &indices, eval.device, CHUNK);
        for ((rel, mask), output) in chunk.iter().zip(&masks).zip(outputs) {
            let at_model: Vec<f32> = match net.kind {
                ModelKind::Wrizz => output,
                ModelKind::Segment => argmax_classes(&output, net.classes, eval.map)
                    .into_iter()
                    .map(|c| {
                        eval.map
                            .tier(c)
                            .expect("an ignored class is never predicted")
                            as f32
                    })
                    .collect(),
            };
            let upsampled = to_mask_resolution(&at_model, net.size, mask);
            f(
                rel,
                upsampled,
                &mask.tiers(eval.map, IGNORED_TIER),
                (mask.w, mask.h),
            )
            .with_context(|| format!("scoring {}", rel))?;
        }
    }
    Ok(names.len())
}

/// A model-size map at the mask's resolution, by nearest neighbour.
fn to_mask_resolution(map: &[f32], size: Size, mask: &ClassMask) -> Vec<f32> {
    let xs: Vec<usize> = (0..mask.w)
        .map(|x| nearest_index(x, mask.w, size.width) as usize)
        .collect();
    let mut out = Vec::with_capacity((mask.w * mask.h) as usize);
    for y in 0..mask.h {
        let row = nearest_index(y, mask.h, size.height) as usize * size.width as usize;
        out.extend(xs.iter().map(|&x| map[row + x]));
    }
    out
}

/// Writes `DIR/<image stem>.png`: the predicted tiers, 255 where the mask's class is ignored.
fn save_map(
    dir: &Path,
    rel: &str,
    (w, h): (u32, u32),
    predicted: &[u8],
    truth: &[u8],
) -> Result<()> {
    let stem = match rel.rfind('.') {
        Some(dot) if !rel[dot..].contains('/') => &rel[..dot],
        _ => rel,
    };
    let path = crate::images::resolve(dir, &format!("{stem}.png"));
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let pixels: Vec<u8> = predicted
        .iter()
        .zip(truth)
        .map(|(&p, &t)| if t == IGNORED_TIER { IGNORED_TIER } else { p })
        .collect();
    let img = image::GrayImage::from_raw(w, h, pixels).context("a map of the mask's size")?;
    crate::fsio::write_atomic_with(&path, |tmp| {
        img.save_with_format(tmp, image::ImageFormat::Png)
            .with_context(|| format!("writing {}", tmp.display()))
    })
}

/// The printed line of a model's cutoffs.
pub fn cutoff_line(model: &str, cutoffs: &[Option<f64>], images: usize) -> String {
    let parts: Vec<String> = cutoffs
        .iter()
        .enumerate()
        .skip(1)
        .map(|(n, c)| match c {
            Some(c) => format!("tier {n} from {c:.4}"),
            None => format!("tier {n} none (absent from the training masks)"),
        })
        .collect();
    format!(
        "cutoffs of {model} (from {images} training images): {}",
        parts.join(", ")
    )
}
