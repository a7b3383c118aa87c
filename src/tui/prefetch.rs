//! Background decode and resize of the images of upcoming pairs, so the next pair is on screen
//! as soon as its key is pressed. Worker threads take jobs in the order they were asked for (the
//! pair on screen first) and send back an `ImageSlot` per image.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use ratatui::layout::Rect;

use crate::images::fingerprint_bytes;
use crate::labels::format::PlannedPair;
use crate::tui::app::ImageSlot;
use crate::tui::halfblock::{Fit, Picture};
use crate::tui::pool::WorkerPool;

/// What the plan says an image is; a file that differs is not shown (its points would be wrong).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Expected {
    pub path: PathBuf,
    pub w: u32,
    pub h: u32,
    pub fp: String,
}

impl Expected {
    /// What the plan says of every image of `pairs`, its path resolved under `root`.
    pub fn for_pairs(pairs: &[PlannedPair], root: &Path) -> HashMap<String, Expected> {
        let mut out = HashMap::new();
        for p in pairs {
            for e in [&p.a, &p.b] {
                out.entry(e.image.clone()).or_insert_with(|| Expected {
                    path: crate::images::resolve(root, &e.image),
                    w: e.w,
                    h: e.h,
                    fp: e.fp.clone(),
                });
            }
        }
        out
    }
}

struct Job {
    expected: Expected,
    /// Picture rectangles to resize for ahead of time.
    rects: Vec<Rect>,
}

/// Decodes and checks one image, and resizes it for `rects`. Errors are the placeholder text.
pub fn load_picture(expected: &Expected, rects: &[Rect]) -> Result<Picture, String> {
    let bytes = std::fs::read(&expected.path)
        .map_err(|e| format!("cannot read {}: {e}", expected.path.display()))?;
    let fp = fingerprint_bytes(&bytes);
    if fp != expected.fp {
        return Err(format!(
            "{} changed since it was planned (fingerprint {fp}, plan has {})",
            expected.path.display(),
            expected.fp
        ));
    }
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read {}: {e}", expected.path.display()))?;
    let img = crate::images::decode_upright(reader)
        .map_err(|e| crate::images::decode_failure(&expected.path, &bytes, &e))?
        .into_rgb8();
    if img.dimensions() != (expected.w, expected.h) {
        let mut why = format!(
            "{} is {}x{}, the plan says {}x{}",
            expected.path.display(),
            img.width(),
            img.height(),
            expected.w,
            expected.h
        );
        let planned = (expected.w, expected.h);
        if let Some(note) =
            crate::images::sideways_record_note(&expected.path, planned, img.dimensions())
        {
            why = format!("{why}: {note}");
        }
        return Err(why);
    }
    let mut pic = Picture::new(img);
    for r in rects {
        if let Some(fit) = Fit::new(expected.w, expected.h, *r) {
            pic.prepare(&fit);
        }
    }
    Ok(pic)
}

pub struct Prefetcher {
    pool: WorkerPool<String, Job, ImageSlot>,
    expected: HashMap<String, Expected>,
    /// Asked for and not yet handed back. Only this, not "ever asked for": an image handed back
    /// and later dropped by `State` (it left the look-ahead) must be asked for again when it
    /// comes back, however quickly.
    in_flight: HashSet<String>,
}

impl Prefetcher {
    pub fn new(expected: HashMap<String, Expected>, threads: usize) -> Self {
        let pool = WorkerPool::new(
            "wrizz-prefetch",
            threads,
            |_, job: Job| match load_picture(&job.expected, &job.rects) {
                Ok(p) => ImageSlot::Ready(Arc::new(p)),
                Err(why) => ImageSlot::Failed(why),
            },
            // A panic in a decoder must not take the labeler down: it becomes a placeholder
            // like any other bad image.
            || ImageSlot::Failed("the image decoder crashed on this file".into()),
        );
        assert!(pool.threads() > 0, "cannot spawn a prefetch thread");
        Prefetcher {
            pool,
            expected,
            in_flight: HashSet::new(),
        }
    }

    /// Asks for `names` (in priority order) not in flight already. Returns the names newly
    /// asked. The caller leaves out what it holds already.
    pub fn request(&mut self, names: &[String], rects: &[Rect]) -> Vec<String> {
        let mut asked = Vec::new();
        for name in names {
            if !self.in_flight.insert(name.clone()) {
                continue;
            }
            asked.push(name.clone());
            let job = match self.expected.get(name) {
                Some(e) => Job {
                    expected: e.clone(),
                    rects: rects.to_vec(),
                },
                None => Job {
                    expected: Expected {
                        path: PathBuf::from(name),
                        w: 0,
                        h: 0,
                        fp: "the plan does not list this image".into(),
                    },
                    rects: vec![],
                },
            };
            self.pool.submit(name.clone(), job);
        }
        asked
    }

    /// Results ready now.
    pub fn ready(&mut self) -> Vec<(String, ImageSlot)> {
        let done = self.pool.ready();
        for (name, _) in &done {
            self.in_flight.remove(name);
        }
        done
    }

    /// Waits up to `timeout` for one result.
    pub fn wait(&mut self, timeout: Duration) -> Option<(String, ImageSlot)> {
        let done = self.pool.wait(timeout)?;
        self.in_flight.remove(&done.0);
        Some(done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgb, RgbImage};

    #[test]
    fn pictures_are_shown_upright_at_the_planned_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sideways.jpg");
        crate::images::write_sideways(&path, "jpg");
        let info = crate::images::image_info(&path).unwrap();
        let expected = Expected {
            path,
            w: info.width,
            h: info.height,
            fp: info.fingerprint,
        };
        let pic = load_picture(&expected, &[]).unwrap();
        assert_eq!(pic.src.dimensions(), (16, 32));
        let top = pic.src.get_pixel(8, 4).0;
        assert!(top[0] > 150 && top[2] < 100, "top {top:?}");
    }

    #[test]
    fn a_plan_made_before_exif_orientation_is_named_as_such() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sideways.png");
        crate::images::write_sideways(&path, "png");
        // As planned before the orientation was applied: the stored 32x16, same bytes.
        let expected = Expected {
            fp: crate::images::fingerprint_file(&path).unwrap(),
            path,
            w: 32,
            h: 16,
        };
        let why = load_picture(&expected, &[]).err().unwrap();
        assert!(
            why.contains("is 16x32, the plan says 32x16: it is stored sideways")
                && why.contains("plan the images again"),
            "{why}"
        );
    }

    #[test]
    fn loads_checks_and_reports_bad_images() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.png");
        RgbImage::from_pixel(40, 30, Rgb([9, 9, 9]))
            .save(&good)
            .unwrap();
        let fp = crate::images::fingerprint_file(&good).unwrap();
        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"not an image").unwrap();
        let exp = |p: &std::path::Path, fp: &str, w, h| Expected {
            path: p.to_path_buf(),
            w,
            h,
            fp: fp.into(),
        };
        let bad_fp = fingerprint_bytes(b"not an image");
        let mut expected = HashMap::new();
        expected.insert("good.png".to_string(), exp(&good, &fp, 40, 30));
        expected.insert("bad.png".to_string(), exp(&bad, &bad_fp, 40, 30));
        expected.insert("changed.png".to_string(), exp(&good, "sha256:ff", 40, 30));
        expected.insert("resized.png".to_string(), exp(&good, &fp, 80, 30));
        let mut pf = Prefetcher::new(expected, 2);
        let names: Vec<String> = [
            "good.png",
            "bad.png",
            "changed.png",
            "resized.png",
            "gone.png",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let rect = Rect::new(0, 0, 20, 10);
        assert_eq!(pf.request(&names, &[rect]).len(), 5);
        assert!(
            pf.request(&names, &[rect]).is_empty(),
            "asked once while in flight"
        );
        let mut got = HashMap::new();
        while got.len() < 5 {
            let (n, slot) = pf.wait(Duration::from_secs(10)).expect("a result");
            got.insert(n, slot);
        }
        match &got["good.png"] {
            ImageSlot::Ready(p) => {
                assert_eq!(p.src.dimensions(), (40, 30));
                // Prepared for the rect: 20x15 pixels.
                assert_eq!(p.fitted[0].dimensions(), (20, 15));
            }
            other => panic!("good.png: {other:?}"),
        }
        let why = |n: &str| match &got[n] {
            ImageSlot::Failed(w) => w.clone(),
            other => panic!("{n}: {other:?}"),
        };
        assert!(why("bad.png").contains("corrupt"), "{}", why("bad.png"));
        assert!(why("changed.png").contains("changed since"));
        assert!(why("resized.png").contains("plan says 80x30"));
        assert!(why("gone.png").contains("cannot read"));
    }
}
