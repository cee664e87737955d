//! Adam with a fused, in-place update, behind candle-nn's `Optimizer` trait.
//!
//! `candle_nn::AdamW` (with `weight_decay: 0`) computes the same update with
//! about ten tensor ops per variable, each allocating a new tensor; for the
//! 6.3 million parameters of Table II that is a noticeable share of a
//! training step. This one makes one pass over parameter, gradient and the
//! two moment buffers, in place, and can save and restore its state.

use std::cell::RefCell;

use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, InplaceOp2, Layout, Var};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Adam hyper-parameters (PyTorch's defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// The optimiser's state: the step count and both moment buffers per
/// variable (in the order the variables were given).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamState {
    /// Steps taken.
    pub step: u64,
    /// First moments.
    pub m: Vec<Vec<f32>>,
    /// Second moments.
    pub v: Vec<Vec<f32>>,
}

/// Adam (Kingma & Ba), the PyTorch formulation without weight decay:
/// `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
/// `p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.
#[derive(Debug)]
pub struct Adam {
    vars: Vec<Var>,
    state: AdamState,
    config: AdamConfig,
}

struct Update<'a> {
    m: RefCell<&'a mut [f32]>,
    v: RefCell<&'a mut [f32]>,
    b1: f32,
    b2: f32,
    step_size: f32,
    inv_sqrt_bc2: f32,
    eps: f32,
}

impl InplaceOp2 for Update<'_> {
    fn name(&self) -> &'static str {
        "cae-adam"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<()> {
        let (Some((a1, e1)), Some((a2, e2))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            bail!("cae-adam: parameter and gradient must be contiguous")
        };
        let (CpuStorage::F32(p), CpuStorage::F32(g)) = (s1, s2) else {
            bail!("cae-adam: parameter and gradient must be f32")
        };
        let p = &mut p[a1..e1];
        let g = &g[a2..e2];
        let mut m = self.m.borrow_mut();
        let mut v = self.v.borrow_mut();
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            bail!("cae-adam: parameter, gradient and moments differ in length")
        }
        let (b1, b2, ss, ib, eps) = (
            self.b1,
            self.b2,
            self.step_size,
            self.inv_sqrt_bc2,
            self.eps,
        );
        const CHUNK: usize = 1 << 15;
        p.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(m.par_chunks_mut(CHUNK).zip(v.par_chunks_mut(CHUNK)))
            .for_each(|((p, g), (m, v))| {
                for i in 0..p.len() {
                    let gi = g[i];
                    let mi = b1 * m[i] + (1.0 - b1) * gi;
                    let vi = b2 * v[i] + (1.0 - b2) * gi * gi;
                    m[i] = mi;
                    v[i] = vi;
                    p[i] -= ss * mi / (vi.sqrt() * ib + eps);
                }
            });
        Ok(())
    }
}

impl Adam {
    /// Steps taken so far.
    pub fn steps(&self) -> u64 {
        self.state.step
    }

    /// The variables, in order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// The current state (for checkpoints).
    pub fn state(&self) -> &AdamState {
        &self.state
    }

    /// Replaces the state (from a checkpoint); lengths must match the variables.
    pub fn set_state(&mut self, state: AdamState) -> crate::Result<()> {
        if state.m.len() != self.vars.len() || state.v.len() != self.vars.len() {
            return Err(crate::Error::BadInput(format!(
                "optimiser state for {} variables, optimiser has {}",
                state.m.len(),
                self.vars.len()
            )));
        }
        for (i, var) in self.vars.iter().enumerate() {
            let n = var.elem_count();
            if state.m[i].len() != n || state.v[i].len() != n {
                return Err(crate::Error::BadInput(format!(
                    "optimiser state for variable {i} has {} values, the variable {n}",
                    state.m[i].len()
                )));
            }
        }
        self.state = state;
        Ok(())
    }
}

impl candle_nn::Optimizer for Adam {
    type Config = AdamConfig;

    fn new(vars: Vec<Var>, config: AdamConfig) -> candle_core::Result<Self> {
        let vars: Vec<Var> = vars
            .into_iter()
            .filter(|v| v.dtype() == candle_core::DType::F32)
            .collect();
        let m = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        let v = vars.iter().map(|v| vec![0f32; v.elem_count()]).collect();
        Ok(Adam {
            vars,
            state: AdamState { step: 0, m, v },
            config,
        })
    }

    fn step(&mut self, grads: &GradStore) -> candle_core::Result<()> {
        self.state.step += 1;
        let t = self.state.step as f64;
        let c = &self.config;
        let bc1 = 1.0 - c.beta1.powf(t);
        let bc2 = 1.0 - c.beta2.powf(t);
        for (i, var) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let g = g.contiguous()?;
            let op = Update {
                m: RefCell::new(&mut self.state.m[i]),
                v: RefCell::new(&mut self.state.v[i]),
                b1: c.beta1 as f32,
                b2: c.beta2 as f32,
                step_size: (c.lr / bc1) as f32,
                inv_sqrt_bc2: (1.0 / bc2.sqrt()) as f32,
                eps: c.eps as f32,
            };
            var.as_tensor().inplace_op2(&g, &op)?;
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }
}
