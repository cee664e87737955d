//! Fast CPU kernels as candle custom ops, with their backward passes.
//!
//! Candle 0.11's CPU convolutions are slow: `conv_transpose2d` is a direct
//! loop, and the conv2d backward goes through it. These ops compute
//! convolutions as a per-image gather (im2col) or scatter (col2im) around
//! one GEMM from the `gemm` crate, spread over the rayon pool by image, with
//! the bias and activation fused into the output pass, and the activation's
//! derivative fused into the backward pass. Every op plugs into candle's
//! autograd through [`CustomOp2`]/[`CustomOp3`]`::bwd`, so a model built
//! from them trains with `loss.backward()` like any candle model, or, with
//! the same gradients in less time, on a [`crate::tape::Tape`] (with
//! [`reshape`] for the reshapes between them).
//!
//! All ops take `f32` tensors on the CPU device; inputs that are not
//! contiguous are made contiguous first.
//!
//! CPU instruction sets: the GEMMs inside these ops run in the `gemm`
//! crate, which picks its kernels from its own CPU detection (AVX-512 with
//! this crate's `x86-v4` feature, else AVX2 + FMA, else scalar); neither
//! `MOTION_SWITCHING_ISA` nor [`crate::set_isa`] changes that, and the
//! ops' own loops have no per-ISA variants, so training runs the same in
//! every setting. The setting picks the [`crate::FrameEncoder`] kernels
//! ([`crate::Isa`]).
//!
//! ```
//! use candle_core::{Device, Tensor};
//! use cae::ops::{conv2d, Activation};
//!
//! let x = Tensor::ones((2, 3, 8, 8), candle_core::DType::F32, &Device::Cpu)?;
//! let w = Tensor::ones((4, 3, 4, 4), candle_core::DType::F32, &Device::Cpu)?;
//! let y = conv2d(&x, &w, None, 2, 1, Activation::Relu)?;
//! assert_eq!(y.dims(), &[2, 4, 4, 4]);
//! # Ok::<(), candle_core::Error>(())
//! ```

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::kernels::{
    activate, activation_grad, activation_grad_new, affine_act, gemm_par, matmul, par_fill_chunks,
    plan, with_scratch, ConvCore, Phase, Strides,
};

/// An activation fused into an op's output (and its derivative into the
/// op's backward pass).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
pub enum Activation {
    /// No activation.
    #[default]
    Identity,
    /// `max(x, 0)`.
    Relu,
    /// `1 / (1 + exp(-x))`.
    Sigmoid,
}

impl Activation {
    /// Applies the activation with candle's stock ops (the reference the
    /// fused kernels are checked against).
    pub fn apply_stock(self, x: &Tensor) -> Result<Tensor> {
        match self {
            Activation::Identity => Ok(x.clone()),
            Activation::Relu => x.relu(),
            Activation::Sigmoid => candle_nn::ops::sigmoid(x),
        }
    }
}

fn cpu_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{what}: expected an f32 tensor, got {:?}", s.dtype()),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

fn storage_slice<'a>(s: &'a Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(c) => cpu_slice(c, l, what),
        _ => bail!("{what}: the cae kernels run on the CPU device only"),
    }
}

fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match l.dims() {
        &[a, b, c, d] => Ok((a, b, c, d)),
        d => bail!("{what}: expected a rank-4 tensor, got shape {d:?}"),
    }
}

fn dims1(l: &Layout, what: &str) -> Result<usize> {
    match l.dims() {
        &[a] => Ok(a),
        d => bail!("{what}: expected a rank-1 tensor, got shape {d:?}"),
    }
}

fn check_input(t: &Tensor, what: &str) -> Result<Tensor> {
    if t.dtype() != DType::F32 {
        bail!("{what}: expected dtype f32, got {:?}", t.dtype())
    }
    if !t.device().is_cpu() {
        bail!("{what}: the cae kernels run on the CPU device only")
    }
    let c = t.contiguous()?;
    crate::tape::record_reshape(t, &c);
    Ok(c)
}

fn bias_or_zeros(b: Option<&Tensor>, n: usize, what: &str) -> Result<Tensor> {
    match b {
        Some(b) => check_input(b, what),
        None => Tensor::zeros(n, DType::F32, &Device::Cpu),
    }
}

/// Reads a tensor that reached a backward pass, as a contiguous f32 slice.
macro_rules! read {
    ($t:expr, $name:ident, $guard:ident, $what:expr) => {
        let $guard = $t.contiguous()?;
        let ($guard, l) = $guard.storage_and_layout();
        let $name = storage_slice(&$guard, l, $what)?;
    };
}

fn from_vec(v: Vec<f32>, shape: &[usize]) -> Result<Tensor> {
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// `n` zeros, written by rayon's pool when `n` is large: the activations
/// and gradients of a training step are tens of MB each, and a single
/// thread zeroing them (`vec![0.0; n]` through the allocator) left the
/// other core idle for about 5% of a Table II step.
fn zeros(n: usize) -> Vec<f32> {
    if n < 1 << 16 {
        return vec![0f32; n];
    }
    let mut v = Vec::with_capacity(n);
    v.par_extend(rayon::iter::repeat_n(0f32, n).with_min_len(1 << 14));
    v
}

/// Splits `0..n` into `chunks` contiguous ranges of `ceil(n / chunks)`.
fn chunk_len(n: usize, chunks: usize) -> usize {
    n.div_ceil(chunks.max(1)).max(1)
}

fn add_into(acc: &mut [f32], x: &[f32]) {
    for (a, b) in acc.iter_mut().zip(x) {
        *a += *b;
    }
}

// ---------------------------------------------------------------- conv2d --

/// Output size of a convolution along one axis.
fn conv_out(len: usize, k: usize, stride: usize, pad: usize, what: &str) -> Result<usize> {
    if stride == 0 {
        bail!("{what}: stride must be at least 1")
    }
    if len + 2 * pad < k {
        bail!(
            "{what}: kernel {k} is larger than the padded input {}",
            len + 2 * pad
        )
    }
    Ok((len + 2 * pad - k) / stride + 1)
}

#[derive(Clone, Copy, Debug)]
struct Conv2dOp {
    stride: usize,
    pad: usize,
    act: Activation,
}

impl Conv2dOp {
    fn phase(&self, xd: &[usize], wd: &[usize]) -> Result<Phase> {
        let (&[_, c, h, w], &[_, cw, kh, kw]) = (xd, wd) else {
            bail!("cae-conv2d: expected rank-4 input and kernel, got {xd:?} and {wd:?}")
        };
        if c != cw {
            bail!("cae-conv2d: input has {c} channels, kernel expects {cw}")
        }
        if kh == 0 || kw == 0 {
            bail!("cae-conv2d: empty kernel {wd:?}")
        }
        let oh = conv_out(h, kh, self.stride, self.pad, "cae-conv2d")?;
        let ow = conv_out(w, kw, self.stride, self.pad, "cae-conv2d")?;
        Ok(Phase::new(c, h, w, kh, kw, self.stride, self.pad, oh, ow))
    }
}

impl CustomOp3 for Conv2dOp {
    fn name(&self) -> &'static str {
        "cae-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, _, _, _) = dims4(l1, "cae-conv2d input")?;
        let (cout, _, _, _) = dims4(l2, "cae-conv2d kernel")?;
        if dims1(l3, "cae-conv2d bias")? != cout {
            bail!("cae-conv2d: bias length must equal the {cout} output channels")
        }
        let g = self.phase(l1.dims(), l2.dims())?;
        let x = cpu_slice(s1, l1, "cae-conv2d input")?;
        let wt = cpu_slice(s2, l2, "cae-conv2d kernel")?;
        let bias = cpu_slice(s3, l3, "cae-conv2d bias")?;
        let (k, n, pd, il) = (g.rows(), g.wide(), g.positions(), g.image_len());
        let mut out = zeros(b * cout * pd);
        let (chunks, par) = plan(b, cout * k * n);
        let act = self.act;
        let core = ConvCore::new(g, cout, wt);
        let [lx, lc, lo] = core.scratch();
        let image = |xi: &[f32], oi: &mut [f32]| {
            with_scratch([lx, lc, lo, 0], |xp, col, ot, _| {
                core.forward(xi, xp, col, ot, Some(bias), act, oi, par);
            })
        };
        if b > 0 && cout * pd > 0 {
            if chunks > 1 {
                out.par_chunks_mut(cout * pd)
                    .zip(x.par_chunks(il))
                    .for_each(|(oi, xi)| image(xi, oi));
            } else {
                for (oi, xi) in out.chunks_mut(cout * pd).zip(x.chunks(il)) {
                    image(xi, oi);
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, cout, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_w, need_b) = (x.track_op(), w.track_op(), bias.track_op());
        let g = self.phase(x.dims(), w.dims())?;
        let b = x.dim(0)?;
        let cout = w.dim(0)?;
        let (k, n, pd, il) = (g.rows(), g.wide(), g.positions(), g.image_len());
        read!(x, xd, xg, "cae-conv2d backward input");
        read!(w, wd, wg, "cae-conv2d backward kernel");
        read!(res, rd, rg, "cae-conv2d backward result");
        read!(grad, gd, gg, "cae-conv2d backward gradient");
        let (chunks, par) = plan(b, cout * k * n);
        let per = chunk_len(b, chunks);
        let act = self.act;
        let ol = cout * pd;
        let core = ConvCore::new(g, cout, wd);
        let [lx, lc, _] = core.scratch();
        let work = |first: usize, mut gx: Option<&mut [f32]>| -> (Vec<f32>, Vec<f64>) {
            let mut acc = if need_w {
                zeros(core.acc_len())
            } else {
                Vec::new()
            };
            let mut gb = vec![0f64; cout];
            for i in first..(first + per).min(b) {
                with_scratch([lx, lc, cout * n, 0], |xp, col, gw, _| {
                    let (ri, gi) = (&rd[i * ol..(i + 1) * ol], &gd[i * ol..(i + 1) * ol]);
                    g.widen_act_grad(cout, act, ri, gi, gw);
                    for (co, row) in gw.chunks_exact(n).enumerate() {
                        gb[co] += row.iter().map(|&v| v as f64).sum::<f64>();
                    }
                    if need_w {
                        core.backward_weight(&xd[i * il..(i + 1) * il], gw, xp, col, &mut acc, par);
                    }
                    if let Some(gx) = gx.as_deref_mut() {
                        let j = i - first;
                        core.backward_data(gw, xp, col, &mut gx[j * il..(j + 1) * il], par);
                    }
                })
            }
            let gw = if need_w {
                core.finish_weight(&acc)
            } else {
                acc
            };
            (gw, gb)
        };
        let mut gx = if need_x { zeros(b * il) } else { Vec::new() };
        let parts: Vec<(Vec<f32>, Vec<f64>)> = if need_x {
            gx.par_chunks_mut(per * il)
                .enumerate()
                .map(|(c, gxc)| work(c * per, Some(gxc)))
                .collect()
        } else {
            (0..b.div_ceil(per))
                .into_par_iter()
                .map(|c| work(c * per, None))
                .collect()
        };
        drop((xg, wg, rg, gg));
        reduce_grads(parts, need_w, need_b, w.dims(), cout, gx, need_x, x.dims())
    }
}

/// Sums per-chunk weight and bias gradients in chunk order (deterministic)
/// and wraps everything as tensors.
#[allow(clippy::too_many_arguments)]
fn reduce_grads(
    parts: Vec<(Vec<f32>, Vec<f64>)>,
    need_w: bool,
    need_b: bool,
    wdims: &[usize],
    nb: usize,
    gx: Vec<f32>,
    need_x: bool,
    xdims: &[usize],
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let mut it = parts.into_iter();
    let (mut gw, mut gb) = it
        .next()
        .unwrap_or_else(|| (vec![0.0; wdims.iter().product()], vec![0.0; nb]));
    for (w, b) in it {
        if need_w {
            add_into(&mut gw, &w);
        }
        for (a, v) in gb.iter_mut().zip(b) {
            *a += v;
        }
    }
    let gx = if need_x {
        Some(from_vec(gx, xdims)?)
    } else {
        None
    };
    let gw = if need_w {
        Some(from_vec(gw, wdims)?)
    } else {
        None
    };
    let gb = if need_b {
        Some(from_vec(gb.into_iter().map(|v| v as f32).collect(), &[nb])?)
    } else {
        None
    };
    Ok((gx, gw, gb))
}

/// 2-D convolution (cross-correlation, like `Tensor::conv2d`) with fused
/// bias and activation: `act(conv2d(x, w) + b)`.
///
/// `x` is `[batch, c_in, h, w]`, `w` is `[c_out, c_in, kh, kw]`, `b` is
/// `[c_out]`; the result is `[batch, c_out, (h + 2p - kh) / s + 1, ...]`.
/// Dilation 1, one group. Differentiable in all three arguments.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Activation,
) -> Result<Tensor> {
    let x = check_input(x, "conv2d input")?;
    let w = check_input(w, "conv2d kernel")?;
    let b = bias_or_zeros(b, w.dim(0)?, "conv2d bias")?;
    crate::tape::apply3(
        &x,
        &w,
        &b,
        Conv2dOp {
            stride,
            pad: padding,
            act,
        },
    )
}

/// The same computation as [`conv2d`] with candle's stock ops.
pub fn conv2d_stock(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Activation,
) -> Result<Tensor> {
    let y = x.conv2d(w, padding, stride, 1, 1)?;
    let y = match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
        None => y,
    };
    act.apply_stock(&y)
}

// ------------------------------------------------------- conv_transpose2d --

#[derive(Clone, Copy, Debug)]
struct ConvTranspose2dOp {
    stride: usize,
    pad: usize,
    out_pad: usize,
    act: Activation,
}

impl ConvTranspose2dOp {
    /// The geometry seen from the output: an image of `c_out x oh x ow`
    /// that a conv2d with the same kernel, stride and padding maps back to
    /// the input's `h x w` (the transposed conv is that conv's adjoint).
    fn phase(&self, xd: &[usize], wd: &[usize]) -> Result<Phase> {
        let (&[_, c, h, w], &[cw, cout, kh, kw]) = (xd, wd) else {
            bail!("cae-conv-transpose2d: expected rank-4 input and kernel, got {xd:?} and {wd:?}")
        };
        if c != cw {
            bail!("cae-conv-transpose2d: input has {c} channels, kernel expects {cw}")
        }
        let s = self.stride;
        if s == 0 {
            bail!("cae-conv-transpose2d: stride must be at least 1")
        }
        if self.out_pad >= s {
            bail!(
                "cae-conv-transpose2d: output padding {} must be smaller than the stride {s}",
                self.out_pad
            )
        }
        if h == 0 || w == 0 || kh == 0 || kw == 0 {
            bail!("cae-conv-transpose2d: empty input {xd:?} or kernel {wd:?}")
        }
        let full_h = (h - 1) * s + kh + self.out_pad;
        let full_w = (w - 1) * s + kw + self.out_pad;
        if full_h <= 2 * self.pad || full_w <= 2 * self.pad {
            bail!(
                "cae-conv-transpose2d: padding {} leaves no output",
                self.pad
            )
        }
        Ok(Phase::new(
            cout,
            full_h - 2 * self.pad,
            full_w - 2 * self.pad,
            kh,
            kw,
            s,
            self.pad,
            h,
            w,
        ))
    }
}

impl CustomOp3 for ConvTranspose2dOp {
    fn name(&self) -> &'static str {
        "cae-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, cin, _, _) = dims4(l1, "cae-conv-transpose2d input")?;
        let g = self.phase(l1.dims(), l2.dims())?;
        let cout = g.c;
        if dims1(l3, "cae-conv-transpose2d bias")? != cout {
            bail!("cae-conv-transpose2d: bias length must equal the {cout} output channels")
        }
        let x = cpu_slice(s1, l1, "cae-conv-transpose2d input")?;
        let wt = cpu_slice(s2, l2, "cae-conv-transpose2d kernel")?;
        let bias = cpu_slice(s3, l3, "cae-conv-transpose2d bias")?;
        let (kc, n, ol) = (g.rows(), g.wide(), g.image_len());
        let il = cin * g.positions();
        let hw = g.h * g.w;
        // Every output plane starts at its channel's bias (written once,
        // with no zero-fill before), then takes the scattered products.
        let mut out = par_fill_chunks(b * ol, hw, |k| bias[k % cout]);
        let (chunks, par) = plan(b, kc * cin * n);
        let act = self.act;
        let core = ConvCore::new(g, cin, wt);
        let [lx, lc, _] = core.scratch();
        let image = |xi: &[f32], oi: &mut [f32]| {
            with_scratch([lx, lc, cin * n, 0], |xp, col, xw, _| {
                g.widen(cin, xi, xw);
                core.backward_data(xw, xp, col, oi, par);
                activate(act, oi);
            })
        };
        if b > 0 && ol > 0 {
            if chunks > 1 {
                out.par_chunks_mut(ol)
                    .zip(x.par_chunks(il))
                    .for_each(|(oi, xi)| image(xi, oi));
            } else {
                for (oi, xi) in out.chunks_mut(ol).zip(x.chunks(il)) {
                    image(xi, oi);
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, cout, g.h, g.w))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_w, need_b) = (x.track_op(), w.track_op(), bias.track_op());
        let g = self.phase(x.dims(), w.dims())?;
        let (b, cin) = (x.dim(0)?, x.dim(1)?);
        let cout = g.c;
        let (kc, n, ol) = (g.rows(), g.wide(), g.image_len());
        let il = cin * g.positions();
        let hw = g.h * g.w;
        read!(x, xd, xg, "cae-conv-transpose2d backward input");
        read!(w, wd, wg, "cae-conv-transpose2d backward kernel");
        read!(res, rd, rg, "cae-conv-transpose2d backward result");
        read!(grad, gd, gg, "cae-conv-transpose2d backward gradient");
        let (chunks, par) = plan(b, kc * cin * n);
        let per = chunk_len(b, chunks);
        let act = self.act;
        let core = ConvCore::new(g, cin, wd);
        let [lx, lc, _] = core.scratch();
        let work = |first: usize, mut gx: Option<&mut [f32]>| -> (Vec<f32>, Vec<f64>) {
            let mut acc = if need_w {
                zeros(core.acc_len())
            } else {
                Vec::new()
            };
            let mut gb = vec![0f64; cout];
            for i in first..(first + per).min(b) {
                with_scratch([lx, lc, cin * n, ol], |xp, col, wbuf, gdense| {
                    activation_grad(
                        act,
                        &rd[i * ol..(i + 1) * ol],
                        &gd[i * ol..(i + 1) * ol],
                        gdense,
                    );
                    for (co, plane) in gdense.chunks_exact(hw).enumerate() {
                        gb[co] += plane.iter().map(|&v| v as f64).sum::<f64>();
                    }
                    if let Some(gx) = gx.as_deref_mut() {
                        let j = i - first;
                        let gxi = &mut gx[j * il..(j + 1) * il];
                        core.forward(gdense, xp, col, wbuf, None, Activation::Identity, gxi, par);
                    }
                    if need_w {
                        g.widen(cin, &xd[i * il..(i + 1) * il], wbuf);
                        core.backward_weight(gdense, wbuf, xp, col, &mut acc, par);
                    }
                })
            }
            let gw = if need_w {
                core.finish_weight(&acc)
            } else {
                acc
            };
            (gw, gb)
        };
        let mut gx = if need_x { zeros(b * il) } else { Vec::new() };
        let parts: Vec<(Vec<f32>, Vec<f64>)> = if need_x {
            gx.par_chunks_mut(per * il)
                .enumerate()
                .map(|(c, gxc)| work(c * per, Some(gxc)))
                .collect()
        } else {
            (0..b.div_ceil(per))
                .into_par_iter()
                .map(|c| work(c * per, None))
                .collect()
        };
        drop((xg, wg, rg, gg));
        reduce_grads(parts, need_w, need_b, w.dims(), cout, gx, need_x, x.dims())
    }
}

/// Transposed 2-D convolution (like `Tensor::conv_transpose2d`) with fused
/// bias and activation.
///
/// `x` is `[batch, c_in, h, w]`, `w` is `[c_in, c_out, kh, kw]` (PyTorch's
/// layout), `b` is `[c_out]`; the result is
/// `[batch, c_out, (h - 1) * s - 2p + kh + output_padding, ...]`. Dilation
/// 1; `output_padding < stride`. Differentiable in all three arguments.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Activation,
) -> Result<Tensor> {
    let x = check_input(x, "conv_transpose2d input")?;
    let w = check_input(w, "conv_transpose2d kernel")?;
    let b = bias_or_zeros(b, w.dim(1)?, "conv_transpose2d bias")?;
    crate::tape::apply3(
        &x,
        &w,
        &b,
        ConvTranspose2dOp {
            stride,
            pad: padding,
            out_pad: output_padding,
            act,
        },
    )
}

/// The same computation as [`conv_transpose2d`] with candle's stock ops.
pub fn conv_transpose2d_stock(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Activation,
) -> Result<Tensor> {
    let y = x.conv_transpose2d(w, padding, output_padding, stride, 1)?;
    let y = match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
        None => y,
    };
    act.apply_stock(&y)
}

// ---------------------------------------------------------------- linear --

/// From this many rows on, linear layers compute a column-major result
/// (faster for batches; a single row goes through gemm's matrix-vector path).
const COL_MAJOR_ROWS: usize = 8;

/// A row-major `rows x cols` matrix from its column-major storage.
fn untranspose(t: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = zeros(rows * cols);
    for (j, col) in t.chunks_exact(rows.max(1)).enumerate().take(cols) {
        for (i, v) in col.iter().enumerate() {
            out[i * cols + j] = *v;
        }
    }
    out
}

#[derive(Clone, Copy, Debug)]
struct LinearOp {
    act: Activation,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "cae-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (&[b, fin], &[fout, fin_w]) = (l1.dims(), l2.dims()) else {
            bail!(
                "cae-linear: expected [batch, in] input and [out, in] weight, got {:?} and {:?}",
                l1.dims(),
                l2.dims()
            )
        };
        if fin != fin_w {
            bail!("cae-linear: input has {fin} features, weight expects {fin_w}")
        }
        if dims1(l3, "cae-linear bias")? != fout {
            bail!("cae-linear: bias length must equal the {fout} outputs")
        }
        let x = cpu_slice(s1, l1, "cae-linear input")?;
        let w = cpu_slice(s2, l2, "cae-linear weight")?;
        let bias = cpu_slice(s3, l3, "cae-linear bias")?;
        let par = gemm_par(b * fin * fout);
        let mut out = zeros(b * fout);
        let (rm, tr) = (Strides::row_major, Strides::transposed);
        if b >= COL_MAJOR_ROWS {
            // y^T (a column-major y) is much the faster GEMM orientation
            // for these shapes; the transpose back adds the bias.
            let mut yt = zeros(fout * b);
            matmul(
                b,
                fout,
                fin,
                &mut yt,
                tr(b),
                false,
                x,
                rm(fin),
                w,
                tr(fin),
                par,
            );
            out = untranspose(&yt, b, fout);
        } else {
            // A few rows: gemm's matrix-vector path.
            matmul(
                b,
                fout,
                fin,
                &mut out,
                rm(fout),
                false,
                x,
                rm(fin),
                w,
                tr(fin),
                par,
            );
        }
        for row in out.chunks_exact_mut(fout) {
            for (v, bv) in row.iter_mut().zip(bias) {
                *v += *bv;
            }
        }
        activate(self.act, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((b, fout))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, fin) = x.dims2()?;
        let fout = w.dim(0)?;
        read!(x, xd, xg, "cae-linear backward input");
        read!(w, wd, wg, "cae-linear backward weight");
        read!(res, rd, rg, "cae-linear backward result");
        read!(grad, gd, gg, "cae-linear backward gradient");
        let mut g = zeros(b * fout);
        activation_grad(self.act, rd, gd, &mut g);
        let (rm, tr) = (Strides::row_major, Strides::transposed);
        let gx = if x.track_op() {
            let par = gemm_par(b * fin * fout);
            let gx = if b >= COL_MAJOR_ROWS {
                let mut gxt = zeros(b * fin);
                matmul(
                    b,
                    fin,
                    fout,
                    &mut gxt,
                    tr(b),
                    false,
                    &g,
                    rm(fout),
                    wd,
                    rm(fin),
                    par,
                );
                untranspose(&gxt, b, fin)
            } else {
                let mut gx = zeros(b * fin);
                matmul(
                    b,
                    fin,
                    fout,
                    &mut gx,
                    rm(fin),
                    false,
                    &g,
                    rm(fout),
                    wd,
                    rm(fin),
                    par,
                );
                gx
            };
            Some(from_vec(gx, &[b, fin])?)
        } else {
            None
        };
        let gw = if w.track_op() {
            let mut gw = zeros(fout * fin);
            let par = gemm_par(b * fin * fout);
            matmul(
                fout,
                fin,
                b,
                &mut gw,
                rm(fin),
                false,
                &g,
                tr(fout),
                xd,
                rm(fin),
                par,
            );
            Some(from_vec(gw, &[fout, fin])?)
        } else {
            None
        };
        let gb = if bias.track_op() {
            let mut gb = vec![0f64; fout];
            for row in g.chunks_exact(fout) {
                for (a, v) in gb.iter_mut().zip(row) {
                    *a += *v as f64;
                }
            }
            Some(from_vec(
                gb.into_iter().map(|v| v as f32).collect(),
                &[fout],
            )?)
        } else {
            None
        };
        drop((xg, wg, rg, gg));
        Ok((gx, gw, gb))
    }
}

/// Fully connected layer with fused bias and activation:
/// `act(x w^T + b)` for `x: [batch, in]`, `w: [out, in]`, `b: [out]`.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Activation) -> Result<Tensor> {
    let x = check_input(x, "linear input")?;
    let w = check_input(w, "linear weight")?;
    let b = bias_or_zeros(b, w.dim(0)?, "linear bias")?;
    crate::tape::apply3(&x, &w, &b, LinearOp { act })
}

/// The same computation as [`linear`] with candle's stock ops
/// (`candle_nn::Linear`).
pub fn linear_stock(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Activation) -> Result<Tensor> {
    use candle_core::Module;
    let y = candle_nn::Linear::new(w.clone(), b.cloned()).forward(x)?;
    act.apply_stock(&y)
}

// ------------------------------------------------------------ batch norm --

/// Per-channel statistics of one training batch, as measured by
/// [`batch_norm_train`].
#[derive(Clone, Debug, PartialEq)]
pub struct BatchStats {
    /// Mean per channel.
    pub mean: Vec<f32>,
    /// Biased variance per channel (divided by the element count).
    pub var: Vec<f32>,
    /// Elements per channel (`batch * h * w`).
    pub count: usize,
}

#[derive(Debug)]
enum BnMode {
    /// Normalise with the batch's own statistics, recorded here.
    Train(Arc<Mutex<Option<BatchStats>>>),
    /// Normalise with given statistics (the running ones).
    Eval { mean: Vec<f32>, var: Vec<f32> },
}

#[derive(Debug)]
struct BatchNormOp {
    eps: f64,
    act: Activation,
    mode: BnMode,
}

/// `(channels, elements per channel per sample)` of an `[n, c, ...]` tensor.
fn bn_geometry(dims: &[usize]) -> Result<(usize, usize, usize)> {
    if dims.len() < 2 {
        bail!("cae-batch-norm: expected at least [batch, channels], got {dims:?}")
    }
    Ok((dims[0], dims[1], dims[2..].iter().product()))
}

/// Channels whose sums [`channel_sums`] runs side by side.
const SUM_LANES: usize = 4;

/// For each channel `ch` of two `[n, c, hw]` arrays `a` and `b`, the two
/// f64 sums of `f(ch, a, b)` over the channel's elements, image by image,
/// each image's positions in order: one fixed order per sum, the same
/// whatever the grouping, so the bits do not depend on it. `SUM_LANES`
/// channels are summed side by side, their dependency chains interleaved
/// (one channel at a time waited on each add's latency).
fn channel_sums<F>(n: usize, c: usize, hw: usize, a: &[f32], b: &[f32], f: F) -> Vec<(f64, f64)>
where
    F: Fn(usize, f32, f32) -> (f64, f64) + Sync,
{
    let groups: Vec<Vec<(f64, f64)>> = (0..c.div_ceil(SUM_LANES))
        .into_par_iter()
        .map(|group| {
            let ch0 = group * SUM_LANES;
            let lanes = SUM_LANES.min(c - ch0);
            let mut acc = [(0f64, 0f64); SUM_LANES];
            let row = |i: usize, q: usize| {
                let o = (i * c + ch0 + q) * hw;
                (&a[o..o + hw], &b[o..o + hw])
            };
            if lanes == SUM_LANES {
                for i in 0..n {
                    let rows: [(&[f32], &[f32]); SUM_LANES] = std::array::from_fn(|q| row(i, q));
                    for j in 0..hw {
                        for (q, (ra, rb)) in rows.iter().enumerate() {
                            let (u, v) = f(ch0 + q, ra[j], rb[j]);
                            acc[q].0 += u;
                            acc[q].1 += v;
                        }
                    }
                }
            } else {
                for (q, sum) in acc.iter_mut().enumerate().take(lanes) {
                    for i in 0..n {
                        let (ra, rb) = row(i, q);
                        for (&x, &y) in ra.iter().zip(rb) {
                            let (u, v) = f(ch0 + q, x, y);
                            sum.0 += u;
                            sum.1 += v;
                        }
                    }
                }
            }
            acc[..lanes].to_vec()
        })
        .collect();
    groups.concat()
}

impl BatchNormOp {
    /// Mean and inverse standard deviation per channel (computing and
    /// recording batch statistics in training mode).
    fn stats(
        &self,
        x: Option<&[f32]>,
        n: usize,
        c: usize,
        hw: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let eps = self.eps;
        match &self.mode {
            BnMode::Eval { mean, var } => {
                if mean.len() != c || var.len() != c {
                    bail!(
                        "cae-batch-norm: statistics for {} channels, input has {c}",
                        mean.len()
                    )
                }
                let inv = var
                    .iter()
                    .map(|&v| (1.0 / (v as f64 + eps).sqrt()) as f32)
                    .collect();
                Ok((mean.clone(), inv))
            }
            BnMode::Train(slot) => {
                if let Some(x) = x {
                    let count = n * hw;
                    if count == 0 {
                        bail!("cae-batch-norm: empty batch")
                    }
                    let (mean, var): (Vec<f32>, Vec<f32>) =
                        channel_sums(n, c, hw, x, x, |_, v, _| {
                            (v as f64, (v as f64) * (v as f64))
                        })
                        .into_iter()
                        .map(|(s, s2)| {
                            let m = s / count as f64;
                            ((m as f32), ((s2 / count as f64 - m * m).max(0.0)) as f32)
                        })
                        .unzip();
                    let stats = BatchStats { mean, var, count };
                    let mut guard = slot.lock().map_err(|_| {
                        candle_core::Error::Msg("cae-batch-norm: poisoned lock".into())
                    })?;
                    *guard = Some(stats);
                }
                let guard = slot
                    .lock()
                    .map_err(|_| candle_core::Error::Msg("cae-batch-norm: poisoned lock".into()))?;
                let Some(st) = guard.as_ref() else {
                    bail!("cae-batch-norm: backward before forward")
                };
                let inv = st
                    .var
                    .iter()
                    .map(|&v| (1.0 / (v as f64 + eps).sqrt()) as f32)
                    .collect();
                Ok((st.mean.clone(), inv))
            }
        }
    }
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "cae-batch-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, hw) = bn_geometry(l1.dims())?;
        if dims1(l2, "cae-batch-norm weight")? != c || dims1(l3, "cae-batch-norm bias")? != c {
            bail!("cae-batch-norm: weight and bias must have {c} entries")
        }
        let x = cpu_slice(s1, l1, "cae-batch-norm input")?;
        let gamma = cpu_slice(s2, l2, "cae-batch-norm weight")?;
        let beta = cpu_slice(s3, l3, "cae-batch-norm bias")?;
        let (mean, inv) = self.stats(Some(x), n, c, hw)?;
        let affine: Vec<(f32, f32)> = (0..c)
            .map(|ch| {
                let scale = inv[ch] * gamma[ch];
                (scale, beta[ch] - mean[ch] * scale)
            })
            .collect();
        let out = affine_act(x, hw, &affine, self.act);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, hw) = bn_geometry(x.dims())?;
        let (mean, inv) = self.stats(None, n, c, hw)?;
        read!(x, xd, xg, "cae-batch-norm backward input");
        read!(gamma, gmd, gmg, "cae-batch-norm backward weight");
        read!(res, rd, rg, "cae-batch-norm backward result");
        read!(grad, gd, gg, "cae-batch-norm backward gradient");
        let act = self.act;
        // g' = grad * act'(res); per channel: sum g' and sum g' * xhat.
        let gp = activation_grad_new(act, rd, gd, hw);
        let sums = channel_sums(n, c, hw, &gp, xd, |ch, g, v| {
            (g as f64, g as f64 * ((v - mean[ch]) * inv[ch]) as f64)
        });
        let train = matches!(self.mode, BnMode::Train(_));
        let count = (n * hw) as f64;
        let gx = if x.track_op() && hw > 0 {
            let mut gx = gp;
            gx.par_chunks_mut(hw)
                .zip(xd.par_chunks(hw))
                .enumerate()
                .for_each(|(k, (g, xi))| {
                    let ch = k % c;
                    let scale = gmd[ch] * inv[ch];
                    if train {
                        let mg = (sums[ch].0 / count) as f32;
                        let mgx = (sums[ch].1 / count) as f32;
                        for (g, &v) in g.iter_mut().zip(xi) {
                            let xhat = (v - mean[ch]) * inv[ch];
                            *g = scale * (*g - mg - xhat * mgx);
                        }
                    } else {
                        for g in g.iter_mut() {
                            *g *= scale;
                        }
                    }
                });
            Some(from_vec(gx, x.dims())?)
        } else {
            None
        };
        let gw = if gamma.track_op() {
            Some(from_vec(sums.iter().map(|s| s.1 as f32).collect(), &[c])?)
        } else {
            None
        };
        let gb = if beta.track_op() {
            Some(from_vec(sums.iter().map(|s| s.0 as f32).collect(), &[c])?)
        } else {
            None
        };
        drop((xg, gmg, rg, gg));
        Ok((gx, gw, gb))
    }
}

/// Batch normalisation in training mode over `[batch, channels, ...]` with
/// the batch's own statistics, an affine `weight`/`bias` per channel and a
/// fused activation. Returns the output and the batch statistics (for the
/// caller's running averages). Differentiable in all three tensors.
pub fn batch_norm_train(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    eps: f64,
    act: Activation,
) -> Result<(Tensor, BatchStats)> {
    let x = check_input(x, "batch_norm input")?;
    let weight = check_input(weight, "batch_norm weight")?;
    let bias = check_input(bias, "batch_norm bias")?;
    let slot = Arc::new(Mutex::new(None));
    let y = crate::tape::apply3(
        &x,
        &weight,
        &bias,
        BatchNormOp {
            eps,
            act,
            mode: BnMode::Train(slot.clone()),
        },
    )?;
    let stats = slot
        .lock()
        .map_err(|_| candle_core::Error::Msg("cae-batch-norm: poisoned lock".into()))?
        .clone();
    match stats {
        Some(s) => Ok((y, s)),
        None => bail!("cae-batch-norm: the forward pass recorded no statistics"),
    }
}

/// Batch normalisation in evaluation mode: normalises with the given
/// per-channel `mean` and `var`, then the affine map and the activation.
pub fn batch_norm_eval(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    mean: &[f32],
    var: &[f32],
    eps: f64,
    act: Activation,
) -> Result<Tensor> {
    let x = check_input(x, "batch_norm input")?;
    let weight = check_input(weight, "batch_norm weight")?;
    let bias = check_input(bias, "batch_norm bias")?;
    crate::tape::apply3(
        &x,
        &weight,
        &bias,
        BatchNormOp {
            eps,
            act,
            mode: BnMode::Eval {
                mean: mean.to_vec(),
                var: var.to_vec(),
            },
        },
    )
}

// ------------------------------------------------------------------- mse --

#[derive(Clone, Copy, Debug)]
struct MseOp;

impl CustomOp2 for MseOp {
    fn name(&self) -> &'static str {
        "cae-mse"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.dims() != l2.dims() {
            bail!(
                "cae-mse: prediction {:?} and target {:?} differ in shape",
                l1.dims(),
                l2.dims()
            )
        }
        let a = cpu_slice(s1, l1, "cae-mse prediction")?;
        let b = cpu_slice(s2, l2, "cae-mse target")?;
        if a.is_empty() {
            bail!("cae-mse: empty tensors")
        }
        let sum: f64 = a
            .par_chunks(1 << 14)
            .zip(b.par_chunks(1 << 14))
            .map(|(a, b)| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| {
                        let d = (*x - *y) as f64;
                        d * d
                    })
                    .sum::<f64>()
            })
            .sum();
        Ok((
            CpuStorage::F32(vec![(sum / a.len() as f64) as f32]),
            Shape::from(()),
        ))
    }

    fn bwd(
        &self,
        pred: &Tensor,
        target: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let scale = grad
            .flatten_all()?
            .to_vec1::<f32>()?
            .first()
            .copied()
            .unwrap_or(0.0);
        read!(pred, pd, pg, "cae-mse backward prediction");
        read!(target, td, tg, "cae-mse backward target");
        let k = 2.0 * scale / pd.len().max(1) as f32;
        let mut d = zeros(pd.len());
        d.par_chunks_mut(1 << 14)
            .zip(pd.par_chunks(1 << 14).zip(td.par_chunks(1 << 14)))
            .for_each(|(o, (p, t))| {
                for ((o, p), t) in o.iter_mut().zip(p).zip(t) {
                    *o = k * (p - t);
                }
            });
        drop((pg, tg));
        let gt = if target.track_op() {
            Some(from_vec(d.iter().map(|v| -v).collect(), target.dims())?)
        } else {
            None
        };
        let gp = if pred.track_op() {
            Some(from_vec(d, pred.dims())?)
        } else {
            None
        };
        Ok((gp, gt))
    }
}

/// `x` reshaped to `shape` (candle's `Tensor::reshape`), recorded on a
/// [`crate::tape::Tape`] so that a taped backward pass goes through it.
pub fn reshape<S: candle_core::shape::ShapeWithOneHole>(x: &Tensor, shape: S) -> Result<Tensor> {
    let y = x.reshape(shape)?;
    crate::tape::record_reshape(x, &y);
    Ok(y)
}

/// Mean squared error `mean((pred - target)^2)` as a scalar, summed in f64.
pub fn mse(pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    let p = check_input(pred, "mse prediction")?;
    let t = check_input(target, "mse target")?;
    crate::tape::apply2(&p, &t, MseOp)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `channel_sums` gives the bits of one channel at a time, summed
    /// image by image in order (the loop it replaced), for channel counts
    /// with and without a remainder of `SUM_LANES`.
    #[test]
    fn channel_sums_match_the_one_channel_loop_bit_for_bit() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 7.0
        };
        for (n, c, hw) in [(3, 6, 37), (2, 16, 50), (4, 3, 9), (1, 1, 5), (5, 64, 31)] {
            let a: Vec<f32> = (0..n * c * hw).map(|_| next()).collect();
            let b: Vec<f32> = (0..n * c * hw).map(|_| next()).collect();
            let f =
                |ch: usize, x: f32, y: f32| (x as f64, x as f64 * ((y - 0.3) * ch as f32) as f64);
            let got = channel_sums(n, c, hw, &a, &b, f);
            for (ch, &(u, v)) in got.iter().enumerate() {
                let (mut su, mut sv) = (0f64, 0f64);
                for i in 0..n {
                    let r = (i * c + ch) * hw..(i * c + ch + 1) * hw;
                    for (&x, &y) in a[r.clone()].iter().zip(&b[r]) {
                        let (p, q) = f(ch, x, y);
                        su += p;
                        sv += q;
                    }
                }
                assert_eq!(
                    (u.to_bits(), v.to_bits()),
                    (su.to_bits(), sv.to_bits()),
                    "{n}x{c}x{hw} channel {ch}"
                );
            }
            assert_eq!(got.len(), c);
        }
    }
}
