//! The simulated cell: robot state, grippers, cloth and camera.

use std::sync::Arc;

use nextage::nalgebra::Isometry3;
use nextage::{
    Arm, ArmPart, JointLimits, NamedPose, Nextage, NextageJoints, DUAL_ARM_DOF, LIMIT_TOLERANCE,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::cell::{CellConfig, FoldLine};
use crate::cloth::{Cloth, Lift};
use crate::demo::{DemoConfig, Demonstrator};
use crate::error::{Error, Result};
use crate::render::{colours, ArmView, CameraConfig, Capsule, Image, Renderer};
use crate::shirt::{ShirtPosition, ShirtSpec};

/// Everything that defines the cell: shirt, table and grasp rule, camera
/// and the demonstrator's motion.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// The shirt's dimensions.
    pub shirt: ShirtSpec,
    /// Table, reach box and grasp rule.
    pub cell: CellConfig,
    /// The head camera.
    pub camera: CameraConfig,
    /// The demonstrator's motion (also used to check positions).
    pub demo: DemoConfig,
}

impl WorldConfig {
    /// Checks every part.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        self.shirt.validate()?;
        self.cell.validate()?;
        self.camera.validate()?;
        self.demo.validate()
    }
}

/// How an injected grasp slip goes wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SlipMode {
    /// The grasp holds nothing: the gripper closes on the cloth but the
    /// cloth stays where it is.
    HoldNothing,
    /// The grasp takes hold, then lets go after this many steps of holding;
    /// the cloth drops where it is (a partial fold).
    ReleaseAfter {
        /// Steps held before the slip.
        steps: u32,
    },
    /// Like `ReleaseAfter` with a number of steps drawn uniformly from
    /// `0..=max_steps` by the world's seeded slip generator.
    ReleaseWithin {
        /// Most steps held before the slip.
        max_steps: u32,
    },
}

/// A one-off slip of the next grasp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Slip {
    /// The arm whose next grasp slips; `None`: whichever grasps next.
    #[serde(with = "crate::serde_arm::option", default)]
    pub arm: Option<Arm>,
    /// What goes wrong.
    pub mode: SlipMode,
}

/// Random slips: each grasp slips with `probability`, drawn from a
/// generator seeded with `seed`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SlipChance {
    /// Chance that a grasp slips, in `[0, 1]`.
    pub probability: f64,
    /// What a slip does.
    pub mode: SlipMode,
    /// Seed of the slip generator.
    pub seed: u64,
}

/// What happened when a gripper closed or opened.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum GraspEventKind {
    /// The gripper took hold of this many particles.
    Grasped {
        /// Particles within the grasp radius.
        particles: usize,
    },
    /// The gripper closed too far from the cloth and holds nothing.
    Missed {
        /// Horizontal distance to the nearest particle (m).
        distance: f64,
        /// Height of the tool point above the cloth surface there (m).
        height: f64,
    },
    /// A slip: the grasp held nothing, or let go early.
    Slipped {
        /// Which slip.
        mode: SlipMode,
    },
    /// The gripper opened and let go of the cloth.
    Released,
}

/// A grasp event, for telemetry and tests.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GraspEvent {
    /// The world step at which it happened (1 for the first command).
    pub step: u64,
    /// The arm.
    #[serde(with = "crate::serde_arm")]
    pub arm: Arm,
    /// What happened.
    pub kind: GraspEventKind,
    /// The arm's tool point at that moment (m, WAIST x-y): where it took
    /// hold, or where it let go.
    #[serde(default)]
    pub tool: [f64; 2],
}

/// The cloth and grasp state at one moment, for judging and for resetting
/// a world to it. Serialisable, for a world served over a wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    /// The cloth as it is (a fold in progress if a gripper holds it).
    pub cloth: Cloth,
    /// Whether each gripper (`[right, left]`) holds the cloth.
    pub holding: [bool; 2],
    /// The world step.
    pub step: u64,
}

/// What a grasp's slip plan makes of it ([`World::slip_plan`]).
enum Hold {
    /// The gripper closes on nothing.
    Nothing,
    /// The gripper holds the cloth, which slips out after `drop_after`
    /// steps, if ever.
    Cloth { drop_after: Option<u32> },
}

#[derive(Debug, Clone)]
struct Grasp {
    start: [f64; 2],
    held: Vec<u32>,
    steps: u32,
    drop_after: Option<u32>,
}

/// The simulated cell: a Nextage at a table with a shirt on it, a head
/// camera, and the fold physics.
///
/// Each [`World::command`] sets the 12 arm joints and 2 grippers (as a
/// position-controlled robot would reach them within the step), moves the
/// tool points by forward kinematics, and updates the cloth:
///
/// * a gripper that closes (crosses [`GraspConfig::close_threshold`](crate::GraspConfig))
///   with its tool point within the grasp radius of a particle and at most
///   the height tolerance above the cloth takes hold of the particles within
///   the radius; otherwise it holds nothing until it opens again;
/// * while grippers hold, the cloth is the cloth at the first grasp folded
///   along the perpendicular bisector of each grasp start and the gripper's
///   current projected position (with two grippers, the line through the
///   mean of their bisectors' points, normal to the sum of their moves), the
///   flap lifted toward the grippers;
/// * when the last gripper opens, the flap drops and the fold stays.
#[derive(Debug, Clone)]
pub struct World {
    config: WorldConfig,
    robot: Arc<Nextage>,
    demonstrator: Demonstrator,
    renderer: Renderer,
    limits: [JointLimits; DUAL_ARM_DOF],
    names: [&'static str; DUAL_ARM_DOF],
    joints: [f64; DUAL_ARM_DOF],
    grippers: [f64; 2],
    closed: [bool; 2],
    tools: [Isometry3<f64>; 2],
    camera_pose: Isometry3<f64>,
    capsules: Vec<Capsule>,
    shape: Vec<nextage::Capsule>,
    /// What the camera last saw where the arms are ([`ArmView::Masked`]).
    arm_memory: Vec<u8>,
    cloth: Cloth,
    base: Option<Cloth>,
    grasps: [Option<Grasp>; 2],
    pending: Vec<Slip>,
    chance: Option<(SlipChance, ChaCha8Rng)>,
    events: Vec<GraspEvent>,
    step: u64,
    cloth_version: u64,
    checked: Option<ShirtPosition>,
}

impl World {
    /// A world with the bundled Nextage model, the shirt at `position` and
    /// the robot at home.
    ///
    /// # Errors
    /// As [`World::with_robot`].
    pub fn new(config: WorldConfig, position: &ShirtPosition) -> Result<World> {
        World::with_robot(config, Arc::new(Nextage::bundled()?), position)
    }

    /// A world with a given kinematic model.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a bad configuration, and as
    /// [`World::reset`] for the position.
    pub fn with_robot(
        config: WorldConfig,
        robot: Arc<Nextage>,
        position: &ShirtPosition,
    ) -> Result<World> {
        let cloth = Cloth::new(&config.shirt, position)?;
        let mut w = World::build(config, robot, cloth)?;
        w.reset(position)?;
        Ok(w)
    }

    /// A world with `cloth` as it is, without any reach check.
    pub(crate) fn build(config: WorldConfig, robot: Arc<Nextage>, cloth: Cloth) -> Result<World> {
        config.validate()?;
        let mut head = NamedPose::Initial.joints();
        head.head = [config.camera.head_pan, config.camera.head_tilt];
        let camera_pose = robot.forward(&head)?.head_camera;
        let renderer = Renderer::new(&config.camera, &camera_pose, &config.cell)?;
        let demonstrator = Demonstrator::new(robot.clone(), &config)?;
        let limits = robot.dual_arm_limits();
        let mut names = [""; DUAL_ARM_DOF];
        for arm in Arm::BOTH {
            for (k, n) in arm.joint_names().iter().enumerate() {
                names[arm.index() * 6 + k] = n;
            }
        }
        let home = NamedPose::Initial.joints().arms();
        let mut w = World {
            camera_pose,
            tools: [Isometry3::identity(); 2],
            config,
            robot,
            demonstrator,
            renderer,
            limits,
            names,
            joints: home,
            grippers: [0.0; 2],
            closed: [false; 2],
            capsules: Vec::new(),
            shape: Vec::new(),
            arm_memory: Vec::new(),
            cloth,
            base: None,
            grasps: [None, None],
            pending: Vec::new(),
            chance: None,
            events: Vec::new(),
            step: 0,
            cloth_version: 0,
            checked: None,
        };
        w.update_kinematics()?;
        Ok(w)
    }

    /// Lays the shirt flat at `position` and puts the robot at home with
    /// both grippers open. Pending slips and events are cleared; a
    /// [`SlipChance`] stays.
    ///
    /// # Errors
    /// [`Error::InvalidPosition`] or [`Error::OutOfReach`] when the
    /// demonstrator could not fold the shirt there (see
    /// [`Demonstrator::check_position`]).
    pub fn reset(&mut self, position: &ShirtPosition) -> Result<()> {
        if self.checked.as_ref() != Some(position) {
            self.demonstrator.check_position(position)?;
            self.checked = Some(position.clone());
        }
        self.reset_unchecked(position)
    }

    /// Like [`World::reset`] without the reach check: the shirt only has
    /// to be a valid position (e.g. to study what happens out of reach).
    ///
    /// # Errors
    /// [`Error::InvalidPosition`] for a non-finite or over-rotated
    /// position.
    pub fn reset_unchecked(&mut self, position: &ShirtPosition) -> Result<()> {
        let cloth = Cloth::new(&self.config.shirt, position)?;
        self.set_cloth(cloth)
    }

    /// Puts the robot at home with open grippers and the cloth as in
    /// `snapshot` (a held cloth is dropped where it is).
    ///
    /// # Errors
    /// As [`World::command`] (never, for the home pose).
    pub fn reset_to(&mut self, snapshot: &Snapshot) -> Result<()> {
        let mut cloth = snapshot.cloth.clone();
        cloth.flatten();
        self.set_cloth(cloth)
    }

    fn set_cloth(&mut self, cloth: Cloth) -> Result<()> {
        self.cloth = cloth;
        self.cloth_version += 1;
        // A new episode: the masked camera starts from the scene again.
        self.arm_memory.clear();
        self.base = None;
        self.grasps = [None, None];
        self.closed = [false; 2];
        self.grippers = [0.0; 2];
        self.pending.clear();
        self.events.clear();
        self.joints = NamedPose::Initial.joints().arms();
        self.update_kinematics()
    }

    /// The configuration.
    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The kinematic model.
    pub fn robot(&self) -> &Arc<Nextage> {
        &self.robot
    }

    /// A demonstrator for this cell.
    pub fn demonstrator(&self) -> &Demonstrator {
        &self.demonstrator
    }

    /// Current arm joints (rad; RARM 0-5 then LARM 0-5).
    pub fn joints(&self) -> &[f64; DUAL_ARM_DOF] {
        &self.joints
    }

    /// Current gripper commands (`[right, left]`, 0 open to 1 closed).
    pub fn grippers(&self) -> &[f64; 2] {
        &self.grippers
    }

    /// Tool frames in WAIST (`[right, left]`).
    pub fn tool_poses(&self) -> &[Isometry3<f64>; 2] {
        &self.tools
    }

    /// Tool points in WAIST (m, `[right, left]`).
    pub fn tool_points(&self) -> [[f64; 3]; 2] {
        self.tools.map(|t| {
            let v = t.translation.vector;
            [v.x, v.y, v.z]
        })
    }

    /// The cloth as it is now.
    pub fn cloth(&self) -> &Cloth {
        &self.cloth
    }

    /// Whether `arm`'s gripper holds the cloth.
    pub fn holding(&self, arm: Arm) -> bool {
        self.grasps[arm.index()].is_some()
    }

    /// The particles `arm`'s gripper holds (empty when it holds nothing).
    pub fn held_particles(&self, arm: Arm) -> &[u32] {
        self.grasps[arm.index()]
            .as_ref()
            .map_or(&[][..], |g| g.held.as_slice())
    }

    /// Number of commands over the world's lifetime (resets do not clear
    /// it).
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The cloth and grasp state now.
    pub fn snapshot(&self) -> Snapshot {
        Snapshot {
            cloth: self.cloth.clone(),
            holding: [self.holding(Arm::Right), self.holding(Arm::Left)],
            step: self.step,
        }
    }

    /// Grasp events since the last reset.
    pub fn events(&self) -> &[GraspEvent] {
        &self.events
    }

    /// Takes the grasp events since the last call (or reset).
    pub fn take_events(&mut self) -> Vec<GraspEvent> {
        std::mem::take(&mut self.events)
    }

    /// Makes the next grasp of `slip.arm` (or of either arm) slip.
    pub fn inject_slip(&mut self, slip: Slip) {
        self.pending.push(slip);
    }

    /// Slips not yet used.
    pub fn pending_slips(&self) -> &[Slip] {
        &self.pending
    }

    /// Sets (or with `None` clears) random slips.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] for a probability outside `[0, 1]`.
    pub fn set_slip_chance(&mut self, chance: Option<SlipChance>) -> Result<()> {
        if let Some(c) = &chance {
            if !(0.0..=1.0).contains(&c.probability) {
                return Err(Error::InvalidConfig {
                    what: "slip probability".into(),
                    reason: format!("{} must be in [0, 1]", c.probability),
                });
            }
        }
        self.chance = chance.map(|c| (c, ChaCha8Rng::seed_from_u64(c.seed)));
        Ok(())
    }

    /// Commands the 12 arm joints (rad; RARM 0-5 then LARM 0-5) and the 2
    /// grippers (`[right, left]`, 0 open to 1 closed; clamped into `[0,
    /// 1]`), then advances the cloth by one step. The robot reaches the
    /// command within the step.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] for slices of the wrong length,
    /// [`Error::NonFinite`] for NaN or infinite values and
    /// [`Error::JointLimit`] for a joint outside its limits; the world is
    /// left unchanged.
    pub fn command(&mut self, joints: &[f64], grippers: &[f64]) -> Result<()> {
        if joints.len() != DUAL_ARM_DOF {
            return Err(Error::ChannelCount {
                what: "joint command",
                expected: DUAL_ARM_DOF,
                got: joints.len(),
            });
        }
        if grippers.len() != 2 {
            return Err(Error::ChannelCount {
                what: "gripper command",
                expected: 2,
                got: grippers.len(),
            });
        }
        if let Some((i, &v)) = joints.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::NonFinite {
                what: "joint command",
                index: i,
                value: v,
            });
        }
        if let Some((i, &v)) = grippers.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::NonFinite {
                what: "gripper command",
                index: i,
                value: v,
            });
        }
        for (k, (&q, l)) in joints.iter().zip(&self.limits).enumerate() {
            if !l.contains(q, LIMIT_TOLERANCE) {
                return Err(Error::JointLimit {
                    joint: self.names[k],
                    value: q,
                    lower: l.lower,
                    upper: l.upper,
                });
            }
        }
        self.step += 1;
        self.joints.copy_from_slice(joints);
        self.grippers = [grippers[0].clamp(0.0, 1.0), grippers[1].clamp(0.0, 1.0)];
        self.update_kinematics()?;
        self.update_fold();
        let threshold = self.config.cell.grasp.close_threshold;
        for arm in Arm::BOTH {
            let i = arm.index();
            let now = self.grippers[i] >= threshold;
            let was = self.closed[i];
            self.closed[i] = now;
            if now && !was {
                self.try_grasp(arm);
            } else if !now && was {
                if self.grasps[i].is_some() {
                    self.release(arm, GraspEventKind::Released);
                }
            } else if now {
                let drop = self.grasps[i].as_mut().is_some_and(|g| {
                    g.steps += 1;
                    g.drop_after.is_some_and(|n| g.steps > n)
                });
                if drop {
                    let mode = SlipMode::ReleaseAfter {
                        steps: self.grasps[i].as_ref().map_or(0, |g| g.steps - 1),
                    };
                    self.release(arm, GraspEventKind::Slipped { mode });
                }
            }
        }
        Ok(())
    }

    /// Like [`World::command`] with fixed-size arrays.
    ///
    /// # Errors
    /// As [`World::command`].
    pub fn command_arrays(
        &mut self,
        joints: &[f64; DUAL_ARM_DOF],
        grippers: &[f64; 2],
    ) -> Result<()> {
        self.command(joints, grippers)
    }

    fn update_kinematics(&mut self) -> Result<()> {
        let j = NextageJoints::from_arms(&self.joints);
        self.capsules.clear();
        self.shape.clear();
        for arm in Arm::BOTH {
            let g = self.grippers[arm.index()];
            let frames = self.robot.arm_chain(arm).frames(j.arm(arm))?;
            self.tools[arm.index()] = frames[6];
            nextage::capsules_from_frames(&frames, g, &mut self.shape)?;
            let finger = if g >= self.config.cell.grasp.close_threshold {
                colours::FINGER_CLOSED
            } else {
                colours::FINGER_OPEN
            };
            self.capsules.extend(self.shape.iter().map(|c| Capsule {
                a: c.a,
                b: c.b,
                radius: c.radius,
                colour: match c.part {
                    ArmPart::Shoulder | ArmPart::Elbow | ArmPart::Wrist => colours::JOINT,
                    ArmPart::UpperArm | ArmPart::Forearm => colours::LINK,
                    ArmPart::Hand => colours::HAND,
                    ArmPart::Finger => finger,
                },
            }));
            self.shape.clear();
        }
        Ok(())
    }

    fn tool_xy(&self, arm: Arm) -> [f64; 2] {
        let v = self.tools[arm.index()].translation.vector;
        [v.x, v.y]
    }

    /// The fold the active grasps make, if any.
    fn current_line(&self) -> Option<(FoldLine, Lift)> {
        let mut sum_d = [0.0; 2];
        let mut mid = [0.0; 2];
        let mut hold = 0.0;
        let mut height = 0.0;
        let mut n = 0.0;
        let mut moving = false;
        let min = self.config.cell.grasp.min_fold_distance;
        let table = self.config.cell.table_top_z;
        let base_top = self.base.as_ref().map_or(0.0, |b| {
            b.levels() as f64 * self.config.cell.cloth_thickness
        });
        for arm in Arm::BOTH {
            if let Some(g) = &self.grasps[arm.index()] {
                let c = self.tool_xy(arm);
                let d = [c[0] - g.start[0], c[1] - g.start[1]];
                let len = d[0].hypot(d[1]);
                moving |= len >= min;
                sum_d[0] += d[0];
                sum_d[1] += d[1];
                mid[0] += (g.start[0] + c[0]) / 2.0;
                mid[1] += (g.start[1] + c[1]) / 2.0;
                hold += len / 2.0;
                let z = self.tools[arm.index()].translation.vector.z;
                height += (z - table - base_top).max(0.0);
                n += 1.0;
            }
        }
        if n == 0.0 || !moving || sum_d[0].hypot(sum_d[1]) < min {
            return None;
        }
        let line = FoldLine::new([mid[0] / n, mid[1] / n], sum_d)?;
        Some((
            line,
            Lift {
                hold_distance: hold / n,
                height: height / n,
            },
        ))
    }

    fn update_fold(&mut self) {
        let Some(base) = self.base.take() else {
            return;
        };
        let line = self.current_line();
        self.cloth
            .set_folded(&base, line.as_ref().map(|l| &l.0), line.map(|l| l.1));
        self.base = Some(base);
        self.cloth_version += 1;
    }

    fn take_slip(&mut self, arm: Arm) -> Option<SlipMode> {
        if let Some(k) = self
            .pending
            .iter()
            .position(|s| s.arm.is_none_or(|a| a == arm))
        {
            return Some(self.pending.remove(k).mode);
        }
        if let Some((c, rng)) = self.chance.as_mut() {
            if rng.random::<f64>() < c.probability {
                return Some(c.mode);
            }
        }
        None
    }

    fn try_grasp(&mut self, arm: Arm) {
        let p = self.tool_xy(arm);
        let Some(nearest) = self.within_reach(arm, p) else {
            return;
        };
        let Hold::Cloth { drop_after } = self.slip_plan(arm, p) else {
            return;
        };
        let held: Vec<u32> = self
            .cloth
            .within(p, self.config.cell.grasp.radius)
            .into_iter()
            .map(|k| k as u32)
            .collect();
        let start = self.grasp_start(nearest, p);
        if self.base.is_none() {
            self.base = Some(self.cloth.clone());
        }
        self.events.push(GraspEvent {
            step: self.step,
            arm,
            kind: GraspEventKind::Grasped {
                particles: held.len(),
            },
            tool: p,
        });
        self.grasps[arm.index()] = Some(Grasp {
            start,
            held,
            steps: 0,
            drop_after,
        });
    }

    /// The cloth particle nearest the tool of `arm` at `p`, when the
    /// gripper closes near enough to the cloth and low enough over it;
    /// otherwise `None`, the miss recorded.
    fn within_reach(&mut self, arm: Arm, p: [f64; 2]) -> Option<usize> {
        let z = self.tools[arm.index()].translation.vector.z;
        let cfg = self.config.cell.grasp;
        let thickness = self.config.cell.cloth_thickness;
        let table = self.config.cell.table_top_z;
        let (nearest, distance) = self.cloth.nearest(p)?;
        let surface = self
            .cloth
            .surface_height(p, cfg.radius, thickness)
            .unwrap_or(0.0);
        let height = z - (table + surface);
        if distance > cfg.radius || height > cfg.height_tolerance {
            self.events.push(GraspEvent {
                step: self.step,
                arm,
                kind: GraspEventKind::Missed { distance, height },
                tool: p,
            });
            return None;
        }
        Some(nearest)
    }

    /// What the slip planned for this grasp of `arm` (taken from the plan)
    /// makes of it; a grasp on nothing is recorded as a slip.
    fn slip_plan(&mut self, arm: Arm, p: [f64; 2]) -> Hold {
        let step = self.step;
        match self.take_slip(arm) {
            Some(SlipMode::HoldNothing) => {
                self.events.push(GraspEvent {
                    step,
                    arm,
                    kind: GraspEventKind::Slipped {
                        mode: SlipMode::HoldNothing,
                    },
                    tool: p,
                });
                Hold::Nothing
            }
            Some(SlipMode::ReleaseAfter { steps }) => Hold::Cloth {
                drop_after: Some(steps),
            },
            Some(SlipMode::ReleaseWithin { max_steps }) => {
                let n = match self.chance.as_mut() {
                    Some((_, rng)) => rng.random_range(0..=max_steps),
                    None => {
                        // A one-off slip without a generator: derive the
                        // draw from the step so it stays deterministic.
                        let mut r = ChaCha8Rng::seed_from_u64(step);
                        r.random_range(0..=max_steps)
                    }
                };
                Hold::Cloth {
                    drop_after: Some(n),
                }
            }
            None => Hold::Cloth { drop_after: None },
        }
    }

    /// Where a grasp at `p` starts in the cloth: once the cloth is being
    /// folded, in the cloth at the first grasp, unfolded if the nearest
    /// particle lies on the flap.
    fn grasp_start(&self, nearest: usize, p: [f64; 2]) -> [f64; 2] {
        match (&self.base, self.current_line()) {
            (Some(base), Some((line, _)))
                if line.signed_distance(base.positions()[nearest]) < -crate::cloth::ON_LINE =>
            {
                line.reflect(p)
            }
            _ => p,
        }
    }

    fn release(&mut self, arm: Arm, kind: GraspEventKind) {
        self.grasps[arm.index()] = None;
        let tool = self.tool_xy(arm);
        self.events.push(GraspEvent {
            step: self.step,
            arm,
            kind,
            tool,
        });
        if self.grasps.iter().all(Option::is_none) {
            self.cloth.flatten();
            self.base = None;
            self.cloth_version += 1;
        } else {
            self.update_fold();
        }
    }

    /// Renders the head camera image into `out` (RGB8, row-major,
    /// `width * height * 3` bytes).
    ///
    /// # Errors
    /// [`Error::ImageSize`] for a buffer of the wrong size.
    pub fn render_into(&mut self, out: &mut [u8]) -> Result<()> {
        match self.config.camera.arms {
            ArmView::Drawn => {
                self.renderer
                    .render(&self.cloth, self.cloth_version, &self.capsules, out)
            }
            ArmView::Transparent => self
                .renderer
                .render(&self.cloth, self.cloth_version, &[], out),
            ArmView::Masked => self.renderer.render_masked(
                &self.cloth,
                self.cloth_version,
                &self.capsules,
                &mut self.arm_memory,
                out,
            ),
        }
    }

    /// Renders the head camera's view of the scene without the arms (what
    /// a camera sees with the arms out of its view): the background an
    /// arm mask can start from.
    ///
    /// # Errors
    /// [`Error::ImageSize`] for a buffer of the wrong size.
    pub fn render_without_arms_into(&mut self, out: &mut [u8]) -> Result<()> {
        self.renderer
            .render(&self.cloth, self.cloth_version, &[], out)
    }

    /// Renders the head camera image.
    pub fn render(&mut self) -> Image {
        let c = self.config.camera;
        let mut img = Image::new(c.width, c.height);
        // The buffer has the camera's size, so this cannot fail.
        let _ = self.render_into(img.data_mut());
        img
    }

    /// The head camera's pinhole intrinsics at the output resolution,
    /// `[fx, fy, cx, cy]` (px): a point `(x, y, z)` of [`World::camera_pose`]'s
    /// frame appears at `(fx x / z + cx, fy y / z + cy)`, pixel centres at
    /// half-integers.
    pub fn camera_intrinsics(&self) -> [f64; 4] {
        self.renderer.intrinsics()
    }

    /// The head camera's optical frame in WAIST (z along the view, x to the
    /// image's right, y down it), at the configured head angles.
    pub fn camera_pose(&self) -> &Isometry3<f64> {
        &self.camera_pose
    }

    /// Where a WAIST point appears in the camera image (px), if it is in
    /// front of the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        self.renderer.project(p)
    }
}
