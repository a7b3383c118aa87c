//! The trainer's tests: a tiny run learns, a diverging one stops clearly, streaming equals the
//! cache.

use super::*;
use crate::train::data::Size;

#[test]
fn non_finite_loss_error_is_clear() {
    let e = non_finite_loss(f64::NAN, 2, 5, Path::new("runs/x")).to_string();
    assert!(
        e.contains("NaN") && e.contains("epoch 2") && e.contains("--lr") && e.contains("runs/x"),
        "{e}"
    );
}

#[test]
fn tiny_run_lowers_loss_and_hdr_on_its_own_pairs() {
    use crate::labels::plan::PlanSettings;
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("labels.json");
    let settings = PlanSettings {
        seed: 3,
        intra_per_image: 12,
        cross_per_image_pair: 6,
        bottom_bias: 0.5,
        ..Default::default()
    };
    let (images, _) = crate::train::demo::make_labeled_set(
        &dir.path().join("set"),
        &labels,
        6,
        (48, 32),
        3,
        settings,
    )
    .unwrap();
    let mut cfg = TrainConfig::new(images.clone(), vec![labels.clone()], dir.path().join("run"));
    cfg.val_labels = vec![labels.clone()];
    cfg.size = Size {
        height: 32,
        width: 48,
    };
    cfg.epochs = 12;
    cfg.batch = 1;
    cfg.mean_teacher = false;
    cfg.augment = false;
    cfg.progress = false;
    cfg.seed = 5;
    let untrained = dir.path().join("untrained.safetensors");
    crate::train::demo::save_untrained(&untrained, cfg.size, cfg.seed).unwrap();
    let summary = train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {}).unwrap();
    assert_eq!(summary.epochs_done, 12);
    let losses = &summary.epoch_losses;
    assert!(
        losses.last().unwrap() < &(losses[0] * 0.8),
        "loss did not fall: {losses:?}"
    );
    let reports = infer::eval_checkpoints(
        &[untrained, summary.best_path.clone()],
        &images,
        &[labels],
        Device::Cpu,
    )
    .unwrap();
    let before = reports[0].1.table_i.all.unwrap();
    let after = reports[1].1.table_i.all.unwrap();
    assert!(
        after < before - 0.05,
        "HDR {before} -> {after}, losses {losses:?}"
    );
}

#[test]
fn diverging_run_stops_with_a_clear_error() {
    use crate::labels::plan::PlanSettings;
    let dir = tempfile::tempdir().unwrap();
    let labels = dir.path().join("labels.json");
    let settings = PlanSettings {
        seed: 1,
        intra_per_image: 4,
        ..Default::default()
    };
    let (images, _) = crate::train::demo::make_labeled_set(
        &dir.path().join("set"),
        &labels,
        4,
        (48, 32),
        1,
        settings,
    )
    .unwrap();
    let mut cfg = TrainConfig::new(images, vec![labels], dir.path().join("run"));
    cfg.size = Size {
        height: 32,
        width: 48,
    };
    cfg.epochs = 5;
    cfg.batch = 1;
    cfg.val_fraction = 0.0;
    cfg.progress = false;
    // Adam moves every weight by about lr per step: 1e30 overflows float32 within a step or two.
    cfg.lr = 1e30;
    let err = train(&cfg, Arc::new(AtomicBool::new(false)), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("training loss became"), "{err}");
    assert!(err.contains("--lr"), "{err}");
}

/// Also: a run that saves only at its end (the scaling study's) trains the same, and really
/// has nothing saved when its last epoch is reported.
#[test]
fn streamed_images_and_end_only_checkpoints_train_exactly_like_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = crate::train::test_support::tiny_run(dir.path());
    let mut run = |budget: u64, out: &str| {
        cfg.cache_budget = Some(budget);
        cfg.checkpoint_each_epoch = budget == u64::MAX;
        cfg.out = dir.path().join(out);
        let last = cfg.out.join("last.json");
        let lines = std::sync::Mutex::new(Vec::new());
        let s = train(&cfg, Arc::new(AtomicBool::new(false)), &|m| {
            let saved = last.exists();
            let mut lines = lines.lock().unwrap();
            if m.starts_with("epoch 2/2") {
                lines.push(format!("epoch 1 saved: {saved}"));
            }
            lines.push(m)
        })
        .unwrap();
        (s, lines.into_inner().unwrap().join("\n"))
    };
    let (cached, said_cached) = run(u64::MAX, "cached");
    let (streamed, said_streamed) = run(0, "streamed");
    assert!(
        said_cached.contains("cached 6 images") && said_cached.contains("(reference resize)"),
        "{said_cached}"
    );
    assert!(said_cached.contains("epoch 1 saved: true"), "{said_cached}");
    assert!(
        said_streamed.contains("epoch 1 saved: false"),
        "{said_streamed}"
    );
    assert!(
        said_streamed.contains("streaming training images"),
        "{said_streamed}"
    );
    // Sizes in the unit that shows them: 6 images of 32x48 RGB are 27 KB, not "0 MB".
    assert!(
        said_streamed
            .contains("caching the 6 images at 32x48 would take 27 KB, over the 0 B budget"),
        "{said_streamed}"
    );
    assert_eq!(cached.epoch_losses.len(), 2);
    assert_eq!(cached.epoch_losses, streamed.epoch_losses);
    assert_eq!(cached.best, streamed.best);
    let (a, b) = (
        crate::train::test_support::tensors(&cached.best_path),
        crate::train::test_support::tensors(&streamed.best_path),
    );
    assert_eq!(a.len(), b.len());
    for (name, t) in &a {
        assert!(t.equal(&b[name]), "{name} differs");
    }
}
