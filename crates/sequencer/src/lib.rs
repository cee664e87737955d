//! The instruction-phase sequencer of the motion-switching project.
//!
//! Each subtask of a task starts with an *instruction phase* (20 steps by
//! default, the robot held at its home pose, a point attractor where the
//! network branches), during which a one-hot instruction may be on, followed
//! by a *behaviour phase* (132 steps). A *pattern* is a list of
//! (subtask, instruction); Table I of Suzuki, Mori & Ogata is the default
//! [`TaskSet`]. This crate turns that description into data and arithmetic:
//!
//! * [`Instruction`] and [`Vocabulary`] (Right, Left, Up, or any other
//!   names), [`InstructionWindow`] (start, length, optional cosine ramp);
//! * [`Subtask`], [`Pattern`], [`TaskSet`] (serde; [`TaskSet::table_one`]);
//! * [`Schedule`]: for any step, the subtask, phase, step within them and
//!   instruction vector;
//! * [`ChannelLayout`]: named channel groups (default 27 channels: joints
//!   12, grippers 2, image features 10, instruction 3);
//! * [`Recording`], [`Assembler`], [`DatasetBuilder`]: join per-subtask
//!   recordings into sequences by pattern;
//! * [`Normaliser`]: per-channel min-max to `[0.1, 0.9]` with widening, its
//!   inverse, and serialisation;
//! * [`Dataset`]: safetensors storage with JSON metadata, and EIPL-style
//!   `.npy` import/export through [`npy`];
//! * [`ScriptedSource`] and [`ChannelSource`]: the concrete instruction
//!   sources. The controller crate owns the `InstructionSource` trait and
//!   adapts these two to it; both offer
//!   `instruction(&mut self, step) -> Result<Option<Cue>>` and
//!   `vector(&mut self, step) -> Result<Vec<f32>>`, and end with
//!   [`Error::SourceEnded`].
//!
//! The crate depends on no other crate of the workspace. Every failure is a
//! [`Error`] that names what is wrong; nothing panics on bad input. Files
//! are written atomically (temporary file in the same directory, then
//! rename).
//!
//! # Example
//!
//! ```
//! use sequencer::{
//!     ChannelLayout, DatasetBuilder, Normaliser, NormaliserConfig, Phase, Recording,
//!     ScriptedSource, SequenceMeta, TaskSet,
//! };
//!
//! # fn main() -> sequencer::Result<()> {
//! let tasks = TaskSet::table_one();
//! let schedule = tasks.schedule("pattern1")?; // A-B-C-D
//! assert_eq!(schedule.len(), 608);
//!
//! let at = schedule.at(160)?;
//! assert_eq!((at.subtask, at.phase, at.step_in_phase), ("B", Phase::Instruction, 8));
//! assert_eq!(schedule.instruction_vector(160)?, [0.0, 1.0, 0.0]); // Left
//! assert_eq!(schedule.instruction_vector(200)?, [0.0, 0.0, 0.0]); // behaviour
//!
//! // Join four 132-step behaviour recordings into one 608-step sequence.
//! // (Here without image features: the CAE adds them later.)
//! let layout = ChannelLayout::nextage().without(&[ChannelLayout::IMAGE])?;
//! let recordings: Vec<Recording> = schedule
//!     .segments()
//!     .iter()
//!     .map(|seg| {
//!         let joints = (0..132 * 12).map(|i| (i % 97) as f32 * 0.01).collect();
//!         Recording::new(seg.subtask.clone(), 132)
//!             .with_group("joints", 12, joints)?
//!             .with_group("grippers", 2, vec![0.0; 132 * 2])
//!     })
//!     .collect::<sequencer::Result<_>>()?;
//! let mut builder = DatasetBuilder::new(layout);
//! builder.push(SequenceMeta::new(schedule.clone()).with_seed(7), &recordings)?;
//! let dataset = builder.build()?;
//! assert_eq!((dataset.len(), dataset.steps(), dataset.width()), (1, 608, 17));
//!
//! // Normalise into [0.1, 0.9] and back.
//! let norm: Normaliser = dataset.fit_normaliser(&NormaliserConfig::default())?;
//! let y = dataset.normalised(&norm)?;
//! assert!(y.iter().all(|v| (0.1 - 1e-6..=0.9 + 1e-6).contains(v)));
//! let x = norm.denormalise(&y)?;
//! assert!(x.iter().zip(dataset.values()).all(|(a, b)| (a - b).abs() < 1e-4));
//!
//! // What the controller asks at each step.
//! let mut source = ScriptedSource::new(schedule);
//! assert_eq!(source.vector(3)?, [1.0, 0.0, 0.0]); // A: Right
//! assert!(source.instruction(608).is_err()); // past the script's end
//! # Ok(())
//! # }
//! ```

#![deny(missing_docs)]
#![forbid(unsafe_code)]

mod assembly;
mod dataset;
mod error;
mod instruction;
mod io;
mod layout;
mod normaliser;
pub mod npy;
mod schedule;
mod source;
mod task;

pub use assembly::{Assembler, DatasetBuilder, Recording, Sequence};
pub use dataset::{
    Dataset, DatasetMeta, EiplFiles, Frames, ObjectPosition, SequenceMeta, DATASET_FORMAT,
};
pub use error::{Error, Result};
pub use instruction::{write_cue, Cue, Instruction, InstructionWindow, Vocabulary};
pub use layout::{ChannelGroup, ChannelLayout};
pub use normaliser::{Normaliser, NormaliserConfig, NORMALISER_FORMAT};
pub use schedule::{Schedule, Segment, StepInfo};
pub use source::{ChannelSource, Cycle, EndReason, Pick, ScriptReport, ScriptedSource, Wait};
/// The README's example, compiled and run as a doc test.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;

pub use task::{
    Pattern, PatternStep, Phase, Role, Subtask, TaskSet, DEFAULT_BEHAVIOUR_STEPS,
    DEFAULT_INSTRUCTION_STEPS,
};
