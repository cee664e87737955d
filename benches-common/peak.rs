//! The machine's fp32 GEMM peak, measured in the bench's own run: the
//! yardstick each bench divides its achieved GFLOP/s by.
//!
//! A `SIZE x SIZE` by `SIZE x SIZE` `f32` product through the `gemm` crate
//! (its own kernels: AVX-512 where the CPU has it, else AVX2 + FMA),
//! `2 SIZE^3` floating-point operations, the median of `RUNS` timed runs
//! after two untimed ones; once on every core
//! (`Parallelism::Rayon(cores)`) and once on one (`Parallelism::None`).
//! The `gemm` crate follows its own CPU detection, not
//! `MOTION_SWITCHING_ISA`: the peak is the machine's, whatever kernels the
//! bench itself runs.
//!
//! Included by each bench with
//! `#[path = "../../../benches-common/peak.rs"] mod peak;`.

use std::time::Instant;

/// Side of the square matrices.
const SIZE: usize = 1024;
/// Timed runs per figure.
const RUNS: usize = 15;

/// Measured fp32 GEMM peaks.
#[derive(Clone, Copy, Debug)]
pub struct Peak {
    /// All cores, GFLOP/s.
    pub all: f64,
    /// One core, GFLOP/s.
    pub one: f64,
}

impl Peak {
    /// Measures both peaks (about a second) and prints them on one line.
    pub fn measure() -> Peak {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let one = gemm_gflops(gemm::Parallelism::None);
        let all = if cores > 1 {
            gemm_gflops(gemm::Parallelism::Rayon(cores))
        } else {
            one
        };
        println!(
            "fp32 GEMM peak (gemm crate, {SIZE}x{SIZE}x{SIZE}, median of {RUNS} [slowest, fastest]): \
             all {cores} cores {:.1} [{:.1}, {:.1}] GFLOP/s, 1 core {:.1} [{:.1}, {:.1}] GFLOP/s",
            all[1], all[0], all[2], one[1], one[0], one[2]
        );
        Peak {
            all: all[1],
            one: one[1],
        }
    }

    /// The peak for work on `threads` threads: one core's for 1, all
    /// cores' otherwise; and its name for the bench output.
    pub fn for_threads(&self, threads: usize) -> (f64, &'static str) {
        if threads <= 1 {
            (self.one, "1-core")
        } else {
            (self.all, "all-core")
        }
    }
}

/// GFLOP/s of `flops` operations done in `seconds`.
pub fn gflops(flops: f64, seconds: f64) -> f64 {
    flops / seconds / 1e9
}

/// GFLOP/s of the product with parallelism `par`: the slowest run, the
/// median, the fastest.
fn gemm_gflops(par: gemm::Parallelism) -> [f64; 3] {
    let n = SIZE;
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i * 7 % 97) as f32) / 97.0 - 0.5)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i * 13 % 89) as f32) / 89.0 - 0.5)
        .collect();
    let mut c = vec![0f32; n * n];
    let mut times: Vec<f64> = (0..RUNS + 2)
        .map(|_| {
            let t = Instant::now();
            // SAFETY: `a`, `b` and `c` are distinct `n * n` row-major
            // buffers (row stride `n`, column stride 1), so every element
            // the product reads or writes lies inside them, and `c` is
            // borrowed mutably for the call alone.
            unsafe {
                gemm::gemm(
                    n,
                    n,
                    n,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr(),
                    1,
                    n as isize,
                    b.as_ptr(),
                    1,
                    n as isize,
                    0.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    par,
                )
            };
            std::hint::black_box(&mut c);
            t.elapsed().as_secs_f64()
        })
        .skip(2)
        .collect();
    times.sort_by(f64::total_cmp);
    let median = if RUNS % 2 == 1 {
        times[RUNS / 2]
    } else {
        0.5 * (times[RUNS / 2 - 1] + times[RUNS / 2])
    };
    let flops = 2.0 * (n * n * n) as f64;
    [times[RUNS - 1], median, times[0]].map(|t| gflops(flops, t))
}
