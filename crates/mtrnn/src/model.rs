//! The weights ([`Mtrnn`]), the running state ([`State`]), one step, and
//! closed-loop generation.

use std::ops::Range;
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::MtrnnConfig;
use crate::data::{check_vec, MixSchedule, Sequence};
use crate::engine::{self, Workspace};
use crate::error::{MtrnnError, Result};
use crate::float::Float;

/// Neuron counts are padded to a multiple of this inside the kernels.
pub(crate) const PAD: usize = 16;

/// Names and index ranges of the neuron groups, shared by states and
/// generations.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupLayout {
    groups: Vec<(String, Range<usize>)>,
}

impl GroupLayout {
    fn new(config: &MtrnnConfig) -> Self {
        let mut start = 0;
        let groups = config
            .groups
            .iter()
            .map(|g| {
                let r = start..start + g.size;
                start += g.size;
                (g.name.clone(), r)
            })
            .collect();
        Self { groups }
    }

    /// The range of group `name`.
    pub fn range(&self, name: &str) -> Result<Range<usize>> {
        self.groups
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, r)| r.clone())
            .ok_or_else(|| MtrnnError::UnknownGroup(name.to_string()))
    }

    /// Group names in order (IO first).
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.groups.iter().map(|(n, _)| n.as_str())
    }
}

/// Which initial state a run starts from.
#[derive(Clone, Debug, PartialEq)]
pub enum InitialState<T> {
    /// The learned initial state of training sequence `i` (0 for a model
    /// with a shared initial state).
    Learned(usize),
    /// The mean of all learned initial states (the shared one, for a shared
    /// model).
    Mean,
    /// An explicit internal state u(0) for all `N` neurons (the IO part is
    /// ignored), for example one found by [`crate::recognise`].
    Custom(Vec<T>),
}

/// Kernel-friendly copies of the weights, rebuilt whenever they change.
#[derive(Clone, Debug)]
pub(crate) struct Dense<T> {
    /// Padded neuron count.
    pub np: usize,
    /// `wt[j * np + i] = W[i][j]` for sources `j < n`.
    pub wt: Vec<T>,
    /// `w[i * np + j] = W[i][j]` for targets `i < n`.
    pub w: Vec<T>,
    /// Bias, padded with zeros.
    pub bias: Vec<T>,
    /// Leak `1 - 1/tau`, padded with zeros.
    pub a: Vec<T>,
    /// `1/tau`, padded with zeros (so pad neurons never move).
    pub beta: Vec<T>,
}

/// The network: configuration, weights, biases, time constants and learned
/// initial states.
///
/// `W[i][j]` (row = target `i`, column = source `j`) is zero wherever the
/// configuration's block mask has no connection, and stays zero in training.
#[derive(Clone, Debug)]
pub struct Mtrnn<T: Float = f32> {
    pub(crate) config: MtrnnConfig,
    pub(crate) n: usize,
    pub(crate) n_io: usize,
    pub(crate) w: Vec<T>,
    pub(crate) bias: Vec<T>,
    pub(crate) tau: Vec<T>,
    pub(crate) mask: Vec<bool>,
    pub(crate) init_mask: Vec<bool>,
    pub(crate) u0: Vec<T>,
    pub(crate) layout: Arc<GroupLayout>,
    pub(crate) dense: Dense<T>,
}

impl<T: Float> Mtrnn<T> {
    /// A freshly initialised network: weights uniform in
    /// `+-weight_scale / sqrt(fan_in)` on the connected blocks, zero biases
    /// and zero initial states, all drawn from `seed`.
    pub fn new(config: MtrnnConfig, seed: u64) -> Result<Self> {
        config.validate()?;
        let n = config.total_neurons();
        let mask = config.mask()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut w = vec![T::ZERO; n * n];
        for i in 0..n {
            let fan_in = mask[i * n..(i + 1) * n].iter().filter(|&&m| m).count();
            if fan_in == 0 {
                continue;
            }
            let limit = config.weight_scale / (fan_in as f64).sqrt();
            for j in 0..n {
                if mask[i * n + j] {
                    w[i * n + j] = T::from_f64(rng.random_range(-1.0..=1.0) * limit);
                }
            }
        }
        let rows = config.init_rows();
        Self::from_parts(config, w, vec![T::ZERO; n], vec![T::ZERO; rows * n])
    }

    /// Builds a network from explicit parameters, checking every shape and
    /// value. `w` is `N x N` row-major (row = target), `u0` is
    /// `init_rows x N`. Weights outside the mask must be zero.
    pub fn from_parts(config: MtrnnConfig, w: Vec<T>, bias: Vec<T>, u0: Vec<T>) -> Result<Self> {
        config.validate()?;
        let n = config.total_neurons();
        let n_io = config.io_size();
        let mask = config.mask()?;
        check_vec(&w, n * n, "weights")?;
        check_vec(&bias, n, "bias")?;
        check_vec(&u0, config.init_rows() * n, "initial states")?;
        if let Some(idx) = (0..n * n).find(|&k| !mask[k] && w[k] != T::ZERO) {
            return Err(MtrnnError::Invalid(format!(
                "weight [{}][{}] is {:?} but the connectivity mask has no such connection",
                idx / n,
                idx % n,
                w[idx]
            )));
        }
        let mut tau = Vec::with_capacity(n);
        for g in &config.groups {
            tau.extend(std::iter::repeat_n(T::from_f64(g.tau), g.size));
        }
        let mut init_mask = vec![false; n];
        for name in &config.learnable_init {
            for i in config.group_range(name)? {
                init_mask[i] = true;
            }
        }
        let layout = Arc::new(GroupLayout::new(&config));
        let np = n.div_ceil(PAD) * PAD;
        let dense = Dense {
            np,
            wt: Vec::new(),
            w: Vec::new(),
            bias: Vec::new(),
            a: Vec::new(),
            beta: Vec::new(),
        };
        let mut m = Self {
            config,
            n,
            n_io,
            w,
            bias,
            tau,
            mask,
            init_mask,
            u0,
            layout,
            dense,
        };
        m.rebuild();
        Ok(m)
    }

    /// Puts a whole parameter set `[weights, bias, init_u]` (model layout,
    /// as the trainer keeps its best and averaged sets) in place.
    pub(crate) fn set_parameters(&mut self, [w, bias, u0]: [Vec<T>; 3]) {
        self.w = w;
        self.bias = bias;
        self.u0 = u0;
        self.rebuild();
    }

    /// Refreshes the kernel copies after a parameter change.
    pub(crate) fn rebuild(&mut self) {
        let (n, np) = (self.n, self.dense.np);
        let d = &mut self.dense;
        d.wt.clear();
        d.wt.resize(n * np, T::ZERO);
        d.w.clear();
        d.w.resize(n * np, T::ZERO);
        for i in 0..n {
            for j in 0..n {
                let v = self.w[i * n + j];
                d.wt[j * np + i] = v;
                d.w[i * np + j] = v;
            }
        }
        d.bias = pad(&self.bias, np);
        d.beta = pad(
            &self.tau.iter().map(|&t| T::ONE / t).collect::<Vec<_>>(),
            np,
        );
        d.a = pad(
            &self
                .tau
                .iter()
                .map(|&t| T::ONE - T::ONE / t)
                .collect::<Vec<_>>(),
            np,
        );
    }

    /// The configuration.
    pub fn config(&self) -> &MtrnnConfig {
        &self.config
    }

    /// Total neuron count `N`.
    pub fn neurons(&self) -> usize {
        self.n
    }

    /// Input / output width (the IO group size).
    pub fn io_size(&self) -> usize {
        self.n_io
    }

    /// Group names and ranges.
    pub fn layout(&self) -> &GroupLayout {
        &self.layout
    }

    /// The `N x N` weights, row = target, column = source.
    pub fn weights(&self) -> &[T] {
        &self.w
    }

    /// The connectivity mask, same layout as [`Mtrnn::weights`].
    pub fn mask(&self) -> &[bool] {
        &self.mask
    }

    /// Biases, one per neuron.
    pub fn bias(&self) -> &[T] {
        &self.bias
    }

    /// Time constants, one per neuron.
    pub fn taus(&self) -> &[T] {
        &self.tau
    }

    /// The learned initial internal states, `init_rows x N` row-major.
    pub fn initial_states(&self) -> &[T] {
        &self.u0
    }

    /// Which neurons have a learnable initial state.
    pub fn learnable_init_mask(&self) -> &[bool] {
        &self.init_mask
    }

    /// Number of trainable scalars (masked weights, biases, learnable
    /// initial-state entries).
    pub fn num_params(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
            + self.n
            + self.init_mask.iter().filter(|&&m| m).count() * self.config.init_rows()
    }

    /// Replaces the weights (checked like [`Mtrnn::from_parts`]).
    pub fn set_weights(&mut self, w: Vec<T>) -> Result<()> {
        let m = Self::from_parts(self.config.clone(), w, self.bias.clone(), self.u0.clone())?;
        *self = m;
        Ok(())
    }

    /// Replaces the initial-state table (`init_rows x N`).
    pub fn set_initial_states(&mut self, u0: Vec<T>) -> Result<()> {
        check_vec(&u0, self.config.init_rows() * self.n, "initial states")?;
        self.u0 = u0;
        Ok(())
    }

    /// Converts the network to another float type.
    pub fn convert<U: Float>(&self) -> Mtrnn<U> {
        let cv = |v: &[T]| {
            v.iter()
                .map(|x| U::from_f64(x.to_f64()))
                .collect::<Vec<U>>()
        };
        Mtrnn::from_parts(
            self.config.clone(),
            cv(&self.w),
            cv(&self.bias),
            cv(&self.u0),
        )
        .expect("a valid model converts to a valid model")
    }

    /// The full internal state u(0) (length `N`) an [`InitialState`] stands
    /// for.
    pub fn initial_u(&self, init: &InitialState<T>) -> Result<Vec<T>> {
        let n = self.n;
        let rows = self.config.init_rows();
        match init {
            InitialState::Learned(i) => {
                if *i >= rows {
                    return Err(MtrnnError::Invalid(format!(
                        "initial state {i} requested but the model has {rows}"
                    )));
                }
                Ok(self.u0[i * n..(i + 1) * n].to_vec())
            }
            InitialState::Mean => {
                let mut u = vec![T::ZERO; n];
                for r in 0..rows {
                    for (k, v) in u.iter_mut().enumerate() {
                        *v += self.u0[r * n + k];
                    }
                }
                let inv = T::ONE / T::from_f64(rows as f64);
                u.iter_mut().for_each(|v| *v *= inv);
                Ok(u)
            }
            InitialState::Custom(u) => {
                check_vec(u, n, "custom initial state")?;
                Ok(u.clone())
            }
        }
    }

    /// A running state at t = 0.
    pub fn initial_state(&self, init: &InitialState<T>) -> Result<State<T>> {
        let np = self.dense.np;
        let mut u = self.initial_u(init)?;
        u.resize(np, T::ZERO);
        let mut y = u.clone();
        T::sigmoid_inplace(&mut y);
        Ok(State {
            u,
            y,
            x: vec![T::ZERO; np],
            pre: vec![T::ZERO; np],
            n: self.n,
            n_io: self.n_io,
            t: 0,
            layout: self.layout.clone(),
        })
    }

    /// One step of eq. 1: feeds `input` (the IO input x(t), `io_size`
    /// values, already mixed by the caller) and the context activations,
    /// updates every neuron's internal state, and returns the new IO
    /// activations y(t+1), the prediction of the next observation.
    pub fn step<'s>(&self, state: &'s mut State<T>, input: &[T]) -> Result<&'s [T]> {
        self.check_state(state)?;
        check_vec(input, self.n_io, "step input")?;
        state.x[..self.n_io].copy_from_slice(input);
        Ok(self.advance(state))
    }

    /// Like [`Mtrnn::step`], mixing the input itself:
    /// `x = r * y(t) + (1 - r) * observed` per channel, where `y(t)` is the
    /// state's current IO output (the observation alone at t = 0). Does not
    /// allocate.
    pub fn step_mixed<'s>(
        &self,
        state: &'s mut State<T>,
        observed: &[T],
        r: &[T],
    ) -> Result<&'s [T]> {
        self.check_state(state)?;
        check_vec(observed, self.n_io, "observed input")?;
        check_vec(r, self.n_io, "mix ratios")?;
        for k in 0..self.n_io {
            state.x[k] = if state.t > 0 {
                r[k] * state.y[k] + (T::ONE - r[k]) * observed[k]
            } else {
                observed[k]
            };
        }
        Ok(self.advance(state))
    }

    fn check_state(&self, state: &State<T>) -> Result<()> {
        if state.n != self.n {
            return Err(MtrnnError::Shape {
                what: "state".into(),
                expected: format!("{} neurons", self.n),
                got: format!("{} neurons", state.n),
            });
        }
        Ok(())
    }

    /// Eq. 1 for one step, with the IO input already in `state.x`.
    fn advance<'s>(&self, state: &'s mut State<T>) -> &'s [T] {
        let (n, n_io, np) = (self.n, self.n_io, self.dense.np);
        state.x[n_io..n].copy_from_slice(&state.y[n_io..n]);
        state.pre.copy_from_slice(&self.dense.bias);
        T::gemm_acc(
            1,
            np,
            n,
            &state.x,
            np,
            1,
            &self.dense.wt,
            np,
            &mut state.pre,
            np,
        );
        let d = &self.dense;
        for k in 0..np {
            state.u[k] = d.a[k] * state.u[k] + d.beta[k] * state.pre[k];
        }
        state.y.copy_from_slice(&state.u);
        T::sigmoid_inplace(&mut state.y);
        state.t += 1;
        &state.y[..n_io]
    }

    /// Runs the network over `observed` (length `T`) from `init`, mixing
    /// predictions into the input according to `mix`, and returns the
    /// predictions for t = 1..T and every neuron's activation for t = 0..T.
    /// Closed-loop generation is `MixSchedule::closed_loop(&["instruction"])`:
    /// the observed sequence then only supplies the first frame and the
    /// external channels.
    pub fn generate(
        &self,
        init: &InitialState<T>,
        observed: &Sequence<T>,
        mix: &MixSchedule,
    ) -> Result<Generation<T>> {
        let mut out = self.forward_batch(
            std::slice::from_ref(observed),
            std::slice::from_ref(init),
            mix,
        )?;
        Ok(out.remove(0))
    }

    /// [`Mtrnn::generate`] over many sequences at once, batched so that each
    /// step is one small matrix product, and split across threads.
    pub fn forward_batch(
        &self,
        seqs: &[Sequence<T>],
        inits: &[InitialState<T>],
        mix: &MixSchedule,
    ) -> Result<Vec<Generation<T>>> {
        if seqs.len() != inits.len() {
            return Err(MtrnnError::Shape {
                what: "initial states for a batch".into(),
                expected: format!("{} (one per sequence)", seqs.len()),
                got: inits.len().to_string(),
            });
        }
        for (i, s) in seqs.iter().enumerate() {
            if s.width() != self.n_io {
                return Err(MtrnnError::Shape {
                    what: format!("sequence {i}"),
                    expected: format!("{} channels", self.n_io),
                    got: format!("{} channels", s.width()),
                });
            }
        }
        let mix = mix.resolve::<T>(&self.config)?;
        let u0s = inits
            .iter()
            .map(|i| self.initial_u(i))
            .collect::<Result<Vec<_>>>()?;
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let chunk = seqs.len().div_ceil(threads.clamp(1, seqs.len().max(1)));
        let mut results: Vec<Generation<T>> = Vec::with_capacity(seqs.len());
        let run = |idx: Range<usize>| -> Vec<Generation<T>> {
            let refs: Vec<&Sequence<T>> = seqs[idx.clone()].iter().collect();
            let mut ws = Workspace::new();
            let u0 = engine::stack_u0(self, &u0s[idx]);
            engine::forward(self, &mut ws, &refs, &u0, &mix, None, None);
            engine::extract_generations(self, &ws, &refs)
        };
        let ranges: Vec<Range<usize>> = (0..seqs.len())
            .step_by(chunk.max(1))
            .map(|s| s..(s + chunk).min(seqs.len()))
            .collect();
        if ranges.len() <= 1 {
            for r in ranges {
                results.extend(run(r));
            }
        } else {
            let parts: Vec<Vec<Generation<T>>> = std::thread::scope(|scope| {
                let handles: Vec<_> = ranges[1..]
                    .iter()
                    .map(|r| {
                        let r = r.clone();
                        scope.spawn(move || run(r))
                    })
                    .collect();
                let mut parts = vec![run(ranges[0].clone())];
                for h in handles {
                    parts.push(h.join().expect("forward worker panicked"));
                }
                parts
            });
            results.extend(parts.into_iter().flatten());
        }
        Ok(results)
    }
}

fn pad<T: Float>(v: &[T], np: usize) -> Vec<T> {
    let mut p = v.to_vec();
    p.resize(np, T::ZERO);
    p
}

/// The running state of a network: every neuron's internal state u and
/// activation sigmoid(u), readable by group name.
#[derive(Clone, Debug)]
pub struct State<T> {
    pub(crate) u: Vec<T>,
    pub(crate) y: Vec<T>,
    x: Vec<T>,
    pre: Vec<T>,
    n: usize,
    n_io: usize,
    t: usize,
    layout: Arc<GroupLayout>,
}

/// One group's slice of a [`State`].
#[derive(Clone, Copy, Debug)]
pub struct GroupState<'a, T> {
    /// Internal states u.
    pub u: &'a [T],
    /// Activations sigmoid(u).
    pub activation: &'a [T],
}

impl<T: Float> State<T> {
    /// Internal states of all `N` neurons.
    pub fn u(&self) -> &[T] {
        &self.u[..self.n]
    }

    /// Activations of all `N` neurons.
    pub fn activations(&self) -> &[T] {
        &self.y[..self.n]
    }

    /// The IO activations: the current prediction.
    pub fn output(&self) -> &[T] {
        &self.y[..self.n_io]
    }

    /// Steps taken since the initial state.
    pub fn steps(&self) -> usize {
        self.t
    }

    /// One group's u and activation.
    pub fn group(&self, name: &str) -> Result<GroupState<'_, T>> {
        let r = self.layout.range(name)?;
        Ok(GroupState {
            u: &self.u[r.clone()],
            activation: &self.y[r],
        })
    }

    /// Overwrites one group's internal state (activations follow).
    pub fn set_group_u(&mut self, name: &str, u: &[T]) -> Result<()> {
        let r = self.layout.range(name)?;
        check_vec(u, r.len(), &format!("state of group `{name}`"))?;
        self.u[r.clone()].copy_from_slice(u);
        self.y[r.clone()].copy_from_slice(u);
        T::sigmoid_inplace(&mut self.y[r]);
        Ok(())
    }

    /// The whole state as one flat vector `[u (N), activation (N), t]` for
    /// saving; see [`State::restore`].
    pub fn snapshot(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self.u().iter().map(|x| x.to_f64()).collect();
        v.extend(self.activations().iter().map(|x| x.to_f64()));
        v.push(self.t as f64);
        v
    }

    /// Restores a [`State::snapshot`].
    pub fn restore(&mut self, snap: &[f64]) -> Result<()> {
        let n = self.n;
        if snap.len() != 2 * n + 1 {
            return Err(MtrnnError::Shape {
                what: "state snapshot".into(),
                expected: format!("{} values", 2 * n + 1),
                got: format!("{} values", snap.len()),
            });
        }
        crate::error::check_finite(snap, "state snapshot")?;
        for k in 0..n {
            self.u[k] = T::from_f64(snap[k]);
            self.y[k] = T::from_f64(snap[n + k]);
        }
        self.t = snap[2 * n] as usize;
        Ok(())
    }
}

/// The result of running a network over a sequence.
#[derive(Clone, Debug)]
pub struct Generation<T> {
    pub(crate) predictions: Vec<T>,
    pub(crate) activations: Vec<T>,
    pub(crate) len: usize,
    pub(crate) n: usize,
    pub(crate) n_io: usize,
    pub(crate) layout: Arc<GroupLayout>,
}

impl<T: Float> Generation<T> {
    /// Number of time steps `T` (activations exist for t = 0..T).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether there are no steps (never: a generation has at least t = 0).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The prediction y(t) of observation t, for t in 1..T.
    pub fn prediction(&self, t: usize) -> Option<&[T]> {
        if t == 0 || t >= self.len {
            return None;
        }
        Some(&self.predictions[(t - 1) * self.n_io..t * self.n_io])
    }

    /// All predictions for t = 1..T as a sequence (`None` when T = 1).
    pub fn predictions(&self) -> Option<Sequence<T>> {
        Sequence::new(self.predictions.clone(), self.n_io).ok()
    }

    /// Activations of all neurons at step t.
    pub fn activation(&self, t: usize) -> Option<&[T]> {
        (t < self.len).then(|| &self.activations[t * self.n..(t + 1) * self.n])
    }

    /// The trajectory of one group's activations, one row per step.
    pub fn group_trajectory(&self, name: &str) -> Result<Vec<Vec<T>>> {
        let r = self.layout.range(name)?;
        Ok((0..self.len)
            .map(|t| self.activations[t * self.n + r.start..t * self.n + r.end].to_vec())
            .collect())
    }

    /// Mean squared error of the predictions against `observed` over
    /// t = 1..T, on the channels in `channels`.
    pub fn mse(&self, observed: &Sequence<T>, channels: Range<usize>) -> Result<f64> {
        if observed.len() != self.len || observed.width() != self.n_io || channels.end > self.n_io {
            return Err(MtrnnError::Shape {
                what: "observed sequence for MSE".into(),
                expected: format!("{} steps x {} channels", self.len, self.n_io),
                got: format!("{} steps x {} channels", observed.len(), observed.width()),
            });
        }
        let mut sum = 0.0;
        let mut count = 0usize;
        for t in 1..self.len {
            let p = self.prediction(t).unwrap_or(&[]);
            for c in channels.clone() {
                let d = p[c].to_f64() - observed.row(t)[c].to_f64();
                sum += d * d;
                count += 1;
            }
        }
        Ok(if count == 0 { 0.0 } else { sum / count as f64 })
    }
}
