//! Export and import of the reference CSV, on hand-made rows.

use super::*;
use crate::labels::format::Point;

fn lab(kind: PairKind, a: (&str, u32, u32), b: (&str, u32, u32), t: i8) -> PairLabel {
    let ep = |(image, x, y): (&str, u32, u32)| Endpoint {
        image: image.into(),
        x,
        y,
        w: 688,
        h: 550,
        fp: "sha256:ab".into(),
    };
    PairLabel {
        pair: PairId::of(a.0, Point::new(a.1, a.2), b.0, Point::new(b.1, b.2)),
        kind,
        a: ep(a),
        b: ep(b),
        answer: Answer::Ordinal(Ordinal::from_t(t).unwrap()),
        annotator: "ann".into(),
        time: "2026-01-01T00:00:00.000Z".into(),
        shown_ms: 9,
        repeat: false,
    }
}

// The fields the CSV carries.
fn csv_view(l: &PairLabel) -> (String, u32, u32, String, u32, u32, u32, u32, i8, PairKind) {
    (
        l.a.image.clone(),
        l.a.x,
        l.a.y,
        l.b.image.clone(),
        l.b.x,
        l.b.y,
        l.a.w,
        l.a.h,
        l.answer.ordinal().unwrap().t(),
        l.kind,
    )
}

#[test]
fn round_trip_keeps_every_csv_field() {
    let labels = vec![
        lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 300, 400), 1),
        lab(PairKind::Intra, ("b.png", 5, 6), ("b.png", 7, 500), -1),
        lab(PairKind::Cross, ("a.png", 10, 20), ("b.png", 30, 40), 0),
        lab(PairKind::Intra, ("c.png", 0, 0), ("c.png", 687, 549), 1),
        lab(PairKind::Cross, ("c.png", 9, 9), ("d.png", 8, 8), -1),
    ];
    let (bytes, report) = export_csv(&labels).unwrap();
    let text = String::from_utf8(bytes.clone()).unwrap();
    assert!(text.starts_with("imageA_name,imageB_name,width,height,labels\n"));
    assert!(
        text.contains(
            "a.png,b.png,688,550,\"(0,1,2,0,300,400,1);(1,5,6,1,7,500,-1);(0,10,20,1,30,40,0)\""
        ),
        "{text}"
    );
    assert_eq!(
        (report.full_rows, report.partial_rows, report.labels),
        (1, 1, 5)
    );
    let back = import_csv(Path::new("x.csv"), &bytes, &ImportOptions::default(), None).unwrap();
    let mut want: Vec<_> = labels.iter().map(csv_view).collect();
    let mut got: Vec<_> = back.iter().map(csv_view).collect();
    want.sort();
    got.sort();
    assert_eq!(got, want);
    assert!(back
        .iter()
        .all(|l| l.annotator == "import" && l.a.fp.is_empty()));
    // Same pair ids: they depend only on what the CSV carries.
    let mut ids: Vec<_> = back.iter().map(|l| l.pair.clone()).collect();
    let mut orig: Vec<_> = labels.iter().map(|l| l.pair.clone()).collect();
    ids.sort();
    orig.sort();
    assert_eq!(ids, orig);
}

#[test]
fn leftover_and_unwritable_labels_are_reported() {
    let mut skip = lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 3, 4), 1);
    skip.answer = Answer::Skip;
    let mut mixed = lab(PairKind::Cross, ("a.png", 1, 2), ("b.png", 3, 4), 1);
    mixed.b.w = 100;
    let labels = vec![
        lab(PairKind::Intra, ("a.png", 1, 2), ("a.png", 300, 400), 1),
        lab(PairKind::Intra, ("a.png", 2, 2), ("a.png", 300, 400), 0),
        lab(PairKind::Cross, ("c.png", 1, 2), ("d.png", 3, 4), 1),
        skip,
        mixed,
    ];
    let (bytes, r) = export_csv(&labels).unwrap();
    assert_eq!(r.skipped_not_written, 1);
    assert_eq!(r.mixed_size_not_written, 1);
    assert_eq!((r.full_rows, r.partial_rows, r.labels), (0, 3, 3));
    let text = String::from_utf8(bytes).unwrap();
    assert!(
        text.contains("a.png,a.png,688,550,\"(0,1,2,0,300,400,1)\""),
        "{text}"
    );
    let back = import_csv(
        Path::new("x.csv"),
        text.as_bytes(),
        &ImportOptions::default(),
        None,
    )
    .unwrap();
    assert_eq!(back.len(), 3);
}

#[test]
fn import_accepts_brackets_quotes_and_unquoted_rows() {
    let text = "\
imageA_name,imageB_name,width,height,labels
a.png,b.png,10,10,\"[0,1,2,0,3,4,1];[1,1,1,1,5,5,0]\"
a.png,b.png,10,10,(0,1,2,1,3,4,-1);(1, 2.7, 3, 1, 4, 4, 1)
a.png,b.png,10,10,\"[(0,1,1,0,2,2,1), ('1','3','3','1','4','4','0')]\"
'a.png',b.png,10,10,
";
    let labels = import_csv(
        Path::new("x.csv"),
        text.as_bytes(),
        &ImportOptions::default(),
        None,
    );
    // A quoted-with-apostrophes name is taken literally by CSV; it is just a name.
    let labels = labels.unwrap();
    assert_eq!(labels.len(), 6);
    assert_eq!(labels[0].kind, PairKind::Intra);
    assert_eq!(labels[2].kind, PairKind::Cross);
    assert_eq!(labels[2].answer, Answer::Ordinal(Ordinal::AMore));
    assert_eq!((labels[3].a.image.as_str(), labels[3].a.x), ("b.png", 2)); // 2.7 floored
    assert_eq!(labels[5].b.point(), Point::new(4, 4));
}

#[test]
fn import_errors_name_file_line_and_reason() {
    let cases = [
        ("a.png,b.png,10,10,\"(0,1,2,0,3,4,2)\"\n", "t must be"),
        // A fractional t is named as written, not floored.
        ("a.png,b.png,10,10,\"(0,1,2,0,3,4,-1.5)\"\n", "got -1.5 in"),
        // Both points of an intra pair at one pixel: no pair.
        (
            "a.png,b.png,10,10,\"(0,3,3,0,3,3,1)\"\n",
            "same point (3, 3)",
        ),
        ("a.png,b.png,10,10,\"(0,1,2,0,3,4)\"\n", "expected 7"),
        ("a.png,b.png,10,10,\"(0,11,2,0,3,4,1)\"\n", "outside"),
        ("a.png,b.png,10,10,\"(2,1,2,0,3,4,1)\"\n", "image index 2"),
        ("a.png,b.png,ten,10,\"(0,1,2,0,3,4,1)\"\n", "width"),
        ("a.png,b.png,10\n", "expected 5 columns"),
        ("a.png,b.png,10,10,\"(0,1,2,0,3,4,1) junk\"\n", "unexpected"),
    ];
    for (row, why) in cases {
        let text = format!("imageA_name,imageB_name,width,height,labels\n{row}");
        let e = import_csv(
            Path::new("x.csv"),
            text.as_bytes(),
            &ImportOptions::default(),
            None,
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("x.csv:2") && e.contains(why),
            "{e} (wanted {why})"
        );
    }
}

#[test]
fn an_intra_pair_that_clamping_puts_on_one_pixel_is_left_out_and_counted() {
    // (687, 549) and (688, 549) on a 688-wide image: both are (687, 549) once clamped.
    let text = "c.png,c.png,688,550,\"[(0,687,549,0,688,549,-1);(0,1,1,0,2,2,1)]\"\n";
    let clamp = ImportOptions {
        clamp: true,
        ..Default::default()
    };
    let got = import_csv_counted(Path::new("x.csv"), text.as_bytes(), &clamp, None).unwrap();
    assert_eq!(got.labels.len(), 1);
    assert_eq!((got.merged_by_clamp, got.clamped), (1, 1));
    assert_eq!(got.first_merged.as_deref(), Some("x.csv:1"));
    // The same points given as one pixel in the CSV stay an error: nothing was clamped.
    let same = "c.png,c.png,688,550,\"[(0,5,5,0,5,5,1)]\"\n";
    assert!(import_csv_counted(Path::new("x.csv"), same.as_bytes(), &clamp, None).is_err());
}

#[test]
fn clamping_moves_border_points_inside_and_counts_them() {
    // The reference's loader clamps to [0, size - 1]: x = 10 on a 10-wide image is 9, -2 is 0.
    let text = "a.png,a.png,10,8,\"(0,10,8,0,3,4,1);(0,-2,3,0,12,-1,0);(0,1,1,0,2,2,1)\"\n";
    let clamp = ImportOptions {
        clamp: true,
        ..Default::default()
    };
    let got = import_csv_counted(Path::new("x.csv"), text.as_bytes(), &clamp, None).unwrap();
    let points: Vec<(Point, Point)> = got
        .labels
        .iter()
        .map(|l| (l.a.point(), l.b.point()))
        .collect();
    assert_eq!(
        points,
        vec![
            (Point::new(9, 7), Point::new(3, 4)),
            (Point::new(0, 3), Point::new(9, 0)),
            (Point::new(1, 1), Point::new(2, 2)),
        ]
    );
    assert_eq!(
        got.clamped, 3,
        "one point in the first label, two in the second"
    );
    assert_eq!(got.first_clamped.as_deref(), Some("x.csv:1"));
    assert_eq!(got.merged_by_clamp, 0);
    // Without clamping (`--strict`) the same row is rejected, naming the line.
    let strict = ImportOptions::default();
    let e = import_csv(Path::new("x.csv"), text.as_bytes(), &strict, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("x.csv:1") && e.contains("outside"), "{e}");
    let e = import_csv(
        Path::new("x.csv"),
        b"a.png,a.png,10,8,(0,-2,3,0,1,1,0)\n",
        &strict,
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("x.csv:1") && e.contains("negative"), "{e}");
}

#[test]
fn header_columns_are_found_by_name_as_pandas_reads_them() {
    // pandas' to_csv writes its unnamed index first; another writer may reorder columns.
    let text = "\
,imageA_name,imageB_name,width,height,labels
0,a.png,b.png,10,10,\"(0,1,2,0,3,4,1);(0,5,5,1,6,6,0)\"
1,c.png,c.png,10,10,\"(0,1,1,0,2,2,-1)\"
";
    let labels = import_csv(
        Path::new("x.csv"),
        text.as_bytes(),
        &ImportOptions::default(),
        None,
    )
    .unwrap();
    assert_eq!(labels.len(), 3);
    assert_eq!(
        (labels[1].a.image.as_str(), labels[1].b.image.as_str()),
        ("a.png", "b.png")
    );
    assert_eq!(labels[2].kind, PairKind::Intra);
    let reordered = "labels,height,width,imageB_name,imageA_name,note\n\
                     \"(0,1,2,1,3,4,1)\",8,10,b.png,a.png,x\n";
    let labels = import_csv(
        Path::new("x.csv"),
        reordered.as_bytes(),
        &ImportOptions::default(),
        None,
    )
    .unwrap();
    assert_eq!((labels[0].a.image.as_str(), labels[0].a.h), ("a.png", 8));
    assert_eq!(labels[0].b.point(), Point::new(3, 4));
    let e = import_csv(
        Path::new("x.csv"),
        b"imageA_name,imageB_name,labels\n",
        &ImportOptions::default(),
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("x.csv:1") && e.contains("lacks column width"),
        "{e}"
    );
}

#[test]
fn import_with_images_fills_fingerprints_and_checks_sizes() {
    let mut table = ImageTable::new();
    table.insert("a.png".into(), (10, 10, "sha256:aa".into()));
    table.insert("b.png".into(), (10, 12, "sha256:bb".into()));
    let ok = "a.png,a.png,10,10,(0,1,2,0,3,4,1)\n";
    let l = import_csv(
        Path::new("x.csv"),
        ok.as_bytes(),
        &ImportOptions::default(),
        Some(&table),
    )
    .unwrap();
    assert_eq!(l[0].a.fp, "sha256:aa");
    let bad = "a.png,b.png,10,10,(0,1,2,1,3,4,1)\n";
    let e = import_csv(
        Path::new("x.csv"),
        bad.as_bytes(),
        &ImportOptions::default(),
        Some(&table),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("b.png is 10x12"), "{e}");
}
