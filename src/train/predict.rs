//! Heatmaps: a traversability map as a warm-is-good colour image, and an overlay on the photo.

use anyhow::{Context, Result};
use image::{GrayImage, Luma, Rgb, RgbImage};
use std::path::{Path, PathBuf};
use tch::Device;

use super::checkpoint::Loaded;
use super::data::{ImageCache, Size};
use super::fold::FoldedNet;
use super::infer;
use super::model::Precision;

/// Colour for traversability v in [0, 1]: dark blue (impassable) through cyan, green and yellow
/// to red (most traversable), like the paper's figures.
pub fn colour(v: f32) -> Rgb<u8> {
    const STOPS: [(f32, [f32; 3]); 6] = [
        (0.0, [20.0, 10.0, 90.0]),
        (0.2, [30.0, 80.0, 220.0]),
        (0.4, [40.0, 200.0, 220.0]),
        (0.6, [120.0, 220.0, 60.0]),
        (0.8, [250.0, 200.0, 30.0]),
        (1.0, [220.0, 30.0, 20.0]),
    ];
    let v = if v.is_finite() {
        v.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let k = STOPS
        .iter()
        .position(|s| s.0 >= v)
        .unwrap_or(STOPS.len() - 1)
        .max(1);
    let (v0, c0) = STOPS[k - 1];
    let (v1, c1) = STOPS[k];
    let f = (v - v0) / (v1 - v0);
    Rgb(std::array::from_fn(|i| {
        (c0[i] + f * (c1[i] - c0[i])).round() as u8
    }))
}

/// A map of `width` x `height` values (row-major) as a heatmap.
pub fn heatmap(map: &[f32], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| colour(map[(y * width + x) as usize]))
}

/// Half photo, half heatmap.
pub fn overlay(photo: &RgbImage, heat: &RgbImage) -> RgbImage {
    RgbImage::from_fn(photo.width(), photo.height(), |x, y| {
        let (p, h) = (photo.get_pixel(x, y), heat.get_pixel(x, y));
        Rgb(std::array::from_fn(|i| {
            ((p[i] as u16 + h[i] as u16) / 2) as u8
        }))
    })
}

/// What `predict_images` wrote for one image.
pub struct Written {
    pub source: PathBuf,
    pub heatmap: PathBuf,
    pub overlay: PathBuf,
    pub map: PathBuf,
}

/// Which files `predict_images_as` writes per image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outputs {
    /// `<stem>.heatmap.png`, `<stem>.overlay.png`, `<stem>.trav.png`.
    pub png: bool,
    /// `<stem>.npy`: the float32 map at network resolution, H x W, row-major.
    pub npy: bool,
}

/// What `predict_images_as` wrote for one image.
pub struct WrittenAs {
    pub source: PathBuf,
    pub png: Option<Written>,
    pub npy: Option<PathBuf>,
}

/// An image to predict, and the name its outputs get in the output folder (before
/// `.heatmap.png`, `.npy`, ...): its path below the folder it was found in, without the
/// extension (`a/x` for `coll/a/x.png` found in `coll`), or its stem for an image given as a file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Input {
    pub source: PathBuf,
    pub name: String,
}

impl Input {
    /// An image given as a file: its outputs are named after its stem.
    pub fn file(source: &Path) -> Input {
        Input {
            source: source.to_path_buf(),
            name: source
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned(),
        }
    }

    /// The output at `out_dir` of this image with `suffix` (".heatmap.png").
    fn output(&self, out_dir: &Path, suffix: &str) -> PathBuf {
        crate::images::resolve(out_dir, &format!("{}{suffix}", self.name))
    }
}

/// The images of `paths` (files, and folders searched for images), each named for its outputs
/// (`Input`); an error for a path that is neither, for no images at all, or when two images
/// would write the same outputs (`x.png` and `x.PNG`, or `x.png` in two folders given apart),
/// naming them, before anything is written. A file listed twice counts once. An earlier run's
/// maps in `out_dir` are left out where a searched folder holds it (`-o` inside the input
/// folder, or the folder itself): predicting on them would nest maps of maps run after run.
/// Returns the images, and how many earlier maps were left out.
pub fn inputs(paths: &[PathBuf], out_dir: &Path) -> Result<(Vec<Input>, usize)> {
    let mut found = Vec::new();
    let mut earlier_maps = 0;
    for p in paths {
        if p.is_dir() {
            let outputs_below = folder_below(p, out_dir);
            for rel in crate::images::find_images(p)? {
                if outputs_below
                    .as_deref()
                    .is_some_and(|o| is_output_in(&rel, o))
                {
                    earlier_maps += 1;
                    continue;
                }
                found.push(Input {
                    source: crate::images::resolve(p, &rel),
                    name: output_name(&rel).to_string(),
                });
            }
        } else if p.is_file() || crate::images::is_image_path(p) {
            // A missing image file is skipped and reported like a corrupt one, so one typo
            // among many paths costs only its own map; a missing folder stops the run.
            found.push(Input::file(p));
        } else {
            anyhow::bail!("{}: no such image or directory", p.display());
        }
    }
    if found.is_empty() && earlier_maps > 0 {
        anyhow::bail!(
            "no images found in the given paths, only {} named as predict's maps (*{}) in the output folder {}, which are left out as earlier maps; rename them, or give -o another folder",
            crate::count(earlier_maps, "file", "files"),
            MAP_SUFFIXES.join(", *"),
            out_dir.display()
        );
    }
    if found.is_empty() {
        anyhow::bail!("no images found in the given paths");
    }
    let mut seen = std::collections::HashSet::new();
    found.retain(|i| seen.insert(i.source.clone()));
    check_distinct(&found)?;
    Ok((found, earlier_maps))
}

/// The images of `root` that `listed` names (relative paths, from
/// `images::list::read_image_list`), each named for its outputs by its path below `root` as a
/// searched folder's are; a listed image that is missing is reported as a corrupt one is.
pub fn listed_inputs(root: &Path, listed: &[String]) -> Result<Vec<Input>> {
    crate::images::check_images_dir(root)?;
    let found: Vec<Input> = listed
        .iter()
        .map(|rel| Input {
            source: crate::images::resolve(root, rel),
            name: output_name(rel).to_string(),
        })
        .collect();
    check_distinct(&found)?;
    Ok(found)
}

/// A searched image's output name: its path below the folder without the extension.
fn output_name(rel: &str) -> &str {
    match rel.rsplit_once('.') {
        Some((name, _)) if !name.ends_with('/') && !name.is_empty() => name,
        _ => rel,
    }
}

/// The image suffixes `predict` writes.
const MAP_SUFFIXES: [&str; 3] = [".heatmap.png", ".overlay.png", ".trav.png"];

/// Whether `rel` (below a searched folder) is one of the maps `predict` writes into the output
/// folder at `out_rel` below that folder ("" when it is the folder itself).
fn is_output_in(rel: &str, out_rel: &str) -> bool {
    let inside = out_rel.is_empty() || rel.starts_with(&format!("{out_rel}/"));
    inside && MAP_SUFFIXES.iter().any(|s| rel.ends_with(s))
}

/// `inner`'s path below `outer` ("a/b", with slashes) when `inner` is a folder inside it (or is
/// it: ""), comparing real paths; None when it is elsewhere or does not exist yet.
fn folder_below(outer: &Path, inner: &Path) -> Option<String> {
    let (outer, inner) = (outer.canonicalize().ok()?, inner.canonicalize().ok()?);
    let rel = inner.strip_prefix(&outer).ok()?;
    Some(crate::images::relative_slash_path(rel))
}

/// An error naming every two images whose outputs would have the same names. Names that differ
/// only in case clash too: they are one file on a case-insensitive file system (macOS, Windows),
/// where the output folder may be written or copied to.
fn check_distinct(inputs: &[Input]) -> Result<()> {
    let mut by_name: std::collections::HashMap<String, &Input> = Default::default();
    let mut clashes = Vec::new();
    for i in inputs {
        if let Some(first) = by_name.insert(i.name.to_lowercase(), i) {
            let names = if first.name == i.name {
                format!("{}.*", i.name)
            } else {
                format!(
                    "{}.* and {}.* (one name on a case-insensitive file system)",
                    first.name, i.name
                )
            };
            clashes.push(format!(
                "{} and {} would both write {names}",
                first.source.display(),
                i.source.display(),
            ));
            by_name.insert(i.name.to_lowercase(), first);
        }
    }
    if !clashes.is_empty() {
        anyhow::bail!(
            "{}; nothing was written. Rename one of each, give their folder (its subfolders are kept in the output), or predict them into separate -o folders",
            clashes.join("; ")
        );
    }
    Ok(())
}

/// For each image: `<stem>.heatmap.png`, `<stem>.overlay.png` (both at the image's size) and
/// `<stem>.trav.png` (8-bit grayscale, v / 255 = predicted traversability) in `out_dir`.
/// The model runs with BatchNorm folded, in `precision`. Any unreadable image is an error.
pub fn predict_images(
    model: &Loaded,
    images: &[PathBuf],
    out_dir: &Path,
    device: Device,
    precision: Precision,
) -> Result<Vec<Written>> {
    let png_only = Outputs {
        png: true,
        npy: false,
    };
    let mut written = Vec::new();
    let inputs: Vec<Input> = images.iter().map(|p| Input::file(p)).collect();
    check_distinct(&inputs)?;
    for p in predict_images_as(
        model,
        &inputs,
        out_dir,
        device,
        precision,
        png_only,
        &mut |_| {},
    )? {
        match p {
            Predicted::Written(w) => written.extend(w.png),
            Predicted::Unreadable { why, .. } => anyhow::bail!("{why}"),
        }
    }
    Ok(written)
}

/// One image's outcome in `predict_images_as`.
pub enum Predicted {
    Written(WrittenAs),
    /// Missing, corrupt or not an image: nothing written for it; `why` names the file.
    Unreadable {
        source: PathBuf,
        why: String,
    },
}

/// `predict_images` writing the chosen `outputs` of `images` under their names (`inputs`,
/// which checks that they differ), calling `each` as each image is done. An image that cannot
/// be read is reported as `Unreadable` and the others go on (one bad frame among thousands
/// should not cost the rest); errors writing the outputs stop the run.
pub fn predict_images_as(
    model: &Loaded,
    images: &[Input],
    out_dir: &Path,
    device: Device,
    precision: Precision,
    outputs: Outputs,
    each: &mut dyn FnMut(&Predicted),
) -> Result<Vec<Predicted>> {
    use rayon::prelude::*;
    std::fs::create_dir_all(out_dir).with_context(|| format!("creating {}", out_dir.display()))?;
    let size = model.sidecar.size;
    let net = FoldedNet::new(&model.net, precision);
    let mut done = Vec::new();
    for chunk in images.chunks(8) {
        // Each image is decoded once: resized for the network, and kept for the overlay.
        let photos: Vec<Result<RgbImage, String>> = chunk
            .par_iter()
            .map(|i| crate::images::load_rgb(&i.source).map_err(|e| format!("{e:#}")))
            .collect();
        let readable: Vec<(&PathBuf, &RgbImage)> = chunk
            .iter()
            .zip(&photos)
            .filter_map(|(i, r)| r.as_ref().ok().map(|img| (&i.source, img)))
            .collect();
        let cache = ImageCache::from_photos(
            readable
                .iter()
                .map(|(p, _)| p.display().to_string())
                .collect(),
            readable.iter().map(|(_, img)| *img),
            size,
            model.sidecar.resize,
        );
        let idx: Vec<usize> = (0..readable.len()).collect();
        let mut maps = infer::predict_cached(&net, &cache, &idx, device, 8).into_iter();
        for (input, photo) in chunk.iter().zip(&photos) {
            let src = &input.source;
            let photo = match photo {
                Ok(photo) => photo,
                Err(why) => {
                    let p = Predicted::Unreadable {
                        source: src.clone(),
                        why: why.clone(),
                    };
                    each(&p);
                    done.push(p);
                    continue;
                }
            };
            let map = maps.next().expect("a map per readable image");
            let png = match outputs.png {
                true => Some(write_pngs(input, photo, &map, size, out_dir)?),
                false => None,
            };
            let npy = match outputs.npy {
                true => {
                    let path = input.output(out_dir, ".npy");
                    let shape = [size.height as usize, size.width as usize];
                    crate::fsio::write_atomic(&path, &npy_f32(shape, &map))?;
                    Some(path)
                }
                false => None,
            };
            let p = Predicted::Written(WrittenAs {
                source: src.clone(),
                png,
                npy,
            });
            each(&p);
            done.push(p);
        }
    }
    Ok(done)
}

/// The three PNGs of one image's map (`size` values, row-major) over its `photo`.
fn write_pngs(
    input: &Input,
    photo: &RgbImage,
    map: &[f32],
    size: Size,
    out_dir: &Path,
) -> Result<Written> {
    let (w, h) = photo.dimensions();
    let heat_small = heatmap(map, size.width, size.height);
    let heat = crate::images::resize_rgb(&heat_small, w, h);
    let gray = GrayImage::from_fn(size.width, size.height, |x, y| {
        Luma([(map[(y * size.width + x) as usize].clamp(0.0, 1.0) * 255.0).round() as u8])
    });
    let out = Written {
        source: input.source.clone(),
        heatmap: input.output(out_dir, MAP_SUFFIXES[0]),
        overlay: input.output(out_dir, MAP_SUFFIXES[1]),
        map: input.output(out_dir, MAP_SUFFIXES[2]),
    };
    save_atomic(&out.heatmap, &image::DynamicImage::ImageRgb8(heat.clone()))?;
    save_atomic(
        &out.overlay,
        &image::DynamicImage::ImageRgb8(overlay(photo, &heat)),
    )?;
    save_atomic(&out.map, &image::DynamicImage::ImageLuma8(gray))?;
    Ok(out)
}

/// A float32 array as a `.npy` file (format version 1.0, little-endian, C order). The header is
/// a few lines, so no crate: magic, version, header length, then the dict padded with spaces
/// and a newline so the data starts at a multiple of 64 bytes.
pub fn npy_f32(shape: [usize; 2], data: &[f32]) -> Vec<u8> {
    assert_eq!(shape[0] * shape[1], data.len(), "shape matches the data");
    let dict = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
        shape[0], shape[1]
    );
    const PREAMBLE: usize = 10; // magic (6), version (2), header length (2)
    let padded = (PREAMBLE + dict.len() + 1).div_ceil(64) * 64;
    let header_len = padded - PREAMBLE;
    let mut out = Vec::with_capacity(padded + 4 * data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header_len as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out.resize(padded - 1, b' ');
    out.push(b'\n');
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

fn save_atomic(path: &Path, img: &image::DynamicImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .with_context(|| format!("encoding {}", path.display()))?;
    crate::fsio::write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_run_cold_to_warm() {
        let low = colour(0.0);
        let high = colour(1.0);
        assert!(low[2] > low[0], "low end is blue: {low:?}");
        assert!(high[0] > high[2], "high end is red: {high:?}");
        assert_eq!(colour(f32::NAN), colour(0.0));
        let hm = heatmap(&[0.0, 1.0], 2, 1);
        assert_eq!(*hm.get_pixel(1, 0), high);
    }

    #[test]
    fn npy_header_is_numpy_v1_and_data_follows_aligned() {
        let bytes = npy_f32([2, 3], &[0.0, 0.5, 1.0, 0.25, -1.0, 2.0]);
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        assert_eq!(
            header.trim_end(),
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"
        );
        assert!(header.ends_with('\n'));
        let data = &bytes[10 + header_len..];
        assert_eq!(data.len(), 24);
        assert_eq!(&data[4..8], &0.5f32.to_le_bytes());
        assert_eq!(&data[20..24], &2.0f32.to_le_bytes());
    }
}
