//! # motion-switching
//!
//! The workspace's facade: it re-exports the libraries (so one dependency
//! brings them all) and holds the small helpers the examples share, such as
//! drawing figures.
//!
//! | crate | what it is |
//! |---|---|
//! | [`mtrnn`] | the multiple time-scale RNN: cell, generation, BPTT trainer, PCA |
//! | [`cae`] | the convolutional autoencoder (Table II) on candle, with fast CPU kernels |
//! | [`nextage`] | the Nextage kinematic model: FK, Jacobian, IK, safety |
//! | [`sequencer`] | instruction phases, patterns, schedules, datasets, normalisation |
//! | [`foldsim`] | the simulated folding cell, demonstrator and judge |
//! | [`controller`] | the online loop and the traits it composes the others through |
//!
//! Its own modules: [`experiment`] (the folding experiment end to end, run
//! by `examples/fold_shirt.rs`; see `docs/experiment.md`), [`dynamics`]
//! (the paper's internal-dynamics claims as numbers), [`figures`] and
//! [`plot`] (Figs. 4-6). Dependencies beyond the workspace: `plotters`
//! (figures, pure Rust), `image` (PNG and GIF encoding), `clap` (the
//! examples' command lines), `indicatif` (progress bars), `anyhow`
//! (application-level errors with context), `serde_json` (reports).
//!
//! See `docs/architecture.md` for how the crates fit together.
//!
//! ```
//! use motion_switching::mtrnn::MtrnnConfig;
//! assert_eq!(MtrnnConfig::default().total_neurons(), 127);
//! ```

#![deny(missing_docs)]

pub use cae;
pub use controller;
pub use foldsim;
pub use mtrnn;
pub use nextage;
pub use sequencer;

pub mod dynamics;
pub mod experiment;
pub mod figures;
pub mod plot;
