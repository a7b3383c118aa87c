//! Finding, decoding, fingerprinting and resizing images; shared by the planner, the TUI and the
//! trainer.
//!
//! Images are taken upright, as photo viewers show them: a camera's EXIF orientation (a phone
//! photo stored sideways with "rotate 90" in its metadata) is applied on every decode and to
//! every size read from a header, so the planner's points, the labeler's picture, training and
//! `predict` all see the same pixels the annotator does.

use anyhow::{Context, Result};
use fast_image_resize as fr;
use image::RgbImage;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

pub mod list;
pub mod resize;
pub use resize::{resize_reference, Resize};

/// File extensions wrizz treats as images (lower case).
pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "tif", "tiff"];

/// Whether `path` has one of `IMAGE_EXTENSIONS` (case-insensitive).
pub fn is_image_path(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        .unwrap_or(false)
}

/// Refuses an images folder that is missing or not a folder, saying which: a missing one would
/// otherwise fail once per image, or read as "not a directory" (a typo looks like a file).
pub fn check_images_dir(root: &Path) -> Result<()> {
    match std::fs::metadata(root) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => anyhow::bail!(
            "{} is a file, not a folder of images; give the folder the images are in",
            root.display()
        ),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => anyhow::bail!(
            "{} does not exist; give the folder the images are in",
            root.display()
        ),
        Err(e) => Err(e).with_context(|| format!("cannot read {}", root.display())),
    }
}

/// All images under `root`, recursively, as paths relative to `root` with `/` separators, sorted
/// bytewise so every machine lists them in the same order.
pub fn find_images(root: &Path) -> Result<Vec<String>> {
    check_images_dir(root)?;
    let mut found = Vec::new();
    for entry in walkdir::WalkDir::new(root).follow_links(true) {
        let entry = entry.map_err(|e| listing_error(root, e))?;
        if entry.file_type().is_file() && is_image_path(entry.path()) {
            let rel = entry
                .path()
                .strip_prefix(root)
                .expect("walkdir yields paths under root");
            found.push(relative_slash_path(rel));
        }
    }
    found.sort();
    Ok(found)
}

/// Why `root` could not be listed; a dangling symbolic link (an image deleted or moved from
/// under a folder of links) is named as one, since walkdir's own text says only "not found".
fn listing_error(root: &Path, e: walkdir::Error) -> anyhow::Error {
    if let Some(path) = e.path() {
        let dangling = std::fs::symlink_metadata(path).is_ok_and(|m| m.file_type().is_symlink())
            && std::fs::metadata(path).is_err();
        if dangling {
            let target = std::fs::read_link(path).unwrap_or_default();
            return anyhow::anyhow!(
                "listing {}: {} is a symbolic link to {}, which does not exist; remove the link or \
                 put its file back",
                root.display(),
                path.display(),
                target.display()
            );
        }
    }
    anyhow::Error::new(e).context(format!("listing {}", root.display()))
}

/// `rel` with `/` separators, as label files store it.
pub fn relative_slash_path(rel: &Path) -> String {
    rel.components()
        .map(|c| c.as_os_str().to_string_lossy())
        .collect::<Vec<_>>()
        .join("/")
}

/// Joins a label file's `/`-separated relative image path onto a dataset root.
pub fn resolve(root: &Path, rel: &str) -> PathBuf {
    rel.split('/')
        .fold(root.to_path_buf(), |p, part| p.join(part))
}

/// Content fingerprint of an image file: "sha256:" and the first 16 bytes of SHA-256 over its
/// bytes, in hex. Over the bytes, not the pixels, so it needs no decode.
pub fn fingerprint_bytes(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    format!("sha256:{}", hex::encode(&digest[..16]))
}

/// Content fingerprint of an image file (see `fingerprint_bytes`).
pub fn fingerprint_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(fingerprint_bytes(&bytes))
}

/// An image's upright width and height from its header, without decoding the pixels.
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    let reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("{}: cannot tell the image format", path.display()))?;
    upright_dimensions(reader).with_context(|| format!("{}: not a readable image", path.display()))
}

/// The width and height an image has once its EXIF orientation is applied.
fn upright_dimensions<R: std::io::BufRead + std::io::Seek>(
    reader: image::ImageReader<R>,
) -> image::ImageResult<(u32, u32)> {
    use image::ImageDecoder;
    let mut decoder = reader.into_decoder()?;
    let (w, h) = decoder.dimensions();
    Ok(if turns_sideways(orientation_of(&mut decoder)) {
        (h, w)
    } else {
        (w, h)
    })
}

/// The decoder's EXIF orientation; unreadable or absent metadata counts as upright, as viewers
/// treat it.
fn orientation_of(decoder: &mut impl image::ImageDecoder) -> image::metadata::Orientation {
    decoder
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms)
}

fn turns_sideways(o: image::metadata::Orientation) -> bool {
    use image::metadata::Orientation::*;
    matches!(o, Rotate90 | Rotate270 | Rotate90FlipH | Rotate270FlipH)
}

/// Whether the file's EXIF orientation turns it sideways (90 or 270 degrees), so that upright its
/// width and height are those stored, swapped. An unreadable file or metadata counts as not.
pub fn stored_sideways(path: &Path) -> bool {
    let Ok(reader) = image::ImageReader::open(path).and_then(|r| r.with_guessed_format()) else {
        return false;
    };
    reader
        .into_decoder()
        .is_ok_and(|mut d| turns_sideways(orientation_of(&mut d)))
}

/// For an image a plan or label records as `recorded` though it reads as `upright`: when the
/// record is its stored size (the file is stored sideways, and the plan was made before wrizz
/// applied EXIF orientation), what happened and what to do. None for any other mismatch.
pub fn sideways_record_note(
    path: &Path,
    recorded: (u32, u32),
    upright: (u32, u32),
) -> Option<String> {
    let swapped = recorded == (upright.1, upright.0) && recorded != upright;
    (swapped && stored_sideways(path)).then(|| {
        format!(
            "it is stored sideways ({}x{}) with an EXIF orientation that wrizz now applies, and \
             the plan was made before it did: plan the images again into a new plan (another -o, \
             or --overwrite) and label that, as the old plan's points on this image are in its \
             sideways frame",
            recorded.0, recorded.1
        )
    })
}

/// Decodes the whole image and turns it upright (see the module's notes).
pub fn decode_upright<R: std::io::BufRead + std::io::Seek>(
    reader: image::ImageReader<R>,
) -> image::ImageResult<image::DynamicImage> {
    let mut decoder = reader.into_decoder()?;
    let orientation = orientation_of(&mut decoder);
    let mut img = image::DynamicImage::from_decoder(decoder)?;
    img.apply_orientation(orientation);
    Ok(img)
}

/// What the planner needs to know of one image: size and fingerprint, from one read of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageInfo {
    pub width: u32,
    pub height: u32,
    pub fingerprint: String,
}

/// Reads the file once: fingerprint over its bytes, size from its header, and whether the file
/// ends as its format must (a PNG or JPEG cut short by an interrupted copy keeps a good header).
pub fn image_info(path: &Path) -> Result<ImageInfo> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .with_context(|| format!("{}: cannot tell the image format", path.display()))?;
    let format = reader.format();
    let (width, height) = upright_dimensions(reader)
        .with_context(|| format!("{}: not a readable image", path.display()))?;
    if let Some(missing) = format.and_then(|f| missing_end(&bytes, f)) {
        anyhow::bail!("{}: truncated or corrupt image: {missing}", path.display());
    }
    Ok(ImageInfo {
        width,
        height,
        fingerprint: fingerprint_bytes(&bytes),
    })
}

/// What a file of `format` lacks at its end, if anything: PNG's IEND chunk, JPEG's end of
/// image marker. Looked for near the end, not at the last byte, as decoders ignore a trailer
/// (some cameras append one). A full decode would also tell, at ten times the cost of reading.
fn missing_end(bytes: &[u8], format: image::ImageFormat) -> Option<&'static str> {
    const NEAR_END: usize = 4096;
    let tail = &bytes[bytes.len().saturating_sub(NEAR_END)..];
    let (marker, what): (&[u8], _) = match format {
        image::ImageFormat::Png => (b"IEND\xAE\x42\x60\x82", "no IEND chunk at its end"),
        // Entropy-coded data stuffs a zero after every 0xFF, so FF D9 there is the marker.
        image::ImageFormat::Jpeg => (b"\xFF\xD9", "no end-of-image marker at its end"),
        _ => return None,
    };
    memchr::memmem::find(tail, marker).is_none().then_some(what)
}

/// "N of M images could not be read:", then the first few reasons of `unreadable` ("path:
/// why"), one per line, and how many more there are: the one report of unreadable images that
/// `plan`, `label`, `predict` and the trainer give, each adding what to do.
pub fn unreadable_report(unreadable: &[String], total: usize) -> String {
    listed_report(
        &format!("{} of {total} images could not be read:", unreadable.len()),
        unreadable,
    )
}

/// `heading`, then the first few of `reasons`, one per line and indented, and how many more
/// there are.
pub fn listed_report(heading: &str, reasons: &[String]) -> String {
    const SHOWN: usize = 10;
    let mut lines = vec![heading.to_string()];
    lines.extend(reasons.iter().take(SHOWN).map(|why| format!("  {why}")));
    if reasons.len() > SHOWN {
        lines.push(format!("  ... and {} more", reasons.len() - SHOWN));
    }
    lines.join("\n")
}

/// Decodes an image to 8-bit RGB. The error names the file and says why.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    Ok(load_dynamic(path)?.into_rgb8())
}

/// Decodes an image as stored (its channels and bit depth kept), upright. The error names the
/// file and says why.
pub fn load_dynamic(path: &Path) -> Result<image::DynamicImage> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?;
    let img = decode_upright(img).map_err(|e| {
        let bytes = std::fs::read(path).unwrap_or_default();
        anyhow::anyhow!("{}", decode_failure(path, &bytes, &e))
    })?;
    Ok(img)
}

/// Why `path` (holding `bytes`) did not decode, in the words plan uses: a file cut short says
/// which end marker it lacks. As text, not as a cause: the image crate's decoding errors print
/// their own source too, so a cause chain would say it twice.
pub fn decode_failure(path: &Path, bytes: &[u8], e: &image::ImageError) -> String {
    let cut = image::guess_format(bytes)
        .ok()
        .and_then(|f| missing_end(bytes, f));
    match cut {
        Some(missing) => format!(
            "{}: truncated or corrupt image: {missing} ({e})",
            path.display()
        ),
        None => format!("{}: corrupt or unsupported image: {e}", path.display()),
    }
}

/// Resizes RGB to exactly `width` x `height` (aspect ratio not kept) with a bilinear filter,
/// through fast_image_resize's SIMD kernels.
pub fn resize_rgb(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    resize_rgb_with(src, width, height, fr::FilterType::Bilinear)
}

/// As `resize_rgb`, with a chosen filter (Box is the fast choice for big downscales).
pub fn resize_rgb_with(
    src: &RgbImage,
    width: u32,
    height: u32,
    filter: fr::FilterType,
) -> RgbImage {
    let width = width.max(1);
    let height = height.max(1);
    if src.width() == width && src.height() == height {
        return src.clone();
    }
    let mut dst = RgbImage::new(width, height);
    let options = fr::ResizeOptions::new().resize_alg(fr::ResizeAlg::Convolution(filter));
    fr::Resizer::new()
        .resize(src, &mut dst, &options)
        .expect("RGB8 to RGB8 resize of non-empty images cannot fail");
    dst
}

/// Test images stored sideways: 32x16 pixels, the left half red and the right half blue, with
/// EXIF orientation 6 ("rotate 90 degrees clockwise to view"), as `ext` (png or jpg). Upright they
/// are 16x32, red above blue.
#[cfg(test)]
pub(crate) fn write_sideways(path: &Path, ext: &str) {
    use image::ImageEncoder;
    let img = RgbImage::from_fn(32, 16, |x, _| {
        image::Rgb(if x < 16 { [220, 20, 20] } else { [20, 20, 220] })
    });
    // A big-endian TIFF header and one IFD entry: tag 0x0112 (orientation), SHORT, 1, value 6.
    let exif = [
        b"MM\0\x2a\0\0\0\x08\0\x01".as_slice(),
        &[0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0],
        &[0, 0, 0, 0],
    ]
    .concat();
    let mut bytes = Vec::new();
    let (w, h) = img.dimensions();
    let color = image::ExtendedColorType::Rgb8;
    match ext {
        "png" => {
            let mut enc = image::codecs::png::PngEncoder::new(&mut bytes);
            enc.set_exif_metadata(exif).unwrap();
            enc.write_image(&img, w, h, color).unwrap();
        }
        _ => {
            let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, 95);
            enc.set_exif_metadata(exif).unwrap();
            enc.write_image(&img, w, h, color).unwrap();
        }
    }
    std::fs::write(path, bytes).unwrap();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exif_orientation_is_applied_to_sizes_and_pixels_alike() {
        let dir = tempfile::tempdir().unwrap();
        for ext in ["png", "jpg"] {
            let path = dir.path().join(format!("sideways.{ext}"));
            write_sideways(&path, ext);
            assert_eq!(
                image::image_dimensions(&path).unwrap(),
                (32, 16),
                "{ext}: stored"
            );
            assert_eq!(image_size(&path).unwrap(), (16, 32), "{ext}");
            let info = image_info(&path).unwrap();
            assert_eq!((info.width, info.height), (16, 32), "{ext}");
            let img = load_rgb(&path).unwrap();
            assert_eq!(img.dimensions(), (16, 32), "{ext}");
            // Stored left (red) is upright top; stored right (blue) upright bottom.
            let (top, bottom) = (img.get_pixel(8, 4).0, img.get_pixel(8, 28).0);
            assert!(top[0] > 150 && top[2] < 100, "{ext}: top {top:?}");
            assert!(
                bottom[2] > 150 && bottom[0] < 100,
                "{ext}: bottom {bottom:?}"
            );
        }
    }

    #[test]
    fn a_record_of_a_sideways_images_stored_size_is_told_apart() {
        let dir = tempfile::tempdir().unwrap();
        let sideways = dir.path().join("sideways.jpg");
        write_sideways(&sideways, "jpg");
        assert!(stored_sideways(&sideways));
        let note = sideways_record_note(&sideways, (32, 16), (16, 32)).expect("a note");
        assert!(
            note.contains("stored sideways (32x16) with an EXIF orientation")
                && note.contains("plan the images again"),
            "{note}"
        );
        // Any other size on record is another mismatch.
        assert_eq!(sideways_record_note(&sideways, (40, 30), (16, 32)), None);
        // Swapped sizes of an image stored upright: its pixels were turned, not its metadata.
        let upright = dir.path().join("upright.png");
        RgbImage::new(16, 32).save(&upright).unwrap();
        assert!(!stored_sideways(&upright));
        assert_eq!(sideways_record_note(&upright, (32, 16), (16, 32)), None);
    }

    #[test]
    #[cfg(unix)]
    fn a_dangling_link_among_the_images_is_named_as_one() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a.png"), b"").unwrap();
        std::os::unix::fs::symlink(dir.path().join("gone.jpg"), dir.path().join("b.jpg")).unwrap();
        let err = format!("{:#}", find_images(dir.path()).unwrap_err());
        assert!(
            err.contains("b.jpg is a symbolic link to")
                && err.contains("gone.jpg, which does not exist"),
            "{err}"
        );
    }

    #[test]
    fn find_images_is_recursive_sorted_and_filters_extensions() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        for name in ["b.png", "a.JPG", "sub/c.tif", "notes.txt"] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        assert_eq!(
            find_images(dir.path()).unwrap(),
            vec!["a.JPG", "b.png", "sub/c.tif"]
        );
    }

    #[test]
    fn an_image_cut_short_is_told_apart_from_a_whole_one() {
        let dir = tempfile::tempdir().unwrap();
        let noise = RgbImage::from_fn(64, 48, |x, y| {
            image::Rgb([(x * 37 + y * 11) as u8, (x * y) as u8, (y * 53) as u8])
        });
        for ext in ["png", "jpg"] {
            let whole = dir.path().join(format!("whole.{ext}"));
            noise.save(&whole).unwrap();
            let bytes = std::fs::read(&whole).unwrap();
            assert!(image_info(&whole).is_ok(), "{ext}");
            // A trailer after the end (some cameras write one) is fine.
            let trailed = dir.path().join(format!("trailed.{ext}"));
            std::fs::write(&trailed, [&bytes[..], b"trailer"].concat()).unwrap();
            assert!(image_info(&trailed).is_ok(), "{ext} with a trailer");
            // Half the file: the header still reads, the end is missing.
            let cut = dir.path().join(format!("cut.{ext}"));
            std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
            assert!(
                image::image_dimensions(&cut).is_ok(),
                "{ext}: header intact"
            );
            let err = format!("{:#}", image_info(&cut).unwrap_err());
            assert!(err.contains("cut.") && err.contains("truncated"), "{err}");
            // Decoding says it in the same words, where the decoder notices (a half PNG always
            // fails; a half JPEG may decode, grey below the cut).
            assert!(ext != "png" || load_rgb(&cut).is_err());
            if let Err(e) = load_rgb(&cut) {
                let e = format!("{e:#}");
                assert!(e.contains("truncated or corrupt image: no "), "{e}");
            }
        }
    }

    #[test]
    fn resize_and_load_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("img.png");
        let img = RgbImage::from_fn(40, 20, |x, _| image::Rgb([(x * 6) as u8, 0, 0]));
        img.save(&path).unwrap();
        let loaded = load_rgb(&path).unwrap();
        assert_eq!(loaded.dimensions(), (40, 20));
        let small = resize_rgb(&loaded, 10, 5);
        assert_eq!(small.dimensions(), (10, 5));
        // A left-to-right ramp stays a ramp.
        assert!(small.get_pixel(0, 2)[0] < small.get_pixel(9, 2)[0]);
        let info = image_info(&path).unwrap();
        assert_eq!((info.width, info.height), (40, 20));
        assert_eq!(info.fingerprint, fingerprint_file(&path).unwrap());
    }

    #[test]
    fn fingerprint_depends_on_content_and_has_the_documented_shape() {
        assert_ne!(fingerprint_bytes(b"one"), fingerprint_bytes(b"two"));
        let fp = fingerprint_bytes(b"one");
        // "sha256:" and 16 bytes in hex (docs/label-format.md).
        assert!(fp.starts_with("sha256:") && fp.len() == 7 + 32, "{fp}");
    }

    #[test]
    fn corrupt_image_error_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.png");
        std::fs::write(&path, b"not a png at all").unwrap();
        let err = format!("{:#}", load_rgb(&path).unwrap_err());
        assert!(err.contains("bad.png"), "{err}");
        let missing = format!("{:#}", load_rgb(&dir.path().join("gone.png")).unwrap_err());
        assert!(missing.contains("gone.png"), "{missing}");
    }
}
