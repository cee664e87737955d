//! A simulated shirt-folding cell for a two-armed Kawada Nextage: the data
//! side of the motion-switching project (after Suzuki, Mori & Ogata,
//! *Motion Switching with Sensory and Instruction Signals by designing
//! Dynamical Systems using Deep Neural Network*).
//!
//! * [`World`]: a table in front of the robot (kinematics from the
//!   [`nextage`] crate), a short-sleeved shirt as a particle mesh
//!   ([`Cloth`]), grippers that fold it, and a perspective head camera
//!   rendered by a small software rasteriser ([`World::render`]). A closed
//!   gripper that starts within the grasp radius of the cloth holds the
//!   nearest particles; while it moves, the cloth on the grasped side of
//!   the perpendicular bisector of its grasp start and its current
//!   projected position is folded over; the fold stays when it lets go;
//!   layers stack and later folds carry earlier ones. A gripper that closes
//!   too far from the cloth grasps nothing. Grasp slips can be injected
//!   ([`World::inject_slip`], [`World::set_slip_chance`]).
//! * [`Demonstrator`]: the teacher. For any [`Subtask`] (A-E) and shirt
//!   position it reads grasp points from the cloth's current state, plans
//!   home -> pre-grasp -> descend -> close -> fold arc -> lower -> release
//!   -> lift -> home with minimum-jerk timing, solves IK at every step and
//!   adds seeded human-like jitter.
//! * [`Judge`]: a subtask succeeds when the cloth after the robot's motion
//!   matches what the nominal demonstrator reaches from the same start
//!   ([`SuccessCriteria`]: silhouette IoU and particle displacement); a
//!   trial when all its subtasks do, in order.
//! * [`record`]: whole demonstrated sequences with camera frames, and the
//!   paper's training and test sets ([`DatasetPlan`]).
//! * Positions: [`training_positions`] (4) and [`test_positions`] (the 4
//!   plus 2 between them).
//!
//! Frames: WAIST (x forward, y left, z up), metres and radians; joint
//! vectors are RARM 0-5 then LARM 0-5, grippers `[right, left]` from 0
//! (open) to 1 (closed). The crate holds no learning code; the
//! `controller` crate adapts [`World`] to its robot and camera roles.
//!
//! # Example
//!
//! ```
//! use foldsim::{training_positions, Judge, Subtask, SuccessCriteria, World, WorldConfig};
//!
//! let p1 = &training_positions()[0];
//! let mut world = World::new(WorldConfig::default(), p1)?;
//! let start = world.snapshot();
//!
//! // The demonstrator folds the left sleeve (subtask A), with jitter seed 7.
//! let demo = world.demonstrator().plan(Subtask::A, world.cloth(), Some(7))?;
//! assert_eq!(demo.len(), 132);
//! for (q, g) in demo.joints.iter().zip(&demo.grippers) {
//!     world.command(q, g)?;
//! }
//! let frame = world.render(); // 112 x 112 RGB from the head camera
//! assert_eq!((frame.width(), frame.height()), (112, 112));
//!
//! // The fold matches the nominal demonstration from the same start.
//! let mut judge = Judge::for_world(&world, SuccessCriteria::default())?;
//! let verdict = judge.subtask(Subtask::A, &start, &world.snapshot())?;
//! assert!(verdict.success, "{verdict:?}");
//!
//! // Closing the grippers far above the cloth folds nothing.
//! let before = world.cloth().clone();
//! world.command(demo.joints.last().unwrap(), &[1.0, 1.0])?;
//! assert_eq!(world.cloth(), &before);
//! # Ok::<(), foldsim::Error>(())
//! ```
#![deny(missing_docs)]
#![forbid(unsafe_code)]

mod cell;
mod cloth;
mod demo;
mod error;
mod judge;
pub mod record;
mod render;
mod serde_arm;
mod shirt;
mod subtask;
mod world;

pub use cell::{CellConfig, FoldLine, GraspConfig};
pub use cloth::{Cloth, Landmarks, Part, Silhouette, ON_LINE};
pub use demo::{
    home_joints, min_jerk, DemoConfig, Demonstration, Demonstrator, FoldPlan, JitterConfig,
    PhaseSteps, PlannedGrasp,
};
pub use error::{Error, Result};
pub use judge::{Comparison, Judge, OutcomeVerdict, SubtaskVerdict, SuccessCriteria, TrialVerdict};
pub use record::{
    DatasetPlan, RecordOptions, SequenceRecord, SequenceSpec, SubtaskRecord, TABLE_ONE,
};
pub use render::{scene_colours, ArmView, CameraConfig, Image};
pub use shirt::{test_positions, training_positions, ShirtPosition, ShirtSpec};
pub use subtask::Subtask;
pub use world::{
    GraspEvent, GraspEventKind, Slip, SlipChance, SlipMode, Snapshot, World, WorldConfig,
};

/// Re-export of the kinematics crate used in the public API.
pub use nextage;

/// The README's example, compiled and run as a doc test.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
struct ReadmeDoctests;
