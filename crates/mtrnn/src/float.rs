//! The scalar types the network runs on (`f32` and `f64`) and the two
//! numeric kernels everything else is built from: a small GEMM and a
//! vectorisable sigmoid.
//!
//! The GEMM is specialised for the shapes a batched MTRNN produces: a few
//! rows (the sequences of one chunk) times a square weight block of about a
//! hundred neurons. On x86-64 with AVX-512 the `f32` path uses a register
//! blocked micro-kernel (6 rows x 64 columns of accumulators); with AVX2+FMA
//! it uses an auto-vectorised loop compiled for that target; otherwise a
//! portable loop. The choice is made at run time, so one binary serves every
//! machine: by default the highest level the CPU has, or the one named by
//! `MOTION_SWITCHING_ISA` (`avx512`, `avx2`, `portable`) or [`set_isa`],
//! never one the CPU lacks ([`Isa`]). `f64` always takes the portable loop:
//! it exists for gradient checking, not speed.

use std::fmt::Debug;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::OnceLock;

mod sealed {
    pub trait Sealed {}
    impl Sealed for f32 {}
    impl Sealed for f64 {}
}

/// A floating-point type the MTRNN can run on: `f32` (fast path) or `f64`
/// (reference precision for gradient checks). Sealed: it cannot be
/// implemented outside this crate.
pub trait Float:
    Copy
    + Send
    + Sync
    + Debug
    + Default
    + PartialOrd
    + PartialEq
    + 'static
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
    + sealed::Sealed
{
    /// 0.
    const ZERO: Self;
    /// 1.
    const ONE: Self;
    /// The safetensors dtype of this type.
    const DTYPE: safetensors::Dtype;
    /// Short name (`"f32"` / `"f64"`).
    const NAME: &'static str;

    /// Converts from `f64` (rounding for `f32`).
    fn from_f64(x: f64) -> Self;
    /// Converts to `f64` (exact).
    fn to_f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Whether the value is neither NaN nor infinite.
    fn is_finite(self) -> bool;
    /// Little-endian bytes of a slice.
    fn slice_to_le_bytes(xs: &[Self]) -> Vec<u8>;
    /// Reads a slice from little-endian bytes; `None` if the length is not a
    /// multiple of the element size.
    fn slice_from_le_bytes(bytes: &[u8]) -> Option<Vec<Self>>;

    /// In-place logistic sigmoid `x <- 1 / (1 + exp(-x))`.
    ///
    /// `f32`: within 5e-7 relative of the exact value; one code path
    /// compiled per level, with no operation that rounds differently
    /// between them, so every [`Isa`] gives bit-identical results.
    fn sigmoid_inplace(xs: &mut [Self]);

    /// The logistic sigmoid of `src` into `dst` (the same length): the
    /// values of [`Float::sigmoid_inplace`] on a copy, in one pass.
    fn sigmoid_into(src: &[Self], dst: &mut [Self]) {
        dst.copy_from_slice(src);
        Self::sigmoid_inplace(dst);
    }

    /// One row of the leaky integrators' adjoint, element by element:
    /// `gu[k] = g[k] * y[k] * (1 - y[k]) + a[k] * gn[k]` and
    /// `d[k] = beta[k] * gu[k]`, for `k < gu.len()` (every other slice at
    /// least as long).
    ///
    /// Multiplies and adds only, each rounded on its own: every [`Isa`]
    /// gives the same bits (`f32` compiles one loop per level, wider lanes
    /// only).
    fn adjoint_row(
        g: &[Self],
        y: &[Self],
        a: &[Self],
        gn: &[Self],
        beta: &[Self],
        gu: &mut [Self],
        d: &mut [Self],
    ) {
        adjoint_row_portable(g, y, a, gn, beta, gu, d)
    }

    /// One row of the leaky integrators' update, in place:
    /// `u[k] = a[k] * prev[k] + beta[k] * u[k]` for `k < u.len()`. Bit for
    /// bit the same on every [`Isa`], as [`Float::adjoint_row`].
    fn leak_row(a: &[Self], prev: &[Self], beta: &[Self], u: &mut [Self]) {
        leak_row_portable(a, prev, beta, u)
    }

    /// `C[m x n] += A[m x k] * B[k x n]`.
    ///
    /// `A(i, p)` is `a[i * rsa + p * csa]`, row `p` of `B` starts at
    /// `b[p * ldb]` and row `i` of `C` at `c[i * ldc]`; columns of `B` and `C`
    /// are contiguous.
    ///
    /// Agreement between the `f32` kernel sets ([`Isa`]):
    /// - `Portable` (`f32`) sums blocks of 2 x 16 elements of C over
    ///   panels of 256 values of `p` from zero in plain loops, the product
    ///   and the sum rounded apart, and adds each panel's sum to C;
    /// - `Avx2` (for `n % 8 == 0`; otherwise `Portable`'s loops compiled
    ///   for AVX2, bit for bit `Portable`: Rust never fuses `a * b + c`
    ///   into an FMA on its own) and `Avx512` (for `n % 16 == 0`;
    ///   otherwise it runs `Avx2`) fuse each multiply-add into one
    ///   rounding and sum the same panels from zero before adding them to
    ///   C. All three are within
    ///   `gamma(k + 1) * (|C| + sum_p |A(i,p) B(p,j)|)` of the exact
    ///   result, `gamma(q) = q u / (1 - q u)`, `u = 2^-24`, so any two
    ///   differ by at most twice that per element.
    ///
    /// `f64` always runs the portable loop.
    ///
    /// # Panics
    /// Panics if a slice is too short for the given dimensions (an internal
    /// invariant; callers inside this crate size their buffers).
    #[allow(clippy::too_many_arguments)]
    fn gemm_acc(
        m: usize,
        n: usize,
        k: usize,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        ldb: usize,
        c: &mut [Self],
        ldc: usize,
    );
}

#[allow(clippy::too_many_arguments)]
fn check_gemm_bounds<T>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    ldb: usize,
    c: &[T],
    ldc: usize,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!((m - 1) * rsa + (k - 1) * csa < a.len(), "gemm: A too short");
    assert!((k - 1) * ldb + n <= b.len(), "gemm: B too short");
    assert!((m - 1) * ldc + n <= c.len(), "gemm: C too short");
}

/// Portable GEMM loop: row `i` of C accumulates `A(i,p) * B[p, :]`. The
/// inner loop is a contiguous axpy, which compilers vectorise.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gemm_portable<T: Float>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    ldb: usize,
    c: &mut [T],
    ldc: usize,
) {
    for i in 0..m {
        let crow = &mut c[i * ldc..i * ldc + n];
        for p in 0..k {
            let aip = a[i * rsa + p * csa];
            let brow = &b[p * ldb..p * ldb + n];
            for (cv, &bv) in crow.iter_mut().zip(brow) {
                *cv += aip * bv;
            }
        }
    }
}

/// Columns of a block of [`gemm_blocked_f32`]: 8 (two 4-lane SSE2 or
/// NEON registers, one AVX2 one).
const PLAIN_NC: usize = 8;
/// Rows of a block: 4 rows x 8 columns are 8 accumulators of 4 lanes,
/// with the row of B, the broadcast A and its copy (SSE2's two-operand
/// multiply) 12 of SSE2's 16 registers. Taller blocks read each row of B
/// for more rows of C; 5 and 6 rows (6 need all 16 registers) were
/// slower on SSE2 (measured, session 22).
const PLAIN_MR: usize = 4;
/// Rows of B per panel (a panel stays in L2 while the blocks of C sweep
/// over it), as in the AVX kernels.
const PLAIN_KC: usize = 256;

/// The `f32` GEMM in plain loops, register-blocked: blocks of
/// [`PLAIN_MR`] rows x [`PLAIN_NC`] columns of C summed from zero over
/// panels of [`PLAIN_KC`] values of `p` (constant-bound loops the compiler
/// unrolls and vectorises for the build's target, the accumulators in
/// registers), each panel's sum then added to C; columns past the last
/// whole block accumulate into C directly, `p` in order. Each block's rows
/// of A are first copied, `[p][row]`, into a small buffer that every
/// block of columns then reads in order (A is read transposed in the
/// weight gradient, a cache line per value of `p` otherwise). Every
/// product and sum is rounded apart (no FMA), and the copy moves values
/// only, so the same code compiled for another target gives the same bits.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gemm_blocked_f32(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    rsa: usize,
    csa: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
) {
    let whole = n - n % PLAIN_NC;
    let mut apack = [0f32; PLAIN_KC * PLAIN_MR];
    let mut p0 = 0;
    while p0 < k {
        let kc = (k - p0).min(PLAIN_KC);
        let mut i = 0;
        while i < m {
            let mr = plain_rows(m - i);
            if whole > 0 {
                for (p, dst) in apack.chunks_exact_mut(mr).take(kc).enumerate() {
                    for (r, d) in dst.iter_mut().enumerate() {
                        *d = a[(i + r) * rsa + (p0 + p) * csa];
                    }
                }
            }
            let ap = &apack[..kc * mr];
            let mut j = 0;
            while j < whole {
                let (bt, ct) = ((p0 * ldb + j, ldb), (i * ldc + j, ldc));
                match mr {
                    PLAIN_MR => plain_block::<PLAIN_MR>(ap, b, bt, c, ct),
                    3 => plain_block::<3>(ap, b, bt, c, ct),
                    2 => plain_block::<2>(ap, b, bt, c, ct),
                    _ => plain_block::<1>(ap, b, bt, c, ct),
                }
                j += PLAIN_NC;
            }
            for r in i..i + mr {
                let crow = &mut c[r * ldc + whole..r * ldc + n];
                for p in p0..p0 + kc {
                    let arp = a[r * rsa + p * csa];
                    let brow = &b[p * ldb + whole..p * ldb + n];
                    for (cv, &bv) in crow.iter_mut().zip(brow) {
                        *cv += arp * bv;
                    }
                }
            }
            i += mr;
        }
        p0 += kc;
    }
}

/// The rows of the next block of [`gemm_blocked_f32`] when `left` rows of
/// C remain: [`PLAIN_MR`], except that 5 to 7 rows are split into two
/// nearly equal blocks (6 as 3 + 3, not 4 + 2), since a block of 2 rows
/// has 4 accumulators, too few to hide the adds' latency (the MTRNN's
/// batch chunks are 6 rows).
#[inline(always)]
fn plain_rows(left: usize) -> usize {
    if left > PLAIN_MR && left < 2 * PLAIN_MR {
        left.div_ceil(2)
    } else {
        left.min(PLAIN_MR)
    }
}

/// One block of [`gemm_blocked_f32`]: `R` rows x [`PLAIN_NC`] columns of
/// C += the product over the packed rows of A, `ap[p * R + r]` for the
/// `ap.len() / R` values of `p`; `bt` and `ct` are `(offset, leading
/// dimension)` of B's and C's first element.
#[inline(always)]
fn plain_block<const R: usize>(
    ap: &[f32],
    b: &[f32],
    bt: (usize, usize),
    c: &mut [f32],
    ct: (usize, usize),
) {
    let ((b0, ldb), (c0, ldc)) = (bt, ct);
    let mut acc = [[0f32; PLAIN_NC]; R];
    for (p, av) in ap.chunks_exact(R).enumerate() {
        let brow: &[f32; PLAIN_NC] = b[b0 + p * ldb..][..PLAIN_NC]
            .try_into()
            .expect("a whole block");
        for (accr, &a) in acc.iter_mut().zip(av) {
            for (o, &bv) in accr.iter_mut().zip(brow) {
                *o += a * bv;
            }
        }
    }
    for (r, accr) in acc.iter().enumerate() {
        let crow = &mut c[c0 + r * ldc..][..PLAIN_NC];
        for (o, &v) in crow.iter_mut().zip(accr) {
            *o += v;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::gemm_blocked_f32;
    use std::arch::x86_64::*;

    /// `$kernel::<mr, $v>(args)` for a block of `mr` (1 to 6) rows: the
    /// row count as the micro-kernel's const parameter.
    macro_rules! by_rows {
        ($mr:expr, $kernel:ident, $v:literal, $($arg:expr),* $(,)?) => {
            match $mr {
                6 => $kernel::<6, $v>($($arg),*),
                5 => $kernel::<5, $v>($($arg),*),
                4 => $kernel::<4, $v>($($arg),*),
                3 => $kernel::<3, $v>($($arg),*),
                2 => $kernel::<2, $v>($($arg),*),
                _ => $kernel::<1, $v>($($arg),*),
            }
        };
    }

    /// The portable blocked loops compiled with AVX2 enabled (for `n` not
    /// a multiple of 8): bit for bit `Portable`.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm_avx2_loop(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        rsa: usize,
        csa: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
    ) {
        gemm_blocked_f32(m, n, k, a, rsa, csa, b, ldb, c, ldc)
    }

    /// Register-blocked AVX2 micro-kernel: `R` rows of C by `V` vectors of
    /// 8 columns, all held in ymm registers across the whole `k` loop
    /// (6 x 2: 12 accumulators, 2 rows of B and the broadcast A, 15 of 16).
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn micro2<const R: usize, const V: usize>(
        k: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for p in 0..k {
            let brow = b.add(p * ldb);
            let mut bv = [_mm256_setzero_ps(); V];
            for (q, v) in bv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(brow.add(8 * q));
            }
            let ap = a.add(p * csa);
            for (r, accr) in acc.iter_mut().enumerate() {
                let av = _mm256_set1_ps(*ap.add(r * rsa));
                for q in 0..V {
                    accr[q] = _mm256_fmadd_ps(av, bv[q], accr[q]);
                }
            }
        }
        for (r, accr) in acc.iter().enumerate() {
            let crow = c.add(r * ldc);
            for (q, v) in accr.iter().enumerate() {
                let dst = crow.add(8 * q);
                _mm256_storeu_ps(dst, _mm256_add_ps(_mm256_loadu_ps(dst), *v));
            }
        }
    }

    /// AVX2 GEMM for `n % 8 == 0`: blocks of 6 rows x 16 (or 8) columns
    /// over panels of `KC` rows of B, the panels packed from a depth of
    /// [`PACK_FROM_K`] on. Bounds are checked by the caller.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm_avx2(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        rsa: usize,
        csa: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
    ) {
        debug_assert!(n.is_multiple_of(8));
        let pack = k >= PACK_FROM_K;
        gemm_avx2_blocked(m, n, k, a, rsa, csa, b, ldb, c, ldc, pack)
    }

    /// From this depth on (the weight gradient's thousands of stored
    /// steps), [`gemm_avx2`] packs its panels first.
    const PACK_FROM_K: usize = 512;

    /// The blocks of [`gemm_avx2`]: as in `gemm_avx512`, a panel of B stays
    /// in L2 while the blocks of C sweep over it. With `pack`, each panel
    /// of B is first copied into contiguous blocks of 16 (or 8) columns and
    /// each block of 6 rows of A into `[p][row]` order, so that the
    /// micro-kernel reads both sequentially (A is read transposed in the
    /// weight gradient, a cache line per value of `p` otherwise). Packing
    /// moves values only: the sums are the same, in the same order, so the
    /// results are the same bits either way.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm_avx2_blocked(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        rsa: usize,
        csa: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        pack: bool,
    ) {
        const KC: usize = 256;
        const MR: usize = 6;
        let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
        let mut bpack = if pack { vec![0f32; KC * n] } else { Vec::new() };
        let mut apack = [0f32; KC * MR];
        let mut p0 = 0;
        while p0 < k {
            let kc = (k - p0).min(KC);
            if pack {
                // Column block j: rows p0.. of B's columns j..j + w at j * kc.
                for j in (0..n).step_by(16) {
                    let w = (n - j).min(16);
                    let dst = &mut bpack[j * kc..j * kc + kc * w];
                    for (p, row) in dst.chunks_exact_mut(w).enumerate() {
                        row.copy_from_slice(std::slice::from_raw_parts(
                            bp.add((p0 + p) * ldb + j),
                            w,
                        ));
                    }
                }
            }
            let mut i = 0;
            while i < m {
                let mr = (m - i).min(MR);
                let (a0, ars, acs) = if pack {
                    for p in 0..kc {
                        for r in 0..mr {
                            apack[p * mr + r] = *ap.add((i + r) * rsa + (p0 + p) * csa);
                        }
                    }
                    (apack.as_ptr(), 1, mr)
                } else {
                    (ap.add(i * rsa + p0 * csa), rsa, csa)
                };
                let mut j = 0;
                while j < n {
                    let w = (n - j).min(16);
                    let c0 = cp.add(i * ldc + j);
                    // A packed block's row stride is its width, a constant
                    // the micro-kernel's addressing folds in.
                    match (pack, w == 16) {
                        (true, true) => {
                            let b0 = bpack.as_ptr().add(j * kc);
                            by_rows!(mr, micro2, 2, kc, a0, ars, acs, b0, 16, c0, ldc);
                        }
                        (true, false) => {
                            let b0 = bpack.as_ptr().add(j * kc);
                            by_rows!(mr, micro2, 1, kc, a0, ars, acs, b0, 8, c0, ldc);
                        }
                        (false, true) => {
                            let b0 = bp.add(p0 * ldb + j);
                            by_rows!(mr, micro2, 2, kc, a0, ars, acs, b0, ldb, c0, ldc);
                        }
                        (false, false) => {
                            let b0 = bp.add(p0 * ldb + j);
                            by_rows!(mr, micro2, 1, kc, a0, ars, acs, b0, ldb, c0, ldc);
                        }
                    }
                    j += w;
                }
                i += mr;
            }
            p0 += kc;
        }
    }

    /// Register-blocked micro-kernel: `R` rows of C by `V` vectors of 16
    /// columns, all held in zmm registers across the whole `k` loop.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn micro<const R: usize, const V: usize>(
        k: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        for p in 0..k {
            let brow = b.add(p * ldb);
            let mut bv = [_mm512_setzero_ps(); V];
            for (q, v) in bv.iter_mut().enumerate() {
                *v = _mm512_loadu_ps(brow.add(16 * q));
            }
            let ap = a.add(p * csa);
            for (r, accr) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_ps(*ap.add(r * rsa));
                for q in 0..V {
                    accr[q] = _mm512_fmadd_ps(av, bv[q], accr[q]);
                }
            }
        }
        for (r, accr) in acc.iter().enumerate() {
            let crow = c.add(r * ldc);
            for (q, v) in accr.iter().enumerate() {
                let dst = crow.add(16 * q);
                _mm512_storeu_ps(dst, _mm512_add_ps(_mm512_loadu_ps(dst), *v));
            }
        }
    }

    /// AVX-512 GEMM for `n % 16 == 0`. Bounds are checked by the caller.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn gemm_avx512(
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        rsa: usize,
        csa: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
    ) {
        debug_assert!(n.is_multiple_of(16));
        // The k dimension is cut into panels of KC rows of B so that a panel
        // (and the matching columns of A) stays in L2 while every block of C
        // sweeps over it; this matters for the weight gradient, where k is
        // thousands of stored steps.
        const KC: usize = 256;
        let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
        let mut p0 = 0;
        while p0 < k {
            let kc = (k - p0).min(KC);
            let mut i = 0;
            while i < m {
                let mr = (m - i).min(6);
                let mut j = 0;
                while j < n {
                    let wide = n - j >= 64;
                    let a0 = ap.add(i * rsa + p0 * csa);
                    let b0 = bp.add(p0 * ldb + j);
                    let c0 = cp.add(i * ldc + j);
                    if wide {
                        by_rows!(mr, micro, 4, kc, a0, rsa, csa, b0, ldb, c0, ldc);
                    } else {
                        by_rows!(mr, micro, 1, kc, a0, rsa, csa, b0, ldb, c0, ldc);
                    }
                    j += if wide { 64 } else { 16 };
                }
                i += mr;
            }
            p0 += kc;
        }
    }

    /// Compiles a portable element-wise loop once more per x86 level:
    /// `$avx512` with AVX-512F, `$avx2` with AVX2 and FMA. Rust never fuses
    /// a multiply and an add on its own, so each gives the portable loop's
    /// bits, in wider lanes. Callers must check that the CPU has the level.
    macro_rules! per_level {
        ($portable:path => $avx512:ident, $avx2:ident ($($arg:ident: $ty:ty),*)) => {
            /// The portable loop compiled for AVX-512F (the same bits).
            #[target_feature(enable = "avx512f")]
            pub(super) unsafe fn $avx512($($arg: $ty),*) {
                $portable($($arg),*)
            }

            /// The portable loop compiled for AVX2 and FMA (the same bits).
            #[target_feature(enable = "avx2,fma")]
            pub(super) unsafe fn $avx2($($arg: $ty),*) {
                $portable($($arg),*)
            }
        };
    }

    per_level!(super::sigmoid_f32_portable => sigmoid_avx512, sigmoid_avx2(xs: &mut [f32]));
    per_level!(super::sigmoid_into_f32_portable => sigmoid_into_avx512, sigmoid_into_avx2(
        src: &[f32], dst: &mut [f32]
    ));
    per_level!(super::adjoint_row_portable => adjoint_row_avx512, adjoint_row_avx2(
        g: &[f32], y: &[f32], a: &[f32], gn: &[f32], beta: &[f32], gu: &mut [f32], d: &mut [f32]
    ));
    per_level!(super::leak_row_portable => leak_row_avx512, leak_row_avx2(
        a: &[f32], prev: &[f32], beta: &[f32], u: &mut [f32]
    ));
}

// ------------------------------------------------------ ISA selection --

/// Environment variable that picks the kernels: `avx512`, `avx2` or
/// `portable` (read once, at the first kernel call or [`isa`]).
pub const ISA_ENV: &str = "MOTION_SWITCHING_ISA";

/// Which `f32` kernel set the MTRNN runs, lowest level first.
///
/// Chosen at run time, one binary serving every machine: by default the
/// highest level this CPU has, overridden by [`ISA_ENV`] or [`set_isa`].
/// A level the CPU lacks is never used; asking for it gives the highest
/// level below it. `Display` and `FromStr` use `"avx512"`, `"avx2"` and
/// `"portable"`.
///
/// How far the levels agree with [`Isa::Portable`] is stated on
/// [`Float::gemm_acc`] and [`Float::sigmoid_inplace`]: `Avx2` and
/// `Avx512` to within the rounding of a reordered, fused sum.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable loops (whatever the build's baseline target vectorises to).
    Portable,
    /// AVX2 + FMA register-blocked GEMM micro-kernel (6 x 16 accumulators).
    Avx2,
    /// AVX-512 register-blocked GEMM micro-kernel (6 x 64 accumulators).
    Avx512,
}

/// The former name of [`Isa`].
pub type KernelKind = Isa;

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    /// Whether this CPU runs the level (`Avx512` needs AVX-512F and, for
    /// its fallback, AVX2 and FMA; `Avx2` needs AVX2 and FMA).
    pub fn is_available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f") && Isa::Avx2.is_available()
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The levels this CPU runs, lowest first (always starts with `Portable`).
    pub fn available() -> Vec<Isa> {
        Isa::ALL.into_iter().filter(|i| i.is_available()).collect()
    }

    /// The highest level this CPU runs.
    pub fn detect() -> Isa {
        Isa::Avx512.clamp_to_cpu()
    }

    /// The highest level this CPU runs that is not above `self`.
    pub fn clamp_to_cpu(self) -> Isa {
        Isa::ALL
            .into_iter()
            .rev()
            .find(|&i| i <= self && i.is_available())
            .unwrap_or(Isa::Portable)
    }

    fn code(self) -> u8 {
        self as u8 + 1
    }

    fn from_code(c: u8) -> Option<Isa> {
        Isa::ALL.get(usize::from(c).checked_sub(1)?).copied()
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        })
    }
}

impl std::str::FromStr for Isa {
    type Err = crate::MtrnnError;

    /// Parses `avx512`, `avx2` or `portable` (ASCII case and surrounding
    /// blanks ignored).
    fn from_str(s: &str) -> crate::Result<Isa> {
        let s = s.trim();
        Isa::ALL
            .into_iter()
            .find(|i| s.eq_ignore_ascii_case(&i.to_string()))
            .ok_or_else(|| {
                crate::MtrnnError::Invalid(format!(
                    "unknown kernel set `{s}`: expected avx512, avx2 or portable"
                ))
            })
    }
}

/// The level chosen by [`set_isa`], as [`Isa::code`]; 0: the default.
static CHOSEN: AtomicU8 = AtomicU8::new(0);
/// The default level: [`ISA_ENV`] clamped to the CPU, else detected.
static DEFAULT: OnceLock<Isa> = OnceLock::new();
/// Whether [`set_isa`] has warned about a level the CPU lacks.
static API_WARNED: AtomicBool = AtomicBool::new(false);

fn default_isa() -> Isa {
    *DEFAULT.get_or_init(|| {
        let detected = Isa::detect();
        let Ok(raw) = std::env::var(ISA_ENV) else {
            return detected;
        };
        if raw.trim().is_empty() {
            return detected;
        }
        match raw.parse::<Isa>() {
            Ok(want) => {
                let got = want.clamp_to_cpu();
                if got != want {
                    eprintln!("mtrnn: {ISA_ENV}={raw}: this CPU has no {want}; using {got}");
                }
                got
            }
            Err(_) => {
                eprintln!(
                    "mtrnn: {ISA_ENV}={raw} is not avx512, avx2 or portable; using the detected {detected}"
                );
                detected
            }
        }
    })
}

/// The `f32` kernels in use now: the level given to [`set_isa`], else
/// [`ISA_ENV`] (clamped to the CPU), else the highest level the CPU has.
pub fn isa() -> Isa {
    Isa::from_code(CHOSEN.load(Ordering::Relaxed)).unwrap_or_else(default_isa)
}

/// Picks the `f32` kernels for every later kernel call in this process
/// (all threads): `Some(level)` clamps `level` to the CPU (with a one-time
/// warning on stderr if it had to), `None` goes back to the default
/// ([`ISA_ENV`], else detected). Returns the level now in use.
///
/// Results depend on the level only as [`Isa`] states; a training run
/// that switches midway stays valid but is not bit-reproducible.
pub fn set_isa(level: Option<Isa>) -> Isa {
    match level {
        Some(want) => {
            let got = want.clamp_to_cpu();
            if got != want && !API_WARNED.swap(true, Ordering::Relaxed) {
                eprintln!("mtrnn: set_isa({want}): this CPU has no {want}; using {got}");
            }
            CHOSEN.store(got.code(), Ordering::Relaxed);
        }
        None => CHOSEN.store(0, Ordering::Relaxed),
    }
    isa()
}

/// The `f32` kernel set in use now (the same as [`isa`]; the former name).
pub fn kernel_kind() -> KernelKind {
    isa()
}

/// `exp(x)` for f32, written so that a loop over it vectorises: range
/// reduction `x = n ln2 + r` with `|r| <= ln2/2`, then the degree-7 Taylor
/// polynomial of `e^r` (truncation error below 5e-9 relative, under f32
/// precision), then scaling by `2^n` through the exponent bits.
///
/// `n` as an integer is read from the bits of `x log2(e) + 1.5 * 2^23`
/// (where floats are spaced 1 apart, so the low mantissa bits hold `n`):
/// integer lanes only. The same value as `n as i32`, whose saturating
/// conversion LLVM did not vectorise (it went lane by lane through scalar
/// compares, a third of the sigmoid's time).
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // Rounds to the nearest integer for |v| < 2^22.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    // |n| <= 127, so `t` stays in [2^23, 2^24) and its bits are ROUND's
    // plus `n`.
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 / 5040.0;
    let p = p * r + 1.0 / 720.0;
    let p = p * r + 1.0 / 120.0;
    let p = p * r + 1.0 / 24.0;
    let p = p * r + 1.0 / 6.0;
    let p = p * r + 0.5;
    let p = p * r + 1.0;
    let p = p * r + 1.0;
    let scale = f32::from_bits((ni.wrapping_add(127) as u32) << 23);
    p * scale
}

/// The logistic sigmoid of one value, the expression both sigmoid loops
/// use (so that in place and into another slice give the same bits).
#[inline(always)]
fn logistic_f32(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

#[inline(always)]
fn sigmoid_f32_portable(xs: &mut [f32]) {
    for x in xs.iter_mut() {
        *x = logistic_f32(*x);
    }
}

#[inline(always)]
fn sigmoid_into_f32_portable(src: &[f32], dst: &mut [f32]) {
    assert_eq!(
        src.len(),
        dst.len(),
        "sigmoid_into: slices of unequal length"
    );
    for (d, &x) in dst.iter_mut().zip(src) {
        *d = logistic_f32(x);
    }
}

#[inline(always)]
fn adjoint_row_portable<T: Float>(
    g: &[T],
    y: &[T],
    a: &[T],
    gn: &[T],
    beta: &[T],
    gu: &mut [T],
    d: &mut [T],
) {
    let n = gu.len();
    let (g, y, a, gn, beta, d) = (&g[..n], &y[..n], &a[..n], &gn[..n], &beta[..n], &mut d[..n]);
    for k in 0..n {
        let v = g[k] * y[k] * (T::ONE - y[k]) + a[k] * gn[k];
        gu[k] = v;
        d[k] = beta[k] * v;
    }
}

#[inline(always)]
fn leak_row_portable<T: Float>(a: &[T], prev: &[T], beta: &[T], u: &mut [T]) {
    let n = u.len();
    let (a, prev, beta) = (&a[..n], &prev[..n], &beta[..n]);
    for k in 0..n {
        u[k] = a[k] * prev[k] + beta[k] * u[k];
    }
}

/// Runs the `x86` copy of a portable loop ([`x86`]'s `per_level!` pair)
/// for the level in use, else the portable loop itself; returns from the
/// calling function.
macro_rules! by_level {
    ($portable:ident, $avx512:ident, $avx2:ident, ($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        match isa() {
            // SAFETY: `isa()` only returns a level the CPU has (every
            // level passes `Isa::clamp_to_cpu`): AVX-512F for `Avx512`,
            // AVX2 and FMA for `Avx2`.
            Isa::Avx512 => return unsafe { x86::$avx512($($arg),*) },
            Isa::Avx2 => return unsafe { x86::$avx2($($arg),*) },
            Isa::Portable => {}
        }
        $portable($($arg),*)
    }};
}

impl Float for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F32;
    const NAME: &'static str = "f32";

    #[inline]
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    fn slice_to_le_bytes(xs: &[Self]) -> Vec<u8> {
        xs.iter().flat_map(|x| x.to_le_bytes()).collect()
    }
    fn slice_from_le_bytes(bytes: &[u8]) -> Option<Vec<Self>> {
        if !bytes.len().is_multiple_of(4) {
            return None;
        }
        Some(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }

    fn sigmoid_inplace(xs: &mut [Self]) {
        by_level!(sigmoid_f32_portable, sigmoid_avx512, sigmoid_avx2, (xs))
    }

    fn sigmoid_into(src: &[Self], dst: &mut [Self]) {
        by_level!(
            sigmoid_into_f32_portable,
            sigmoid_into_avx512,
            sigmoid_into_avx2,
            (src, dst)
        )
    }

    fn adjoint_row(
        g: &[Self],
        y: &[Self],
        a: &[Self],
        gn: &[Self],
        beta: &[Self],
        gu: &mut [Self],
        d: &mut [Self],
    ) {
        by_level!(
            adjoint_row_portable,
            adjoint_row_avx512,
            adjoint_row_avx2,
            (g, y, a, gn, beta, gu, d)
        )
    }

    fn leak_row(a: &[Self], prev: &[Self], beta: &[Self], u: &mut [Self]) {
        by_level!(
            leak_row_portable,
            leak_row_avx512,
            leak_row_avx2,
            (a, prev, beta, u)
        )
    }

    fn gemm_acc(
        m: usize,
        n: usize,
        k: usize,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        ldb: usize,
        c: &mut [Self],
        ldc: usize,
    ) {
        check_gemm_bounds(m, n, k, a, rsa, csa, b, ldb, c, ldc);
        if m == 0 || n == 0 || k == 0 {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        match isa() {
            Isa::Avx512 if n.is_multiple_of(16) => {
                // SAFETY: `isa()` only returns a level the CPU has, and
                // `Avx512` requires AVX-512F (and AVX2 + FMA); bounds
                // checked above.
                return unsafe { x86::gemm_avx512(m, n, k, a, rsa, csa, b, ldb, c, ldc) };
            }
            Isa::Avx512 | Isa::Avx2 if n.is_multiple_of(8) => {
                // SAFETY: both levels require AVX2 and FMA
                // (`Isa::is_available`), which the CPU then has; bounds
                // checked above.
                return unsafe { x86::gemm_avx2(m, n, k, a, rsa, csa, b, ldb, c, ldc) };
            }
            Isa::Avx512 | Isa::Avx2 => {
                // SAFETY: as above.
                return unsafe { x86::gemm_avx2_loop(m, n, k, a, rsa, csa, b, ldb, c, ldc) };
            }
            Isa::Portable => {}
        }
        gemm_blocked_f32(m, n, k, a, rsa, csa, b, ldb, c, ldc)
    }
}

impl Float for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F64;
    const NAME: &'static str = "f64";

    #[inline]
    fn from_f64(x: f64) -> Self {
        x
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline]
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    fn slice_to_le_bytes(xs: &[Self]) -> Vec<u8> {
        xs.iter().flat_map(|x| x.to_le_bytes()).collect()
    }
    fn slice_from_le_bytes(bytes: &[u8]) -> Option<Vec<Self>> {
        if !bytes.len().is_multiple_of(8) {
            return None;
        }
        Some(
            bytes
                .chunks_exact(8)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b.copy_from_slice(c);
                    f64::from_le_bytes(b)
                })
                .collect(),
        )
    }
    fn sigmoid_inplace(xs: &mut [Self]) {
        for x in xs.iter_mut() {
            *x = 1.0 / (1.0 + (-*x).exp());
        }
    }
    fn gemm_acc(
        m: usize,
        n: usize,
        k: usize,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        ldb: usize,
        c: &mut [Self],
        ldc: usize,
    ) {
        check_gemm_bounds(m, n, k, a, rsa, csa, b, ldb, c, ldc);
        gemm_portable(m, n, k, a, rsa, csa, b, ldb, c, ldc)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * k + p] * b[p * n + j];
                }
            }
        }
        c
    }

    /// Deterministic `m x k` and `k x n` operands in [-1, 1].
    fn operands(m: usize, n: usize, k: usize) -> (Vec<f32>, Vec<f32>) {
        let a = (0..m * k)
            .map(|i| ((i * 37 % 101) as f32) / 50.0 - 1.0)
            .collect();
        let b = (0..k * n)
            .map(|i| ((i * 53 % 97) as f32) / 48.0 - 1.0)
            .collect();
        (a, b)
    }

    #[test]
    fn gemm_f32_matches_naive_on_awkward_shapes() {
        for &(m, n, k) in &[
            (1, 16, 1),
            (7, 80, 13),
            (13, 128, 127),
            (6, 64, 5),
            (3, 20, 9),
            (13, 128, 1000),
            (7, 24, 777),
        ] {
            let (a, b) = operands(m, n, k);
            let mut c = vec![0.5f32; m * n];
            f32::gemm_acc(m, n, k, &a, k, 1, &b, n, &mut c, n);
            let a64: Vec<f64> = a.iter().map(|&x| x as f64).collect();
            let b64: Vec<f64> = b.iter().map(|&x| x as f64).collect();
            let want = naive(m, n, k, &a64, &b64);
            for (got, want) in c.iter().zip(&want) {
                assert!(
                    (*got as f64 - 0.5 - want).abs() < 1e-4,
                    "{m}x{n}x{k}: {got} vs {want}"
                );
            }
        }
    }

    /// The plain blocked loop's row blocks (4 rows, 6 as 3 + 3, ...) do
    /// not change a bit: each element's panels are summed in the same
    /// order whatever block it falls in, so the whole product equals the
    /// product taken one row at a time.
    #[test]
    fn plain_blocks_give_the_bits_of_one_row_at_a_time() {
        for m in 1..=9 {
            for (n, k) in [(24, 37), (19, 300), (8, 5)] {
                let (a, b) = operands(m, n, k);
                let mut whole = vec![0.25f32; m * n];
                gemm_blocked_f32(m, n, k, &a, k, 1, &b, n, &mut whole, n);
                let mut rows = vec![0.25f32; m * n];
                for i in 0..m {
                    let c = &mut rows[i * n..(i + 1) * n];
                    gemm_blocked_f32(1, n, k, &a[i * k..], k, 1, &b, n, c, n);
                }
                assert_eq!(whole, rows, "{m}x{n}x{k}");
                let a64: Vec<f64> = a.iter().map(|&x| x as f64).collect();
                let b64: Vec<f64> = b.iter().map(|&x| x as f64).collect();
                for (got, want) in whole.iter().zip(naive(m, n, k, &a64, &b64)) {
                    assert!((*got as f64 - 0.25 - want).abs() < 1e-4, "{m}x{n}x{k}");
                }
            }
        }
        assert_eq!(
            (1..=9).map(plain_rows).collect::<Vec<_>>(),
            [1, 2, 3, 4, 3, 3, 4, 4, 4]
        );
    }

    #[test]
    fn gemm_transposed_a_access() {
        // A(i,p) = at[p * m + i]: C = At^T * B; integer values, so every
        // summation order is exact. The deep shapes take the packed path.
        for (m, n, k) in [(10, 32, 17), (13, 40, 700), (6, 128, 1300)] {
            let at: Vec<f32> = (0..k * m).map(|i| (i % 7) as f32 - 3.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 - 2.0).collect();
            let mut c = vec![0.0f32; m * n];
            f32::gemm_acc(m, n, k, &at, 1, m, &b, n, &mut c, n);
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = (0..k).map(|p| at[p * m + i] * b[p * n + j]).sum();
                    assert_eq!(c[i * n + j], want, "{m}x{n}x{k} ({i}, {j})");
                }
            }
        }
    }

    /// The packed AVX2 path gives the bits of the direct one (the same
    /// sums in the same order), plain and transposed A.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn packed_avx2_gemm_is_the_direct_one_bit_for_bit() {
        if !Isa::Avx2.is_available() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        for (m, n, k, transposed) in [(13, 40, 700, false), (127, 128, 1300, true)] {
            let (a, b) = operands(m, n, k);
            let (rsa, csa) = if transposed { (1, m) } else { (k, 1) };
            let mut direct = vec![0.25f32; m * n];
            let mut packed = direct.clone();
            // SAFETY: the CPU has AVX2 and FMA (checked above); the slices
            // hold every element of the shapes.
            unsafe {
                x86::gemm_avx2_blocked(m, n, k, &a, rsa, csa, &b, n, &mut direct, n, false);
                x86::gemm_avx2_blocked(m, n, k, &a, rsa, csa, &b, n, &mut packed, n, true);
            }
            assert_eq!(direct, packed, "{m}x{n}x{k}");
        }
    }

    /// The exponent from the rounding constant's bits is the saturating
    /// `n as i32` of the earlier formula: the same bits for every input
    /// (every 97th f32 bit pattern, both signs, and the edges).
    #[test]
    fn exp_exponent_from_bits_equals_the_cast() {
        fn reference(x: f32) -> f32 {
            const ROUND: f32 = 12_582_912.0;
            let x = x.clamp(-87.0, 88.0);
            let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
            let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
            let mut p = 1.0 / 5040.0;
            for c in [
                1.0 / 720.0,
                1.0 / 120.0,
                1.0 / 24.0,
                1.0 / 6.0,
                0.5,
                1.0,
                1.0,
            ] {
                p = p * r + c;
            }
            p * f32::from_bits(((n as i32 + 127) as u32) << 23)
        }
        let edges = [
            0.0f32,
            -0.0,
            87.0,
            -87.0,
            88.0,
            88.1,
            -87.5,
            1e30,
            -1e30,
            f32::MAX,
            f32::MIN,
        ];
        let grid = (0..u32::MAX / 97).map(|i| f32::from_bits(i.wrapping_mul(97)));
        for x in grid.chain(edges).filter(|x| !x.is_nan()) {
            assert_eq!(exp_f32(x).to_bits(), reference(x).to_bits(), "exp({x})");
        }
    }

    #[test]
    fn fast_sigmoid_is_accurate() {
        let mut xs: Vec<f32> = (-2000..=2000).map(|i| i as f32 * 0.05).collect();
        let want: Vec<f64> = xs
            .iter()
            .map(|&x| 1.0 / (1.0 + (-(x as f64)).exp()))
            .collect();
        f32::sigmoid_inplace(&mut xs);
        for (got, want) in xs.iter().zip(&want) {
            let err = (*got as f64 - want).abs();
            assert!(err <= 5e-7 * want.max(1e-30) + 1e-37, "{got} vs {want}");
        }
        let mut extreme = [f32::MAX, -f32::MAX, 1e30, -1e30, 0.0];
        f32::sigmoid_inplace(&mut extreme);
        assert_eq!(extreme[0], 1.0);
        assert!(extreme[1] >= 0.0 && extreme[1] < 1e-37);
        assert_eq!(extreme[4], 0.5);
    }
}
