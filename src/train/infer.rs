//! Running a model: traversability maps for cached images, and HDR of labels against them.

use anyhow::Result;
use tch::{Device, Kind, Tensor};

use super::augment;
use super::data::{self, ImageCache, Pair, Size};
use super::fold::{FoldedNet, Infer};
use super::model::Precision;
use crate::metrics::ScoredPair;

/// Stacks normalised images into an N x 3 x H x W tensor.
pub fn stack(images: &[Vec<f32>], size: Size, device: Device) -> Tensor {
    let flat: Vec<f32> = images.iter().flatten().copied().collect();
    Tensor::from_slice(&flat)
        .view([
            images.len() as i64,
            3,
            size.height as i64,
            size.width as i64,
        ])
        .to_device(device)
}

/// Maps of `indices` of the cache (eval mode, no grad), each H*W values in [0, 1], row-major.
pub fn predict_cached(
    net: &impl Infer,
    cache: &ImageCache,
    indices: &[usize],
    device: Device,
    batch: usize,
) -> Vec<Vec<f32>> {
    let mut out = Vec::with_capacity(indices.len());
    for chunk in indices.chunks(batch.max(1)) {
        let inputs: Vec<Vec<f32>> = chunk
            .iter()
            .map(|&i| augment::normalise(&cache.images[i], None))
            .collect();
        let x = stack(&inputs, cache.size, device);
        let y = net
            .infer(&x)
            .to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .flatten(1, -1);
        for row in 0..chunk.len() as i64 {
            out.push(Vec::<f32>::try_from(y.get(row)).expect("a float map converts"));
        }
    }
    out
}

/// Predictions at each pair's points, from maps indexed like the cache.
pub fn score_pairs(
    cache: &ImageCache,
    maps: &[Option<Vec<f32>>],
    pairs: &[Pair],
) -> Vec<ScoredPair> {
    let size = cache.size;
    let at = |img: usize, p: (u32, u32)| -> f64 {
        let (x, y) =
            augment::nearest_pixel(augment::to_model(p, cache.source_sizes[img], size), size);
        let map = maps[img]
            .as_ref()
            .expect("every scored image was predicted");
        map[(y * size.width + x) as usize] as f64
    };
    pairs
        .iter()
        .map(|p| ScoredPair {
            p_a: at(p.a_image, p.a),
            p_b: at(p.b_image, p.b),
            t: p.t,
        })
        .collect()
}

/// Predicts every image the pairs mention and scores them.
pub fn evaluate(
    net: &impl Infer,
    cache: &ImageCache,
    pairs: &[Pair],
    device: Device,
) -> Result<Vec<ScoredPair>> {
    let mut needed: Vec<usize> = pairs.iter().flat_map(|p| [p.a_image, p.b_image]).collect();
    needed.sort_unstable();
    needed.dedup();
    let predicted = predict_cached(net, cache, &needed, device, 8);
    let mut maps: Vec<Option<Vec<f32>>> = vec![None; cache.names.len()];
    for (i, m) in needed.into_iter().zip(predicted) {
        maps[i] = Some(m);
    }
    Ok(score_pairs(cache, &maps, pairs))
}

/// HDR of each checkpoint on the labels, in the order given; names are the paths as given.
/// Each model runs with BatchNorm folded, in fp32.
pub fn eval_checkpoints(
    models: &[std::path::PathBuf],
    images: &std::path::Path,
    labels: &[std::path::PathBuf],
    device: Device,
) -> Result<Vec<(String, crate::metrics::HdrReport)>> {
    eval_checkpoints_in(models, images, labels, device, Precision::Fp32, None)
}

/// `eval_checkpoints` with BatchNorm folded in `precision`, images resized by `resize` (none:
/// each model's own, as its sidecar records).
pub fn eval_checkpoints_in(
    models: &[std::path::PathBuf],
    images: &std::path::Path,
    labels: &[std::path::PathBuf],
    device: Device,
    precision: Precision,
    resize: Option<data::Resize>,
) -> Result<Vec<(String, crate::metrics::HdrReport)>> {
    let labels = data::load_label_files(labels)?;
    let mut names = Vec::new();
    let mut index = std::collections::HashMap::new();
    let resolved = data::resolve_pairs(&labels, &mut names, &mut index);
    if resolved.is_empty() {
        anyhow::bail!("the label files hold no pairs to score (empty, or every answer is a skip)");
    }
    let pairs: Vec<Pair> = resolved.iter().map(|r| r.0).collect();
    let mut caches: Vec<ImageCache> = Vec::new();
    let mut out = Vec::new();
    for m in models {
        let loaded = super::checkpoint::load(m, device)?;
        let (size, resize) = (loaded.sidecar.size, resize.unwrap_or(loaded.sidecar.resize));
        let cache = match caches
            .iter()
            .position(|c| (c.size, c.resize) == (size, resize))
        {
            Some(i) => &caches[i],
            None => {
                let c = ImageCache::load(images, names.clone(), size, resize)?;
                data::check_sizes(&c, &resolved, images)?;
                caches.push(c);
                caches.last().expect("just pushed")
            }
        };
        let folded = FoldedNet::new(&loaded.net, precision);
        let scored = evaluate(&folded, cache, &pairs, device)?;
        out.push((m.display().to_string(), crate::metrics::report(&scored)));
    }
    Ok(out)
}
