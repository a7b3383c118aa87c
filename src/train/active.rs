//! Active pair selection: the next round of a plan, chosen where a committee of predictions
//! disagrees most (ordinal BALD, `score`), under the round rules of `labels::plan` (diversity
//! limits, 2:1 intra:cross, a random share).
//!
//! The committee is what one run gives for free: the evaluated model (`best`, the teacher under
//! mean teacher), the student (`last.student.safetensors`) when the run kept one, else `last`
//! when it is another epoch, and each of them on the left-right flipped image (flipped back).
//! A single checkpoint file gives itself and its flip. The scale s of the answer model is
//! fitted on up to `MAX_FIT_LABELS` labelled pairs (a seeded sample), so scores are in the
//! units the annotators answer in.

use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use tch::{Device, Tensor};

use super::augment;
use super::checkpoint;
use super::data::ImageCache;
use super::fold::{FoldedNet, Infer};
use super::infer::predict_cached;
use super::model::{Precision, TravNet};
use super::run_dir::RunDir;
use crate::labels::format::{PairLabel, PlannedPair};
use crate::labels::plan::{pick_round, round_candidates, Plan};

pub mod score;

/// Labels the scale is fitted on, at most (each may need two more images predicted).
pub const MAX_FIT_LABELS: usize = 256;
/// Images decoded and predicted at a time (bounds memory on large plans).
const IMAGES_PER_CHUNK: usize = 32;

/// One round of pair selection for an existing plan.
pub struct RoundRequest<'a> {
    /// A trained run directory or checkpoint file, as `eval --model` takes it.
    pub model: &'a std::path::Path,
    /// The plan so far: its images, settings and pairs. New pairs must not repeat its pairs.
    pub plan: &'a crate::labels::plan::Plan,
    /// Where the plan's images are.
    pub images_dir: &'a std::path::Path,
    /// Every label so far (to fit the committee's scale s; may be empty).
    pub labels: &'a [crate::labels::format::PairLabel],
    /// Pairs to add this round.
    pub budget: usize,
    /// Share of the round drawn at random (the issue's --random-mix, default 0.25).
    pub random_mix: f64,
    pub seed: u64,
}

/// The new pairs (ordinary PlannedPairs with fresh ids, valid against the plan's images and
/// settings), in the order to label them. `plan.pairs` + these = the extended plan.
pub fn select_round(req: &RoundRequest) -> Result<Vec<PlannedPair>> {
    let candidates = round_candidates(req.plan, req.budget, req.seed)?;
    let committee = Committee::load(req.model, Device::cuda_if_available())?;
    let fit = fit_sample(req.plan, req.labels, req.seed);

    // Every point asked about, by image: candidates first, then the fitting labels.
    let mut queries = Queries::default();
    let cand_points: Vec<[usize; 2]> = candidates
        .iter()
        .map(|p| {
            [
                queries.add(&p.a.image, (p.a.x, p.a.y)),
                queries.add(&p.b.image, (p.b.x, p.b.y)),
            ]
        })
        .collect();
    let fit_points: Vec<[usize; 2]> = fit
        .iter()
        .map(|l| {
            [
                queries.add(&l.a.image, (l.a.x, l.a.y)),
                queries.add(&l.b.image, (l.b.x, l.b.y)),
            ]
        })
        .collect();
    let values = committee.predict(&queries, req.images_dir)?;
    let diffs =
        |[a, b]: [usize; 2]| -> Vec<f64> { values.iter().map(|v| (v[b] - v[a]) as f64).collect() };

    let fit_ds: Vec<Vec<f64>> = fit_points.into_iter().map(diffs).collect();
    let fit_ts: Vec<i8> = fit
        .iter()
        .map(|l| l.answer.ordinal().expect("only answered labels").t())
        .collect();
    let s = score::fit_scale(&fit_ds, &fit_ts);
    let scores: Vec<f64> = cand_points
        .into_iter()
        .map(|q| score::bald(&diffs(q), s))
        .collect();
    pick_round(
        req.plan,
        &candidates,
        Some(&scores),
        req.budget,
        req.random_mix,
        req.seed,
    )
}

/// Up to `MAX_FIT_LABELS` answered labels whose images the plan lists at the size it lists
/// (so they are under `images_dir`), a seeded sample.
fn fit_sample<'a>(plan: &Plan, labels: &'a [PairLabel], seed: u64) -> Vec<&'a PairLabel> {
    let sizes: HashMap<&str, (u32, u32)> = plan
        .images
        .iter()
        .map(|i| (i.path.as_str(), (i.w, i.h)))
        .collect();
    let known =
        |e: &crate::labels::format::Endpoint| sizes.get(e.image.as_str()) == Some(&(e.w, e.h));
    let mut usable: Vec<&PairLabel> = labels
        .iter()
        .filter(|l| !l.repeat && l.answer.ordinal().is_some() && known(&l.a) && known(&l.b))
        .collect();
    usable.shuffle(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x5CA1E));
    usable.truncate(MAX_FIT_LABELS);
    usable
}

/// An image's points to predict, (x, y), each with its index into the value lists.
type ImagePoints = Vec<((u32, u32), usize)>;

/// Points to predict, grouped by image.
#[derive(Default)]
struct Queries {
    by_image: BTreeMap<String, ImagePoints>,
    index: HashMap<(String, u32, u32), usize>,
}

impl Queries {
    fn add(&mut self, image: &str, p: (u32, u32)) -> usize {
        let n = self.index.len();
        *self
            .index
            .entry((image.to_string(), p.0, p.1))
            .or_insert_with(|| {
                self.by_image
                    .entry(image.to_string())
                    .or_default()
                    .push((p, n));
                n
            })
    }
}

/// A committee member: a folded network, on the image as it is or flipped left-right.
struct Member<'a> {
    net: &'a FoldedNet,
    flip: bool,
}

impl Infer for Member<'_> {
    fn infer(&self, xs: &Tensor) -> Tensor {
        if self.flip {
            self.net.infer(&xs.flip([3])).flip([3])
        } else {
            self.net.infer(xs)
        }
    }
}

/// The committee's networks, all of one input size and resize.
struct Committee {
    nets: Vec<FoldedNet>,
    size: super::data::Size,
    resize: super::data::Resize,
    device: Device,
}

impl Committee {
    /// The networks of a run directory or checkpoint file (see the module docs).
    fn load(model: &Path, device: Device) -> Result<Committee> {
        let first = checkpoint::load(model, device)?;
        let (size, resize) = (first.sidecar.size, first.sidecar.resize);
        let mut nets = vec![FoldedNet::new(&first.net, Precision::Fp32)];
        if model.is_dir() {
            let run = RunDir::new(model);
            if run.last_student().is_file() {
                let vs_net = || -> Result<FoldedNet> {
                    let mut vs = tch::nn::VarStore::new(device);
                    let net = TravNet::new(&vs.root());
                    vs.load(run.last_student()).with_context(|| {
                        format!("loading the student {}", run.last_student().display())
                    })?;
                    Ok(FoldedNet::new(&net, Precision::Fp32))
                };
                nets.push(vs_net()?);
            } else if run.last().is_file() {
                let last = checkpoint::load(&run.last(), device)?;
                if last.sidecar.epoch != first.sidecar.epoch
                    && (last.sidecar.size, last.sidecar.resize) == (size, resize)
                {
                    nets.push(FoldedNet::new(&last.net, Precision::Fp32));
                }
            }
        }
        Ok(Committee {
            nets,
            size,
            resize,
            device,
        })
    }

    fn members(&self) -> Vec<Member<'_>> {
        self.nets
            .iter()
            .flat_map(|net| [false, true].map(|flip| Member { net, flip }))
            .collect()
    }

    /// Each member's prediction at every query point: `out[member][query]`.
    fn predict(&self, queries: &Queries, images_dir: &Path) -> Result<Vec<Vec<f32>>> {
        let members = self.members();
        let mut out = vec![vec![0f32; queries.index.len()]; members.len()];
        let images: Vec<(&String, &ImagePoints)> = queries.by_image.iter().collect();
        for chunk in images.chunks(IMAGES_PER_CHUNK) {
            let names: Vec<String> = chunk.iter().map(|(n, _)| n.to_string()).collect();
            let cache =
                ImageCache::load(images_dir, names, self.size, self.resize).with_context(|| {
                    format!("reading the plan's images in {}", images_dir.display())
                })?;
            let indices: Vec<usize> = (0..chunk.len()).collect();
            for (m, member) in members.iter().enumerate() {
                let maps = predict_cached(member, &cache, &indices, self.device, 8);
                for (i, (_, points)) in chunk.iter().enumerate() {
                    for &(p, q) in points.iter() {
                        let at = augment::to_model(p, cache.source_sizes[i], self.size);
                        let (x, y) = augment::nearest_pixel(at, self.size);
                        out[m][q] = maps[i][(y * self.size.width + x) as usize];
                    }
                }
            }
        }
        Ok(out)
    }
}

/// The label files `model` was trained on (as its sidecar records them) that still exist:
/// where `plan --select active` fits the scale when not given `--labels`. Only label files
/// (`.json`, `.jsonl`) count; a missing or foreign sidecar gives none.
pub fn training_label_files(model: &Path) -> Vec<std::path::PathBuf> {
    let Ok(weights) = checkpoint::resolve_model(model) else {
        return Vec::new();
    };
    let Ok(sidecar) = checkpoint::read_sidecar(&weights) else {
        return Vec::new();
    };
    sidecar
        .labels
        .iter()
        .map(|l| std::path::PathBuf::from(&l.path))
        .filter(|p| {
            p.is_file()
                && matches!(
                    p.extension().and_then(|e| e.to_str()),
                    Some("json") | Some("jsonl")
                )
        })
        .collect()
}
