//! The hand-written BPTT against candle's autograd on the same model, in
//! f32 (relative error < 1e-4). The candle graph lives in `oracle/`, and the
//! benchmark times the same graph.

mod common;
mod oracle;

use common::*;
use mtrnn::{MixSchedule, Mtrnn, MtrnnConfig, Sequence, TrainConfig, Trainer};

/// Relative error of two gradient vectors: ||a - b|| / ||b||, and the worst
/// element error relative to the vector's largest magnitude.
fn compare(name: &str, hand: &[f32], oracle: &[f32]) -> f64 {
    assert_eq!(hand.len(), oracle.len(), "{name}: lengths");
    let diff: f64 = hand
        .iter()
        .zip(oracle)
        .map(|(a, b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let norm: f64 = oracle
        .iter()
        .map(|b| (*b as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let scale = oracle.iter().fold(0f32, |m, b| m.max(b.abs())) as f64;
    let worst = hand
        .iter()
        .zip(oracle)
        .map(|(a, b)| ((a - b) as f64).abs())
        .fold(0.0, f64::max);
    let rel = if norm == 0.0 { diff } else { diff / norm };
    let rel_elem = if scale == 0.0 { worst } else { worst / scale };
    eprintln!("{name}: relative norm error {rel:.2e}, worst element / max {rel_elem:.2e}");
    rel.max(rel_elem)
}

fn run(config: MtrnnConfig, data: Vec<Sequence<f32>>, mix: MixSchedule, seed: u64) {
    let mut model = Mtrnn::<f32>::new(config, seed).unwrap();
    randomise(&mut model, seed);
    let rows: Vec<u32> = match model.config().init_mode {
        mtrnn::InitMode::Shared => vec![0; data.len()],
        mtrnn::InitMode::PerSequence(_) => (0..data.len() as u32).collect(),
    };
    let params = oracle::OracleParams::new(&model).unwrap();
    let og = params.grads(&model, &data, &rows, &mix).unwrap();
    let mut trainer = Trainer::new(
        model,
        TrainConfig {
            mix,
            ..Default::default()
        },
    )
    .unwrap();
    let hg = trainer.gradients(&data).unwrap();
    let lerr = (hg.loss - og.loss).abs() / og.loss;
    eprintln!("loss: hand {} candle {} (rel {lerr:.2e})", hg.loss, og.loss);
    assert!(lerr < 1e-5);
    for (name, h, o) in [
        ("weights", &hg.weights, &og.weights),
        ("bias", &hg.bias, &og.bias),
        ("init_u", &hg.init_u, &og.init_u),
    ] {
        let e = compare(name, h, o);
        assert!(e < 1e-4, "{name}: relative error {e:e} >= 1e-4");
    }
}

#[test]
fn matches_candle_autograd_on_a_small_model() {
    let data = wave_data::<f32>(3, &[30, 22, 16], 9);
    let mix = MixSchedule::constant(0.5, &[]).with_external(&["instr"]);
    run(small_config(3), data, mix, 4);
}

#[test]
fn matches_candle_autograd_on_the_paper_sized_model() {
    // 27/80/20, shared Cs(0), teacher forcing, 4 sequences x 80 steps.
    let data = wave_data::<f32>(27, &[80, 80, 80, 80], 21);
    run(
        MtrnnConfig::default(),
        data,
        MixSchedule::teacher_forcing(),
        8,
    );
}

#[test]
fn matches_candle_autograd_closed_loop_dense_groups() {
    let data = wave_data::<f32>(2, &[25, 19], 2);
    run(dense_four_group(2), data, MixSchedule::closed_loop(&[]), 6);
}
