//! The trainer's GEMMs through this crate's kernels (`Float::gemm_acc`,
//! under every kernel set the CPU has) against the `gemm` crate on the
//! same shapes, one thread each (the trainer runs one GEMM per thread):
//!
//! - a time step of the paper-sized network, forward or backward:
//!   `C[12 x 128] += A[12 x 127] B[127 x 128]` (12 sequences, 127 neurons
//!   padded to 128);
//! - the weight gradient of an epoch over 12 sequences of 608 steps:
//!   `C[127 x 128] += A^T B`, `A` and `B` the `[7296 x 128]` stored deltas
//!   and inputs (A read transposed).
//!
//! `cargo bench -p mtrnn --bench gemm_shapes` (`-- --runs N`). One line per
//! kernel set, the default (`MOTION_SWITCHING_ISA`, else detected) last:
//! `step_us=<median, this crate> step_gemm_us=<median, gemm crate>
//! wgrad_ms=<...> wgrad_gemm_ms=<...> isa=<set>`.

use std::time::Instant;

use mtrnn::{set_isa, Float, Isa};

#[path = "../../../benches-common/stats.rs"]
mod stats;
use stats::{arg, median};

fn values(len: usize, salt: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 37 + salt * 11) % 101) as f32 / 101.0 - 0.5)
        .collect()
}

/// A GEMM `C[m x n] += A(i, p) B[p, :]`, `A(i, p) = a[i * rsa + p * csa]`.
struct Shape {
    m: usize,
    n: usize,
    k: usize,
    rsa: usize,
    csa: usize,
}

impl Shape {
    fn a_len(&self) -> usize {
        (self.m - 1) * self.rsa + (self.k - 1) * self.csa + 1
    }
}

/// Median seconds of `reps` calls of `f`, after `reps / 10 + 1` untimed.
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..reps / 10 + 1 {
        f();
    }
    median(
        (0..reps)
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn bespoke(s: &Shape, reps: usize) -> (f64, Vec<f32>) {
    let (a, b) = (values(s.a_len(), 1), values(s.k * s.n, 2));
    let mut c = vec![0f32; s.m * s.n];
    let t = time(reps, || {
        f32::gemm_acc(s.m, s.n, s.k, &a, s.rsa, s.csa, &b, s.n, &mut c, s.n);
        std::hint::black_box(&mut c);
    });
    let mut once = vec![0f32; s.m * s.n];
    f32::gemm_acc(s.m, s.n, s.k, &a, s.rsa, s.csa, &b, s.n, &mut once, s.n);
    (t, once)
}

fn crate_gemm(s: &Shape, reps: usize) -> (f64, Vec<f32>) {
    let (a, b) = (values(s.a_len(), 1), values(s.k * s.n, 2));
    let mut c = vec![0f32; s.m * s.n];
    let run = |c: &mut [f32]| {
        // SAFETY: `a` holds every A(i, p) of the shape (`a_len`), `b` the
        // k x n row-major B, `c` the m x n row-major C, which does not
        // alias them.
        unsafe {
            gemm::gemm(
                s.m,
                s.n,
                s.k,
                c.as_mut_ptr(),
                1,
                s.n as isize,
                true,
                a.as_ptr(),
                s.csa as isize,
                s.rsa as isize,
                b.as_ptr(),
                1,
                s.n as isize,
                1.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
    };
    let t = time(reps, || {
        run(&mut c);
        std::hint::black_box(&mut c);
    });
    let mut once = vec![0f32; s.m * s.n];
    run(&mut once);
    (t, once)
}

fn main() {
    let runs = arg("--runs", 2000);
    let step = Shape {
        m: 12,
        n: 128,
        k: 127,
        rsa: 128,
        csa: 1,
    };
    let wgrad = Shape {
        m: 127,
        n: 128,
        k: 7296,
        rsa: 1,
        csa: 128,
    };
    println!(
        "mtrnn GEMM shapes, one thread: step 12x128x127 ({runs} calls), weight gradient 127x128x7296 ({} calls)",
        runs / 50
    );
    let default = mtrnn::isa();
    let mut levels: Vec<Isa> = Isa::available()
        .into_iter()
        .filter(|&l| l != default)
        .collect();
    levels.push(default);
    let (step_g, step_ref) = crate_gemm(&step, runs);
    let (wgrad_g, wgrad_ref) = crate_gemm(&wgrad, runs / 50);
    let mut lines = Vec::new();
    for level in levels {
        set_isa(Some(level));
        let (step_b, sb) = bespoke(&step, runs);
        let (wgrad_b, wb) = bespoke(&wgrad, runs / 50);
        let diff = sb
            .iter()
            .zip(&step_ref)
            .chain(wb.iter().zip(&wgrad_ref))
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        let gf = |s: &Shape, t: f64| 2.0 * (s.m * s.n * s.k) as f64 / t / 1e9;
        println!(
            "{level:>8}: step {:.2} us ({:.1} GFLOP/s) against gemm {:.2} us ({:.1}); weight gradient {:.3} ms ({:.1}) against gemm {:.3} ms ({:.1}); max |difference| {diff:.2e}",
            step_b * 1e6,
            gf(&step, step_b),
            step_g * 1e6,
            gf(&step, step_g),
            wgrad_b * 1e3,
            gf(&wgrad, wgrad_b),
            wgrad_g * 1e3,
            gf(&wgrad, wgrad_g)
        );
        lines.push(format!(
            "step_us={:.3} step_gemm_us={:.3} wgrad_ms={:.4} wgrad_gemm_ms={:.4} isa={level}",
            step_b * 1e6,
            step_g * 1e6,
            wgrad_b * 1e3,
            wgrad_g * 1e3
        ));
    }
    set_isa(None);
    for l in lines {
        println!("{l}");
    }
}
