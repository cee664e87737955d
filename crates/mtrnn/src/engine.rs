//! The batched forward pass and the hand-written adjoint (BPTT) recursion.
//!
//! Notation, for one chunk of `bc` sequences padded to `np` neurons:
//! `X(s)` is the network input at step s (IO part: mixed input; context
//! part: activations), `U(s)`/`Y(s)` the internal states and activations,
//! `a = 1 - 1/tau`, `beta = 1/tau`.
//!
//! Forward, s = 1..=S:  `U(s) = a*U(s-1) + beta*(X(s-1) W^T + b)`,
//! `Y(s) = sigmoid(U(s))`, loss `sum w_k (Y_io(s) - O(s))^2` while s < len.
//!
//! Backward, s = S..=1, with `G(s) = dL/dU(s)` and `D(s) = beta*G(s)`:
//! `gX(s) = D(s+1) W`; `gY(s) = dloss/dY(s) + [r(s) gX_io(s), gX_ctx(s)]`;
//! `G(s) = gY(s) Y(s)(1-Y(s)) + a G(s+1)`. Then `dW = sum_s D(s)^T X(s-1)`
//! (one large GEMM after the loop), `db = sum_s D(s)`, and
//! `dL/dU(0) = a G(1) + gX_ctx(0) Y(0)(1-Y(0))`.

// Kernel-style code: indexed loops over several parallel slices read best.
#![allow(clippy::needless_range_loop)]

use crate::data::{ResolvedMix, Sequence};
use crate::float::Float;
use crate::model::{Generation, Mtrnn};

/// Per-chunk storage of the forward trajectory and backward scratch,
/// reused across epochs.
#[derive(Clone, Debug, Default)]
pub(crate) struct Workspace<T> {
    bc: usize,
    steps: usize,
    /// X(s), s = 0..S-1: `[S][bc][np]`.
    x: Vec<T>,
    /// Y(s), s = 0..=S: `[S+1][bc][np]`.
    y: Vec<T>,
    u_prev: Vec<T>,
    u_cur: Vec<T>,
    /// D(s), s = 1..=S: `[S][bc][np]`.
    delta: Vec<T>,
    gu: Vec<T>,
    gu_next: Vec<T>,
    gx: Vec<T>,
    /// One row of the gradient reaching Y(s), `[np]`.
    g: Vec<T>,
}

impl<T: Float> Workspace<T> {
    pub(crate) fn new() -> Self {
        Self {
            bc: 0,
            steps: 0,
            x: Vec::new(),
            y: Vec::new(),
            u_prev: Vec::new(),
            u_cur: Vec::new(),
            delta: Vec::new(),
            gu: Vec::new(),
            gu_next: Vec::new(),
            gx: Vec::new(),
            g: Vec::new(),
        }
    }

    fn prepare(&mut self, bc: usize, steps: usize, np: usize) {
        self.bc = bc;
        self.steps = steps;
        let row = bc * np;
        resize(&mut self.x, steps * row);
        resize(&mut self.y, (steps + 1) * row);
        resize(&mut self.u_prev, row);
        resize(&mut self.u_cur, row);
        resize(&mut self.gu, row);
        resize(&mut self.gu_next, row);
        resize(&mut self.gx, row);
        resize(&mut self.g, np);
    }
}

fn resize<T: Float>(v: &mut Vec<T>, len: usize) {
    if v.len() != len {
        v.clear();
        v.resize(len, T::ZERO);
    }
}

/// Gradients of one chunk, in the padded layout.
#[derive(Clone, Debug, Default)]
pub(crate) struct ChunkGrads<T> {
    /// `dL/dW[i][j]` at `w[i * np + j]`, i < n.
    pub w: Vec<T>,
    /// `dL/db`, padded.
    pub b: Vec<T>,
    /// `dL/dU(0)` per sequence, `[bc][np]`.
    pub u0: Vec<T>,
    /// `dL/d observed value` (as input and as target), per sequence
    /// `[len][n_io]` (when asked for).
    pub input: Vec<Vec<T>>,
}

/// Stacks full-length u(0) vectors into a padded `[bc][np]` block.
pub(crate) fn stack_u0<T: Float>(model: &Mtrnn<T>, rows: &[Vec<T>]) -> Vec<T> {
    let np = model.dense.np;
    let mut out = vec![T::ZERO; rows.len() * np];
    for (b, r) in rows.iter().enumerate() {
        out[b * np..b * np + r.len()].copy_from_slice(r);
    }
    out
}

/// Runs the chunk forward, storing the trajectory in `ws`. `noise`, when
/// given, is added to the observed part of the input: element
/// `(b, t, k)` at `noise[b][t * n_io + k]`. Returns the weighted sum of
/// squared prediction errors (not normalised).
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward<T: Float>(
    model: &Mtrnn<T>,
    ws: &mut Workspace<T>,
    seqs: &[&Sequence<T>],
    u0: &[T],
    mix: &ResolvedMix<T>,
    noise: Option<&[Vec<T>]>,
    loss_w: Option<&[T]>,
) -> f64 {
    let (n, n_io) = (model.n, model.n_io);
    let np = model.dense.np;
    let bc = seqs.len();
    let max_len = seqs.iter().map(|s| s.len()).max().unwrap_or(1);
    let steps = max_len - 1;
    ws.prepare(bc, steps, np);
    let row = bc * np;

    // t = 0: U(0) = u0, Y(0) = sigmoid(U(0)), X(0) = [O(0) (+noise), Y_ctx(0)].
    ws.u_prev.copy_from_slice(&u0[..row]);
    ws.y[..row].copy_from_slice(&u0[..row]);
    T::sigmoid_inplace(&mut ws.y[..row]);
    if steps > 0 {
        first_inputs(model, ws, seqs, noise);
    }

    let chan64: Vec<Option<Vec<f64>>> = seqs
        .iter()
        .map(|seq| channel_weights(loss_w, seq.channel_weights(), |w| w.to_f64()))
        .collect();
    let mut sse = 0.0f64;
    for s in 1..=steps {
        advance(model, ws, s, bc);
        let r = &mix.at(s)[..n_io];
        for (b, seq) in seqs.iter().enumerate() {
            let yb = &ws.y[s * row + b * np..s * row + (b + 1) * np];
            let valid = s < seq.len();
            if valid {
                let w_s = seq.step_weight(s).to_f64();
                add_error(&mut sse, &yb[..n_io], seq.row(s), chan64[b].as_deref(), w_s);
            }
            if s < steps {
                let xb = &mut ws.x[s * row + b * np..s * row + (b + 1) * np];
                let observed = valid.then(|| {
                    let nz = noise.map(|nz| &nz[b][s * n_io..(s + 1) * n_io]);
                    (seq.row(s), nz)
                });
                next_input(&mut xb[..n], &yb[..n], n_io, r, observed);
            }
        }
        std::mem::swap(&mut ws.u_prev, &mut ws.u_cur);
    }
    sse
}

/// X(0) of every sequence: its first observation (plus noise, when given)
/// and the context outputs Y_ctx(0).
fn first_inputs<T: Float>(
    model: &Mtrnn<T>,
    ws: &mut Workspace<T>,
    seqs: &[&Sequence<T>],
    noise: Option<&[Vec<T>]>,
) {
    let (n, n_io, np) = (model.n, model.n_io, model.dense.np);
    for (b, seq) in seqs.iter().enumerate() {
        let xb = &mut ws.x[b * np..(b + 1) * np];
        let o = seq.row(0);
        xb[..n_io].copy_from_slice(o);
        if let Some(nz) = noise {
            for k in 0..n_io {
                xb[k] += nz[b][k];
            }
        }
        xb[n_io..n].copy_from_slice(&ws.y[b * np + n_io..b * np + n]);
    }
}

/// Step `s` of the state: U(s) = leak(U(s-1), bias + X(s-1) W^T) into
/// `u_cur` (with `u_prev` holding U(s-1)), and Y(s) = sigmoid(U(s)).
fn advance<T: Float>(model: &Mtrnn<T>, ws: &mut Workspace<T>, s: usize, bc: usize) {
    let (n, d) = (model.n, &model.dense);
    let np = d.np;
    let row = bc * np;
    let (x_prev, _) = ws.x[(s - 1) * row..].split_at(row);
    for b in 0..bc {
        ws.u_cur[b * np..(b + 1) * np].copy_from_slice(&d.bias);
    }
    T::gemm_acc(bc, np, n, x_prev, np, 1, &d.wt, np, &mut ws.u_cur, np);
    for b in 0..bc {
        let (up, uc) = (
            &ws.u_prev[b * np..(b + 1) * np],
            &mut ws.u_cur[b * np..(b + 1) * np],
        );
        T::leak_row(&d.a, up, &d.beta, uc);
    }
    T::sigmoid_into(&ws.u_cur, &mut ws.y[s * row..(s + 1) * row]);
}

/// The loss weight of each IO channel of one sequence, in `U`: the
/// group's weight (`loss_w`) times the sequence's own (`seq_w`), each 1
/// where absent (`None` when both are absent). The loss at step `s`
/// weighs channel `k` by this times the step's weight, in that order.
fn channel_weights<T: Float, U: Copy + std::ops::Mul<Output = U>>(
    loss_w: Option<&[T]>,
    seq_w: Option<&[T]>,
    cast: impl Fn(T) -> U,
) -> Option<Vec<U>> {
    match (loss_w, seq_w) {
        (None, None) => None,
        (Some(w), None) | (None, Some(w)) => Some(w.iter().map(|&v| cast(v)).collect()),
        (Some(l), Some(c)) => Some(l.iter().zip(c).map(|(&a, &b)| cast(a) * cast(b)).collect()),
    }
}

/// Adds the weighted squared error of the IO outputs `y` against the
/// observation `o` to `sse`, channel by channel in order: channel `k`
/// weighs `chan[k] * w_s` ([`channel_weights`] and the step's weight;
/// `w_s` alone without channel weights).
fn add_error<T: Float>(sse: &mut f64, y: &[T], o: &[T], chan: Option<&[f64]>, w_s: f64) {
    match chan {
        Some(c) => {
            for ((&yk, &ok), &ck) in y.iter().zip(o).zip(c) {
                let e = (yk - ok).to_f64();
                *sse += ck * w_s * e * e;
            }
        }
        None => {
            for (&yk, &ok) in y.iter().zip(o) {
                let e = (yk - ok).to_f64();
                *sse += w_s * e * e;
            }
        }
    }
}

/// The next input `x` (its first `n` values) from the outputs `y`: on the
/// IO part `r y + (1 - r) o`, `o` the observation (plus its noise) where
/// the sequence has one (`observed`), else the output itself; the context
/// part as output.
fn next_input<T: Float>(
    x: &mut [T],
    y: &[T],
    n_io: usize,
    r: &[T],
    observed: Option<(&[T], Option<&[T]>)>,
) {
    let (xo, yo) = (&mut x[..n_io], &y[..n_io]);
    match observed {
        Some((o, Some(nz))) => {
            for k in 0..n_io {
                let obs = o[k] + nz[k];
                xo[k] = r[k] * yo[k] + (T::ONE - r[k]) * obs;
            }
        }
        Some((o, None)) => {
            for k in 0..n_io {
                xo[k] = r[k] * yo[k] + (T::ONE - r[k]) * o[k];
            }
        }
        None => xo.copy_from_slice(yo),
    }
    x[n_io..].copy_from_slice(&y[n_io..]);
}

/// The adjoint recursion over a trajectory stored by [`forward`] with the
/// same arguments. Gradients are of `scale * sum w_k (y - o)^2`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward<T: Float>(
    model: &Mtrnn<T>,
    ws: &mut Workspace<T>,
    seqs: &[&Sequence<T>],
    mix: &ResolvedMix<T>,
    loss_w: Option<&[T]>,
    scale: T,
    grads: &mut ChunkGrads<T>,
    want_input: bool,
) {
    let (n, n_io) = (model.n, model.n_io);
    let d = &model.dense;
    let np = d.np;
    let (bc, steps) = (ws.bc, ws.steps);
    let row = bc * np;
    reset_grads(grads, n * np, np, row);
    if want_input {
        grads.input = seqs.iter().map(|s| vec![T::ZERO; s.len() * n_io]).collect();
    }
    resize(&mut ws.delta, steps * row);
    ws.gu_next.iter_mut().for_each(|v| *v = T::ZERO);
    let chan: Vec<Option<Vec<T>>> = seqs
        .iter()
        .map(|seq| channel_weights(loss_w, seq.channel_weights(), |w| w))
        .collect();
    let two_scale = scale + scale;

    for s in (1..=steps).rev() {
        let has_next = s < steps;
        if has_next {
            ws.gx.iter_mut().for_each(|v| *v = T::ZERO);
            let dnext = &ws.delta[s * row..(s + 1) * row];
            T::gemm_acc(bc, np, n, dnext, np, 1, &d.w, np, &mut ws.gx, np);
        }
        let r = mix.at(s);
        for (b, seq) in seqs.iter().enumerate() {
            let yb = &ws.y[s * row + b * np..s * row + (b + 1) * np];
            let gxb = has_next.then(|| &ws.gx[b * np..(b + 1) * np]);
            let g = &mut ws.g[..np];
            let target = (s < seq.len()).then(|| (seq.row(s), seq.step_weight(s)));
            let input = match (grads.input.get_mut(b), target) {
                (Some(v), Some(_)) => Some(&mut v[s * n_io..(s + 1) * n_io]),
                _ => None,
            };
            let loss = Loss {
                chan: chan[b].as_deref(),
                two_scale,
            };
            output_grad(g, yb, gxb, target, r, &loss, input, (n_io, n));
            let db = &mut ws.delta[(s - 1) * row + b * np..(s - 1) * row + (b + 1) * np];
            T::adjoint_row(
                g,
                yb,
                &d.a,
                &ws.gu_next[b * np..(b + 1) * np],
                &d.beta,
                &mut ws.gu[b * np..(b + 1) * np],
                db,
            );
        }
        std::mem::swap(&mut ws.gu, &mut ws.gu_next);
    }
    initial_state_grads(model, ws, grads, want_input);
    weight_grads(model, ws, grads);
}

/// One sequence's loss: its channel weights ([`channel_weights`]; `None`:
/// all 1) and twice the loss's scale.
struct Loss<'a, T> {
    chan: Option<&'a [T]>,
    two_scale: T,
}

/// Sizes the gradient buffers and zeroes the weights' and biases'.
fn reset_grads<T: Float>(grads: &mut ChunkGrads<T>, n_w: usize, np: usize, row: usize) {
    resize(&mut grads.w, n_w);
    resize(&mut grads.b, np);
    resize(&mut grads.u0, row);
    grads.w.iter_mut().for_each(|v| *v = T::ZERO);
    grads.b.iter_mut().for_each(|v| *v = T::ZERO);
    grads.input.clear();
}

/// The gradient `g` reaching one sequence's `y(s)`, unit by unit: the loss
/// term while `s` is within the sequence (`target`: the observation `o(s)`
/// and the step's weight), plus what `x(s)` passes back from the next step
/// (`gxb`, `None` at the last step), the IO units' a share `r` of it (the
/// rest went to the observed input). With `input` (given only while `s` is
/// within the sequence), the observed value's gradient at `s` (as target
/// and as input) is written there too. Each loop runs over whole slices
/// with no branch inside, so that it vectorises; every element is the
/// expression it always was (`2 scale (c w_s) (y - o) + r gx`, rounded in
/// that order).
#[allow(clippy::too_many_arguments)]
#[inline]
fn output_grad<T: Float>(
    g: &mut [T],
    yb: &[T],
    gxb: Option<&[T]>,
    target: Option<(&[T], T)>,
    r: &[T],
    loss: &Loss<'_, T>,
    input: Option<&mut [T]>,
    (n_io, n): (usize, usize),
) {
    let (gi, rest) = g.split_at_mut(n_io);
    let (gc, pad) = rest.split_at_mut(n - n_io);
    let (y, r, ts) = (&yb[..n_io], &r[..n_io], loss.two_scale);
    // The loss term, into `gi`.
    match (target, loss.chan) {
        (Some((o, w_s)), Some(c)) => {
            for (((gk, &yk), &ok), &ck) in gi.iter_mut().zip(y).zip(o).zip(c) {
                *gk = ts * (ck * w_s) * (yk - ok);
            }
        }
        (Some((o, w_s)), None) => {
            for ((gk, &yk), &ok) in gi.iter_mut().zip(y).zip(o) {
                *gk = ts * w_s * (yk - ok);
            }
        }
        (None, _) => gi.fill(T::ZERO),
    }
    if let Some(input) = input {
        // o(s) is both the target at s and (a share 1-r of) the input at s.
        match gxb {
            Some(gx) => {
                for (((ik, &gl), &rk), &xk) in input.iter_mut().zip(&*gi).zip(r).zip(gx) {
                    *ik = (T::ONE - rk) * xk - gl;
                }
            }
            None => {
                for (ik, &gl) in input.iter_mut().zip(&*gi) {
                    *ik = T::ZERO - gl;
                }
            }
        }
    }
    match gxb {
        Some(gx) => {
            for ((gk, &rk), &xk) in gi.iter_mut().zip(r).zip(gx) {
                *gk += rk * xk;
            }
            gc.copy_from_slice(&gx[n_io..n]);
        }
        None => gc.fill(T::ZERO),
    }
    pad.fill(T::ZERO);
}

/// `dL/dU(0)` (through the leak and, for the context units, through X(0))
/// and, when asked for, the observed inputs' gradient at t = 0.
fn initial_state_grads<T: Float>(
    model: &Mtrnn<T>,
    ws: &mut Workspace<T>,
    grads: &mut ChunkGrads<T>,
    want_input: bool,
) {
    let (n, n_io) = (model.n, model.n_io);
    let d = &model.dense;
    let np = d.np;
    let (bc, row) = (ws.bc, ws.bc * np);
    ws.gx.iter_mut().for_each(|v| *v = T::ZERO);
    if ws.steps > 0 {
        T::gemm_acc(bc, np, n, &ws.delta[..row], np, 1, &d.w, np, &mut ws.gx, np);
    }
    for b in 0..bc {
        let y0 = &ws.y[b * np..(b + 1) * np];
        for k in 0..np {
            let mut g = d.a[k] * ws.gu_next[b * np + k];
            if (n_io..n).contains(&k) {
                g += ws.gx[b * np + k] * y0[k] * (T::ONE - y0[k]);
            }
            grads.u0[b * np + k] = g;
        }
        if want_input {
            for k in 0..n_io {
                grads.input[b][k] = ws.gx[b * np + k];
            }
        }
    }
}

/// `dW = sum_s D(s)^T X(s-1)`: one GEMM with `k = S * bc`; `db`: the
/// column sums of D.
fn weight_grads<T: Float>(model: &Mtrnn<T>, ws: &Workspace<T>, grads: &mut ChunkGrads<T>) {
    if ws.steps == 0 {
        return;
    }
    let (n, np) = (model.n, model.dense.np);
    let rows = ws.steps * ws.bc;
    T::gemm_acc(n, np, rows, &ws.delta, 1, np, &ws.x, np, &mut grads.w, np);
    for p in 0..rows {
        let dp = &ws.delta[p * np..(p + 1) * np];
        for (g, &v) in grads.b.iter_mut().zip(dp) {
            *g += v;
        }
    }
}

/// Copies a stored trajectory out as per-sequence [`Generation`]s.
pub(crate) fn extract_generations<T: Float>(
    model: &Mtrnn<T>,
    ws: &Workspace<T>,
    seqs: &[&Sequence<T>],
) -> Vec<Generation<T>> {
    let (n, n_io, np) = (model.n, model.n_io, model.dense.np);
    let row = ws.bc * np;
    seqs.iter()
        .enumerate()
        .map(|(b, seq)| {
            let len = seq.len();
            let mut activations = Vec::with_capacity(len * n);
            let mut predictions = Vec::with_capacity((len - 1) * n_io);
            for t in 0..len {
                let yb = &ws.y[t * row + b * np..t * row + b * np + n];
                activations.extend_from_slice(yb);
                if t > 0 {
                    predictions.extend_from_slice(&yb[..n_io]);
                }
            }
            Generation {
                predictions,
                activations,
                len,
                n,
                n_io,
                layout: model.layout.clone(),
            }
        })
        .collect()
}
