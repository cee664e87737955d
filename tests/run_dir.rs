//! The run directory under hostile use (issue 14): kills at awkward moments
//! (real `SIGKILL`s, of a child process, at the fault-injection hook
//! between file writes or by a timer), corrupted caches, runs that wrote
//! what they could not read back, and the loss log across retrains.
//!
//! The kill tests run the experiment in a child process: this test binary
//! itself, running its ignored test `child` on the arguments in
//! `FOLD_SHIRT_CHILD_ARGS`.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use motion_switching::experiment::cli::main_with_args;
use motion_switching::experiment::rundir::{self, Reuse, RunDir};
use motion_switching::experiment::{ExperimentConfig, Report};

const CHILD_ARGS: &str = "FOLD_SHIRT_CHILD_ARGS";

/// The child process of the kill tests (does nothing when run by hand).
#[test]
#[ignore = "run by the kill tests as their child process"]
fn child() {
    let Ok(args) = std::env::var(CHILD_ARGS) else {
        return;
    };
    let args: Vec<String> = serde_json::from_str(&args).unwrap();
    main_with_args(args).unwrap();
}

fn child_command(args: &[&str], kill_after: Option<&str>) -> Command {
    let mut argv = vec!["fold_shirt"];
    argv.extend_from_slice(args);
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["child", "--exact", "--ignored", "--test-threads", "1"])
        .env(CHILD_ARGS, serde_json::to_string(&argv).unwrap())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    match kill_after {
        Some(k) => cmd.env(rundir::KILL_AFTER, k),
        None => cmd.env_remove(rundir::KILL_AFTER),
    };
    cmd
}

#[cfg(unix)]
fn assert_killed(status: ExitStatus) {
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(
        status.signal(),
        Some(9),
        "the child was not killed: {status}"
    );
}

#[cfg(not(unix))]
fn assert_killed(status: ExitStatus) {
    assert!(!status.success(), "the child was not killed: {status}");
}

/// Runs the CLI in a child process that kills itself right after `event`.
fn run_killed_after(args: &[&str], event: &str) {
    let status = child_command(args, Some(event)).status().unwrap();
    assert_killed(status);
}

fn quick(out: &Path, extra: &[&str]) -> Report {
    run_cli(out, &["--quick"], extra)
}

/// The CLI, quiet and without figures, into `out`, on `base` then `extra`.
fn run_cli(out: &Path, base: &[&str], extra: &[&str]) -> Report {
    let mut args = vec![
        "fold_shirt",
        "--quiet",
        "--no-figures",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(base);
    args.extend_from_slice(extra);
    main_with_args(args).unwrap().unwrap()
}

fn sha(path: &Path) -> String {
    rundir::hash_file(path).unwrap().sha256
}

fn tmp_run() -> (tempfile::TempDir, PathBuf) {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    (d, out)
}

#[test]
fn a_kill_between_the_data_files_never_leaves_a_mixed_dataset_in_use() {
    let (_d, out) = tmp_run();
    let out_s = out.to_str().unwrap();
    let first = quick(&out, &[]);
    let (train, test) = (
        sha(&out.join("train.safetensors")),
        sha(&out.join("test.safetensors")),
    );
    // Other demonstrations, killed after the new training set is written
    // and before the new test set is.
    run_killed_after(
        &["--quick", "--quiet", "--out", out_s, "--data-seed", "99"],
        "train.safetensors",
    );
    assert_ne!(
        sha(&out.join("train.safetensors")),
        train,
        "not killed late enough"
    );
    assert_eq!(sha(&out.join("test.safetensors")), test, "killed too late");
    assert!(
        !out.join("data.key.json").exists(),
        "the key outlived the kill"
    );
    // The rerun remakes the data (the mixed pair is never reused); the
    // demonstrations are deterministic, so the CAE and MTRNN made from the
    // same files are reused, and the results are the first run's.
    let again = quick(&out, &[]);
    assert!(again.stage_times.data_s > 0.0, "the mixed data was reused");
    assert_eq!(sha(&out.join("train.safetensors")), train);
    assert_eq!(sha(&out.join("test.safetensors")), test);
    assert_eq!(again.stage_times.cae_s, 0.0);
    assert_eq!(again.stage_times.mtrnn_s, 0.0);
    assert_eq!(again.mse_per_joint_step, first.mse_per_joint_step);

    // A kill after the CAE's weights and before its outcome: remade.
    run_killed_after(
        &["--quick", "--quiet", "--out", out_s, "--cae-seed", "5"],
        "cae.safetensors",
    );
    assert!(!out.join("cae.key.json").exists());
    let again = quick(&out, &[]);
    assert!(
        again.stage_times.cae_s > 0.0,
        "a half-written CAE stage was reused"
    );
}

#[test]
fn a_kill_during_the_trials_leaves_no_report_of_other_settings() {
    let (_d, out) = tmp_run();
    let out_s = out.to_str().unwrap();
    let first = quick(&out, &[]);
    assert_eq!(first.trials, 1);
    run_killed_after(
        &["--quick", "--quiet", "--out", out_s, "--trials", "2"],
        "trials",
    );
    let config: ExperimentConfig =
        serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!(config.trials.test_trials, 2);
    for f in ["report.json", "report.md", "trials.json", "report.key.json"] {
        assert!(
            !out.join(f).exists(),
            "{f} of the earlier run is still there"
        );
    }
    let again = quick(&out, &["--trials", "2"]);
    assert_eq!(again.trials, 2);
    let rd = RunDir::create(&out).unwrap();
    assert_eq!(
        rd.check("report", &config, &["mtrnn"]).unwrap(),
        Reuse::Valid
    );
}

#[test]
fn a_run_without_epochs_can_be_run_again() {
    let (_d, out) = tmp_run();
    let args = ["--mtrnn-epochs", "0", "--cae-epochs", "0"];
    let first = quick(&out, &args);
    assert_eq!(first.mtrnn.final_loss, None);
    assert_eq!(first.cae.best_val_loss, None);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(json["mtrnn"]["final_loss"].is_null());
    let again = quick(&out, &args);
    assert_eq!(again.stage_times.cae_s, 0.0, "the CAE stage was not reused");
    assert_eq!(
        again.stage_times.mtrnn_s, 0.0,
        "the MTRNN stage was not reused"
    );
    assert_eq!(again.mse_per_joint_step, first.mse_per_joint_step);
}

/// Data rows of a loss log, and how often each epoch appears.
fn log_epochs(path: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().expect("a header");
    assert!(header.starts_with("epoch"), "{header}");
    lines
        .map(|l| l.split(',').next().unwrap().parse::<u64>().unwrap())
        .collect()
}

fn assert_one_run(epochs: &[u64], n: u64) {
    let want: Vec<u64> = (0..n).collect();
    let got: Vec<u64> = epochs.iter().map(|e| e - epochs[0]).collect();
    assert_eq!(got, want, "the log is not one run of {n} epochs");
}

#[test]
fn the_loss_log_holds_one_training_run() {
    let (_d, out) = tmp_run();
    let out_s = out.to_str().unwrap();
    let log = out.join("mtrnn_loss.csv");
    quick(&out, &[]);
    assert_one_run(&log_epochs(&log), 20);
    let files = [
        "cae.safetensors",
        "normaliser.safetensors",
        "mtrnn.safetensors",
    ];
    let before: Vec<String> = files.iter().map(|f| sha(&out.join(f))).collect();
    quick(&out, &["--retrain"]);
    assert_one_run(&log_epochs(&log), 20);
    // Training is deterministic, and so are the files' bytes.
    let after: Vec<String> = files.iter().map(|f| sha(&out.join(f))).collect();
    assert_eq!(
        after, before,
        "a retrain with the same settings wrote other bytes"
    );
    // A long run killed (SIGKILL, by a timer) in the middle of training.
    let mut child = child_command(
        &[
            "--quick",
            "--quiet",
            "--no-figures",
            "--out",
            out_s,
            "--mtrnn-epochs",
            "1000000",
        ],
        None,
    )
    .spawn()
    .unwrap();
    let t = Instant::now();
    while std::fs::read_to_string(&log).map_or(0, |s| s.lines().count()) < 50 {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "training never began"
        );
        assert!(child.try_wait().unwrap().is_none(), "the child ended");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    assert_killed(child.wait().unwrap());
    assert!(!out.join("mtrnn.key.json").exists());
    let again = quick(&out, &[]);
    assert!(again.stage_times.mtrnn_s > 0.0);
    assert_one_run(&log_epochs(&log), 20);
}

/// Flips `len` bytes at the middle of a file.
fn corrupt(path: &Path, with: &[u8]) {
    let mut bytes = std::fs::read(path).unwrap();
    let at = bytes.len() / 2;
    for (k, b) in with.iter().enumerate() {
        bytes[at + k] ^= b;
    }
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn corrupted_cached_files_are_never_used() {
    let (_d, out) = tmp_run();
    let first = quick(&out, &[]);
    let rd = RunDir::create(&out).unwrap();
    let cfg = ExperimentConfig::quick();

    // A flip of one low mantissa bit keeps the weights finite (the loader
    // accepts it): the hash catches it, and the stage is remade.
    corrupt(&out.join("cae.safetensors"), &[1]);
    cae::Cae::load(out.join("cae.safetensors")).expect("a finite flip loads");
    assert!(matches!(
        rd.check("cae", &cfg.cae, &["data"]).unwrap(),
        Reuse::Stale(_)
    ));
    let again = quick(&out, &[]);
    assert!(again.stage_times.cae_s > 0.0, "a flipped CAE was reused");
    assert_eq!(again.mse_per_joint_step, first.mse_per_joint_step);

    // 16 bytes of 0xff: NaNs, which the loader itself rejects, naming the
    // file; the run remakes the stage.
    let path = out.join("cae.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.len() / 2;
    bytes[at..at + 16].fill(0xff);
    std::fs::write(&path, &bytes).unwrap();
    let e = cae::Cae::load(&path).unwrap_err().to_string();
    assert!(e.contains(path.to_str().unwrap()), "{e}");
    assert!(quick(&out, &[]).stage_times.cae_s > 0.0);

    // Garbage in a JSON outcome: remade.
    std::fs::write(out.join("mtrnn_outcome.json"), "garbage").unwrap();
    assert!(quick(&out, &[]).stage_times.mtrnn_s > 0.0);
    // Flipped training data: the data stage and everything after it.
    corrupt(&out.join("train.safetensors"), &[0x10]);
    let again = quick(&out, &[]);
    assert!(again.stage_times.data_s > 0.0);

    // A key that vouches for a bad file (written by hand): the error names
    // the file and the way out.
    std::fs::write(out.join("mtrnn_outcome.json"), "garbage").unwrap();
    rd.finish(
        "mtrnn",
        &cfg.mtrnn,
        &["cae"],
        &["mtrnn.safetensors", "mtrnn_outcome.json", "mtrnn_loss.csv"],
    )
    .unwrap();
    let e = main_with_args([
        "fold_shirt",
        "--quick",
        "--quiet",
        "--no-figures",
        "--out",
        out.to_str().unwrap(),
    ])
    .unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("mtrnn_outcome.json") && msg.contains("--retrain"),
        "{msg}"
    );
}

mod fuzz {
    //! Random truncations and byte flips of a run directory's cached
    //! safetensors files: every case is an error naming the file, or a file
    //! the loader accepts (finite values) and the stage's key rejects.

    use super::*;
    use proptest::prelude::*;
    use std::sync::{Mutex, OnceLock};

    /// One quick run directory for every case (cases restore what they
    /// change; the lock keeps them one at a time).
    fn run_dir() -> &'static Mutex<(tempfile::TempDir, PathBuf)> {
        static DIR: OnceLock<Mutex<(tempfile::TempDir, PathBuf)>> = OnceLock::new();
        DIR.get_or_init(|| {
            let (d, out) = tmp_run();
            quick(&out, &[]);
            Mutex::new((d, out))
        })
    }

    /// (file, stage, its settings, its inputs)
    fn target(
        k: usize,
    ) -> (
        &'static str,
        &'static str,
        serde_json::Value,
        Vec<&'static str>,
    ) {
        let c = ExperimentConfig::quick();
        let v = |x: serde_json::Result<serde_json::Value>| x.unwrap();
        match k {
            0 => (
                "train.safetensors",
                "data",
                v(serde_json::to_value(&c.data)),
                vec![],
            ),
            1 => (
                "test.safetensors",
                "data",
                v(serde_json::to_value(&c.data)),
                vec![],
            ),
            2 => (
                "cae.safetensors",
                "cae",
                v(serde_json::to_value(&c.cae)),
                vec!["data"],
            ),
            _ => (
                "mtrnn.safetensors",
                "mtrnn",
                v(serde_json::to_value(&c.mtrnn)),
                vec!["cae"],
            ),
        }
    }

    fn load(path: &Path, k: usize) -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        match k {
            0 | 1 => motion_switching::sequencer::Dataset::load(path)
                .map(|_| ())
                .map_err(|x| e(&x)),
            2 => cae::Cae::load(path).map(|_| ()).map_err(|x| e(&x)),
            _ => mtrnn::Mtrnn::<f32>::load(path)
                .map(|_| ())
                .map_err(|x| e(&x)),
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
        #[test]
        fn a_damaged_cached_file_is_an_error_or_a_stale_stage(
            k in 0usize..4,
            cut in proptest::option::of(0.0f64..1.0),
            flips in proptest::collection::vec((0.0f64..1.0, 1u8..=255), 1..16),
        ) {
            let guard = run_dir().lock().unwrap_or_else(|p| p.into_inner());
            let out = &guard.1;
            let rd = RunDir::create(out).unwrap();
            let (file, stage, settings, inputs) = target(k);
            let path = out.join(file);
            let original = std::fs::read(&path).unwrap();
            let mut bytes = original.clone();
            for (at, x) in &flips {
                let i = ((*at * bytes.len() as f64) as usize).min(bytes.len() - 1);
                bytes[i] ^= x;
            }
            if let Some(c) = cut {
                bytes.truncate((c * original.len() as f64) as usize);
            }
            prop_assume!(bytes != original);
            std::fs::write(&path, &bytes).unwrap();
            let loaded = load(&path, k);
            let check = rd.check(stage, &settings, &inputs).unwrap();
            std::fs::write(&path, &original).unwrap();
            prop_assert_eq!(rd.check(stage, &settings, &inputs).unwrap(), Reuse::Valid);
            match loaded {
                Err(e) => prop_assert!(e.contains(path.to_str().unwrap()), "{}", e),
                Ok(()) => prop_assert!(matches!(check, Reuse::Stale(_)), "a damaged {} passed its key", file),
            }
        }
    }
}

/// A quick run on `config`, written to a file in `out`'s parent.
fn run_config(out: &Path, config: &ExperimentConfig, extra: &[&str]) -> Report {
    let file = out.with_extension("config.json");
    std::fs::write(&file, serde_json::to_string(config).unwrap()).unwrap();
    run_cli(out, &["--config", file.to_str().unwrap()], extra)
}

/// The CAE's loss logs in `out` other than `cae_loss.csv` (a fresh start's
/// log that was not settled).
fn stray_cae_logs(out: &Path) -> Vec<String> {
    std::fs::read_dir(out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("cae_loss") && n != "cae_loss.csv")
        .collect()
}

#[test]
fn a_cae_that_stalls_is_started_afresh_from_the_next_seed() {
    let (_d, out) = tmp_run();
    let fast = ["--mtrnn-epochs", "2", "--aggregate", "0"];
    let mut config = ExperimentConfig::quick();
    config.cae.restarts = 2;
    // Every run leaves more than this unexplained: all three run, all stall.
    config.cae.stall_fraction = 1e-9;
    let all = run_config(&out, &config, &fast).cae;
    assert!(all.stalled);
    let seeds: Vec<u64> = all.runs.iter().map(|r| r.seed).collect();
    assert_eq!(seeds, [1, 1001, 2001]);
    let u: Vec<f64> = all.runs.iter().map(|r| r.unexplained.unwrap()).collect();
    let baseline = all.val_baseline.unwrap();
    for r in &all.runs {
        let l = r.best_val_loss.unwrap();
        assert!((r.unexplained.unwrap() - l / baseline).abs() < 1e-12);
    }
    // The kept run: the lowest held-out loss of the three, and its log.
    let best = (0..3).min_by(|&a, &b| u[a].total_cmp(&u[b])).unwrap();
    assert_eq!(all.seed, Some(seeds[best]));
    assert_eq!(all.best_val_loss, all.runs[best].best_val_loss);
    let log = std::fs::read_to_string(out.join("cae_loss.csv")).unwrap();
    let val: f64 = log
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(3)
        .unwrap()
        .parse()
        .unwrap();
    assert!(
        (val - all.runs[best].best_val_loss.unwrap()).abs() < 1e-7,
        "{log}"
    );
    assert_eq!(stray_cae_logs(&out), Vec::<String>::new());
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("Every training run of the CAE stalled"), "{md}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["cae"]["runs"].as_array().unwrap().len(), 3);
    assert_eq!(json["cae"]["stalled"], true);

    // A threshold just under the first run's share: it stalls, and the
    // first run after it at or under the threshold is kept (training is
    // deterministic, so each seed's share is the one measured above).
    config.cae.stall_fraction = u[0] * (1.0 - 1e-9);
    let expect = (1..3).find(|&k| u[k] <= config.cae.stall_fraction);
    // (Seed 1001 leaves less than seed 1 in the smoke run, 7.0 against
    // 8.6: the run kept is a fresh start, not a fallback.)
    assert!(
        expect.is_some(),
        "no fresh start left less than the first: {u:?}"
    );
    let some = run_config(&out, &config, &fast).cae;
    let ran = expect.map_or(3, |k| k + 1);
    assert_eq!(some.runs.len(), ran);
    let key = |r: &motion_switching::experiment::models::CaeRun| (r.seed, r.best_val_loss);
    assert_eq!(
        some.runs.iter().map(key).collect::<Vec<_>>(),
        all.runs[..ran].iter().map(key).collect::<Vec<_>>(),
        "the runs differ from the same seeds'"
    );
    assert_eq!(some.stalled, expect.is_none());
    assert_eq!(some.seed, Some(seeds[expect.unwrap_or(best)]));
    assert_eq!(stray_cae_logs(&out), Vec::<String>::new());

    // No fresh start asked for: the first run, whatever it reaches. A
    // fresh start's log that a killed run left goes with the next run.
    std::fs::write(out.join("cae_loss.run7.csv"), "epoch\n").unwrap();
    config.cae.restarts = 0;
    let one = run_config(&out, &config, &fast).cae;
    assert_eq!((one.runs.len(), one.seed), (1, Some(1)));
    assert!(one.stalled);
    assert_eq!(stray_cae_logs(&out), Vec::<String>::new());
}

#[test]
fn a_cae_outcome_written_before_the_fresh_starts_still_reads() {
    let old = r#"{"train_frames": 29184, "epochs_run": 12, "stopped_early": false,
        "best_val_loss": 0.00617, "seconds": 290.5}"#;
    let o: motion_switching::experiment::models::CaeOutcome = serde_json::from_str(old).unwrap();
    assert_eq!(
        (o.seed, o.val_baseline, o.runs.len(), o.stalled),
        (None, None, 0, false)
    );
}
