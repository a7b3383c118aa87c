//! The real binary's answers to inputs it cannot take: an image given to `label` where a plan or
//! folder goes (any build), and, in the label-only build (`cargo test --no-default-features`),
//! the libtorch commands and `label --model`, refused at once with what to do instead.

mod common;

#[test]
fn an_image_given_to_label_is_named_as_an_image() {
    let tmp = tempfile::tempdir().unwrap();
    let set = tmp.path().join("set");
    common::write_pngs(&set, 2, 16, 12);
    let err = common::fails(&["label", common::s(&set.join("img00.png")), "-n", "x"]);
    assert!(
        err.contains("img00.png is an image, not a plan")
            && err.contains(&format!("wrizz label {}", set.display()))
            && err.contains("plan file"),
        "{err}"
    );
    assert!(!err.contains("expected value"), "{err}");
}

#[cfg(not(feature = "train"))]
mod label_only {
    use super::common;

    #[test]
    fn libtorch_commands_are_marked_in_help_and_refused_before_their_flags() {
        // train, eval, predict, export-model, study and demo (bench-train is hidden), however the
        // help wraps.
        let help = common::ok(&["--help"]);
        let flat = help.split_whitespace().collect::<Vec<_>>().join(" ");
        assert_eq!(
            flat.matches("(not in this build: needs libtorch").count(),
            6,
            "{help}"
        );
        for args in [
            &["train"][..],
            &["eval"],
            &["demo", "--out", "d"],
            &["export-model", "-o", "m.pt"],
        ] {
            let o = common::wrizz(args);
            let err = common::stderr(&o);
            assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
            assert!(err.contains("rebuild with default features"), "{err}");
            assert!(!err.contains("required"), "{err}");
        }
    }

    #[test]
    fn label_model_is_refused_at_start() {
        let tmp = tempfile::tempdir().unwrap();
        let set = tmp.path().join("set");
        common::write_pngs(&set, 4, 32, 24);
        let plan = tmp.path().join("plan.json");
        common::ok(&["plan", common::s(&set), "-o", common::s(&plan)]);
        let err = common::fails(&["label", common::s(&plan), "-n", "c", "--model", "runs/r1"]);
        assert!(
            err.contains("Drop --model") && err.contains("--select random --budget N"),
            "{err}"
        );
        assert!(!err.contains("comes after them"), "{err}");
    }
}
