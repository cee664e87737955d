//! The seed sweep (`fold_shirt --sweep`, issue 11) in the smoke
//! configuration: one run directory per seed pair, the data and CAE made
//! once and shared, `sweep.json` / `sweep.md` / the figure, and a restarted
//! sweep that reruns nothing. No success rate is asserted.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use motion_switching::experiment::cli::main_with_args;
use serde_json::Value;

fn sweep(out: &Path, extra: &[&str]) {
    let mut args = vec![
        "fold_shirt",
        "--quick",
        "--quiet",
        "--sweep",
        "--sweep-mtrnn",
        "2",
        "--sweep-cae",
        "1",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    assert!(
        main_with_args(args).unwrap().is_none(),
        "a sweep returns no single report"
    );
}

fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn mtime(path: &Path) -> SystemTime {
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn a_quick_sweep_shares_the_cae_reports_every_run_and_resumes() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("sweep");
    sweep(&out, &["--no-figures"]);

    let s = json(&out.join("sweep.json"));
    assert_eq!(s["cae_seeds"], serde_json::json!([1]));
    assert_eq!(s["mtrnn_seeds"], serde_json::json!([7, 8]));
    assert_eq!(s["complete"], true);
    assert!(s["config"].is_object() && s["config_sha256"].is_string());
    let rows = s["runs"].as_array().unwrap().clone();
    assert_eq!(rows.len(), 2);
    let dirs: Vec<PathBuf> = rows
        .iter()
        .zip([7, 8])
        .map(|(r, m)| {
            for key in [
                "cae_seed",
                "mtrnn_seed",
                "test_successes",
                "test_trials",
                "train_successes",
                "train_trials",
                "blind_successes",
                "blind_trials",
                "mse_per_joint_step",
                "tip_error_cm",
                "recovered",
                "slipped",
                "wall_s",
                "dir",
            ] {
                assert!(r.get(key).is_some(), "a row lacks {key}: {r}");
            }
            assert_eq!(r["cae_seed"], 1);
            assert_eq!(r["mtrnn_seed"], m);
            assert_eq!(r["dir"], format!("cae1/mtrnn{m}"));
            let dir = out.join(r["dir"].as_str().unwrap());
            // Each run is an ordinary run directory with its own seeds.
            let report = json(&dir.join("report.json"));
            assert_eq!(r["test_trials"], report["trials"]);
            assert_eq!(r["test_successes"], report["successes"]);
            assert_eq!(r["train_successes"], report["train_successes"]);
            assert_eq!(r["slipped"], report["recovery"]["slipped"]);
            assert_eq!(r["wall_s"], report["wall_s"]);
            let config = json(&dir.join("config.json"));
            assert_eq!(config["cae"]["seed"], 1);
            assert_eq!(config["mtrnn"]["seed"], m);
            assert!(dir.join("report.key.json").is_file());
            dir
        })
        .collect();

    // The second run made neither the data nor the CAE: the first run's
    // were linked in and reused.
    let first = json(&dirs[0].join("report.json"));
    let second = json(&dirs[1].join("report.json"));
    assert!(first["stage_times"]["cae_s"].as_f64().unwrap() > 0.0);
    assert_eq!(second["stage_times"]["cae_s"].as_f64(), Some(0.0));
    assert_eq!(second["stage_times"]["data_s"].as_f64(), Some(0.0));
    assert!(second["stage_times"]["mtrnn_s"].as_f64().unwrap() > 0.0);
    #[cfg(unix)]
    for f in ["train.safetensors", "cae.safetensors", "cae.key.json"] {
        use std::os::unix::fs::MetadataExt;
        let ino = |d: &Path| std::fs::metadata(d.join(f)).unwrap().ino();
        assert_eq!(ino(&dirs[0]), ino(&dirs[1]), "{f} is not a hard link");
    }
    assert_ne!(
        std::fs::read(dirs[0].join("mtrnn.safetensors")).unwrap(),
        std::fs::read(dirs[1].join("mtrnn.safetensors")).unwrap(),
        "the two MTRNN seeds gave the same weights"
    );

    let md = std::fs::read_to_string(out.join("sweep.md")).unwrap();
    for m in [7, 8] {
        let row = format!("| 1 | {m} | ");
        assert_eq!(
            md.lines().filter(|l| l.starts_with(&row)).count(),
            1,
            "sweep.md has no row for MTRNN seed {m}:\n{md}"
        );
        assert!(md.contains(&format!("`cae1/mtrnn{m}`")), "{md}");
    }
    assert!(md.contains("test successes min / mean / max"), "{md}");
    assert!(md.contains("worst tool-point error"), "{md}");
    assert!(!out.join("sweep_successes.png").exists(), "--no-figures");

    // The same sweep again, now with figures: every run's report is valid,
    // so nothing is rerun and the rows are the same.
    let watched: Vec<PathBuf> = dirs
        .iter()
        .flat_map(|d| ["report.json", "mtrnn.safetensors", "report.key.json"].map(|f| d.join(f)))
        .collect();
    let before: Vec<(SystemTime, Vec<u8>)> = watched
        .iter()
        .map(|p| (mtime(p), std::fs::read(p).unwrap()))
        .collect();
    sweep(&out, &[]);
    for (p, (t, bytes)) in watched.iter().zip(&before) {
        assert_eq!(mtime(p), *t, "{} was rewritten", p.display());
        assert_eq!(std::fs::read(p).unwrap(), *bytes, "{}", p.display());
    }
    let again = json(&out.join("sweep.json"));
    assert_eq!(again["runs"].as_array().unwrap(), &rows);
    let png = std::fs::read(out.join("sweep_successes.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG"), "the figure is not a PNG");
}

#[test]
fn sweep_options_are_checked_before_anything_runs() {
    for (args, says) in [
        (vec!["--sweep-mtrnn", "2"], "--sweep"),
        (vec!["--sweep-cae-seeds", "1,2"], "--sweep"),
        (vec!["--sweep", "--interactive"], "--interactive"),
        (
            vec![
                "--sweep",
                "--sweep-mtrnn-seeds",
                "7,8",
                "--sweep-mtrnn",
                "2",
            ],
            "--sweep-mtrnn",
        ),
        (
            vec!["--sweep", "--sweep-cae-seeds", "1", "--cae-seed", "3"],
            "--cae-seed",
        ),
        (vec!["--sweep", "--sweep-mtrnn-seeds", "7,8,7"], "seed 7"),
        (vec!["--sweep", "--sweep-cae", "0"], "--sweep-cae 0"),
        (
            vec!["--sweep", "--mtrnn-seed", "18446744073709551615"],
            "--sweep-mtrnn 5",
        ),
        (vec!["--sweep", "--trials", "0"], "trials.test_trials"),
    ] {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("sweep");
        let mut argv = vec![
            "fold_shirt",
            "--quick",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        argv.extend_from_slice(&args);
        let e = main_with_args(argv).expect_err(&format!("{args:?} was accepted"));
        let e = format!("{e:#}");
        assert!(e.contains(says), "{args:?}: {e}");
        assert!(!out.exists(), "{args:?}: the sweep directory was written");
    }
}
