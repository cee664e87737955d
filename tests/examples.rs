//! The examples as a user runs them (issue 14, smaller defects): from a
//! directory that is not the checkout, with options that are wrong.

use std::path::PathBuf;
use std::process::{Command, Output};

/// The example's binary, built (with the profile of this test) if `cargo
/// test` has not built it.
fn example(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let profile_dir = exe.parent().unwrap().parent().unwrap().to_path_buf();
    let bin = profile_dir.join("examples").join(name);
    if !bin.is_file() {
        let release = profile_dir.ends_with("release");
        let mut cmd = Command::new(env!("CARGO"));
        cmd.args(["build", "--offline", "--example", name])
            .current_dir(env!("CARGO_MANIFEST_DIR"));
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().unwrap();
        assert!(status.success(), "building example {name}");
    }
    bin
}

fn run(name: &str, args: &[&str], cwd: &std::path::Path) -> Output {
    Command::new(example(name))
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

#[test]
fn nextage_fk_runs_from_anywhere_on_the_bundled_model() {
    let d = tempfile::tempdir().unwrap();
    let out = run("nextage_fk", &["--pose", "initial"], d.path());
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let urdf = v["urdf"].as_str().unwrap();
    assert!(urdf.starts_with("bundled"), "urdf: {urdf}");
}

#[test]
fn train_cae_says_when_resume_finds_no_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let out = run(
        "train_cae",
        &[
            "--synthetic",
            "--demos",
            "2",
            "--steps",
            "10",
            "--size",
            "16",
            "--epochs",
            "1",
            "--steps-per-epoch",
            "1",
            "--batch",
            "4",
            "--quiet",
            "--resume",
            "--out",
            "cae",
        ],
        d.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("no checkpoint"), "{err}");
}

#[test]
fn make_dataset_rejects_a_bad_gif_position_before_writing_anything() {
    let d = tempfile::tempdir().unwrap();
    let out = run(
        "make_dataset",
        &[
            "--out",
            "ds",
            "--image-size",
            "16",
            "--gif-position",
            "nowhere",
        ],
        d.path(),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("nowhere"), "{err}");
    assert!(!d.path().join("ds").exists(), "it wrote before failing");
}
