//! `wrizz eval`: HDR tables of checkpoints on labeled pairs.

use std::path::PathBuf;

use super::train::ImagesArgs;
use crate::train::config::{DeviceChoice, Precision};

/// Arguments of `wrizz eval`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Example:\n  wrizz eval --model runs/a runs/b/best.safetensors --images data/images --labels test.labels.json\n\nPrints Table I (HDR, HDR= and HDR≠ at tau 0.25), Table II (HDR at tau 0.1, 0.25, 0.5) and HDR= and HDR≠ at each of those, checkpoints side by side. --json also carries the reference test.py's keys (disagreement(t=0.10), disagreement,eq(t=0.10), disagreement,neq(t=0.10), ...) in each model's object. Skipped labels are left out."
)]
pub struct Args {
    /// Checkpoints (.safetensors), run directories (their best.safetensors), or the authors' model
    /// as a torch.save .pth (run at 240x424).
    #[arg(long, value_name = "CKPT", num_args = 1.., required = true)]
    pub model: Vec<PathBuf>,
    #[command(flatten)]
    pub images: ImagesArgs,
    /// Label shards, directories of shards or merged label files to score against.
    #[arg(long, value_name = "FILE", num_args = 1.., required_unless_present = "tier_map")]
    pub labels: Vec<PathBuf>,
    /// Table IV against class masks instead (`--tiers MAP` and its flags).
    #[command(flatten)]
    pub tiers: super::eval_tiers::TierArgs,
    /// Print JSON instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Where to score: cpu, or cuda (needs a CUDA build of libtorch: make build-cuda).
    #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
    pub device: DeviceChoice,
    /// Inference arithmetic (BatchNorm is folded into the convolutions either way): bf16
    /// runs in channels-last layout, several times faster on AMX CPUs (and slower on CPUs
    /// without bf16 instructions, which a warning names), maps typically within 0.01 of fp32's.
    #[arg(long, value_enum, default_value_t = Precision::Fp32)]
    pub precision: Precision,
    /// How images of another size become the network's input: reference (the authors' skimage
    /// resize) or bilinear [default: the model's, as its sidecar records; the authors' .pth:
    /// reference; a wrizz run from before --resize: bilinear].
    #[arg(long, value_enum)]
    pub resize: Option<crate::images::Resize>,
}

#[cfg(not(feature = "train"))]
pub fn run(_args: Args) -> anyhow::Result<()> {
    anyhow::bail!(super::train::NO_TRAIN_FEATURE)
}

#[cfg(feature = "train")]
pub fn run(args: Args) -> anyhow::Result<()> {
    super::warn_of_bf16_fallback(args.precision, args.device);
    if let Some(tiers) = &args.tiers.tiers {
        return super::eval_tiers::run(&args, tiers);
    }
    let reports = crate::train::infer::eval_checkpoints_in(
        &args.model,
        &args.images.dir()?,
        &args.labels,
        args.device.resolve()?,
        args.precision,
        args.resize,
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&eval_json(&reports)?)?);
    } else {
        print!("{}", crate::metrics::format_tables(&reports));
    }
    Ok(())
}

/// `--json`: `{"models": [{"model", "hdr", and the reference's keys}]}`.
pub fn eval_json(
    reports: &[(String, crate::metrics::HdrReport)],
) -> anyhow::Result<serde_json::Value> {
    let models = reports
        .iter()
        .map(|(name, r)| {
            let mut m = crate::metrics::reference_keys(r);
            m.insert("model".into(), name.clone().into());
            m.insert("hdr".into(), serde_json::to_value(r)?);
            Ok(serde_json::Value::Object(m))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(serde_json::json!({ "models": models }))
}
