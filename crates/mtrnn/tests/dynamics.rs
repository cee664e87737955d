//! Properties of the dynamics: instruction switching from a shared initial
//! state, point attractors under a held input, boundedness, determinism.

mod common;

use std::sync::OnceLock;

use common::*;
use mtrnn::{
    ChannelGroup, InitialState, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, TrainConfig,
    Trainer,
};
use proptest::prelude::*;

const BEHAVIOUR: usize = 40;
/// Instruction pulse length, and the hold between pulse and motion.
const PULSE: usize = 5;
const HOLD: usize = 5;
/// Closed-loop motor MSE bound over the behaviour phase.
const SWITCH_MSE_BOUND: f64 = 5e-4;

/// One subtask: an instruction phase at the home pose (0.5, 0.5) (wait
/// `wait` steps, instruction `k` on for PULSE steps, hold HOLD steps), then
/// a 40-step motion that differs by instruction and returns home. The wait
/// varies between subtasks, so the network cannot count its way through
/// the phase: it must wait for the instruction in a resting state.
fn subtask(k: usize, wait: usize, rows: &mut Vec<Vec<f64>>) {
    let phase = wait + PULSE + HOLD;
    for t in 0..phase + BEHAVIOUR {
        let mut row = vec![0.5, 0.5, 0.0, 0.0, 0.0];
        if (wait..wait + PULSE).contains(&t) {
            row[2 + k] = 1.0;
        }
        if t >= phase {
            let s = ((t - phase) as f64 / BEHAVIOUR as f64 * std::f64::consts::PI).sin();
            let (dx, dy) = [(0.3, 0.0), (0.0, 0.3), (-0.25, -0.25)][k];
            row[0] += dx * s;
            row[1] += dy * s;
        }
        rows.push(row);
    }
}

/// A sequence of (instruction, wait) subtasks.
fn pattern_of(ks: &[(usize, usize)]) -> Sequence<f64> {
    let mut rows = Vec::new();
    for &(k, w) in ks {
        subtask(k, w, &mut rows);
    }
    Sequence::from_rows(&rows).unwrap()
}

/// The training set: three two-subtask patterns that share one initial
/// state; every subtask appears first in one pattern and second in another.
fn training_set() -> Vec<Sequence<f64>> {
    vec![
        pattern_of(&[(0, 8), (1, 30)]),
        pattern_of(&[(1, 19), (2, 8)]),
        pattern_of(&[(2, 30), (0, 19)]),
    ]
}

/// The first subtask of training pattern `k` alone, as a test sequence.
fn first_subtask(k: usize) -> (Sequence<f64>, usize) {
    let wait = [8, 19, 30][k];
    (pattern_of(&[(k, wait)]), wait + PULSE + HOLD)
}

fn switch_config() -> MtrnnConfig {
    MtrnnConfig::three_level(5, 24, 6, 1.0, 3.0, 12.0).with_io_channels(vec![
        ChannelGroup::new("motor", 2),
        ChannelGroup::new("instruction", 3),
    ])
}

/// The network trained once for this file: three patterns from one shared
/// Cs(0), closed loop on the motor channels (ratio 0.9) in training.
fn trained() -> &'static Mtrnn<f64> {
    static MODEL: OnceLock<Mtrnn<f64>> = OnceLock::new();
    MODEL.get_or_init(|| {
        let data = training_set();
        let model = Mtrnn::<f64>::new(switch_config(), 3).unwrap();
        let cfg = TrainConfig {
            epochs: 3000,
            optimizer: Optimizer::adam(0.01),
            mix: MixSchedule::constant(0.9, &[]).with_external(&["instruction"]),
            clip_grad_norm: Some(1.0),
            input_noise_std: 0.01,
            // The instruction is external: asking the network to predict
            // when it comes would make it keep time instead of resting.
            loss_weights: vec![("instruction".into(), 0.0)],
            seed: 1,
            ..Default::default()
        };
        let mut t = Trainer::new(model, cfg).unwrap();
        let r = t.fit(&data, None).unwrap();
        eprintln!(
            "instruction-switching net trained: final loss {:.2e}",
            r.history.last().unwrap().train_loss
        );
        t.into_model()
    })
}

#[test]
fn instruction_switching_reproduces_each_pattern_in_closed_loop() {
    let model = trained();
    let mix = MixSchedule::closed_loop(&["instruction"]);
    for k in 0..3 {
        let (seq, phase) = first_subtask(k);
        let g = model
            .generate(&InitialState::Learned(0), &seq, &mix)
            .unwrap();
        // MSE on the motor channels over the behaviour phase.
        let mut sse = 0.0;
        for t in phase..phase + BEHAVIOUR {
            let p = g.prediction(t).unwrap();
            sse += p[..2]
                .iter()
                .zip(&seq.row(t)[..2])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
        }
        let mse = sse / (2 * BEHAVIOUR) as f64;
        eprintln!("subtask {k}: closed-loop motor MSE {mse:.2e}");
        assert!(
            mse < SWITCH_MSE_BOUND,
            "subtask {k}: MSE {mse:e} >= {SWITCH_MSE_BOUND:e}"
        );
        // The instruction decides: the same start with the next
        // instruction gives that instruction's motion instead.
        let other = (k + 1) % 3;
        let mut switched = seq.as_slice().to_vec();
        let wait = phase - PULSE - HOLD;
        for t in wait..wait + PULSE {
            switched[t * 5 + 2 + k] = 0.0;
            switched[t * 5 + 2 + other] = 1.0;
        }
        let switched = Sequence::new(switched, 5).unwrap();
        let g2 = model
            .generate(&InitialState::Learned(0), &switched, &mix)
            .unwrap();
        let mut dist = 0.0;
        for t in phase..phase + BEHAVIOUR {
            let (p, q) = (g.prediction(t).unwrap(), g2.prediction(t).unwrap());
            dist += (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
        }
        assert!(
            dist / (2 * BEHAVIOUR) as f64 > 10.0 * mse,
            "instruction {other} did not change the motion"
        );
    }
}

/// Steps and distance for the attractor property.
const ATTRACTOR_STEPS: usize = 200;
const ATTRACTOR_EPS: f64 = 1e-3;

fn held_run(model: &Mtrnn<f64>, ctx_u: &[f64], steps: usize) -> Vec<f64> {
    let mut u0 = vec![0.0; model.neurons()];
    u0[model.io_size()..].copy_from_slice(ctx_u);
    let mut s = model.initial_state(&InitialState::Custom(u0)).unwrap();
    let held = [0.5, 0.5, 0.0, 0.0, 0.0]; // home pose, no instruction
    for _ in 0..steps {
        model.step(&mut s, &held).unwrap();
    }
    s.activations()[model.io_size()..].to_vec()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Under the held instruction-phase input (home pose, no instruction),
    /// trajectories from random context states converge: after
    /// ATTRACTOR_STEPS steps, any two are within ATTRACTOR_EPS (max-norm of
    /// the context activations).
    #[test]
    fn held_input_is_a_point_attractor(
        a in proptest::collection::vec(-4.0f64..4.0, 30),
        b in proptest::collection::vec(-4.0f64..4.0, 30),
    ) {
        let model = trained();
        let ya = held_run(model, &a, ATTRACTOR_STEPS);
        let yb = held_run(model, &b, ATTRACTOR_STEPS);
        let d = ya.iter().zip(&yb).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        prop_assert!(d < ATTRACTOR_EPS, "distance {} after {} steps", d, ATTRACTOR_STEPS);
    }

    /// |u_i(t)| <= max(|u_i(0)|, sum_j |w_ij| + |b_i|) for any inputs in [0, 1].
    #[test]
    fn internal_states_stay_bounded(
        seed in 0u64..500,
        inputs in proptest::collection::vec(proptest::collection::vec(0.0f64..=1.0, 3), 1..80),
        scale in 0.5f64..8.0,
    ) {
        let mut cfg = small_config(1);
        cfg.weight_scale = scale;
        let mut model = Mtrnn::<f64>::new(cfg, seed).unwrap();
        randomise(&mut model, seed);
        let n = model.neurons();
        let bound: Vec<f64> = (0..n)
            .map(|i| {
                let row: f64 = model.weights()[i * n..(i + 1) * n].iter().map(|w| w.abs()).sum();
                (row + model.bias()[i].abs()).max(model.initial_states()[i].abs()) + 1e-9
            })
            .collect();
        let mut s = model.initial_state(&InitialState::Learned(0)).unwrap();
        for x in &inputs {
            model.step(&mut s, x).unwrap();
            for (i, u) in s.u().iter().enumerate() {
                prop_assert!(u.abs() <= bound[i], "neuron {} u = {} > {}", i, u, bound[i]);
            }
        }
    }

    /// Generation is deterministic, and save -> load -> forward is
    /// bit-identical.
    #[test]
    fn generation_is_deterministic_and_survives_a_round_trip(seed in 0u64..1000, r in 0.0f64..=1.0) {
        let mut model = Mtrnn::<f32>::new(small_config(2), seed).unwrap();
        randomise(&mut model, seed);
        let data = wave_data::<f32>(3, &[17], seed);
        let mix = MixSchedule::constant(r, &[]).with_external(&["instr"]);
        let g1 = model.generate(&InitialState::Learned(1), &data[0], &mix).unwrap();
        let g2 = model.generate(&InitialState::Learned(1), &data[0], &mix).unwrap();
        prop_assert_eq!(&g1.predictions().unwrap(), &g2.predictions().unwrap());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        model.save(&path).unwrap();
        let loaded = Mtrnn::<f32>::load(&path).unwrap();
        let g3 = loaded.generate(&InitialState::Learned(1), &data[0], &mix).unwrap();
        prop_assert_eq!(g1.predictions().unwrap(), g3.predictions().unwrap());
        for t in 0..g1.len() {
            prop_assert_eq!(g1.activation(t).unwrap(), g3.activation(t).unwrap());
        }
    }
}

#[test]
fn step_by_step_equals_batched_generation() {
    let mut model = Mtrnn::<f32>::new(small_config(1), 5).unwrap();
    randomise(&mut model, 5);
    let seq = &wave_data::<f32>(3, &[25], 1)[0];
    let mix = MixSchedule::constant(0.7, &[]).with_external(&["instr"]);
    let g = model.generate(&InitialState::Mean, seq, &mix).unwrap();
    let r = mix.resolve::<f32>(model.config()).unwrap();
    let mut s = model.initial_state(&InitialState::Mean).unwrap();
    for t in 0..seq.len() - 1 {
        let out = model
            .step_mixed(&mut s, seq.row(t), r.at(t))
            .unwrap()
            .to_vec();
        let want = g.prediction(t + 1).unwrap();
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "step {t}: {a} vs {b}");
        }
    }
    assert_eq!(s.group("Cs").unwrap().activation.len(), 3);
}
