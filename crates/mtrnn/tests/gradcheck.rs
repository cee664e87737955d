//! The hand-written BPTT gradient against central finite differences in
//! f64, for every weight block, bias, initial state and input value.
//!
//! The difference quotient is the fourth-order central stencil
//! `(8 (f(x+h) - f(x-h)) - (f(x+2h) - f(x-2h))) / 12h` with h = 1e-3: its
//! truncation error (O(h^4)) and rounding error (about 1e-16 * L / h) both
//! sit far below the 1e-6 relative bound, even for gradients near 1e-7.

mod common;

use common::*;
use mtrnn::{MixSchedule, Mtrnn, MtrnnConfig, Sequence, TrainConfig, Trainer};
use proptest::prelude::*;

fn loss(model: &Mtrnn<f64>, data: &[Sequence<f64>], cfg: &TrainConfig) -> f64 {
    let mut t = Trainer::new(model.clone(), cfg.clone()).unwrap();
    t.gradients(data).unwrap().loss
}

/// Fourth-order central difference of `f` at 0.
fn fd(h: f64, f: impl Fn(f64) -> f64) -> f64 {
    (8.0 * (f(h) - f(-h)) - (f(2.0 * h) - f(-2.0 * h))) / (12.0 * h)
}

/// Relative error, with a floor of 1e-5 times the largest gradient
/// magnitude of the check (`scale`): an element a hundred thousand times
/// smaller than the gradient's scale is judged by its absolute error, since
/// its difference quotient is dominated by rounding (about 1e-16 * L / h).
fn rel_err(a: f64, b: f64, scale: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-5 * scale).max(1e-300)
}

/// Checks every parameter and every input value; returns the worst
/// relative error and what it was.
fn check(
    config: MtrnnConfig,
    data: Vec<Sequence<f64>>,
    tc: TrainConfig,
    seed: u64,
) -> (f64, String) {
    let mut model = Mtrnn::<f64>::new(config, seed).unwrap();
    randomise(&mut model, seed + 1);
    let mut trainer = Trainer::new(model.clone(), tc.clone()).unwrap();
    let g = trainer.gradients(&data).unwrap();
    let h = 1e-3;
    let scale = g
        .weights
        .iter()
        .chain(&g.bias)
        .chain(&g.init_u)
        .chain(g.inputs.iter().flatten())
        .fold(0.0f64, |m, v| m.max(v.abs()));
    let mut worst = (0.0f64, String::new());
    let mut note = |e: f64, what: String| {
        if e > worst.0 {
            worst = (e, what);
        }
    };
    let n = model.neurons();
    // Weights (masked entries only: the rest are not parameters).
    for k in 0..n * n {
        if !model.mask()[k] {
            assert_eq!(g.weights[k], 0.0);
            continue;
        }
        let f = |d: f64| {
            let mut w = model.weights().to_vec();
            w[k] += d;
            loss(
                &Mtrnn::from_parts(
                    model.config().clone(),
                    w,
                    model.bias().to_vec(),
                    model.initial_states().to_vec(),
                )
                .unwrap(),
                &data,
                &tc,
            )
        };
        let fd = fd(h, f);
        note(
            rel_err(g.weights[k], fd, scale),
            format!("w[{}][{}] g={:e} fd={fd:e}", k / n, k % n, g.weights[k]),
        );
    }
    for k in 0..n {
        let f = |d: f64| {
            let mut b = model.bias().to_vec();
            b[k] += d;
            loss(
                &Mtrnn::from_parts(
                    model.config().clone(),
                    model.weights().to_vec(),
                    b,
                    model.initial_states().to_vec(),
                )
                .unwrap(),
                &data,
                &tc,
            )
        };
        note(rel_err(g.bias[k], fd(h, f), scale), format!("b[{k}]"));
    }
    for k in 0..model.initial_states().len() {
        let learnable = model.learnable_init_mask()[k % n];
        if !learnable {
            assert_eq!(g.init_u[k], 0.0);
            continue;
        }
        let f = |d: f64| {
            let mut u = model.initial_states().to_vec();
            u[k] += d;
            loss(
                &Mtrnn::from_parts(
                    model.config().clone(),
                    model.weights().to_vec(),
                    model.bias().to_vec(),
                    u,
                )
                .unwrap(),
                &data,
                &tc,
            )
        };
        note(
            rel_err(g.init_u[k], fd(h, f), scale),
            format!("u0[{}][{}]", k / n, k % n),
        );
    }
    for (i, s) in data.iter().enumerate() {
        for k in 0..s.as_slice().len() {
            let perturbed = |d: f64| {
                let mut v = s.as_slice().to_vec();
                v[k] += d;
                let mut all = data.clone();
                let mut p = Sequence::new(v, s.width()).unwrap();
                if let Some(w) = s.step_weights() {
                    p = p.with_step_weights(w.to_vec()).unwrap();
                }
                if let Some(w) = s.channel_weights() {
                    p = p.with_channel_weights(w.to_vec()).unwrap();
                }
                all[i] = p;
                loss(&model, &all, &tc)
            };
            note(
                rel_err(g.inputs[i][k], fd(h, perturbed), scale),
                format!("input seq {i} value {k}"),
            );
        }
    }
    worst
}

#[test]
fn every_block_bias_init_and_input_matches_finite_differences() {
    // Unequal lengths, per-sequence Cf(0)/Cs(0), time-varying partial
    // closed loop with an external channel group, per-group loss weights.
    let data = wave_data::<f64>(3, &[9, 7, 5], 3);
    let tc = TrainConfig {
        mix: MixSchedule::constant(0.3, &[])
            .then(4, 0.8, &[("motor", 0.6)])
            .with_external(&["instr"]),
        loss_weights: vec![("motor".into(), 1.0), ("instr".into(), 0.4)],
        chunks: 2,
        ..Default::default()
    };
    let (err, what) = check(small_config(3), data, tc, 11);
    eprintln!("worst relative error {err:e} at {what}");
    assert!(err < 1e-6, "worst relative error {err:e} at {what}");
}

#[test]
fn teacher_forced_paper_topology_matches_finite_differences() {
    let cfg = MtrnnConfig::three_level(2, 4, 2, 1.0, 3.0, 10.0);
    let data = wave_data::<f64>(2, &[12], 5);
    let (err, what) = check(cfg, data, TrainConfig::default(), 2);
    assert!(err < 1e-6, "worst relative error {err:e} at {what}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, .. ProptestConfig::default() })]

    /// Random small configurations: sizes, taus, lengths, mix ratios.
    #[test]
    fn gradient_check_holds_on_random_configs(
        io in 1usize..4, fast in 1usize..5, slow in 1usize..4,
        tau_f in 1.0f64..4.0, tau_s in 2.0f64..20.0,
        lens in proptest::collection::vec(3usize..9, 1..4),
        r in 0.0f64..1.0, seed in 0u64..1000,
        dense in any::<bool>(),
    ) {
        let rows = lens.len();
        let cfg = if dense && io == 2 {
            dense_four_group(rows)
        } else {
            MtrnnConfig::three_level(io, fast, slow, 1.0, tau_f, tau_s)
                .with_init_mode(mtrnn::InitMode::PerSequence(rows))
        };
        let width = cfg.io_size();
        let data = wave_data::<f64>(width, &lens, seed);
        let tc = TrainConfig { mix: MixSchedule::constant(r, &[]), chunks: 1 + (seed as usize % 3), ..Default::default() };
        let (err, what) = check(cfg, data, tc, seed);
        prop_assert!(err < 1e-6, "worst relative error {:e} at {}", err, what);
    }
}

/// Group loss weights, an external instruction group and a partly closed
/// loop over two chunks: the set-up the weight tests check gradients in.
fn weighted_config() -> TrainConfig {
    TrainConfig {
        mix: MixSchedule::constant(0.3, &[]).with_external(&["instr"]),
        loss_weights: vec![("motor".into(), 1.5), ("instr".into(), 0.4)],
        chunks: 2,
        ..Default::default()
    }
}

#[test]
fn step_weights_match_finite_differences_and_weigh_each_step() {
    // Per-step loss weights (one sequence weighted, zeros included) on top of
    // per-group weights and a partly closed loop: the gradient still matches
    // finite differences, all-ones weights change no bit, and a step of
    // weight 4 counts four times.
    let data = wave_data::<f64>(3, &[9, 7, 5], 3);
    let weighted: Vec<Sequence<f64>> = data
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let w = (0..s.len()).map(|t| [1.0, 4.0, 0.0][(t + i) % 3]).collect();
            s.clone().with_step_weights(w).unwrap()
        })
        .collect();
    let tc = weighted_config();
    let (err, what) = check(small_config(3), weighted.clone(), tc.clone(), 5);
    assert!(err < 1e-6, "worst relative error {err:e} at {what}");

    let mut model = Mtrnn::<f64>::new(small_config(3), 5).unwrap();
    randomise(&mut model, 6);
    let ones: Vec<Sequence<f64>> = data
        .iter()
        .map(|s| s.clone().with_step_weights(vec![1.0; s.len()]).unwrap())
        .collect();
    let grads = |d: &[Sequence<f64>]| {
        let mut t = Trainer::new(model.clone(), tc.clone()).unwrap();
        let g = t.gradients(d).unwrap();
        (
            g.loss.to_bits(),
            g.weights.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        )
    };
    assert_eq!(grads(&ones), grads(&data), "weights of 1 are no weights");
    // Weight 4 on every step: four times the loss.
    let four: Vec<Sequence<f64>> = data
        .iter()
        .map(|s| s.clone().with_step_weights(vec![4.0; s.len()]).unwrap())
        .collect();
    let (l1, l4) = (loss(&model, &data, &tc), loss(&model, &four, &tc));
    assert!((l4 - 4.0 * l1).abs() <= 1e-12 * l4, "{l4} against 4 x {l1}");
    assert!(data[0].clone().with_step_weights(vec![1.0; 2]).is_err());
    assert!(data[0]
        .clone()
        .with_step_weights(vec![f64::NAN; data[0].len()])
        .is_err());
}

#[test]
fn channel_weights_match_finite_differences_and_leave_unweighted_targets_out() {
    // Per-sequence channel weights (zeros included, one sequence without)
    // on top of step weights, group weights and a partly closed loop: the
    // gradient still matches finite differences, and all-ones weights
    // change no bit.
    let data = wave_data::<f64>(3, &[9, 7, 5], 3);
    let width = data[0].width();
    let weighted: Vec<Sequence<f64>> = data
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let steps = (0..s.len()).map(|t| [1.0, 2.0][(t + i) % 2]).collect();
            let s = s.clone().with_step_weights(steps).unwrap();
            if i == 1 {
                return s;
            }
            let w = (0..width).map(|k| [1.0, 0.0, 3.0][(k + i) % 3]).collect();
            s.with_channel_weights(w).unwrap()
        })
        .collect();
    let tc = weighted_config();
    let (err, what) = check(small_config(3), weighted, tc.clone(), 7);
    assert!(err < 1e-6, "worst relative error {err:e} at {what}");

    let mut model = Mtrnn::<f64>::new(small_config(3), 7).unwrap();
    randomise(&mut model, 8);
    let ones: Vec<Sequence<f64>> = data
        .iter()
        .map(|s| s.clone().with_channel_weights(vec![1.0; width]).unwrap())
        .collect();
    let grads = |d: &[Sequence<f64>], tc: &TrainConfig| {
        let mut t = Trainer::new(model.clone(), tc.clone()).unwrap();
        let g = t.gradients(d).unwrap();
        (
            g.loss.to_bits(),
            g.weights.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        )
    };
    assert_eq!(
        grads(&ones, &tc),
        grads(&data, &tc),
        "weights of 1 are no weights"
    );
    // In closed loop the observations after step 0 are targets only: with
    // channel 0 weighted 0, what it holds after step 0 changes nothing.
    let closed = TrainConfig {
        mix: MixSchedule::constant(1.0, &[]),
        ..Default::default()
    };
    let mut cw = vec![1.0; width];
    cw[0] = 0.0;
    let zeroed: Vec<Sequence<f64>> = data
        .iter()
        .map(|s| s.clone().with_channel_weights(cw.clone()).unwrap())
        .collect();
    let moved: Vec<Sequence<f64>> = zeroed
        .iter()
        .map(|s| {
            let mut v = s.as_slice().to_vec();
            for t in 1..s.len() {
                v[t * width] = 1.0 - v[t * width];
            }
            Sequence::new(v, width)
                .unwrap()
                .with_channel_weights(cw.clone())
                .unwrap()
        })
        .collect();
    assert_eq!(grads(&zeroed, &closed), grads(&moved, &closed));
    assert_ne!(grads(&data, &closed).0, grads(&zeroed, &closed).0);
    assert!(data[0].clone().with_channel_weights(vec![1.0; 2]).is_err());
    assert!(data[0]
        .clone()
        .with_channel_weights(vec![-1.0; width])
        .is_err());
}
