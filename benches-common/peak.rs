//! The machine's fp32 GEMM peak, measured in the bench's own run: the
//! yardstick each bench divides its achieved GFLOP/s by.
//!
//! A `SIZE x SIZE` by `SIZE x SIZE` `f32` product through the `gemm` crate
//! (its own kernels: AVX-512 where the CPU has it, else AVX2 + FMA),
//! `2 SIZE^3` floating-point operations, on every core
//! (`Parallelism::Rayon(cores)`) and on one (`Parallelism::None`): the
//! median of `RUNS` timed runs at the start and of five more at each
//! [`Peak::resample`] the bench makes between its workloads.
//! The `gemm` crate follows its own CPU detection, not
//! `MOTION_SWITCHING_ISA`: the peak is the machine's, whatever kernels the
//! bench itself runs.
//!
//! Beside it, [`portable_fp_ratio`]: how much slower the portable path's own
//! instructions are at multiply-add than AVX2's, on this core and at this
//! hour, whatever the kernel.
//!
//! Included by each bench with
//! `#[path = "../../../benches-common/peak.rs"] mod peak;`, beside
//! `benches-common/stats.rs` as `mod stats`.

use std::time::Instant;

use super::stats::median;

/// Side of the square matrices.
const SIZE: usize = 1024;
/// Timed runs per figure.
const RUNS: usize = 15;

/// Measured fp32 GEMM peaks: the median of every sample taken so far, at
/// the start ([`Peak::measure`]) and wherever the bench calls
/// [`Peak::resample`] between its workloads, so that the yardstick is
/// sampled over the same stretch of a shared host's ups and downs as the
/// work it divides.
#[derive(Clone, Debug)]
pub struct Peak {
    /// All cores, GFLOP/s.
    pub all: f64,
    /// One core, GFLOP/s.
    pub one: f64,
    /// [`portable_fp_ratio`], where there is an AVX2 path to compare with.
    pub fp_ratio: Option<f64>,
    /// Every all-core sample, GFLOP/s.
    all_samples: Vec<f64>,
    /// Every one-core sample, GFLOP/s.
    one_samples: Vec<f64>,
}

impl Peak {
    /// Measures both peaks ([`RUNS`] samples each, about a second) and
    /// prints them on one line, then the [`portable_fp_ratio`] (another
    /// second) on the next.
    pub fn measure() -> Peak {
        let mut peak = Peak {
            all: 0.0,
            one: 0.0,
            fp_ratio: None,
            all_samples: Vec::new(),
            one_samples: Vec::new(),
        };
        peak.sample(RUNS);
        println!("fp32 GEMM peak at the start: {}", peak.describe());
        peak.fp_ratio = portable_fp_ratio();
        peak
    }

    /// Five more samples of each peak (a third of a second), the medians
    /// updated.
    pub fn resample(&mut self) {
        self.sample(5);
    }

    /// Prints the peaks over every sample, for the figures that follow.
    pub fn print_final(&self) {
        println!("fp32 GEMM peak over the run: {}", self.describe());
    }

    fn sample(&mut self, runs: usize) {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let one = gemm_gflops(gemm::Parallelism::None, runs);
        let all = if cores > 1 {
            gemm_gflops(gemm::Parallelism::Rayon(cores), runs)
        } else {
            one.clone()
        };
        self.one_samples.extend(one);
        self.all_samples.extend(all);
        self.one = median(self.one_samples.clone());
        self.all = median(self.all_samples.clone());
    }

    fn describe(&self) -> String {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let range = |v: &[f64]| {
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(0.0, f64::max);
            format!("[{lo:.1}, {hi:.1}]")
        };
        format!(
            "gemm crate, {SIZE}x{SIZE}x{SIZE}, median of {} samples [slowest, fastest]: \
             all {cores} cores {:.1} {} GFLOP/s, 1 core {:.1} {} GFLOP/s",
            self.all_samples.len(),
            self.all,
            range(&self.all_samples),
            self.one,
            range(&self.one_samples)
        )
    }

    /// ` portable_fp_ratio=<ratio>` for a bench's last line, or nothing
    /// where there is no AVX2 to compare with.
    pub fn fp_ratio_field(&self) -> String {
        self.fp_ratio
            .map_or_else(String::new, |f| format!(" portable_fp_ratio={f:.2}"))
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

/// GFLOP/s of `runs` timed products with parallelism `par`, after one
/// untimed.
fn gemm_gflops(par: gemm::Parallelism, runs: usize) -> Vec<f64> {
    let n = SIZE;
    let a: Vec<f32> = (0..n * n)
        .map(|i| ((i * 7 % 97) as f32) / 97.0 - 0.5)
        .collect();
    let b: Vec<f32> = (0..n * n)
        .map(|i| ((i * 13 % 89) as f32) / 89.0 - 0.5)
        .collect();
    let mut c = vec![0f32; n * n];
    let flops = 2.0 * (n * n * n) as f64;
    (0..runs + 1)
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
            gflops(flops, t.elapsed().as_secs_f64())
        })
        .skip(1)
        .collect()
}

/// Rounds of each multiply-add loop of [`portable_fp_ratio`] per timed run,
/// each over [`FP_ROWS`] operands (in L1).
const FP_ROUNDS: usize = 16_000;
/// Operands per round of [`portable_fp_ratio`]'s loops.
const FP_ROWS: usize = 1024;

/// One core's multiply-add throughput in the instructions the portable
/// path compiles to (the build's baseline target: on x86-64, SSE2's four
/// lanes, the multiply and the add rounded apart as the portable kernels
/// do) over AVX2 + FMA's (eight lanes, one fused instruction): the ratio
/// by which the portable path must trail the AVX2 one on work bound by
/// its multiplies and adds, however good its loops (work bound elsewhere,
/// by memory or by bookkeeping both paths share, can come closer).
///
/// The loops are a GEMM's inner loop at its simplest: accumulators in
/// registers, operands loaded from rows in L1; the portable side takes
/// the faster of two forms (a register operand copied before each
/// multiply, or each multiply's operand loaded fresh). The median of five
/// runs each, taking turns, after one round to warm up. `None` where the
/// CPU has no AVX2 + FMA (there is nothing to compare with) or the target
/// is not x86-64.
pub fn portable_fp_ratio() -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        if !(std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            return None;
        }
        let rows4: Vec<[f32; 4]> = (0..FP_ROWS).map(|i| [1.0 + i as f32 * 1e-6; 4]).collect();
        let rows24: Vec<[[f32; 4]; 6]> = (0..FP_ROWS / 16)
            .map(|i| std::array::from_fn(|j| [1e-3 * (i + j + 1) as f32; 4]))
            .collect();
        let rows8: Vec<[f32; 8]> = (0..FP_ROWS).map(|i| [1.0 + i as f32 * 1e-6; 8]).collect();
        let x: [[f32; 4]; 6] = std::array::from_fn(|i| [1e-3 * (i + 1) as f32; 4]);
        let (mut acc4, mut acc8) = ([[0f32; 4]; 6], [[0f32; 8]; 12]);
        let flops = |per_row: usize| (FP_ROUNDS * FP_ROWS * per_row * 2) as f64;
        let (mut plain, mut fused) = (Vec::new(), Vec::new());
        for _ in 0..6 {
            let t = Instant::now();
            for _ in 0..FP_ROUNDS {
                plain_madd(std::hint::black_box(&rows4), &x, &mut acc4);
            }
            let copies = gflops(flops(6 * 4), t.elapsed().as_secs_f64());
            let t = Instant::now();
            for _ in 0..FP_ROUNDS * 16 {
                plain_madd_loads(std::hint::black_box(&rows24), &mut acc4);
            }
            let loads = gflops(flops(6 * 4), t.elapsed().as_secs_f64());
            plain.push(copies.max(loads));
            let t = Instant::now();
            for _ in 0..FP_ROUNDS {
                // SAFETY: AVX2 and FMA were detected above.
                unsafe { fma_madd(std::hint::black_box(&rows8), &mut acc8) };
            }
            fused.push(gflops(flops(12 * 8), t.elapsed().as_secs_f64()));
        }
        std::hint::black_box((acc4, acc8));
        let (plain, fused) = (median(plain[1..].to_vec()), median(fused[1..].to_vec()));
        println!(
            "multiply-add, 1 core: the portable path's instructions {plain:.1} GFLOP/s, AVX2 + FMA {fused:.1} GFLOP/s: portable_fp_ratio {:.2}",
            fused / plain
        );
        Some(fused / plain)
    }
    #[cfg(not(target_arch = "x86_64"))]
    None
}

/// `acc[j] += x[j] * row`, lane by lane, for every row: 6 x 4-lane
/// multiplies and adds per row, in plain code (compiled for the build's
/// target, as the portable kernels are).
#[cfg(target_arch = "x86_64")]
#[inline(never)]
fn plain_madd(rows: &[[f32; 4]], x: &[[f32; 4]; 6], out: &mut [[f32; 4]; 6]) {
    let mut acc = *out;
    for row in rows {
        for (a, xv) in acc.iter_mut().zip(x) {
            for ((o, &xi), &yi) in a.iter_mut().zip(xv).zip(row) {
                *o += xi * yi;
            }
        }
    }
    *out = acc;
}

/// `acc[j] += row[j] * 1.5`, lane by lane, for every row: the same
/// multiplies and adds as [`plain_madd`], each multiply on an operand
/// fresh from memory (SSE2's two-operand multiply then needs no register
/// copy).
#[cfg(target_arch = "x86_64")]
#[inline(never)]
fn plain_madd_loads(rows: &[[[f32; 4]; 6]], out: &mut [[f32; 4]; 6]) {
    let mut acc = *out;
    for row in rows {
        for (a, rv) in acc.iter_mut().zip(row) {
            for (o, &r) in a.iter_mut().zip(rv) {
                *o += r * 1.5;
            }
        }
    }
    *out = acc;
}

/// `acc[j] = fma(x, row, acc[j])` for every row: 12 x 8-lane fused
/// multiply-adds per row (12 chains, enough to cover the FMA's latency on
/// two pipes).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn fma_madd(rows: &[[f32; 8]], out: &mut [[f32; 8]; 12]) {
    use std::arch::x86_64::*;
    let x = _mm256_set1_ps(1e-3);
    let mut acc: [__m256; 12] = std::array::from_fn(|j| _mm256_loadu_ps(out[j].as_ptr()));
    for row in rows {
        let y = _mm256_loadu_ps(row.as_ptr());
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(x, y, *a);
        }
    }
    for (o, a) in out.iter_mut().zip(acc) {
        _mm256_storeu_ps(o.as_mut_ptr(), a);
    }
}
