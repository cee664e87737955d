//! # controller
//!
//! The online controller of the motion-switching project. It owns the
//! roles a run needs, as traits ([`Camera`], [`FeatureEncoder`],
//! [`Policy`], [`Robot`], [`InstructionSource`], [`Clock`]), and runs the
//! loop that turns each camera frame into a joint command:
//!
//! 1. capture (reusing the last frame when one is missing or late, up to a
//!    limit);
//! 2. encode the frame into image features;
//! 3. assemble the row: measured joints and grippers, features, and the
//!    instruction (always external), normalised;
//! 4. one policy step (closed loop on the chosen channel groups);
//! 5. denormalise;
//! 6. safety: reject NaN/Inf (hold the last safe command and stop), clamp
//!    to joint limits, cap the per-step change;
//! 7. command the robot (a rejected command is counted and the previous one
//!    stays in force).
//!
//! Every step can be recorded ([`Telemetry`]: inputs, outputs, commands,
//! Cf/Cs states, timings, fault flags) and saved for replay. The loop runs
//! in real time at a fixed period with deadline-miss counting, or as fast
//! as possible in simulation ([`Timing`]).
//!
//! Between capture and encoding a [`FrameFilter`] may prepare each new
//! frame: [`ArmMask`] masks the robot's own arms out of it, starting each
//! episode from the view without the arms that [`ClearView`] takes (the
//! arms moved out of the camera's view for one frame, and back).
//!
//! The workspace's crates take the roles through the thin adapters in
//! [`adapters`]: the MTRNN is the policy, the sequencer gives instructions
//! and scaling, `nextage` gives safety. A real robot driver implements
//! [`Robot`] and [`Camera`] the same way.
//!
//! ```
//! use controller::*;
//!
//! // A robot that reports what it was told, a camera that always has a grey
//! // frame, an encoder that averages the frame, a policy that echoes its
//! // input, and one instruction channel.
//! struct Echo(Command);
//! impl Robot for Echo {
//!     fn read(&mut self) -> Result<RobotState, DeviceError> {
//!         Ok(RobotState { joints: self.0.joints.clone(), grippers: self.0.grippers.clone() })
//!     }
//!     fn command(&mut self, c: &Command) -> Result<(), CommandError> { self.0 = c.clone(); Ok(()) }
//! }
//! struct Grey;
//! impl Camera for Grey {
//!     fn capture(&mut self) -> Result<Option<Image>, DeviceError> { Image::new(2, 2, vec![128; 12]).map(Some) }
//! }
//! struct Mean;
//! impl FeatureEncoder for Mean {
//!     fn dim(&self) -> usize { 1 }
//!     fn encode(&mut self, i: &Image, out: &mut [f32]) -> Result<(), DeviceError> {
//!         out[0] = i.data.iter().map(|&v| v as f32).sum::<f32>() / (255.0 * i.data.len() as f32);
//!         Ok(())
//!     }
//! }
//! struct Same;
//! impl Policy for Same {
//!     fn width(&self) -> usize { 4 }
//!     fn reset(&mut self) -> Result<(), DeviceError> { Ok(()) }
//!     fn step(&mut self, x: &[f32], _: &[f32]) -> Result<Vec<f32>, DeviceError> { Ok(x.to_vec()) }
//!     fn snapshot(&self) -> Vec<f64> { Vec::new() }
//!     fn restore(&mut self, _: &[f64]) -> Result<(), DeviceError> { Ok(()) }
//!     fn probes(&self) -> Vec<(String, Vec<f32>)> { Vec::new() }
//! }
//! struct Off;
//! impl InstructionSource for Off {
//!     fn width(&self) -> usize { 1 }
//!     fn instruction(&mut self, _: usize) -> Result<Vec<f32>, SourceError> { Ok(vec![0.0]) }
//! }
//! struct Pass;
//! impl Safety for Pass {
//!     fn filter(&mut self, _: &Command, c: &Command) -> Result<Filtered, String> {
//!         Ok(Filtered { command: c.clone(), clamped: 0, capped: 0 })
//!     }
//! }
//! let layout = RowLayout { joints: 0..1, grippers: 1..2, image: 2..3, instruction: 3..4 };
//! let robot = Echo(Command { joints: vec![0.25], grippers: vec![0.0] });
//! let mut c = Controller::new(
//!     Grey, Mean, Same, robot, Off, ManualClock::new(), Box::new(Identity), Box::new(Pass),
//!     ControllerConfig { layout, ..Default::default() },
//! )?;
//! let report = c.run(10)?;
//! assert_eq!(report.steps, 10);
//! assert_eq!(c.robot().0.joints, vec![0.25]);
//! # Ok::<(), ControlError>(())
//! ```

#![deny(missing_docs)]

pub mod adapters;
mod clear;
mod control;
mod ensemble;
mod error;
mod frame;
mod io;
mod mask;
pub mod monitor;
#[cfg(feature = "sim")]
pub mod sim;
mod telemetry;
mod traits;

pub use clear::{ClearView, ClearViewError};
pub use control::{
    Controller, ControllerConfig, Faults, Filtered, Identity, OnSourceEnd, RowLayout, RunReport,
    Safety, Scaling, Timing,
};
pub use ensemble::Ensemble;
pub use error::{ControlError, DeviceError};
pub use frame::{ClothLocator, MotorFrame, MovedFrame, Palette};
pub use io::atomic_write;
pub use mask::{ArmMask, ArmMaskConfig, FrameFilter, PinholeCamera};
pub use telemetry::{StepRecord, Telemetry, Timings};
pub use traits::{
    Camera, Clock, Command, CommandError, FeatureEncoder, Image, InstructionSource, ManualClock,
    Policy, Robot, RobotState, SourceError, SystemClock,
};
