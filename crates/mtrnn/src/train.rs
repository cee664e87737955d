//! The BPTT trainer: mini-batches, Adam or SGD, clipping, noise, per-group
//! loss weights, early stopping, checkpoints that resume exactly, a
//! progress bar and a CSV loss log.
//!
//! # Speed choices
//! - Each mini-batch is split into `chunks` contiguous parts that run on
//!   their own threads; every step of a part is one small GEMM
//!   (`chunk x N` times `N x N`) forward and one backward. The parts share
//!   nothing until their gradients are summed, in chunk order, so results do
//!   not depend on the thread count.
//! - The weight gradient is not accumulated step by step: the backward
//!   stores every step's deltas and one large GEMM `D^T X` per part forms it
//!   at the end.
//! - Noise is drawn per (seed, epoch, sequence), so it too is independent of
//!   batching and threads, and a resumed run draws the same noise.

use std::fs::OpenOptions;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::config::InitMode;
use crate::data::{MixSchedule, ResolvedMix, Sequence};
use crate::engine::{self, ChunkGrads, Workspace};
use crate::error::{MtrnnError, Result};
use crate::float::Float;
use crate::io::{read_bytes, write_tensors, Loaded, OutTensor};
use crate::model::{InitialState, Mtrnn};

/// The optimizer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Optimizer {
    /// Adam (Kingma and Ba) with bias correction and no weight decay.
    Adam {
        /// Learning rate.
        lr: f64,
        /// First-moment decay.
        beta1: f64,
        /// Second-moment decay.
        beta2: f64,
        /// Denominator epsilon.
        eps: f64,
    },
    /// Plain stochastic gradient descent with optional momentum.
    Sgd {
        /// Learning rate.
        lr: f64,
        /// Momentum (0 for none).
        momentum: f64,
    },
}

impl Optimizer {
    /// Adam with the usual betas (0.9, 0.999) and eps 1e-8.
    pub fn adam(lr: f64) -> Self {
        Self::Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// SGD without momentum.
    pub fn sgd(lr: f64) -> Self {
        Self::Sgd { lr, momentum: 0.0 }
    }
}

/// Early stopping on the monitored loss (validation loss when a validation
/// set is given, training loss otherwise).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EarlyStopping {
    /// Epochs without an improvement larger than `min_delta` before
    /// training stops.
    pub patience: usize,
    /// The smallest decrease that counts as an improvement.
    pub min_delta: f64,
}

/// How the learning rate changes over the epochs: the optimizer's rate
/// times [`LrSchedule::factor`] (as PyTorch's `lr_scheduler`, per epoch).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// The rate throughout.
    #[default]
    Constant,
    /// The rate until the fraction `start` of the epochs, then half a
    /// cosine down to `min_factor` times the rate at the last epoch (a
    /// "warmup-stable-decay" tail without the warmup): the early epochs
    /// are those of a constant rate, and the end settles into a minimum
    /// instead of hovering at the step size's noise floor.
    CosineTail {
        /// Where the decay begins, as a fraction of the epochs, in [0, 1].
        start: f64,
        /// The last epoch's factor, in [0, 1].
        min_factor: f64,
    },
}

impl LrSchedule {
    /// Whether this is [`LrSchedule::Constant`].
    pub fn is_constant(&self) -> bool {
        matches!(self, LrSchedule::Constant)
    }

    /// The factor on the learning rate in `epoch` (from 0) of `epochs`.
    ///
    /// ```
    /// use mtrnn::LrSchedule;
    /// let s = LrSchedule::CosineTail { start: 0.5, min_factor: 0.1 };
    /// assert_eq!(s.factor(0, 100), 1.0);
    /// assert_eq!(s.factor(49, 100), 1.0);
    /// assert!(s.factor(50, 100) < 1.0);
    /// assert!((s.factor(99, 100) - 0.1).abs() < 1e-12);
    /// assert_eq!(LrSchedule::Constant.factor(99, 100), 1.0);
    /// ```
    pub fn factor(&self, epoch: usize, epochs: usize) -> f64 {
        match *self {
            LrSchedule::Constant => 1.0,
            LrSchedule::CosineTail { start, min_factor } => {
                let last = epochs.saturating_sub(1) as f64;
                let begin = (start * last).floor();
                let e = epoch as f64;
                if e <= begin || last <= begin {
                    return 1.0;
                }
                let x = ((e - begin) / (last - begin)).min(1.0);
                min_factor + (1.0 - min_factor) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
            }
        }
    }

    fn validate(&self) -> std::result::Result<(), String> {
        match *self {
            LrSchedule::Constant => Ok(()),
            LrSchedule::CosineTail { start, min_factor } => {
                if !(0.0..=1.0).contains(&start) {
                    return Err(format!("lr_schedule start {start} must be in [0, 1]"));
                }
                if !(0.0..=1.0).contains(&min_factor) {
                    return Err(format!(
                        "lr_schedule min_factor {min_factor} must be in [0, 1]"
                    ));
                }
                Ok(())
            }
        }
    }
}

/// An average of the parameters over the last epochs of a run, put in the
/// model when the run ends (stochastic weight averaging, Izmailov et al.
/// 2018, with a constant or any other rate): the mean of the parameters
/// at the end of every epoch after the fraction `start` of
/// [`TrainConfig::epochs`]. On mini-batches the last iterate moves about
/// its minimum from batch to batch; the mean lies nearer its centre.
///
/// ```
/// use mtrnn::WeightAverage;
/// let a = WeightAverage { start: 0.8 };
/// // Epochs 2001 to 2500 of 2500 (counted from 1) are averaged.
/// assert_eq!(a.first_epoch(2500), 2001);
/// assert_eq!(WeightAverage { start: 0.0 }.first_epoch(10), 1);
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeightAverage {
    /// Where the average begins, as a fraction of the epochs, in [0, 1).
    pub start: f64,
}

impl WeightAverage {
    /// The first completed epoch (counted from 1) whose parameters enter
    /// the average, of `epochs`.
    pub fn first_epoch(&self, epochs: usize) -> usize {
        (self.start * epochs as f64).floor() as usize + 1
    }

    fn validate(&self) -> std::result::Result<(), String> {
        if self.start.is_finite() && (0.0..1.0).contains(&self.start) {
            Ok(())
        } else {
            Err(format!("average start {} must be in [0, 1)", self.start))
        }
    }
}

/// Training settings. `Default` gives Adam (lr 1e-3), full-batch BPTT,
/// teacher forcing, no noise, 1000 epochs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Total epochs (a resumed run continues up to this count).
    pub epochs: usize,
    /// Most sequences per mini-batch; `None` means all (one optimizer step
    /// per epoch). With a size, each epoch deals its shuffled sequences
    /// into `ceil(len / batch_size)` batches of near-equal size, each with
    /// an even share of every sequence length, longest first, so that a
    /// batch's parallel chunks group sequences of like length.
    pub batch_size: Option<usize>,
    /// The optimizer.
    pub optimizer: Optimizer,
    /// How the optimizer's learning rate changes over the epochs.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// Clip the global gradient norm to this value.
    pub clip_grad_norm: Option<f64>,
    /// Standard deviation of Gaussian noise added to the observed inputs.
    pub input_noise_std: f64,
    /// Channel groups that receive noise; empty means all.
    pub noise_groups: Vec<String>,
    /// Loss weight per channel group (groups not listed weigh 1).
    pub loss_weights: Vec<(String, f64)>,
    /// Loss weight per IO channel, one per channel, multiplying the group
    /// weights of [`TrainConfig::loss_weights`] (for example weights that
    /// make the loss follow what a channel's error costs downstream, such
    /// as a joint's reach on the tool point). `None`: every channel 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel_loss_weights: Option<Vec<f64>>,
    /// How predictions are mixed into the inputs during training.
    pub mix: MixSchedule,
    /// Early stopping, if any.
    pub early_stopping: Option<EarlyStopping>,
    /// At the end, put back the parameters of the best monitored epoch.
    pub restore_best: bool,
    /// At the end, put the parameters' average over the last epochs in the
    /// model ([`WeightAverage`]); not together with `restore_best`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub average: Option<WeightAverage>,
    /// Seed for shuffling and noise.
    pub seed: u64,
    /// Parallel parts per mini-batch (results depend on this, not on the
    /// thread count).
    pub chunks: usize,
    /// Worker threads; 0 means one per available core, at most `chunks`.
    pub threads: usize,
    /// Show a progress bar.
    pub progress: bool,
    /// The CSV loss log, `epoch,train_loss,val_loss,grad_norm,elapsed_s`:
    /// one line per epoch, written and flushed as the epoch ends (`epoch`
    /// counts from 0, so the row after a checkpoint at `K` completed epochs
    /// is epoch `K`). [`Trainer::fit`] on a fresh trainer (epoch 0) starts
    /// the file afresh; on one at epoch `K` (resumed, or fitted before) it
    /// keeps the header and the complete rows of epochs before `K`, drops
    /// every other line (rows a killed run wrote after its last checkpoint,
    /// a half-written last line), and appends. `elapsed_s` continues from
    /// the last kept row.
    pub log_csv: Option<PathBuf>,
    /// Save a checkpoint here every `checkpoint_every` epochs and at the end.
    pub checkpoint: Option<PathBuf>,
    /// Checkpoint period in epochs.
    pub checkpoint_every: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 1000,
            batch_size: None,
            optimizer: Optimizer::adam(1e-3),
            lr_schedule: LrSchedule::Constant,
            clip_grad_norm: None,
            input_noise_std: 0.0,
            noise_groups: Vec::new(),
            loss_weights: Vec::new(),
            channel_loss_weights: None,
            mix: MixSchedule::teacher_forcing(),
            early_stopping: None,
            restore_best: false,
            average: None,
            seed: 0,
            chunks: 2,
            threads: 0,
            progress: false,
            log_csv: None,
            checkpoint: None,
            checkpoint_every: 100,
        }
    }
}

/// What one epoch did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    /// Epoch index (0-based).
    pub epoch: usize,
    /// Mean weighted squared error over the epoch's mini-batches.
    pub train_loss: f64,
    /// Validation loss, when a validation set was given.
    pub val_loss: Option<f64>,
    /// Global gradient norm of the last mini-batch (before clipping).
    pub grad_norm: f64,
}

/// What [`Trainer::fit`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainReport {
    /// Epochs completed in total (including those before a resume).
    pub epochs_completed: usize,
    /// Whether early stopping ended the run.
    pub stopped_early: bool,
    /// The best monitored loss and its epoch.
    pub best: Option<(f64, usize)>,
    /// Per-epoch statistics of this call.
    pub history: Vec<EpochStats>,
    /// Wall time of this call, in seconds.
    pub seconds: f64,
}

/// Full gradients in model layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Gradients<T> {
    /// `dL/dW`, `N x N`, zero outside the mask.
    pub weights: Vec<T>,
    /// `dL/db`.
    pub bias: Vec<T>,
    /// `dL/du(0)`, `init_rows x N`, zero outside learnable entries.
    pub init_u: Vec<T>,
    /// `dL/d(observed value)` per sequence, `[len][io]`: the total
    /// derivative through both roles of an observation, input and target.
    pub inputs: Vec<Vec<T>>,
    /// The loss: weighted mean squared error.
    pub loss: f64,
}

#[derive(Clone, Debug, Default)]
struct OptState<T> {
    step: u64,
    m: [Vec<T>; 3],
    v: [Vec<T>; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct TrainerState {
    epoch: usize,
    opt_step: u64,
    best_loss_bits: Option<u64>,
    best_epoch: usize,
    bad_epochs: usize,
    stopped: bool,
    /// Epochs in the weight average so far.
    #[serde(default)]
    averaged: usize,
}

/// Trains an [`Mtrnn`] by backpropagation through time.
///
/// ```
/// use mtrnn::{Mtrnn, MtrnnConfig, Sequence, TrainConfig, Trainer, Optimizer};
/// let cfg = MtrnnConfig::three_level(2, 8, 3, 1.0, 3.0, 12.0);
/// let model = Mtrnn::<f32>::new(cfg, 1).unwrap();
/// let seq = Sequence::new(
///     (0..40).flat_map(|t| {
///         let p = t as f32 * 0.3;
///         [0.5 + 0.3 * p.sin(), 0.5 + 0.3 * p.cos()]
///     }).collect(),
///     2,
/// ).unwrap();
/// let mut trainer = Trainer::new(model, TrainConfig {
///     epochs: 200, optimizer: Optimizer::adam(0.01), ..Default::default()
/// }).unwrap();
/// let report = trainer.fit(&[seq], None).unwrap();
/// assert!(report.history.last().unwrap().train_loss < report.history[0].train_loss);
/// ```
pub struct Trainer<T: Float = f32> {
    model: Mtrnn<T>,
    cfg: TrainConfig,
    opt: OptState<T>,
    state: TrainerState,
    best_params: Option<[Vec<T>; 3]>,
    /// The running weight average ([`TrainConfig::average`]).
    avg_params: Option<[Vec<T>; 3]>,
    workspaces: Vec<Workspace<T>>,
    grads: Vec<ChunkGrads<T>>,
}

fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn derive_seed(seed: u64, a: u64, b: u64) -> u64 {
    splitmix(splitmix(splitmix(seed) ^ a) ^ b.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// Per-channel vectors resolved from a config.
struct Resolved<T> {
    mix: ResolvedMix<T>,
    loss_w: Option<Vec<T>>,
    noise_mask: Vec<bool>,
}

impl<T: Float> Trainer<T> {
    /// A trainer for `model`, with fresh optimizer state.
    pub fn new(model: Mtrnn<T>, cfg: TrainConfig) -> Result<Self> {
        let mut t = Self {
            model,
            cfg,
            opt: OptState::default(),
            state: TrainerState {
                epoch: 0,
                opt_step: 0,
                best_loss_bits: None,
                best_epoch: 0,
                bad_epochs: 0,
                stopped: false,
                averaged: 0,
            },
            best_params: None,
            avg_params: None,
            workspaces: Vec::new(),
            grads: Vec::new(),
        };
        t.check_config()?;
        t.reset_optimizer();
        Ok(t)
    }

    fn check_config(&self) -> Result<()> {
        let c = &self.cfg;
        let bad = |m: String| Err(MtrnnError::Invalid(m));
        if c.chunks == 0 {
            return bad("chunks must be at least 1".into());
        }
        if c.batch_size == Some(0) {
            return bad("batch_size must be at least 1".into());
        }
        if !(c.input_noise_std.is_finite() && c.input_noise_std >= 0.0) {
            return bad(format!("input_noise_std {} is invalid", c.input_noise_std));
        }
        if let Some(g) = c.clip_grad_norm {
            if !(g.is_finite() && g > 0.0) {
                return bad(format!("clip_grad_norm {g} must be positive"));
            }
        }
        let lr = match c.optimizer {
            Optimizer::Adam { lr, .. } | Optimizer::Sgd { lr, .. } => lr,
        };
        if !(lr.is_finite() && lr > 0.0) {
            return bad(format!("learning rate {lr} must be positive"));
        }
        c.lr_schedule.validate().map_err(MtrnnError::Invalid)?;
        if let Some(a) = &c.average {
            a.validate().map_err(MtrnnError::Invalid)?;
            if c.restore_best {
                return bad("average and restore_best exclude each other".into());
            }
        }
        self.resolve().map(|_| ())
    }

    fn resolve(&self) -> Result<Resolved<T>> {
        let cfg = &self.model.config;
        let mix = self.cfg.mix.resolve::<T>(cfg)?;
        let n_io = cfg.io_size();
        let per_channel = self.cfg.channel_loss_weights.as_deref();
        let loss_w = if self.cfg.loss_weights.is_empty() && per_channel.is_none() {
            None
        } else {
            let mut w = vec![1.0f64; n_io];
            for (g, v) in &self.cfg.loss_weights {
                if !(v.is_finite() && *v >= 0.0) {
                    return Err(MtrnnError::Invalid(format!(
                        "loss weight {v} for `{g}` is invalid"
                    )));
                }
                for c in cfg.channel_range(g)? {
                    w[c] = *v;
                }
            }
            if let Some(pc) = per_channel {
                if pc.len() != n_io {
                    return Err(MtrnnError::Invalid(format!(
                        "{} channel loss weights for {n_io} IO channels",
                        pc.len()
                    )));
                }
                for (c, (w, v)) in w.iter_mut().zip(pc).enumerate() {
                    if !(v.is_finite() && *v >= 0.0) {
                        return Err(MtrnnError::Invalid(format!(
                            "channel loss weight {v} of channel {c} is invalid"
                        )));
                    }
                    *w *= v;
                }
            }
            Some(w.into_iter().map(T::from_f64).collect())
        };
        let mut noise_mask = vec![self.cfg.noise_groups.is_empty(); n_io];
        for g in &self.cfg.noise_groups {
            for c in cfg.channel_range(g)? {
                noise_mask[c] = true;
            }
        }
        Ok(Resolved {
            mix,
            loss_w,
            noise_mask,
        })
    }

    fn reset_optimizer(&mut self) {
        let sizes = [
            self.model.w.len(),
            self.model.bias.len(),
            self.model.u0.len(),
        ];
        self.opt = OptState {
            step: 0,
            m: sizes.map(|s| vec![T::ZERO; s]),
            v: sizes.map(|s| vec![T::ZERO; s]),
        };
    }

    /// The model being trained.
    pub fn model(&self) -> &Mtrnn<T> {
        &self.model
    }

    /// Takes the trained model out.
    pub fn into_model(self) -> Mtrnn<T> {
        self.model
    }

    /// The training settings.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Replaces the settings (for example to extend `epochs` after a resume).
    pub fn set_config(&mut self, cfg: TrainConfig) -> Result<()> {
        let old = std::mem::replace(&mut self.cfg, cfg);
        if let Err(e) = self.check_config() {
            self.cfg = old;
            return Err(e);
        }
        Ok(())
    }

    /// Epochs completed so far.
    pub fn epochs_completed(&self) -> usize {
        self.state.epoch
    }

    fn check_data(&self, data: &[Sequence<T>], what: &str) -> Result<()> {
        if data.is_empty() {
            return Err(MtrnnError::Invalid(format!("the {what} set is empty")));
        }
        let n_io = self.model.n_io;
        for (i, s) in data.iter().enumerate() {
            if s.width() != n_io {
                return Err(MtrnnError::Shape {
                    what: format!("{what} sequence {i}"),
                    expected: format!("{n_io} channels"),
                    got: format!("{} channels", s.width()),
                });
            }
            if s.len() < 2 {
                return Err(MtrnnError::Invalid(format!(
                    "{what} sequence {i} has {} step(s); at least 2 are needed",
                    s.len()
                )));
            }
        }
        Ok(())
    }

    fn init_row(&self, seq_id: usize) -> usize {
        match self.model.config.init_mode {
            InitMode::Shared => 0,
            InitMode::PerSequence(_) => seq_id,
        }
    }

    /// Loss and full gradients over `data` (one batch, no noise, current
    /// parameters): the quantity the trainer descends. Sequence `i` uses
    /// learned initial state `i` in a per-sequence model.
    pub fn gradients(&mut self, data: &[Sequence<T>]) -> Result<Gradients<T>> {
        self.check_data(data, "training")?;
        self.check_init_rows(data.len())?;
        let res = self.resolve()?;
        let ids: Vec<usize> = (0..data.len()).collect();
        let (loss, _) = self.batch_gradients(data, &ids, &res, None, true)?;
        let mut g = self.assemble(&ids);
        let inputs = self
            .grads
            .iter_mut()
            .flat_map(|c| std::mem::take(&mut c.input))
            .collect();
        g.inputs = inputs;
        g.loss = loss;
        Ok(g)
    }

    fn check_init_rows(&self, count: usize) -> Result<()> {
        if let InitMode::PerSequence(rows) = self.model.config.init_mode {
            if rows != count {
                return Err(MtrnnError::Invalid(format!(
                    "the model has {rows} per-sequence initial states but the training set has {count} sequences"
                )));
            }
        }
        Ok(())
    }

    /// Forward and backward over the sequences `ids` of `data`; leaves the
    /// chunk gradients in `self.grads` and returns (mean loss, chunk count).
    fn batch_gradients(
        &mut self,
        data: &[Sequence<T>],
        ids: &[usize],
        res: &Resolved<T>,
        epoch: Option<usize>,
        want_input: bool,
    ) -> Result<(f64, usize)> {
        let chunks = self.cfg.chunks.min(ids.len()).max(1);
        let per = ids.len().div_ceil(chunks);
        let parts: Vec<&[usize]> = ids.chunks(per).collect();
        let count: usize = ids
            .iter()
            .map(|&i| (data[i].len() - 1) * self.model.n_io)
            .sum();
        let scale = T::from_f64(1.0 / count as f64);
        while self.workspaces.len() < parts.len() {
            self.workspaces.push(Workspace::new());
            self.grads.push(ChunkGrads::default());
        }
        let noise_std = self.cfg.input_noise_std;
        let seed = self.cfg.seed;
        let model = &self.model;
        let u0_rows: Vec<Vec<Vec<T>>> = parts
            .iter()
            .map(|p| {
                p.iter()
                    .map(|&i| {
                        let r = self.init_row(i);
                        model.u0[r * model.n..(r + 1) * model.n].to_vec()
                    })
                    .collect()
            })
            .collect();
        let work = |part: &[usize], u0: &[Vec<T>], ws: &mut Workspace<T>, g: &mut ChunkGrads<T>| {
            let seqs: Vec<&Sequence<T>> = part.iter().map(|&i| &data[i]).collect();
            let noise = epoch.filter(|_| noise_std > 0.0).map(|e| {
                input_noise(
                    data,
                    part,
                    &res.noise_mask[..model.n_io],
                    noise_std,
                    seed,
                    e,
                )
            });
            let u0 = engine::stack_u0(model, u0);
            let sse = engine::forward(
                model,
                ws,
                &seqs,
                &u0,
                &res.mix,
                noise.as_deref(),
                res.loss_w.as_deref(),
            );
            engine::backward(
                model,
                ws,
                &seqs,
                &res.mix,
                res.loss_w.as_deref(),
                scale,
                g,
                want_input,
            );
            sse
        };
        let threads = match self.cfg.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            t => t,
        };
        let slots: Vec<(&mut Workspace<T>, &mut ChunkGrads<T>)> = self
            .workspaces
            .iter_mut()
            .zip(self.grads.iter_mut())
            .take(parts.len())
            .collect();
        let sses = run_parts(threads, slots, |k, ws, g| {
            work(parts[k], &u0_rows[k], ws, g)
        });
        let total: f64 = sses.iter().sum();
        Ok((total / count as f64, parts.len()))
    }

    /// Sums chunk gradients (in chunk order) into model layout.
    fn assemble(&self, ids: &[usize]) -> Gradients<T> {
        let m = &self.model;
        let (n, np) = (m.n, m.dense.np);
        let chunks = self.cfg.chunks.min(ids.len()).max(1);
        let per = ids.len().div_ceil(chunks);
        let parts: Vec<&[usize]> = ids.chunks(per).collect();
        let mut gw = vec![T::ZERO; n * n];
        let mut gb = vec![T::ZERO; n];
        let mut gu = vec![T::ZERO; m.u0.len()];
        for (part, g) in parts.iter().zip(&self.grads) {
            for i in 0..n {
                for j in 0..n {
                    gw[i * n + j] += g.w[i * np + j];
                }
                gb[i] += g.b[i];
            }
            for (b, &seq) in part.iter().enumerate() {
                let r = self.init_row(seq);
                for k in 0..n {
                    if m.init_mask[k] {
                        gu[r * n + k] += g.u0[b * np + k];
                    }
                }
            }
        }
        for (g, &mk) in gw.iter_mut().zip(&m.mask) {
            if !mk {
                *g = T::ZERO;
            }
        }
        Gradients {
            weights: gw,
            bias: gb,
            init_u: gu,
            inputs: Vec::new(),
            loss: 0.0,
        }
    }

    fn apply(&mut self, mut g: Gradients<T>) -> f64 {
        let norm = g
            .weights
            .iter()
            .chain(&g.bias)
            .chain(&g.init_u)
            .map(|x| {
                let v = x.to_f64();
                v * v
            })
            .sum::<f64>()
            .sqrt();
        if let Some(max) = self.cfg.clip_grad_norm {
            if norm > max {
                let s = T::from_f64(max / norm);
                for x in g.weights.iter_mut().chain(&mut g.bias).chain(&mut g.init_u) {
                    *x *= s;
                }
            }
        }
        self.opt.step += 1;
        let step = self.opt.step;
        let factor = self
            .cfg
            .lr_schedule
            .factor(self.state.epoch, self.cfg.epochs);
        let model = &mut self.model;
        let params: [&mut Vec<T>; 3] = [&mut model.w, &mut model.bias, &mut model.u0];
        let grads = [&g.weights, &g.bias, &g.init_u];
        for (k, (p, gr)) in params.into_iter().zip(grads).enumerate() {
            let (m, v) = (&mut self.opt.m[k], &mut self.opt.v[k]);
            match self.cfg.optimizer {
                Optimizer::Adam {
                    lr,
                    beta1,
                    beta2,
                    eps,
                } => {
                    let (b1, b2) = (T::from_f64(beta1), T::from_f64(beta2));
                    let c1 = T::from_f64(1.0 / (1.0 - beta1.powi(step as i32)));
                    let c2 = T::from_f64(1.0 / (1.0 - beta2.powi(step as i32)));
                    let (lr, eps) = (T::from_f64(lr * factor), T::from_f64(eps));
                    for i in 0..p.len() {
                        let gi = gr[i];
                        m[i] = b1 * m[i] + (T::ONE - b1) * gi;
                        v[i] = b2 * v[i] + (T::ONE - b2) * gi * gi;
                        let mh = m[i] * c1;
                        let vh = v[i] * c2;
                        p[i] -= lr * mh / (vh.sqrt() + eps);
                    }
                }
                Optimizer::Sgd { lr, momentum } => {
                    let (lr, mu) = (T::from_f64(lr * factor), T::from_f64(momentum));
                    for i in 0..p.len() {
                        m[i] = mu * m[i] + gr[i];
                        p[i] -= lr * m[i];
                    }
                }
            }
        }
        // Entries outside the mask / learnable set have zero gradient and
        // zero moments, so they stay exactly where they were.
        model.rebuild();
        norm
    }

    /// Runs one epoch (the mini-batches [`TrainConfig::batch_size`]
    /// describes, one optimizer step each) and returns its statistics.
    /// [`Trainer::fit`] calls this in a loop.
    pub fn train_epoch(&mut self, data: &[Sequence<T>]) -> Result<EpochStats> {
        self.check_data(data, "training")?;
        self.check_init_rows(data.len())?;
        let res = self.resolve()?;
        let epoch = self.state.epoch;
        let mut loss_sum = 0.0;
        let mut batches = 0;
        let mut grad_norm = 0.0;
        for batch in &self.epoch_batches(data, epoch) {
            let (loss, _) = self.batch_gradients(data, batch, &res, Some(epoch), false)?;
            let g = self.assemble(batch);
            grad_norm = self.apply(g);
            loss_sum += loss;
            batches += 1;
        }
        self.state.epoch += 1;
        self.state.opt_step = self.opt.step;
        let stats = EpochStats {
            epoch,
            train_loss: loss_sum / batches as f64,
            val_loss: None,
            grad_norm,
        };
        if !(stats.train_loss.is_finite() && grad_norm.is_finite()) {
            return Err(MtrnnError::Invalid(format!(
                "training diverged at epoch {epoch}: loss {}, gradient norm {grad_norm}",
                stats.train_loss
            )));
        }
        Ok(stats)
    }

    /// The mini-batches of `epoch`: all sequences in one batch without
    /// `batch_size`; otherwise `ceil(len / batch_size)` batches whose sizes
    /// differ by at most one. The sequences are shuffled (a seeded
    /// permutation per epoch), ordered by length, longest first, and dealt
    /// out in turn, so that every batch holds an even share of each length
    /// and lists its sequences longest first: a batch's parallel chunks
    /// then group sequences of like length (the experiment's batches of 3
    /// whole sequences and 3 suffixes split into two chunks of one length
    /// each, so no step is spent on padding).
    fn epoch_batches(&self, data: &[Sequence<T>], epoch: usize) -> Vec<Vec<usize>> {
        let n = data.len();
        let bs = self.cfg.batch_size.unwrap_or(n).min(n);
        if bs >= n {
            return vec![(0..n).collect()];
        }
        let mut ids: Vec<usize> = (0..n).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(self.cfg.seed, epoch as u64, u64::MAX));
        ids.shuffle(&mut rng);
        ids.sort_by_key(|&i| std::cmp::Reverse(data[i].len()));
        let count = n.div_ceil(bs);
        let mut batches = vec![Vec::new(); count];
        for (k, i) in ids.into_iter().enumerate() {
            batches[k % count].push(i);
        }
        batches
    }

    /// Weighted mean squared error over `data` under the training mix,
    /// without noise. Sequence `i` of a per-sequence model uses the mean
    /// initial state (validation sequences have no learned state of their
    /// own).
    pub fn evaluate(&self, data: &[Sequence<T>]) -> Result<f64> {
        self.check_data(data, "evaluation")?;
        let res = self.resolve()?;
        let init = match self.model.config.init_mode {
            InitMode::Shared => InitialState::Learned(0),
            InitMode::PerSequence(_) => InitialState::Mean,
        };
        let u0 = self.model.initial_u(&init)?;
        let refs: Vec<&Sequence<T>> = data.iter().collect();
        let mut ws = Workspace::new();
        let stacked = engine::stack_u0(&self.model, &vec![u0; refs.len()]);
        let sse = engine::forward(
            &self.model,
            &mut ws,
            &refs,
            &stacked,
            &res.mix,
            None,
            res.loss_w.as_deref(),
        );
        let count: usize = data.iter().map(|s| (s.len() - 1) * self.model.n_io).sum();
        Ok(sse / count as f64)
    }

    /// Trains until `epochs` is reached or early stopping ends the run.
    /// `val`, when given, is the monitored set for early stopping and
    /// `restore_best`; with [`TrainConfig::average`] the model ends with the
    /// average of its last epochs. [`Trainer::begin_fit`] does the same one
    /// epoch at a time.
    pub fn fit(
        &mut self,
        train: &[Sequence<T>],
        val: Option<&[Sequence<T>]>,
    ) -> Result<TrainReport> {
        let mut run = self.begin_fit(train, val)?;
        while run.epoch()? {}
        run.finish()
    }

    /// [`Trainer::fit`] as a [`Fit`] to drive by hand, one epoch per
    /// [`Fit::epoch`]: for callers that schedule several trainers on fewer
    /// cores (an ensemble's members taking turns on a pool of threads).
    /// The epochs, their log rows and the trained model are the same as
    /// `fit`'s, however the calls are spread over time and threads.
    ///
    /// # Errors
    /// When the data does not fit the model, or the log cannot be opened.
    pub fn begin_fit<'a>(
        &'a mut self,
        train: &'a [Sequence<T>],
        val: Option<&'a [Sequence<T>]>,
    ) -> Result<Fit<'a, T>> {
        let start = Instant::now();
        self.check_data(train, "training")?;
        if let Some(v) = val {
            self.check_data(v, "validation")?;
        }
        let bar = if self.cfg.progress {
            let b = indicatif::ProgressBar::new(self.cfg.epochs as u64);
            b.set_style(
                indicatif::ProgressStyle::with_template(
                    "mtrnn {bar:30} {pos}/{len} epochs {msg} [{elapsed_precise}<{eta_precise}]",
                )
                .expect("valid template"),
            );
            b.set_position(self.state.epoch as u64);
            b
        } else {
            indicatif::ProgressBar::hidden()
        };
        let log = match &self.cfg.log_csv {
            Some(p) => Some(CsvLog::open(p, self.state.epoch)?),
            None => None,
        };
        Ok(Fit {
            trainer: self,
            train,
            val,
            start,
            bar,
            log,
            history: Vec::new(),
        })
    }

    /// Book-keeping after an epoch: the best loss (and parameters), early
    /// stopping, the log row, the progress bar and the checkpoint.
    fn after_epoch(
        &mut self,
        stats: &EpochStats,
        log: Option<&mut CsvLog>,
        bar: &indicatif::ProgressBar,
        elapsed: f64,
    ) -> Result<()> {
        let monitored = stats.val_loss.unwrap_or(stats.train_loss);
        let min_delta = self
            .cfg
            .early_stopping
            .as_ref()
            .map_or(0.0, |e| e.min_delta);
        let improved = match self.state.best_loss_bits {
            None => true,
            Some(b) => monitored < f64::from_bits(b) - min_delta,
        };
        if improved {
            self.state.best_loss_bits = Some(monitored.to_bits());
            self.state.best_epoch = stats.epoch;
            self.state.bad_epochs = 0;
            if self.cfg.restore_best {
                self.best_params = Some([
                    self.model.w.clone(),
                    self.model.bias.clone(),
                    self.model.u0.clone(),
                ]);
            }
        } else {
            self.state.bad_epochs += 1;
        }
        if let Some(es) = &self.cfg.early_stopping {
            if self.state.bad_epochs >= es.patience.max(1) {
                self.state.stopped = true;
            }
        }
        self.accumulate_average();
        if let Some(l) = log {
            l.write(stats, elapsed)?;
        }
        bar.set_position(self.state.epoch as u64);
        bar.set_message(format!(
            "loss {:.3e}{}",
            stats.train_loss,
            stats
                .val_loss
                .map_or(String::new(), |v| format!(" val {v:.3e}"))
        ));
        if let Some(p) = self.cfg.checkpoint.clone() {
            let every = self.cfg.checkpoint_every.max(1);
            if self.state.epoch.is_multiple_of(every) {
                self.save_checkpoint(&p)?;
            }
        }
        Ok(())
    }

    /// Adds the parameters of the epoch just completed to the weight
    /// average, from [`WeightAverage::first_epoch`] on: a running mean,
    /// `avg += (p - avg) / count`.
    fn accumulate_average(&mut self) {
        let Some(a) = self.cfg.average else {
            return;
        };
        if self.state.epoch < a.first_epoch(self.cfg.epochs) {
            return;
        }
        let current = [&self.model.w, &self.model.bias, &self.model.u0];
        // `avg_params` is `Some` exactly when `averaged > 0`.
        match &mut self.avg_params {
            Some(avg) => {
                let w = T::from_f64(1.0 / (self.state.averaged + 1) as f64);
                for (avg, p) in avg.iter_mut().zip(current) {
                    for (a, &p) in avg.iter_mut().zip(p) {
                        *a += (p - *a) * w;
                    }
                }
            }
            None => self.avg_params = Some(current.map(|p| p.clone())),
        }
        self.state.averaged += 1;
    }

    /// The model with the parameters' average so far in place of its own
    /// ([`TrainConfig::average`]); `None` before the average's first epoch.
    /// [`Fit::finish`] puts the same parameters in the trained model.
    pub fn weight_average(&self) -> Option<Mtrnn<T>> {
        let mut m = self.model.clone();
        m.set_parameters(self.avg_params.clone()?);
        Some(m)
    }

    /// How many epochs' parameters the weight average holds.
    pub fn averaged_epochs(&self) -> usize {
        self.state.averaged
    }

    /// Saves model, optimizer state, counters and settings, atomically, so
    /// that [`Trainer::resume`] continues bit for bit.
    pub fn save_checkpoint(&self, path: impl AsRef<Path>) -> Result<()> {
        let n = self.model.n;
        let rows = self.model.config.init_rows();
        let shapes = [vec![n, n], vec![n], vec![rows, n]];
        let names = ["weights", "bias", "init_u"];
        let mut tensors = self.model.model_tensors();
        for k in 0..3 {
            tensors.push(OutTensor::float(
                format!("opt.m.{}", names[k]),
                shapes[k].clone(),
                &self.opt.m[k],
            ));
            tensors.push(OutTensor::float(
                format!("opt.v.{}", names[k]),
                shapes[k].clone(),
                &self.opt.v[k],
            ));
        }
        for (prefix, set) in [("best", &self.best_params), ("avg", &self.avg_params)] {
            if let Some(set) = set {
                for k in 0..3 {
                    tensors.push(OutTensor::float(
                        format!("{prefix}.{}", names[k]),
                        shapes[k].clone(),
                        &set[k],
                    ));
                }
            }
        }
        let mut meta = self.model.model_metadata("mtrnn-checkpoint/1");
        let mut state = self.state.clone();
        state.opt_step = self.opt.step;
        meta.insert(
            "trainer_state".into(),
            serde_json::to_string(&state).expect("state serialises"),
        );
        meta.insert(
            "train_config".into(),
            serde_json::to_string(&self.cfg).expect("config serialises"),
        );
        write_tensors(path.as_ref(), &tensors, meta)
    }

    /// Restores a trainer from [`Trainer::save_checkpoint`]. `cfg` replaces
    /// the stored settings (pass the same ones, with a larger `epochs` if
    /// wanted, to continue exactly); `None` keeps the stored ones.
    pub fn resume(path: impl AsRef<Path>, cfg: Option<TrainConfig>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = read_bytes(path)?;
        let file = Loaded::parse(path, &bytes)?;
        if file.meta("format")? != "mtrnn-checkpoint/1" {
            return Err(file.err("not an MTRNN checkpoint (format is not mtrnn-checkpoint/1)"));
        }
        let model = Mtrnn::<T>::from_loaded(&file, "")?;
        let state: TrainerState = serde_json::from_str(file.meta("trainer_state")?)
            .map_err(|e| file.err(format!("metadata `trainer_state` is invalid: {e}")))?;
        let stored: TrainConfig = serde_json::from_str(file.meta("train_config")?)
            .map_err(|e| file.err(format!("metadata `train_config` is invalid: {e}")))?;
        let n = model.n;
        let rows = model.config.init_rows();
        let shapes = [vec![n, n], vec![n], vec![rows, n]];
        let names = ["weights", "bias", "init_u"];
        let mut opt = OptState {
            step: state.opt_step,
            ..Default::default()
        };
        for k in 0..3 {
            opt.m[k] = file.float::<T>(&format!("opt.m.{}", names[k]), &shapes[k])?;
            opt.v[k] = file.float::<T>(&format!("opt.v.{}", names[k]), &shapes[k])?;
        }
        // A stored parameter set (`best.*`, `avg.*`), if the file has one.
        let stored_set = |prefix: &str| -> Result<Option<[Vec<T>; 3]>> {
            if !file.has(&format!("{prefix}.weights")) {
                return Ok(None);
            }
            let get = |k: usize| file.float::<T>(&format!("{prefix}.{}", names[k]), &shapes[k]);
            Ok(Some([get(0)?, get(1)?, get(2)?]))
        };
        let best_params = stored_set("best")?;
        let avg_params = stored_set("avg")?;
        if avg_params.is_some() != (state.averaged > 0) {
            return Err(file.err(format!(
                "the weight average's tensors and its count ({}) disagree",
                state.averaged
            )));
        }
        let t = Self {
            model,
            cfg: cfg.unwrap_or(stored),
            opt,
            state,
            best_params,
            avg_params,
            workspaces: Vec::new(),
            grads: Vec::new(),
        };
        t.check_config()
            .map_err(|e| file.err(format!("the training settings are invalid: {e}")))?;
        Ok(t)
    }
}

/// The header line of the MTRNN loss log.
const CSV_HEADER: &str = "epoch,train_loss,val_loss,grad_norm,elapsed_s";

/// The epoch and elapsed seconds of a complete, well-formed log row.
/// The input noise of one epoch for the sequences `part` of `data`: one
/// N(0, `std`) draw per step and IO channel from a stream seeded by (`seed`,
/// `epoch`, sequence index), step by step and channel by channel, masked
/// channels drawn too (so the stream does not depend on the mask) and set
/// to zero.
fn input_noise<T: Float>(
    data: &[Sequence<T>],
    part: &[usize],
    mask: &[bool],
    std: f64,
    seed: u64,
    epoch: usize,
) -> Vec<Vec<T>> {
    let normal = Normal::new(0.0, std).expect("a finite, non-negative std (validated)");
    part.iter()
        .map(|&i| {
            let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, epoch as u64, i as u64));
            // One draw per element, step by step, channel by channel (the
            // masked-out channels' draws are made and dropped, so that the
            // others' do not depend on the mask's shape).
            let mut nz = vec![T::ZERO; data[i].len() * mask.len()];
            for row in nz.chunks_exact_mut(mask.len().max(1)) {
                for (x, &on) in row.iter_mut().zip(mask) {
                    let z: f64 = normal.sample(&mut rng);
                    if on {
                        *x = T::from_f64(z);
                    }
                }
            }
            nz
        })
        .collect()
}

/// Runs `work(k, workspace, grads)` for every slot `k`, dealt out
/// round-robin to `threads` scoped threads (the caller's thread takes the
/// first share); returns each slot's result in slot order.
fn run_parts<T, F>(
    threads: usize,
    slots: Vec<(&mut Workspace<T>, &mut ChunkGrads<T>)>,
    work: F,
) -> Vec<f64>
where
    T: Float,
    F: Fn(usize, &mut Workspace<T>, &mut ChunkGrads<T>) -> f64 + Sync,
{
    let threads = threads.min(slots.len()).max(1);
    let mut out = vec![0.0; slots.len()];
    if threads == 1 {
        for (k, (ws, g)) in slots.into_iter().enumerate() {
            out[k] = work(k, ws, g);
        }
        return out;
    }
    type Slot<'a, T> = (usize, &'a mut Workspace<T>, &'a mut ChunkGrads<T>);
    let mut buckets: Vec<Vec<Slot<'_, T>>> = (0..threads).map(|_| Vec::new()).collect();
    for (k, (ws, g)) in slots.into_iter().enumerate() {
        buckets[k % threads].push((k, ws, g));
    }
    let work = &work;
    let run = move |bucket: Vec<Slot<'_, T>>| {
        bucket
            .into_iter()
            .map(|(k, ws, g)| (k, work(k, ws, g)))
            .collect::<Vec<_>>()
    };
    let results: Vec<Vec<(usize, f64)>> = std::thread::scope(|s| {
        let mut iter = buckets.into_iter();
        let first = iter.next().unwrap_or_default();
        let handles: Vec<_> = iter.map(|bucket| s.spawn(move || run(bucket))).collect();
        let mut all = vec![run(first)];
        for h in handles {
            all.push(h.join().expect("training worker panicked"));
        }
        all
    });
    for (k, sse) in results.into_iter().flatten() {
        out[k] = sse;
    }
    out
}

fn parse_row(line: &str) -> Option<(usize, f64)> {
    let f: Vec<&str> = line.split(',').collect();
    let [epoch, train, val, grad, elapsed] = f.as_slice() else {
        return None;
    };
    let num = |x: &str| x.parse::<f64>().ok();
    num(train)?;
    num(grad)?;
    if !val.is_empty() {
        num(val)?;
    }
    Some((epoch.parse().ok()?, num(elapsed)?))
}

/// The rows of an existing log to keep when training continues at `epoch`
/// (epochs `0..epoch` are done): complete rows of earlier epochs, where a
/// row that goes back in epoch (a rerun appended by an older version)
/// replaces the rows it repeats. Returns the rows and the last one's time.
fn kept_rows(text: &str, epoch: usize) -> (Vec<&str>, f64) {
    // Only lines ended by a newline are complete: a kill can leave half a
    // line at the end.
    let complete = match text.rfind('\n') {
        Some(end) => &text[..end],
        None => "",
    };
    let mut kept: Vec<(usize, f64, &str)> = Vec::new();
    for line in complete.split('\n') {
        let line = line.strip_suffix('\r').unwrap_or(line);
        let Some((e, elapsed)) = parse_row(line) else {
            continue;
        };
        if e >= epoch {
            continue;
        }
        while kept.last().is_some_and(|k| k.0 >= e) {
            kept.pop();
        }
        kept.push((e, elapsed, line));
    }
    let offset = kept.last().map_or(0.0, |k| k.1);
    (kept.into_iter().map(|k| k.2).collect(), offset)
}

/// The MTRNN loss log (see [`TrainConfig::log_csv`]).
/// A [`Trainer::fit`] in progress, from [`Trainer::begin_fit`]: each
/// [`Fit::epoch`] trains one epoch, [`Fit::finish`] ends the run as `fit`
/// does (the last checkpoint, the best parameters restored) and reports.
///
/// ```
/// use mtrnn::{Mtrnn, MtrnnConfig, Sequence, TrainConfig, Trainer};
/// let rows = [[0.2f32, 0.8], [0.5, 0.5], [0.8, 0.2], [0.5, 0.5]];
/// let data = vec![Sequence::from_rows(&rows)?];
/// let config = MtrnnConfig::three_level(2, 6, 3, 1.0, 4.0, 16.0);
/// let cfg = TrainConfig { epochs: 3, ..Default::default() };
/// let mut trainer = Trainer::new(Mtrnn::<f32>::new(config, 1)?, cfg)?;
/// let mut run = trainer.begin_fit(&data, None)?;
/// let mut epochs = 0;
/// while run.epoch()? {
///     epochs += 1; // another trainer could take a turn here
/// }
/// assert_eq!((epochs, run.finish()?.epochs_completed), (3, 3));
/// # Ok::<(), mtrnn::MtrnnError>(())
/// ```
pub struct Fit<'a, T: Float> {
    trainer: &'a mut Trainer<T>,
    train: &'a [Sequence<T>],
    val: Option<&'a [Sequence<T>]>,
    start: Instant,
    bar: indicatif::ProgressBar,
    log: Option<CsvLog>,
    history: Vec<EpochStats>,
}

impl<T: Float> std::fmt::Debug for Fit<'_, T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fit")
            .field("epoch", &self.trainer.state.epoch)
            .field("epochs", &self.trainer.cfg.epochs)
            .field("stopped", &self.trainer.state.stopped)
            .finish_non_exhaustive()
    }
}

impl<T: Float> Fit<'_, T> {
    /// Whether the run is over (the epochs reached or stopped early).
    pub fn done(&self) -> bool {
        self.trainer.state.epoch >= self.trainer.cfg.epochs || self.trainer.state.stopped
    }

    /// Trains one epoch unless the run is over; `Ok(true)` when it did.
    ///
    /// # Errors
    /// As [`Trainer::train_epoch`], [`Trainer::evaluate`], or when the log
    /// or a checkpoint cannot be written.
    pub fn epoch(&mut self) -> Result<bool> {
        if self.done() {
            return Ok(false);
        }
        let t = &mut *self.trainer;
        let mut stats = t.train_epoch(self.train)?;
        if let Some(v) = self.val {
            stats.val_loss = Some(t.evaluate(v)?);
        }
        let elapsed = self.start.elapsed().as_secs_f64();
        t.after_epoch(&stats, self.log.as_mut(), &self.bar, elapsed)?;
        self.history.push(stats);
        Ok(true)
    }

    /// Ends the run as [`Trainer::fit`] does and reports it (`seconds`:
    /// the wall time since [`Trainer::begin_fit`]).
    ///
    /// # Errors
    /// When the last checkpoint cannot be written.
    pub fn finish(self) -> Result<TrainReport> {
        let t = self.trainer;
        self.bar.finish_and_clear();
        let stopped_early = t.state.stopped;
        if let Some(p) = t.cfg.checkpoint.clone() {
            t.save_checkpoint(&p)?;
        }
        let put = if t.cfg.restore_best {
            t.best_params.clone()
        } else if t.cfg.average.is_some() {
            t.avg_params.clone()
        } else {
            None
        };
        if let Some(set) = put {
            t.model.set_parameters(set);
        }
        Ok(TrainReport {
            epochs_completed: t.state.epoch,
            stopped_early,
            best: t
                .state
                .best_loss_bits
                .map(|b| (f64::from_bits(b), t.state.best_epoch)),
            history: self.history,
            seconds: self.start.elapsed().as_secs_f64(),
        })
    }
}

struct CsvLog {
    file: std::fs::File,
    path: PathBuf,
    /// Seconds of training before this run (from the last kept row).
    elapsed_before: f64,
}

impl CsvLog {
    /// Opens the log for a run that starts at `epoch` (epochs `0..epoch`
    /// done): rewrites it atomically as the header and the kept rows of
    /// earlier epochs, then opens it for appending.
    fn open(path: &Path, epoch: usize) -> Result<Self> {
        let io = |source| MtrnnError::Io {
            path: path.to_path_buf(),
            source,
        };
        let old = if epoch == 0 {
            String::new()
        } else {
            match std::fs::read(path) {
                Ok(bytes) => String::from_utf8_lossy(&bytes).into_owned(),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
                Err(e) => return Err(io(e)),
            }
        };
        let (rows, elapsed_before) = kept_rows(&old, epoch);
        let mut text = String::with_capacity(old.len() + CSV_HEADER.len() + 1);
        for line in std::iter::once(CSV_HEADER).chain(rows) {
            text.push_str(line);
            text.push('\n');
        }
        crate::io::atomic_write(path, text.as_bytes())?;
        let file = OpenOptions::new().append(true).open(path).map_err(io)?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
            elapsed_before,
        })
    }

    /// Appends the row of one epoch, as one write, and flushes it.
    fn write(&mut self, s: &EpochStats, elapsed: f64) -> Result<()> {
        let line = format!(
            "{},{:e},{},{:e},{:.3}\n",
            s.epoch,
            s.train_loss,
            s.val_loss.map_or(String::new(), |v| format!("{v:e}")),
            s.grad_norm,
            self.elapsed_before + elapsed
        );
        self.file
            .write_all(line.as_bytes())
            .and_then(|()| self.file.flush())
            .map_err(|source| MtrnnError::Io {
                path: self.path.clone(),
                source,
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::MtrnnConfig;

    fn trainer(batch_size: Option<usize>) -> Trainer<f32> {
        let model = Mtrnn::<f32>::new(MtrnnConfig::three_level(2, 3, 2, 1.0, 2.0, 4.0), 1).unwrap();
        let cfg = TrainConfig {
            batch_size,
            seed: 5,
            ..Default::default()
        };
        Trainer::new(model, cfg).unwrap()
    }

    /// Nine long sequences (30 steps) and five short ones (8 steps).
    fn mixed_lengths() -> Vec<Sequence<f32>> {
        (0..14)
            .map(|i| {
                let len = if i % 3 == 0 || i < 6 { 30 } else { 8 };
                Sequence::new(vec![0.5; len * 2], 2).unwrap()
            })
            .collect()
    }

    #[test]
    fn mini_batches_are_even_in_size_and_in_their_share_of_each_length() {
        let data = mixed_lengths();
        let long = data.iter().filter(|s| s.len() == 30).count();
        assert_eq!(long, 9);
        let t = trainer(Some(4));
        let a = t.epoch_batches(&data, 3);
        // ceil(14 / 4) = 4 batches of 4, 4, 3, 3 sequences.
        let sizes: Vec<usize> = a.iter().map(Vec::len).collect();
        assert_eq!(sizes, [4, 4, 3, 3]);
        // Every sequence exactly once.
        let mut all: Vec<usize> = a.iter().flatten().copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..14).collect::<Vec<_>>());
        for b in &a {
            // Longest first, and the nine long ones spread 3, 2, 2, 2.
            assert!(
                b.windows(2).all(|w| data[w[0]].len() >= data[w[1]].len()),
                "{b:?}"
            );
            let n_long = b.iter().filter(|&&i| data[i].len() == 30).count();
            assert!((2..=3).contains(&n_long), "{b:?}");
        }
        // Seeded per epoch: the same epoch deals the same batches, another
        // epoch (almost surely) others.
        assert_eq!(a, t.epoch_batches(&data, 3));
        assert_ne!(a, t.epoch_batches(&data, 4));
    }

    #[test]
    fn without_a_batch_size_or_with_one_as_large_as_the_data_there_is_one_batch_in_order() {
        let data = mixed_lengths();
        for bs in [None, Some(14), Some(100)] {
            let b = trainer(bs).epoch_batches(&data, 0);
            assert_eq!(b, vec![(0..14).collect::<Vec<_>>()], "{bs:?}");
        }
    }
}
