//! The CSV loss log across reruns and resumes: a fresh run starts a fresh
//! log, a resumed run continues it from the checkpoint's epoch (dropping
//! the rows a killed run wrote after its last checkpoint, and any
//! half-written last line), so every epoch appears exactly once.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use mtrnn::{Mtrnn, Optimizer, Sequence, TrainConfig, Trainer};

const HEADER: &str = "epoch,train_loss,val_loss,grad_norm,elapsed_s";

fn data() -> Vec<Sequence<f32>> {
    wave_data::<f32>(3, &[30, 24, 27], 5)
}

fn config(epochs: usize, log: &Path, checkpoint: Option<PathBuf>) -> TrainConfig {
    TrainConfig {
        epochs,
        optimizer: Optimizer::adam(0.01),
        log_csv: Some(log.to_path_buf()),
        checkpoint,
        checkpoint_every: 1000,
        seed: 3,
        ..Default::default()
    }
}

fn fresh(cfg: TrainConfig) -> Trainer<f32> {
    Trainer::new(Mtrnn::<f32>::new(small_config(3), 11).unwrap(), cfg).unwrap()
}

/// One parsed row: epoch, train loss, gradient norm, elapsed seconds.
type Row = (usize, f64, f64, f64);

/// Parses a log, checking that it is a clean CSV: the header first, then
/// rows of five well-formed fields, and a newline after the last one.
fn rows(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.ends_with('\n'), "the log ends mid-line:\n{text}");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(HEADER), "log:\n{text}");
    lines
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            assert_eq!(f.len(), 5, "malformed row `{line}` in:\n{text}");
            assert!(f[2].is_empty(), "no validation set, no val_loss: `{line}`");
            let num = |s: &str| {
                s.parse::<f64>()
                    .unwrap_or_else(|_| panic!("malformed row `{line}` in:\n{text}"))
            };
            let epoch = f[0]
                .parse()
                .unwrap_or_else(|_| panic!("malformed row `{line}` in:\n{text}"));
            (epoch, num(f[1]), num(f[3]), num(f[4]))
        })
        .collect()
}

fn epochs_of(rows: &[Row]) -> Vec<usize> {
    rows.iter().map(|r| r.0).collect()
}

/// Writes the log of an uninterrupted `epochs`-epoch run to `path`.
fn straight_run(epochs: usize, path: &Path) -> Vec<Row> {
    fresh(config(epochs, path, None))
        .fit(&data(), None)
        .unwrap();
    rows(path)
}

/// A run of `total` epochs that saved a checkpoint after `at` of them
/// (kept at the returned path), as a run killed after epoch `total` leaves
/// it: the log holds rows past the checkpoint.
fn run_past_a_checkpoint(dir: &Path, log: &Path, at: usize, total: usize) -> PathBuf {
    let ck = dir.join("train.ck");
    let mut t = fresh(config(at, log, Some(ck.clone())));
    t.fit(&data(), None).unwrap();
    let kept = dir.join(format!("epoch{at}.ck"));
    std::fs::copy(&ck, &kept).unwrap();
    t.set_config(config(total, log, Some(ck))).unwrap();
    t.fit(&data(), None).unwrap();
    assert_eq!(epochs_of(&rows(log)), (0..total).collect::<Vec<_>>());
    kept
}

fn resume_to(checkpoint: &Path, epochs: usize, log: &Path, at: usize) {
    let mut t = Trainer::<f32>::resume(checkpoint, None).unwrap();
    assert_eq!(t.epochs_completed(), at);
    let mut cfg = t.config().clone();
    cfg.epochs = epochs;
    cfg.log_csv = Some(log.to_path_buf());
    t.set_config(cfg).unwrap();
    let report = t.fit(&data(), None).unwrap();
    assert_eq!(report.history.first().map(|s| s.epoch), Some(at));
    assert_eq!(report.epochs_completed, epochs);
}

/// The rows match an uninterrupted run's, epoch for epoch (the resume is
/// bit-exact), and the elapsed time never goes back.
fn assert_same_run(got: &[Row], straight: &[Row]) {
    assert_eq!(epochs_of(got), epochs_of(straight));
    for (g, s) in got.iter().zip(straight) {
        assert_eq!((g.1, g.2), (s.1, s.2), "epoch {}", g.0);
    }
    assert!(
        got.windows(2).all(|w| w[0].3 <= w[1].3),
        "elapsed_s goes back: {got:?}"
    );
}

#[test]
fn a_fresh_run_into_an_existing_log_starts_it_afresh() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("mtrnn_loss.csv");
    let epochs = 6;
    let first = straight_run(epochs, &log);
    assert_eq!(epochs_of(&first), (0..epochs).collect::<Vec<_>>());
    // A retrain (a new trainer, epoch 0) into the same file.
    let second = straight_run(epochs, &log);
    assert_eq!(
        epochs_of(&second),
        (0..epochs).collect::<Vec<_>>(),
        "each epoch exactly once"
    );
    assert_same_run(&second, &first);
}

#[test]
fn a_resume_continues_the_log_at_the_checkpoint_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let (at, total) = (4, 10);
    let straight = straight_run(total, &dir.path().join("straight.csv"));
    let log = dir.path().join("mtrnn_loss.csv");
    // Rows 4..8 are past the checkpoint, as after a kill at epoch 8.
    let ck = run_past_a_checkpoint(dir.path(), &log, at, 8);
    resume_to(&ck, total, &log, at);
    let got = rows(&log);
    assert_eq!(
        epochs_of(&got),
        (0..total).collect::<Vec<_>>(),
        "epochs 0..{total}, each once, in order"
    );
    assert_same_run(&got, &straight);
}

#[test]
fn a_half_written_last_line_does_not_survive_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let (at, total) = (3, 7);
    let straight = straight_run(total, &dir.path().join("straight.csv"));
    let log = dir.path().join("mtrnn_loss.csv");
    let ck = run_past_a_checkpoint(dir.path(), &log, at, 5);
    // The kill came while epoch 5's row was being written.
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str("5,1.2345");
    std::fs::write(&log, text).unwrap();
    resume_to(&ck, total, &log, at);
    let got = rows(&log);
    assert_eq!(epochs_of(&got), (0..total).collect::<Vec<_>>());
    assert_same_run(&got, &straight);
}

#[test]
fn a_resume_without_a_log_starts_one_at_the_checkpoint_epoch() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("mtrnn_loss.csv");
    let ck = run_past_a_checkpoint(dir.path(), &log, 2, 4);
    std::fs::remove_file(&log).unwrap();
    resume_to(&ck, 5, &log, 2);
    assert_eq!(epochs_of(&rows(&log)), [2, 3, 4]);
}
