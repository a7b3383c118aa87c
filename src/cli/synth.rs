//! `wrizz synth`: procedural outdoor scenes with ground-truth traversability.

use std::path::PathBuf;

/// Arguments of `wrizz synth`.
#[derive(clap::Args, Debug)]
#[command(
    after_help = "Writes DIR/images/scene_NNNN.png; DIR/traversability/scene_NNNN.png, an 8-bit grayscale map of the same size where value/255 is the ground-truth traversability (0 impassable, 255 best); DIR/masks/scene_NNNN.png, an 8-bit grey class mask (value = material); and DIR/tiers.json, their tier map, for `wrizz autolabel --tiers DIR/tiers.json`. With --wayfast, also DIR/path/ and DIR/mu/ (a driven path ahead of the robot and the traversability as traction, at half size) and DIR/index.csv, the WayFAST dataset's layout. DIR must be new or empty: a folder that already holds files is refused, so two scene sets never mix."
)]
pub struct Args {
    /// Output directory.
    #[arg(short = 'o', long = "out", value_name = "DIR")]
    pub out: PathBuf,
    /// Number of scenes (at least 1).
    #[arg(allow_negative_numbers = true, long, default_value_t = 32, value_parser = crate::train::config::ranges::at_least(1u64))]
    pub count: u64,
    /// Scene size, WxH (width first), sides of at least 8.
    #[arg(long, default_value = "424x240", value_name = "WxH", value_parser = parse_wxh)]
    pub size: (u32, u32),
    /// Seed of the scenes: the same seed, count and size give the same files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the WayFAST dataset's layout: DIR/path/ (a driven path ahead of the robot),
    /// DIR/mu/ (the traversability as traction), both at half size, and DIR/index.csv, for
    /// `wrizz autolabel --images DIR --traction DIR/index.csv`.
    #[arg(long)]
    pub wayfast: bool,
}

/// Parses "WxH" (a flag value parser: a bad size is a usage error, as for `train --size`).
pub fn parse_wxh(s: &str) -> Result<(u32, u32), String> {
    let bad = || {
        format!("size must be WxH, width and height of at least 8 each (e.g. 424x240), got \"{s}\"")
    };
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: u32 = w.trim().parse().map_err(|_| bad())?;
    let h: u32 = h.trim().parse().map_err(|_| bad())?;
    if w < 8 || h < 8 {
        return Err(bad());
    }
    Ok((w, h))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let (w, h) = args.size;
    crate::synth::check_out_dir(&args.out)?;
    let images = crate::synth::write_dataset(&args.out, args.count, w, h, args.seed)?;
    println!(
        "wrote {} of {w}x{h} to {} (ground truth in {}, class masks in {}, tier map {})",
        crate::count(args.count as usize, "scene", "scenes"),
        images.display(),
        args.out.join("traversability").display(),
        args.out.join("masks").display(),
        args.out.join(crate::synth::TIER_MAP_FILE).display()
    );
    if args.wayfast {
        let index = crate::synth::write_wayfast(&args.out, args.count)?;
        println!(
            "wrote a WayFAST layout: driven paths in {}, traction in {}, index {}",
            args.out.join("path").display(),
            args.out.join("mu").display(),
            index.display()
        );
    }
    Ok(())
}
