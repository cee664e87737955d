//! # motion-switching
//!
//! The workspace's facade: it re-exports the libraries (so one dependency
//! brings them all) and holds the small helpers the examples share, such as
//! drawing figures.
//!
//! | crate | what it is |
//! |---|---|
//! | [`mtrnn`] | the multiple time-scale RNN: cell, generation, BPTT trainer, PCA |
//!
//! See `docs/architecture.md` for how the crates fit together.
//!
//! ```
//! use motion_switching::mtrnn::MtrnnConfig;
//! assert_eq!(MtrnnConfig::default().total_neurons(), 127);
//! ```

#![deny(missing_docs)]

pub use mtrnn;

pub mod dynamics;
pub mod figures;
pub mod plot;
