//! The dependency line of the README's "Using the crates" works: a Cargo
//! project outside this workspace that depends on `mtrnn` by path builds
//! against the public API, offline.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The user's program: a small MTRNN, stepped, run in closed loop and
/// trained for a few epochs, through the public API only.
const MAIN_RS: &str = r#"use mtrnn::{InitialState, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, TrainConfig, Trainer};

fn main() -> Result<(), mtrnn::MtrnnError> {
    let model = Mtrnn::<f32>::new(MtrnnConfig::three_level(2, 8, 3, 1.0, 4.0, 16.0), 7)?;
    let mut state = model.initial_state(&InitialState::Learned(0))?;
    let mut out = Vec::new();
    for t in 0..5 {
        let x = 0.5 + 0.1 * t as f32;
        out = model.step(&mut state, &[x, 1.0 - x])?.to_vec();
    }
    assert_eq!(out.len(), 2);
    let rows: Vec<[f32; 2]> = (0..20)
        .map(|t| {
            let p = t as f32 * 0.3;
            [0.5 + 0.3 * p.sin(), 0.5 + 0.3 * p.cos()]
        })
        .collect();
    let seq = Sequence::from_rows(&rows)?;
    let run = model.generate(&InitialState::Learned(0), &seq, &MixSchedule::closed_loop(&[]))?;
    assert_eq!(run.len(), 20);
    let mut trainer = Trainer::new(model, TrainConfig {
        epochs: 3,
        optimizer: Optimizer::adam(0.01),
        ..Default::default()
    })?;
    let report = trainer.fit(std::slice::from_ref(&seq), None)?;
    println!("output {out:?}, loss {:e}", report.history[2].train_loss);
    Ok(())
}
"#;

/// The workspace's `target` directory: where this test binary lives
/// (`target/<profile>/deps/`), else `target/` beside the workspace root.
fn target_dir(workspace: &Path) -> PathBuf {
    std::env::current_exe()
        .ok()
        .and_then(|exe| {
            let deps = exe.ancestors().find(|p| p.ends_with("deps"))?;
            Some(deps.parent()?.parent()?.to_path_buf())
        })
        .unwrap_or_else(|| workspace.join("target"))
}

#[test]
fn a_crate_outside_the_workspace_builds_against_mtrnn_by_path() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .canonicalize()
        .unwrap();
    let workspace = crate_dir.parent().unwrap().parent().unwrap();
    let project = tempfile::tempdir().unwrap();
    let root = project.path();
    // A TOML literal string takes the path as it is (backslashes included).
    let manifest = format!(
        "[package]\nname = \"uses-mtrnn\"\nversion = \"0.1.0\"\nedition = \"2021\"\n\
         publish = false\n\n\
         [dependencies]\nmtrnn = {{ path = '{}' }}\n\n\
         # Its own workspace: not a member of any enclosing one.\n[workspace]\n",
        crate_dir.display()
    );
    std::fs::write(root.join("Cargo.toml"), manifest).unwrap();
    std::fs::create_dir(root.join("src")).unwrap();
    std::fs::write(root.join("src/main.rs"), MAIN_RS).unwrap();
    // The workspace's lock file pins the versions its own build fetched, so
    // resolution needs no network; cargo drops the entries this crate does
    // not use.
    std::fs::copy(workspace.join("Cargo.lock"), root.join("Cargo.lock")).unwrap();

    let cargo = std::env::var_os("CARGO")
        .map(PathBuf::from)
        .or_else(|| option_env!("CARGO").map(PathBuf::from))
        .unwrap_or_else(|| "cargo".into());
    // A folder of its own (the workspace's build holds `target/` itself
    // while this test runs) that persists, so later runs are incremental.
    let target = target_dir(workspace).join("external-crate");
    let start = Instant::now();
    let out = Command::new(&cargo)
        .args(["check", "--offline", "--quiet", "--manifest-path"])
        .arg(root.join("Cargo.toml"))
        .env("CARGO_TARGET_DIR", &target)
        .current_dir(root)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", cargo.display()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "`cargo check --offline` of a crate depending on mtrnn by path failed ({}):\n{stderr}",
        out.status
    );
    println!(
        "checked the external crate in {:.1} s (target {})",
        start.elapsed().as_secs_f64(),
        target.display()
    );
}
