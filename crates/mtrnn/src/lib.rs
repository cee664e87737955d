//! # mtrnn
//!
//! A multiple time-scale recurrent neural network (MTRNN, Yamashita and Tani
//! 2008), as used by Suzuki, Mori and Ogata for motion switching with sensory
//! and instruction signals. It knows nothing of images or robots: it learns
//! and generates sequences of values in (0, 1).
//!
//! ## The model (the paper's eq. 1)
//!
//! Neurons come in named groups, each with its own time constant tau (the
//! default is IO 27 / tau 1, Cf 80 / tau 5, Cs 20 / tau 70). Every neuron is
//! a leaky integrator,
//!
//! `u_i(t) = (1 - 1/tau_i) u_i(t-1) + (1/tau_i) (sum_j w_ij x_j(t-1) + b_i)`,
//!
//! with activations `sigmoid(u)`; the IO activations are the outputs. `x`
//! is the input for IO sources and the activation for context sources. The
//! IO input mixes prediction and observation per channel,
//! `x = r * y_pred(t-1) + (1 - r) * observed(t-1)` ([`MixSchedule`]), and
//! some channels (instructions) can be marked always external. Weights
//! follow a block mask ([`MtrnnConfig::connections`], Yamashita-Tani by
//! default). Initial states u(0) of chosen groups (Cs by default) are
//! learnable, shared or one per training sequence ([`InitMode`]); at test
//! time a model starts from a chosen, averaged or recognised state
//! ([`InitialState`], [`recognise`]).
//!
//! ## Quick start
//!
//! ```
//! use mtrnn::{InitialState, MixSchedule, Mtrnn, MtrnnConfig, Optimizer, Sequence, TrainConfig, Trainer};
//!
//! // A circle, 2 channels in (0, 1).
//! let rows: Vec<[f32; 2]> = (0..60)
//!     .map(|t| {
//!         let p = t as f32 * std::f32::consts::TAU / 30.0;
//!         [0.5 + 0.3 * p.cos(), 0.5 + 0.3 * p.sin()]
//!     })
//!     .collect();
//! let seq = Sequence::from_rows(&rows)?;
//! let model = Mtrnn::<f32>::new(MtrnnConfig::three_level(2, 16, 4, 1.0, 4.0, 16.0), 7)?;
//! let mut trainer = Trainer::new(model, TrainConfig {
//!     epochs: 300,
//!     optimizer: Optimizer::adam(0.01),
//!     ..Default::default()
//! })?;
//! trainer.fit(std::slice::from_ref(&seq), None)?;
//! let model = trainer.into_model();
//! // Closed loop: the network feeds itself from the first frame on.
//! let gen = model.generate(&InitialState::Learned(0), &seq, &MixSchedule::closed_loop(&[]))?;
//! assert_eq!(gen.len(), 60);
//! let mse = gen.mse(&seq, 0..2)?;
//! assert!(mse.is_finite());
//! # Ok::<(), mtrnn::MtrnnError>(())
//! ```
//!
//! ## Training speed
//!
//! The backward pass is a hand-written adjoint recursion over the stored
//! states (see the `engine` notes in the source), not a general autograd; it
//! is checked against central finite differences in f64 and against candle's
//! autograd in f32 in the test suite. Choices that make it fast:
//!
//! - sequences are batched so that each step is one small GEMM
//!   (`batch x N` by `N x N`), with an AVX-512 register-blocked micro-kernel
//!   (6 x 64 accumulators) chosen at run time, AVX2 or portable loops
//!   otherwise;
//! - the weight gradient is one large GEMM over all stored steps, not a
//!   rank-`batch` update per step;
//! - a vectorisable sigmoid (range-reduced Taylor exp, < 5e-7 relative);
//! - each mini-batch is split into `chunks` parts on their own threads,
//!   summed in a fixed order, so results are bit-identical for any thread
//!   count.
//!
//! `cargo bench -p mtrnn --bench train_epoch` times one epoch of the paper's
//! network (27/80/20, 12 sequences x 608 steps, full BPTT plus one Adam step)
//! against candle's autograd; the measured numbers are in the crate README.
//!
//! ## Files
//!
//! Models, checkpoints (with optimizer state) and caller data are
//! safetensors; see [`io`] for the tensor table, which is enough to re-run
//! the forward pass in Python from `safetensors.numpy` alone. Writes are
//! atomic.
//!
//! ## Dependencies
//!
//! `safetensors` (the file format), `serde`/`serde_json` (configs),
//! `thiserror` (errors), `rand`/`rand_chacha`/`rand_distr` (seeded,
//! version-stable random streams for bit-reproducible runs), `indicatif`
//! (the progress bar). candle is a dev-dependency only: the reference
//! oracle in the tests and the benchmark.

#![deny(missing_docs)]

pub mod analysis;
mod config;
mod data;
mod engine;
mod error;
mod float;
pub mod io;
mod model;
mod pca;
mod persist;
mod recognise;
mod train;

pub use config::{ChannelGroup, Connection, GroupConfig, InitMode, MtrnnConfig};
pub use data::{MixSchedule, MixSegment, ResolvedMix, Sequence};
pub use error::{MtrnnError, Result};
pub use float::{isa, kernel_kind, set_isa, Float, Isa, KernelKind, ISA_ENV};
pub use io::{ExtraTensor, Extras};
pub use model::{Generation, GroupLayout, GroupState, InitialState, Mtrnn, State};
pub use pca::{pca_group, GroupPca, Pca};
pub use recognise::{recognise, Recognition, RecognitionConfig};
pub use train::{
    EarlyStopping, EpochStats, Fit, Gradients, LrSchedule, Optimizer, TrainConfig, TrainReport,
    Trainer, WeightAverage,
};
