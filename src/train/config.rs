//! What a training run is asked to do: `TrainConfig` and the value types its flags take (input
//! size, loss, precision, device). `TrainConfig::default()` holds the only copy of the defaults;
//! `wrizz train` shows them in `--help` from here.
//!
//! This file is plain Rust and builds without the `train` feature, so the CLI's arguments parse
//! the same types the trainer uses; only `DeviceChoice::resolve` touches libtorch.

use anyhow::{bail, Result};
use std::path::PathBuf;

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
        // One message for every way it can be wrong ("64", "64x96x3", "8x8"): the format.
        let bad = || {
            format!("size must be HxW, height and width of at least 16 each (e.g. 240x424), got \"{s}\"")
        };
        let (h, w) = s.split_once(['x', 'X']).ok_or_else(bad)?;
        let parse = |v: &str| {
            v.trim()
                .parse::<u32>()
                .ok()
                .filter(|&n| n >= 16)
                .ok_or_else(bad)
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

/// Flag value parsers: a number in the range a flag allows, or clap's error saying which.
pub mod ranges {
    fn number(s: &str) -> Result<f64, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("\"{s}\" is not a number"))?;
        if !v.is_finite() {
            return Err(format!("must be a finite number, got {s}"));
        }
        Ok(v)
    }

    /// A finite number above 0 (`--lr`, `--lr-gamma`, `--snow-clamp`).
    pub fn positive(s: &str) -> Result<f64, String> {
        let v = number(s)?;
        (v > 0.0)
            .then_some(v)
            .ok_or_else(|| format!("must be above 0, got {s}"))
    }

    /// A finite number of at least 0 (`--margin`, `--alpha`, `--beta`).
    pub fn non_negative(s: &str) -> Result<f64, String> {
        let v = number(s)?;
        (v >= 0.0)
            .then_some(v)
            .ok_or_else(|| format!("must be at least 0, got {s}"))
    }

    /// A number in [0, 1) (`--val-fraction`).
    pub fn fraction(s: &str) -> Result<f64, String> {
        let v = number(s)?;
        (0.0..1.0)
            .contains(&v)
            .then_some(v)
            .ok_or_else(|| format!("must be at least 0 and below 1, got {s}"))
    }

    /// A number in [0, 1] (`--noise`, `--random-mix`, plan's shares of pairs).
    pub fn probability(s: &str) -> Result<f64, String> {
        let v = number(s)?;
        (0.0..=1.0)
            .contains(&v)
            .then_some(v)
            .ok_or_else(|| format!("must be between 0 and 1, got {s}"))
    }

    /// A number in (0, 1) (`--test-fraction`: both sides must keep images).
    pub fn open_fraction(s: &str) -> Result<f64, String> {
        let v = number(s)?;
        (v > 0.0 && v < 1.0)
            .then_some(v)
            .ok_or_else(|| format!("must be above 0 and below 1, got {s}"))
    }

    /// A whole number of at least 1 (`--epochs`, `--batch`, `--lr-step`).
    pub fn at_least_one(s: &str) -> Result<usize, String> {
        at_least(1usize)(s)
    }

    /// A whole number of at least `min` (`synth --count`, `demo --scenes`). clap's own
    /// `.range(1..)` would say "0 is not in 1..18446744073709551615".
    pub fn at_least<T>(min: T) -> impl Fn(&str) -> Result<T, String> + Clone + Send + Sync + 'static
    where
        T: std::str::FromStr + PartialOrd + std::fmt::Display + Copy + Send + Sync + 'static,
    {
        move |s: &str| match s.trim().parse::<T>() {
            Ok(n) if n >= min => Ok(n),
            _ => Err(format!("must be a whole number of at least {min}, got {s}")),
        }
    }
}

/// SNOW's clamp c when none is given (the value wrizz has always used: the default margin).
pub const DEFAULT_SNOW_CLAMP: f64 = 0.5;

/// Which pairwise loss to train with (the formulas are in `loss`).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// W-RIZZ squared hinge: max(0, L - t d)^2 for t != 0, d^2 for t = 0.
    Rizz,
    /// Depth-in-the-wild ranking loss: ln(1 + exp(-t d)) for t != 0, d^2 for t = 0.
    Diw,
    /// DIW with d clamped to [-c, c] in the ranking term (c = `--snow-clamp`): pairs ranked by
    /// more than c stop pulling.
    Snow,
    /// Plain hinge: max(0, L - t d) for t != 0, |d| for t = 0.
    RizzL1,
}

impl std::fmt::Display for LossKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LossKind::Rizz => "rizz",
            LossKind::Diw => "diw",
            LossKind::Snow => "snow",
            LossKind::RizzL1 => "rizz-l1",
        })
    }
}

/// Arithmetic of the forward and backward passes. Weights stay fp32 either way.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Precision {
    Fp32,
    /// bf16 compute in channels-last layout (fast with AMX), fp32 master weights and loss.
    Bf16,
}

impl Precision {
    /// Whether this CPU has AMX-BF16 (Linux /proc/cpuinfo flag `amx_bf16`), where
    /// `--precision bf16` trains about 2.4x faster than fp32.
    pub fn cpu_has_amx() -> bool {
        std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| s.contains(" amx_bf16"))
            .unwrap_or(false)
    }

    /// Whether oneDNN has bf16 instructions to multiply with on this CPU (AVX512-BF16; AMX CPUs
    /// have it too). Without them bf16 runs on a generic fallback loop.
    pub fn cpu_multiplies_bf16() -> bool {
        #[cfg(target_arch = "x86_64")]
        return std::arch::is_x86_feature_detected!("avx512bf16");
        #[cfg(not(target_arch = "x86_64"))]
        return false;
    }

    /// The warning for bf16 asked of a CPU that multiplies it on the fallback, where it is far
    /// slower than fp32 instead of faster; none elsewhere.
    pub fn fallback_warning(
        self,
        device: DeviceChoice,
        cpu_multiplies_bf16: bool,
    ) -> Option<&'static str> {
        (self == Precision::Bf16 && device == DeviceChoice::Cpu && !cpu_multiplies_bf16).then_some(
            "warning: this CPU has no AVX512-BF16 or AMX, so bf16 runs on slow generic kernels here: on such a CPU (an AVX2 AMD EPYC) a bf16 training step took 7.6x as long as an fp32 one, and batch-1 inference 9.6x (docs/benchmarks.md). Drop --precision bf16: fp32, the default, is faster here",
        )
    }

    /// The flag value, as run sidecars record it: "fp32" or "bf16".
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// How the mean teacher's BatchNorm runs in a training step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TeacherNorm {
    /// The authors' trainer: the teacher runs in train mode (batch statistics, and its own
    /// running statistics for validation); the EMA averages parameters only.
    Batch,
    /// wrizz before issue 10: the teacher runs in eval mode on running statistics that the EMA
    /// averages from the student's, with the parameters.
    Running,
}

/// Which validation result makes a checkpoint `best`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BestBy {
    /// The authors' trainer: whenever the lowest of HDR at tau 0.01, 0.05, 0.1, 0.25 and 0.5
    /// is lower than any seen before.
    Reference,
    /// The lowest HDR at tau 0.25 (the paper's Table I figure) so far; ties go to the later epoch.
    #[value(name = "hdr0.25")]
    Hdr025,
}

/// The thresholds the authors' trainer validates at; `--best-by reference` keeps the lowest.
pub const REFERENCE_TAUS: [f64; 5] = [0.01, 0.05, 0.1, 0.25, 0.5];

impl BestBy {
    /// The figure of merit of one validation (lower is better).
    pub fn score(self, scored: &[crate::metrics::ScoredPair]) -> f64 {
        let at = |tau| {
            crate::metrics::hdr(scored, tau)
                .all
                .unwrap_or(f64::INFINITY)
        };
        match self {
            BestBy::Reference => REFERENCE_TAUS
                .map(at)
                .into_iter()
                .fold(f64::INFINITY, f64::min),
            BestBy::Hdr025 => at(crate::metrics::DEFAULT_TAU),
        }
    }

    /// Why a validation `scored` (none without validation pairs) makes a new best over the
    /// earlier epochs' best figure `previous`, for `best.json`: the criterion, the figure and
    /// the HDR at every reference threshold.
    #[cfg(feature = "train")]
    pub fn choice(
        self,
        scored: Option<&[crate::metrics::ScoredPair]>,
        previous: f64,
    ) -> crate::train::checkpoint::BestChoice {
        let hdr: Vec<_> = scored.map_or(vec![], |s| {
            REFERENCE_TAUS.map(|t| crate::metrics::hdr(s, t)).to_vec()
        });
        let at = |tau: f64| hdr.iter().find(|h| h.tau == tau).and_then(|h| h.all);
        let (score, tau) = match self {
            BestBy::Reference => hdr
                .iter()
                .filter_map(|h| Some((h.all?, h.tau)))
                .fold(None, |m: Option<(f64, f64)>, x| match m {
                    Some(m) if m.0 <= x.0 => Some(m),
                    _ => Some(x),
                })
                .map_or((None, None), |(s, t)| (Some(s), Some(t))),
            BestBy::Hdr025 => {
                let s = at(crate::metrics::DEFAULT_TAU);
                (s, s.map(|_| crate::metrics::DEFAULT_TAU))
            }
        };
        let rule = match (self, scored.is_some()) {
            (_, false) => "no validation pairs: the latest epoch",
            (BestBy::Reference, true) => {
                "the lowest of the HDRs at tau 0.01, 0.05, 0.1, 0.25 and 0.5 below every earlier epoch's (the authors' trainer)"
            }
            (BestBy::Hdr025, true) => {
                "the HDR at tau 0.25 at or below every earlier epoch's (a tie goes to the later epoch)"
            }
        };
        crate::train::checkpoint::BestChoice {
            criterion: crate::train::run_dir::value_name(self),
            rule: rule.into(),
            score,
            tau,
            previous: previous.is_finite().then_some(previous),
            hdr,
        }
    }

    /// Whether `score` makes a new best over `best`: strictly lower for the reference (its
    /// first minimum stays), lower or equal for hdr0.25 (a tie goes to the later epoch).
    pub fn improves(self, score: f64, best: f64) -> bool {
        match self {
            BestBy::Reference => score < best,
            BestBy::Hdr025 => score <= best,
        }
    }
}

/// Where tensors live.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DeviceChoice {
    Cpu,
    Cuda,
}

impl DeviceChoice {
    /// As `--device` spells it.
    pub fn name(self) -> &'static str {
        match self {
            DeviceChoice::Cpu => "cpu",
            DeviceChoice::Cuda => "cuda",
        }
    }
}

#[cfg(feature = "train")]
impl DeviceChoice {
    /// The choice a resolved device came from.
    pub fn of(device: tch::Device) -> DeviceChoice {
        if device.is_cuda() {
            DeviceChoice::Cuda
        } else {
            DeviceChoice::Cpu
        }
    }

    /// The libtorch device, or an error saying why CUDA is not usable.
    pub fn resolve(self) -> Result<tch::Device> {
        match self {
            DeviceChoice::Cpu => Ok(tch::Device::Cpu),
            DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(tch::Device::Cuda(0)),
            DeviceChoice::Cuda => bail!(
                "--device cuda: no CUDA device is usable here: either this wrizz is the CPU-only default build (`make build-cuda` builds target/cuda/release/wrizz against a CUDA libtorch), or this machine has no NVIDIA GPU and driver"
            ),
        }
    }
}

/// Everything a run needs. The CLI fills it from flags (`cli::train`); library callers start
/// from `TrainConfig::new` and change fields.
#[derive(Clone, Debug)]
pub struct TrainConfig {
    pub images: PathBuf,
    pub labels: Vec<PathBuf>,
    pub val_labels: Vec<PathBuf>,
    /// Fraction of training images held out for validation when no `val_labels` are given.
    pub val_fraction: f64,
    /// The run directory.
    pub out: PathBuf,
    /// Continue the run in `out` instead of starting one.
    pub resume: bool,
    /// A new run in an `out` that holds a run deletes that run's files first (`--overwrite`);
    /// without it such an `out` is refused.
    pub overwrite: bool,
    pub init: Option<PathBuf>,
    pub loss: LossKind,
    pub margin: f64,
    /// SNOW's clamp c (`--snow-clamp`); the value wrizz has always used, the default margin.
    pub snow_clamp: f64,
    pub mean_teacher: bool,
    pub alpha: f64,
    pub beta: f64,
    /// Epochs R of the consistency ramp-up (`mean_teacher::ramp`), counted from 1.
    pub ramp_epochs: usize,
    pub teacher_norm: TeacherNorm,
    /// torch-ema's warm-up of the EMA decay.
    pub ema_warmup: bool,
    pub best_by: BestBy,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub size: Size,
    /// How images of another size become the network's input (`--resize`): the reference's
    /// skimage resize by default; recorded in the sidecars, which eval and predict follow.
    pub resize: crate::images::Resize,
    pub seed: u64,
    pub device: DeviceChoice,
    pub rebalance: bool,
    pub augment: bool,
    /// fp32 by default, in library runs and `wrizz train` alike, on every device: on the CPU,
    /// bf16 - fp32 fell outside the fp32 seed spread in issue 10's 3-seed comparison
    /// (docs/benchmarks.md), so bf16 is an opt-in.
    pub precision: Precision,
    /// Show progress bars (off in tests and when stderr is not a terminal: indicatif hides them).
    pub progress: bool,
    /// Bytes the image cache may take before training images are streamed instead
    /// (`--cache-budget`); none: `stream::default_budget`.
    pub cache_budget: Option<u64>,
    /// Save `last` (and, without validation pairs, `best`) after every epoch, so a stop or a
    /// crash loses at most an epoch. The scaling study turns it off: it trains dozens of short
    /// models and needs only each one's end (an interrupt still saves where it stopped).
    pub checkpoint_each_epoch: bool,
}

impl Default for TrainConfig {
    /// The paper's defaults, with empty paths.
    fn default() -> TrainConfig {
        TrainConfig {
            images: PathBuf::new(),
            labels: vec![],
            val_labels: vec![],
            val_fraction: 0.1,
            out: PathBuf::new(),
            resume: false,
            overwrite: false,
            init: None,
            loss: LossKind::Rizz,
            margin: 0.5,
            snow_clamp: DEFAULT_SNOW_CLAMP,
            mean_teacher: true,
            alpha: 1.0,
            beta: 10.0,
            ramp_epochs: 10,
            teacher_norm: TeacherNorm::Batch,
            ema_warmup: true,
            best_by: BestBy::Reference,
            epochs: 30,
            batch: 8,
            lr: 1e-3,
            lr_step: 20,
            lr_gamma: 0.1,
            size: Size {
                height: 240,
                width: 424,
            },
            resize: crate::images::Resize::Reference,
            seed: 0,
            device: DeviceChoice::Cpu,
            rebalance: true,
            augment: true,
            precision: Precision::Fp32,
            progress: true,
            cache_budget: None,
            checkpoint_each_epoch: true,
        }
    }
}

impl TrainConfig {
    /// The paper's defaults for everything but the paths.
    pub fn new(images: PathBuf, labels: Vec<PathBuf>, out: PathBuf) -> TrainConfig {
        TrainConfig {
            images,
            labels,
            out,
            ..TrainConfig::default()
        }
    }

    /// Settings no run can start with, as an error naming the flag.
    pub fn check(&self) -> Result<()> {
        self.check_numbers()?;
        if let (true, Some(init)) = (self.resume, &self.init) {
            crate::bail_usage!(
                "--init {} is for a new run: --resume continues from the run's own weights; drop --init (or start a new run with --out)",
                init.display()
            );
        }
        if self.labels.is_empty() {
            crate::bail_usage!(
                "no --labels given: pass label shards, directories of shards or merged label files"
            );
        }
        Ok(())
    }

    /// The numeric settings out of their flags' ranges (`ranges`), as an error naming the flag:
    /// the CLI refuses them when it parses, library callers here.
    pub fn check_numbers(&self) -> Result<()> {
        let whole = [
            ("--epochs", self.epochs),
            ("--batch", self.batch),
            ("--lr-step", self.lr_step),
        ];
        for (flag, n) in whole {
            if let Err(e) = ranges::at_least_one(&n.to_string()) {
                bail!("{flag} {e}");
            }
        }
        type Range = fn(&str) -> Result<f64, String>;
        let numbers: [(&str, f64, Range); 7] = [
            ("--lr", self.lr, ranges::positive),
            ("--lr-gamma", self.lr_gamma, ranges::positive),
            ("--snow-clamp", self.snow_clamp, ranges::positive),
            ("--margin", self.margin, ranges::non_negative),
            ("--alpha", self.alpha, ranges::non_negative),
            ("--beta", self.beta, ranges::non_negative),
            ("--val-fraction", self.val_fraction, ranges::fraction),
        ];
        for (flag, v, range) in numbers {
            if let Err(e) = range(&v.to_string()) {
                bail!("{flag} {e}");
            }
        }
        Ok(())
    }

    /// StepLR: the learning rate of epoch `epoch` (counted from 0), the base rate times gamma for
    /// every `lr_step` epochs done.
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.lr * self.lr_gamma.powi((epoch / self.lr_step.max(1)) as i32)
    }

    /// The sidecar's name for the trained variant.
    pub fn variant(&self) -> &'static str {
        if self.mean_teacher {
            "mean-teacher"
        } else {
            "init"
        }
    }
}

/// Which file `wrizz export-model` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelFormat {
    /// A traced TorchScript module (normalisation included).
    Torchscript,
    /// The authors' state_dict names, in torch.save's format.
    Pth,
    /// The authors' state_dict names, as safetensors.
    Safetensors,
}

impl ModelFormat {
    /// The format a file name implies: `.pt`/`.ts`/`.torchscript`, `.pth`, `.safetensors`.
    pub fn from_extension(path: &std::path::Path) -> Option<ModelFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "pt" | "ts" | "torchscript" => ModelFormat::Torchscript,
            "pth" => ModelFormat::Pth,
            "safetensors" => ModelFormat::Safetensors,
            _ => return None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(feature = "train")]
    #[test]
    fn the_best_choice_records_the_criterion_its_tau_and_every_reference_hdr() {
        use crate::metrics::ScoredPair;
        // d = 0.2, ranked right: wrong at tau 0.25 and 0.5 only. d = 0.03, equal: wrong at 0.01.
        let scored = [
            ScoredPair {
                p_a: 0.3,
                p_b: 0.5,
                t: 1,
            },
            ScoredPair {
                p_a: 0.5,
                p_b: 0.53,
                t: 0,
            },
        ];
        let c = BestBy::Reference.choice(Some(&scored), 0.75);
        assert_eq!(c.criterion, "reference");
        let taus: Vec<f64> = c.hdr.iter().map(|h| h.tau).collect();
        assert_eq!(taus, REFERENCE_TAUS);
        let all: Vec<f64> = c.hdr.iter().map(|h| h.all.unwrap()).collect();
        assert_eq!(all, [0.5, 0.0, 0.0, 0.5, 0.5]);
        // The lowest HDR, at the smallest tau that reaches it; the score is what `score` says.
        assert_eq!((c.score, c.tau), (Some(0.0), Some(0.05)));
        assert_eq!(c.score, Some(BestBy::Reference.score(&scored)));
        assert_eq!(c.previous, Some(0.75));
        let c = BestBy::Hdr025.choice(Some(&scored), f64::INFINITY);
        assert_eq!(c.criterion, "hdr0.25");
        assert_eq!((c.score, c.tau, c.previous), (Some(0.5), Some(0.25), None));
        let none = BestBy::Reference.choice(None, f64::INFINITY);
        assert!(none.hdr.is_empty() && none.score.is_none() && none.rule.contains("latest epoch"));
    }

    #[test]
    fn size_parses_h_x_w() {
        assert_eq!(
            "240x424".parse::<Size>().unwrap(),
            Size {
                height: 240,
                width: 424
            }
        );
        // Every malformed value names the format, not only the side that failed.
        for bad in ["240", "8x8", "64x96x3", "64xabc"] {
            let e = bad.parse::<Size>().unwrap_err();
            assert!(
                e.starts_with("size must be HxW") && e.contains("e.g. 240x424"),
                "{e}"
            );
            assert!(e.contains(&format!("\"{bad}\"")), "{e}");
        }
        assert_eq!(TrainConfig::default().size.to_string(), "240x424");
    }

    #[test]
    fn an_open_range_says_at_least_its_minimum() {
        assert_eq!(ranges::at_least(1u64)("3"), Ok(3));
        assert_eq!(
            ranges::at_least(1u64)("0"),
            Err("must be a whole number of at least 1, got 0".to_string())
        );
        assert!(ranges::at_least(2u64)("-1")
            .unwrap_err()
            .contains("at least 2"));
        assert_eq!(
            ranges::at_least_one("0").unwrap_err(),
            "must be a whole number of at least 1, got 0"
        );
    }

    #[test]
    fn names_are_the_flag_values() {
        use clap::ValueEnum;
        let flag = |v: &dyn Fn() -> Option<clap::builder::PossibleValue>| {
            v().unwrap().get_name().to_string()
        };
        for l in LossKind::value_variants() {
            assert_eq!(l.to_string(), flag(&|| l.to_possible_value()));
            let json = serde_json::to_string(l).unwrap();
            assert_eq!(json, format!("\"{l}\""));
        }
        for p in Precision::value_variants() {
            assert_eq!(p.name(), flag(&|| p.to_possible_value()));
        }
        for d in DeviceChoice::value_variants() {
            assert_eq!(d.name(), flag(&|| d.to_possible_value()));
        }
    }

    #[cfg(feature = "train")]
    #[test]
    fn bf16_on_a_cpu_without_bf16_instructions_is_warned_of_and_nothing_else() {
        use DeviceChoice::{Cpu, Cuda};
        let warning = Precision::Bf16.fallback_warning(Cpu, false).unwrap();
        assert!(warning.contains("Drop --precision bf16"), "{warning}");
        assert_eq!(Precision::Bf16.fallback_warning(Cpu, true), None);
        assert_eq!(Precision::Bf16.fallback_warning(Cuda, false), None);
        assert_eq!(Precision::Fp32.fallback_warning(Cpu, false), None);
    }

    #[cfg(feature = "train")]
    #[test]
    fn a_resolved_device_maps_back_to_its_choice() {
        assert_eq!(DeviceChoice::of(tch::Device::Cpu), DeviceChoice::Cpu);
        assert_eq!(DeviceChoice::of(tch::Device::Cuda(0)), DeviceChoice::Cuda);
    }

    #[test]
    fn best_by_scores_and_compares_as_documented() {
        use crate::metrics::ScoredPair;
        // An equality with d = 0.03 (wrong only at tau 0.01) and an inequality with d = 0.2
        // (wrong at tau 0.25 and 0.5): HDR 0.5, 0, 0, 0.5, 0.5 at the five thresholds.
        let scored = [
            ScoredPair {
                p_a: 0.5,
                p_b: 0.53,
                t: 0,
            },
            ScoredPair {
                p_a: 0.3,
                p_b: 0.5,
                t: 1,
            },
        ];
        assert_eq!(BestBy::Reference.score(&scored), 0.0);
        assert_eq!(BestBy::Hdr025.score(&scored), 0.5);
        assert!(!BestBy::Reference.improves(0.3, 0.3));
        assert!(BestBy::Reference.improves(0.29, 0.3));
        assert!(BestBy::Hdr025.improves(0.3, 0.3));
        assert!(!BestBy::Hdr025.improves(0.31, 0.3));
    }

    #[test]
    fn check_names_the_bad_flag() {
        let mut cfg = TrainConfig::new("i".into(), vec!["l".into()], "o".into());
        assert!(cfg.check().is_ok());
        cfg.val_fraction = 1.0;
        assert!(cfg
            .check()
            .unwrap_err()
            .to_string()
            .contains("--val-fraction"));
        cfg.val_fraction = 0.1;
        cfg.batch = 0;
        assert!(cfg.check().unwrap_err().to_string().contains("--batch"));
        cfg.batch = 1;
        let mut resumed = cfg.clone();
        (resumed.resume, resumed.init) = (true, Some("resnet18.pth".into()));
        assert!(resumed.check().unwrap_err().to_string().contains("--init"));
        for (flag, bad) in [
            ("--lr", -1e-3),
            ("--lr", f64::NAN),
            ("--lr-gamma", 0.0),
            ("--margin", -1.0),
            ("--alpha", f64::NAN),
            ("--beta", -5.0),
        ] {
            let mut c = cfg.clone();
            match flag {
                "--lr" => c.lr = bad,
                "--lr-gamma" => c.lr_gamma = bad,
                "--margin" => c.margin = bad,
                "--alpha" => c.alpha = bad,
                _ => c.beta = bad,
            }
            let err = c.check().unwrap_err().to_string();
            assert!(err.starts_with(flag), "{flag} {bad}: {err}");
        }
        assert_eq!(ranges::positive("1e-3"), Ok(1e-3));
        assert!(ranges::positive("inf").is_err() && ranges::non_negative("-0.1").is_err());
        assert_eq!(ranges::non_negative("0"), Ok(0.0));
        cfg.labels.clear();
        let e = cfg.check().unwrap_err();
        assert!(e.to_string().contains("--labels"));
        // A command line to change: main exits 2 for it.
        assert!(e.is::<crate::UsageError>());
    }

    #[test]
    fn shares_parse_with_their_bounds() {
        assert_eq!(ranges::probability("0"), Ok(0.0));
        assert_eq!(ranges::probability("1"), Ok(1.0));
        for bad in ["-0.01", "1.5", "nan", "x"] {
            assert!(ranges::probability(bad).is_err(), "{bad}");
        }
        assert_eq!(ranges::open_fraction("0.2"), Ok(0.2));
        for bad in ["0", "1", "-0.5", "inf"] {
            assert!(ranges::open_fraction(bad).is_err(), "{bad}");
        }
        assert!(ranges::probability("2")
            .unwrap_err()
            .contains("between 0 and 1"));
    }
}
