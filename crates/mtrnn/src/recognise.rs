//! Recognition: fitting the initial context state to an observed prefix by
//! BPTT with the weights frozen.

use crate::data::{MixSchedule, Sequence};
use crate::engine::{self, ChunkGrads, Workspace};
use crate::error::{MtrnnError, Result};
use crate::float::Float;
use crate::model::{InitialState, Mtrnn};

/// Settings for [`recognise`].
#[derive(Clone, Debug, PartialEq)]
pub struct RecognitionConfig {
    /// Adam iterations.
    pub iterations: usize,
    /// Adam learning rate on u(0).
    pub lr: f64,
    /// Groups whose initial state is fitted; empty means the model's
    /// learnable groups.
    pub groups: Vec<String>,
    /// Input mix over the prefix (teacher forcing by default).
    pub mix: MixSchedule,
    /// Stop when the loss changes by less than this between iterations.
    pub tolerance: f64,
}

impl Default for RecognitionConfig {
    fn default() -> Self {
        Self {
            iterations: 300,
            lr: 0.05,
            groups: Vec::new(),
            mix: MixSchedule::teacher_forcing(),
            tolerance: 1e-10,
        }
    }
}

/// The result of [`recognise`].
#[derive(Clone, Debug, PartialEq)]
pub struct Recognition<T> {
    /// The fitted internal state u(0) for all neurons; use it as
    /// `InitialState::Custom(u0)`.
    pub u0: Vec<T>,
    /// Prediction MSE over the prefix before fitting (from the mean state).
    pub initial_loss: f64,
    /// Prediction MSE over the prefix after fitting.
    pub loss: f64,
    /// Iterations run.
    pub iterations: usize,
}

/// Fits the initial state of the chosen groups so that the network, run
/// over `prefix` with the weights frozen, predicts it best. Starts from the
/// mean learned initial state.
pub fn recognise<T: Float>(
    model: &Mtrnn<T>,
    prefix: &Sequence<T>,
    cfg: &RecognitionConfig,
) -> Result<Recognition<T>> {
    if prefix.width() != model.io_size() || prefix.len() < 2 {
        return Err(MtrnnError::Shape {
            what: "recognition prefix".into(),
            expected: format!("at least 2 steps of {} channels", model.io_size()),
            got: format!("{} steps of {} channels", prefix.len(), prefix.width()),
        });
    }
    let n = model.neurons();
    let mut fit = vec![false; n];
    if cfg.groups.is_empty() {
        fit.copy_from_slice(model.learnable_init_mask());
    } else {
        for g in &cfg.groups {
            let r = model.config().group_range(g)?;
            if r.start < model.io_size() {
                return Err(MtrnnError::Invalid(format!(
                    "cannot recognise the initial state of the IO group `{g}`"
                )));
            }
            fit[r].iter_mut().for_each(|f| *f = true);
        }
    }
    let mix = cfg.mix.resolve::<T>(model.config())?;
    let mut u0 = model.initial_u(&InitialState::Mean)?;
    let scale = T::from_f64(1.0 / ((prefix.len() - 1) * model.io_size()) as f64);
    let seqs = [prefix];
    let mut ws = Workspace::new();
    let mut grads = ChunkGrads::default();
    let (mut m, mut v) = (vec![0.0f64; n], vec![0.0f64; n]);
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    let count = ((prefix.len() - 1) * model.io_size()) as f64;
    let mut initial_loss = f64::NAN;
    let mut loss = f64::NAN;
    let mut iterations = 0;
    for it in 0..=cfg.iterations {
        let stacked = engine::stack_u0(model, std::slice::from_ref(&u0));
        let sse = engine::forward(model, &mut ws, &seqs, &stacked, &mix, None, None);
        let new_loss = sse / count;
        if it == 0 {
            initial_loss = new_loss;
        }
        let converged = (loss - new_loss).abs() < cfg.tolerance;
        loss = new_loss;
        if it == cfg.iterations || converged {
            break;
        }
        engine::backward(model, &mut ws, &seqs, &mix, None, scale, &mut grads, false);
        iterations = it + 1;
        let t = iterations as i32;
        for k in 0..n {
            if !fit[k] {
                continue;
            }
            let g = grads.u0[k].to_f64();
            m[k] = b1 * m[k] + (1.0 - b1) * g;
            v[k] = b2 * v[k] + (1.0 - b2) * g * g;
            let mh = m[k] / (1.0 - b1.powi(t));
            let vh = v[k] / (1.0 - b2.powi(t));
            u0[k] -= T::from_f64(cfg.lr * mh / (vh.sqrt() + eps));
        }
    }
    Ok(Recognition {
        u0,
        initial_loss,
        loss,
        iterations,
    })
}
