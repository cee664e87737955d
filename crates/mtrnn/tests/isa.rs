//! Every `f32` kernel set this CPU has against the portable one, and the
//! choice of kernel set through `MOTION_SWITCHING_ISA` and the API.
//!
//! Tolerances are the ones `Float::gemm_acc` and `Float::sigmoid_inplace`
//! document: `avx2` and `avx512` only round differently from `portable`
//! (fused multiply-adds, panel sums), which on this small
//! model stays below 1e-5 relative in the loss and 1e-4 of the largest
//! gradient entry (the test's allowance, a hundred times what the
//! per-GEMM bound gives here).
//!
//! CI reruns this file under each `MOTION_SWITCHING_ISA` the machine has;
//! the comparisons set the level through the API and so do not depend on
//! the variable, the default-choice checks read it.

use std::process::Command;
use std::sync::Mutex;

use mtrnn::{
    set_isa, EpochStats, Gradients, InitialState, Isa, MixSchedule, Mtrnn, MtrnnConfig, Optimizer,
    Sequence, TrainConfig, Trainer, ISA_ENV,
};

/// `set_isa` is process-wide: tests that change it take turns.
static LEVEL: Mutex<()> = Mutex::new(());

fn lock() -> std::sync::MutexGuard<'static, ()> {
    LEVEL.lock().unwrap_or_else(|e| e.into_inner())
}

/// 6 IO + 60 fast + 10 slow = 76 neurons, padded to 80: one 64-column and
/// one 16-column block of the AVX-512 kernel; 7 sequences in one chunk:
/// a 6-row and a 1-row block; 7 x 80 stored steps: several 256-step panels
/// of the weight-gradient GEMM.
fn model() -> Mtrnn<f32> {
    Mtrnn::new(MtrnnConfig::three_level(6, 60, 10, 1.0, 4.0, 16.0), 3).unwrap()
}

fn data() -> Vec<Sequence<f32>> {
    (0..7)
        .map(|s| {
            let v: Vec<f32> = (0..81)
                .flat_map(|t| {
                    (0..6).map(move |c| {
                        let p = t as f32 * (0.05 + 0.01 * c as f32) + s as f32 * 0.9 + c as f32;
                        0.5 + 0.3 * p.sin()
                    })
                })
                .collect();
            Sequence::new(v, 6).unwrap()
        })
        .collect()
}

/// What one level computes: the gradients at the initial weights, one
/// epoch's statistics, the weights after it, and a closed-loop generation
/// of the initial model.
struct Run {
    grads: Gradients<f32>,
    epoch: EpochStats,
    trained: Vec<f32>,
    generation: Vec<f32>,
}

fn run(level: Isa) -> Run {
    assert_eq!(set_isa(Some(level)), level);
    let data = data();
    let model = model();
    let generation = model
        .generate(
            &InitialState::Learned(0),
            &data[0],
            &MixSchedule::closed_loop(&[]),
        )
        .unwrap();
    let generation: Vec<f32> = (0..generation.len())
        .flat_map(|t| generation.activation(t).unwrap().to_vec())
        .collect();
    let cfg = TrainConfig {
        optimizer: Optimizer::adam(1e-2),
        chunks: 1,
        threads: 1,
        ..Default::default()
    };
    let mut trainer = Trainer::new(model, cfg).unwrap();
    let grads = trainer.gradients(&data).unwrap();
    let epoch = trainer.train_epoch(&data).unwrap();
    let trained = trainer.model().weights().to_vec();
    assert_eq!(mtrnn::isa(), level, "the level stayed set");
    Run {
        grads,
        epoch,
        trained,
        generation,
    }
}

/// `max |a - b| / max(max |b|, tiny)`.
fn rel_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(1e-30f64, |m, v| m.max(v.abs() as f64));
    a.iter()
        .zip(b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64))
        / scale
}

#[test]
fn every_kernel_set_agrees_with_portable() {
    let _guard = lock();
    let want = run(Isa::Portable);
    assert!(want.grads.loss > 0.0 && want.grads.weights.iter().any(|&g| g != 0.0));
    for level in Isa::available() {
        let got = run(level);
        match level {
            Isa::Portable => {
                // Bit for bit (the same loops; no contraction into FMA).
                assert_eq!(
                    got.grads.loss.to_bits(),
                    want.grads.loss.to_bits(),
                    "{level} loss"
                );
                assert_eq!(got.grads, want.grads, "{level} gradients");
                assert_eq!(got.epoch, want.epoch, "{level} epoch");
                assert_eq!(got.trained, want.trained, "{level} trained weights");
                assert_eq!(got.generation, want.generation, "{level} generation");
            }
            Isa::Avx2 | Isa::Avx512 => {
                let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-30);
                assert!(rel(got.grads.loss, want.grads.loss) < 1e-5, "{level} loss");
                assert!(
                    rel(got.epoch.train_loss, want.epoch.train_loss) < 1e-5,
                    "{level} epoch loss"
                );
                assert!(
                    rel(got.epoch.grad_norm, want.epoch.grad_norm) < 1e-4,
                    "{level} gradient norm"
                );
                for (name, a, b) in [
                    ("weights", &got.grads.weights, &want.grads.weights),
                    ("bias", &got.grads.bias, &want.grads.bias),
                    ("init_u", &got.grads.init_u, &want.grads.init_u),
                ] {
                    let d = rel_diff(a, b);
                    assert!(d < 1e-4, "{level} gradient of {name}: {d:e}");
                }
                for (a, b) in got.grads.inputs.iter().zip(&want.grads.inputs) {
                    let d = rel_diff(a, b);
                    assert!(d < 1e-4, "{level} input gradient: {d:e}");
                }
                let d = rel_diff(&got.generation, &want.generation);
                assert!(d < 1e-4, "{level} generation: {d:e}");
            }
        }
    }
    set_isa(None);
}

#[test]
fn the_api_picks_a_level_clamped_to_the_cpu() {
    let _guard = lock();
    let avail = Isa::available();
    assert_eq!(avail[0], Isa::Portable);
    assert!(avail.windows(2).all(|w| w[0] < w[1]));
    assert_eq!(Isa::detect(), *avail.last().unwrap());
    for level in Isa::ALL {
        let got = set_isa(Some(level));
        assert_eq!(got, level.clamp_to_cpu());
        assert!(got <= level && got.is_available());
        assert_eq!(got == level, avail.contains(&level));
        assert_eq!(mtrnn::isa(), got);
        assert_eq!(mtrnn::kernel_kind(), got);
    }
    // Back to the default: the variable (clamped) or the detected level.
    let default = set_isa(None);
    assert_eq!(
        default,
        expected_default(std::env::var(ISA_ENV).ok().as_deref())
    );
    assert_eq!(mtrnn::isa(), default);
}

#[test]
fn names_round_trip() {
    for level in Isa::ALL {
        assert_eq!(level.to_string().parse::<Isa>().unwrap(), level);
    }
    assert_eq!(Isa::Avx512.to_string(), "avx512");
    assert_eq!(Isa::Avx2.to_string(), "avx2");
    assert_eq!(Isa::Portable.to_string(), "portable");
    assert_eq!(" AVX2 ".parse::<Isa>().unwrap(), Isa::Avx2);
    assert!("sse4".parse::<Isa>().is_err());
    assert!("".parse::<Isa>().is_err());
}

/// The level the variable's value should give.
fn expected_default(value: Option<&str>) -> Isa {
    match value.map(str::trim) {
        None | Some("") => Isa::detect(),
        Some(v) => v.parse::<Isa>().map_or(Isa::detect(), Isa::clamp_to_cpu),
    }
}

/// Set in the child processes of `the_variable_picks_the_default`.
const CHILD: &str = "MTRNN_ISA_TEST_CHILD";

/// In a child process: reports the default level, after kernel calls.
#[test]
fn child_reports_default() {
    if std::env::var_os(CHILD).is_none() {
        return;
    }
    // Kernel calls first (they read the variable), then the report.
    let data = data();
    let model = model();
    for _ in 0..3 {
        model
            .generate(
                &InitialState::Learned(0),
                &data[0],
                &MixSchedule::teacher_forcing(),
            )
            .unwrap();
    }
    println!("child-isa={}", mtrnn::isa());
}

#[test]
fn the_variable_picks_the_default() {
    let exe = std::env::current_exe().unwrap();
    let values: [Option<&str>; 7] = [
        None,
        Some(""),
        Some("portable"),
        Some("avx2"),
        Some("avx512"),
        Some("Avx2"),
        Some("fast"),
    ];
    for value in values {
        let mut cmd = Command::new(&exe);
        cmd.args([
            "child_reports_default",
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD, "1");
        match value {
            Some(v) => cmd.env(ISA_ENV, v),
            None => cmd.env_remove(ISA_ENV),
        };
        let out = cmd.output().unwrap();
        assert!(out.status.success(), "child failed for {value:?}");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        // The harness prints `test child_reports_default ... ` on the
        // same line: look for the word.
        let got = stdout
            .split_whitespace()
            .find_map(|w| w.strip_prefix("child-isa="))
            .unwrap_or_else(|| panic!("no report for {value:?}: {stdout}"));
        let want = expected_default(value);
        assert_eq!(got, want.to_string(), "{ISA_ENV}={value:?}");
        // One warning when the value is unknown or above the CPU, else none.
        let warned = match value.map(str::trim) {
            None | Some("") => false,
            Some(v) => match v.parse::<Isa>() {
                Ok(level) => level != want,
                Err(_) => true,
            },
        };
        let warnings = stderr.matches(&format!("mtrnn: {ISA_ENV}=")).count();
        assert_eq!(warnings, usize::from(warned), "{value:?}: {stderr}");
    }
}

/// The element-wise row kernels of the adjoint and the leak, and the
/// sigmoid in place and into another slice, give the same bits under every
/// kernel set (the two sigmoids the same as each other), at lengths that
/// leave vector remainders.
#[test]
fn row_kernels_are_bit_identical_across_kernel_sets() {
    use mtrnn::Float;
    use rand::{Rng, SeedableRng};
    let _guard = lock();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41);
    let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-2.0f32..2.0)).collect() };
    for n in [1usize, 7, 16, 27, 101, 128, 131] {
        let (g, y, a, gn, beta, u0, prev) = (v(n), v(n), v(n), v(n), v(n), v(n), v(n));
        let run = |level: Isa| {
            set_isa(Some(level));
            let (mut gu, mut d, mut u) = (vec![0f32; n], vec![0f32; n], u0.clone());
            f32::adjoint_row(&g, &y, &a, &gn, &beta, &mut gu, &mut d);
            f32::leak_row(&a, &prev, &beta, &mut u);
            let x: Vec<f32> = g.iter().map(|v| v * 60.0).collect();
            let (mut inplace, mut into) = (x.clone(), vec![0f32; n]);
            f32::sigmoid_inplace(&mut inplace);
            f32::sigmoid_into(&x, &mut into);
            let bits = |x: &[f32]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&into),
                bits(&inplace),
                "{level}: sigmoid_into, length {n}"
            );
            (bits(&gu), bits(&d), bits(&u), bits(&into))
        };
        let want = run(Isa::Portable);
        for level in Isa::available() {
            assert_eq!(run(level), want, "{level}, length {n}");
        }
    }
    set_isa(None);
}
