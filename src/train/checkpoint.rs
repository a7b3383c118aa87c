//! Checkpoints: the weights as safetensors (torchvision-compatible names, see `model`) and a JSON
//! sidecar with the same stem saying what they are.
//!
//! A run's files and what each holds are listed in `run_dir`. The resume file holds everything
//! `--resume` needs to continue exactly: the student, the teacher, Adam's moments and step
//! counts, and where the run stands (`Position`); the `resume` section of `last.json` names it
//! and records the flags that shaped the run.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{nn, Device, Tensor};

use super::adam::Adam;

use super::data::{Resize, Size, MEAN, STD};
use super::loss::LossKind;
use super::model::{self, TravNet};
pub use super::names::InitReport;
use super::names::{self, copy_by_name, Layout, Purpose};
use super::pth;
use crate::metrics::HdrReport;

pub const SIDECAR_KIND: &str = "wrizz-checkpoint";
pub const SIDECAR_SCHEMA: u32 = 1;

#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Normalization {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for Normalization {
    fn default() -> Self {
        Normalization {
            mean: MEAN,
            std: STD,
        }
    }
}

/// A label file the run trained on, and its content hash.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LabelFile {
    pub path: String,
    pub sha256: String,
}

/// The JSON beside each checkpoint.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Sidecar {
    pub schema: u32,
    pub kind: String,
    pub architecture: String,
    /// Input resolution, height x width.
    pub size: Size,
    /// How images of another size were resized to `size` in training, and so are in eval and
    /// predict. Absent in sidecars written before wrizz had the reference's resize: those runs
    /// trained on bilinear.
    #[serde(default = "Resize::unrecorded")]
    pub resize: Resize,
    pub normalization: Normalization,
    /// "mean-teacher" or "init" (plain supervised training).
    pub variant: String,
    pub loss: LossKind,
    pub labels: Vec<LabelFile>,
    pub val_labels: Vec<LabelFile>,
    /// Epochs completed (1-based), out of `epochs`.
    pub epoch: usize,
    pub epochs: usize,
    pub seed: u64,
    /// Mean training loss of the last epoch.
    pub train_loss: Option<f64>,
    /// Validation HDR of this model, when there were validation pairs.
    pub metrics: Option<HdrReport>,
    /// Whether the run was interrupted (Ctrl-C) during this epoch.
    #[serde(default)]
    pub interrupted: bool,
    pub time: String,
    /// In `last.json` of a training run: the resume file and the run's settings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resume: Option<ResumeInfo>,
    /// A segmentation model (`wrizz train --task segment`): its classes; absent for W-RIZZ.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segment: Option<SegmentInfo>,
    /// In `best.json` of a W-RIZZ run: why this epoch is the best (`--best-by`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best: Option<BestChoice>,
}

/// Why `best` holds the epoch it holds: the `--best-by` criterion, the figure it compares, the
/// best figure before this epoch, and the validation HDR at every threshold the criteria look at
/// (`config::REFERENCE_TAUS`). Without validation pairs `score` is null, `hdr` empty, and the
/// latest epoch is the best.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct BestChoice {
    /// `reference` or `hdr0.25`, as `--best-by` spells it.
    pub criterion: String,
    /// The rule, in words.
    pub rule: String,
    /// This epoch's figure (lower is better): the lowest HDR over the taus, or the HDR at 0.25.
    pub score: Option<f64>,
    /// The threshold that gave `score` (the smallest, on a tie).
    pub tau: Option<f64>,
    /// The best figure of the earlier epochs (null for the first), which `score` beat.
    pub previous: Option<f64>,
    /// HDR, HDR= and HDR≠ at tau 0.01, 0.05, 0.1, 0.25 and 0.5.
    pub hdr: Vec<crate::metrics::Hdr>,
}

/// What a segmentation checkpoint predicts: one logit per class of a tier map.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct SegmentInfo {
    /// The tier map's name, and its class names in head order (the map's class order).
    pub tier_map: String,
    pub classes: Vec<String>,
    /// Validation mean IoU over classes, and over tiers, when there were validation images.
    pub val_miou: Option<f64>,
    pub val_tier_miou: Option<f64>,
}

/// The `resume` section of `last.json`.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct ResumeInfo {
    /// File in the run directory with the student, teacher, optimizer state and position.
    pub file: String,
    pub optimizer: OptimizerInfo,
    /// Steps done in the interrupted epoch (0 when `epoch` completed).
    pub steps_done: usize,
    pub settings: RunSettings,
}

/// Adam as the trainer runs it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct OptimizerInfo {
    pub kind: String,
    /// Base learning rate; StepLR multiplies it by `lr_gamma` every `lr_step` epochs.
    pub lr: f64,
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Updates so far.
    pub step: i64,
}

/// The flags that shape a run besides those the sidecar already has (size, loss, variant, seed);
/// a resume must repeat them.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct RunSettings {
    pub batch: usize,
    pub margin: f64,
    pub alpha: f64,
    pub beta: f64,
    pub val_fraction: f64,
    pub rebalance: bool,
    pub augment: bool,
    /// "fp32" or "bf16" (a note on resume, not an error: it changes rounding, not the run).
    pub precision: String,
    /// The mean teacher's schedule and rules and the best-checkpoint rule (`--ramp-epochs`,
    /// `--teacher-norm`, `--no-ema-warmup`, `--best-by`). Absent in runs made before those
    /// flags existed: such a resume checks them no further.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ramp_epochs: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_norm: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema_warmup: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_by: Option<String>,
}

/// Where a run stands: the epoch in progress (0-based) and the steps done in it, the loss summed
/// over those steps, and the best validation HDR so far (infinite when none).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Position {
    pub epoch: usize,
    pub steps_done: usize,
    pub loss_sum: f64,
    pub best_hdr: f64,
}

const STUDENT: &str = "student/";
const TEACHER: &str = "teacher/";
const POSITION: &str = "position";
const LOSS_SUM: &str = "loss_sum";
const BEST_HDR: &str = "best_hdr";

/// Writes the resume file atomically: student and teacher variables, optimizer state, position.
pub fn save_resume(
    path: &Path,
    student: &nn::VarStore,
    teacher: Option<&nn::VarStore>,
    adam: &Adam,
    pos: &Position,
) -> Result<()> {
    ensure_finite(student, path)?;
    if let Some(t) = teacher {
        ensure_finite(t, path)?;
    }
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    let mut add_vars = |prefix: &str, vs: &nn::VarStore| {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (n, t) in vars {
            tensors.push((format!("{prefix}{n}"), t.detach()));
        }
    };
    add_vars(STUDENT, student);
    if let Some(t) = teacher {
        add_vars(TEACHER, t);
    }
    tensors.extend(adam.state());
    tensors.push((
        POSITION.into(),
        Tensor::from_slice(&[pos.epoch as i64, pos.steps_done as i64]),
    ));
    tensors.push((LOSS_SUM.into(), Tensor::from_slice(&[pos.loss_sum])));
    tensors.push((BEST_HDR.into(), Tensor::from_slice(&[pos.best_hdr])));
    crate::fsio::write_atomic_with(path, |tmp| {
        Tensor::write_safetensors(&tensors, tmp)
            .with_context(|| format!("writing resume state {}", tmp.display()))
    })
}

/// Restores a resume file into the student (and teacher) and the optimizer; returns the position.
pub fn load_resume(
    path: &Path,
    student: &nn::VarStore,
    teacher: Option<&nn::VarStore>,
    adam: &mut Adam,
) -> Result<Position> {
    let tensors: HashMap<String, Tensor> = Tensor::read_safetensors(path)
        .with_context(|| format!("reading resume state {}", path.display()))?
        .into_iter()
        .collect();
    let restore = |prefix: &str, vs: &nn::VarStore| -> Result<()> {
        for (name, mut dst) in vs.variables() {
            let key = format!("{prefix}{name}");
            let Some(src) = tensors.get(&key) else {
                bail!(
                    "{}: no tensor {key} (not a resume file of this model)",
                    path.display()
                );
            };
            if src.size() != dst.size() {
                bail!(
                    "{}: {key} has shape {:?}, the model {:?}",
                    path.display(),
                    src.size(),
                    dst.size()
                );
            }
            tch::no_grad(|| dst.copy_(src));
        }
        Ok(())
    };
    restore(STUDENT, student)?;
    if let Some(t) = teacher {
        restore(TEACHER, t)?;
    }
    adam.load_state(&tensors)
        .with_context(|| format!("restoring Adam from {}", path.display()))?;
    let get = |key: &str| {
        tensors
            .get(key)
            .with_context(|| format!("{}: no tensor {key}", path.display()))
    };
    let position = get(POSITION)?;
    Ok(Position {
        epoch: position.int64_value(&[0]) as usize,
        steps_done: position.int64_value(&[1]) as usize,
        loss_sum: get(LOSS_SUM)?.double_value(&[0]),
        best_hdr: get(BEST_HDR)?.double_value(&[0]),
    })
}

/// Hashes label files for the sidecar; directories hash each file inside, in order.
pub fn hash_label_files(paths: &[PathBuf]) -> Result<Vec<LabelFile>> {
    use sha2::{Digest, Sha256};
    let mut out = Vec::new();
    for p in paths {
        let files: Vec<PathBuf> = if p.is_dir() {
            let mut v: Vec<PathBuf> = walkdir::WalkDir::new(p)
                .into_iter()
                .filter_map(|e| e.ok())
                .filter(|e| e.file_type().is_file())
                .map(|e| e.into_path())
                .collect();
            v.sort();
            v
        } else {
            vec![p.clone()]
        };
        for f in files {
            let bytes = std::fs::read(&f).with_context(|| format!("reading {}", f.display()))?;
            out.push(LabelFile {
                path: f.display().to_string(),
                sha256: hex::encode(Sha256::digest(&bytes)),
            });
        }
    }
    Ok(out)
}

/// The sidecar path of a checkpoint: `x.safetensors` -> `x.json`.
pub fn sidecar_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// A `--model` argument: a `.safetensors` file, or a run directory (its `best.safetensors`).
pub fn resolve_model(arg: &Path) -> Result<PathBuf> {
    let p = if arg.is_dir() {
        super::run_dir::RunDir::new(arg).best()
    } else {
        arg.to_path_buf()
    };
    if !p.is_file() {
        bail!(
            "no checkpoint at {} (give a .safetensors or .pth file, or a run directory from `wrizz train`)",
            p.display()
        );
    }
    Ok(p)
}

/// The names of `vs`'s floating-point tensors (parameters and BatchNorm statistics alike) that
/// hold a NaN or an infinity, sorted.
pub fn non_finite(vs: &nn::VarStore) -> Vec<String> {
    let mut bad: Vec<String> = tch::no_grad(|| {
        vs.variables()
            .into_iter()
            .filter(|(_, t)| {
                t.is_floating_point()
                    && t.isfinite()
                        .all()
                        .to_kind(tch::Kind::Int64)
                        .int64_value(&[])
                        == 0
            })
            .map(|(n, _)| n)
            .collect()
    });
    bad.sort();
    bad
}

/// An error when `vs` holds a NaN or an infinity: such weights are never written (they would
/// replace a good checkpoint with one that predicts nothing).
pub fn ensure_finite(vs: &nn::VarStore, path: &Path) -> Result<()> {
    let bad = non_finite(vs);
    if !bad.is_empty() {
        bail!(
            "not writing {}: the model's weights are not finite (NaN or infinite in {}): the run diverged; lower --lr",
            path.display(),
            few_names(&bad)
        );
    }
    Ok(())
}

/// Up to 5 names, then how many more.
pub fn few_names(names: &[String]) -> String {
    let mut s = names[..names.len().min(5)].join(", ");
    if names.len() > 5 {
        s.push_str(&format!(" and {} more", names.len() - 5));
    }
    s
}

/// Writes the variables of `vs` to `path` (a `.safetensors` name) atomically; never weights
/// that are not finite (`ensure_finite`).
pub fn save_weights(vs: &nn::VarStore, path: &Path) -> Result<()> {
    ensure_finite(vs, path)?;
    crate::fsio::write_atomic_with(path, |tmp| {
        vs.save(tmp)
            .with_context(|| format!("writing checkpoint {}", tmp.display()))
    })
}

/// Writes weights and sidecar (sidecar last, so a sidecar always describes complete weights).
pub fn save(vs: &nn::VarStore, path: &Path, sidecar: &Sidecar) -> Result<()> {
    save_weights(vs, path)?;
    let json = serde_json::to_vec_pretty(sidecar).expect("a sidecar serialises");
    crate::fsio::write_atomic(&sidecar_path(path), &json)
}

pub fn read_sidecar(weights: &Path) -> Result<Sidecar> {
    let mut p = sidecar_path(weights);
    // A mean-teacher run's student weights have no sidecar of their own: they share the run's
    // size and normalisation, which `last.json` beside them records.
    let student = weights.file_name() == Some(std::ffi::OsStr::new(super::run_dir::LAST_STUDENT));
    if student && !p.exists() {
        p = weights.with_file_name("last.json");
    }
    let bytes = std::fs::read(&p).with_context(|| {
        format!(
            "cannot read the checkpoint's sidecar {} (every wrizz checkpoint has one beside it)",
            p.display()
        )
    })?;
    let s: Sidecar = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a wrizz sidecar", p.display()))?;
    if s.kind != SIDECAR_KIND || s.schema != SIDECAR_SCHEMA {
        bail!(
            "{}: kind {:?} schema {}, expected {SIDECAR_KIND:?} schema {SIDECAR_SCHEMA}",
            p.display(),
            s.kind,
            s.schema
        );
    }
    if s.architecture != model::ARCHITECTURE {
        bail!("{}: unknown architecture {:?}", p.display(), s.architecture);
    }
    Ok(s)
}

/// A model ready to run.
pub struct Loaded {
    pub vs: nn::VarStore,
    pub net: TravNet,
    pub sidecar: Sidecar,
    pub path: PathBuf,
}

/// Input size of the authors' TravNet (`output_size=(240, 424)`), for their files.
pub const REFERENCE_SIZE: Size = Size {
    height: 240,
    width: 424,
};

/// Loads a traversability model (file or run directory) onto `device`: a wrizz checkpoint with
/// its sidecar, or the authors' full model (a torch.save .pth, or their names in .safetensors
/// without a sidecar), which runs at the reference's 240x424 with ImageNet normalisation. A
/// segmentation checkpoint is an error: its output is not a traversability map.
pub fn load(arg: &Path, device: Device) -> Result<Loaded> {
    let loaded = load_any(arg, device)?;
    if let Some(seg) = &loaded.sidecar.segment {
        bail!(
            "{} is a segmentation model ({} classes of tier map {}), not a traversability model: score it with `wrizz eval --tiers`",
            loaded.path.display(),
            seg.classes.len(),
            seg.tier_map
        );
    }
    Ok(loaded)
}

/// `load` for either task: a segmentation checkpoint gets a head of its class count.
pub fn load_any(arg: &Path, device: Device) -> Result<Loaded> {
    let path = resolve_model(arg)?;
    let tensors = read_tensors(&path)?;
    let layout = names::detect(tensors.iter().map(|(n, _)| n.as_str()));
    let sidecar = if layout != Layout::Wrizz && !sidecar_path(&path).exists() {
        // Said, since nothing in the file records it: a wrizz run exported under the authors'
        // names trained at its own size, which its run's sidecar still has.
        if layout == Layout::Reference {
            eprintln!(
                "note: {} holds the authors' names and no wrizz sidecar: it runs as their model does, at {}x{} (height x width), ImageNet normalisation, their resize",
                path.display(),
                REFERENCE_SIZE.height,
                REFERENCE_SIZE.width
            );
        }
        foreign_sidecar(layout)
    } else {
        read_sidecar(&path)?
    };
    let mut vs = nn::VarStore::new(device);
    let classes = sidecar
        .segment
        .as_ref()
        .map_or(1, |s| s.classes.len() as i64);
    let net = TravNet::with_classes(&vs.root(), classes);
    copy_by_name(&mut vs, &path, tensors, Purpose::Model)?;
    Ok(Loaded {
        vs,
        net,
        sidecar,
        path,
    })
}

/// What a sidecar would say of a model trained elsewhere.
fn foreign_sidecar(layout: Layout) -> Sidecar {
    Sidecar {
        schema: SIDECAR_SCHEMA,
        kind: SIDECAR_KIND.into(),
        architecture: model::ARCHITECTURE.into(),
        size: REFERENCE_SIZE,
        // The authors' models trained on their loader's skimage resize.
        resize: Resize::Reference,
        normalization: Normalization::default(),
        variant: format!("{layout}"),
        loss: LossKind::Rizz,
        labels: vec![],
        val_labels: vec![],
        epoch: 0,
        epochs: 0,
        seed: 0,
        train_loss: None,
        metrics: None,
        interrupted: false,
        time: crate::labels::format::now_utc(),
        resume: None,
        segment: None,
        best: None,
    }
}

/// What a weights file is, told by its first bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileFormat {
    /// A zip archive: `torch.save` since PyTorch 1.6.
    Zip,
    /// A bare pickle (protocol 2 and later start with 0x80): `torch.save` before PyTorch 1.6.
    Pickle,
    /// JSON: a checkpoint's sidecar, or some other JSON file.
    Json,
    /// An 8-byte little-endian header length, then the header's JSON.
    Safetensors,
    Empty,
    Other,
}

/// The format of a file starting with `head` (its first 16 bytes or fewer).
pub fn sniff(head: &[u8]) -> FileFormat {
    match head {
        [] => FileFormat::Empty,
        [b'P', b'K', 3, 4, ..] => FileFormat::Zip,
        // A header under 4 GiB: its length's low byte may well be 0x80, so before the pickle.
        [_, _, _, _, 0, 0, 0, 0, b'{', ..] => FileFormat::Safetensors,
        [0x80, ..] => FileFormat::Pickle,
        _ if head
            .iter()
            .find(|b| !b.is_ascii_whitespace())
            .is_some_and(|&b| b == b'{' || b == b'[') =>
        {
            FileFormat::Json
        }
        _ => FileFormat::Other,
    }
}

/// A file's named tensors: `.safetensors`, or a `torch.save` state_dict (zip; see `pth`).
/// Anything else (an old pickle `.pth`, a checkpoint's JSON sidecar, ...) is an error saying
/// what the file is and what to pass instead.
pub fn read_tensors(file: &Path) -> Result<Vec<(String, Tensor)>> {
    use std::io::Read;
    let mut head = Vec::with_capacity(16);
    std::fs::File::open(file)
        .and_then(|f| f.take(16).read_to_end(&mut head))
        .with_context(|| format!("cannot read {}", file.display()))?;
    let f = file.display();
    match sniff(&head) {
        FileFormat::Zip => pth::read_state_dict(file),
        FileFormat::Safetensors => Tensor::read_safetensors(file).with_context(|| {
            format!("reading {f} (it starts like a .safetensors file but does not read as one; is it truncated?)")
        }),
        FileFormat::Pickle => bail!(
            "{f} is a torch.save file from before PyTorch 1.6 (a bare pickle, not the zip format), which wrizz does not read: re-save it with PyTorch 1.6 or later, e.g. python -c \"import torch; torch.save(torch.load('{f}', map_location='cpu'), 'resaved.pth')\" (map_location='cpu' lets a CPU-only PyTorch read a file saved on a GPU), or as .safetensors"
        ),
        FileFormat::Json => {
            let is_sidecar = std::fs::read(file)
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .is_some_and(|v| v["kind"] == SIDECAR_KIND);
            if is_sidecar {
                bail!(
                    "{f} is a checkpoint's JSON sidecar, not its weights: pass {} (or the run directory)",
                    file.with_extension("safetensors").display()
                )
            }
            bail!("{f} is a JSON file, not weights: give a .safetensors or .pth file, or a run directory")
        }
        FileFormat::Empty => bail!("{f} is empty: give a .safetensors or .pth file, or a run directory"),
        FileFormat::Other => bail!(
            "{f} is neither .safetensors nor a torch.save .pth (it starts with bytes {}): give one of those, or a run directory",
            hex::encode(&head[..head.len().min(8)])
        ),
    }
}

/// Initialises `vs` from a file: torchvision ResNet-18 weights (the encoder; `fc.*` ignored), a
/// wrizz checkpoint or the authors' TravNet (everything but the final layer, so their 25-class
/// RUGD segmentation pretraining fits), as .safetensors or a torch.save .pth. A run directory
/// stands for its `best.safetensors` (a segmentation run gives the paper's PT initialisation).
pub fn init_encoder(vs: &mut nn::VarStore, file: &Path) -> Result<InitReport> {
    let resolved;
    let file = if file.is_dir() {
        resolved = resolve_model(file)?;
        resolved.as_path()
    } else {
        file
    };
    let tensors = read_tensors(file)?;
    copy_by_name(vs, file, tensors, Purpose::Init)
        .with_context(|| format!("--init {}", file.display()))
}

/// Printed once when training starts without `--init`.
pub const RANDOM_INIT_WARNING: &str = "warning: no --init: the encoder starts from random weights, while the paper starts from ImageNet ResNet-18. To make the file, on a machine with torchvision run:\n  python -c \"import torch, torchvision; torch.save(torchvision.models.resnet18(weights='IMAGENET1K_V1').state_dict(), 'resnet18.pth')\"\nthen pass --init resnet18.pth (docs/training.md, \"Initialisation\")";

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use tch::Kind;

    pub(crate) fn sidecar() -> Sidecar {
        Sidecar {
            schema: SIDECAR_SCHEMA,
            kind: SIDECAR_KIND.into(),
            architecture: model::ARCHITECTURE.into(),
            size: Size {
                height: 32,
                width: 48,
            },
            resize: Resize::Reference,
            normalization: Normalization::default(),
            variant: "init".into(),
            loss: LossKind::Rizz,
            labels: vec![],
            val_labels: vec![],
            epoch: 1,
            epochs: 1,
            seed: 0,
            train_loss: Some(0.5),
            metrics: None,
            interrupted: false,
            time: crate::labels::format::now_utc(),
            resume: None,
            segment: None,
            best: None,
        }
    }

    #[test]
    fn save_load_round_trip_gives_same_outputs() {
        let _rng = crate::train::torch_rng::seeded(1);
        let dir = tempfile::tempdir().unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let net = TravNet::new(&vs.root());
        let x = Tensor::randn([2, 3, 32, 48], (Kind::Float, Device::Cpu));
        // A training pass moves the BatchNorm statistics away from their initial values.
        let _ = net.forward_t(&x, true);
        let before = tch::no_grad(|| net.forward_t(&x, false));
        let path = dir.path().join("m.safetensors");
        save(&vs, &path, &sidecar()).unwrap();
        let loaded = load(dir.path().join("m.safetensors").as_path(), Device::Cpu).unwrap();
        let after = tch::no_grad(|| loaded.net.forward_t(&x, false));
        assert_eq!(before.size(), after.size());
        let diff = (&before - &after).abs().max().double_value(&[]);
        assert_eq!(diff, 0.0);
        assert_eq!(loaded.sidecar, sidecar_with_time(&loaded.sidecar));
        let nbt = loaded.vs.variables()["bn1.num_batches_tracked"].int64_value(&[]);
        assert_eq!(nbt, 1);
        // No temp files left.
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
    }

    #[test]
    fn weights_that_are_not_finite_are_never_written() {
        let dir = tempfile::tempdir().unwrap();
        let vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let path = dir.path().join("m.safetensors");
        save(&vs, &path, &sidecar()).unwrap();
        let good = std::fs::read(&path).unwrap();
        assert!(non_finite(&vs).is_empty());
        tch::no_grad(|| {
            let v = vs.variables();
            let _ = v["decoder.1.0.bn.running_var"]
                .shallow_clone()
                .fill_(f64::INFINITY);
            let _ = v["conv1.weight"].shallow_clone().fill_(f64::NAN);
        });
        assert_eq!(
            non_finite(&vs),
            vec!["conv1.weight", "decoder.1.0.bn.running_var"]
        );
        let err = format!("{:#}", save(&vs, &path, &sidecar()).unwrap_err());
        assert!(
            err.contains("not finite") && err.contains("decoder.1.0.bn.running_var"),
            "{err}"
        );
        assert_eq!(std::fs::read(&path).unwrap(), good, "the good file stays");
        let adam = Adam::new(&vs, 1e-3);
        let pos = Position {
            epoch: 1,
            steps_done: 0,
            loss_sum: 0.0,
            best_hdr: 0.5,
        };
        let resume = dir.path().join("r.safetensors");
        assert!(save_resume(&resume, &vs, None, &adam, &pos).is_err());
        assert!(!resume.exists());
    }

    #[test]
    fn formats_are_told_apart_by_their_first_bytes() {
        assert_eq!(sniff(b""), FileFormat::Empty);
        assert_eq!(sniff(b"PK\x03\x04rest"), FileFormat::Zip);
        assert_eq!(sniff(b"\x80\x02}q\x00"), FileFormat::Pickle);
        assert_eq!(sniff(b"\x40\0\0\0\0\0\0\0{\"a\""), FileFormat::Safetensors);
        assert_eq!(
            sniff(b"\x80\x01\0\0\0\0\0\0{\"a\""),
            FileFormat::Safetensors
        );
        assert_eq!(sniff(b"  {\n  \"schema\""), FileFormat::Json);
        assert_eq!(sniff(b"not weights"), FileFormat::Other);
    }

    fn sidecar_with_time(s: &Sidecar) -> Sidecar {
        Sidecar {
            time: s.time.clone(),
            ..sidecar()
        }
    }

    #[test]
    fn init_loads_torchvision_names_and_skips_fc_and_head() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("resnet18.safetensors");
        // A full torchvision ResNet-18 state_dict: the encoder's tensors and the classifier.
        let source = nn::VarStore::new(Device::Cpu);
        let _src_net = TravNet::new(&source.root());
        let mut tensors: Vec<(String, Tensor)> = source
            .variables()
            .into_iter()
            .filter(|(n, _)| names::is_encoder(n))
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        let encoder = tensors.len();
        assert_eq!(encoder, 120);
        for (n, t) in tensors.iter_mut() {
            if n == "conv1.weight" {
                let _ = t.fill_(0.25);
            }
            if n == "layer2.0.bn1.running_mean" {
                let _ = t.fill_(3.0);
            }
        }
        tensors.push((
            "fc.weight".into(),
            Tensor::zeros([1000, 512], (Kind::Float, Device::Cpu)),
        ));
        tensors.push((
            "fc.bias".into(),
            Tensor::zeros([1000], (Kind::Float, Device::Cpu)),
        ));
        Tensor::write_safetensors(&tensors, &file).unwrap();
        let mut vs = nn::VarStore::new(Device::Cpu);
        let _net = TravNet::new(&vs.root());
        let head_before = vs.variables()["head.weight"].double_value(&[0, 0, 0, 0]);
        let report = init_encoder(&mut vs, &file).unwrap();
        assert_eq!(report.loaded, encoder);
        assert_eq!(report.layout, Layout::Torchvision);
        assert_eq!(report.ignored, vec!["fc.bias", "fc.weight"]);
        let v = vs.variables();
        assert_eq!(v["conv1.weight"].double_value(&[5, 1, 3, 3]), 0.25);
        assert_eq!(v["layer2.0.bn1.running_mean"].double_value(&[7]), 3.0);
        assert_eq!(v["head.weight"].double_value(&[0, 0, 0, 0]), head_before);
        // Still trainable after the copy.
        assert!(v["conv1.weight"].requires_grad());

        // A wrizz checkpoint initialises everything but its head.
        let ckpt = dir.path().join("run.safetensors");
        tch::no_grad(|| {
            let v = source.variables();
            let _ = v["head.weight"].shallow_clone().fill_(9.0);
            let _ = v["decoder.1.0.bn.running_var"].shallow_clone().fill_(4.0);
        });
        save_weights(&source, &ckpt).unwrap();
        let report = init_encoder(&mut vs, &ckpt).unwrap();
        assert_eq!(report.layout, Layout::Wrizz);
        assert_eq!(report.ignored, vec!["head.bias", "head.weight"]);
        let v = vs.variables();
        assert_eq!(v["decoder.1.0.bn.running_var"].double_value(&[3]), 4.0);
        assert_eq!(v["head.weight"].double_value(&[0, 0, 0, 0]), head_before);

        let bad = dir.path().join("bad.safetensors");
        let wrong = Tensor::zeros([3, 3], (Kind::Float, Device::Cpu));
        Tensor::write_safetensors(&[("conv1.weight", &wrong)], &bad).unwrap();
        let err = format!("{:#}", init_encoder(&mut vs, &bad).unwrap_err());
        assert!(
            err.contains("conv1.weight") && err.contains("shape"),
            "{err}"
        );
    }
}
