//! The reference oracle: the same MTRNN forward pass written with candle
//! tensors, differentiated by candle's autograd. The hand-written BPTT is
//! checked against it (tests) and timed against it (benchmark).

#![allow(dead_code)]

use candle_core::{DType, Device, Tensor, Var};
use mtrnn::{MixSchedule, Mtrnn, Sequence};

/// Gradients from candle, in the crate's model layout.
pub struct OracleGrads {
    pub loss: f64,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
    pub init_u: Vec<f32>,
}

/// Candle parameters of a model.
pub struct OracleParams {
    pub w: Var,
    pub b: Var,
    pub u0: Var,
    pub mask: Tensor,
    pub a: Tensor,
    pub beta: Tensor,
    pub init_mask: Tensor,
    pub n: usize,
    pub n_io: usize,
}

impl OracleParams {
    pub fn new(model: &Mtrnn<f32>) -> candle_core::Result<Self> {
        let dev = Device::Cpu;
        let n = model.neurons();
        let rows = model.config().init_rows();
        let mask: Vec<f32> = model.mask().iter().map(|&m| m as u8 as f32).collect();
        let a: Vec<f32> = model.taus().iter().map(|t| 1.0 - 1.0 / t).collect();
        let beta: Vec<f32> = model.taus().iter().map(|t| 1.0 / t).collect();
        let im: Vec<f32> = model
            .learnable_init_mask()
            .iter()
            .map(|&m| m as u8 as f32)
            .collect();
        Ok(Self {
            w: Var::from_tensor(&Tensor::from_slice(model.weights(), (n, n), &dev)?)?,
            b: Var::from_tensor(&Tensor::from_slice(model.bias(), n, &dev)?)?,
            u0: Var::from_tensor(&Tensor::from_slice(
                model.initial_states(),
                (rows, n),
                &dev,
            )?)?,
            mask: Tensor::from_slice(&mask, (n, n), &dev)?,
            a: Tensor::from_slice(&a, (1, n), &dev)?,
            beta: Tensor::from_slice(&beta, (1, n), &dev)?,
            init_mask: Tensor::from_slice(&im, (1, n), &dev)?,
            n,
            n_io: model.io_size(),
        })
    }

    /// The loss (weighted MSE, the trainer's definition) as a candle graph.
    /// Sequence `i` uses initial-state row `init_rows[i]`.
    pub fn loss(
        &self,
        model: &Mtrnn<f32>,
        data: &[Sequence<f32>],
        init_rows: &[u32],
        mix: &MixSchedule,
    ) -> candle_core::Result<Tensor> {
        let dev = Device::Cpu;
        let (n, n_io) = (self.n, self.n_io);
        let bsz = data.len();
        let tmax = data.iter().map(|s| s.len()).max().unwrap();
        let resolved = mix.resolve::<f32>(model.config()).unwrap();
        // Observations padded to tmax, and the loss mask.
        let mut obs = vec![0f32; tmax * bsz * n_io];
        let mut valid = vec![0f32; tmax * bsz];
        for (b, s) in data.iter().enumerate() {
            for t in 0..s.len() {
                obs[(t * bsz + b) * n_io..(t * bsz + b + 1) * n_io].copy_from_slice(s.row(t));
                valid[t * bsz + b] = 1.0;
            }
        }
        let obs = Tensor::from_slice(&obs, (tmax, bsz, n_io), &dev)?;
        let valid = Tensor::from_slice(&valid, (tmax, bsz, 1), &dev)?;
        let count: usize = data.iter().map(|s| (s.len() - 1) * n_io).sum();
        let w_eff = self.w.as_tensor().mul(&self.mask)?;
        let wt = w_eff.t()?;
        let idx = Tensor::from_slice(init_rows, bsz, &dev)?;
        // Non-learnable entries are constants: mask the gradient path.
        let u0v = self.u0.as_tensor().index_select(&idx, 0)?;
        let u0c = u0v.detach();
        let mut u = (u0v.broadcast_mul(&self.init_mask)?
            + u0c.broadcast_mul(&(self.init_mask.ones_like()? - &self.init_mask)?)?)?;
        let sig = |x: &Tensor| -> candle_core::Result<Tensor> { (x.neg()?.exp()? + 1.0)?.recip() };
        let mut y = sig(&u)?;
        let o0 = obs.get(0)?;
        let mut x = Tensor::cat(&[o0, y.narrow(1, n_io, n - n_io)?], 1)?;
        let mut sse = Tensor::zeros((), DType::F32, &dev)?;
        for s in 1..tmax {
            let pre = x.matmul(&wt)?.broadcast_add(self.b.as_tensor())?;
            u = (u.broadcast_mul(&self.a)? + pre.broadcast_mul(&self.beta)?)?;
            y = sig(&u)?;
            let yio = y.narrow(1, 0, n_io)?;
            let os = obs.get(s)?;
            let m = valid.get(s)?;
            let e = (yio.clone() - &os)?.broadcast_mul(&m)?;
            sse = (sse + e.sqr()?.sum_all()?)?;
            let r = Tensor::from_slice(resolved.at(s), (1, n_io), &dev)?;
            let one_minus_r = (r.ones_like()? - &r)?;
            let xio = (yio.broadcast_mul(&r)? + os.broadcast_mul(&one_minus_r)?)?;
            // Beyond a sequence's end its input is closed loop (no gradient flows there).
            let xio = (xio.broadcast_mul(&m)? + yio.broadcast_mul(&(m.ones_like()? - &m)?)?)?;
            x = Tensor::cat(&[xio, y.narrow(1, n_io, n - n_io)?], 1)?;
        }
        sse / count as f64
    }

    /// Loss and gradients of `loss`.
    pub fn grads(
        &self,
        model: &Mtrnn<f32>,
        data: &[Sequence<f32>],
        init_rows: &[u32],
        mix: &MixSchedule,
    ) -> candle_core::Result<OracleGrads> {
        let loss = self.loss(model, data, init_rows, mix)?;
        let g = loss.backward()?;
        let get = |v: &Var| -> candle_core::Result<Vec<f32>> {
            match g.get(v.as_tensor()) {
                Some(t) => t.flatten_all()?.to_vec1::<f32>(),
                None => Ok(vec![0.0; v.as_tensor().elem_count()]),
            }
        };
        Ok(OracleGrads {
            loss: loss.to_scalar::<f32>()? as f64,
            weights: get(&self.w)?
                .iter()
                .zip(model.mask())
                .map(|(g, &m)| if m { *g } else { 0.0 })
                .collect(),
            bias: get(&self.b)?,
            init_u: get(&self.u0)?,
        })
    }

    /// One full-batch training epoch on candle: forward, autograd backward
    /// and one Adam step (tensor ops), as the benchmark's reference.
    pub fn adam_epoch(
        &self,
        model: &Mtrnn<f32>,
        data: &[Sequence<f32>],
        init_rows: &[u32],
        mix: &MixSchedule,
        state: &mut AdamState,
    ) -> candle_core::Result<f64> {
        let loss = self.loss(model, data, init_rows, mix)?;
        let grads = loss.backward()?;
        state.t += 1;
        let (b1, b2, lr, eps) = (0.9f64, 0.999f64, 1e-3f64, 1e-8f64);
        let c1 = 1.0 / (1.0 - b1.powi(state.t));
        let c2 = 1.0 / (1.0 - b2.powi(state.t));
        for (k, var) in [&self.w, &self.b, &self.u0].into_iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            if state.m.len() <= k {
                state.m.push(g.zeros_like()?);
                state.v.push(g.zeros_like()?);
            }
            state.m[k] = ((&state.m[k] * b1)? + (g * (1.0 - b1))?)?;
            state.v[k] = ((&state.v[k] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let step = ((&state.m[k] * c1)? / ((&state.v[k] * c2)?.sqrt()? + eps)?)?;
            var.set(&(var.as_tensor() - (step * lr)?)?)?;
        }
        loss.to_scalar::<f32>().map(|l| l as f64)
    }
}

/// Adam moments for [`OracleParams::adam_epoch`].
#[derive(Default)]
pub struct AdamState {
    pub t: i32,
    pub m: Vec<Tensor>,
    pub v: Vec<Tensor>,
}
