//! The command line under hostile use (issue 14, defect 5): help and
//! version, numbers out of range, bad settings files, options that would be
//! ignored, and a person who stops the interactive run at once.

use std::path::Path;

use motion_switching::experiment::cli::{main_with_args, main_with_input, run_cli};
use motion_switching::experiment::ExperimentConfig;

#[test]
fn help_and_version_exit_zero_and_bad_flags_exit_two() {
    assert_eq!(run_cli(["fold_shirt", "--help"]), 0);
    assert_eq!(run_cli(["fold_shirt", "--version"]), 0);
    assert!(main_with_args(["fold_shirt", "--help"]).unwrap().is_none());
    assert_eq!(run_cli(["fold_shirt", "--no-such-flag"]), 2);
    assert_eq!(run_cli(["fold_shirt", "--trials", "many"]), 2);
}

/// The error of `fold_shirt ARGS --out DIR`, checking that nothing was
/// written to `DIR` before the options were rejected.
fn rejected(args: &[&str]) -> String {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let mut argv = vec!["fold_shirt", "--quiet", "--out", out.to_str().unwrap()];
    argv.extend_from_slice(args);
    let e = main_with_args(argv).expect_err(&format!("{args:?} was accepted"));
    assert!(
        !out.exists(),
        "{args:?}: the run directory was written before the error"
    );
    format!("{e:#}")
}

fn settings_file(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) -> String {
    let mut v = serde_json::to_value(ExperimentConfig::quick()).unwrap();
    edit(&mut v);
    let p = dir.join("settings.json");
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn every_bad_setting_is_rejected_before_any_stage_runs() {
    for (args, names) in [
        (
            vec!["--quick", "--trials", "18446744073709551615"],
            "trials.test_trials",
        ),
        (vec!["--quick", "--trials", "0"], "trials.test_trials"),
        (
            vec!["--quick", "--recovery-trials", "100000000"],
            "recovery_trials",
        ),
        (
            vec!["--quick", "--mtrnn-epochs", "999999999999"],
            "mtrnn.epochs",
        ),
        (vec!["--quick", "--cf", "0"], "mtrnn.cf"),
        (vec!["--quick", "--test-position", "far:0.9,0.5"], "far"),
        (vec!["--quick", "--image-size", "30"], "image-size"),
    ] {
        let e = rejected(&args);
        assert!(e.contains(names), "{args:?}: {e}");
    }
    let d = tempfile::tempdir().unwrap();
    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(|v| v["trials"]["position_jitter"] = (-1.0).into()),
            "trials.position_jitter",
        ),
        (Box::new(|v| v["cae"]["lr"] = 0.0.into()), "cae.lr"),
        (
            Box::new(|v| v["mtrnn"]["tau"][1] = 0.0.into()),
            "mtrnn.tau[1]",
        ),
        (
            Box::new(|v| v["trials"]["mix_image"] = 5.0.into()),
            "trials.mix_image",
        ),
        (
            Box::new(|v| v["trials"]["colour"] = "blue".into()),
            "colour",
        ),
        (
            Box::new(|v| v["data"]["world"]["camera"]["zoom"] = 2.into()),
            "zoom",
        ),
        (Box::new(|v| v["typo"] = 1.into()), "typo"),
    ];
    for (edit, name) in cases {
        let f = settings_file(d.path(), edit);
        let e = rejected(&["--config", &f]);
        assert!(e.contains(name), "{name}: {e}");
    }
    // --quick and --config both give the settings.
    let f = settings_file(d.path(), |_| {});
    assert!(main_with_args(["fold_shirt", "--quick", "--config", &f]).is_err());
}

#[test]
fn options_that_would_be_ignored_are_rejected() {
    for args in [
        vec!["--quick", "--position", "0.3,0.0"],
        vec!["--quick", "--cycles", "3"],
    ] {
        let e = rejected(&args);
        assert!(e.contains("--interactive"), "{args:?}: {e}");
    }
    // Out of reach: rejected before any stage, not after training.
    let e = rejected(&["--quick", "--interactive", "--position", "far:0.9,0.8"]);
    assert!(e.contains("--position") && e.contains("far"), "{e}");
}

#[test]
fn a_rejected_run_leaves_the_run_directory_as_it_was() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let out_s = out.to_str().unwrap();
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("config.json"), "{\"earlier\": true}").unwrap();
    let f = settings_file(d.path(), |v| v["mtrnn"]["tau"][2] = 0.0.into());
    main_with_args(["fold_shirt", "--quiet", "--out", out_s, "--config", &f]).unwrap_err();
    assert_eq!(
        std::fs::read_to_string(out.join("config.json")).unwrap(),
        "{\"earlier\": true}"
    );
}

#[test]
fn a_person_who_stops_at_once_gets_a_clean_exit() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let out_s = out.to_str().unwrap();
    let args = |extra: &[&'static str]| {
        let mut a = vec![
            "fold_shirt",
            "--quick",
            "--quiet",
            "--out",
            out_s,
            "--interactive",
        ];
        a.extend_from_slice(extra);
        a
    };
    let mut q: &[u8] = b"q\n";
    assert!(main_with_input(args(&[]), &mut q).unwrap().is_none());
    let mut eof: &[u8] = b"";
    assert!(main_with_input(args(&[]), &mut eof).unwrap().is_none());
    let mut none: &[u8] = b"";
    assert!(main_with_input(args(&["--cycles", "0"]), &mut none)
        .unwrap()
        .is_none());
    assert!(!out.join("interactive.gif").exists());
    // Bytes that are not UTF-8 are asked again, not fatal.
    let mut odd: &[u8] = b"\xff\xfe\n\xc3\x28\nL\nq\n";
    assert!(main_with_input(args(&["--cycles", "2"]), &mut odd)
        .unwrap()
        .is_none());
    assert!(out.join("interactive.gif").is_file());
}
