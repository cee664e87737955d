//! The scene without the arms, taken the way a real robot can take it.
//!
//! An [`ArmMask`] that starts from a view of the scene without the arms
//! ([`ArmMask::start_from`]) needs that view first. A simulator can render
//! it; a real robot has to take it: [`ClearView::take`] moves the arms from
//! where they are to a pose where no part of them is in the camera's view
//! (for the Nextage, its OffPose: the arms folded up beside the head),
//! checks with the mask's own projection that nothing of them shows, waits
//! for the arms to arrive and the camera to settle, keeps one frame, and
//! brings the arms back to where they started, in joint steps no larger
//! than a cap, each through the loop's [`Safety`] filter.
//!
//! With the `sim` feature (the default), in the simulated cell:
//!
//! ```
//! # #[cfg(feature = "sim")] {
//! use controller::{ArmMaskConfig, ClearView, SystemClock};
//! use controller::adapters::NextageSafety;
//! use controller::sim::{arm_mask, SimCell};
//! use foldsim::{training_positions, World, WorldConfig};
//! use nextage::NamedPose;
//!
//! let world = World::new(WorldConfig::default(), &training_positions()[0])?;
//! let mut mask = arm_mask(&world, ArmMaskConfig::default())?;
//! let mut safety = NextageSafety::new(world.robot().as_ref().clone(), 0.1);
//! let cell = SimCell::new(world);
//! // OffPose, inside the URDF's limits (its -140 deg is 1e-6 rad outside).
//! let off = cell.with(|w| w.robot().clamp_arms(&NamedPose::Off.joints().arms()))?;
//! let view = ClearView::new(off.to_vec());
//! let frame = view.take(
//!     &mut cell.robot(),
//!     &mut cell.camera(),
//!     &mut SystemClock::default(),
//!     &mut safety,
//!     &mut mask,
//! )?;
//! mask.start_from(&frame.data)?;
//! # }
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::control::{Safety, Timing};
use crate::mask::ArmMask;
use crate::traits::{Camera, Clock, Command, CommandError, Image, Robot, RobotState};

/// Why [`ClearView::take`] gave no frame. The arms may be anywhere on the
/// way when it fails: start the next episode from a known pose.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClearViewError {
    /// The settings do not fit the robot.
    #[error("clear view set-up: {0}")]
    Setup(String),
    /// The clear pose (or the pose the robot reached for it) leaves part
    /// of an arm in the camera's view.
    #[error("the {which} leaves {pixels} pixels of the arms in the camera's view")]
    InView {
        /// `"clear pose"` or `"pose reached"`.
        which: &'static str,
        /// Pixels the mask marks as covered there.
        pixels: usize,
    },
    /// The safety filter refused or changed a command on the way.
    #[error("the safety filter {0} on the way (command {1} of {2})")]
    Unsafe(String, usize, usize),
    /// The robot refused a command or failed.
    #[error("the robot: {0}")]
    Robot(String),
    /// The robot did not come within the tolerance of a target.
    #[error("the arms did not reach the {target} within {reads} reads: joint {joint} is {error_rad:.4} rad off (tolerance {tolerance} rad)")]
    NotArrived {
        /// `"clear pose"` or `"start pose"`.
        target: &'static str,
        /// Reads made.
        reads: usize,
        /// The joint farthest off (dataset order).
        joint: usize,
        /// How far off (rad).
        error_rad: f64,
        /// The tolerance (rad).
        tolerance: f64,
    },
    /// The camera gave no new frame within the tries allowed.
    #[error("the camera gave {got} of {wanted} frames in {tries} tries")]
    NoFrame {
        /// Frames wanted (settling ones and the one kept).
        wanted: usize,
        /// Frames given.
        got: usize,
        /// Captures tried.
        tries: usize,
    },
    /// A device failed.
    #[error("{0}")]
    Device(String),
}

/// Where the arms go to leave the camera's view, and how they go there
/// and back (see the module docs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClearView {
    /// Joint angles (rad, the robot's order: right arm then left) at which
    /// no part of the arms is in the camera's view. For the Nextage's head
    /// camera, `nextage::NamedPose::Off` is such a pose.
    pub pose: Vec<f64>,
    /// Largest change of any joint per command (rad). Default 0.05: at
    /// 0.15 s per command, 0.33 rad/s, under the Nextage's 0.5 rad/s.
    pub max_joint_step: f64,
    /// One command per period on a real robot; as fast as the robot takes
    /// them in a simulator that steps on each command.
    pub timing: Timing,
    /// How close (rad, every joint) the read joints must come to a target
    /// to count as there. Default 0.005.
    pub tolerance: f64,
    /// Reads allowed, one per period, for the arms to arrive after the last
    /// command of a move. Default 40.
    pub arrive_reads: usize,
    /// Frames taken and dropped at the clear pose before the one kept (a
    /// camera's pipeline lags behind the arms). Default 0.
    pub settle_frames: usize,
    /// Captures allowed, one per period, for each frame wanted (a camera
    /// may have no new frame yet). Default 40.
    pub frame_tries: usize,
}

impl ClearView {
    /// A clear view at `pose` with the default pacing: as fast as the
    /// robot takes the commands (set [`ClearView::timing`] to
    /// [`Timing::RealTime`] for a real robot).
    pub fn new(pose: Vec<f64>) -> ClearView {
        ClearView {
            pose,
            max_joint_step: 0.05,
            timing: Timing::AsFastAsPossible,
            tolerance: 0.005,
            arrive_reads: 40,
            settle_frames: 0,
            frame_tries: 40,
        }
    }

    fn check(&self, start: &RobotState) -> Result<(), ClearViewError> {
        let setup = |m: String| Err(ClearViewError::Setup(m));
        if self.pose.len() != start.joints.len() {
            return setup(format!(
                "the clear pose has {} joints, the robot {}",
                self.pose.len(),
                start.joints.len()
            ));
        }
        if let Some(q) = self.pose.iter().find(|q| !q.is_finite()) {
            return setup(format!("the clear pose has a non-finite angle {q}"));
        }
        if !(self.max_joint_step.is_finite() && self.max_joint_step > 0.0) {
            return setup(format!(
                "max_joint_step {} must be positive",
                self.max_joint_step
            ));
        }
        if !(self.tolerance.is_finite() && self.tolerance > 0.0) {
            return setup(format!("tolerance {} must be positive", self.tolerance));
        }
        if self.arrive_reads == 0 || self.frame_tries == 0 {
            return setup("arrive_reads and frame_tries must be at least 1".into());
        }
        Ok(())
    }

    /// Takes the camera's view with the arms out of it and brings the arms
    /// back to where they were (grippers as they were throughout). The
    /// clear pose is checked with `mask`'s projection before the arms move,
    /// and the pose reached before the frame is kept. Every command goes
    /// through `safety`; one it refuses or changes stops the move.
    ///
    /// # Errors
    /// A [`ClearViewError`] naming what failed.
    pub fn take<R, C>(
        &self,
        robot: &mut R,
        camera: &mut C,
        clock: &mut dyn Clock,
        safety: &mut dyn Safety,
        mask: &mut ArmMask,
    ) -> Result<Image, ClearViewError>
    where
        R: Robot + ?Sized,
        C: Camera + ?Sized,
    {
        let device = |e: crate::DeviceError| ClearViewError::Device(e.0);
        let start = robot.read().map_err(device)?;
        self.check(&start)?;
        let clear = RobotState {
            joints: self.pose.clone(),
            grippers: start.grippers.clone(),
        };
        in_view(mask, &clear, "clear pose")?;
        let mut pacer = Pacer::new(&self.timing, clock);
        let mut last = Command {
            joints: start.joints.clone(),
            grippers: start.grippers.clone(),
        };
        self.go(robot, camera, &mut pacer, safety, &mut last, &clear.joints)?;
        let reached = self.arrive(robot, &mut pacer, &clear.joints, "clear pose")?;
        in_view(mask, &reached, "pose reached")?;
        let frame = self.frame(camera, &mut pacer)?;
        self.go(robot, camera, &mut pacer, safety, &mut last, &start.joints)?;
        self.arrive(robot, &mut pacer, &start.joints, "start pose")?;
        Ok(frame)
    }

    /// Commands the straight joint-space path from `last` to `target`.
    fn go<R: Robot + ?Sized, C: Camera + ?Sized>(
        &self,
        robot: &mut R,
        camera: &mut C,
        pacer: &mut Pacer<'_>,
        safety: &mut dyn Safety,
        last: &mut Command,
        target: &[f64],
    ) -> Result<(), ClearViewError> {
        let from = last.joints.clone();
        let span = from
            .iter()
            .zip(target)
            .map(|(a, b)| (b - a).abs())
            .fold(0.0, f64::max);
        let n = (span / self.max_joint_step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            let joints = if k == n {
                target.to_vec()
            } else {
                from.iter()
                    .zip(target)
                    .map(|(a, b)| a + t * (b - a))
                    .collect()
            };
            let proposed = Command {
                joints,
                grippers: last.grippers.clone(),
            };
            let f = safety
                .filter(last, &proposed)
                .map_err(|e| ClearViewError::Unsafe(format!("refused a command ({e})"), k, n))?;
            if f.command != proposed {
                let why = format!(
                    "changed a command ({} joints clamped, {} capped)",
                    f.clamped, f.capped
                );
                return Err(ClearViewError::Unsafe(why, k, n));
            }
            pacer.wait();
            robot.command(&proposed).map_err(|e| match e {
                CommandError::Rejected(m) | CommandError::Failed(m) => ClearViewError::Robot(m),
            })?;
            *last = proposed;
            // As the control loop does each step: a robot and camera that
            // step on each command (a simulator in lockstep) answer once
            // they have taken this one, and no frame is left queued.
            robot.read().map_err(|e| ClearViewError::Device(e.0))?;
            camera.capture().map_err(|e| ClearViewError::Device(e.0))?;
        }
        Ok(())
    }

    /// Reads until every joint is within the tolerance of `target`.
    fn arrive<R: Robot + ?Sized>(
        &self,
        robot: &mut R,
        pacer: &mut Pacer<'_>,
        target: &[f64],
        what: &'static str,
    ) -> Result<RobotState, ClearViewError> {
        let mut worst = (0, f64::INFINITY);
        for reads in 1..=self.arrive_reads {
            if reads > 1 {
                pacer.wait();
            }
            let s = robot.read().map_err(|e| ClearViewError::Device(e.0))?;
            if s.joints.len() != target.len() {
                return Err(ClearViewError::Setup(format!(
                    "the robot reports {} joints, the clear pose has {}",
                    s.joints.len(),
                    target.len()
                )));
            }
            worst = s
                .joints
                .iter()
                .zip(target)
                .map(|(a, b)| (a - b).abs())
                .enumerate()
                .fold((0, 0.0), |w, (j, e)| if e > w.1 { (j, e) } else { w });
            if worst.1 <= self.tolerance {
                return Ok(s);
            }
        }
        Err(ClearViewError::NotArrived {
            target: what,
            reads: self.arrive_reads,
            joint: worst.0,
            error_rad: worst.1,
            tolerance: self.tolerance,
        })
    }

    /// Drops `settle_frames` new frames and keeps the next.
    fn frame<C: Camera + ?Sized>(
        &self,
        camera: &mut C,
        pacer: &mut Pacer<'_>,
    ) -> Result<Image, ClearViewError> {
        let wanted = self.settle_frames + 1;
        let tries = wanted * self.frame_tries;
        let mut got = 0;
        for k in 0..tries {
            if k > 0 {
                pacer.wait();
            }
            if let Some(f) = camera.capture().map_err(|e| ClearViewError::Device(e.0))? {
                got += 1;
                if got == wanted {
                    return Ok(f);
                }
            }
        }
        Err(ClearViewError::NoFrame { wanted, got, tries })
    }
}

fn in_view(
    mask: &mut ArmMask,
    state: &RobotState,
    which: &'static str,
) -> Result<(), ClearViewError> {
    let pixels = mask
        .covered(state)
        .map_err(|e| ClearViewError::Device(e.0))?
        .iter()
        .filter(|&&c| c)
        .count();
    if pixels > 0 {
        return Err(ClearViewError::InView { which, pixels });
    }
    Ok(())
}

/// One wait per period ([`Timing::RealTime`]) or none.
struct Pacer<'a> {
    period: Option<Duration>,
    clock: &'a mut dyn Clock,
    next: Duration,
}

impl<'a> Pacer<'a> {
    fn new(timing: &Timing, clock: &'a mut dyn Clock) -> Pacer<'a> {
        let period = match timing {
            Timing::RealTime { period } => Some(*period),
            Timing::AsFastAsPossible => None,
        };
        let next = clock.now();
        Pacer {
            period,
            clock,
            next,
        }
    }

    fn wait(&mut self) {
        if let Some(p) = self.period {
            self.next += p;
            self.clock.sleep_until(self.next);
        }
    }
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use super::*;
    use crate::adapters::NextageSafety;
    use crate::mask::ArmMaskConfig;
    use crate::traits::ManualClock;
    use crate::DeviceError;
    use nextage::{NamedPose, Nextage};

    /// The simulated head camera's mask.
    fn mask(_: &Nextage) -> ArmMask {
        let world = foldsim::World::new(
            foldsim::WorldConfig::default(),
            &foldsim::training_positions()[0],
        )
        .unwrap();
        crate::sim::arm_mask(&world, ArmMaskConfig::default()).unwrap()
    }

    /// Goes where it is told, `lag` reads late; counts what it was told.
    struct Arms {
        at: Vec<f64>,
        target: Vec<f64>,
        lag: usize,
        behind: usize,
        commands: Vec<Vec<f64>>,
    }
    impl Robot for Arms {
        fn read(&mut self) -> Result<RobotState, DeviceError> {
            if self.behind == 0 {
                self.at = self.target.clone();
            } else {
                self.behind -= 1;
            }
            Ok(RobotState {
                joints: self.at.clone(),
                grippers: vec![0.0, 0.0],
            })
        }
        fn command(&mut self, c: &Command) -> Result<(), CommandError> {
            self.commands.push(c.joints.clone());
            self.target = c.joints.clone();
            self.behind = self.lag;
            Ok(())
        }
    }

    /// Gives a frame every `every`-th capture, numbered by its first byte.
    struct Frames {
        every: usize,
        calls: usize,
        given: u8,
    }
    impl Camera for Frames {
        fn capture(&mut self) -> Result<Option<Image>, DeviceError> {
            self.calls += 1;
            if !self.calls.is_multiple_of(self.every) {
                return Ok(None);
            }
            self.given += 1;
            Image::new(112, 112, vec![self.given; 112 * 112 * 3]).map(Some)
        }
    }

    /// OffPose, inside the URDF's limits (its -140 deg is 1e-6 rad outside).
    fn off(robot: &Nextage) -> Vec<f64> {
        robot.clamp_arms(&NamedPose::Off.joints().arms()).to_vec()
    }

    fn setup(lag: usize) -> (Nextage, Arms, Vec<f64>) {
        let robot = Nextage::bundled().unwrap();
        let start = NamedPose::Initial.joints().arms().to_vec();
        let arms = Arms {
            at: start.clone(),
            target: start.clone(),
            lag,
            behind: 0,
            commands: Vec::new(),
        };
        (robot, arms, start)
    }

    #[test]
    fn the_arms_go_out_of_view_in_capped_steps_and_come_back_where_they_were() {
        let (robot, mut arms, start) = setup(2);
        let mut mask = mask(&robot);
        // The initial pose's hands are in this camera's view.
        let s = RobotState {
            joints: start.clone(),
            grippers: vec![0.0, 0.0],
        };
        assert!(mask.covered(&s).unwrap().iter().any(|&c| c));
        let mut view = ClearView::new(off(&robot));
        view.settle_frames = 2;
        let period = Duration::from_millis(150);
        view.timing = Timing::RealTime { period };
        let clock = ManualClock::new();
        let mut cam = Frames {
            every: 2,
            calls: 0,
            given: 0,
        };
        let mut safety = NextageSafety::new(robot.clone(), 0.1);
        let frame = view
            .take(
                &mut arms,
                &mut cam,
                &mut clock.clone(),
                &mut safety,
                &mut mask,
            )
            .unwrap();
        // One capture after each command (every second one gives a frame),
        // then two new frames dropped and the third kept.
        let n1 = 1 + arms.commands.iter().position(|c| c == &view.pose).unwrap();
        assert_eq!(frame.data[0] as usize, n1 / 2 + 3);
        let mut prev = start.clone();
        for c in &arms.commands {
            let step = c
                .iter()
                .zip(&prev)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(step <= 0.05 + 1e-12, "a step of {step} rad");
            prev = c.clone();
        }
        assert!(arms.commands.contains(&view.pose));
        assert_eq!(arms.commands.last().unwrap(), &start, "back where it was");
        assert_eq!(arms.at, start);
        // One period per command, per extra read and per extra capture.
        let n = arms.commands.len() as u32;
        assert!(
            clock.now() >= period * n,
            "{:?} for {n} commands",
            clock.now()
        );
    }

    #[test]
    fn a_pose_in_view_a_robot_that_stays_behind_and_a_silent_camera_are_named() {
        let (robot, mut arms, start) = setup(0);
        let mut mask = mask(&robot);
        let mut safety = NextageSafety::new(robot.clone(), 0.1);
        let mut cam = Frames {
            every: 1,
            calls: 0,
            given: 0,
        };
        let clock = &mut ManualClock::new();
        let e = ClearView::new(start.clone())
            .take(&mut arms, &mut cam, clock, &mut safety, &mut mask)
            .unwrap_err();
        assert!(
            matches!(e, ClearViewError::InView { which: "clear pose", pixels } if pixels > 0),
            "{e}"
        );
        assert!(arms.commands.is_empty(), "nothing moved for a pose in view");

        let view = ClearView::new(off(&robot));
        arms.lag = 100;
        let e = view
            .take(&mut arms, &mut cam, clock, &mut safety, &mut mask)
            .unwrap_err();
        assert!(
            matches!(
                e,
                ClearViewError::NotArrived {
                    target: "clear pose",
                    reads: 40,
                    ..
                }
            ),
            "{e}"
        );

        let (_, mut arms, _) = setup(0);
        let mut silent = Frames {
            every: usize::MAX,
            calls: 0,
            given: 0,
        };
        let e = view
            .take(&mut arms, &mut silent, clock, &mut safety, &mut mask)
            .unwrap_err();
        assert_eq!(
            e,
            ClearViewError::NoFrame {
                wanted: 1,
                got: 0,
                tries: 40
            }
        );

        // A safety cap below the view's step changes the commands: refused.
        let mut tight = NextageSafety::new(robot.clone(), 0.01);
        let (_, mut arms, _) = setup(0);
        let e = view
            .take(&mut arms, &mut cam, clock, &mut tight, &mut mask)
            .unwrap_err();
        assert!(matches!(e, ClearViewError::Unsafe(_, 1, _)), "{e}");
        assert!(arms.commands.is_empty());

        let mut short = view.clone();
        short.pose.pop();
        let e = short
            .take(&mut arms, &mut cam, clock, &mut safety, &mut mask)
            .unwrap_err();
        assert!(matches!(e, ClearViewError::Setup(_)), "{e}");
    }
}
