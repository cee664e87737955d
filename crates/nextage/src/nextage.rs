//! The Nextage Open wrapper: both arms, tool points in WAIST, named poses,
//! safety and error metrics.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use nalgebra::{Isometry3, Matrix6xX, Point3, Translation3, UnitQuaternion, Vector3};

use crate::chain::Chain;
use crate::error::{Error, Result};
use crate::ik::{IkOptions, IkResult, IkTarget};
use crate::model::{JointLimits, RobotModel};
use crate::safety;

/// Root link of the model: x forward, y left, z up.
pub const WAIST: &str = "WAIST";
/// The chest link, carried by [`CHEST_JOINT`].
pub const CHEST_LINK: &str = "CHEST_JOINT0_Link";
/// The chest yaw joint.
pub const CHEST_JOINT: &str = "CHEST_JOINT0";
/// The head pan and tilt joints.
pub const HEAD_JOINTS: [&str; 2] = ["HEAD_JOINT0", "HEAD_JOINT1"];
/// The link the head camera is mounted on.
pub const HEAD_LINK: &str = "HEAD_JOINT1_Link";
/// The head camera's optical frame in the project fixture (z along the view,
/// x to the image right, y down).
pub const HEAD_CAMERA_LINK: &str = "HEAD_CAMERA_OPTICAL_Link";
/// Floor height below WAIST (m), as in the hrpsys and Gazebo models.
pub const FLOOR_BELOW_WAIST: f64 = 0.97;
/// Tool point (chuck-hand grasp point) in `*ARM_JOINT5_Link` (m).
pub const TOOL_OFFSET: [f64; 3] = [-0.185, 0.0, -0.01];
/// Tool frame rotation in `*ARM_JOINT5_Link` as URDF roll, pitch, yaw (rad):
/// tool +z is the approach direction (-x of the wrist link), tool +x is -z
/// and tool +y is -y of the wrist link. At the initial pose the tool frame
/// points +z straight down with +x forward.
pub const TOOL_RPY: [f64; 3] = [0.0, std::f64::consts::FRAC_PI_2, std::f64::consts::PI];
/// Head camera body frame in `HEAD_JOINT1_Link` (m); an estimate, see the
/// fixture.
pub const HEAD_CAMERA_OFFSET: [f64; 3] = [0.07, 0.0, 0.06];
/// Rotation from the head camera body frame (x forward) to its optical frame
/// (z forward, x right, y down), as URDF roll, pitch, yaw.
pub const HEAD_CAMERA_OPTICAL_RPY: [f64; 3] = [
    -std::f64::consts::FRAC_PI_2,
    0.0,
    -std::f64::consts::FRAC_PI_2,
];
/// How far (m) a tool target may be over the body's midline (y = 0) on the
/// other arm's side: right-arm targets need y <= +0.05, left-arm targets
/// y >= -0.05. Keeps the arms from crossing.
pub const SIDE_MARGIN: f64 = 0.05;
/// Joints per arm.
pub const ARM_DOF: usize = 6;
/// Joints of both arms: RARM 0..5 then LARM 0..5 (the dataset's order).
pub const DUAL_ARM_DOF: usize = 12;

/// Six joint angles of one arm (rad), JOINT0 to JOINT5.
pub type ArmAngles = [f64; ARM_DOF];
/// Twelve arm joint angles (rad): RARM JOINT0..5 then LARM JOINT0..5.
pub type DualArmAngles = [f64; DUAL_ARM_DOF];

/// One of the two arms.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arm {
    /// The right arm (`RARM_*`), index 0.
    Right,
    /// The left arm (`LARM_*`), index 1.
    Left,
}

impl Arm {
    /// Both arms in dataset order: right, then left.
    pub const BOTH: [Arm; 2] = [Arm::Right, Arm::Left];

    /// 0 for the right arm, 1 for the left, the order used everywhere here.
    pub fn index(self) -> usize {
        match self {
            Arm::Right => 0,
            Arm::Left => 1,
        }
    }
    /// `"RARM"` or `"LARM"`.
    pub fn prefix(self) -> &'static str {
        match self {
            Arm::Right => "RARM",
            Arm::Left => "LARM",
        }
    }
    /// The arm's joint names, JOINT0 to JOINT5.
    pub fn joint_names(self) -> [&'static str; ARM_DOF] {
        match self {
            Arm::Right => [
                "RARM_JOINT0",
                "RARM_JOINT1",
                "RARM_JOINT2",
                "RARM_JOINT3",
                "RARM_JOINT4",
                "RARM_JOINT5",
            ],
            Arm::Left => [
                "LARM_JOINT0",
                "LARM_JOINT1",
                "LARM_JOINT2",
                "LARM_JOINT3",
                "LARM_JOINT4",
                "LARM_JOINT5",
            ],
        }
    }
    /// The wrist link, `*ARM_JOINT5_Link`.
    pub fn wrist_link(self) -> &'static str {
        match self {
            Arm::Right => "RARM_JOINT5_Link",
            Arm::Left => "LARM_JOINT5_Link",
        }
    }
    /// The tool link of the project fixture, `*ARM_TOOL_Link`.
    pub fn tool_link(self) -> &'static str {
        match self {
            Arm::Right => "RARM_TOOL_Link",
            Arm::Left => "LARM_TOOL_Link",
        }
    }
    /// The other arm.
    pub fn other(self) -> Arm {
        match self {
            Arm::Right => Arm::Left,
            Arm::Left => Arm::Right,
        }
    }
    /// Whether a WAIST-frame point is on this arm's side, allowing
    /// [`SIDE_MARGIN`] over the midline.
    pub fn on_own_side(self, point: &Point3<f64>) -> bool {
        match self {
            Arm::Right => point.y <= SIDE_MARGIN,
            Arm::Left => point.y >= -SIDE_MARGIN,
        }
    }
}

/// The mirror image of one arm's angles for the other arm (reflection in the
/// WAIST x-z plane): joints about z and x change sign, joints about y keep
/// it.
pub fn mirror_arm(q: &ArmAngles) -> ArmAngles {
    [-q[0], q[1], q[2], -q[3], q[4], -q[5]]
}

/// All 15 joint positions of the Nextage (rad).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NextageJoints {
    /// `CHEST_JOINT0`.
    pub chest: f64,
    /// `HEAD_JOINT0`, `HEAD_JOINT1`.
    pub head: [f64; 2],
    /// `RARM_JOINT0..5`.
    pub rarm: ArmAngles,
    /// `LARM_JOINT0..5`.
    pub larm: ArmAngles,
}

impl NextageJoints {
    /// Both arms from the 12-value dataset layout (RARM then LARM); chest
    /// and head at 0.
    pub fn from_arms(arms: &DualArmAngles) -> NextageJoints {
        let mut j = NextageJoints::default();
        j.rarm.copy_from_slice(&arms[..ARM_DOF]);
        j.larm.copy_from_slice(&arms[ARM_DOF..]);
        j
    }
    /// Like [`NextageJoints::from_arms`] from a slice, which must hold 12
    /// values.
    pub fn from_arm_slice(arms: &[f64]) -> Result<NextageJoints> {
        let a: &DualArmAngles = arms.try_into().map_err(|_| Error::DimensionMismatch {
            what: "dual-arm joint vector".to_owned(),
            expected: DUAL_ARM_DOF,
            got: arms.len(),
        })?;
        Ok(NextageJoints::from_arms(a))
    }
    /// The 12 arm angles, RARM then LARM.
    pub fn arms(&self) -> DualArmAngles {
        let mut a = [0.0; DUAL_ARM_DOF];
        a[..ARM_DOF].copy_from_slice(&self.rarm);
        a[ARM_DOF..].copy_from_slice(&self.larm);
        a
    }
    /// One arm's angles.
    pub fn arm(&self, arm: Arm) -> &ArmAngles {
        match arm {
            Arm::Right => &self.rarm,
            Arm::Left => &self.larm,
        }
    }
    /// One arm's angles, mutable.
    pub fn arm_mut(&mut self, arm: Arm) -> &mut ArmAngles {
        match arm {
            Arm::Right => &mut self.rarm,
            Arm::Left => &mut self.larm,
        }
    }
    /// Builds the state from angles in degrees.
    pub fn from_degrees(
        chest: f64,
        head: [f64; 2],
        rarm: ArmAngles,
        larm: ArmAngles,
    ) -> NextageJoints {
        NextageJoints {
            chest: chest.to_radians(),
            head: head.map(f64::to_radians),
            rarm: rarm.map(f64::to_radians),
            larm: larm.map(f64::to_radians),
        }
    }
    /// `(chest, head, rarm, larm)` in degrees.
    pub fn to_degrees(&self) -> (f64, [f64; 2], ArmAngles, ArmAngles) {
        (
            self.chest.to_degrees(),
            self.head.map(f64::to_degrees),
            self.rarm.map(f64::to_degrees),
            self.larm.map(f64::to_degrees),
        )
    }
    /// `(joint name, value)` for all 15 joints.
    pub fn named(&self) -> [(&'static str, f64); 15] {
        let r = Arm::Right.joint_names();
        let l = Arm::Left.joint_names();
        let mut out = [("", 0.0); 15];
        out[0] = (CHEST_JOINT, self.chest);
        out[1] = (HEAD_JOINTS[0], self.head[0]);
        out[2] = (HEAD_JOINTS[1], self.head[1]);
        for k in 0..ARM_DOF {
            out[3 + k] = (r[k], self.rarm[k]);
            out[9 + k] = (l[k], self.larm[k]);
        }
        out
    }
    /// Sets one joint by its URDF name; unknown names and NaN are errors.
    pub fn set(&mut self, joint: &str, value: f64) -> Result<()> {
        if !value.is_finite() {
            return Err(Error::NonFiniteAngle {
                joint: joint.to_owned(),
                value,
            });
        }
        let slot = match joint {
            CHEST_JOINT => &mut self.chest,
            "HEAD_JOINT0" => &mut self.head[0],
            "HEAD_JOINT1" => &mut self.head[1],
            _ => {
                let arm = if joint.starts_with("RARM_JOINT") {
                    Arm::Right
                } else if joint.starts_with("LARM_JOINT") {
                    Arm::Left
                } else {
                    return Err(Error::UnknownJoint(joint.to_owned()));
                };
                let k = arm
                    .joint_names()
                    .iter()
                    .position(|n| *n == joint)
                    .ok_or_else(|| Error::UnknownJoint(joint.to_owned()))?;
                &mut self.arm_mut(arm)[k]
            }
        };
        *slot = value;
        Ok(())
    }
    /// Checks that every value is finite, naming the first bad joint.
    pub fn check_finite(&self) -> Result<()> {
        for (name, v) in self.named() {
            if !v.is_finite() {
                return Err(Error::NonFiniteAngle {
                    joint: name.to_owned(),
                    value: v,
                });
            }
        }
        Ok(())
    }
}

/// Named whole-body poses of the Nextage Open.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NamedPose {
    /// Every joint at 0.
    Zero,
    /// The documented initial pose (hands down in front of the body):
    /// RARM -0.6, 0, -100, 15.2, 9.4, 3.2 deg; LARM 0.6, 0, -100, -15.2,
    /// 9.4, -3.2 deg; chest and head 0. The wrist is then at
    /// (0.325575, -/+0.182363, 0.067625) m in WAIST.
    Initial,
    /// The Nextage OffPose (arms folded up, used before servo off):
    /// RARM 25, -140, -150, 45, 0, 0 deg; LARM -25, -140, -150, -45, 0, 0
    /// deg. Its -140 deg on JOINT1 is 9.5e-7 rad below the URDF limit, inside
    /// [`LIMIT_TOLERANCE`](crate::LIMIT_TOLERANCE).
    Off,
}

impl NamedPose {
    /// Every named pose.
    pub const ALL: [NamedPose; 3] = [NamedPose::Zero, NamedPose::Initial, NamedPose::Off];

    /// Lower-case name: `zero`, `initial`, `off`.
    pub fn name(self) -> &'static str {
        match self {
            NamedPose::Zero => "zero",
            NamedPose::Initial => "initial",
            NamedPose::Off => "off",
        }
    }
    /// `(chest, head, rarm, larm)` in degrees, as documented.
    pub fn degrees(self) -> (f64, [f64; 2], ArmAngles, ArmAngles) {
        match self {
            NamedPose::Zero => (0.0, [0.0; 2], [0.0; 6], [0.0; 6]),
            NamedPose::Initial => (
                0.0,
                [0.0; 2],
                [-0.6, 0.0, -100.0, 15.2, 9.4, 3.2],
                [0.6, 0.0, -100.0, -15.2, 9.4, -3.2],
            ),
            NamedPose::Off => (
                0.0,
                [0.0; 2],
                [25.0, -140.0, -150.0, 45.0, 0.0, 0.0],
                [-25.0, -140.0, -150.0, -45.0, 0.0, 0.0],
            ),
        }
    }
    /// The pose in radians.
    pub fn joints(self) -> NextageJoints {
        let (c, h, r, l) = self.degrees();
        NextageJoints::from_degrees(c, h, r, l)
    }
}

impl FromStr for NamedPose {
    type Err = Error;
    /// Case-insensitive; accepts `zero`, `initial` (`init`, `initialpose`)
    /// and `off` (`offpose`).
    fn from_str(s: &str) -> Result<NamedPose> {
        match s.to_ascii_lowercase().as_str() {
            "zero" => Ok(NamedPose::Zero),
            "initial" | "init" | "initialpose" | "initial_pose" => Ok(NamedPose::Initial),
            "off" | "offpose" | "off_pose" => Ok(NamedPose::Off),
            _ => Err(Error::UnknownPose(s.to_owned())),
        }
    }
}

/// Poses of the Nextage frames in WAIST at one joint state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NextageFrames {
    /// Tool frames, `[right, left]`.
    pub tool: [Isometry3<f64>; 2],
    /// Wrist frames (`*ARM_JOINT5_Link`), `[right, left]`.
    pub wrist: [Isometry3<f64>; 2],
    /// The head camera optical frame.
    pub head_camera: Isometry3<f64>,
}

/// Tool-point position error, in centimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolError {
    /// Right arm (cm).
    pub right_cm: f64,
    /// Left arm (cm).
    pub left_cm: f64,
}

impl ToolError {
    /// The mean of both arms (cm).
    pub fn mean_cm(&self) -> f64 {
        0.5 * (self.right_cm + self.left_cm)
    }
}

/// What [`Nextage::move_tools`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovedArms {
    /// The 12 arm angles, RARM then LARM.
    pub arms: DualArmAngles,
    /// The larger of the two arms' tool position errors (m).
    pub position_error: f64,
    /// The larger of the two arms' tool orientation errors (rad).
    pub orientation_error: f64,
    /// Both arms' IK converged.
    pub converged: bool,
}

/// What [`Nextage::reachability`] found for a tool target.
#[derive(Debug, Clone, PartialEq)]
pub struct Reachability {
    /// The IK converged and the target is on the arm's own side.
    pub reachable: bool,
    /// The target position is on the arm's side of the midline
    /// ([`Arm::on_own_side`]).
    pub on_own_side: bool,
    /// The best IK result over all seeds tried (the first converged one, or
    /// the one with the smallest residual).
    pub best: IkResult,
    /// How many seeds were tried.
    pub seeds_tried: usize,
}

fn iso(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

/// The Nextage Open: both arms' chains, ready for the controller and the
/// simulator.
///
/// Arm chains run from the chest link to the tool frame (6 joints); poses are
/// returned in WAIST with the chest yaw applied. The 7-joint chains
/// WAIST -> tool (chest first) are there for whole-body use.
#[derive(Debug, Clone)]
pub struct Nextage {
    model: RobotModel,
    chest: Chain,
    arms: [Chain; 2],
    arms_with_chest: [Chain; 2],
    tool_in_wrist: [Isometry3<f64>; 2],
    head_camera: Chain,
    model_index: [usize; 15],
}

/// The text of `fixtures/nextage/nextage_open.urdf`, embedded at compile time.
pub const BUNDLED_URDF: &str = include_str!("../../../fixtures/nextage/nextage_open.urdf");

/// An error unless `model` has the link `name`.
fn need_link(model: &RobotModel, name: &str) -> Result<()> {
    if model.has_link(name) {
        Ok(())
    } else {
        Err(Error::NotNextage(format!("missing link `{name}`")))
    }
}

/// The chain of `arm` from `base` to its tool frame, and the tool frame
/// in the wrist's: the model's `*ARM_TOOL_Link` when it has one (fixed to
/// the wrist), else [`TOOL_OFFSET`] appended to the wrist.
fn arm_chain(model: &RobotModel, arm: Arm, base: &str) -> Result<(Chain, Isometry3<f64>)> {
    need_link(model, arm.wrist_link())?;
    let to_wrist = model.chain(base, arm.wrist_link())?;
    if !model.has_link(arm.tool_link()) {
        let tool_offset = iso(TOOL_OFFSET, TOOL_RPY);
        return Ok((
            to_wrist.with_tip_offset(&tool_offset, arm.tool_link()),
            tool_offset,
        ));
    }
    let tool_in_wrist = model.chain(arm.wrist_link(), arm.tool_link())?;
    if tool_in_wrist.dof() != 0 {
        return Err(Error::NotNextage(format!(
            "`{}` must be fixed to `{}`",
            arm.tool_link(),
            arm.wrist_link()
        )));
    }
    Ok((
        model.chain(base, arm.tool_link())?,
        tool_in_wrist.forward(&[])?,
    ))
}

/// The chain from the waist to the head camera's optical frame: the
/// model's [`HEAD_CAMERA_LINK`] when it has one, else the documented
/// offset from the head link; it must move with the chest and both head
/// joints, in that order.
fn head_camera_chain(model: &RobotModel) -> Result<Chain> {
    let head_camera = if model.has_link(HEAD_CAMERA_LINK) {
        model.chain(WAIST, HEAD_CAMERA_LINK)?
    } else {
        let cam = iso(HEAD_CAMERA_OFFSET, [0.0; 3]) * iso([0.0; 3], HEAD_CAMERA_OPTICAL_RPY);
        model
            .chain(WAIST, HEAD_LINK)?
            .with_tip_offset(&cam, HEAD_CAMERA_LINK)
    };
    if head_camera.joint_names() != [CHEST_JOINT, HEAD_JOINTS[0], HEAD_JOINTS[1]] {
        return Err(Error::NotNextage(format!(
            "chain {WAIST} -> {} has joints {:?}",
            head_camera.tip(),
            head_camera.joint_names()
        )));
    }
    Ok(head_camera)
}

impl Nextage {
    /// The project fixture, `fixtures/nextage/nextage_open.urdf`, at its
    /// place in this source tree (found from this crate's manifest
    /// directory at compile time).
    pub fn bundled_urdf_path() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/nextage/nextage_open.urdf")
    }
    /// The project's model, compiled into the binary from
    /// [`Nextage::bundled_urdf_path`], so programs need no files at run time.
    pub fn bundled() -> Result<Nextage> {
        Nextage::from_urdf_str(BUNDLED_URDF)
    }
    /// Loads a Nextage URDF file.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Nextage> {
        Nextage::new(RobotModel::from_urdf_file(path)?)
    }
    /// Parses a Nextage URDF.
    pub fn from_urdf_str(text: &str) -> Result<Nextage> {
        Nextage::new(RobotModel::from_urdf_str(text)?)
    }

    /// Wraps a model. It needs the Nextage links and joints (WAIST, the
    /// chest, both arms' JOINT0..5, HEAD_JOINT0/1). Tool and camera frames
    /// are taken from the model when it has them (`*ARM_TOOL_Link`,
    /// [`HEAD_CAMERA_LINK`]); otherwise, as with the public NextageOpen.urdf,
    /// the documented offsets ([`TOOL_OFFSET`], [`HEAD_CAMERA_OFFSET`]) are
    /// appended.
    pub fn new(model: RobotModel) -> Result<Nextage> {
        for link in [WAIST, CHEST_LINK, HEAD_LINK] {
            need_link(&model, link)?;
        }
        let (r, r_tool) = arm_chain(&model, Arm::Right, CHEST_LINK)?;
        let (l, l_tool) = arm_chain(&model, Arm::Left, CHEST_LINK)?;
        let (rc, _) = arm_chain(&model, Arm::Right, WAIST)?;
        let (lc, _) = arm_chain(&model, Arm::Left, WAIST)?;
        for (arm, c) in [(Arm::Right, &r), (Arm::Left, &l)] {
            if c.joint_names()
                .iter()
                .map(String::as_str)
                .ne(arm.joint_names())
            {
                return Err(Error::NotNextage(format!(
                    "chain {CHEST_LINK} -> {} has joints {:?}",
                    c.tip(),
                    c.joint_names()
                )));
            }
        }
        let chest = model.chain(WAIST, CHEST_LINK)?;
        if chest.joint_names() != [CHEST_JOINT] {
            return Err(Error::NotNextage(format!(
                "chain {WAIST} -> {CHEST_LINK} has joints {:?}",
                chest.joint_names()
            )));
        }
        let head_camera = head_camera_chain(&model)?;
        let mut model_index = [0usize; 15];
        for (slot, (name, _)) in model_index.iter_mut().zip(NextageJoints::default().named()) {
            *slot = model.dof_index(name)?;
        }
        Ok(Nextage {
            model,
            chest,
            arms: [r, l],
            arms_with_chest: [rc, lc],
            tool_in_wrist: [r_tool, l_tool],
            head_camera,
            model_index,
        })
    }

    /// The underlying model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }
    /// The arm chain from the chest link to the tool frame (6 joints).
    pub fn arm_chain(&self, arm: Arm) -> &Chain {
        &self.arms[arm.index()]
    }
    /// The chain from WAIST to the tool frame, chest joint first (7 joints).
    pub fn arm_chain_with_chest(&self, arm: Arm) -> &Chain {
        &self.arms_with_chest[arm.index()]
    }
    /// The chain WAIST -> chest link (the chest joint).
    pub fn chest_chain(&self) -> &Chain {
        &self.chest
    }
    /// The chain WAIST -> head camera optical frame (chest, head pan, tilt).
    pub fn head_camera_chain(&self) -> &Chain {
        &self.head_camera
    }
    /// The tool frame's pose in the wrist frame (`*ARM_JOINT5_Link`).
    pub fn tool_in_wrist(&self, arm: Arm) -> &Isometry3<f64> {
        &self.tool_in_wrist[arm.index()]
    }
    /// One arm's joint limits, JOINT0 to JOINT5.
    pub fn arm_limits(&self, arm: Arm) -> &[JointLimits] {
        self.arms[arm.index()].limits()
    }
    /// Limits of the 12 arm joints, RARM then LARM.
    pub fn dual_arm_limits(&self) -> [JointLimits; DUAL_ARM_DOF] {
        let mut out = [JointLimits::UNBOUNDED; DUAL_ARM_DOF];
        out[..ARM_DOF].copy_from_slice(self.arm_limits(Arm::Right));
        out[ARM_DOF..].copy_from_slice(self.arm_limits(Arm::Left));
        out
    }

    /// The 15 joint values in the model's position-vector order.
    pub fn model_position(&self, j: &NextageJoints) -> Vec<f64> {
        let mut q = vec![0.0; self.model.dof()];
        for (&i, (_, v)) in self.model_index.iter().zip(j.named()) {
            q[i] = v;
        }
        q
    }
    /// The Nextage joints out of a model position vector.
    pub fn joints_from_model_position(&self, q: &[f64]) -> Result<NextageJoints> {
        self.model.check_position(q)?;
        let mut j = NextageJoints::default();
        for (&i, (name, _)) in self
            .model_index
            .iter()
            .zip(NextageJoints::default().named())
        {
            j.set(name, q[i])?;
        }
        Ok(j)
    }

    fn check_arm(&self, arm: Arm, q: &ArmAngles) -> Result<()> {
        self.arms[arm.index()].check(q)
    }
    fn check_chest(chest: f64) -> Result<()> {
        if chest.is_finite() {
            Ok(())
        } else {
            Err(Error::NonFiniteAngle {
                joint: CHEST_JOINT.to_owned(),
                value: chest,
            })
        }
    }

    /// Pose of the chest link in WAIST at chest angle `chest`.
    pub fn chest_pose(&self, chest: f64) -> Result<Isometry3<f64>> {
        self.chest.forward(&[chest])
    }

    /// Tool frame pose in WAIST.
    pub fn tool_pose(&self, arm: Arm, q: &ArmAngles, chest: f64) -> Result<Isometry3<f64>> {
        self.check_arm(arm, q)?;
        Self::check_chest(chest)?;
        let t = self.arms[arm.index()].forward_unchecked(q);
        Ok(self.chest.forward_unchecked(&[chest]) * t)
    }

    /// Wrist (`*ARM_JOINT5_Link`) pose in WAIST.
    pub fn wrist_pose(&self, arm: Arm, q: &ArmAngles, chest: f64) -> Result<Isometry3<f64>> {
        Ok(self.tool_pose(arm, q, chest)? * self.tool_in_wrist[arm.index()].inverse())
    }

    /// Both tool points in WAIST for the 12 dataset angles (chest at 0):
    /// `[right, left]`.
    pub fn tool_points(&self, arms: &DualArmAngles) -> Result<[Point3<f64>; 2]> {
        let j = NextageJoints::from_arms(arms);
        let r = self.tool_pose(Arm::Right, &j.rarm, 0.0)?;
        let l = self.tool_pose(Arm::Left, &j.larm, 0.0)?;
        Ok([
            Point3::from(r.translation.vector),
            Point3::from(l.translation.vector),
        ])
    }

    /// Tool, wrist and head camera poses in WAIST.
    pub fn forward(&self, j: &NextageJoints) -> Result<NextageFrames> {
        j.check_finite()?;
        let tool = [
            self.tool_pose(Arm::Right, &j.rarm, j.chest)?,
            self.tool_pose(Arm::Left, &j.larm, j.chest)?,
        ];
        let wrist = [
            tool[0] * self.tool_in_wrist[0].inverse(),
            tool[1] * self.tool_in_wrist[1].inverse(),
        ];
        let head_camera = self.head_camera.forward(&[j.chest, j.head[0], j.head[1]])?;
        Ok(NextageFrames {
            tool,
            wrist,
            head_camera,
        })
    }

    /// Geometric Jacobian of one arm's tool frame in WAIST (6 x 6, columns
    /// JOINT0..5), at chest angle `chest`.
    pub fn arm_jacobian(&self, arm: Arm, q: &ArmAngles, chest: f64) -> Result<Matrix6xX<f64>> {
        Self::check_chest(chest)?;
        let mut jac = self.arms[arm.index()].jacobian(q)?;
        if chest != 0.0 {
            let r = self.chest.forward_unchecked(&[chest]).rotation;
            for mut col in jac.column_iter_mut() {
                let v = r * Vector3::new(col[0], col[1], col[2]);
                let w = r * Vector3::new(col[3], col[4], col[5]);
                col.copy_from_slice(&[v.x, v.y, v.z, w.x, w.y, w.z]);
            }
        }
        Ok(jac)
    }

    /// Inverse kinematics of one arm for a tool target in WAIST, with the
    /// chest held at `chest`. `seed` is the warm start.
    pub fn solve_ik(
        &self,
        arm: Arm,
        target: &IkTarget,
        seed: &ArmAngles,
        chest: f64,
        opts: &IkOptions,
    ) -> Result<IkResult> {
        Self::check_chest(chest)?;
        let chest_pose = self.chest.forward_unchecked(&[chest]);
        let local = target.transformed(&chest_pose.inverse());
        self.arms[arm.index()].solve_ik(&local, seed, opts)
    }

    /// Inverse kinematics of one arm with the chest joint free: `seed` and
    /// the result are `[chest, JOINT0..5]`. The target is in WAIST.
    pub fn solve_ik_with_chest(
        &self,
        arm: Arm,
        target: &IkTarget,
        seed: &[f64; 7],
        opts: &IkOptions,
    ) -> Result<IkResult> {
        self.arms_with_chest[arm.index()].solve_ik(target, seed, opts)
    }

    /// Seeds tried by [`Nextage::reachability`] after the caller's: the
    /// initial pose and variations of it that cover the table-top workspace.
    pub fn reach_seeds(arm: Arm) -> Vec<ArmAngles> {
        let base = [-0.6, 0.0, -100.0, 15.2, 9.4, 3.2];
        let variants: [[f64; 6]; 6] = [
            base,
            [-0.6, -30.0, -110.0, 15.2, 30.0, 3.2],
            [-0.6, -60.0, -60.0, 15.2, 20.0, 3.2],
            [-30.0, -20.0, -120.0, 30.0, 20.0, 0.0],
            [30.0, -20.0, -120.0, -10.0, 20.0, 0.0],
            [0.0, -80.0, -30.0, 0.0, 20.0, 0.0],
        ];
        variants
            .iter()
            .map(|v| {
                let right = v.map(f64::to_radians);
                match arm {
                    Arm::Right => right,
                    Arm::Left => mirror_arm(&right),
                }
            })
            .collect()
    }

    /// Whether a tool target (in WAIST, chest at `chest`) can be reached:
    /// IK is run from `seed` (if given) and then from
    /// [`Nextage::reach_seeds`] until one converges. The target is also
    /// checked to be on the arm's own side ([`SIDE_MARGIN`]).
    pub fn reachability(
        &self,
        arm: Arm,
        target: &IkTarget,
        seed: Option<&ArmAngles>,
        chest: f64,
        opts: &IkOptions,
    ) -> Result<Reachability> {
        target.validate()?;
        let on_own_side = arm.on_own_side(&target.position());
        let mut seeds = Vec::with_capacity(7);
        if let Some(s) = seed {
            seeds.push(*s);
        }
        seeds.extend(Self::reach_seeds(arm));
        let mut best: Option<IkResult> = None;
        let mut tried = 0;
        for s in &seeds {
            tried += 1;
            let r = self.solve_ik(arm, target, s, chest, opts)?;
            let better = match &best {
                None => true,
                Some(b) => r.converged || r.residual < b.residual,
            };
            let done = r.converged;
            if better {
                best = Some(r);
            }
            if done {
                break;
            }
        }
        let best = best.ok_or(Error::Empty("reachability seeds"))?;
        Ok(Reachability {
            reachable: best.converged && on_own_side,
            on_own_side,
            best,
            seeds_tried: tried,
        })
    }

    /// Shorthand for [`Nextage::reachability`] with the chest at 0, no
    /// caller seed and default IK options.
    pub fn is_reachable(&self, arm: Arm, target: &IkTarget) -> Result<bool> {
        Ok(self
            .reachability(arm, target, None, 0.0, &IkOptions::default())?
            .reachable)
    }

    /// The 12 arm angles (chest at 0) that put both tool frames where
    /// `motion` moves them: each tool pose `T` becomes `motion * T`, a rigid
    /// motion of the whole workspace (for a shirt moved on the table, a
    /// translation and a turn about the vertical). Each arm's full 6-D pose
    /// is solved from `seed` (for a trajectory, the previous step's result,
    /// so that the solution stays on one branch). Limits are respected; an
    /// unreachable pose gives the solver's best, with its error in
    /// [`MovedArms::position_error`] and `converged` false.
    ///
    /// # Errors
    /// When an angle is not finite or the solver's settings are unusable.
    pub fn move_tools(
        &self,
        arms: &DualArmAngles,
        motion: &Isometry3<f64>,
        seed: &DualArmAngles,
    ) -> Result<MovedArms> {
        let j = NextageJoints::from_arms(arms);
        let s = NextageJoints::from_arms(seed);
        let opts = IkOptions::default();
        let mut out = NextageJoints::from_arms(arms);
        let mut moved = MovedArms {
            arms: *arms,
            position_error: 0.0,
            orientation_error: 0.0,
            converged: true,
        };
        for arm in [Arm::Right, Arm::Left] {
            let target = IkTarget::Pose(motion * self.tool_pose(arm, j.arm(arm), 0.0)?);
            let r = self.solve_ik(arm, &target, s.arm(arm), 0.0, &opts)?;
            let q = r.q_array::<ARM_DOF>().ok_or(Error::Empty("IK result"))?;
            *out.arm_mut(arm) = q;
            moved.position_error = moved.position_error.max(r.position_error);
            moved.orientation_error = moved.orientation_error.max(r.orientation_error);
            moved.converged &= r.converged;
        }
        moved.arms = out.arms();
        Ok(moved)
    }

    /// Checks every joint against its limits (allowing
    /// [`LIMIT_TOLERANCE`](crate::LIMIT_TOLERANCE)), naming the first joint that is out.
    pub fn check_limits(&self, j: &NextageJoints) -> Result<()> {
        self.model.check_limits(&self.model_position(j))
    }

    /// Checks 12 dataset arm angles against the limits (allowing
    /// [`LIMIT_TOLERANCE`](crate::LIMIT_TOLERANCE)).
    pub fn check_arm_limits(&self, arms: &DualArmAngles) -> Result<()> {
        let j = NextageJoints::from_arms(arms);
        for arm in Arm::BOTH {
            self.arms[arm.index()].check_limits(j.arm(arm))?;
        }
        Ok(())
    }

    /// Every joint clamped into its limits.
    pub fn clamp(&self, j: &NextageJoints) -> NextageJoints {
        let mut q = self.model_position(j);
        self.model.clamp_position(&mut q);
        let mut out = *j;
        for (&i, (name, _)) in self.model_index.iter().zip(j.named()) {
            // Names come from `named()`, so `set` cannot fail on them; a NaN
            // stays NaN in the copy.
            let _ = out.set(name, q[i]);
        }
        out
    }

    /// The 12 arm angles clamped into their limits.
    pub fn clamp_arms(&self, arms: &DualArmAngles) -> DualArmAngles {
        let limits = self.dual_arm_limits();
        let mut out = *arms;
        for (v, l) in out.iter_mut().zip(&limits) {
            *v = l.clamp(*v);
        }
        out
    }

    /// Caps the change from `prev` to `next` so no arm joint moves more than
    /// `max_delta` rad (one scale factor for the whole step; see
    /// [`safety::cap_step`]).
    pub fn cap_step(
        &self,
        prev: &DualArmAngles,
        next: &DualArmAngles,
        max_delta: f64,
    ) -> Result<DualArmAngles> {
        let v = safety::cap_step(prev, next, max_delta)?;
        let mut out = [0.0; DUAL_ARM_DOF];
        out.copy_from_slice(&v);
        Ok(out)
    }

    /// Caps the change from `prev` to `next` to what the URDF velocity limits
    /// allow in `dt` seconds (`velocity * dt` per joint; one scale factor for
    /// the whole step, see [`safety::cap_step_per_joint`]).
    pub fn cap_step_by_velocity(
        &self,
        prev: &DualArmAngles,
        next: &DualArmAngles,
        dt: f64,
    ) -> Result<DualArmAngles> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(Error::InvalidParameter {
                name: "dt",
                value: dt,
                reason: "must be finite and > 0",
            });
        }
        let caps: Vec<f64> = self
            .dual_arm_limits()
            .iter()
            .map(|l| l.velocity * dt)
            .collect();
        let v = safety::cap_step_per_joint(prev, next, &caps)?;
        let mut out = [0.0; DUAL_ARM_DOF];
        out.copy_from_slice(&v);
        Ok(out)
    }

    /// The controller's guard for one command: rejects NaN, clamps `next`
    /// into the limits, then caps the step from `prev` to `max_delta` rad.
    pub fn safe_command(
        &self,
        prev: &DualArmAngles,
        next: &DualArmAngles,
        max_delta: f64,
    ) -> Result<DualArmAngles> {
        for (k, &v) in prev.iter().chain(next.iter()).enumerate() {
            if !v.is_finite() {
                let arm = if k % DUAL_ARM_DOF < ARM_DOF {
                    Arm::Right
                } else {
                    Arm::Left
                };
                return Err(Error::NonFiniteAngle {
                    joint: arm.joint_names()[k % ARM_DOF].to_owned(),
                    value: v,
                });
            }
        }
        let clamped = self.clamp_arms(next);
        self.cap_step(prev, &clamped, max_delta)
    }

    fn trajectory_check(trajectory: &[DualArmAngles]) -> Result<()> {
        if trajectory.is_empty() {
            return Err(Error::Empty("trajectory"));
        }
        Ok(())
    }

    /// Mean tool-point distance (cm) between two trajectories of 12 dataset
    /// angles (chest at 0), per arm: `mean_t |p(reference_t) - p(actual_t)|`.
    /// This turns a joint-space prediction error into a tool-point error.
    pub fn tool_error_cm(
        &self,
        reference: &[DualArmAngles],
        actual: &[DualArmAngles],
    ) -> Result<ToolError> {
        Self::trajectory_check(reference)?;
        if reference.len() != actual.len() {
            return Err(Error::DimensionMismatch {
                what: "actual trajectory (vs reference)".to_owned(),
                expected: reference.len(),
                got: actual.len(),
            });
        }
        let mut sum = [0.0; 2];
        for (a, b) in reference.iter().zip(actual) {
            let pa = self.tool_points(a)?;
            let pb = self.tool_points(b)?;
            for k in 0..2 {
                sum[k] += (pa[k] - pb[k]).norm();
            }
        }
        let n = reference.len() as f64;
        Ok(ToolError {
            right_cm: 100.0 * sum[0] / n,
            left_cm: 100.0 * sum[1] / n,
        })
    }

    /// Mean tool-point displacement (cm) caused by adding the same joint
    /// error `joint_error` (rad, 12 dataset values) at every pose of
    /// `trajectory`: `mean_t |p(q_t + e) - p(q_t)|`.
    pub fn tool_error_from_offset_cm(
        &self,
        trajectory: &[DualArmAngles],
        joint_error: &DualArmAngles,
    ) -> Result<ToolError> {
        Self::trajectory_check(trajectory)?;
        let shifted: Vec<DualArmAngles> = trajectory
            .iter()
            .map(|q| {
                let mut s = *q;
                for (v, e) in s.iter_mut().zip(joint_error) {
                    *v += e;
                }
                s
            })
            .collect();
        self.tool_error_cm(trajectory, &shifted)
    }

    /// Expected tool-point error (cm) for a joint-space mean squared error.
    ///
    /// Models the joint error as independent, zero-mean, with variance `mse`
    /// (rad²) on every arm joint. To first order the tool-point error at
    /// pose `q` is `J_p(q) e`, whose root mean square is
    /// `sqrt(mse) * ||J_p(q)||_F` (`J_p`: the 3 x 6 position rows of the
    /// tool Jacobian). This returns that RMS error averaged over the poses of
    /// `trajectory`, per arm. A single-pose slice gives the value at that
    /// pose. `mse` is in rad²: convert normalised network outputs back to
    /// radians first.
    pub fn tool_error_from_mse_cm(
        &self,
        trajectory: &[DualArmAngles],
        mse: f64,
    ) -> Result<ToolError> {
        Self::trajectory_check(trajectory)?;
        if !(mse.is_finite() && mse >= 0.0) {
            return Err(Error::InvalidParameter {
                name: "mse",
                value: mse,
                reason: "must be finite and >= 0",
            });
        }
        let sigma = mse.sqrt();
        let mut sum = [0.0; 2];
        let mut jac = Matrix6xX::zeros(ARM_DOF);
        for q in trajectory {
            let j = NextageJoints::from_arms(q);
            for arm in Arm::BOTH {
                self.arms[arm.index()].jacobian_into(j.arm(arm), &mut jac)?;
                // The chest rotation (0 here) would not change the norm.
                let fro = jac.fixed_rows::<3>(0).norm();
                sum[arm.index()] += sigma * fro;
            }
        }
        let n = trajectory.len() as f64;
        Ok(ToolError {
            right_cm: 100.0 * sum[0] / n,
            left_cm: 100.0 * sum[1] / n,
        })
    }

    /// Whether a joint state is inside the limits (with [`LIMIT_TOLERANCE`](crate::LIMIT_TOLERANCE)).
    pub fn within_limits(&self, j: &NextageJoints) -> bool {
        self.check_limits(j).is_ok()
    }
}
