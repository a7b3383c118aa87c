//! The label data model: plain, serde-ready types and their validation. No I/O here.
//!
//! How these types are laid out on disk (shard lines, plan files, merged files) is documented in
//! docs/label-format.md and implemented by `shard`, `plan` and `merge`.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::fmt;

/// Version of every file wrizz writes. Readers reject any other value with a clear error.
pub const SCHEMA_VERSION: u32 = 1;

/// A pixel position in an image's source pixels (x to the right, y down, origin top-left).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Point {
    pub x: u32,
    pub y: u32,
}

impl Point {
    pub fn new(x: u32, y: u32) -> Self {
        Point { x, y }
    }
}

/// Intra-image (both points in one image) or cross-image (one point in each of two images).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[serde(rename_all = "lowercase")]
pub enum PairKind {
    Intra,
    Cross,
}

impl fmt::Display for PairKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            PairKind::Intra => "intra",
            PairKind::Cross => "cross",
        })
    }
}

/// The paper's ordinal label t, with d = p_b - p_a:
/// t = 1: point B is more traversable than A; t = -1: A is more; t = 0: equal.
/// Serialized as the integer -1, 0 or 1.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[serde(try_from = "i8", into = "i8")]
pub enum Ordinal {
    AMore,
    Equal,
    BMore,
}

impl Ordinal {
    pub fn t(self) -> i8 {
        match self {
            Ordinal::AMore => -1,
            Ordinal::Equal => 0,
            Ordinal::BMore => 1,
        }
    }
    pub fn from_t(t: i8) -> Option<Self> {
        match t {
            -1 => Some(Ordinal::AMore),
            0 => Some(Ordinal::Equal),
            1 => Some(Ordinal::BMore),
            _ => None,
        }
    }
}

impl TryFrom<i8> for Ordinal {
    type Error = String;
    fn try_from(t: i8) -> Result<Self, String> {
        Ordinal::from_t(t).ok_or_else(|| format!("t must be -1, 0 or 1, got {t}"))
    }
}

impl From<Ordinal> for i8 {
    fn from(o: Ordinal) -> i8 {
        o.t()
    }
}

/// What the annotator answered: an ordinal, or "can't tell" (recorded, never trained on).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Answer {
    Ordinal(Ordinal),
    Skip,
}

// On disk an answer is the integer t, or the string "skip".
impl Serialize for Answer {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Answer::Ordinal(o) => s.serialize_i8(o.t()),
            Answer::Skip => s.serialize_str("skip"),
        }
    }
}

impl<'de> Deserialize<'de> for Answer {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Answer;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("t as -1, 0 or 1, or \"skip\"")
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Answer, E> {
                i8::try_from(v)
                    .ok()
                    .and_then(Ordinal::from_t)
                    .map(Answer::Ordinal)
                    .ok_or_else(|| E::custom(format!("t must be -1, 0 or 1, got {v}")))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Answer, E> {
                self.visit_i64(v.min(i64::MAX as u64) as i64)
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Answer, E> {
                if v == "skip" {
                    Ok(Answer::Skip)
                } else {
                    Err(E::custom(format!(
                        "answer must be -1, 0, 1 or \"skip\", got \"{v}\""
                    )))
                }
            }
        }
        d.deserialize_any(V)
    }
}

impl Answer {
    pub fn ordinal(self) -> Option<Ordinal> {
        match self {
            Answer::Ordinal(o) => Some(o),
            Answer::Skip => None,
        }
    }
}

/// One end of a pair: which image, where in it, and what the image was when it was planned or
/// labeled (so a label on an image that changed since is detected).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Endpoint {
    /// Path relative to the dataset root, with `/` separators.
    pub image: String,
    pub x: u32,
    pub y: u32,
    /// The image's size in source pixels.
    pub w: u32,
    pub h: u32,
    /// Content fingerprint of the image file (see `images::fingerprint_bytes`).
    pub fp: String,
}

impl Endpoint {
    pub fn point(&self) -> Point {
        Point::new(self.x, self.y)
    }
}

/// A stable pair id: the same two points on the same two images give the same id, whoever plans or
/// labels them. Hex of the first 8 bytes of SHA-256 over a canonical text form.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[serde(transparent)]
pub struct PairId(pub String);

impl PairId {
    pub fn of(a_image: &str, a: Point, b_image: &str, b: Point) -> Self {
        PairId(hex::encode(pair_digest(a_image, a, b_image, b)))
    }

    /// Whether this is the id of those points: `*self == PairId::of(..)` without allocating
    /// (every label read is checked this way, so it is on the merge hot path).
    pub fn is_of(&self, a_image: &str, a: Point, b_image: &str, b: Point) -> bool {
        let mut hex = [0u8; 16];
        hex::encode_to_slice(pair_digest(a_image, a, b_image, b), &mut hex)
            .expect("8 bytes are 16 hex digits");
        self.0.as_bytes() == hex
    }
}

// The first 8 bytes of SHA-256 over "{a_image}\n{ax} {ay}\n{b_image}\n{bx} {by}", fed in pieces
// (the same digest as hashing the joined text).
fn pair_digest(a_image: &str, a: Point, b_image: &str, b: Point) -> [u8; 8] {
    fn decimal(mut v: u32, buf: &mut [u8; 10]) -> &[u8] {
        let mut i = buf.len();
        loop {
            i -= 1;
            buf[i] = b'0' + (v % 10) as u8;
            v /= 10;
            if v == 0 {
                return &buf[i..];
            }
        }
    }
    let mut buf = [0u8; 10];
    let mut h = Sha256::new();
    h.update(a_image.as_bytes());
    h.update(b"\n");
    h.update(decimal(a.x, &mut buf));
    h.update(b" ");
    h.update(decimal(a.y, &mut buf));
    h.update(b"\n");
    h.update(b_image.as_bytes());
    h.update(b"\n");
    h.update(decimal(b.x, &mut buf));
    h.update(b" ");
    h.update(decimal(b.y, &mut buf));
    let digest = h.finalize();
    digest[..8].try_into().expect("SHA-256 has 32 bytes")
}

impl fmt::Display for PairId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A pair of points to be labeled, as a plan holds it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct PlannedPair {
    pub id: PairId,
    pub kind: PairKind,
    pub a: Endpoint,
    pub b: Endpoint,
    /// Marked for a second annotator (inter-annotator agreement).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub overlap: bool,
    /// Marked to be shown again to the same annotator later in the session (self-agreement).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub repeat: bool,
}

/// One answered pair.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct PairLabel {
    pub pair: PairId,
    pub kind: PairKind,
    pub a: Endpoint,
    pub b: Endpoint,
    pub answer: Answer,
    pub annotator: String,
    /// UTC, RFC 3339 with milliseconds, e.g. "2026-12-13T06:00:00.123Z".
    pub time: String,
    /// Milliseconds the pair was on screen before the key.
    pub shown_ms: u64,
    /// A second answer by the same annotator to a pair the plan marked `repeat`, for
    /// self-agreement; not a label to train on. Absent (false) on ordinary labels.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub repeat: bool,
}

/// An undo: retracts this annotator's latest effective label of `pair` in the same shard.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq)]
pub struct Retraction {
    pub pair: PairId,
    pub annotator: String,
    pub time: String,
    /// Which answer it withdraws: the repeat answer (true) or the first (false). Absent (in
    /// shards written before it existed): the latest of the two.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub repeat: Option<bool>,
}

/// One line of a shard.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Record {
    Label(PairLabel),
    Retract(Retraction),
}

/// Why a record is not valid.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Invalid {
    #[error("point {which} ({x}, {y}) is outside its {w}x{h} image {image}")]
    PointOutside {
        which: char,
        x: u32,
        y: u32,
        w: u32,
        h: u32,
        image: String,
    },
    #[error("an intra-image pair must have the same image at both ends, got {a} and {b}")]
    IntraTwoImages { a: String, b: String },
    #[error("a cross-image pair must have two different images, got {0} twice")]
    CrossOneImage(String),
    #[error("pair id {got} does not match its points (expected {expected})")]
    WrongId { got: String, expected: String },
    #[error("empty {0}")]
    Empty(&'static str),
    #[error("image path {0:?} is not in normal form: relative to the images folder, with / between names and no empty, . or .. parts (the same image must always be spelled the same, or its pairs would not match)")]
    NotNormalPath(String),
    #[error("an intra-image pair's two points are the same point ({x}, {y}) on {image}")]
    SamePoint { x: u32, y: u32, image: String },
    #[error("an intra-image pair's two ends disagree about {image}: {a} and {b}")]
    IntraEndsDisagree { image: String, a: String, b: String },
    #[error("time {0:?} is not an RFC 3339 time (such as \"2026-12-13T06:00:00.123Z\"); leave it \"\" when unknown")]
    BadTime(String),
}

/// A `time` is "" (unknown) or RFC 3339.
pub fn check_time(time: &str) -> Result<(), Invalid> {
    if time.is_empty() || instant(time).is_some() {
        Ok(())
    } else {
        Err(Invalid::BadTime(time.to_string()))
    }
}

/// Whether `path` is spelled as wrizz writes image paths: relative, `/`-separated, with no
/// empty, `.` or `..` part.
pub fn is_normal_image_path(path: &str) -> bool {
    !path.contains('\\') && path.split('/').all(|part| !matches!(part, "" | "." | ".."))
}

fn check_endpoint(which: char, e: &Endpoint) -> Result<(), Invalid> {
    if e.image.is_empty() {
        return Err(Invalid::Empty("image path"));
    }
    if !is_normal_image_path(&e.image) {
        return Err(Invalid::NotNormalPath(e.image.clone()));
    }
    if e.x >= e.w || e.y >= e.h {
        return Err(Invalid::PointOutside {
            which,
            x: e.x,
            y: e.y,
            w: e.w,
            h: e.h,
            image: e.image.clone(),
        });
    }
    Ok(())
}

/// Checks the rules every pair obeys, planned or labeled.
pub fn validate_pair(
    id: &PairId,
    kind: PairKind,
    a: &Endpoint,
    b: &Endpoint,
) -> Result<(), Invalid> {
    check_endpoint('A', a)?;
    check_endpoint('B', b)?;
    match kind {
        PairKind::Intra if a.image != b.image => {
            return Err(Invalid::IntraTwoImages {
                a: a.image.clone(),
                b: b.image.clone(),
            })
        }
        PairKind::Cross if a.image == b.image => {
            return Err(Invalid::CrossOneImage(a.image.clone()))
        }
        PairKind::Intra if a.point() == b.point() => {
            return Err(Invalid::SamePoint {
                x: a.x,
                y: a.y,
                image: a.image.clone(),
            })
        }
        PairKind::Intra if (a.w, a.h, &a.fp) != (b.w, b.h, &b.fp) => {
            return Err(Invalid::IntraEndsDisagree {
                image: a.image.clone(),
                a: format!("{}x{} {}", a.w, a.h, a.fp),
                b: format!("{}x{} {}", b.w, b.h, b.fp),
            })
        }
        _ => {}
    }
    if !id.is_of(&a.image, a.point(), &b.image, b.point()) {
        return Err(Invalid::WrongId {
            got: id.0.clone(),
            expected: PairId::of(&a.image, a.point(), &b.image, b.point()).0,
        });
    }
    Ok(())
}

impl PlannedPair {
    pub fn new(kind: PairKind, a: Endpoint, b: Endpoint) -> Self {
        let id = PairId::of(&a.image, a.point(), &b.image, b.point());
        PlannedPair {
            id,
            kind,
            a,
            b,
            overlap: false,
            repeat: false,
        }
    }
    pub fn validate(&self) -> Result<(), Invalid> {
        validate_pair(&self.id, self.kind, &self.a, &self.b)
    }
}

impl PairLabel {
    pub fn validate(&self) -> Result<(), Invalid> {
        if self.annotator.is_empty() {
            return Err(Invalid::Empty("annotator"));
        }
        check_time(&self.time)?;
        validate_pair(&self.pair, self.kind, &self.a, &self.b)
    }
}

/// The instant a label's `time` names; None for "" (untimed, as CSV imports are) or a text that
/// is not RFC 3339.
pub fn instant(time: &str) -> Option<time::OffsetDateTime> {
    if time.is_empty() {
        return None;
    }
    time::OffsetDateTime::parse(time, &time::format_description::well_known::Rfc3339).ok()
}

/// Orders two `time`s by the instants they name (`07:45+01:00` before `07:30Z`), an untimed
/// one after every timed one; equal instants written differently by their text, so the order is
/// total.
pub fn time_order(a: &str, b: &str) -> std::cmp::Ordering {
    use std::cmp::Ordering;
    if a == b {
        return Ordering::Equal;
    }
    match (instant(a), instant(b)) {
        (Some(x), Some(y)) => x.cmp(&y).then_with(|| a.cmp(b)),
        (Some(_), None) => Ordering::Less,
        (None, Some(_)) => Ordering::Greater,
        (None, None) => a.cmp(b),
    }
}

/// Whether `time` is at least as late as `than`, by instant; an untimed answer is never later
/// than a timed one. Which of an annotator's answers is their latest.
pub fn not_earlier(time: &str, than: &str) -> bool {
    match (instant(time), instant(than)) {
        (Some(x), Some(y)) => x >= y,
        (Some(_), None) => true,
        (None, Some(_)) => false,
        (None, None) => time >= than,
    }
}

/// The current UTC time as RFC 3339 with milliseconds.
pub fn now_utc() -> String {
    let now = time::OffsetDateTime::now_utc();
    let fmt = time::macros::format_description!(
        "[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z"
    );
    now.format(&fmt).expect("formatting a UTC time cannot fail")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ep(image: &str, x: u32, y: u32) -> Endpoint {
        Endpoint {
            image: image.into(),
            x,
            y,
            w: 10,
            h: 8,
            fp: "sha256:00".into(),
        }
    }

    #[test]
    fn pairs_that_name_an_image_two_ways_or_a_point_twice_are_refused() {
        let intra = |a: Endpoint, b: Endpoint| PlannedPair::new(PairKind::Intra, a, b).validate();
        assert_eq!(intra(ep("x.png", 1, 1), ep("x.png", 2, 3)), Ok(()));
        assert_eq!(intra(ep("sub/x.png", 1, 1), ep("sub/x.png", 2, 3)), Ok(()));
        for bad in [
            "./x.png",
            "sub//x.png",
            "sub\\x.png",
            "../x.png",
            "/abs/x.png",
            "a/./x.png",
        ] {
            let got = intra(ep(bad, 1, 1), ep(bad, 2, 3));
            assert_eq!(got, Err(Invalid::NotNormalPath(bad.into())), "{bad}");
        }
        assert!(matches!(
            intra(ep("x.png", 3, 3), ep("x.png", 3, 3)),
            Err(Invalid::SamePoint { x: 3, y: 3, .. })
        ));
        let mut wider = ep("x.png", 2, 3);
        wider.w = 20;
        let err = intra(ep("x.png", 1, 1), wider).unwrap_err();
        assert!(matches!(err, Invalid::IntraEndsDisagree { .. }));
        assert!(err.to_string().contains("10x8") && err.to_string().contains("20x8"));
    }

    #[test]
    fn ordinal_round_trips_as_integer_and_rejects_others() {
        assert_eq!(serde_json::to_string(&Ordinal::BMore).unwrap(), "1");
        assert_eq!(serde_json::to_string(&Ordinal::AMore).unwrap(), "-1");
        assert_eq!(
            serde_json::from_str::<Ordinal>("0").unwrap(),
            Ordinal::Equal
        );
        assert!(serde_json::from_str::<Ordinal>("2").is_err());
    }

    #[test]
    fn pair_id_is_stable_and_point_sensitive() {
        let a = PairId::of("x.png", Point::new(1, 2), "x.png", Point::new(3, 4));
        let b = PairId::of("x.png", Point::new(1, 2), "x.png", Point::new(3, 4));
        let c = PairId::of("x.png", Point::new(1, 2), "x.png", Point::new(3, 5));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.0.len(), 16);
        // The documented definition, computed the plain way: ids must never change.
        let text = "x.png\n1 2\nx.png\n3 4";
        assert_eq!(a.0, hex::encode(&Sha256::digest(text.as_bytes())[..8]));
        assert!(a.is_of("x.png", Point::new(1, 2), "x.png", Point::new(3, 4)));
        assert!(!a.is_of("x.png", Point::new(1, 2), "x.png", Point::new(3, 5)));
        let big = PairId::of(
            "d/e.png",
            Point::new(4_000_000_000, 0),
            "f.png",
            Point::new(10, 999),
        );
        let text = "d/e.png\n4000000000 0\nf.png\n10 999";
        assert_eq!(big.0, hex::encode(&Sha256::digest(text.as_bytes())[..8]));
    }

    #[test]
    fn validation_catches_out_of_range_and_kind_mismatch() {
        let ok = PlannedPair::new(PairKind::Intra, ep("a.png", 1, 1), ep("a.png", 9, 7));
        assert!(ok.validate().is_ok());
        let outside = PlannedPair::new(PairKind::Intra, ep("a.png", 10, 1), ep("a.png", 1, 1));
        assert!(matches!(
            outside.validate(),
            Err(Invalid::PointOutside { which: 'A', .. })
        ));
        let cross_same = PlannedPair::new(PairKind::Cross, ep("a.png", 1, 1), ep("a.png", 2, 2));
        assert!(matches!(
            cross_same.validate(),
            Err(Invalid::CrossOneImage(_))
        ));
        let mut wrong_id = ok.clone();
        wrong_id.a.x = 2;
        assert!(matches!(wrong_id.validate(), Err(Invalid::WrongId { .. })));
    }

    #[test]
    fn a_time_is_empty_or_rfc_3339() {
        let mut l = PairLabel {
            pair: PairId::of("a.png", Point::new(1, 1), "a.png", Point::new(9, 7)),
            kind: PairKind::Intra,
            a: ep("a.png", 1, 1),
            b: ep("a.png", 9, 7),
            answer: Answer::Skip,
            annotator: "ann".into(),
            time: String::new(),
            shown_ms: 0,
            repeat: false,
        };
        for ok in ["", "2026-12-13T06:00:00.123Z", "2026-12-13T07:45:00+01:00"] {
            l.time = ok.into();
            assert_eq!(l.validate(), Ok(()), "{ok}");
        }
        for bad in ["yesterday", "2026-13-01T00:00:00Z", "2026-12-13 06:00:00"] {
            l.time = bad.into();
            assert_eq!(l.validate(), Err(Invalid::BadTime(bad.into())), "{bad}");
        }
    }

    #[test]
    fn answer_serializes_as_t_or_skip() {
        let j = serde_json::to_string(&[Answer::Ordinal(Ordinal::AMore), Answer::Skip]).unwrap();
        assert_eq!(j, r#"[-1,"skip"]"#);
        let back: Vec<Answer> = serde_json::from_str(&j).unwrap();
        assert_eq!(back, vec![Answer::Ordinal(Ordinal::AMore), Answer::Skip]);
        assert!(serde_json::from_str::<Answer>("3").is_err());
        assert!(serde_json::from_str::<Answer>("\"maybe\"").is_err());
    }
}
