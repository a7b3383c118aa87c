//! `wrizz export --format wrizz-csv` and `wrizz import` round trips through the real binary.

mod common;
use common::*;
use wrizz::labels::files::{read_labels_file, write_labels_file};
use wrizz::labels::format::{Answer, Ordinal, PairKind, PairLabel};
use wrizz::labels::plan::{Plan, PlanSettings};

fn labels_for(plan: &Plan) -> Vec<PairLabel> {
    plan.pairs
        .iter()
        .enumerate()
        .map(|(i, p)| PairLabel {
            pair: p.id.clone(),
            kind: p.kind,
            a: p.a.clone(),
            b: p.b.clone(),
            answer: Answer::Ordinal(Ordinal::from_t((i % 3) as i8 - 1).unwrap()),
            annotator: "ann".into(),
            time: "2026-12-13T06:00:00.000Z".into(),
            shown_ms: 1,
            repeat: false,
        })
        .collect()
}

type CsvFields = (String, u32, u32, String, u32, u32, u32, u32, i8, PairKind);

fn csv_fields(l: &PairLabel) -> CsvFields {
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
fn json_to_csv_to_json_keeps_every_csv_field() {
    let t = tempfile::tempdir().unwrap();
    let images = t.path().join("images");
    write_pngs(&images, 7, 24, 16);
    let plan = Plan::for_directory(&images, PlanSettings::default()).unwrap();
    let labels = labels_for(&plan);
    let merged = t.path().join("merged.json");
    write_labels_file(&merged, &labels).unwrap();

    let csv = t.path().join("train_labels.csv");
    let out = ok(&["export", "--format", "wrizz-csv", s(&merged), "-o", s(&csv)]);
    // 7 images: 3 couples give full rows, the odd image's intra label a row of its own.
    assert!(
        out.contains("wrote 10 labels in 4 rows") && out.contains("3 full rows of 3, 1 partial"),
        "{out}"
    );
    assert!(out.contains("rows of their own"), "{out}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(
        text.starts_with("imageA_name,imageB_name,width,height,labels\n"),
        "{text}"
    );
    assert_eq!(text.lines().count(), 5);

    let back = t.path().join("labels.json");
    ok(&["import", s(&csv), "-o", s(&back)]);
    let imported = read_labels_file(&back).unwrap();
    let mut want: Vec<CsvFields> = labels.iter().map(csv_fields).collect();
    let mut got: Vec<CsvFields> = imported.iter().map(csv_fields).collect();
    want.sort();
    got.sort();
    assert_eq!(got, want);
    assert!(imported
        .iter()
        .all(|l| l.annotator == "import" && l.a.fp.is_empty()));

    // With --images the fingerprints are filled in, and validate accepts the result.
    let filled = t.path().join("filled.json");
    ok(&[
        "import",
        s(&csv),
        "-o",
        s(&filled),
        "--images",
        s(&images),
        "--annotator",
        "paper",
    ]);
    let filled_labels = read_labels_file(&filled).unwrap();
    assert!(filled_labels.iter().all(|l| l.annotator == "paper"));
    for (l, orig) in filled_labels.iter().zip({
        let mut o = labels.clone();
        o.sort_by(|x, y| x.pair.cmp(&y.pair));
        o
    }) {
        assert_eq!(
            (&l.pair, &l.a.fp, &l.b.fp),
            (&orig.pair, &orig.a.fp, &orig.b.fp)
        );
    }
    ok(&[
        "validate",
        s(&back),
        s(&filled),
        s(&csv),
        "--images",
        s(&images),
    ]);

    // Export of the import gives the same CSV.
    let again = t.path().join("again.csv");
    ok(&["export", s(&back), "-o", s(&again)]);
    assert_eq!(std::fs::read_to_string(&again).unwrap(), text);
}

#[test]
fn import_takes_bracket_and_quote_variants_and_names_bad_lines() {
    let t = tempfile::tempdir().unwrap();
    let csv = t.path().join("in.csv");
    std::fs::write(
        &csv,
        "imageA_name,imageB_name,width,height,labels\n\
         a.png,b.png,10,10,\"[0,1,2,0,3,4,1];[1,1,1,1,5,5,0]\"\n\
         a.png,b.png,10,10,(0,1,2,1,3,4,-1)\n\
         c.png,c.png,10,10,\"(0,1,1,0,9,9,1)\"\n",
    )
    .unwrap();
    let out_path = t.path().join("out.json");
    ok(&["import", s(&csv), "-o", s(&out_path)]);
    let labels = read_labels_file(&out_path).unwrap();
    assert_eq!(labels.len(), 4);
    assert_eq!(
        labels.iter().filter(|l| l.kind == PairKind::Cross).count(),
        1
    );

    std::fs::write(
        &csv,
        "imageA_name,imageB_name,width,height,labels\na.png,b.png,10,10,\"(0,1,2,0,3,40,1)\"\n",
    )
    .unwrap();
    let err = fails(&["import", s(&csv), "-o", s(&out_path), "--strict"]);
    assert!(err.contains("in.csv:2") && err.contains("outside"), "{err}");
    // The earlier output is untouched.
    assert_eq!(read_labels_file(&out_path).unwrap().len(), 4);
    let err = fails(&["merge", s(&csv), "-o", s(&out_path)]);
    assert!(err.contains("wrizz import"), "{err}");
}

#[test]
fn authors_csv_layout_imports_with_border_points_clamped() {
    // The layout the reference's dataset.py reads with pandas (columns by name; here with the
    // unnamed index column pandas' to_csv writes), `(i,x,y,j,x,y,t)` tuples joined by ';'. Two
    // points sit on the border (x = width, y = height), as annotation tools may give them; the
    // reference clamps them to width - 1 and height - 1.
    let t = tempfile::tempdir().unwrap();
    let csv = t.path().join("train.csv");
    std::fs::write(
        &csv,
        ",imageA_name,imageB_name,width,height,labels\n\
         0,creek/00001.png,creek/00002.png,688,550,\"(0,12,400,0,300,500,1);(1,40,410,1,688,520,0);(0,100,450,1,200,550,-1)\"\n\
         1,park/00007.png,park/00007.png,688,550,\"(0,5,5,0,600,540,1)\"\n",
    )
    .unwrap();
    let out = t.path().join("labels.json");
    let o = wrizz(&["import", s(&csv), "-o", s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The note goes to stderr, as merge's and export's do; stdout is the summary.
    let msg = stderr(&o);
    assert!(!stdout(&o).contains("clamped"), "{}", stdout(&o));
    assert!(
        msg.contains("note: clamped 2 points on or past the border")
            && msg.contains("train.csv:2")
            && msg.contains("--strict"),
        "{msg}"
    );
    let labels = read_labels_file(&out).unwrap();
    assert_eq!(labels.len(), 4);
    let find = |image: &str, x: u32| {
        labels
            .iter()
            .find(|l| l.a.image == image && l.a.x == x)
            .unwrap_or_else(|| panic!("no label from {image} x {x}: {labels:?}"))
    };
    assert_eq!(
        (
            find("creek/00002.png", 40).b.x,
            find("creek/00002.png", 40).b.y
        ),
        (687, 520)
    );
    let cross = find("creek/00001.png", 100);
    assert_eq!(
        (cross.kind, cross.b.image.as_str(), cross.b.y),
        (PairKind::Cross, "creek/00002.png", 549)
    );
    assert_eq!(cross.answer, Answer::Ordinal(Ordinal::AMore));
    assert_eq!(find("park/00007.png", 5).kind, PairKind::Intra);
    // --strict keeps the old rejection, naming the line.
    let err = fails(&[
        "import",
        s(&csv),
        "-o",
        s(&t.path().join("x.json")),
        "--strict",
    ]);
    assert!(
        err.contains("train.csv:2") && err.contains("outside"),
        "{err}"
    );
}
