//! `wrizz eval --tiers MAP`: Table IV (mIoU, fw-mIoU, mAcc, fw-mAcc over traversability tiers)
//! of W-RIZZ and segmentation models against class masks. The flags live here; `eval` flattens
//! them in and hands over when `--tiers` is given.

use std::path::PathBuf;

/// The flags of `wrizz eval --tiers`.
#[derive(clap::Args, Debug)]
pub struct TierArgs {
    // Not the id "tiers", which is also the name of the flattened field in `eval`. The help
    // names the built-in maps from their list, as `train --tiers` does.
    #[arg(
        long = "tiers",
        id = "tier_map",
        value_name = "MAP",
        conflicts_with = "labels",
        help = format!(
            "{}. Needs --masks; W-RIZZ models need --train-images and --train-masks for their cutoffs",
            super::train::tiers_help(
                "Score tiers against class masks instead of HDR on labels (Table IV): a tier map"
            )
        )
    )]
    pub tiers: Option<PathBuf>,
    // Each also conflicts with --labels: clap drops a `requires` whose target conflicts with an
    // argument given, so `--labels L --save-maps D` passed and ignored the maps.
    /// With --tiers: the masks of the test images (--images).
    #[arg(
        long,
        value_name = "DIR",
        requires = "tier_map",
        conflicts_with = "labels"
    )]
    pub masks: Option<PathBuf>,
    /// With --tiers: training images, where W-RIZZ models' score cutoffs between tiers come from.
    #[arg(
        long,
        value_name = "DIR",
        requires = "tier_map",
        requires = "train_masks",
        conflicts_with = "labels"
    )]
    pub train_images: Option<PathBuf>,
    /// With --tiers: the masks of --train-images.
    #[arg(
        long,
        value_name = "DIR",
        requires = "train_images",
        conflicts_with = "labels"
    )]
    pub train_masks: Option<PathBuf>,
    /// With --tiers: write each model's predicted tiers as DIR/<model name>/<image stem>.png
    /// (8-bit grey at the mask's resolution: value = tier, 255 = ignored pixel).
    #[arg(
        long,
        value_name = "DIR",
        requires = "tier_map",
        conflicts_with = "labels"
    )]
    pub save_maps: Option<PathBuf>,
}

#[cfg(feature = "train")]
pub fn run(args: &super::eval::Args, tiers: &std::path::Path) -> anyhow::Result<()> {
    use crate::train::tier_eval::{self, MaskedImages, TierEval};
    let t = &args.tiers;
    let map = crate::tiers::TierMap::open(tiers)?;
    let Some(masks) = &t.masks else {
        anyhow::bail!("--tiers needs --masks DIR: the masks of the test images");
    };
    let train = match (&t.train_images, &t.train_masks) {
        (Some(images), Some(masks)) => Some(MaskedImages {
            images: images.clone(),
            masks: masks.clone(),
        }),
        _ => None,
    };
    let eval = TierEval {
        map: &map,
        train,
        test: MaskedImages {
            images: args.images.dir()?,
            masks: masks.clone(),
        },
        save_maps: t.save_maps.clone(),
        device: args.device.resolve()?,
        precision: args.precision,
        resize: args.resize,
    };
    let say = |line: String| {
        if args.json {
            eprintln!("{line}");
        } else {
            println!("{line}");
        }
    };
    let rows = tier_eval::evaluate(&args.model, &eval, &say)?;
    if args.json {
        let json = serde_json::json!({ "tiers": map.name, "models": rows });
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{}", table(&rows, &map.name));
    }
    Ok(())
}

/// Table IV as text, with the footnote on the tiers each mean runs over.
#[cfg(feature = "train")]
pub fn table(rows: &[crate::train::tier_eval::ModelTiers], map: &str) -> String {
    use std::fmt::Write;
    let width = rows.iter().map(|r| r.model.len()).max().unwrap_or(5).max(5);
    let num = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let images = rows.first().map_or(0, |r| r.test_images);
    let mut out = format!("Table IV: tiers of map {map} on {images} test images\n");
    let _ = writeln!(
        out,
        "{:width$}  {:7}  {:>6}  {:>7}  {:>6}  {:>7}",
        "model", "kind", "mIoU", "fw-mIoU", "mAcc", "fw-mAcc"
    );
    for r in rows {
        let m = &r.metrics;
        let kind = serde_json::to_value(r.kind).expect("a kind serialises");
        let _ = writeln!(
            out,
            "{:width$}  {:7}  {:>6}  {:>7}  {:>6}  {:>7}",
            r.model,
            kind.as_str().unwrap_or("?"),
            num(m.miou),
            num(m.fw_miou),
            num(m.macc),
            num(m.fw_macc)
        );
    }
    let list = |tiers: Vec<u8>| {
        let v: Vec<String> = tiers.iter().map(u8::to_string).collect();
        if v.is_empty() {
            "none".to_string()
        } else {
            v.join(", ")
        }
    };
    let sets: Vec<(String, String)> = rows
        .iter()
        .map(|r| {
            let t = &r.metrics.per_tier;
            let iou = t.iter().filter(|(_, s)| s.iou.is_some()).map(|(k, _)| *k);
            let acc = t.iter().filter(|(_, s)| s.acc.is_some()).map(|(k, _)| *k);
            (list(iou.collect()), list(acc.collect()))
        })
        .collect();
    let note = |(iou, acc): &(String, String)| {
        format!("mIoU over tiers {iou} (in the test ground truth or the predictions), mAcc over tiers {acc} (in the ground truth)")
    };
    out.push_str(
        "Means run over the tiers that occur in the test ground truth or the predictions; ",
    );
    out.push_str("fw- means weight each tier by its share of ground-truth pixels; ignored pixels count nowhere.\n");
    if sets.windows(2).all(|w| w[0] == w[1]) {
        if let Some(s) = sets.first() {
            let _ = writeln!(out, "  {}", note(s));
        }
    } else {
        for (r, s) in rows.iter().zip(&sets) {
            let _ = writeln!(out, "  {}: {}", r.model, note(s));
        }
    }
    out
}
