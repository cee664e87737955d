//! # cae
//!
//! The convolutional autoencoder of the motion-switching project (Table II
//! of Suzuki, Mori & Ogata): it turns each 112 x 112 RGB head-camera frame
//! into 10 image features in (0, 1) for the MTRNN.
//!
//! * [`Cae`], [`CaeConfig`]: the model (encoder conv 3 -> 64 -> 32 -> 16 with
//!   batch norm and ReLU, fc 3136 -> 1000 -> 10, sigmoid; mirrored decoder),
//!   batched feature extraction, reconstruction error, safetensors weights.
//! * [`ops`], [`nn`]: the fast CPU kernels (conv2d, conv-transpose2d,
//!   linear, batch norm, MSE) as candle custom ops with backward passes, and
//!   layers with candle's `Module` API that run them or candle's stock ops.
//! * [`Trainer`], [`TrainConfig`], [`Augment`], [`Adam`]: training with
//!   augmentation, validation, early stopping, CSV log and resumable
//!   checkpoints.
//! * [`FrameEncoder`]: a prepared, allocation-free encoder for one frame
//!   at a time (batch norm folded, weights prepacked, no candle tensors).
//! * [`NearestCentroid`]: how well features separate visual states.
//! * [`synthetic`]: labelled test frames with distinct fold-like states.
//!
//! ```
//! use cae::{Cae, CaeConfig, Frames, Split, TrainConfig, Trainer, Augment, synthetic::Scene};
//!
//! // 16 x 16 frames of six synthetic fold stages.
//! let scene = Scene::new(16, 16);
//! let (pixels, _labels) = scene.stage_frames(4, 1);
//! let frames = Frames::new(&pixels, 16, 16, 3)?;
//! let config = CaeConfig {
//!     height: 16,
//!     width: 16,
//!     conv_channels: vec![8, 8],
//!     hidden: 32,
//!     features: 4,
//!     ..CaeConfig::default()
//! };
//! let cae = Cae::new(config, 0)?;
//! let mut trainer = Trainer::new(
//!     &cae,
//!     TrainConfig { epochs: 2, batch_size: 8, progress: false, augment: Augment::none(), ..TrainConfig::default() },
//! )?;
//! let report = trainer.fit(&cae, &frames, &Split::random(frames.len(), 0.25, 0)?)?;
//! assert_eq!(report.history.len(), 2);
//! let features = cae.features(&frames, 32)?;
//! assert_eq!(features.len(), frames.len() * 4);
//! # Ok::<(), cae::Error>(())
//! ```
//!
//! Threads: the kernels use rayon's global pool (`RAYON_NUM_THREADS` sets
//! its size); a [`FrameEncoder`] owns one helper thread when that pool has
//! two or more. The library does not set a global allocator; binaries may.

#![deny(missing_docs)]

pub mod augment;
mod encoder;
pub mod error;
pub mod eval;
pub mod frames;
mod io;
mod kernels;
pub mod model;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod synthetic;
pub mod tape;
pub mod train;

pub use augment::Augment;
pub use encoder::FrameEncoder;
pub use error::{Error, Result};
pub use eval::{NearestCentroid, Separation};
pub use frames::Frames;
pub use kernels::{isa, set_isa, Isa, ISA_ENV};
pub use model::{Cae, CaeConfig, Param, ParamKind, ParamSpec, FRAME_ENCODER_MIN};
pub use nn::Kernels;
pub use ops::Activation;
pub use optim::{Adam, AdamConfig, AdamState};
pub use train::{EpochRecord, Split, TrainConfig, TrainReport, Trainer};
