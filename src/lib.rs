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
