//! Procedural outdoor-like scenes with per-pixel ground-truth traversability, for the demo and
//! tests: sky, grass, dirt and concrete paths, water, bushes, trees, poles and rocks under varying
//! light. Pure Rust; each scene depends only on (seed, index, size).
//!
//! On disk (`write_dataset`): `DIR/images/scene_NNNN.png` (RGB) and
//! `DIR/traversability/scene_NNNN.png`, an 8-bit grayscale PNG of the same size whose value v
//! means traversability v / 255 (0 = impassable, 255 = best); `DIR/masks/scene_NNNN.png`, an
//! 8-bit grey class mask (value = the material's position in `MATERIALS`); and `DIR/tiers.json`,
//! the tier map of those masks, so `wrizz autolabel` runs on synth output. `write_wayfast` adds
//! the WayFAST dataset's layout (a driven path, traction along it, an index) for
//! `wrizz autolabel --traction`.

use anyhow::{Context, Result};
use image::{GrayImage, Luma, Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// A surface: its colour and its ground-truth traversability.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    pub name: &'static str,
    pub rgb: [f32; 3],
    pub traversability: f32,
    /// Amplitude of the per-pixel texture noise.
    pub texture: f32,
    /// Its value in the class masks (its position in `MATERIALS`).
    pub class: u8,
    /// Its tier in the synth tier map, by the paper's RUGD scheme: 3 concrete; 2 dirt, grass;
    /// 1 water, bush; 0 the rest.
    pub tier: u8,
}

pub const SKY: Material = Material {
    class: 0,
    tier: 0,
    name: "sky",
    rgb: [120.0, 170.0, 230.0],
    traversability: 0.0,
    texture: 4.0,
};
pub const GRASS: Material = Material {
    class: 1,
    tier: 2,
    name: "grass",
    rgb: [70.0, 140.0, 50.0],
    traversability: 0.55,
    texture: 30.0,
};
pub const BUSH: Material = Material {
    class: 2,
    tier: 1,
    name: "bush",
    rgb: [35.0, 80.0, 30.0],
    traversability: 0.3,
    texture: 25.0,
};
pub const DIRT: Material = Material {
    class: 3,
    tier: 2,
    name: "dirt",
    rgb: [150.0, 110.0, 70.0],
    traversability: 0.8,
    texture: 22.0,
};
pub const CONCRETE: Material = Material {
    class: 4,
    tier: 3,
    name: "concrete",
    rgb: [185.0, 185.0, 180.0],
    traversability: 1.0,
    texture: 10.0,
};
pub const WATER: Material = Material {
    class: 5,
    tier: 1,
    name: "water",
    rgb: [40.0, 80.0, 150.0],
    traversability: 0.05,
    texture: 8.0,
};
pub const ROCK: Material = Material {
    class: 6,
    tier: 0,
    name: "rock",
    rgb: [105.0, 100.0, 95.0],
    traversability: 0.15,
    texture: 18.0,
};
pub const TRUNK: Material = Material {
    class: 7,
    tier: 0,
    name: "trunk",
    rgb: [80.0, 55.0, 35.0],
    traversability: 0.0,
    texture: 12.0,
};
pub const CANOPY: Material = Material {
    class: 8,
    tier: 0,
    name: "canopy",
    rgb: [30.0, 100.0, 40.0],
    traversability: 0.0,
    texture: 35.0,
};
pub const POLE: Material = Material {
    class: 9,
    tier: 0,
    name: "pole",
    rgb: [60.0, 60.0, 65.0],
    traversability: 0.0,
    texture: 5.0,
};

/// Every material, in class order.
pub const MATERIALS: [Material; 10] = [
    SKY, GRASS, BUSH, DIRT, CONCRETE, WATER, ROCK, TRUNK, CANOPY, POLE,
];

/// One scene: the picture, its traversability map (v / 255) and its class mask (value =
/// material class).
pub struct Scene {
    pub image: RgbImage,
    pub traversability: GrayImage,
    pub classes: GrayImage,
}

/// Material index per pixel while painting; colours are resolved at the end.
struct Canvas {
    w: u32,
    h: u32,
    cells: Vec<(Material, f32)>, // material and a shading factor
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, m: Material, shade: f32) {
        if x >= 0 && y >= 0 && (x as u32) < self.w && (y as u32) < self.h {
            self.cells[(y as u32 * self.w + x as u32) as usize] = (m, shade);
        }
    }
    fn ellipse(&mut self, cx: f32, cy: f32, rx: f32, ry: f32, m: Material) {
        let (x0, x1) = ((cx - rx).floor() as i64, (cx + rx).ceil() as i64);
        let (y0, y1) = ((cy - ry).floor() as i64, (cy + ry).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let dx = (x as f32 + 0.5 - cx) / rx.max(0.5);
                let dy = (y as f32 + 0.5 - cy) / ry.max(0.5);
                let r2 = dx * dx + dy * dy;
                if r2 <= 1.0 {
                    // Lit from the upper left.
                    let shade = 1.0 - 0.25 * (dx + dy).clamp(-1.0, 1.0);
                    self.set(x, y, m, shade);
                }
            }
        }
    }
    fn rect(&mut self, x0: f32, y0: f32, x1: f32, y1: f32, m: Material) {
        for y in y0.floor() as i64..y1.ceil() as i64 {
            for x in x0.floor() as i64..x1.ceil() as i64 {
                self.set(x, y, m, 1.0);
            }
        }
    }
}

/// Cheap deterministic per-pixel noise in [-1, 1].
fn hash_noise(x: u32, y: u32, salt: u64) -> f32 {
    let mut z = (x as u64) << 32 ^ (y as u64) ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

/// Renders scene `index` of the set made with `seed`.
pub fn render(width: u32, height: u32, seed: u64, index: u64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ index.wrapping_mul(0x2545_F491_4F6C_DD1D));
    let (w, h) = (width.max(8), height.max(8));
    let (wf, hf) = (w as f32, h as f32);
    let horizon = hf * rng.random_range(0.3..0.5);
    let mut c = Canvas {
        w,
        h,
        cells: vec![(GRASS, 1.0); (w * h) as usize],
    };
    // Sky above the horizon, brighter towards it.
    for y in 0..horizon.ceil() as i64 {
        for x in 0..w as i64 {
            c.set(x, y, SKY, 0.8 + 0.3 * (y as f32 / horizon));
        }
    }
    // Depth factor of a ground row: 0 at the horizon, 1 at the bottom.
    let depth = |y: f32| ((y - horizon) / (hf - horizon)).clamp(0.0, 1.0);
    // Bushes: dark patches on the grass.
    for _ in 0..rng.random_range(0..4) {
        let y = rng.random_range(horizon + 2.0..hf);
        let s = depth(y).max(0.1);
        c.ellipse(
            rng.random_range(0.0..wf),
            y,
            wf * 0.12 * s,
            hf * 0.05 * s,
            BUSH,
        );
    }
    // One or two paths running from the bottom edge towards the horizon.
    for _ in 0..rng.random_range(1..=2) {
        let m = if rng.random_bool(0.5) { DIRT } else { CONCRETE };
        let bottom_x = rng.random_range(0.15..0.85) * wf;
        let far_x = rng.random_range(0.3..0.7) * wf;
        let bottom_w = rng.random_range(0.18..0.45) * wf;
        let bend = rng.random_range(-0.15..0.15) * wf;
        for y in horizon.ceil() as i64..h as i64 {
            let s = depth(y as f32);
            let centre = far_x + (bottom_x - far_x) * s + bend * (std::f32::consts::PI * s).sin();
            let half = 0.5 * bottom_w * (0.06 + 0.94 * s);
            for x in (centre - half).floor() as i64..(centre + half).ceil() as i64 {
                c.set(x, y, m, 1.0);
            }
        }
    }
    // Maybe a pond.
    if rng.random_bool(0.5) {
        let y = rng.random_range(horizon + 0.2 * (hf - horizon)..hf * 0.95);
        let s = depth(y);
        c.ellipse(
            rng.random_range(0.1..0.9) * wf,
            y,
            wf * 0.2 * s + 2.0,
            hf * 0.06 * s + 1.0,
            WATER,
        );
    }
    // Rocks.
    for _ in 0..rng.random_range(0..5) {
        let y = rng.random_range(horizon + 2.0..hf);
        let s = depth(y).max(0.1);
        c.ellipse(
            rng.random_range(0.0..wf),
            y,
            wf * 0.04 * s + 1.0,
            hf * 0.035 * s + 1.0,
            ROCK,
        );
    }
    // Poles and trees stand on the ground; paint far ones first so near ones cover them.
    let mut objects: Vec<(f32, bool, f32)> = (0..rng.random_range(0..6))
        .map(|_| {
            (
                rng.random_range(horizon + 1.0..hf),
                rng.random_bool(0.3),
                rng.random_range(0.0..wf),
            )
        })
        .collect();
    objects.sort_by(|a, b| a.0.total_cmp(&b.0));
    for (base, is_pole, x) in objects {
        let s = depth(base).max(0.15);
        if is_pole {
            let half = (wf * 0.006 * s).max(0.6);
            c.rect(x - half, base - hf * 0.6 * s, x + half, base, POLE);
        } else {
            let trunk_h = hf * 0.25 * s;
            let half = (wf * 0.012 * s).max(0.7);
            c.rect(x - half, base - trunk_h, x + half, base, TRUNK);
            let r = wf * 0.07 * s + 1.5;
            c.ellipse(x, base - trunk_h - 0.6 * r, r, r * 1.1, CANOPY);
        }
    }
    // Light: overall brightness, a colour tint and a left-right gradient.
    let brightness = rng.random_range(0.6..1.3f32);
    let tint: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.9..1.1f32));
    let gradient = rng.random_range(-0.2..0.2f32);
    let salt: u64 = rng.random();
    let mut image = RgbImage::new(w, h);
    let mut trav = GrayImage::new(w, h);
    let mut classes = GrayImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let (m, shade) = c.cells[(y * w + x) as usize];
            let light = brightness * shade * (1.0 + gradient * (x as f32 / wf - 0.5));
            let n = hash_noise(x, y, salt) * m.texture;
            let px: [u8; 3] =
                std::array::from_fn(|k| ((m.rgb[k] + n) * light * tint[k]).clamp(0.0, 255.0) as u8);
            image.put_pixel(x, y, Rgb(px));
            trav.put_pixel(x, y, Luma([(m.traversability * 255.0).round() as u8]));
            classes.put_pixel(x, y, Luma([m.class]));
        }
    }
    Scene {
        image,
        traversability: trav,
        classes,
    }
}

/// Image file name of scene `index`.
pub fn scene_name(index: u64) -> String {
    format!("scene_{index:04}.png")
}

/// The index in a name `scene_name` gives; None for any other name.
fn scene_index(name: &str) -> Option<u64> {
    let digits = name.strip_prefix("scene_")?.strip_suffix(".png")?;
    digits
        .bytes()
        .all(|b| b.is_ascii_digit())
        .then(|| digits.parse().ok())
        .flatten()
}

/// Writes `count` scenes under `dir` (see the module docs for the layout) and returns the image
/// directory. Each PNG is written to a temporary file and renamed into place.
pub fn write_dataset(
    dir: &Path,
    count: u64,
    width: u32,
    height: u32,
    seed: u64,
) -> Result<PathBuf> {
    use rayon::prelude::*;
    let images = dir.join("images");
    let gts = dir.join("traversability");
    let masks = dir.join("masks");
    for d in [&images, &gts, &masks] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    (0..count).into_par_iter().try_for_each(|i| -> Result<()> {
        let scene = render(width, height, seed, i);
        let name = scene_name(i);
        save_png_atomic(&images.join(&name), |p| scene.image.save(p))?;
        save_png_atomic(&gts.join(&name), |p| scene.traversability.save(p))?;
        save_png_atomic(&masks.join(&name), |p| scene.classes.save(p))?;
        Ok(())
    })?;
    // A set written here before with more scenes (the demo run again with fewer) would leave
    // its later scenes among these: the folder holds exactly this set afterwards.
    for d in [&images, &gts, &masks] {
        for entry in std::fs::read_dir(d).with_context(|| format!("listing {}", d.display()))? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if scene_index(&name).is_some_and(|i| i >= count) {
                std::fs::remove_file(entry.path()).with_context(|| {
                    format!("removing the old scene {}", entry.path().display())
                })?;
            }
        }
    }
    let mut map = serde_json::to_vec_pretty(&tier_map()).context("serializing the tier map")?;
    map.push(b'\n');
    crate::fsio::write_atomic(&dir.join(TIER_MAP_FILE), &map)?;
    Ok(images)
}

/// Whether `wrizz synth` may write a scene set into `dir`: a folder that does not exist yet or
/// is empty. A folder that holds anything is refused, naming a few of its entries: writing a
/// set of another count, size or seed there would leave old scenes among the new ones and
/// replace the tier map. (`write_dataset` itself overwrites, and removes scenes past its count; the demo and tests
/// rely on that.)
pub fn check_out_dir(dir: &Path) -> Result<()> {
    crate::fsio::check_out_folder(dir, "-o", "a new folder for the scenes")?;
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("cannot list {}", dir.display())),
    };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| {
            let mut n = e.file_name().to_string_lossy().into_owned();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                n.push('/');
            }
            n
        })
        .collect();
    if names.is_empty() {
        return Ok(());
    }
    names.sort();
    let shown = names.len().min(4);
    let more = match names.len() - shown {
        0 => String::new(),
        n => format!(" and {n} more"),
    };
    // The tier map is written last: scene folders without it are a run that was cut off (a
    // full disk, a kill), which the user may not know is there.
    let cut_off = names.iter().any(|n| n == "images/") && !names.iter().any(|n| n == TIER_MAP_FILE);
    anyhow::bail!(
        "{} already holds files ({}{more}){}; new scenes would mix with them. Give -o a new or \
         empty folder, or remove {} first",
        dir.display(),
        names[..shown].join(", "),
        if cut_off {
            format!(", but no {TIER_MAP_FILE}: a synth run there was cut off before it finished")
        } else {
            String::new()
        },
        dir.display()
    )
}

/// File name of the tier map `write_dataset` writes beside images/.
pub const TIER_MAP_FILE: &str = "tiers.json";

/// The tier map of the class masks: index encoding, one class per material.
pub fn tier_map() -> crate::tiers::TierMapFile {
    use crate::tiers::{ClassSpec, Encoding, TierMapFile, TIERS_KIND, TIERS_SCHEMA};
    TierMapFile {
        schema: TIERS_SCHEMA,
        kind: TIERS_KIND.to_string(),
        name: "synth".to_string(),
        description: Some(
            "wrizz synth class masks (8-bit grey, value = material); tiers by the paper's RUGD scheme"
                .to_string(),
        ),
        encoding: Encoding::Index,
        tiers: 4,
        classes: MATERIALS
            .iter()
            .map(|m| ClassSpec {
                name: m.name.to_string(),
                rgb: None,
                index: Some(m.class),
                tier: Some(m.tier),
                rank: None,
                ignore: false,
            })
            .collect(),
    }
}

/// The index `write_wayfast` writes.
pub const WAYFAST_INDEX_FILE: &str = "index.csv";

/// The driven path of a `w` x `h` WayFAST-style map: a trapezoid ahead of the robot, centred,
/// 40% of the width on the bottom row and 10% on the row 60% of the way down, its top. It is the same in
/// every scene and crosses whatever lies there: a robot that drove it, obstacles included.
pub fn driven_path(w: u32, h: u32, x: u32, y: u32) -> bool {
    let (w, h, x, y) = (w as f64, h as f64, x as f64, y as f64);
    let top = 0.6 * h;
    if y < top {
        return false;
    }
    let along = ((y - top) / (h - 1.0 - top).max(1.0)).clamp(0.0, 1.0);
    let half = (0.05 + 0.15 * along) * w;
    (x + 0.5 - w / 2.0).abs() <= half
}

/// WayFAST's layout over the scenes `write_dataset` wrote in `dir`: `DIR/path/scene_NNNN.png`
/// (255 on `driven_path`, else 0) and `DIR/mu/scene_NNNN.png` (the traversability map as
/// traction: the mean of each 2x2 block), both at half size as network-size label images are,
/// and `DIR/index.csv` naming each scene's colour frame, path and traction images. The depth and
/// ν columns are left empty: wrizz reads neither. Returns the index.
pub fn write_wayfast(dir: &Path, count: u64) -> Result<PathBuf> {
    use rayon::prelude::*;
    let (paths, mus) = (dir.join("path"), dir.join("mu"));
    for d in [&paths, &mus] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    (0..count).into_par_iter().try_for_each(|i| -> Result<()> {
        let name = scene_name(i);
        let gt = image::open(dir.join("traversability").join(&name))
            .with_context(|| format!("reading the scene's traversability {name}"))?
            .into_luma8();
        let (w, h) = ((gt.width() / 2).max(1), (gt.height() / 2).max(1));
        let path = GrayImage::from_fn(w, h, |x, y| Luma([255 * driven_path(w, h, x, y) as u8]));
        let mu = GrayImage::from_fn(w, h, |x, y| {
            let at = |dx: u32, dy: u32| {
                let (sx, sy) = (
                    (2 * x + dx).min(gt.width() - 1),
                    (2 * y + dy).min(gt.height() - 1),
                );
                gt.get_pixel(sx, sy)[0] as u32
            };
            Luma([((at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1) + 2) / 4) as u8])
        });
        save_png_atomic(&paths.join(&name), |p| path.save(p))?;
        save_png_atomic(&mus.join(&name), |p| mu.save(p))
    })?;
    let mut index = String::from("image,depth,path,mu,nu\n");
    for i in 0..count {
        let name = scene_name(i);
        index += &format!("images/{name},,path/{name},mu/{name},\n");
    }
    let file = dir.join(WAYFAST_INDEX_FILE);
    crate::fsio::write_atomic(&file, index.as_bytes())?;
    Ok(file)
}

fn save_png_atomic(path: &Path, save: impl FnOnce(&Path) -> image::ImageResult<()>) -> Result<()> {
    crate::fsio::write_atomic_with(path, |tmp| {
        save(tmp).with_context(|| format!("writing {}", tmp.display()))
    })
}

/// Reads a traversability map written by `write_dataset` as values in [0, 1].
pub fn load_traversability(path: &Path) -> Result<(u32, u32, Vec<f32>)> {
    let img = image::open(path)
        .with_context(|| format!("reading traversability map {}", path.display()))?
        .into_luma8();
    let (w, h) = img.dimensions();
    Ok((
        w,
        h,
        img.into_raw()
            .into_iter()
            .map(|v| v as f32 / 255.0)
            .collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wayfast_layout_is_a_path_ahead_and_the_traversability_as_traction() {
        // By hand at 20x10: the path starts at row 6 (0.6 h); there it is 10% of the width
        // each side of the centre (x + 0.5 within 1 of 10: columns 9 and 10), and on the
        // bottom row 0.2 w = 4 (columns 6 to 13).
        let on = |y| {
            (0..20)
                .filter(|&x| driven_path(20, 10, x, y))
                .collect::<Vec<u32>>()
        };
        assert!(on(5).is_empty());
        assert_eq!(on(6), [9, 10]);
        assert_eq!(on(9), (6..14).collect::<Vec<_>>());

        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), 2, 40, 24, 3).unwrap();
        let index = write_wayfast(dir.path(), 2).unwrap();
        let rows = crate::traction::read_index(&index).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            (
                rows[1].image.as_str(),
                rows[1].path.as_str(),
                rows[1].traction.as_str()
            ),
            (
                "images/scene_0001.png",
                "path/scene_0001.png",
                "mu/scene_0001.png"
            )
        );
        let gt = image::open(dir.path().join("traversability/scene_0001.png"))
            .unwrap()
            .into_luma8();
        let mu = image::open(dir.path().join("mu/scene_0001.png"))
            .unwrap()
            .into_luma8();
        let path = image::open(dir.path().join("path/scene_0001.png"))
            .unwrap()
            .into_luma8();
        assert_eq!((mu.dimensions(), path.dimensions()), ((20, 12), (20, 12)));
        let block: u32 = [(6, 8), (7, 8), (6, 9), (7, 9)]
            .iter()
            .map(|&(x, y)| gt.get_pixel(x, y)[0] as u32)
            .sum();
        assert_eq!(mu.get_pixel(3, 4)[0] as u32, (block + 2) / 4);
        assert_eq!(path.get_pixel(10, 11)[0], 255);
        assert_eq!(path.get_pixel(0, 11)[0], 0);
    }

    #[test]
    fn scenes_are_deterministic_and_seed_dependent() {
        let a = render(64, 40, 7, 3);
        let b = render(64, 40, 7, 3);
        assert_eq!(a.image.as_raw(), b.image.as_raw());
        assert_eq!(a.traversability.as_raw(), b.traversability.as_raw());
        let c = render(64, 40, 8, 3);
        assert_ne!(a.image.as_raw(), c.image.as_raw());
        let d = render(64, 40, 7, 4);
        assert_ne!(a.image.as_raw(), d.image.as_raw());
    }

    #[test]
    fn ground_truth_is_sane() {
        for i in 0..8 {
            let s = render(80, 48, 1, i);
            assert_eq!(s.image.dimensions(), (80, 48));
            assert_eq!(s.traversability.dimensions(), (80, 48));
            // The top row is sky (or a canopy): impassable.
            assert!((0..80).all(|x| s.traversability.get_pixel(x, 0)[0] == 0));
            // Every value is one of the materials' levels.
            let levels: Vec<u8> = [
                SKY, GRASS, BUSH, DIRT, CONCRETE, WATER, ROCK, TRUNK, CANOPY, POLE,
            ]
            .iter()
            .map(|m| (m.traversability * 255.0).round() as u8)
            .collect();
            assert!(s.traversability.pixels().all(|p| levels.contains(&p[0])));
            // Every scene has a path reaching the bottom row, which is the most traversable.
            let bottom_max = (0..80)
                .map(|x| s.traversability.get_pixel(x, 47)[0])
                .max()
                .unwrap();
            assert!(bottom_max >= 204, "scene {i}: bottom row max {bottom_max}");
        }
    }

    #[test]
    fn class_masks_match_the_materials_and_their_tiers() {
        for (i, m) in MATERIALS.iter().enumerate() {
            assert_eq!(m.class as usize, i, "{}", m.name);
        }
        let map = crate::tiers::TierMap::from_file(tier_map()).unwrap();
        for i in 0..6 {
            let s = render(60, 40, 2, i);
            for (c, t) in s.classes.pixels().zip(s.traversability.pixels()) {
                let m = MATERIALS[c[0] as usize];
                // The class names the material the traversability came from.
                assert_eq!(t[0], (m.traversability * 255.0).round() as u8);
                assert_eq!(map.tier(c[0]), Some(m.tier));
            }
        }
        let tier = |name: &str| MATERIALS.iter().find(|m| m.name == name).unwrap().tier;
        assert_eq!(
            [
                tier("concrete"),
                tier("dirt"),
                tier("grass"),
                tier("water"),
                tier("bush"),
                tier("sky")
            ],
            [3, 2, 2, 1, 1, 0]
        );
    }

    #[test]
    fn only_a_new_or_empty_folder_takes_a_scene_set() {
        let dir = tempfile::tempdir().unwrap();
        check_out_dir(&dir.path().join("new")).unwrap();
        check_out_dir(dir.path()).unwrap();
        write_dataset(dir.path(), 1, 16, 8, 0).unwrap();
        let e = check_out_dir(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("already holds files (images/, masks/, tiers.json, traversability/)")
                && e.contains("new or empty folder")
                && !e.contains("cut off"),
            "{e}"
        );
        let file = dir.path().join("tiers.json");
        let e = check_out_dir(&file).unwrap_err().to_string();
        assert!(e.contains("is a file, not a folder"), "{e}");
        // Scenes without the tier map, which is written last: a run cut off.
        std::fs::remove_file(&file).unwrap();
        let e = check_out_dir(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("but no tiers.json: a synth run there was cut off"),
            "{e}"
        );
    }

    #[test]
    fn a_smaller_set_written_over_a_larger_one_leaves_no_old_scene() {
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path(), 4, 16, 8, 0).unwrap();
        std::fs::write(dir.path().join("images/notes.txt"), "mine").unwrap();
        let images = write_dataset(dir.path(), 2, 16, 8, 1).unwrap();
        let found = crate::images::find_images(&images).unwrap();
        assert_eq!(found, vec!["scene_0000.png", "scene_0001.png"]);
        for sub in ["traversability", "masks"] {
            assert!(
                !dir.path().join(sub).join("scene_0002.png").exists(),
                "{sub}"
            );
        }
        // Only scenes go: anything else in the folder stays.
        assert!(dir.path().join("images/notes.txt").exists());
        assert_eq!(scene_index("scene_0012.png"), Some(12));
        assert_eq!(scene_index("scene_12a.png"), None);
    }

    #[test]
    fn dataset_is_written_with_matching_maps() {
        let dir = tempfile::tempdir().unwrap();
        let images = write_dataset(dir.path(), 3, 40, 24, 5).unwrap();
        let found = crate::images::find_images(&images).unwrap();
        assert_eq!(
            found,
            vec!["scene_0000.png", "scene_0001.png", "scene_0002.png"]
        );
        let (w, h, gt) =
            load_traversability(&dir.path().join("traversability/scene_0001.png")).unwrap();
        assert_eq!((w, h), (40, 24));
        let expected = render(40, 24, 5, 1);
        assert_eq!(
            gt[0],
            expected.traversability.get_pixel(0, 0)[0] as f32 / 255.0
        );
        // The class mask and the tier map written beside them describe the same scene.
        let map = crate::tiers::TierMap::load(&dir.path().join(TIER_MAP_FILE)).unwrap();
        let mask =
            crate::tiers::mask::read_mask(&map, &dir.path().join("masks/scene_0001.png")).unwrap();
        assert_eq!(mask.classes, expected.classes.as_raw().clone());
        // No temporary files are left behind.
        assert!(std::fs::read_dir(&images).unwrap().all(|e| !e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .contains("tmp")));
    }
}
