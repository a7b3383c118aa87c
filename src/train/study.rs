//! `wrizz study scaling`: learning curves with the simulated annotator (docs/results.md,
//! "Scaling study").
//!
//! Per seed: a pool of scenes to pick pairs on and disjoint test scenes whose pairs are answered
//! without mistakes and never selected. The first round (random, the smallest budget) is shared by
//! every arm; each later budget adds the difference as one round of the arm's own choosing
//! (`rounds`), answered by the simulated annotator, and a model is trained from scratch on the
//! arm's labels so far through `trainer::train` and scored on the test pairs. `results` writes the
//! points (`scaling.json`), the table and the label ratio; `plot` the figure.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;
use tch::Device;

use super::config::{Size, TrainConfig};
use super::data::{self, ImageCache, Pair};
use super::fold::FoldedNet;
use super::model::Precision;
use super::run_dir::RunDir;
use crate::labels::format::{PairLabel, PlannedPair};
use crate::labels::plan::{Plan, PlanImage, PlanSettings};
use crate::simulate::{self, Annotator, GroundTruth, Source};

mod plot;
pub mod results;
pub mod rounds;

pub use results::{LabelRatio, Point, Scaling};
pub use rounds::Arm;

/// Where the study's images and ground truth come from.
#[derive(Clone, Debug, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Scenes {
    /// Fresh synth scenes per seed: `pool` to select from and `test` held out, `size` (W, H).
    Synth {
        pool: u64,
        test: u64,
        size: (u32, u32),
    },
    /// Real images with class masks and a tier map; each seed holds out its own
    /// `test_fraction` of the images, as one block of consecutive names (`hold_out_block`).
    Masks {
        images: PathBuf,
        masks: PathBuf,
        tiers: PathBuf,
        test_fraction: f64,
    },
}

/// What the study runs (the CLI fills it; `quick` and `full` are its two presets). Serialized
/// as `study.json`, less `out` and `seeds`: a study resumes in its folder only with the same
/// settings, and may go on to more seeds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StudyConfig {
    #[serde(skip)]
    pub out: PathBuf,
    /// Seeds 1..=seeds.
    #[serde(skip)]
    pub seeds: u64,
    /// Labels per arm at which a model is trained, ascending; the first is the shared round.
    pub budgets: Vec<usize>,
    pub arms: Vec<Arm>,
    pub scenes: Scenes,
    /// Test pairs per test image (intra; half as many cross pairs per image pair).
    pub test_pairs_per_image: u32,
    pub bottom_bias: f64,
    /// Network input size and training length of every model.
    pub size: Size,
    pub epochs: usize,
    pub noise: f64,
    pub equal_band: f64,
    /// The active arm's random share of each round (the interface's `random_mix`).
    pub random_mix: f64,
}

impl StudyConfig {
    /// The full protocol: log2 budgets, five seeds.
    pub fn full(out: PathBuf) -> StudyConfig {
        StudyConfig {
            out,
            seeds: 5,
            budgets: vec![32, 64, 128, 256, 512],
            arms: vec![Arm::Random, Arm::Active],
            scenes: Scenes::Synth {
                pool: 64,
                test: 16,
                size: (160, 96),
            },
            test_pairs_per_image: 16,
            bottom_bias: 0.5,
            size: Size {
                height: 48,
                width: 80,
            },
            epochs: 8,
            noise: 0.1,
            equal_band: 0.1,
            random_mix: 0.25,
        }
    }

    /// For tests: one seed, two budgets, tiny scenes and models (under a minute on 2 idle cores;
    /// its HDR says little, the models barely train).
    pub fn quick(out: PathBuf) -> StudyConfig {
        StudyConfig {
            seeds: 1,
            budgets: vec![8, 16],
            scenes: Scenes::Synth {
                pool: 6,
                test: 3,
                size: (64, 40),
            },
            test_pairs_per_image: 6,
            size: Size {
                height: 32,
                width: 48,
            },
            epochs: 2,
            ..StudyConfig::full(out)
        }
    }

    /// Settings no study can run with, naming the flag.
    pub fn check(&self) -> Result<()> {
        if self.seeds == 0 {
            crate::bail_usage!("--seeds must be at least 1");
        }
        if self.budgets.is_empty() || self.budgets.windows(2).any(|w| w[0] >= w[1]) {
            crate::bail_usage!(
                "--budgets must be increasing label counts, e.g. 32,64,128; got {:?}",
                self.budgets
            );
        }
        if self.budgets[0] == 0 {
            crate::bail_usage!("--budgets must be at least 1 label");
        }
        if self.arms.is_empty() {
            crate::bail_usage!("--arms needs at least one of random, active");
        }
        if self.epochs == 0 {
            crate::bail_usage!("--epochs must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.random_mix) {
            crate::bail_usage!(
                "--random-mix must be between 0 and 1, got {}",
                self.random_mix
            );
        }
        if let Scenes::Masks { test_fraction, .. } = self.scenes {
            if !(test_fraction > 0.0 && test_fraction < 1.0) {
                crate::bail_usage!("--test-fraction must be between 0 and 1, got {test_fraction}");
            }
        }
        self.annotator(0).check()
    }

    /// The line a study starts with, once its settings are accepted.
    pub fn header(&self) -> String {
        let arms: Vec<&str> = self.arms.iter().map(|a| a.name()).collect();
        format!(
            "scaling study: {}, budgets {:?}, arms {}, {} at {}",
            crate::count(self.seeds as usize, "seed", "seeds"),
            self.budgets,
            arms.join(","),
            crate::count(self.epochs, "epoch", "epochs"),
            self.size
        )
    }

    fn annotator(&self, seed: u64) -> Annotator {
        Annotator {
            noise: self.noise,
            equal_band: self.equal_band,
            seed,
        }
    }
}

/// What a study wrote.
pub struct StudyOutcome {
    pub scaling: Scaling,
    pub ratio: Option<LabelRatio>,
    pub json: PathBuf,
    pub png: PathBuf,
    /// Whether the PNG has text (a font was found).
    pub png_text: bool,
}

/// One seed's fixed material: the pool plan (no pairs yet), the test pairs and the ground truth.
struct SeedSetup {
    images: PathBuf,
    pool: Plan,
    truth: GroundTruth,
    test_cache: ImageCache,
    test_pairs: Vec<Pair>,
}

/// The pool's plan: its images, the paper's sampling settings, no pairs yet (the rounds add them).
fn empty_plan(images: Vec<PlanImage>, seed: u64, bottom_bias: f64) -> Result<Plan> {
    Plan::without_pairs(
        images,
        PlanSettings {
            seed,
            bottom_bias,
            ..PlanSettings::default()
        },
    )
}

fn setup(cfg: &StudyConfig, seed: u64, dir: &Path) -> Result<SeedSetup> {
    let (images, pool_images, test_images, source) = match &cfg.scenes {
        Scenes::Synth { pool, test, size } => {
            let pool_dir = dir.join("scenes/pool");
            let images = crate::synth::write_dataset(&pool_dir, *pool, size.0, size.1, seed)?;
            // Test scenes of another seed, in the same images/ folder under other names, so
            // one ImageCache and one ground truth serve both.
            let test_set = dir.join("scenes/test");
            crate::synth::write_dataset(
                &test_set,
                *test,
                size.0,
                size.1,
                seed.wrapping_add(1_000_003),
            )?;
            for sub in ["images", "traversability"] {
                for i in 0..*test {
                    let name = crate::synth::scene_name(i);
                    let to = pool_dir.join(sub).join(format!("test_{name}"));
                    std::fs::copy(test_set.join(sub).join(&name), &to)
                        .with_context(|| format!("copying a test scene to {}", to.display()))?;
                }
            }
            std::fs::remove_dir_all(&test_set)
                .with_context(|| format!("removing {}", test_set.display()))?;
            let all = crate::labels::plan::scan_images(&images)?;
            let (test, pool): (Vec<_>, Vec<_>) =
                all.into_iter().partition(|i| i.path.starts_with("test_"));
            (images, pool, test, Source::Scenes(pool_dir))
        }
        Scenes::Masks {
            images,
            masks,
            tiers,
            test_fraction,
        } => {
            let mut all = crate::labels::plan::scan_images(images)?;
            all.sort_by(|a, b| a.path.cmp(&b.path));
            let n_test = ((all.len() as f64 * test_fraction).ceil() as usize).max(2);
            if all.len() < n_test + 2 {
                bail!(
                    "{}: {} images are too few to hold out {n_test} for testing",
                    images.display(),
                    all.len()
                );
            }
            let (pool, all) = hold_out_block(all, n_test, seed);
            let source = Source::Masks {
                dir: masks.clone(),
                map: Box::new(crate::tiers::TierMap::open(tiers)?),
            };
            (images.clone(), pool, all, source)
        }
    };
    let mut truth = GroundTruth::new(source);
    let test_plan = Plan::new(
        test_images,
        PlanSettings {
            seed: seed ^ 0x7E57,
            intra_per_image: cfg.test_pairs_per_image,
            cross_per_image_pair: (cfg.test_pairs_per_image / 2).max(1),
            bottom_bias: cfg.bottom_bias,
            ..PlanSettings::default()
        },
    )?;
    // Test answers are ground truth: the band without mistakes.
    let exact = Annotator {
        noise: 0.0,
        ..cfg.annotator(seed)
    };
    let test_labels = simulate::answer_pairs(&test_plan.pairs, &mut truth, &exact)?;
    crate::labels::files::write_labels_file(&dir.join("test.labels.json"), &test_labels)?;
    let mut names = Vec::new();
    let mut index = std::collections::HashMap::new();
    let resolved = data::resolve_pairs(&test_labels, &mut names, &mut index);
    // Resized as the runs it trains resize (TrainConfig's default).
    let test_cache = ImageCache::load(&images, names, cfg.size, Default::default())?;
    data::check_sizes(&test_cache, &resolved, &images)?;
    Ok(SeedSetup {
        pool: empty_plan(pool_images, seed, cfg.bottom_bias)?,
        images,
        truth,
        test_cache,
        test_pairs: resolved.iter().map(|r| r.0).collect(),
    })
}

/// Trains a model on `labels` in `run` and scores its last checkpoint on the test pairs.
fn train_and_score(
    cfg: &StudyConfig,
    s: &SeedSetup,
    labels: &[PairLabel],
    run: &Path,
    seed: u64,
    stop: &Arc<AtomicBool>,
) -> Result<Point> {
    std::fs::create_dir_all(run).with_context(|| format!("creating {}", run.display()))?;
    let file = run.join("labels.json");
    let mut sorted = labels.to_vec();
    sorted.sort_by(|a, b| a.pair.cmp(&b.pair));
    crate::labels::files::write_labels_file(&file, &sorted)?;
    let mut tc = TrainConfig::new(s.images.clone(), vec![file], run.to_path_buf());
    tc.size = cfg.size;
    tc.epochs = cfg.epochs;
    tc.lr_step = (cfg.epochs * 2 / 3).max(1);
    tc.batch = 2;
    tc.seed = seed;
    tc.progress = false;
    // The test pairs are the only score; the last epoch is the model, and the only one saved.
    tc.val_fraction = 0.0;
    tc.checkpoint_each_epoch = false;
    // A study stopped in a seed trains that seed's models again from the start, in their folders.
    tc.overwrite = true;
    let summary = super::trainer::train(&tc, stop.clone(), &|_| {})?;
    if summary.interrupted {
        bail!("interrupted while training {}", run.display());
    }
    let loaded = super::checkpoint::load(&RunDir::new(run).last(), Device::Cpu)?;
    let net = FoldedNet::new(&loaded.net, Precision::Fp32);
    let scored = super::infer::evaluate(&net, &s.test_cache, &s.test_pairs, Device::Cpu)?;
    let mut hdr = std::collections::BTreeMap::new();
    for tau in results::TAUS {
        let rate = crate::metrics::hdr(&scored, tau.parse().expect("a number"))
            .all
            .context("the test set has no pairs")?;
        hdr.insert(tau.to_string(), rate);
    }
    Ok(Point {
        labels: labels.len(),
        seed,
        hdr,
        seconds: (simulate::seconds(labels) * 10.0).round() / 10.0,
    })
}

/// A per-purpose seed for round `k` of `arm` under `seed`.
fn round_seed(seed: u64, arm: &str, k: usize) -> u64 {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(format!("wrizz-study\n{seed}\n{arm}\n{k}"));
    u64::from_le_bytes(d[..8].try_into().expect("8 bytes"))
}

/// Runs the study, writing `scaling.json`, `ratio.json` (with both arms) and `scaling.png` under
/// `cfg.out`; `say` gets the header once the settings are accepted (`header`), then one line per
/// trained model.
pub fn run(cfg: &StudyConfig, stop: Arc<AtomicBool>, say: &dyn Fn(String)) -> Result<StudyOutcome> {
    cfg.check()?;
    let out = &cfg.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut arms = cfg.arms.clone();
    arms.sort();
    arms.dedup();
    let json = out.join("scaling.json");
    let settings = settings(cfg)?;
    let mut scaling = earlier_seeds(cfg, &settings)?;
    say(cfg.header());
    write_json(&out.join("study.json"), &settings)?;
    for seed in 1..=cfg.seeds {
        if seed_is_done(&scaling, &arms, &cfg.budgets, seed) {
            say(format!(
                "seed {seed}: done in an earlier run, kept from {}",
                json.display()
            ));
            continue;
        }
        // A seed stopped halfway starts over: its active rounds need the models it deleted.
        for points in scaling.arms.values_mut() {
            points.retain(|p| p.seed != seed);
        }
        let dir = out.join(format!("seed-{seed}"));
        let mut s = setup(cfg, seed, &dir)?;
        let who = cfg.annotator(seed);
        say(format!(
            "seed {seed}: {} pool images, {} test pairs",
            s.pool.images.len(),
            s.test_pairs.len()
        ));
        let first: Vec<PlannedPair> = crate::labels::plan::random_round(
            &s.pool,
            cfg.budgets[0],
            round_seed(seed, "first", 0),
        )?;
        let first_labels = simulate::answer_pairs(&first, &mut s.truth, &who)?;
        let first_run = dir.join("first");
        let started = Instant::now();
        let first_point = train_and_score(cfg, &s, &first_labels, &first_run, seed, &stop)?;
        say(line(seed, "both", &first_point, started));
        for &arm in &arms {
            let name = arm.name();
            scaling
                .arms
                .entry(name.into())
                .or_default()
                .push(first_point.clone());
            let mut plan = s.pool.clone();
            plan.pairs = first.clone();
            let mut labels = first_labels.clone();
            let mut model = first_run.clone();
            for (k, &budget) in cfg.budgets.iter().enumerate().skip(1) {
                let request = rounds::RoundRequest {
                    model: &model,
                    plan: &plan,
                    images_dir: &s.images,
                    labels: &labels,
                    budget: budget - plan.pairs.len(),
                    random_mix: cfg.random_mix,
                    seed: round_seed(seed, name, k),
                };
                let new = rounds::next_round(arm, &request)?;
                labels.extend(simulate::answer_pairs(&new, &mut s.truth, &who)?);
                plan.pairs.extend(new);
                let run = dir.join(name).join(format!("n{budget}"));
                let started = Instant::now();
                let point = train_and_score(cfg, &s, &labels, &run, seed, &stop)?;
                say(line(seed, name, &point, started));
                scaling.arms.entry(name.into()).or_default().push(point);
                // Only the latest model is needed (the next active round); checkpoints are big.
                if model != first_run {
                    remove_checkpoints(&model)?;
                }
                model = run;
            }
            if model != first_run {
                remove_checkpoints(&model)?;
            }
        }
        remove_checkpoints(&first_run)?;
        // After every seed, so a stopped study keeps its finished seeds (and resumes after them).
        write_json(&json, &scaling)?;
    }
    write_json(&json, &scaling)?;
    let ratio = results::label_ratio(&scaling, 0x5CA1E);
    if let Some(r) = &ratio {
        write_json(&out.join("ratio.json"), r)?;
    }
    let png = out.join("scaling.png");
    let png_text = plot::write_png(&png, &scaling)?;
    Ok(StudyOutcome {
        scaling,
        ratio,
        json,
        png,
        png_text,
    })
}

/// `study.json`: the settings a study resumes with. With `--images`, the paths are recorded
/// (under `paths`, for people) but not compared: the data is, under `data`: every image (sorted)
/// with its fingerprint, its mask's sha256, and the tier map's content. So the same data under
/// another spelling of its path resumes, and changed data is refused.
fn settings(cfg: &StudyConfig) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(cfg).context("serializing the study's settings")?;
    if let Scenes::Masks {
        images,
        masks,
        tiers,
        ..
    } = &cfg.scenes
    {
        if let Some(m) = v
            .pointer_mut("/scenes/masks")
            .and_then(serde_json::Value::as_object_mut)
        {
            for k in ["images", "masks", "tiers"] {
                m.remove(k);
            }
        }
        v["data"] = data_fingerprint(images, masks, tiers)?;
        v["paths"] = serde_json::json!({ "images": images, "masks": masks, "tiers": tiers });
    }
    Ok(v)
}

/// The study's data by content: `images` as [path, fingerprint] in name order, `masks` as
/// [image path, sha256 of its mask], `tier_map` the map file (`tiers` a file or built-in name).
fn data_fingerprint(images: &Path, masks: &Path, tiers: &Path) -> Result<serde_json::Value> {
    use sha2::{Digest, Sha256};
    crate::tiers::TierMap::open(tiers)?;
    let map = super::segment::tier_map_file(tiers)?;
    let mut all = crate::labels::plan::scan_images(images)?;
    all.sort_by(|a, b| a.path.cmp(&b.path));
    let mut mask_sums = Vec::with_capacity(all.len());
    for im in &all {
        let path = crate::tiers::mask::mask_path(masks, &im.path)?;
        let bytes = crate::fsio::read_named(&path)?;
        mask_sums.push((
            im.path.clone(),
            format!("sha256:{}", hex::encode(Sha256::digest(&bytes))),
        ));
    }
    let images: Vec<(String, String)> = all.into_iter().map(|i| (i.path, i.fp)).collect();
    Ok(serde_json::json!({ "images": images, "masks": mask_sums, "tier_map": map }))
}

/// How the data recorded `before` (`data_fingerprint`) differs from `now`, one entry per part.
fn data_differences(before: &serde_json::Value, now: &serde_json::Value) -> Vec<String> {
    type Files = Vec<(String, String)>;
    let files = |v: &serde_json::Value, k: &str| -> Files {
        serde_json::from_value(v[k].clone()).unwrap_or_default()
    };
    let names = |v: Vec<&String>| {
        let n = v.len();
        let mut shown: Vec<String> = v.into_iter().take(5).cloned().collect();
        if n > 5 {
            shown.push(format!("and {} more", n - 5));
        }
        format!("{n} ({})", shown.join(", "))
    };
    let mut out = Vec::new();
    for (key, what) in [
        ("images", "the images (--images)"),
        ("masks", "their masks (--masks)"),
    ] {
        let (b, n) = (files(before, key), files(now, key));
        let find = |v: &Files, p: &String| v.iter().find(|f| &f.0 == p).map(|f| f.1.clone());
        let removed: Vec<&String> = b
            .iter()
            .filter(|f| find(&n, &f.0).is_none())
            .map(|f| &f.0)
            .collect();
        let added: Vec<&String> = n
            .iter()
            .filter(|f| find(&b, &f.0).is_none())
            .map(|f| &f.0)
            .collect();
        let changed: Vec<&String> = n
            .iter()
            .filter(|f| find(&b, &f.0).is_some_and(|was| was != f.1))
            .map(|f| &f.0)
            .collect();
        let mut parts = Vec::new();
        for (list, verb) in [(removed, "gone"), (added, "new"), (changed, "changed")] {
            if !list.is_empty() {
                parts.push(format!("{} {verb}", names(list)));
            }
        }
        if !parts.is_empty() {
            out.push(format!("{what}: {}", parts.join(", ")));
        }
    }
    let map = |v: &serde_json::Value| -> Option<crate::tiers::TierMapFile> {
        serde_json::from_value(v["tier_map"].clone()).ok()
    };
    match (map(before), map(now)) {
        (Some(b), Some(n)) => {
            let d = super::segment::map_differences(&b, &n);
            if !d.is_empty() {
                out.push(format!(
                    "the tier map (--tiers): {}",
                    d.join(", ").replace("the run's", "there")
                ));
            }
        }
        (b, n) if b != n => out.push("the tier map (--tiers)".into()),
        _ => {}
    }
    out
}

/// The points of an earlier run of this study in `cfg.out` (`scaling.json`), if there is one
/// with the same settings (`study.json`, as `settings` makes them: `now`); otherwise an error
/// naming what differs.
fn earlier_seeds(cfg: &StudyConfig, now: &serde_json::Value) -> Result<Scaling> {
    let json = cfg.out.join("scaling.json");
    let settings = cfg.out.join("study.json");
    if !json.exists() {
        return Ok(Scaling::default());
    }
    let read = |p: &Path| -> Result<serde_json::Value> {
        let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", p.display()))
    };
    let before = read(&settings).with_context(|| {
        format!(
            "{} holds a study without its settings; use a new -o folder",
            cfg.out.display()
        )
    })?;
    let (serde_json::Value::Object(b), serde_json::Value::Object(n)) = (&before, now) else {
        bail!("{} is not a study's settings", settings.display());
    };
    // The paths are a record; the data they hold is compared instead.
    let mut differ: Vec<String> = n
        .iter()
        .filter(|(k, v)| !["data", "paths"].contains(&k.as_str()) && b.get(*k) != Some(*v))
        .map(|(k, v)| {
            let was = b.get(k).map_or("nothing".to_string(), |w| w.to_string());
            format!("{k}: {was} there, {v} now")
        })
        .collect();
    match (b.get("data"), n.get("data")) {
        (Some(b), Some(n)) => differ.extend(data_differences(b, n)),
        (None, Some(_)) if differ.is_empty() => bail!(
            "{} holds a study from an older wrizz that recorded its images by path, not by content; use a new -o folder",
            cfg.out.display()
        ),
        _ => {}
    }
    if !differ.is_empty() {
        bail!(
            "{} holds a study with other settings ({}); run it with the same ones to resume it, \
             or use a new -o folder",
            cfg.out.display(),
            differ.join("; ")
        );
    }
    serde_json::from_value(read(&json)?).with_context(|| format!("parsing {}", json.display()))
}

/// Whether every arm has its point at every budget for `seed`.
fn seed_is_done(s: &Scaling, arms: &[Arm], budgets: &[usize], seed: u64) -> bool {
    arms.iter().all(|arm| {
        budgets
            .iter()
            .all(|&b| s.point(arm.name(), seed, b).is_some())
    })
}

fn line(seed: u64, arm: &str, p: &Point, started: Instant) -> String {
    format!(
        "  seed {seed} {arm:<6} {:>5} labels: HDR@0.25 {:.1}% ({:.0} s of training)",
        p.labels,
        100.0 * p.hdr["0.25"],
        started.elapsed().as_secs_f64()
    )
}

/// Removes a finished model's checkpoints, keeping its labels file.
fn remove_checkpoints(run: &Path) -> Result<()> {
    for entry in std::fs::read_dir(run).with_context(|| format!("reading {}", run.display()))? {
        let path = entry?.path();
        if path.file_name().is_some_and(|n| n != "labels.json") && path.is_file() {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

fn write_json<T: serde::Serialize>(path: &Path, v: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(v).context("serializing the study")?;
    bytes.push(b'\n');
    crate::fsio::write_atomic(path, &bytes)
}

/// Splits images sorted by name into (pool, test), the test set one block of `n_test`
/// consecutive names at a seed's offset: real frames come in recording order, and neighbours of
/// a test frame in the pool would be near-copies of it.
fn hold_out_block<T>(mut sorted: Vec<T>, n_test: usize, seed: u64) -> (Vec<T>, Vec<T>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7E57);
    let start = rng.random_range(0..=sorted.len() - n_test);
    let test: Vec<T> = sorted.drain(start..start + n_test).collect();
    (sorted, test)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A study of `images`, `masks`, `tiers` in `out` that has finished nothing yet: its
    /// settings and an empty scaling.json, as a stopped run leaves them.
    fn masks_study(out: &Path, images: &Path, masks: &Path, tiers: &Path) -> StudyConfig {
        let mut cfg = StudyConfig::quick(out.to_path_buf());
        cfg.scenes = Scenes::Masks {
            images: images.to_path_buf(),
            masks: masks.to_path_buf(),
            tiers: tiers.to_path_buf(),
            test_fraction: 0.2,
        };
        cfg
    }

    fn resume_error(cfg: &StudyConfig) -> Option<String> {
        let now = settings(cfg).unwrap();
        earlier_seeds(cfg, &now).err().map(|e| format!("{e:#}"))
    }

    #[test]
    fn a_resumed_study_compares_its_data_not_its_paths() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let set = d.join("set");
        crate::synth::write_dataset(&set, 10, 40, 24, 3).unwrap();
        let (images, masks) = (set.join("images"), set.join("masks"));
        // A file with the built-in ycor map's content (another description) stands for it.
        let ycor = d.join("ycor.json");
        let mut file: serde_json::Value =
            serde_json::from_str(crate::tiers::BUILT_IN[1].1).unwrap();
        file["description"] = "a copy".into();
        std::fs::write(&ycor, serde_json::to_vec(&file).unwrap()).unwrap();
        let out = d.join("study");
        std::fs::create_dir_all(&out).unwrap();
        let first = masks_study(&out, &images, &masks, Path::new("ycor"));
        write_json(&out.join("study.json"), &settings(&first).unwrap()).unwrap();
        write_json(&out.join("scaling.json"), &Scaling::default()).unwrap();
        // Another spelling of the same folders, and the map as a file: the same study.
        let respelt = masks_study(
            &out,
            &set.join(".").join("images"),
            &set.join("images/../masks"),
            &ycor,
        );
        assert_eq!(resume_error(&respelt), None);

        // Changed data is refused, naming what changed.
        std::fs::copy(masks.join("scene_0000.png"), masks.join("scene_0001.png")).unwrap();
        for i in [8, 9] {
            let name = crate::synth::scene_name(i);
            std::fs::remove_file(images.join(&name)).unwrap();
        }
        let err = resume_error(&first).unwrap();
        assert!(
            err.contains("other settings")
                && err.contains("the images (--images): 2 (scene_0008.png, scene_0009.png) gone")
                && err.contains("their masks (--masks): 2 (scene_0008.png, scene_0009.png) gone, 1 (scene_0001.png) changed"),
            "{err}"
        );
        let mut map = file.clone();
        map["classes"][1]["tier"] = 0.into();
        map["name"] = "mine".into();
        let mine = d.join("mine.json");
        std::fs::write(&mine, serde_json::to_vec(&map).unwrap()).unwrap();
        let err = resume_error(&masks_study(&out, &images, &masks, &mine)).unwrap();
        assert!(
            err.contains("the tier map (--tiers): its name is mine (there: ycor)")
                && err.contains(r#"class "smooth trail" is tier 0 (there: tier 2)"#),
            "{err}"
        );
    }

    #[test]
    fn a_refused_study_says_nothing_and_the_header_counts_in_the_singular() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("study");
        std::fs::create_dir_all(&out).unwrap();
        let cfg = StudyConfig::quick(out.clone());
        write_json(&out.join("study.json"), &settings(&cfg).unwrap()).unwrap();
        write_json(&out.join("scaling.json"), &Scaling::default()).unwrap();
        let other = StudyConfig {
            epochs: 3,
            ..cfg.clone()
        };
        let lines = std::sync::Mutex::new(Vec::new());
        let stop = Arc::new(AtomicBool::new(false));
        let err = run(&other, stop, &|l| lines.lock().unwrap().push(l))
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("epochs: 2 there, 3 now"), "{err}");
        assert_eq!(lines.into_inner().unwrap(), Vec::<String>::new());
        assert_eq!(
            cfg.header(),
            "scaling study: 1 seed, budgets [8, 16], arms random,active, 2 epochs at 32x48"
        );
        let one = StudyConfig { epochs: 1, ..cfg };
        assert!(one.header().contains(", 1 epoch at"), "{}", one.header());
    }

    #[test]
    fn the_test_block_is_consecutive_and_moves_with_the_seed() {
        let names: Vec<u32> = (0..100).collect();
        let mut starts = std::collections::BTreeSet::new();
        for seed in 1..=5 {
            let (pool, test) = hold_out_block(names.clone(), 20, seed);
            assert_eq!(test.len(), 20);
            assert_eq!(pool.len(), 80);
            assert!(test.windows(2).all(|w| w[1] == w[0] + 1), "{test:?}");
            assert!(pool.iter().all(|n| !test.contains(n)));
            starts.insert(test[0]);
        }
        assert!(starts.len() > 1, "every seed held out the same block");
    }
}
