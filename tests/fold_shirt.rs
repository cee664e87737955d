//! The main job in its smoke configuration (`fold_shirt --quick`), as CI
//! runs it: every stage, the run directory, the report's fields, and the
//! reuse of cached stages on a rerun.

use motion_switching::experiment::cli::main_with_args;
use motion_switching::experiment::{Experiment, ExperimentConfig, Layout, RunOptions};
use motion_switching::foldsim::ShirtPosition;
use motion_switching::sequencer::Instruction;

#[test]
fn quick_run_writes_a_complete_run_directory_and_reuses_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let out_s = out.to_str().unwrap();
    let args = ["fold_shirt", "--quick", "--quiet", "--out", out_s];
    let report = main_with_args(args).unwrap().unwrap();
    assert!(report.trials >= 1);
    assert!(report.successes <= report.trials);
    assert!(report.mse_per_joint_step.is_finite() && report.mse_per_joint_step > 0.0);
    assert!(report.tip_error_cm.is_finite() && report.tip_error_cm > 0.0);
    assert!(report.step_p99_ms > 0.0 && report.step_p99_ms >= report.step_p50_ms);
    assert!(report.wall_s > 0.0);
    // The CAE saw the training demonstrations (2 positions x 3 patterns)
    // and the CAE-only ones (1 extra position x 3 patterns), 4 x 152 steps
    // each.
    assert_eq!(report.cae.train_frames, (2 + 1) * 3 * 4 * 152);
    for f in [
        "config.json",
        "report.json",
        "report.md",
        "trials.json",
        "train.safetensors",
        "test.safetensors",
        "cae.safetensors",
        "mtrnn.safetensors",
        "normaliser.safetensors",
        "monitor.json",
        "fig4_joints.png",
        "fig5_cf_pca.png",
        "test_trial.gif",
    ] {
        assert!(out.join(f).is_file(), "{f} is missing");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    for key in [
        "trials",
        "successes",
        "mse_per_joint_step",
        "tip_error_cm",
        "cf_instruction_accuracy",
        "cs_subtask_accuracy",
        "attractor_radius",
        "step_p99_ms",
        "wall_s",
        "layout",
        "image_mix",
        "blind_trials",
        "blind_successes",
    ] {
        assert!(json.get(key).is_some(), "report.json lacks {key}");
    }
    assert_eq!(json["trials"], report.trials);
    assert_eq!(json["layout"], "default");
    assert_eq!(json["image_mix"], 0.5, "the setting as written");
    // The blind ablation runs the same trials as the sighted loop.
    assert_eq!(json["blind_trials"], report.trials);
    // A test trial plans up to five grasps (B, A, E one arm each, C two;
    // fewer where the cloth a quick network left cannot be planned from),
    // the first always: B, right arm, from the flat shirt.
    let placement = &json["placement"]["test"];
    let planned = placement["planned"].as_u64().unwrap();
    let n = report.trials as u64;
    assert!((n..=5 * n).contains(&planned), "{placement}");
    assert!(placement["grasped"].as_u64().unwrap() <= planned);
    let trials: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("trials.json")).unwrap()).unwrap();
    let first = &trials[0]["placements"][0];
    assert_eq!(
        (&first["attempt"], &first["subtask"], &first["arm"]),
        (&0.into(), &"B".into(), &0.into()),
        "{first}"
    );

    // A rerun reuses every trained stage: the weights are not rewritten.
    let modified = |f: &str| std::fs::metadata(out.join(f)).unwrap().modified().unwrap();
    let before = (modified("cae.safetensors"), modified("mtrnn.safetensors"));
    let again = main_with_args([
        "fold_shirt",
        "--quick",
        "--quiet",
        "--no-figures",
        "--out",
        out_s,
    ])
    .unwrap()
    .unwrap();
    assert_eq!(
        (modified("cae.safetensors"), modified("mtrnn.safetensors")),
        before
    );
    assert_eq!(again.stage_times.cae_s, 0.0);
    assert_eq!(again.stage_times.mtrnn_s, 0.0);
    assert_eq!(again.trials, report.trials);
    assert_eq!(again.successes, report.successes);
    assert_eq!(again.mse_per_joint_step, report.mse_per_joint_step);

    // A changed setting retrains the stages after it.
    let changed = main_with_args([
        "fold_shirt",
        "--quick",
        "--quiet",
        "--no-figures",
        "--mtrnn-epochs",
        "5",
        "--out",
        out_s,
    ])
    .unwrap()
    .unwrap();
    assert_eq!(changed.mtrnn.epochs, 5);
    assert_eq!(changed.stage_times.cae_s, 0.0);

    // The interactive mode's loop, with a script in place of a person:
    // two instructions, then stop.
    let experiment = Experiment::new(
        ExperimentConfig::quick(),
        RunOptions {
            out: out.clone(),
            progress: false,
            ..RunOptions::default()
        },
    );
    let prepared = experiment.prepare().unwrap();
    let runner = experiment.runner(&prepared).unwrap();
    let position = experiment.config().data.test_positions[0].clone();
    let mut asked = Vec::new();
    let run = runner
        .run_interactive(&position, 5, |cycle, stage| {
            asked.push((cycle, stage));
            Ok(match cycle {
                0 => Some(Instruction::LEFT),
                1 => Some(Instruction::RIGHT),
                _ => None,
            })
        })
        .unwrap();
    assert_eq!(asked.len(), 3, "asked before each cycle, then stopped");
    assert_eq!(asked[0], (0, Some(0)), "the shirt starts flat");
    assert_eq!(run.cycles.len(), 2);
    assert_eq!(run.cycles[0].1, "Left");
    assert_eq!(run.frames.len(), 1 + 2 * 152);
    assert_eq!(run.segments[1].start, 152);
}

/// `--layout wide` spreads the positions 1.5x in depth and 2x sideways,
/// widens the reach box, and says so in the report.
#[test]
fn the_wide_layout_runs_end_to_end_and_is_named_in_the_report() {
    let wide = Layout::Wide;
    let train = wide.training_positions();
    let span = |f: fn(&ShirtPosition) -> f64| {
        let v: Vec<f64> = train.iter().map(f).collect();
        v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
    };
    assert!(span(|p| p.x) >= 0.09 - 1e-12 && span(|p| p.y) >= 0.04 - 1e-12);
    let test = wide.test_positions();
    assert_eq!(test.len(), 6);
    assert_eq!(test.iter().filter(|p| train.contains(p)).count(), 4);
    // The full preset is within reach (every waypoint solved by IK).
    ExperimentConfig::with_layout(wide).validate().unwrap();

    let dir = tempfile::tempdir().unwrap();
    let run_wide = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let base = [
            "fold_shirt",
            "--quick",
            "--layout",
            "wide",
            "--quiet",
            "--no-figures",
        ];
        let args = [&base[..], extra, &["--out", out.to_str().unwrap()]].concat();
        let report = main_with_args(args).unwrap().unwrap();
        let config: ExperimentConfig =
            serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap())
                .unwrap();
        (out, report, config)
    };
    let (out, report, config) = run_wide("wide", &[]);
    assert_eq!(report.layout, "wide");
    assert_eq!(config.data.train_positions, train[..2].to_vec());
    assert_eq!(config.data.world.cell.reach_x, wide.reach_x());
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["layout"], "wide");
    assert_eq!(json["blind_trials"], json["trials"]);
    // The wide layout runs the network in the shirt's frame, unless told not.
    assert!(config.mtrnn.shirt_frame);
    assert!(json["shirt_frame"]["located_trials"].as_u64().unwrap() >= 1);
    assert!(!ExperimentConfig::default().mtrnn.shirt_frame);
    let (_, _, config) = run_wide("wide_off", &["--no-shirt-frame"]);
    assert!(!config.mtrnn.shirt_frame);
}

/// `--budget double` demonstrates each training position twice (the
/// second shifted by a few millimetres), tries the training patterns at
/// the named positions only, and says so in the report.
#[test]
fn the_double_budget_demonstrates_twice_and_tries_the_named_positions() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("double");
    let args = [
        "fold_shirt",
        "--quick",
        "--budget",
        "double",
        "--quiet",
        "--no-figures",
        "--out",
        out.to_str().unwrap(),
    ];
    let report = main_with_args(args).unwrap().unwrap();
    assert_eq!(report.budget, "double");
    let config: ExperimentConfig =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    let labels: Vec<&str> = config
        .data
        .train_positions
        .iter()
        .map(|p| p.label.as_str())
        .collect();
    assert_eq!(labels, ["p1", "p2", "p1b", "p2b"]);
    // Three training patterns, once each at p1 and p2.
    assert_eq!(report.train_trials, 6);
    let train = sequencer::Dataset::load(out.join("train.safetensors")).unwrap();
    assert_eq!(train.len(), 4 * 3);
    // A custom position list is no budget's.
    let e = main_with_args([
        "fold_shirt",
        "--quick",
        "--budget",
        "paper",
        "--train-position",
        "0.3,0.0",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("--budget") || e.contains("train-position"),
        "{e}"
    );
}

/// `--ensemble 2` trains two MTRNNs (seeds 1000 apart), keys both, runs
/// the trials on their mean, and reuses both on a rerun.
#[test]
fn an_ensemble_is_trained_keyed_and_reused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ensemble");
    let args = [
        "fold_shirt",
        "--quick",
        "--ensemble",
        "2",
        "--image-mix",
        "0.5",
        "--recovery-trials",
        "0",
        "--quiet",
        "--no-figures",
        "--out",
        out.to_str().unwrap(),
    ];
    let report = main_with_args(args).unwrap().unwrap();
    assert_eq!(report.image_mix, 0.5);
    assert_eq!(report.mtrnn.member_final_losses.len(), 2);
    let key: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("mtrnn.key.json")).unwrap())
            .unwrap();
    for f in [
        "mtrnn.safetensors",
        "mtrnn_m1.safetensors",
        "mtrnn_loss.csv",
        "mtrnn_m1_loss.csv",
    ] {
        assert!(key["files"].get(f).is_some(), "the key lacks {f}");
    }
    assert_eq!(key["settings"]["ensemble"], 2);
    let a = motion_switching::mtrnn::Mtrnn::<f32>::load(out.join("mtrnn.safetensors")).unwrap();
    let b = motion_switching::mtrnn::Mtrnn::<f32>::load(out.join("mtrnn_m1.safetensors")).unwrap();
    assert_ne!(a.weights(), b.weights(), "the members differ");
    let again = main_with_args(args).unwrap().unwrap();
    assert_eq!(again.stage_times.mtrnn_s, 0.0);
    assert_eq!(again.successes, report.successes);
    assert_eq!(again.mse_per_joint_step, report.mse_per_joint_step);
}

#[test]
fn bad_options_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    for bad in [
        vec!["fold_shirt", "--quick", "--out", out, "--image-size", "30"],
        vec!["fold_shirt", "--quick", "--out", out, "--shirt-scale", "9"],
        vec![
            "fold_shirt",
            "--quick",
            "--out",
            out,
            "--test-position",
            "0.3",
        ],
        vec!["fold_shirt", "--quick", "--out", out, "--cf", "0"],
        vec![
            "fold_shirt",
            "--quick",
            "--out",
            out,
            "--test-position",
            "far:0.9,0.5",
        ],
    ] {
        let e = main_with_args(bad.clone()).unwrap_err();
        assert!(!e.to_string().is_empty(), "{bad:?}");
    }
}

#[test]
fn the_training_options_keep_old_keys_and_bad_values_are_named() {
    // Options at their defaults are left out of config.json, so the run
    // directories written before they existed keep their stage keys.
    let c = ExperimentConfig::default();
    let json = serde_json::to_string(&c).unwrap();
    assert!(!json.contains("lr_schedule"), "{json}");
    assert!(!json.contains("motor_loss_weight"), "{json}");
    let mut v: serde_json::Value = serde_json::from_str(&json).unwrap();
    // Mini-batches are the default; a settings file without them (written
    // before they existed) trains full batch.
    assert_eq!(v["mtrnn"]["batch_size"], 6, "{json}");
    let mut old = v.clone();
    old["mtrnn"].as_object_mut().unwrap().remove("batch_size");
    let old: ExperimentConfig = serde_json::from_value(old).unwrap();
    assert_eq!(old.mtrnn.batch_size, None);
    v["mtrnn"]["lr_schedule"] =
        serde_json::json!({"kind": "cosine_tail", "start": 0.5, "min_factor": 0.05});
    v["mtrnn"]["motor_loss_weight"] = serde_json::json!(2.0);
    v["mtrnn"]["batch_size"] = serde_json::json!(12);
    let set: ExperimentConfig = serde_json::from_value(v.clone()).unwrap();
    set.validate().unwrap();
    assert_eq!(set.mtrnn.motor_loss_weight, 2.0);
    assert_eq!(set.mtrnn.batch_size, Some(12));
    assert_ne!(set.mtrnn.lr_schedule, c.mtrnn.lr_schedule);
    for (key, value, says) in [
        (
            "lr_schedule",
            serde_json::json!({"kind": "cosine_tail", "start": 2.0, "min_factor": 0.05}),
            "mtrnn.lr_schedule.start = 2",
        ),
        (
            "motor_loss_weight",
            serde_json::json!(0.0),
            "mtrnn.motor_loss_weight = 0",
        ),
        ("batch_size", serde_json::json!(0), "mtrnn.batch_size = 0"),
    ] {
        let mut bad = v.clone();
        bad["mtrnn"][key] = value;
        let bad: ExperimentConfig = serde_json::from_value(bad).unwrap();
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains(says), "{e}");
    }
}

/// The arm mask (by default from the view without the arms) masks the
/// demonstrations' frames (the data stage is made again: its key names the
/// mask) and runs the trials through the controller's mask; `--arm-mask
/// off` leaves the frames as drawn, and is written as such; `off` with a
/// margin is refused.
#[test]
fn the_arm_mask_reaches_the_frames_and_the_stage_keys() {
    use motion_switching::controller::ArmMaskConfig;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mask");
    let run = |extra: &[&str]| {
        let mut args = vec![
            "fold_shirt",
            "--quick",
            "--quiet",
            "--no-figures",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        main_with_args(args)
    };
    let frames = || {
        let d = sequencer::Dataset::load(out.join("train.safetensors")).unwrap();
        d.images().unwrap().data().to_vec()
    };
    let config = || -> ExperimentConfig {
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap()
    };
    run(&["--arm-mask", "off"]).unwrap().unwrap();
    let seen = frames();
    assert_eq!(config().data.arm_mask, None, "off is read back as off");
    let report = run(&[]).unwrap().unwrap();
    let mask = |margin_px, background| {
        Some(ArmMaskConfig {
            margin_px,
            background,
        })
    };
    assert_eq!(config().data.arm_mask, mask(1.0, true));
    let masked = frames();
    assert_eq!(masked.len(), seen.len());
    let differ = seen.iter().zip(&masked).filter(|(a, b)| a != b).count();
    assert!(
        differ > 0 && differ < seen.len() / 2,
        "{differ} of {} bytes masked",
        seen.len()
    );
    assert!(report.trials > 0);
    // The key holds the setting: a wider margin is made again, and differs.
    run(&["--arm-mask-margin", "3"]).unwrap().unwrap();
    assert_eq!(config().data.arm_mask, mask(3.0, true));
    let wider = frames();
    let differ_more = seen.iter().zip(&wider).filter(|(a, b)| a != b).count();
    assert!(differ_more > differ, "{differ_more} vs {differ}");
    let e = run(&["--arm-mask", "off", "--arm-mask-margin", "2"])
        .unwrap_err()
        .to_string();
    assert!(e.contains("--arm-mask-margin"), "{e}");
    let e = run(&["--arm-mask", "maybe"]).unwrap_err().to_string();
    assert!(e.contains("maybe"), "{e}");
    // Started from the first frame's median colour, the masked pixels differ.
    run(&["--arm-mask", "on"]).unwrap().unwrap();
    assert_eq!(config().data.arm_mask, mask(1.0, false));
    assert_ne!(frames(), masked);
}

/// `--aggregate N` (`mtrnn.aggregate`): the first round's ensemble rolls
/// out every training sequence, the rollouts are relabelled and recorded,
/// the members train a second round of N epochs on both (their own loss
/// logs), and the key names all of it; a rerun reuses the stage.
#[test]
fn the_aggregate_round_rolls_out_relabels_trains_and_is_keyed() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "fold_shirt".to_string(),
            "--quick".into(),
            "--ensemble".into(),
            "2".into(),
            "--recovery-trials".into(),
            "0".into(),
            "--quiet".into(),
            "--no-figures".into(),
            "--out".into(),
            out.to_str().unwrap().into(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        (main_with_args(args).unwrap().unwrap(), out)
    };
    let (report, out) = run("agg", &["--aggregate", "3"]);
    let round = report.mtrnn.aggregate.as_ref().expect("a second round");
    assert_eq!(round.epochs, 3);
    let train = motion_switching::sequencer::Dataset::load(out.join("train.safetensors")).unwrap();
    assert_eq!(round.rollouts, train.len());
    // The recorded sequences and the relabelled ones, each with its suffix.
    assert_eq!(round.sequences, 4 * train.len());
    let rollouts: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(out.join("aggregate.json")).unwrap())
            .unwrap();
    assert_eq!(rollouts.len(), train.len());
    assert!(rollouts[0]["label"]
        .as_str()
        .unwrap()
        .starts_with("rollout pattern1 at "));
    let key: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("mtrnn.key.json")).unwrap())
            .unwrap();
    assert_eq!(key["settings"]["aggregate"]["epochs"], 3);
    for f in [
        "aggregate.json",
        "mtrnn_aggregate_loss.csv",
        "mtrnn_m1_aggregate_loss.csv",
    ] {
        assert!(key["files"].get(f).is_some(), "the key lacks {f}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("Second round (`mtrnn.aggregate`)"), "{md}");
    let log = std::fs::read_to_string(out.join("mtrnn_m1_aggregate_loss.csv")).unwrap();
    assert_eq!(log.lines().count(), 1 + 3, "a header and 3 epochs: {log}");
    // The second round moved the weights off the first round's.
    let (plain, plain_out) = run("plain", &["--aggregate", "0"]);
    assert!(plain.mtrnn.aggregate.is_none());
    let load = |d: &std::path::Path| {
        motion_switching::mtrnn::Mtrnn::<f32>::load(d.join("mtrnn_m1.safetensors")).unwrap()
    };
    assert_ne!(load(&out).weights(), load(&plain_out).weights());
    assert!(!plain_out.join("aggregate.json").exists());
    let (again, _) = run("agg", &["--aggregate", "3"]);
    assert_eq!(again.stage_times.mtrnn_s, 0.0);
    assert_eq!(again.mse_per_joint_step, report.mse_per_joint_step);
}

/// A relabelled rollout: the nominal demonstration's joints and grippers,
/// the features the network was given, the recorded instructions; a
/// rollout of the wrong length is refused by name. Relabelled from the
/// cloth the rollout left, the first subtask is the nominal one, and a
/// rollout whose cloth went as the demonstration's is relabelled with it.
#[test]
fn a_relabelled_rollout_holds_the_demonstration_and_what_the_camera_gave() {
    use motion_switching::experiment::{aggregate, models, trial, Relabel};
    use motion_switching::sequencer::ChannelLayout;
    let dir = tempfile::tempdir().unwrap();
    let experiment = Experiment::new(
        ExperimentConfig::quick(),
        RunOptions {
            out: dir.path().join("relabel"),
            progress: false,
            figures: false,
            ..RunOptions::default()
        },
    );
    let p = experiment.prepare().unwrap();
    let tasks = motion_switching::sequencer::TaskSet::table_one();
    let specs = aggregate::rollout_specs(&p.train, &tasks, None).unwrap();
    assert_eq!(specs.len(), p.train.len());
    let run = experiment.runner(&p).unwrap().run(&specs[1]).unwrap();
    let recorded = &models::sequences(&p.train, &p.normaliser).unwrap()[1];
    let world = &experiment.config().data.world;
    let nominal = aggregate::relabel_motion(&run, world, 20, Relabel::Nominal)
        .unwrap()
        .unwrap();
    let r = aggregate::relabelled(recorded, &run, &nominal, &p.normaliser).unwrap();
    assert_eq!(r.len(), recorded.len());
    let layout = p.normaliser.layout();
    let (jr, gr, ir, sr) = (
        layout.range(ChannelLayout::JOINTS).unwrap(),
        layout.range(ChannelLayout::GRIPPERS).unwrap(),
        layout.range(ChannelLayout::IMAGE).unwrap(),
        layout.range(ChannelLayout::INSTRUCTION).unwrap(),
    );
    let (joints, grippers) =
        trial::nominal_rows(world, &specs[1].position, &specs[1].subtasks, 20).unwrap();
    for t in [0, 25, 300, r.len() - 1] {
        assert_eq!(&r.row(t)[ir.clone()], &run.features[t][..], "step {t}");
        assert_eq!(
            &r.row(t)[sr.clone()],
            &recorded.row(t)[sr.clone()],
            "step {t}"
        );
        let mut raw = r.row(t).to_vec();
        p.normaliser.denormalise_row(t, &mut raw).unwrap();
        for (a, b) in raw[jr.clone()].iter().zip(&joints[t]) {
            assert!(
                (*a as f64 - b).abs() < 1e-4,
                "step {t}: joint {a} against {b}"
            );
        }
        for (a, b) in raw[gr.clone()].iter().zip(&grippers[t]) {
            assert!(
                (*a as f64 - b).abs() < 1e-5,
                "step {t}: gripper {a} against {b}"
            );
        }
    }
    let mut short = run.clone();
    short.features.pop();
    let e = aggregate::relabelled(recorded, &short, &nominal, &p.normaliser)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&specs[1].label) && e.contains("steps"), "{e}");

    // The image channels' weight in the second round's loss.
    assert!(aggregate::image_weights(&p.normaliser, 1.0)
        .unwrap()
        .is_none());
    let w = aggregate::image_weights(&p.normaliser, 0.0)
        .unwrap()
        .unwrap();
    assert_eq!(w.len(), layout.width());
    for (k, v) in w.iter().enumerate() {
        assert_eq!(*v, if ir.contains(&k) { 0.0 } else { 1.0 }, "channel {k}");
    }
    let period = recorded.len() / specs[1].subtasks.len();
    relabelled_from_the_cloth_left(&run, &specs[1], &nominal, world, period);
}

/// The checks of [`Relabel::Actual`] on `run`, a rollout of `spec`, whose
/// nominal relabelling is `nominal`: the first subtask (`period` steps)
/// as the nominal one, the later ones planned from elsewhere, and the
/// nominal demonstration again when the cloth goes as the demonstrator's.
fn relabelled_from_the_cloth_left(
    run: &motion_switching::experiment::trial::TrialRun,
    spec: &motion_switching::experiment::trial::TrialSpec,
    nominal: &motion_switching::experiment::trial::Motion,
    world: &motion_switching::foldsim::WorldConfig,
    period: usize,
) {
    use motion_switching::experiment::{aggregate, Relabel};
    // Relabelled from the cloth the rollout left: the first subtask starts
    // from the laid shirt, as the nominal demonstration does.
    let actual = aggregate::relabel_motion(run, world, 20, Relabel::Actual)
        .unwrap()
        .unwrap();
    assert_eq!(actual.0.len(), nominal.0.len());
    assert_eq!(actual.1.len(), nominal.1.len());
    assert_eq!(&actual.0[..period], &nominal.0[..period]);
    assert_eq!(&actual.1[..period], &nominal.1[..period]);
    // The network's folds never leave the cloth exactly where the
    // demonstrator's would: the later subtasks are planned from elsewhere.
    assert!(actual.0[period..] != nominal.0[period..]);
    // A rollout whose cloth went exactly as the demonstrator's own folds
    // leave it is relabelled with the nominal demonstration, step for step.
    let mut w = motion_switching::foldsim::World::new(world.clone(), &spec.position).unwrap();
    let options = motion_switching::foldsim::RecordOptions {
        instruction_steps: 20,
        frames: false,
    };
    let mut followed = run.clone();
    followed.cloth.clear();
    for &s in &spec.subtasks {
        followed.cloth.push(w.snapshot());
        motion_switching::foldsim::record::record_subtask(&mut w, s, None, &options).unwrap();
    }
    followed.cloth.push(w.snapshot());
    let same = aggregate::relabel_motion(&followed, world, 20, Relabel::Actual)
        .unwrap()
        .unwrap();
    assert!(&same == nominal, "the nominal chain relabelled differently");
    // Not one attempt per subtask: refused by name.
    let mut odd = run.clone();
    odd.cloth.pop();
    let e = aggregate::relabel_motion(&odd, world, 20, Relabel::Actual)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&spec.label) && e.contains("one attempt each"),
        "{e}"
    );
}

/// `--shirt-frame` keys the MTRNN stage on it (the data and CAE stages
/// are reused), locates the shirt in every sighted trial and reports how
/// well, leaves the blind trials unlocated, and needs the arm mask's view
/// without the arms.
#[test]
fn the_shirt_frame_is_keyed_located_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sf");
    let out_s = out.to_str().unwrap();
    let base = [
        "fold_shirt",
        "--quick",
        "--quiet",
        "--no-figures",
        "--out",
        out_s,
    ];
    main_with_args(base).unwrap().unwrap();
    let read = |f: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(out.join(f)).unwrap()).unwrap()
    };
    assert!(read("report.json").get("shirt_frame").is_none());
    let cae_key = std::fs::read(out.join("cae.key.json")).unwrap();
    let args = [&base[..], &["--shirt-frame"]].concat();
    let report = main_with_args(args).unwrap().unwrap();
    assert_eq!(
        std::fs::read(out.join("cae.key.json")).unwrap(),
        cae_key,
        "the CAE is reused"
    );
    let key = read("mtrnn.key.json");
    assert_eq!(key["settings"]["shirt_frame"], true, "{key}");
    let config = read("config.json");
    assert_eq!(config["mtrnn"]["shirt_frame"], true);
    let sf = &read("report.json")["shirt_frame"];
    let sighted = report.trials + report.train_trials;
    assert!(
        sf["located_trials"].as_u64().unwrap() as usize >= sighted,
        "{sf}"
    );
    // The smoke configuration calibrates on two training positions only
    // (ten views); the controller's own test measures the locator properly.
    let worst = sf["located_max_error_mm"].as_f64().unwrap();
    assert!(worst.is_finite() && worst < 10.0, "{sf}");
    let trials = read("trials.json");
    let mut unlocated = 0;
    for t in trials.as_array().unwrap() {
        let Some(l) = t["located"].as_array() else {
            unlocated += 1;
            continue;
        };
        let p = &t["spec"]["position"];
        let dx = l[0].as_f64().unwrap() - p["x"].as_f64().unwrap();
        let dy = l[1].as_f64().unwrap() - p["y"].as_f64().unwrap();
        assert!(dx.hypot(dy) < 0.01, "{t}");
    }
    // The blind trials alone: no camera, no place.
    assert_eq!(unlocated, report.blind_trials);
    let e =
        main_with_args([&base[..], &["--shirt-frame", "--arm-mask", "on"]].concat()).unwrap_err();
    assert!(format!("{e:#}").contains("background"), "{e:#}");
}
