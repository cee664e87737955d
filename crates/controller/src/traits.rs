//! The roles the online loop talks to. A real robot driver implements
//! [`Robot`] and [`Camera`]; the workspace's own crates implement the rest
//! through the adapters in [`crate::adapters`].

use std::time::{Duration, Instant};

use crate::error::DeviceError;

/// An RGB8 image, row-major, `height x width x 3`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl Image {
    /// Wraps RGB8 data, checking its length.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, DeviceError> {
        if data.len() != width * height * 3 {
            return Err(DeviceError::new(format!(
                "an RGB image of {width} x {height} needs {} bytes, got {}",
                width * height * 3,
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }
}

/// A camera.
pub trait Camera {
    /// Captures the frame for this step. `Ok(None)` means no frame arrived
    /// in time (missing or late); the controller then reuses the last frame,
    /// up to its limit. `Err` is a hard failure.
    fn capture(&mut self) -> Result<Option<Image>, DeviceError>;
}

/// Turns a frame into image features.
pub trait FeatureEncoder {
    /// Number of features.
    fn dim(&self) -> usize;
    /// Encodes one frame into `out` (`dim()` values).
    fn encode(&mut self, image: &Image, out: &mut [f32]) -> Result<(), DeviceError>;
}

/// What a robot reports.
#[derive(Clone, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct RobotState {
    /// Joint angles (rad), in the robot's dataset order.
    pub joints: Vec<f64>,
    /// Gripper commands or readings, 0 open to 1 closed.
    pub grippers: Vec<f64>,
}

/// A command to a robot.
#[derive(Clone, Debug, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Command {
    /// Joint targets (rad).
    pub joints: Vec<f64>,
    /// Gripper targets, 0 open to 1 closed.
    pub grippers: Vec<f64>,
}

/// Why a robot did not take a command.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    /// The robot refused this command (out of its envelope, busy...): the
    /// controller counts it and keeps the last accepted command.
    #[error("command rejected: {0}")]
    Rejected(String),
    /// The robot failed: the run stops.
    #[error("robot failure: {0}")]
    Failed(String),
}

/// A robot: read joints and grippers, command joints and grippers.
pub trait Robot {
    /// Current joints and grippers.
    fn read(&mut self) -> Result<RobotState, DeviceError>;
    /// Sends a command.
    fn command(&mut self, command: &Command) -> Result<(), CommandError>;
}

/// A policy with explicit state: one step maps the observed input row to
/// the predicted next row.
pub trait Policy {
    /// Input / output width.
    fn width(&self) -> usize;
    /// Back to the initial state.
    fn reset(&mut self) -> Result<(), DeviceError>;
    /// One step. `mix[k]` is the share of the policy's own previous
    /// prediction in input channel `k` (0: the observation alone).
    fn step(&mut self, observed: &[f32], mix: &[f32]) -> Result<Vec<f32>, DeviceError>;
    /// The internal state as numbers, for saving.
    fn snapshot(&self) -> Vec<f64>;
    /// Restores a [`Policy::snapshot`].
    fn restore(&mut self, snapshot: &[f64]) -> Result<(), DeviceError>;
    /// Named parts of the internal state to record in telemetry (for an
    /// MTRNN: the activations of `Cf` and `Cs`).
    fn probes(&self) -> Vec<(String, Vec<f32>)>;
}

/// Why an instruction source gave no instruction.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// The source has nothing more to say (a script that ended, a closed
    /// channel).
    #[error("instruction source ended at step {step}: {reason}")]
    Ended {
        /// The step asked for.
        step: usize,
        /// Why.
        reason: String,
    },
    /// Anything else.
    #[error("instruction source failed: {0}")]
    Failed(String),
}

/// Where instructions come from: a script, a person, a planner.
pub trait InstructionSource {
    /// Width of the instruction vector.
    fn width(&self) -> usize;
    /// The instruction vector at `step` (zeros outside instruction windows).
    fn instruction(&mut self, step: usize) -> Result<Vec<f32>, SourceError>;
}

/// Time, real or simulated.
pub trait Clock {
    /// Time since an arbitrary origin.
    fn now(&self) -> Duration;
    /// Waits until `deadline` (returns at once if it has passed).
    fn sleep_until(&mut self, deadline: Duration);
}

/// The wall clock.
#[derive(Clone, Debug)]
pub struct SystemClock {
    origin: Instant,
}

impl Default for SystemClock {
    fn default() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }
    fn sleep_until(&mut self, deadline: Duration) {
        let now = self.now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
    }
}

/// A manual clock for tests and simulation: time moves only when told to
/// (by `advance` or `sleep_until`).
#[derive(Clone, Debug, Default)]
pub struct ManualClock {
    now: std::rc::Rc<std::cell::Cell<Duration>>,
}

impl ManualClock {
    /// A clock at zero.
    pub fn new() -> Self {
        Self::default()
    }
    /// Moves time forward (shared by all clones).
    pub fn advance(&self, by: Duration) {
        self.now.set(self.now.get() + by);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        self.now.get()
    }
    fn sleep_until(&mut self, deadline: Duration) {
        if deadline > self.now.get() {
            self.now.set(deadline);
        }
    }
}
