//! Plain-slice CPU kernels: im2col / col2im gathers, a checked wrapper
//! around the `gemm` crate, activations, and per-thread scratch buffers;
//! and the choice of kernel set ([`Isa`], [`isa`], [`set_isa`]).
//!
//! Everything here works on contiguous `f32` slices in NCHW order, one image
//! at a time; the callers in [`crate::ops`] parallelise over images.
//!
//! The loops here have no per-ISA variants: they are compiled once, for the
//! build's target, and run the same in every [`Isa`] setting. The GEMMs go
//! through the `gemm` crate, which picks its own kernels from the CPU
//! (AVX-512 with this crate's `x86-v4` feature, else AVX2 + FMA, else
//! scalar) and cannot be told otherwise from outside.

use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::OnceLock;

pub(crate) use gemm::Parallelism;
use rayon::prelude::*;

use crate::ops::Activation;

// ------------------------------------------------------ ISA selection --

/// Environment variable that picks the kernels: `avx512`, `avx2` or
/// `portable` (read once, when the first encoder is prepared or [`isa`] is
/// first called).
pub const ISA_ENV: &str = "MOTION_SWITCHING_ISA";

/// Which kernel set this crate's own SIMD code runs, lowest level first.
///
/// By default the highest level this CPU has, overridden by [`ISA_ENV`] or
/// [`set_isa`]; a level the CPU lacks is never used (asking for it gives
/// the highest level below it). `Display` and `FromStr` use `"avx512"`,
/// `"avx2"` and `"portable"`.
///
/// What follows the setting:
/// - the [`crate::FrameEncoder`] kernels (and so the conv stacks of
///   [`crate::Cae::features`]), chosen when the encoder is prepared.
///   `Avx2` and `Avx512` use FMA intrinsics (one rounding per
///   multiply-add, and four partial sums in fc2) where `Portable`'s plain
///   loops round the product and the sum apart (Rust never fuses
///   `a * b + c` on its own), which keeps every pre-activation within
///   `2 gamma(k) sum |w x|` of `Portable` (`gamma(k) = k u / (1 - k u)`,
///   `u = 2^-24`, `k` the terms per output): features agree within 1e-5;
/// - nothing in the training ops ([`crate::ops`], [`crate::nn`]): their own
///   loops have no per-ISA variants, and their GEMMs (and fc1 of
///   `Cae::features`) run in the `gemm` crate, which follows its own CPU
///   detection whatever this setting says. A training step gives the same
///   loss in every setting (up to the order of a parallel `f64` sum in the
///   MSE, below `f32` resolution).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Plain loops for the build's target.
    Portable,
    /// AVX2 + FMA intrinsics.
    Avx2,
    /// AVX-512F intrinsics.
    Avx512,
}

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 3] = [Isa::Portable, Isa::Avx2, Isa::Avx512];

    /// Whether this CPU runs the level (`Avx2`: AVX2 and FMA; `Avx512`:
    /// AVX-512F as well).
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
    type Err = crate::Error;

    /// Parses `avx512`, `avx2` or `portable` (ASCII case and surrounding
    /// blanks ignored).
    fn from_str(s: &str) -> crate::Result<Isa> {
        let s = s.trim();
        Isa::ALL
            .into_iter()
            .find(|i| s.eq_ignore_ascii_case(&i.to_string()))
            .ok_or_else(|| {
                crate::Error::Config(format!(
                    "unknown kernel set `{s}`: expected avx512, avx2 or portable"
                ))
            })
    }
}

/// The level given to [`set_isa`] as `level + 1`; 0: the default.
static CHOSEN: AtomicU8 = AtomicU8::new(0);
/// The default level: [`ISA_ENV`] clamped to the CPU, else detected.
static DEFAULT: OnceLock<Isa> = OnceLock::new();
/// Whether [`set_isa`] has warned about a level the CPU lacks.
static API_WARNED: AtomicBool = AtomicBool::new(false);

fn default_isa() -> Isa {
    *DEFAULT.get_or_init(|| {
        let detected = Isa::detect();
        let raw = std::env::var(ISA_ENV).unwrap_or_default();
        if raw.trim().is_empty() {
            return detected;
        }
        match raw.parse::<Isa>() {
            Ok(want) => {
                let got = want.clamp_to_cpu();
                if got != want {
                    eprintln!("cae: {ISA_ENV}={raw}: this CPU has no {want}; using {got}");
                }
                got
            }
            Err(_) => {
                eprintln!(
                    "cae: {ISA_ENV}={raw} is not avx512, avx2 or portable; using the detected {detected}"
                );
                detected
            }
        }
    })
}

/// The kernel set in use now: the level given to [`set_isa`], else
/// [`ISA_ENV`] (clamped to the CPU), else the highest level the CPU has.
pub fn isa() -> Isa {
    let chosen = usize::from(CHOSEN.load(Ordering::Relaxed));
    chosen
        .checked_sub(1)
        .and_then(|i| Isa::ALL.get(i).copied())
        .unwrap_or_else(default_isa)
}

/// Picks the kernel set for every encoder prepared from now on, in this
/// process (an existing [`crate::FrameEncoder`] keeps its kernels):
/// `Some(level)` clamps `level` to the CPU (with a one-time warning on
/// stderr if it had to), `None` goes back to the default ([`ISA_ENV`],
/// else detected). Returns the level now in use. See [`Isa`] for what
/// follows the setting and what does not.
pub fn set_isa(level: Option<Isa>) -> Isa {
    match level {
        Some(want) => {
            let got = want.clamp_to_cpu();
            if got != want && !API_WARNED.swap(true, Ordering::Relaxed) {
                eprintln!("cae: set_isa({want}): this CPU has no {want}; using {got}");
            }
            CHOSEN.store(got as u8 + 1, Ordering::Relaxed);
        }
        None => CHOSEN.store(0, Ordering::Relaxed),
    }
    isa()
}

/// The geometry of a convolution seen from its input image, in phase
/// (space-to-depth) form.
///
/// A convolution with kernel `kh x kw`, stride `s` and padding `p` over a
/// `c x h x w` image reads `xpad[ci, s*oy + ki, s*ox + kj]`. Writing
/// `ki = s*qi + ri` (and the same for `kj`), that is
/// `X'[(ri, rj, ci), oy + qi, ox + qj]` with the phase image
/// `X'[(ri, rj, ci), Y, X] = xpad[ci, s*Y + ri, s*X + rj]`: a stride-1
/// access. Over the *wide* output grid `q = oy * wp + ox` (`ox` up to
/// `wp = ow + ceil(kw/s) - 1`, the extra columns being garbage), each
/// column-matrix row `(ci, ki, kj)` is then one contiguous run of
/// `oh * wp` values of `X'` starting at `qi * wp + qj`. So im2col is a
/// space-to-depth gather over the input followed by one `memcpy` per row,
/// and col2im is one vectorisable add per row followed by the inverse
/// gather. Garbage columns are dropped from outputs and zeroed in
/// gradients, so they never leak into results.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Phase {
    /// Image channels.
    pub c: usize,
    /// Image height.
    pub h: usize,
    /// Image width.
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub s: usize,
    pub p: usize,
    /// Output (window position) rows.
    pub oh: usize,
    /// Output (window position) columns.
    pub ow: usize,
    /// Phase-image rows: `oh + ceil(kh / s) - 1`.
    pub hp: usize,
    /// Phase-image columns and wide-grid row length: `ow + ceil(kw / s) - 1`.
    pub wp: usize,
}

impl Phase {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        c: usize,
        h: usize,
        w: usize,
        kh: usize,
        kw: usize,
        s: usize,
        p: usize,
        oh: usize,
        ow: usize,
    ) -> Self {
        Phase {
            c,
            h,
            w,
            kh,
            kw,
            s,
            p,
            oh,
            ow,
            hp: oh + kh.div_ceil(s) - 1,
            wp: ow + kw.div_ceil(s) - 1,
        }
    }
    /// Rows of the column matrix: `c * kh * kw`.
    pub fn rows(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Columns of the wide grid: `oh * wp`.
    pub fn wide(&self) -> usize {
        self.oh * self.wp
    }
    /// Dense output positions: `oh * ow`.
    pub fn positions(&self) -> usize {
        self.oh * self.ow
    }
    /// Elements of one image: `c * h * w`.
    pub fn image_len(&self) -> usize {
        self.c * self.h * self.w
    }
    fn plane(&self) -> usize {
        self.hp * self.wp
    }
    /// Length of a phase-image buffer, with slack for the last row's
    /// garbage columns.
    pub fn phase_len(&self) -> usize {
        self.s * self.s * self.c * self.plane() + self.wp
    }

    /// Per column phase `rj`: `(x0, x1, base)`, the phase columns `x0..x1`
    /// holding image columns `base, base + s, ...` (`s*X + rj - p` in `0..w`).
    fn col_map(&self) -> Vec<(usize, usize, usize)> {
        (0..self.s)
            .map(|rj| {
                let lo = if self.p > rj {
                    (self.p - rj).div_ceil(self.s)
                } else {
                    0
                };
                let hi = if self.w + self.p > rj {
                    (self.w + self.p - rj).div_ceil(self.s)
                } else {
                    0
                };
                let hi = hi.min(self.wp);
                let lo = lo.min(hi);
                (lo, hi, (lo * self.s + rj).saturating_sub(self.p))
            })
            .collect()
    }

    /// Image rows with a phase row inside the phase image: `(y, ri, Y)`
    /// with `s*Y + ri = y + p` and `Y < hp`.
    fn row_map(&self) -> Vec<(usize, usize, usize)> {
        let (mut yy, mut ri) = (self.p / self.s, self.p % self.s);
        let mut out = Vec::with_capacity(self.h);
        for y in 0..self.h {
            if yy < self.hp {
                out.push((y, ri, yy));
            }
            ri += 1;
            if ri == self.s {
                ri = 0;
                yy += 1;
            }
        }
        out
    }

    /// Space-to-depth: fills the phase image `xp` from `img` (zero padding).
    pub fn s2d(&self, img: &[f32], xp: &mut [f32]) {
        assert!(img.len() >= self.image_len() && xp.len() >= self.phase_len());
        match self.column_pair(&self.col_map()) {
            Some(pair) => self.s2d_pairs(img, xp, pair),
            None => self.s2d_any(img, xp),
        }
    }

    /// [`Phase::s2d`] for any stride and padding: a zero-fill of the
    /// padding, then one strided gather per image row and column phase.
    fn s2d_any(&self, img: &[f32], xp: &mut [f32]) {
        let (s, pl, wp) = (self.s, self.plane(), self.wp);
        let rows = self.row_map();
        let cols = self.col_map();
        // Zero what the copy below leaves untouched.
        for ri in 0..s {
            let mut ys = rows.iter().filter(|r| r.1 == ri).map(|r| r.2);
            let ylo = ys.next();
            let (ylo, yhi) = match ylo {
                Some(lo) => (lo, ys.next_back().unwrap_or(lo) + 1),
                None => (0, 0),
            };
            for (rj, &(x0, x1, _)) in cols.iter().enumerate() {
                for ci in 0..self.c {
                    let plane = &mut xp[((ri * s + rj) * self.c + ci) * pl..][..pl];
                    plane[..ylo * wp].fill(0.0);
                    plane[yhi * wp..].fill(0.0);
                    for yy in ylo..yhi {
                        let row = &mut plane[yy * wp..(yy + 1) * wp];
                        row[..x0].fill(0.0);
                        row[x1..].fill(0.0);
                    }
                }
            }
        }
        xp[s * s * self.c * pl..self.phase_len()].fill(0.0);
        for ci in 0..self.c {
            for &(y, ri, yy) in &rows {
                let src = &img[(ci * self.h + y) * self.w..(ci * self.h + y + 1) * self.w];
                for (rj, &(x0, x1, base)) in cols.iter().enumerate() {
                    if x1 > x0 {
                        let o = ((ri * s + rj) * self.c + ci) * pl + yy * wp;
                        gather(
                            &src[base..base + (x1 - x0 - 1) * s + 1],
                            s,
                            &mut xp[o + x0..o + x1],
                        );
                    }
                }
            }
        }
    }

    /// The adjoint of [`Phase::s2d`]: adds the phase image into `img`.
    pub fn d2s_add(&self, xp: &[f32], img: &mut [f32]) {
        assert!(img.len() >= self.image_len() && xp.len() >= self.phase_len());
        match self.column_pair(&self.col_map()) {
            Some(pair) => self.d2s_add_pairs(xp, img, pair),
            None => self.d2s_add_any(xp, img),
        }
    }

    /// [`Phase::d2s_add`] for any stride and padding: one strided
    /// scatter-add per image row and column phase.
    fn d2s_add_any(&self, xp: &[f32], img: &mut [f32]) {
        let (s, pl, wp) = (self.s, self.plane(), self.wp);
        let rows = self.row_map();
        let cols = self.col_map();
        for ci in 0..self.c {
            for &(y, ri, yy) in &rows {
                let dst = &mut img[(ci * self.h + y) * self.w..(ci * self.h + y + 1) * self.w];
                for (rj, &(x0, x1, base)) in cols.iter().enumerate() {
                    if x1 > x0 {
                        let o = ((ri * s + rj) * self.c + ci) * pl + yy * wp;
                        scatter_add(
                            &xp[o + x0..o + x1],
                            s,
                            &mut dst[base..base + (x1 - x0 - 1) * s + 1],
                        );
                    }
                }
            }
        }
    }

    /// For stride 2 when the two column phases start at image columns 0
    /// and 1 (padding 0 or 1, as in every layer of Table II): the column
    /// ranges `(x0, x1)` of the phase taking the even image columns and of
    /// the one taking the odd, and which `rj` each is.
    fn column_pair(&self, cols: &[(usize, usize, usize)]) -> Option<ColumnPair> {
        if self.s != 2 || cols.len() != 2 {
            return None;
        }
        let (even, odd) = match (cols[0].2, cols[1].2) {
            (0, 1) => (0, 1),
            (1, 0) => (1, 0),
            _ => return None,
        };
        Some(ColumnPair {
            even: (even, cols[even].0, cols[even].1),
            odd: (odd, cols[odd].0, cols[odd].1),
        })
    }

    /// The planes `(rj = even, rj = odd)` of row phase `ri` and channel
    /// `ci`, as offsets into the phase image.
    fn pair_planes(&self, pair: &ColumnPair, ci: usize, ri: usize) -> (usize, usize) {
        let plane = |rj: usize| ((ri * 2 + rj) * self.c + ci) * self.plane();
        (plane(pair.even.0), plane(pair.odd.0))
    }

    /// [`Phase::s2d`] for a [`ColumnPair`]: each image row is read once and
    /// split into its even and odd columns, and each phase row is written
    /// once in full, padding included (the same values as the general path).
    fn s2d_pairs(&self, img: &[f32], xp: &mut [f32], pair: ColumnPair) {
        let (w, wp, pl) = (self.w, self.wp, self.plane());
        let ((_, e0, e1), (_, o0, o1)) = (pair.even, pair.odd);
        for ci in 0..self.c {
            let chan = &img[ci * self.h * w..(ci + 1) * self.h * w];
            for ri in 0..2 {
                let (a, b) = self.pair_planes(&pair, ci, ri);
                let (pe, po) = two_rows(xp, a, b, pl);
                let rows = pe.chunks_exact_mut(wp).zip(po.chunks_exact_mut(wp));
                for (yy, (re, ro)) in rows.enumerate() {
                    let y = (2 * yy + ri).checked_sub(self.p).filter(|&y| y < self.h);
                    let Some(y) = y else {
                        re.fill(0.0);
                        ro.fill(0.0);
                        continue;
                    };
                    let src = &chan[y * w..(y + 1) * w];
                    zero_outside(re, e0, e1);
                    zero_outside(ro, o0, o1);
                    let (de, dodd) = (&mut re[e0..e1], &mut ro[o0..o1]);
                    let both = de.len().min(dodd.len()).min(w / 2);
                    split_pairs(src, &mut de[..both], &mut dodd[..both]);
                    for (j, x) in de.iter_mut().enumerate().skip(both) {
                        *x = src[2 * j];
                    }
                    for (j, z) in dodd.iter_mut().enumerate().skip(both) {
                        *z = src[2 * j + 1];
                    }
                }
            }
        }
        xp[4 * self.c * pl..self.phase_len()].fill(0.0);
    }

    /// [`Phase::d2s_add`] for a [`ColumnPair`]: each image row is added to
    /// once from its two phase rows, even and odd columns in one pass (one
    /// add per element, as in the general path).
    fn d2s_add_pairs(&self, xp: &[f32], img: &mut [f32], pair: ColumnPair) {
        let (w, wp) = (self.w, self.wp);
        let ((_, e0, e1), (_, o0, o1)) = (pair.even, pair.odd);
        for ci in 0..self.c {
            for y in 0..self.h {
                let (yy, ri) = ((y + self.p) / 2, (y + self.p) % 2);
                if yy >= self.hp {
                    continue;
                }
                let (a, b) = self.pair_planes(&pair, ci, ri);
                let (a, b) = (a + yy * wp, b + yy * wp);
                let (se, so) = (&xp[a + e0..a + e1], &xp[b + o0..b + o1]);
                let dst = &mut img[(ci * self.h + y) * w..(ci * self.h + y + 1) * w];
                let both = se.len().min(so.len()).min(w / 2);
                add_pairs(&se[..both], &so[..both], dst);
                for (j, x) in se.iter().enumerate().skip(both) {
                    dst[2 * j] += *x;
                }
                for (j, z) in so.iter().enumerate().skip(both) {
                    dst[2 * j + 1] += *z;
                }
            }
        }
    }

    /// Start of column-matrix row `(ci, ki, kj)` in the phase image.
    fn row_offset(&self, ci: usize, ki: usize, kj: usize) -> usize {
        let s = self.s;
        let plane = ((ki % s) * s + kj % s) * self.c + ci;
        plane * self.plane() + (ki / s) * self.wp + kj / s
    }

    /// im2col over the wide grid: `col[(ci, ki, kj), q] = X'[.., row_offset + q]`.
    pub fn im2col_wide(&self, xp: &[f32], col: &mut [f32]) {
        let n = self.wide();
        assert!(xp.len() >= self.phase_len() && col.len() >= self.rows() * n);
        let mut r = 0;
        for ci in 0..self.c {
            for ki in 0..self.kh {
                for kj in 0..self.kw {
                    let o = self.row_offset(ci, ki, kj);
                    col[r * n..(r + 1) * n].copy_from_slice(&xp[o..o + n]);
                    r += 1;
                }
            }
        }
    }

    /// The adjoint of [`Phase::im2col_wide`]: adds every row into the phase
    /// image (initialised by the caller).
    pub fn col2im_wide_add(&self, col: &[f32], xp: &mut [f32]) {
        let n = self.wide();
        assert!(xp.len() >= self.phase_len() && col.len() >= self.rows() * n);
        let mut r = 0;
        for ci in 0..self.c {
            for ki in 0..self.kh {
                for kj in 0..self.kw {
                    let o = self.row_offset(ci, ki, kj);
                    for (d, v) in xp[o..o + n].iter_mut().zip(&col[r * n..(r + 1) * n]) {
                        *d += *v;
                    }
                    r += 1;
                }
            }
        }
    }

    /// Copies dense `[rows, oh * ow]` values onto the wide grid `[rows, oh * wp]`,
    /// zeroing the garbage columns.
    pub fn widen(&self, rows: usize, dense: &[f32], wide: &mut [f32]) {
        let (ow, wp) = (self.ow, self.wp);
        for r in 0..rows {
            for oy in 0..self.oh {
                let d = &mut wide[(r * self.oh + oy) * wp..(r * self.oh + oy + 1) * wp];
                d[..ow]
                    .copy_from_slice(&dense[(r * self.oh + oy) * ow..(r * self.oh + oy + 1) * ow]);
                d[ow..].fill(0.0);
            }
        }
    }

    /// `wide = grad * act'(res)` on the wide grid (garbage columns zero),
    /// from dense `[rows, oh * ow]` `res` and `grad`.
    pub fn widen_act_grad(
        &self,
        rows: usize,
        act: Activation,
        res: &[f32],
        grad: &[f32],
        wide: &mut [f32],
    ) {
        let (ow, wp) = (self.ow, self.wp);
        for r in 0..rows {
            for oy in 0..self.oh {
                let d = &mut wide[(r * self.oh + oy) * wp..(r * self.oh + oy + 1) * wp];
                let i = (r * self.oh + oy) * ow;
                activation_grad(act, &res[i..i + ow], &grad[i..i + ow], &mut d[..ow]);
                d[ow..].fill(0.0);
            }
        }
    }

    /// [`Phase::compact`] from a transposed wide buffer `[oh * wp, rows]`.
    pub fn compact_t(
        &self,
        rows: usize,
        wide_t: &[f32],
        bias: Option<&[f32]>,
        act: Activation,
        dense: &mut [f32],
    ) {
        let (ow, wp) = (self.ow, self.wp);
        for r in 0..rows {
            let b = bias.map_or(0.0, |b| b[r]);
            for oy in 0..self.oh {
                let dst = &mut dense[(r * self.oh + oy) * ow..(r * self.oh + oy + 1) * ow];
                for (ox, d) in dst.iter_mut().enumerate() {
                    *d = wide_t[(oy * wp + ox) * rows + r] + b;
                }
            }
            activate(act, &mut dense[r * self.oh * ow..(r + 1) * self.oh * ow]);
        }
    }

    /// Drops the garbage columns: wide `[rows, oh * wp]` to dense `[rows, oh * ow]`,
    /// adding `bias[r]` (if any) and applying `act`.
    pub fn compact(
        &self,
        rows: usize,
        wide: &[f32],
        bias: Option<&[f32]>,
        act: Activation,
        dense: &mut [f32],
    ) {
        let (ow, wp) = (self.ow, self.wp);
        for r in 0..rows {
            let b = bias.map_or(0.0, |b| b[r]);
            for oy in 0..self.oh {
                let src = &wide[(r * self.oh + oy) * wp..(r * self.oh + oy) * wp + ow];
                let dst = &mut dense[(r * self.oh + oy) * ow..(r * self.oh + oy + 1) * ow];
                for (d, v) in dst.iter_mut().zip(src) {
                    *d = *v + b;
                }
            }
            activate(act, &mut dense[r * self.oh * ow..(r + 1) * self.oh * ow]);
        }
    }
}

/// One convolution's GEMM work on a [`Phase`] geometry: `m` output
/// channels, weight `w` as `[m, c * kh * kw]` (the standard layout).
///
/// Two formulations, chosen by the phase-image channel count `c' = s^2 c`:
/// with few channels (the RGB input), an explicit wide column matrix and one
/// GEMM with `k = c * kh * kw`; otherwise one GEMM per kernel tap `(qi, qj)`
/// straight on the phase image (`k = c'`, the right-hand side a window of
/// the phase image starting at `qi * wp + qj`), with no column matrix at all.
pub(crate) struct ConvCore<'a> {
    pub g: Phase,
    pub m: usize,
    w: &'a [f32],
    /// Shifted form: per tap, `[m, c']`.
    wsh: Vec<f32>,
    taps: Vec<usize>,
    cp: usize,
    shifted: bool,
}

impl<'a> ConvCore<'a> {
    pub fn new(g: Phase, m: usize, w: &'a [f32]) -> Self {
        let cp = g.s * g.s * g.c;
        let shifted = cp >= 32;
        let (kqh, kqw) = (g.kh.div_ceil(g.s), g.kw.div_ceil(g.s));
        let taps: Vec<usize> = (0..kqh)
            .flat_map(|qi| (0..kqw).map(move |qj| qi * g.wp + qj))
            .collect();
        let mut wsh = Vec::new();
        if shifted {
            wsh = vec![0f32; taps.len() * m * cp];
            let k = g.rows();
            for (kk, (tap, c2)) in Self::tap_map(&g).into_iter().enumerate() {
                // Kernel position kk = ki * kw + kj of every (co, ci).
                for co in 0..m {
                    let src = &w[co * k..(co + 1) * k];
                    let dst = &mut wsh[(tap * m + co) * cp + c2..];
                    for ci in 0..g.c {
                        dst[ci] = src[ci * g.kh * g.kw + kk];
                    }
                }
            }
        }
        ConvCore {
            g,
            m,
            w,
            wsh,
            taps,
            cp,
            shifted,
        }
    }

    /// For every kernel position `ki * kw + kj`: its tap `(ki / s) * kqw + kj / s`
    /// and the first phase channel `((ki % s) * s + kj % s) * c` of its phase.
    fn tap_map(g: &Phase) -> Vec<(usize, usize)> {
        let kqw = g.kw.div_ceil(g.s);
        (0..g.kh)
            .flat_map(|ki| {
                (0..g.kw).map(move |kj| {
                    (
                        (ki / g.s) * kqw + kj / g.s,
                        ((ki % g.s) * g.s + kj % g.s) * g.c,
                    )
                })
            })
            .collect()
    }

    /// Scratch lengths: phase image, column matrix, transposed wide output.
    pub fn scratch(&self) -> [usize; 3] {
        let col = if self.shifted {
            0
        } else {
            self.g.rows() * self.g.wide()
        };
        [self.g.phase_len(), col, self.g.wide() * self.m]
    }

    /// Length of a weight-gradient accumulator.
    pub fn acc_len(&self) -> usize {
        if self.shifted {
            self.taps.len() * self.cp * self.m
        } else {
            self.g.rows() * self.m
        }
    }

    fn window(&self) -> Strides {
        Strides {
            rs: self.g.hp * self.g.wp,
            cs: 1,
        }
    }

    /// `dense [m, oh*ow] = act(conv(img) + bias)`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        img: &[f32],
        xp: &mut [f32],
        col: &mut [f32],
        out_t: &mut [f32],
        bias: Option<&[f32]>,
        act: Activation,
        dense: &mut [f32],
        par: Parallelism,
    ) {
        let (m, n, k) = (self.m, self.g.wide(), self.g.rows());
        self.g.s2d(img, xp);
        if self.shifted {
            // Column-major output: the faster GEMM orientation here.
            let dst = Strides { rs: 1, cs: m };
            for (t, &o) in self.taps.iter().enumerate() {
                let wt = &self.wsh[t * m * self.cp..(t + 1) * m * self.cp];
                matmul(
                    m,
                    n,
                    self.cp,
                    out_t,
                    dst,
                    t > 0,
                    wt,
                    Strides::row_major(self.cp),
                    &xp[o..],
                    self.window(),
                    par,
                );
            }
            self.g.compact_t(m, out_t, bias, act, dense);
        } else {
            self.g.im2col_wide(xp, col);
            let rm = Strides::row_major;
            matmul(m, n, k, out_t, rm(n), false, self.w, rm(k), col, rm(n), par);
            self.g.compact(m, out_t, bias, act, dense);
        }
    }

    /// `acc += dW` for an image and its output gradient on the wide grid
    /// (`[m, oh*wp]`, garbage columns zero). Leaves `xp` holding the image's
    /// phase form.
    pub fn backward_weight(
        &self,
        img: &[f32],
        g_wide: &[f32],
        xp: &mut [f32],
        col: &mut [f32],
        acc: &mut [f32],
        par: Parallelism,
    ) {
        let (m, n, k) = (self.m, self.g.wide(), self.g.rows());
        let (rm, tr) = (Strides::row_major, Strides::transposed);
        self.g.s2d(img, xp);
        if self.shifted {
            let cp = self.cp;
            for (t, &o) in self.taps.iter().enumerate() {
                let a = &mut acc[t * cp * m..(t + 1) * cp * m];
                matmul(
                    cp,
                    m,
                    n,
                    a,
                    rm(m),
                    true,
                    &xp[o..],
                    self.window(),
                    g_wide,
                    tr(n),
                    par,
                );
            }
        } else {
            self.g.im2col_wide(xp, col);
            matmul(k, m, n, acc, rm(m), true, col, rm(n), g_wide, tr(n), par);
        }
    }

    /// `img += conv^T(g_wide)`: the gradient of the image.
    pub fn backward_data(
        &self,
        g_wide: &[f32],
        xp: &mut [f32],
        col: &mut [f32],
        img: &mut [f32],
        par: Parallelism,
    ) {
        let (m, n, k) = (self.m, self.g.wide(), self.g.rows());
        let (rm, tr) = (Strides::row_major, Strides::transposed);
        xp.fill(0.0);
        if self.shifted {
            let cp = self.cp;
            for (t, &o) in self.taps.iter().enumerate() {
                let wt = &self.wsh[t * m * cp..(t + 1) * m * cp];
                matmul(
                    cp,
                    n,
                    m,
                    &mut xp[o..],
                    self.window(),
                    true,
                    wt,
                    tr(cp),
                    g_wide,
                    rm(n),
                    par,
                );
            }
        } else {
            matmul(
                k,
                n,
                m,
                col,
                rm(n),
                false,
                self.w,
                tr(k),
                g_wide,
                rm(n),
                par,
            );
            self.g.col2im_wide_add(col, xp);
        }
        self.g.d2s_add(xp, img);
    }

    /// The weight gradient in the standard `[m, c * kh * kw]` layout from
    /// an accumulator.
    pub fn finish_weight(&self, acc: &[f32]) -> Vec<f32> {
        let (g, m) = (&self.g, self.m);
        let k = g.rows();
        let mut out = vec![0f32; m * k];
        if self.shifted {
            for (kk, (tap, c2)) in Self::tap_map(g).into_iter().enumerate() {
                for ci in 0..g.c {
                    let src = &acc[(tap * self.cp + c2 + ci) * m..][..m];
                    for (co, v) in src.iter().enumerate() {
                        out[co * k + ci * g.kh * g.kw + kk] = *v;
                    }
                }
            }
        } else {
            for r in 0..k {
                for co in 0..m {
                    out[co * k + r] = acc[r * m + co];
                }
            }
        }
        out
    }
}

/// The two column phases of a stride-2 [`Phase`] whose first columns are
/// image columns 0 and 1: `(rj, x0, x1)` of each.
#[derive(Clone, Copy, Debug)]
struct ColumnPair {
    even: (usize, usize, usize),
    odd: (usize, usize, usize),
}

/// Two disjoint `len`-long rows of `buf`, starting at `a` and `b`.
fn two_rows(buf: &mut [f32], a: usize, b: usize, len: usize) -> (&mut [f32], &mut [f32]) {
    assert!(a + len <= b || b + len <= a, "rows overlap");
    if a < b {
        let (lo, hi) = buf.split_at_mut(b);
        (&mut lo[a..a + len], &mut hi[..len])
    } else {
        let (lo, hi) = buf.split_at_mut(a);
        (&mut hi[..len], &mut lo[b..b + len])
    }
}

/// Pairs [`split_pairs`] and [`add_pairs`] take at a time (fixed-size
/// blocks the compiler turns into vector shuffles).
const PAIR_BLOCK: usize = 8;

/// `even[j] = src[2j]`, `odd[j] = src[2j + 1]` for `j < even.len()`
/// (`odd` as long, `src` at least twice as long).
fn split_pairs(src: &[f32], even: &mut [f32], odd: &mut [f32]) {
    let n = even.len();
    assert!(odd.len() == n && src.len() >= 2 * n);
    let blocks = n / PAIR_BLOCK * PAIR_BLOCK;
    for ((e, o), s) in even[..blocks]
        .chunks_exact_mut(PAIR_BLOCK)
        .zip(odd[..blocks].chunks_exact_mut(PAIR_BLOCK))
        .zip(src.chunks_exact(2 * PAIR_BLOCK))
    {
        for j in 0..PAIR_BLOCK {
            e[j] = s[2 * j];
            o[j] = s[2 * j + 1];
        }
    }
    for j in blocks..n {
        even[j] = src[2 * j];
        odd[j] = src[2 * j + 1];
    }
}

/// `dst[2j] += even[j]`, `dst[2j + 1] += odd[j]` for `j < even.len()`: the
/// adjoint of [`split_pairs`].
fn add_pairs(even: &[f32], odd: &[f32], dst: &mut [f32]) {
    let n = even.len();
    assert!(odd.len() == n && dst.len() >= 2 * n);
    let blocks = n / PAIR_BLOCK * PAIR_BLOCK;
    for ((e, o), d) in even[..blocks]
        .chunks_exact(PAIR_BLOCK)
        .zip(odd[..blocks].chunks_exact(PAIR_BLOCK))
        .zip(dst.chunks_exact_mut(2 * PAIR_BLOCK))
    {
        for j in 0..PAIR_BLOCK {
            d[2 * j] += e[j];
            d[2 * j + 1] += o[j];
        }
    }
    for j in blocks..n {
        dst[2 * j] += even[j];
        dst[2 * j + 1] += odd[j];
    }
}

/// Zeroes `row` outside `x0..x1`. The margins are a column or none in
/// practice: single stores rather than a `memset` call each.
#[inline]
fn zero_outside(row: &mut [f32], x0: usize, x1: usize) {
    match x0 {
        0 => {}
        1 => row[0] = 0.0,
        _ => row[..x0].fill(0.0),
    }
    let n = row.len();
    match n - x1 {
        0 => {}
        1 => row[n - 1] = 0.0,
        _ => row[x1..].fill(0.0),
    }
}

/// `dst[j] = src[j * s]` (with `src.len() == (dst.len() - 1) * s + 1`).
#[inline]
fn gather(src: &[f32], s: usize, dst: &mut [f32]) {
    match s {
        1 => dst.copy_from_slice(&src[..dst.len()]),
        2 => {
            let n = dst.len();
            let (body, last) = dst.split_at_mut(n - 1);
            for (d, pair) in body.iter_mut().zip(src.chunks_exact(2)) {
                *d = pair[0];
            }
            last[0] = src[2 * (n - 1)];
        }
        _ => {
            for (d, v) in dst.iter_mut().zip(src.chunks(s)) {
                *d = v[0];
            }
        }
    }
}

/// `dst[j * s] += src[j]` (with `dst.len() == (src.len() - 1) * s + 1`).
#[inline]
fn scatter_add(src: &[f32], s: usize, dst: &mut [f32]) {
    match s {
        1 => {
            for (d, v) in dst.iter_mut().zip(src) {
                *d += *v;
            }
        }
        2 => {
            let n = src.len();
            for (pair, v) in dst.chunks_exact_mut(2).zip(&src[..n - 1]) {
                pair[0] += *v;
            }
            dst[2 * (n - 1)] += src[n - 1];
        }
        _ => {
            for (d, v) in dst.chunks_mut(s).zip(src) {
                d[0] += *v;
            }
        }
    }
}

/// Row and column strides of a matrix stored in a slice.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Strides {
    pub rs: usize,
    pub cs: usize,
}

impl Strides {
    /// Row-major with `cols` columns.
    pub fn row_major(cols: usize) -> Self {
        Strides { rs: cols, cs: 1 }
    }
    /// The transpose of a row-major matrix with `cols` columns.
    pub fn transposed(cols: usize) -> Self {
        Strides { rs: 1, cs: cols }
    }
    fn last(&self, rows: usize, cols: usize) -> usize {
        (rows - 1) * self.rs + (cols - 1) * self.cs
    }
}

/// `dst (m x n) = [dst +] a (m x k) * b (k x n)`, through the `gemm` crate
/// (AVX-512 kernels when built with its `x86-v4` feature). Bounds are
/// checked against the slices, so the unsafe call cannot read or write
/// outside them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ds: Strides,
    accumulate: bool,
    a: &[f32],
    as_: Strides,
    b: &[f32],
    bs: Strides,
    par: Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    dst[i * ds.rs + j * ds.cs] = 0.0;
                }
            }
        }
        return;
    }
    assert!(ds.last(m, n) < dst.len(), "gemm: destination out of bounds");
    assert!(as_.last(m, k) < a.len(), "gemm: lhs out of bounds");
    assert!(bs.last(k, n) < b.len(), "gemm: rhs out of bounds");
    // SAFETY: the asserts above keep every accessed element inside the
    // slices; `dst` is exclusively borrowed and does not alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            ds.cs as isize,
            ds.rs as isize,
            accumulate,
            a.as_ptr(),
            as_.cs as isize,
            as_.rs as isize,
            b.as_ptr(),
            bs.cs as isize,
            bs.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        )
    }
}

/// Threads in the current rayon pool.
pub(crate) fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// How to spread `items` independent pieces of work (images) over the pool:
/// `(chunks, gemm parallelism)`. With at least as many items as threads, each
/// thread takes whole items and runs single-threaded GEMMs; with fewer, the
/// items run one after another, and only large GEMMs use the whole pool
/// (on the 2-core machine, splitting one 112 x 112 frame's GEMMs over both
/// cores made encoding one frame twice as slow).
pub(crate) fn plan(items: usize, flops_per_item: usize) -> (usize, Parallelism) {
    let t = threads();
    if t == 1 || items == 0 {
        return (1, Parallelism::None);
    }
    if items >= t {
        (t.min(items), Parallelism::None)
    } else if flops_per_item >= 100_000_000 {
        (1, Parallelism::Rayon(t))
    } else {
        (1, Parallelism::None)
    }
}

/// GEMM parallelism for one matrix product of about `flops` multiply-adds.
pub(crate) fn gemm_par(flops: usize) -> Parallelism {
    let t = threads();
    if t > 1 && flops >= 20_000_000 {
        Parallelism::Rayon(t)
    } else {
        Parallelism::None
    }
}

type Bufs = [Vec<f32>; 4];

thread_local! {
    static SCRATCH: RefCell<Bufs> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new()]) };
}

/// Runs `f` with four per-thread scratch buffers of at least the given
/// lengths (contents unspecified). Falls back to fresh buffers if this
/// thread's are already in use (re-entrancy through rayon work stealing).
pub(crate) fn with_scratch<R, F>(lens: [usize; 4], f: F) -> R
where
    F: FnOnce(&mut [f32], &mut [f32], &mut [f32], &mut [f32]) -> R,
{
    fn run<R, F: FnOnce(&mut [f32], &mut [f32], &mut [f32], &mut [f32]) -> R>(
        bufs: &mut Bufs,
        lens: [usize; 4],
        f: F,
    ) -> R {
        for (b, &l) in bufs.iter_mut().zip(&lens) {
            if b.len() < l {
                b.resize(l, 0.0);
            }
        }
        let [a, b, c, d] = bufs;
        f(
            &mut a[..lens[0]],
            &mut b[..lens[1]],
            &mut c[..lens[2]],
            &mut d[..lens[3]],
        )
    }
    let mut f = Some(f);
    let done = SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut bufs) => f.take().map(|f| run(&mut bufs, lens, f)),
        Err(_) => None,
    });
    match (done, f) {
        (Some(r), _) => r,
        (None, Some(f)) => run(
            &mut [Vec::new(), Vec::new(), Vec::new(), Vec::new()],
            lens,
            f,
        ),
        (None, None) => unreachable!("the closure ran or is still here"),
    }
}

/// Logistic sigmoid, written so that it stays finite for any input.
#[inline]
pub(crate) fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// Applies `act` in place.
pub(crate) fn activate(act: Activation, x: &mut [f32]) {
    match act {
        Activation::Identity => {}
        Activation::Relu => {
            for v in x.iter_mut() {
                *v = v.max(0.0);
            }
        }
        Activation::Sigmoid => {
            for v in x.iter_mut() {
                *v = sigmoid(*v);
            }
        }
    }
}

// ------------------------------------- new outputs without a zero-fill --
//
// The ops' outputs are activations of up to 26 MB (a batch of 32 at
// 64 x 56 x 56), larger than the caches. Allocated with `vec![0.0; n]` (or
// a parallel zero-fill) and then overwritten, each costs a full extra write
// pass through memory. The builders below write every element of a new
// vector exactly once instead, in chunks on rayon's threads.
//
// Their one `unsafe` is `Vec::set_len` after the writes, and its contract
// is local: the vector's first `n` spare elements are split into chunks at
// the same `chunk` as the `n`-element source(s), so the chunks pair up one
// to one with equal lengths, and each builder's loop writes every element
// of each chunk (`MaybeUninit::write`) before `set_len(n)`. No `&mut [f32]`
// to uninitialised memory is ever made, and nothing is read before it is
// written.

/// `out[i] = f_k(src[i])` with `f_k = per_chunk(k)` for `k = i / chunk`: a
/// new vector, written chunk by chunk on rayon's threads, each element
/// once.
pub(crate) fn par_map_chunks<G, F>(src: &[f32], chunk: usize, per_chunk: G) -> Vec<f32>
where
    G: Fn(usize) -> F + Sync,
    F: Fn(f32) -> f32,
{
    let n = src.len();
    let mut out: Vec<f32> = Vec::with_capacity(n);
    if n > 0 {
        let chunk = chunk.max(1);
        out.spare_capacity_mut()[..n]
            .par_chunks_mut(chunk)
            .zip(src.par_chunks(chunk))
            .enumerate()
            .for_each(|(k, (o, s))| {
                let f = per_chunk(k);
                for (o, &v) in o.iter_mut().zip(s) {
                    o.write(f(v));
                }
            });
        // SAFETY: see the section comment: the loop wrote all `n` elements.
        unsafe { out.set_len(n) };
    }
    out
}

/// `out[i] = f_k(a[i], b[i])` with `f_k = per_chunk(k)` for `k = i / chunk`,
/// as [`par_map_chunks`]. `a` and `b` have the same length.
pub(crate) fn par_map2_chunks<G, F>(a: &[f32], b: &[f32], chunk: usize, per_chunk: G) -> Vec<f32>
where
    G: Fn(usize) -> F + Sync,
    F: Fn(f32, f32) -> f32,
{
    assert_eq!(
        a.len(),
        b.len(),
        "par_map2_chunks: sources of unequal length"
    );
    let n = a.len();
    let mut out: Vec<f32> = Vec::with_capacity(n);
    if n > 0 {
        let chunk = chunk.max(1);
        out.spare_capacity_mut()[..n]
            .par_chunks_mut(chunk)
            .zip(a.par_chunks(chunk).zip(b.par_chunks(chunk)))
            .enumerate()
            .for_each(|(k, (o, (a, b)))| {
                let f = per_chunk(k);
                for ((o, &x), &y) in o.iter_mut().zip(a).zip(b) {
                    o.write(f(x, y));
                }
            });
        // SAFETY: see the section comment: the loop wrote all `n` elements.
        unsafe { out.set_len(n) };
    }
    out
}

/// `n` floats, every element of chunk `k` (of `chunk` elements, the last
/// possibly shorter) equal to `value(k)`: a new vector written once.
pub(crate) fn par_fill_chunks<G>(n: usize, chunk: usize, value: G) -> Vec<f32>
where
    G: Fn(usize) -> f32 + Sync,
{
    let mut out: Vec<f32> = Vec::with_capacity(n);
    if n > 0 {
        out.spare_capacity_mut()[..n]
            .par_chunks_mut(chunk.max(1))
            .enumerate()
            .for_each(|(k, o)| {
                let v = value(k);
                for o in o.iter_mut() {
                    o.write(v);
                }
            });
        // SAFETY: see the section comment: the loop wrote all `n` elements.
        unsafe { out.set_len(n) };
    }
    out
}

/// `act(x * scale + shift)` per element of `[n, c, hw]` data, with
/// `(scale, shift) = affine[ch]` for the element's channel `ch`: the same
/// arithmetic as writing `x * scale + shift` and then [`activate`], in one
/// pass into a new vector.
pub(crate) fn affine_act(x: &[f32], hw: usize, affine: &[(f32, f32)], act: Activation) -> Vec<f32> {
    let c = affine.len().max(1);
    let at = |k: usize| affine[k % c];
    match act {
        Activation::Identity => par_map_chunks(x, hw, |k| {
            let (s, t) = at(k);
            move |v| v * s + t
        }),
        Activation::Relu => par_map_chunks(x, hw, |k| {
            let (s, t) = at(k);
            move |v| (v * s + t).max(0.0)
        }),
        Activation::Sigmoid => par_map_chunks(x, hw, |k| {
            let (s, t) = at(k);
            move |v| sigmoid(v * s + t)
        }),
    }
}

/// [`activation_grad`] into a new vector, in parallel: `grad * act'(pre)`
/// from the activation's output `res`.
pub(crate) fn activation_grad_new(
    act: Activation,
    res: &[f32],
    grad: &[f32],
    chunk: usize,
) -> Vec<f32> {
    match act {
        Activation::Identity => par_map2_chunks(res, grad, chunk, |_| |_, g| g),
        Activation::Relu => {
            par_map2_chunks(res, grad, chunk, |_| |r, g| if r > 0.0 { g } else { 0.0 })
        }
        Activation::Sigmoid => par_map2_chunks(res, grad, chunk, |_| |r, g| g * r * (1.0 - r)),
    }
}

/// `out = grad * act'(pre)`, with the derivative written in terms of the
/// activation's output `res`.
pub(crate) fn activation_grad(act: Activation, res: &[f32], grad: &[f32], out: &mut [f32]) {
    match act {
        Activation::Identity => out.copy_from_slice(grad),
        Activation::Relu => {
            for ((o, &r), &g) in out.iter_mut().zip(res).zip(grad) {
                *o = if r > 0.0 { g } else { 0.0 };
            }
        }
        Activation::Sigmoid => {
            for ((o, &r), &g) in out.iter_mut().zip(res).zip(grad) {
                *o = g * r * (1.0 - r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plain im2col over the dense grid, the definition.
    fn naive_im2col(g: &Phase, img: &[f32]) -> Vec<f32> {
        let p = g.positions();
        let mut col = vec![0.0; g.rows() * p];
        for ci in 0..g.c {
            for i in 0..g.kh {
                for j in 0..g.kw {
                    for y in 0..g.oh {
                        for x in 0..g.ow {
                            let iy = (y * g.s + i) as isize - g.p as isize;
                            let ix = (x * g.s + j) as isize - g.p as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                col[((ci * g.kh + i) * g.kw + j) * p + y * g.ow + x] =
                                    img[(ci * g.h + iy as usize) * g.w + ix as usize];
                            }
                        }
                    }
                }
            }
        }
        col
    }

    #[test]
    fn phase_im2col_matches_naive_and_col2im_is_its_adjoint() {
        for &(c, h, w, k, s, p) in &[
            (2, 7, 5, 3, 1, 1),
            (3, 8, 8, 4, 2, 1),
            (1, 9, 6, 4, 3, 2),
            (2, 5, 5, 2, 2, 0),
            (1, 3, 4, 5, 1, 3),
            (2, 9, 7, 3, 2, 0),
            (1, 2, 3, 1, 2, 0),
        ] {
            let oh = (h + 2 * p - k) / s + 1;
            let ow = (w + 2 * p - k) / s + 1;
            let g = Phase::new(c, h, w, k, k, s, p, oh, ow);
            let img: Vec<f32> = (0..g.image_len())
                .map(|i| (i as f32 * 0.37).sin())
                .collect();
            let mut xp = vec![f32::NAN; g.phase_len()];
            g.s2d(&img, &mut xp);
            assert!(
                xp.iter().all(|v| v.is_finite()),
                "s2d leaves no position unwritten"
            );
            let mut wide = vec![0.0; g.rows() * g.wide()];
            g.im2col_wide(&xp, &mut wide);
            let mut dense = vec![0.0; g.rows() * g.positions()];
            g.compact(g.rows(), &wide, None, Activation::Identity, &mut dense);
            assert_eq!(dense, naive_im2col(&g, &img), "{:?}", (c, h, w, k, s, p));
            // <im2col(x), y> == <x, col2im(y)> with y zero on garbage columns.
            let y: Vec<f32> = (0..dense.len()).map(|i| (i as f32 * 0.11).cos()).collect();
            let lhs: f64 = dense
                .iter()
                .zip(&y)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum();
            let mut yw = vec![f32::NAN; g.rows() * g.wide()];
            g.widen(g.rows(), &y, &mut yw);
            let mut gxp = vec![0.0; g.phase_len()];
            g.col2im_wide_add(&yw, &mut gxp);
            let mut back = vec![0.0; g.image_len()];
            g.d2s_add(&gxp, &mut back);
            let rhs: f64 = img
                .iter()
                .zip(&back)
                .map(|(a, b)| (*a as f64) * (*b as f64))
                .sum();
            assert!(
                (lhs - rhs).abs() < 1e-3 * lhs.abs().max(1.0),
                "{lhs} vs {rhs}"
            );
        }
    }

    /// The stride-2 paths that split each image row into its even and odd
    /// columns write what the general ones write, bit for bit: every phase
    /// element (padding and slack included) and every image element.
    #[test]
    fn column_pair_paths_match_the_general_ones_bit_for_bit() {
        let mut paired = 0;
        for (c, h, w, k, p) in [
            (3, 112, 112, 4, 1),
            (64, 56, 56, 4, 1),
            (32, 28, 28, 4, 1),
            (16, 14, 14, 4, 1),
            (2, 9, 7, 4, 1),
            (1, 5, 6, 3, 0),
            (2, 7, 5, 4, 2),
            (1, 6, 9, 5, 3),
            (1, 2, 3, 2, 0),
            (2, 3, 2, 2, 1),
        ] {
            let s = 2;
            let oh = (h + 2 * p - k) / s + 1;
            let ow = (w + 2 * p - k) / s + 1;
            let g = Phase::new(c, h, w, k, k, s, p, oh, ow);
            let Some(pair) = g.column_pair(&g.col_map()) else {
                continue;
            };
            paired += 1;
            let img: Vec<f32> = (0..g.image_len())
                .map(|i| (i as f32 * 0.37).sin())
                .collect();
            let (mut want, mut got) =
                (vec![f32::NAN; g.phase_len()], vec![f32::NAN; g.phase_len()]);
            g.s2d_any(&img, &mut want);
            g.s2d_pairs(&img, &mut got, pair);
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&got), bits(&want), "s2d {:?}", (c, h, w, k, p));
            let xp: Vec<f32> = (0..g.phase_len())
                .map(|i| (i as f32 * 0.21).cos())
                .collect();
            let start: Vec<f32> = (0..g.image_len())
                .map(|i| (i as f32 * 0.05).sin())
                .collect();
            let (mut want, mut got) = (start.clone(), start);
            g.d2s_add_any(&xp, &mut want);
            g.d2s_add_pairs(&xp, &mut got, pair);
            assert_eq!(bits(&got), bits(&want), "d2s_add {:?}", (c, h, w, k, p));
        }
        assert!(paired >= 8, "only {paired} geometries took the paired path");
    }

    #[test]
    fn matmul_all_stride_combinations() {
        let (m, n, k) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.5 - 3.0).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32).sin()).collect();
        let mut want = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                for l in 0..k {
                    want[i * n + j] += a[i * k + l] * b[l * n + j];
                }
            }
        }
        let at: Vec<f32> = (0..k * m).map(|idx| a[(idx % m) * k + idx / m]).collect();
        let bt: Vec<f32> = (0..n * k).map(|idx| b[(idx % k) * n + idx / k]).collect();
        let mut got = vec![1.0f32; m * n];
        let (rm, tr) = (Strides::row_major, Strides::transposed);
        matmul(
            m,
            n,
            k,
            &mut got,
            rm(n),
            false,
            &at,
            tr(m),
            &bt,
            tr(k),
            Parallelism::None,
        );
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4);
        }
        matmul(
            m,
            n,
            k,
            &mut got,
            rm(n),
            true,
            &a,
            rm(k),
            &b,
            rm(n),
            Parallelism::None,
        );
        for (g, w) in got.iter().zip(&want) {
            assert!((g - 2.0 * w).abs() < 1e-4);
        }
    }

    /// Values spread over signs and magnitudes, with exact zeros.
    fn wave(n: usize, seed: f32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let v = ((i as f32 * 0.37 + seed).sin() * 7.0).round() / 3.0;
                if i % 11 == 0 {
                    0.0
                } else {
                    v
                }
            })
            .collect()
    }

    #[test]
    fn the_fused_builders_give_the_two_pass_results_bit_for_bit() {
        let acts = [Activation::Identity, Activation::Relu, Activation::Sigmoid];
        for &(n, c, hw) in &[(3, 5, 7), (1, 1, 1), (2, 3, 1000), (0, 4, 9), (4, 2, 0)] {
            let x = wave(n * c * hw, 0.3);
            let affine: Vec<(f32, f32)> = (0..c)
                .map(|ch| (0.5 + ch as f32 * 0.25, ch as f32 * 0.1 - 0.2))
                .collect();
            for act in acts {
                // The reference: write the affine map, then activate.
                let mut want = vec![0f32; x.len()];
                for (k, (o, xi)) in want
                    .chunks_mut(hw.max(1))
                    .zip(x.chunks(hw.max(1)))
                    .enumerate()
                {
                    let (s, t) = affine[k % c];
                    for (o, &v) in o.iter_mut().zip(xi) {
                        *o = v * s + t;
                    }
                    activate(act, o);
                }
                let got = affine_act(&x, hw, &affine, act);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{act:?} on [{n}, {c}, {hw}]");

                let res = want.clone();
                let grad = wave(res.len(), 1.7);
                let mut want_g = vec![0f32; res.len()];
                activation_grad(act, &res, &grad, &mut want_g);
                let got_g = activation_grad_new(act, &res, &grad, hw);
                assert_eq!(bits(&got_g), bits(&want_g), "{act:?}' on [{n}, {c}, {hw}]");
            }
        }
        let filled = par_fill_chunks(10, 4, |k| k as f32 + 0.5);
        assert_eq!(filled, [0.5, 0.5, 0.5, 0.5, 1.5, 1.5, 1.5, 1.5, 2.5, 2.5]);
        assert!(par_fill_chunks(0, 4, |_| 1.0).is_empty());
        let doubled = par_map_chunks(&[1.0, 2.0, 3.0], 2, |k| move |v| v * 2.0 + k as f32);
        assert_eq!(doubled, [2.0, 4.0, 7.0]);
    }
}
