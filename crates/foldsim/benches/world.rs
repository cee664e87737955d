//! Speed of the simulated cell: `cargo bench -p foldsim --bench world`.
//!
//! * Rendering: every frame of a demonstrated A-B-C-D sequence at p1 (home
//!   poses, reaching arms, folds in progress), 112 x 112 with the default
//!   camera, each timed on its own after its step's command; three passes,
//!   median over all frames. A frame whose cloth did not change reuses the
//!   cloth layer and redraws only the arms, so the median over the frames
//!   with a fold in progress (redrawn in full) is printed as well.
//! * Dataset generation: the paper's training set (patterns 1-3 at the 4
//!   training positions: 12 sequences of 608 steps) plus the test
//!   references (pattern 4 at the 6 test positions), with a camera frame at
//!   every step, as `examples/make_dataset.rs` records them (without
//!   writing files); three runs, median.
//!
//! The last line is `render_ms=<median> dataset_s=<median>`.

use std::time::Instant;

use foldsim::record::record_sequence;
use foldsim::{training_positions, DatasetPlan, RecordOptions, Subtask, World, WorldConfig};

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let config = WorldConfig::default();
    let p1 = &training_positions()[0];
    let mut world = World::new(config.clone(), p1)?;

    // The commands of one demonstrated sequence, to replay.
    let order = [Subtask::A, Subtask::B, Subtask::C, Subtask::D];
    let opts = RecordOptions {
        instruction_steps: 20,
        frames: false,
    };
    let seq = record_sequence(&mut world, "pattern1", &order, p1, 1, &opts)?;
    let mut buf = vec![0u8; config.camera.frame_len()];
    let mut all = Vec::new();
    let mut redrawn = Vec::new();
    for _ in 0..3 {
        world.reset(p1)?;
        for s in &seq.subtasks {
            for t in 0..s.steps() {
                let before = world.cloth().clone();
                let (q, g) = (
                    &s.joints[t * 12..(t + 1) * 12],
                    &s.grippers[t * 2..(t + 1) * 2],
                );
                world.command(q, g)?;
                let changed = world.cloth() != &before;
                let t0 = Instant::now();
                world.render_into(&mut buf)?;
                let ms = t0.elapsed().as_secs_f64() * 1e3;
                all.push(ms);
                if changed {
                    redrawn.push(ms);
                }
            }
        }
    }
    let render = median(&mut all);
    let full = median(&mut redrawn);
    let (n, m) = (all.len(), redrawn.len());
    println!(
        "render: {n} frames of {}x{} (supersample {}): median {render:.4} ms, p90 {:.4} ms, max {:.4} ms",
        config.camera.width,
        config.camera.height,
        config.camera.supersample,
        all[n * 9 / 10],
        all[n - 1]
    );
    println!(
        "render: {m} of them with a fold in progress (cloth redrawn): median {full:.4} ms, p90 {:.4} ms",
        redrawn.get(m * 9 / 10).copied().unwrap_or(f64::NAN)
    );

    let train = DatasetPlan::paper_training(2024);
    let test = DatasetPlan::paper_test(2024);
    let options = RecordOptions::default();
    let mut dataset_s = Vec::new();
    for run in 0..3 {
        let t0 = Instant::now();
        let a = train.record(&mut world, &options)?;
        let b = test.record(&mut world, &options)?;
        let s = t0.elapsed().as_secs_f64();
        let steps: usize = a.iter().chain(&b).map(|r| r.steps()).sum();
        println!(
            "dataset run {run}: {} training + {} test sequences, {steps} steps with frames, {s:.3} s",
            a.len(),
            b.len()
        );
        dataset_s.push(s);
    }
    let dataset = median(&mut dataset_s);
    println!("render_ms={render:.4} dataset_s={dataset:.3}");
    Ok(())
}
