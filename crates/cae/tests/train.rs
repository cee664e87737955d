//! Training: loss goes down, early stopping stops, checkpoints resume
//! exactly, augmentation keeps the target clean, and the features separate
//! synthetic fold stages.

use cae::synthetic::Scene;
use cae::{Augment, Cae, CaeConfig, Error, Frames, NearestCentroid, Split, TrainConfig, Trainer};

const SIZE: usize = 24;

fn tiny() -> CaeConfig {
    CaeConfig {
        height: SIZE,
        width: SIZE,
        conv_channels: vec![8, 8, 8],
        hidden: 32,
        features: 6,
        ..CaeConfig::default()
    }
}

fn quick(epochs: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        batch_size: 16,
        progress: false,
        seed: 3,
        augment: Augment {
            max_shift: 1,
            ..Augment::default()
        },
        ..TrainConfig::default()
    }
}

fn stage_data(per_stage: usize, seed: u64) -> (Vec<u8>, Vec<usize>) {
    Scene::new(SIZE, SIZE).stage_frames(per_stage, seed)
}

fn weights(cae: &Cae) -> Vec<Vec<f32>> {
    cae.params()
        .iter()
        .map(|p| {
            p.var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
        .collect()
}

#[test]
fn training_lowers_the_loss_and_writes_a_csv_log() {
    let dir = tempfile::tempdir().unwrap();
    let (px, _) = stage_data(16, 1);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let cae = Cae::new(tiny(), 0).unwrap();
    let csv = dir.path().join("loss.csv");
    let mut trainer = Trainer::new(
        &cae,
        TrainConfig {
            log_csv: Some(csv.clone()),
            adam: cae::AdamConfig {
                lr: 3e-3,
                ..Default::default()
            },
            ..quick(6)
        },
    )
    .unwrap();
    let split = Split::random(frames.len(), 0.25, 0).unwrap();
    assert_eq!(split.val().len(), 24);
    let before = cae
        .reconstruction_mse(&frames, Some(split.val()), 64)
        .unwrap();
    let report = trainer.fit(&cae, &frames, &split).unwrap();
    assert_eq!(report.epochs_run, 6);
    assert_eq!(report.history.len(), 6);
    assert!(!report.stopped_early);
    let after = cae
        .reconstruction_mse(&frames, Some(split.val()), 64)
        .unwrap();
    assert!(after < 0.8 * before, "validation MSE {before} -> {after}");
    let h = &report.history;
    assert!(h.last().unwrap().train_loss < h[0].train_loss);
    assert!(h.iter().all(|r| r.val_loss.is_some()));
    assert_eq!(
        trainer.optimizer().steps(),
        6 * 5,
        "72 training frames in batches of 16: 5 steps per epoch"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        "epoch,step,train_loss,val_loss,best_loss,improved,seconds"
    );
    assert_eq!(lines.len(), 7);
    assert!(lines[6].starts_with("6,30,"));
}

#[test]
fn early_stopping_stops() {
    let (px, _) = stage_data(4, 2);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let cae = Cae::new(tiny(), 0).unwrap();
    // No later epoch can beat the first by a whole unit of MSE.
    let cfg = TrainConfig {
        patience: Some(2),
        min_delta: 1.0,
        ..quick(50)
    };
    let mut trainer = Trainer::new(&cae, cfg).unwrap();
    let report = trainer
        .fit(
            &cae,
            &frames,
            &Split::random(frames.len(), 0.25, 1).unwrap(),
        )
        .unwrap();
    assert!(report.stopped_early);
    assert_eq!(report.history.len(), 3);
    assert_eq!(report.best_epoch, 1);
    assert_eq!(
        report
            .history
            .iter()
            .map(|r| r.improved)
            .collect::<Vec<_>>(),
        [true, false, false]
    );
    // Fitting again does nothing: the run has stopped.
    let again = trainer
        .fit(&cae, &frames, &Split::all(frames.len()))
        .unwrap();
    assert_eq!(again.epochs_run, 0);
}

#[test]
fn restore_best_puts_back_the_best_epoch() {
    let (px, _) = stage_data(4, 2);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let split = Split::random(frames.len(), 0.25, 1).unwrap();
    let cae = Cae::new(tiny(), 0).unwrap();
    let mut trainer = Trainer::new(
        &cae,
        TrainConfig {
            restore_best: true,
            ..quick(5)
        },
    )
    .unwrap();
    let report = trainer.fit(&cae, &frames, &split).unwrap();
    let val = cae
        .reconstruction_mse(&frames, Some(split.val()), 64)
        .unwrap();
    assert!(
        (val - report.best_loss).abs() < 1e-6,
        "{val} vs best {}",
        report.best_loss
    );
}

#[test]
fn checkpoints_resume_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let (px, _) = stage_data(6, 3);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let split = Split::random(frames.len(), 0.2, 2).unwrap();
    let cfg = |epochs, ck: &str| TrainConfig {
        checkpoint: Some(dir.path().join(ck)),
        restore_best: false,
        ..quick(epochs)
    };

    let straight = Cae::new(tiny(), 5).unwrap();
    let mut t = Trainer::new(&straight, cfg(4, "straight.ck")).unwrap();
    let full = t.fit(&straight, &frames, &split).unwrap();

    let first = Cae::new(tiny(), 5).unwrap();
    let mut t = Trainer::new(&first, cfg(2, "split.ck")).unwrap();
    t.fit(&first, &frames, &split).unwrap();
    drop((t, first));

    let mut resumed = Cae::new(tiny(), 77).unwrap(); // weights come from the checkpoint
    let mut t = Trainer::resume(
        &mut resumed,
        dir.path().join("split.ck"),
        cfg(4, "split.ck"),
    )
    .unwrap();
    assert_eq!(t.epoch(), 2);
    assert_eq!(t.optimizer().steps(), full.history[1].step);
    let rest = t.fit(&resumed, &frames, &split).unwrap();
    assert_eq!(rest.epochs_run, 2);
    assert_eq!(rest.history.len(), 4);
    for (a, b) in full.history.iter().zip(&rest.history) {
        assert_eq!(a.train_loss, b.train_loss, "epoch {}", a.epoch);
        assert_eq!(a.val_loss, b.val_loss, "epoch {}", a.epoch);
    }
    assert_eq!(
        weights(&straight),
        weights(&resumed),
        "resumed training ends with the same weights"
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        names.len(),
        2,
        "only the two checkpoints, no temporary files: {names:?}"
    );
}

#[test]
fn resume_rejects_mismatched_or_truncated_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.ck");
    let (px, _) = stage_data(3, 4);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let cae = Cae::new(tiny(), 0).unwrap();
    let mut t = Trainer::new(
        &cae,
        TrainConfig {
            checkpoint: Some(path.clone()),
            ..quick(1)
        },
    )
    .unwrap();
    t.fit(&cae, &frames, &Split::all(frames.len())).unwrap();

    let mut other = Cae::new(
        CaeConfig {
            hidden: 16,
            ..tiny()
        },
        0,
    )
    .unwrap();
    assert!(matches!(
        Trainer::resume(&mut other, &path, quick(2)),
        Err(Error::CheckpointMismatch { .. })
    ));
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.ck");
    std::fs::write(&cut, &bytes[..bytes.len() - 100]).unwrap();
    let mut same = Cae::new(tiny(), 0).unwrap();
    assert!(matches!(
        Trainer::resume(&mut same, &cut, quick(2)),
        Err(Error::Truncated { .. })
    ));
    // A weights file is not a checkpoint.
    let model = dir.path().join("model.safetensors");
    cae.save(&model).unwrap();
    assert!(matches!(
        Trainer::resume(&mut same, &model, quick(2)),
        Err(Error::Corrupt { .. })
    ));
}

#[test]
fn training_is_deterministic_and_rejects_bad_settings() {
    let (px, _) = stage_data(3, 5);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    let run = || {
        let cae = Cae::new(tiny(), 1).unwrap();
        let mut t = Trainer::new(&cae, quick(2)).unwrap();
        t.fit(&cae, &frames, &Split::all(frames.len())).unwrap();
        weights(&cae)
    };
    assert_eq!(run(), run());
    let cae = Cae::new(tiny(), 1).unwrap();
    assert!(matches!(
        Trainer::new(
            &cae,
            TrainConfig {
                batch_size: 1,
                ..quick(1)
            }
        ),
        Err(Error::Config(_))
    ));
    let bad_aug = TrainConfig {
        augment: Augment {
            hue: 0.9,
            ..Augment::default()
        },
        ..quick(1)
    };
    assert!(matches!(Trainer::new(&cae, bad_aug), Err(Error::Config(_))));
    let mut t = Trainer::new(&cae, quick(1)).unwrap();
    assert!(matches!(
        t.fit(&cae, &frames, &Split::new(vec![], vec![0])),
        Err(Error::Empty(_))
    ));
    assert!(matches!(
        t.fit(&cae, &frames, &Split::new(vec![0, 999], vec![])),
        Err(Error::FrameIndex { .. })
    ));
    let px16 = vec![0u8; 4 * 16 * 16 * 3];
    let wrong = Frames::new(&px16, 16, 16, 3).unwrap();
    assert!(matches!(
        t.fit(&cae, &wrong, &Split::all(4)),
        Err(Error::ImageSize { .. })
    ));
}

#[test]
fn augmentation_changes_the_input_never_the_target_and_never_flips() {
    // Left half dark, right half bright.
    let (h, w) = (SIZE, SIZE);
    let mut px = vec![0u8; 4 * h * w * 3];
    for n in 0..4 {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    px[((n * h + y) * w + x) * 3 + c] = if x < w / 2 { 30 } else { 220 };
                }
            }
        }
    }
    let frames = Frames::new(&px, h, w, 3).unwrap();
    let aug = Augment {
        max_shift: 3,
        ..Augment::default()
    };
    let idx = [0, 1, 2, 3];
    let (input, target) = frames
        .to_augmented_tensors(&idx, &[1, 2, 3, 4], &aug)
        .unwrap();
    let clean = frames.to_tensor(&idx).unwrap();
    let t = target.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(t, clean.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert_ne!(t, input.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let v: Vec<Vec<Vec<Vec<f32>>>> = (0..4)
        .map(|n| input.get(n).unwrap().to_vec3::<f32>().unwrap())
        .collect();
    for img in &v {
        for ch in img {
            let left: f32 = ch.iter().map(|row| row[..w / 4].iter().sum::<f32>()).sum();
            let right: f32 = ch
                .iter()
                .map(|row| row[3 * w / 4..].iter().sum::<f32>())
                .sum();
            assert!(left < right, "the dark side stays on the left");
        }
    }
}

/// The quality machinery on synthetic fold stages: features from a CAE
/// trained without labels separate the six stages on held-out frames
/// (nearest centroid), and the held-out reconstruction error is small.
#[test]
fn features_separate_synthetic_fold_stages() {
    let (px, labels) = stage_data(40, 11);
    let frames = Frames::new(&px, SIZE, SIZE, 3).unwrap();
    // Frames are interleaved by stage; hold out the last 10 of each stage.
    let (val, train): (Vec<usize>, Vec<usize>) = (0..frames.len()).partition(|&i| i >= 30 * 6);
    let cae = Cae::new(tiny(), 2).unwrap();
    let mut trainer = Trainer::new(&cae, TrainConfig { ..quick(30) }).unwrap();
    let split = Split::new(train.clone(), val.clone());
    let report = trainer.fit(&cae, &frames, &split).unwrap();
    let mse = cae.reconstruction_mse(&frames, Some(&val), 64).unwrap();
    assert!(
        mse < 0.01,
        "held-out reconstruction MSE {mse} (history {:?})",
        report.history.last()
    );
    let f = cae.features(&frames, 64).unwrap();
    let dim = cae.config().features;
    let pick = |idx: &[usize]| -> (Vec<f32>, Vec<usize>) {
        (
            idx.iter()
                .flat_map(|&i| f[i * dim..(i + 1) * dim].to_vec())
                .collect(),
            idx.iter().map(|&i| labels[i]).collect(),
        )
    };
    let (ft, lt) = pick(&train);
    let (fv, lv) = pick(&val);
    let nc = NearestCentroid::fit(&ft, dim, &lt).unwrap();
    let sep = nc.evaluate(&fv, &lv).unwrap();
    assert!(
        sep.accuracy >= 0.95,
        "held-out nearest-centroid accuracy {} ({:?})",
        sep.accuracy,
        sep.confusion
    );
}
