//! The trainer's contract: reproducibility, exact resume, early stopping,
//! optimizers, clipping, loss weights, logs, recognition and PCA.

mod common;

use common::*;
use mtrnn::{
    pca_group, recognise, EarlyStopping, InitMode, InitialState, LrSchedule, MixSchedule, Mtrnn,
    MtrnnConfig, Optimizer, RecognitionConfig, Sequence, TrainConfig, Trainer, WeightAverage,
};

fn noisy_minibatch_config(seed: u64) -> TrainConfig {
    TrainConfig {
        epochs: 20,
        batch_size: Some(2),
        optimizer: Optimizer::adam(0.01),
        clip_grad_norm: Some(0.5),
        input_noise_std: 0.02,
        noise_groups: vec!["motor".into()],
        mix: MixSchedule::constant(0.4, &[]).with_external(&["instr"]),
        seed,
        ..Default::default()
    }
}

fn params(m: &Mtrnn<f32>) -> Vec<u32> {
    m.weights()
        .iter()
        .chain(m.bias())
        .chain(m.initial_states())
        .map(|x| x.to_bits())
        .collect()
}

fn data5() -> Vec<Sequence<f32>> {
    wave_data::<f32>(3, &[40, 33, 27, 40, 19], 8)
}

#[test]
fn a_seed_makes_a_run_bit_reproducible_and_thread_independent() {
    let data = data5();
    let run = |seed: u64, threads: usize| {
        let model = Mtrnn::<f32>::new(small_config(5), 3).unwrap();
        let mut t = Trainer::new(
            model,
            TrainConfig {
                threads,
                chunks: 3,
                ..noisy_minibatch_config(seed)
            },
        )
        .unwrap();
        t.fit(&data, None).unwrap();
        params(t.model())
    };
    let a = run(7, 1);
    assert_eq!(a, run(7, 1), "same seed, same bits");
    assert_eq!(a, run(7, 2), "thread count does not change the result");
    assert_ne!(a, run(8, 1), "another seed draws other noise and batches");
}

#[test]
fn a_fit_driven_epoch_by_epoch_across_threads_equals_fit() {
    // Two trainers taking turns on fresh threads, an epoch at a time, as an
    // ensemble's members do on fewer cores: each ends where its own `fit`
    // ends, with the same history, and its log has the same rows.
    let data = data5();
    let dir = tempfile::tempdir().unwrap();
    let trainer = |seed: u64, log: &str| {
        let cfg = TrainConfig {
            threads: 1,
            early_stopping: Some(EarlyStopping {
                patience: 4,
                min_delta: 0.0,
            }),
            log_csv: Some(dir.path().join(log)),
            ..noisy_minibatch_config(seed)
        };
        Trainer::new(Mtrnn::<f32>::new(small_config(5), 3).unwrap(), cfg).unwrap()
    };
    let (mut a, mut b) = (trainer(7, "a.csv"), trainer(8, "b.csv"));
    let ra = a.fit(&data, None).unwrap();
    let rb = b.fit(&data, None).unwrap();

    let (mut a2, mut b2) = (trainer(7, "a2.csv"), trainer(8, "b2.csv"));
    let mut runs = vec![
        a2.begin_fit(&data, None).unwrap(),
        b2.begin_fit(&data, None).unwrap(),
    ];
    let mut turns = 0;
    while runs.iter().any(|r| !r.done()) {
        for run in runs.iter_mut() {
            std::thread::scope(|s| {
                s.spawn(|| run.epoch().unwrap());
            });
            turns += 1;
        }
    }
    assert!(turns >= 2 * ra.history.len().max(rb.history.len()));
    assert!(!runs[0].epoch().unwrap(), "a finished run trains no more");
    let reports: Vec<_> = runs.into_iter().map(|r| r.finish().unwrap()).collect();
    for (r, (straight, name)) in reports.iter().zip([(&ra, "a"), (&rb, "b")]) {
        assert_eq!(r.history, straight.history, "{name}: the same epochs");
        assert_eq!(r.epochs_completed, straight.epochs_completed);
        assert_eq!(r.best, straight.best);
        assert_eq!(r.stopped_early, straight.stopped_early);
        let rows = |f: &str| -> Vec<String> {
            std::fs::read_to_string(dir.path().join(f))
                .unwrap()
                .lines()
                .map(|l| l.rsplit_once(',').unwrap().0.to_string())
                .collect()
        };
        assert_eq!(rows(&format!("{name}2.csv")), rows(&format!("{name}.csv")));
    }
    assert_eq!(params(a2.model()), params(a.model()));
    assert_eq!(params(b2.model()), params(b.model()));
}

#[test]
fn a_resumed_run_continues_exactly() {
    let data = data5();
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck.safetensors");
    let model = Mtrnn::<f32>::new(small_config(5), 3).unwrap();
    let mut straight = Trainer::new(model.clone(), noisy_minibatch_config(1)).unwrap();
    straight.fit(&data, None).unwrap();

    let mut first = Trainer::new(
        model,
        TrainConfig {
            epochs: 9,
            ..noisy_minibatch_config(1)
        },
    )
    .unwrap();
    first.fit(&data, None).unwrap();
    first.save_checkpoint(&ck).unwrap();
    drop(first);
    let mut resumed = Trainer::<f32>::resume(&ck, Some(noisy_minibatch_config(1))).unwrap();
    assert_eq!(resumed.epochs_completed(), 9);
    let report = resumed.fit(&data, None).unwrap();
    assert_eq!(report.history.len(), 11);
    assert_eq!(params(resumed.model()), params(straight.model()));
}

#[test]
fn a_weight_average_is_the_mean_of_the_last_epochs_and_resumes_exactly() {
    let data = data5();
    let model = Mtrnn::<f32>::new(small_config(5), 3).unwrap();
    // The iterates of the plain run, epoch by epoch (an epoch's arithmetic
    // does not depend on the average).
    let mut plain = Trainer::new(model.clone(), noisy_minibatch_config(4)).unwrap();
    let mut iterates = Vec::new();
    for _ in 0..20 {
        plain.train_epoch(&data).unwrap();
        let m = plain.model();
        let p: Vec<f64> = m
            .weights()
            .iter()
            .chain(m.bias())
            .chain(m.initial_states())
            .map(|&x| x as f64)
            .collect();
        iterates.push(p);
    }
    let cfg = TrainConfig {
        average: Some(WeightAverage { start: 0.5 }),
        ..noisy_minibatch_config(4)
    };
    let mut avg = Trainer::new(model.clone(), cfg.clone()).unwrap();
    let report = avg.fit(&data, None).unwrap();
    assert_eq!(report.epochs_completed, 20);
    assert_eq!(avg.averaged_epochs(), 10, "epochs 11 to 20 of 20");
    let got: Vec<f64> = avg
        .model()
        .weights()
        .iter()
        .chain(avg.model().bias())
        .chain(avg.model().initial_states())
        .map(|&x| x as f64)
        .collect();
    assert_eq!(
        params(&avg.weight_average().unwrap()),
        params(avg.model()),
        "the model ends with the average"
    );
    let last = iterates.last().unwrap();
    let mut moved = 0.0f64;
    for (i, g) in got.iter().enumerate() {
        let mean = iterates[10..].iter().map(|p| p[i]).sum::<f64>() / 10.0;
        assert!(
            (g - mean).abs() <= 1e-5 * (1.0 + mean.abs()),
            "parameter {i}: {g} vs {mean}"
        );
        moved = moved.max((g - last[i]).abs());
    }
    assert!(
        moved > 1e-4,
        "the average differs from the last iterate ({moved})"
    );

    // Stopped after 15 epochs, checkpointed and resumed: the same bits.
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck.safetensors");
    let mut first = Trainer::new(model, cfg.clone()).unwrap();
    {
        let mut run = first.begin_fit(&data, None).unwrap();
        for _ in 0..15 {
            assert!(run.epoch().unwrap());
        }
    }
    assert_eq!(first.averaged_epochs(), 5);
    first.save_checkpoint(&ck).unwrap();
    let mut resumed = Trainer::<f32>::resume(&ck, None).unwrap();
    assert_eq!(resumed.averaged_epochs(), 5);
    resumed.fit(&data, None).unwrap();
    assert_eq!(params(resumed.model()), params(avg.model()));

    // Bad settings are errors.
    let bad = |average: WeightAverage, restore_best: bool| {
        let cfg = TrainConfig {
            average: Some(average),
            restore_best,
            ..noisy_minibatch_config(4)
        };
        Trainer::new(Mtrnn::<f32>::new(small_config(5), 3).unwrap(), cfg).is_err()
    };
    assert!(bad(WeightAverage { start: 1.0 }, false));
    assert!(bad(WeightAverage { start: f64::NAN }, false));
    assert!(bad(WeightAverage { start: 0.5 }, true));
    assert!(!bad(WeightAverage { start: 0.0 }, false));
}

#[test]
fn checkpoints_are_written_during_fit_and_resume() {
    let data = data5();
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("run.ckpt");
    let cfg = TrainConfig {
        checkpoint: Some(ck.clone()),
        checkpoint_every: 5,
        epochs: 12,
        ..noisy_minibatch_config(2)
    };
    let mut t = Trainer::new(Mtrnn::<f32>::new(small_config(5), 1).unwrap(), cfg.clone()).unwrap();
    t.fit(&data, None).unwrap();
    let r = Trainer::<f32>::resume(&ck, None).unwrap();
    assert_eq!(r.epochs_completed(), 12);
    assert_eq!(params(r.model()), params(t.model()));
    assert_eq!(r.config(), &cfg);
    // A checkpoint also loads as a plain model.
    assert_eq!(params(&Mtrnn::<f32>::load(&ck).unwrap()), params(t.model()));
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "atomic writes leave no temp files");
}

#[test]
fn early_stopping_really_stops_and_restores_the_best() {
    let data = data5();
    let val = wave_data::<f32>(3, &[30], 99);
    // A learning rate so large that the validation loss gets worse.
    let cfg = TrainConfig {
        epochs: 500,
        optimizer: Optimizer::sgd(5.0),
        early_stopping: Some(EarlyStopping {
            patience: 4,
            min_delta: 0.0,
        }),
        restore_best: true,
        mix: MixSchedule::teacher_forcing(),
        ..Default::default()
    };
    let mut t = Trainer::new(Mtrnn::<f32>::new(small_config(5), 4).unwrap(), cfg).unwrap();
    let report = t.fit(&data, Some(&val)).unwrap();
    assert!(report.stopped_early);
    assert!(
        report.epochs_completed < 500,
        "stopped after {} epochs",
        report.epochs_completed
    );
    let (best, best_epoch) = report.best.unwrap();
    assert_eq!(report.epochs_completed, best_epoch + 1 + 4);
    let now = t.evaluate(&val).unwrap();
    assert!(
        (now - best).abs() <= 1e-12 * best.max(1.0),
        "restored {now} vs best {best}"
    );
    // A further fit does nothing: the run has stopped.
    let again = t.fit(&data, Some(&val)).unwrap();
    assert!(again.history.is_empty());
}

#[test]
fn sgd_and_adam_both_descend_and_clipping_bounds_the_step() {
    let data = data5();
    for opt in [
        Optimizer::sgd(3.0),
        Optimizer::Sgd {
            lr: 0.5,
            momentum: 0.9,
        },
        Optimizer::adam(0.01),
    ] {
        let mut t = Trainer::new(
            Mtrnn::<f32>::new(small_config(5), 2).unwrap(),
            TrainConfig {
                epochs: 60,
                optimizer: opt.clone(),
                ..Default::default()
            },
        )
        .unwrap();
        let r = t.fit(&data, None).unwrap();
        let (first, last) = (
            r.history[0].train_loss,
            r.history.last().unwrap().train_loss,
        );
        eprintln!("{opt:?}: {first:.4} -> {last:.4}");
        assert!(last < 0.95 * first, "{opt:?}: {first} -> {last}");
    }
    let model = Mtrnn::<f32>::new(small_config(5), 2).unwrap();
    let before = model.weights().to_vec();
    let mut t = Trainer::new(
        model,
        TrainConfig {
            epochs: 1,
            optimizer: Optimizer::sgd(1.0),
            clip_grad_norm: Some(1e-3),
            ..Default::default()
        },
    )
    .unwrap();
    t.fit(&data, None).unwrap();
    let step: f64 = t
        .model()
        .weights()
        .iter()
        .zip(&before)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(step <= 1.0001e-3, "clipped step {step}");
}

#[test]
fn a_zero_loss_weight_removes_a_channel_group_from_the_loss() {
    let data = wave_data::<f64>(3, &[20, 15], 4);
    let model = Mtrnn::<f64>::new(small_config(2), 9).unwrap();
    let cfg = TrainConfig {
        loss_weights: vec![("instr".into(), 0.0)],
        ..Default::default()
    };
    let mut t = Trainer::new(model.clone(), cfg.clone()).unwrap();
    let g = t.gradients(&data).unwrap();
    // Change the instruction targets: nothing changes but the inputs there.
    let shifted: Vec<Sequence<f64>> = data
        .iter()
        .map(|s| {
            let mut v = s.as_slice().to_vec();
            let len = s.len();
            for t in len - 1..len {
                v[t * 3 + 2] = 0.123;
            }
            Sequence::new(v, 3).unwrap()
        })
        .collect();
    let g2 = Trainer::new(model, cfg)
        .unwrap()
        .gradients(&shifted)
        .unwrap();
    // The last step is only a target, never an input.
    assert_eq!(g.loss, g2.loss);
    assert_eq!(g.weights, g2.weights);
}

#[test]
fn channel_loss_weights_multiply_the_group_weights_channel_by_channel() {
    let data = wave_data::<f64>(3, &[20, 15], 4);
    let model = Mtrnn::<f64>::new(small_config(2), 9).unwrap();
    let grads = |cfg: TrainConfig| {
        Trainer::new(model.clone(), cfg)
            .unwrap()
            .gradients(&data)
            .unwrap()
    };
    // The instruction channel at 0 by group, the motor channels at 2 and
    // 0.5 by channel: the same as the group weights alone where the
    // channels agree, and a different loss where they do not.
    let by_group = grads(TrainConfig {
        loss_weights: vec![("motor".into(), 2.0), ("instr".into(), 0.0)],
        ..Default::default()
    });
    let by_channel = grads(TrainConfig {
        loss_weights: vec![("instr".into(), 0.0)],
        channel_loss_weights: Some(vec![2.0, 2.0, 0.7]),
        ..Default::default()
    });
    assert_eq!(by_group.loss, by_channel.loss);
    assert_eq!(by_group.weights, by_channel.weights);
    let uneven = grads(TrainConfig {
        loss_weights: vec![("instr".into(), 0.0)],
        channel_loss_weights: Some(vec![2.0, 0.5, 1.0]),
        ..Default::default()
    });
    assert_ne!(by_group.loss, uneven.loss);
    // All ones is the unweighted loss.
    let ones = grads(TrainConfig {
        channel_loss_weights: Some(vec![1.0; 3]),
        ..Default::default()
    });
    assert_eq!(ones.loss, grads(TrainConfig::default()).loss);
    // A wrong count or a bad weight is refused, naming the problem.
    for (w, says) in [
        (vec![1.0, 1.0], "2 channel loss weights for 3 IO channels"),
        (vec![1.0, f64::NAN, 1.0], "channel 1"),
        (vec![1.0, 1.0, -1.0], "channel 2"),
    ] {
        let e = Trainer::new(
            model.clone(),
            TrainConfig {
                channel_loss_weights: Some(w),
                ..Default::default()
            },
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains(says), "{e}");
    }
}

#[test]
fn the_csv_log_has_a_line_per_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("loss.csv");
    let cfg = TrainConfig {
        epochs: 7,
        log_csv: Some(log.clone()),
        ..Default::default()
    };
    let mut t = Trainer::new(Mtrnn::<f32>::new(small_config(5), 1).unwrap(), cfg).unwrap();
    t.fit(&data5(), Some(&data5()[..1])).unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "epoch,train_loss,val_loss,grad_norm,elapsed_s");
    assert_eq!(lines.len(), 8);
    assert!(lines[7].starts_with("6,"));
    assert_eq!(lines[3].split(',').count(), 5);
}

#[test]
fn a_cosine_tail_scales_the_steps_and_its_last_epoch_moves_nothing() {
    let data = data5();
    let model = Mtrnn::<f32>::new(small_config(5), 3).unwrap();
    let tail = LrSchedule::CosineTail {
        start: 0.5,
        min_factor: 0.0,
    };
    let run = |schedule: LrSchedule, epochs: usize| {
        let cfg = TrainConfig {
            epochs,
            lr_schedule: schedule,
            ..noisy_minibatch_config(3)
        };
        let mut t = Trainer::new(model.clone(), cfg).unwrap();
        t.fit(&data, None).unwrap();
        params(t.model())
    };
    // Until the decay starts (epoch 9 of 20) it is the constant rate's run.
    let first = |schedule| {
        let cfg = TrainConfig {
            lr_schedule: schedule,
            ..noisy_minibatch_config(3)
        };
        let mut t = Trainer::new(model.clone(), cfg).unwrap();
        for _ in 0..10 {
            t.train_epoch(&data).unwrap();
        }
        params(t.model())
    };
    assert_eq!(first(tail), first(LrSchedule::Constant));
    assert_ne!(run(tail, 20), run(LrSchedule::Constant, 20));
    // The last epoch's factor is 0: its steps leave the weights alone.
    let mut t = Trainer::new(
        model.clone(),
        TrainConfig {
            lr_schedule: tail,
            ..noisy_minibatch_config(3)
        },
    )
    .unwrap();
    for _ in 0..19 {
        t.train_epoch(&data).unwrap();
    }
    let before = params(t.model());
    t.train_epoch(&data).unwrap();
    assert_eq!(params(t.model()), before);
    let e = Trainer::new(
        model,
        TrainConfig {
            lr_schedule: LrSchedule::CosineTail {
                start: 1.5,
                min_factor: 0.1,
            },
            ..Default::default()
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("lr_schedule start 1.5"), "{e}");
}

#[test]
fn bad_training_input_is_an_error() {
    let m = Mtrnn::<f32>::new(small_config(5), 1).unwrap();
    let mut t = Trainer::new(m.clone(), TrainConfig::default()).unwrap();
    let e = t.fit(&data5()[..2], None).unwrap_err();
    assert!(
        e.to_string().contains("5 per-sequence initial states"),
        "{e}"
    );
    let wrong = wave_data::<f32>(4, &[10; 5], 1);
    assert!(t
        .fit(&wrong, None)
        .unwrap_err()
        .to_string()
        .contains("channels"));
    assert!(t.fit(&[], None).is_err());
    assert!(Trainer::new(
        m.clone(),
        TrainConfig {
            chunks: 0,
            ..Default::default()
        }
    )
    .is_err());
    assert!(Trainer::new(
        m.clone(),
        TrainConfig {
            optimizer: Optimizer::adam(f64::NAN),
            ..Default::default()
        }
    )
    .is_err());
    let e = Trainer::new(
        m,
        TrainConfig {
            loss_weights: vec![("nope".into(), 1.0)],
            ..Default::default()
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("nope"));
}

#[test]
fn recognition_fits_cs0_to_an_observed_prefix() {
    // Two sequences, one learned Cs(0) each.
    let data = wave_data::<f64>(2, &[60, 60], 12);
    let cfg =
        MtrnnConfig::three_level(2, 16, 4, 1.0, 3.0, 20.0).with_init_mode(InitMode::PerSequence(2));
    let mut t = Trainer::new(
        Mtrnn::<f64>::new(cfg, 1).unwrap(),
        TrainConfig {
            epochs: 800,
            optimizer: Optimizer::adam(0.01),
            ..Default::default()
        },
    )
    .unwrap();
    t.fit(&data, None).unwrap();
    let model = t.into_model();
    for (i, seq) in data.iter().enumerate() {
        let prefix = seq.prefix(25);
        let r = recognise(
            &model,
            &prefix,
            &RecognitionConfig {
                iterations: 400,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(
            r.loss < 0.5 * r.initial_loss,
            "seq {i}: {} -> {}",
            r.initial_loss,
            r.loss
        );
        let tf = MixSchedule::teacher_forcing();
        let mse_rec = model
            .generate(&InitialState::Custom(r.u0.clone()), seq, &tf)
            .unwrap()
            .mse(seq, 0..2)
            .unwrap();
        let mse_mean = model
            .generate(&InitialState::Mean, seq, &tf)
            .unwrap()
            .mse(seq, 0..2)
            .unwrap();
        assert!(
            mse_rec < mse_mean,
            "seq {i}: recognised {mse_rec} vs mean {mse_mean}"
        );
        // Only Cs was fitted.
        let mean = model.initial_u(&InitialState::Mean).unwrap();
        assert_eq!(&r.u0[..18], &mean[..18]);
    }
}

#[test]
fn pca_of_context_trajectories() {
    let mut model = Mtrnn::<f32>::new(small_config(3), 2).unwrap();
    randomise(&mut model, 2);
    let data = wave_data::<f32>(3, &[30, 30, 30], 5);
    let inits: Vec<_> = (0..3).map(InitialState::Learned).collect();
    let gens = model
        .forward_batch(&data, &inits, &MixSchedule::teacher_forcing())
        .unwrap();
    let p = pca_group(&gens, "Cf", 3).unwrap();
    assert_eq!(p.trajectories.len(), 3);
    assert_eq!(p.trajectories[0].len(), 30);
    let sum: f64 = p.pca.explained_variance_ratio.iter().sum();
    assert!(sum > 0.0 && sum <= 1.0 + 1e-12);
    assert!(p
        .pca
        .explained_variance_ratio
        .windows(2)
        .all(|w| w[0] >= w[1]));
    assert!(pca_group(&gens, "Cx", 2).is_err());
}
