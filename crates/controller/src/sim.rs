//! The simulated folding cell ([`foldsim::World`]) in the robot and camera
//! roles, as a real robot driver would take them.
//!
//! The loop owns its robot and its camera separately, so [`SimCell`] shares
//! one world between a [`SimRobot`] and a [`SimCamera`] handle; the
//! experiment keeps the cell itself to reset the shirt, inject grasp slips
//! and take cloth snapshots for the success judge. [`World`] also takes both
//! roles directly, for code that holds it alone.
//!
//! ```
//! use controller::sim::SimCell;
//! use controller::{Camera, Command, Robot};
//! use foldsim::{training_positions, World, WorldConfig};
//!
//! let cell = SimCell::new(World::new(WorldConfig::default(), &training_positions()[0])?);
//! let (mut robot, mut camera) = (cell.robot(), cell.camera());
//! let home = robot.read()?;
//! robot.command(&Command { joints: home.joints.clone(), grippers: vec![0.0, 1.0] })?;
//! assert_eq!(robot.read()?.grippers, [0.0, 1.0]);
//! let frame = camera.capture()?.expect("the simulated camera always has a frame");
//! assert_eq!((frame.width, frame.height), (112, 112));
//! let snapshot = cell.with(|w| w.snapshot())?; // for foldsim::Judge
//! assert!(!snapshot.holding[1], "closing in the air grasps nothing");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::sync::{Arc, Mutex, MutexGuard};

use foldsim::{Error, World};

use crate::error::DeviceError;
use crate::mask::{ArmMask, ArmMaskConfig, PinholeCamera};
use crate::traits::{Camera, Command, CommandError, Image, Robot, RobotState};

/// The simulator's command errors in the robot role's terms: a command the
/// cell refuses (a joint outside its limits, a NaN) is
/// [`CommandError::Rejected`] and leaves the cell as it was; a command of
/// the wrong shape is a wiring fault, [`CommandError::Failed`].
pub fn command_error(e: Error) -> CommandError {
    match e {
        e @ (Error::JointLimit { .. } | Error::NonFinite { .. }) => {
            CommandError::Rejected(e.to_string())
        }
        e => CommandError::Failed(e.to_string()),
    }
}

fn read(world: &World) -> RobotState {
    RobotState {
        joints: world.joints().to_vec(),
        grippers: world.grippers().to_vec(),
    }
}

fn capture(world: &mut World) -> Result<Option<Image>, DeviceError> {
    let frame = world.render();
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    Image::new(w, h, frame.into_data()).map(Some)
}

impl Robot for World {
    fn read(&mut self) -> Result<RobotState, DeviceError> {
        Ok(read(self))
    }

    fn command(&mut self, command: &Command) -> Result<(), CommandError> {
        World::command(self, &command.joints, &command.grippers).map_err(command_error)
    }
}

impl Camera for World {
    fn capture(&mut self) -> Result<Option<Image>, DeviceError> {
        capture(self)
    }
}

/// One simulated cell shared by a robot handle and a camera handle.
#[derive(Debug, Clone)]
pub struct SimCell {
    world: Arc<Mutex<World>>,
}

fn lock(world: &Mutex<World>) -> Result<MutexGuard<'_, World>, DeviceError> {
    world.lock().map_err(|_| {
        DeviceError::new("the simulated cell's lock is poisoned: a thread panicked while using it")
    })
}

impl SimCell {
    /// Shares `world`.
    pub fn new(world: World) -> SimCell {
        SimCell {
            world: Arc::new(Mutex::new(world)),
        }
    }

    /// A robot handle on the cell.
    pub fn robot(&self) -> SimRobot {
        SimRobot {
            world: self.world.clone(),
        }
    }

    /// A camera handle on the cell.
    pub fn camera(&self) -> SimCamera {
        SimCamera {
            world: self.world.clone(),
        }
    }

    /// Runs `f` on the world: reset the shirt, inject a slip, take a
    /// [`foldsim::Snapshot`] for the judge.
    ///
    /// # Errors
    /// A [`DeviceError`] when the lock is poisoned.
    pub fn with<T>(&self, f: impl FnOnce(&mut World) -> T) -> Result<T, DeviceError> {
        let mut w = lock(&self.world)?;
        Ok(f(&mut w))
    }
}

/// The robot role of a [`SimCell`].
#[derive(Debug, Clone)]
pub struct SimRobot {
    world: Arc<Mutex<World>>,
}

impl Robot for SimRobot {
    fn read(&mut self) -> Result<RobotState, DeviceError> {
        Ok(read(&*lock(&self.world)?))
    }

    fn command(&mut self, command: &Command) -> Result<(), CommandError> {
        let mut w = lock(&self.world).map_err(|e| CommandError::Failed(e.0))?;
        w.command(&command.joints, &command.grippers)
            .map_err(command_error)
    }
}

/// The camera role of a [`SimCell`]: the head camera, rendered.
#[derive(Debug, Clone)]
pub struct SimCamera {
    world: Arc<Mutex<World>>,
}

impl Camera for SimCamera {
    fn capture(&mut self) -> Result<Option<Image>, DeviceError> {
        capture(&mut *lock(&self.world)?)
    }
}

/// The simulated head camera as a [`PinholeCamera`], with its optical
/// frame's pose in WAIST: what a real robot has from its camera's
/// calibration.
pub fn head_camera(world: &World) -> (PinholeCamera, nextage::nalgebra::Isometry3<f64>) {
    let c = world.config().camera;
    let [fx, fy, cx, cy] = world.camera_intrinsics();
    (
        PinholeCamera {
            width: c.width as usize,
            height: c.height as usize,
            fx,
            fy,
            cx,
            cy,
        },
        *world.camera_pose(),
    )
}

/// An [`ArmMask`] for the simulated head camera of `world`, from the
/// world's kinematic model.
///
/// # Errors
/// As [`ArmMask::new`].
pub fn arm_mask(world: &World, config: ArmMaskConfig) -> Result<ArmMask, DeviceError> {
    let (camera, pose) = head_camera(world);
    ArmMask::new(world.robot().clone(), camera, pose, config)
}
