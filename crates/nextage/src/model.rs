//! The robot model: links and joints read from a URDF, checked to form a tree.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::chain::Chain;
use crate::error::{Error, LinkRole, Result};

/// Angles (or prismatic positions) may exceed a limit by this much and still
/// count as inside it: 1e-5 rad, about 0.0006 degrees.
///
/// The URDF limits are written with six significant digits (`-2.44346` for
/// -140 degrees), so a pose given in whole degrees can land up to 5e-6 rad
/// outside a limit after conversion: OffPose's -140 degrees on `*ARM_JOINT1` is
/// -2.4434609528 rad, 9.5e-7 rad below the written limit. The tolerance covers
/// that rounding and is far below the robot's encoder resolution. Clamping
/// always clamps to the exact written limits.
pub const LIMIT_TOLERANCE: f64 = 1e-5;

/// How a joint moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about the axis, within limits.
    Revolute,
    /// Rotation about the axis without limits.
    Continuous,
    /// Translation along the axis, within limits.
    Prismatic,
    /// No motion.
    Fixed,
}

impl JointKind {
    /// Whether the joint has a position variable.
    pub fn is_movable(self) -> bool {
        !matches!(self, JointKind::Fixed)
    }

    /// The URDF type name.
    pub fn as_str(self) -> &'static str {
        match self {
            JointKind::Revolute => "revolute",
            JointKind::Continuous => "continuous",
            JointKind::Prismatic => "prismatic",
            JointKind::Fixed => "fixed",
        }
    }
}

/// Position limits of one joint (radians or metres), with velocity and effort.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lowest allowed position.
    pub lower: f64,
    /// Highest allowed position.
    pub upper: f64,
    /// Maximum speed (rad/s or m/s); infinite when unknown.
    pub velocity: f64,
    /// Maximum effort (N m or N); infinite when unknown.
    pub effort: f64,
}

impl JointLimits {
    /// Limits that allow every position (continuous joints).
    pub const UNBOUNDED: JointLimits = JointLimits {
        lower: f64::NEG_INFINITY,
        upper: f64::INFINITY,
        velocity: f64::INFINITY,
        effort: f64::INFINITY,
    };

    /// Whether `q` lies in `[lower - tol, upper + tol]`. NaN is never inside.
    pub fn contains(&self, q: f64, tol: f64) -> bool {
        q >= self.lower - tol && q <= self.upper + tol
    }

    /// `q` clamped to `[lower, upper]`. NaN stays NaN (callers validate first).
    pub fn clamp(&self, q: f64) -> f64 {
        if q < self.lower {
            self.lower
        } else if q > self.upper {
            self.upper
        } else {
            q
        }
    }

    /// The middle of the range, or 0 for unbounded limits.
    pub fn center(&self) -> f64 {
        if self.lower.is_finite() && self.upper.is_finite() {
            0.5 * (self.lower + self.upper)
        } else {
            0.0
        }
    }
}

/// One link (a coordinate frame) of the model.
#[derive(Debug, Clone)]
pub struct Link {
    name: String,
    parent_joint: Option<usize>,
    child_joints: Vec<usize>,
}

impl Link {
    /// The link's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Index (into [`RobotModel::joints`]) of the joint whose child this link
    /// is; `None` for a root.
    pub fn parent_joint(&self) -> Option<usize> {
        self.parent_joint
    }
    /// Indices of the joints whose parent this link is.
    pub fn child_joints(&self) -> &[usize] {
        &self.child_joints
    }
}

/// One joint of the model.
#[derive(Debug, Clone)]
pub struct Joint {
    name: String,
    kind: JointKind,
    parent: usize,
    child: usize,
    origin: Isometry3<f64>,
    axis: Unit<Vector3<f64>>,
    limits: JointLimits,
    dof_index: Option<usize>,
}

impl Joint {
    /// The joint's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// How the joint moves.
    pub fn kind(&self) -> JointKind {
        self.kind
    }
    /// Index of the parent link in [`RobotModel::links`].
    pub fn parent(&self) -> usize {
        self.parent
    }
    /// Index of the child link in [`RobotModel::links`].
    pub fn child(&self) -> usize {
        self.child
    }
    /// Pose of the joint frame (at zero position) in the parent link frame.
    pub fn origin(&self) -> &Isometry3<f64> {
        &self.origin
    }
    /// Unit axis of motion in the joint frame.
    pub fn axis(&self) -> &Unit<Vector3<f64>> {
        &self.axis
    }
    /// Position limits; [`JointLimits::UNBOUNDED`] for continuous and fixed
    /// joints.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }
    /// Index of this joint in the model's position vector; `None` if fixed.
    pub fn dof_index(&self) -> Option<usize> {
        self.dof_index
    }

    /// Transform from the parent link frame to the child link frame at
    /// position `q` (ignored for fixed joints).
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        match self.kind {
            JointKind::Fixed => self.origin,
            JointKind::Revolute | JointKind::Continuous => {
                self.origin * UnitQuaternion::from_axis_angle(&self.axis, q)
            }
            JointKind::Prismatic => self.origin * Translation3::from(self.axis.into_inner() * q),
        }
    }
}

/// A kinematic tree read from a URDF.
///
/// Links and joints keep the order of the file. The movable joints (revolute,
/// continuous, prismatic) form the model's position vector, also in file
/// order; see [`RobotModel::dof_names`]. A file may hold several unconnected
/// trees; each link's pose from [`RobotModel::forward_kinematics`] is then
/// relative to the root of its own tree.
#[derive(Debug, Clone)]
pub struct RobotModel {
    name: String,
    links: Vec<Link>,
    joints: Vec<Joint>,
    roots: Vec<usize>,
    link_map: HashMap<String, usize>,
    joint_map: HashMap<String, usize>,
    dofs: Vec<usize>,
    fk_order: Vec<usize>,
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// The links of a URDF in file order, and their indices by name.
fn read_links(urdf: &[urdf_rs::Link]) -> Result<(Vec<Link>, HashMap<String, usize>)> {
    if urdf.is_empty() {
        return Err(Error::NoLinks);
    }
    let mut links = Vec::with_capacity(urdf.len());
    let mut link_map = HashMap::with_capacity(urdf.len());
    for l in urdf {
        if link_map.insert(l.name.clone(), links.len()).is_some() {
            return Err(Error::DuplicateLink(l.name.clone()));
        }
        links.push(Link {
            name: l.name.clone(),
            parent_joint: None,
            child_joints: Vec::new(),
        });
    }
    Ok((links, link_map))
}

/// One URDF joint, checked (its kind, its links, finite geometry, a unit
/// axis, its limits), not yet placed in the tree (`dof_index` unset).
fn read_joint(j: &urdf_rs::Joint, link_map: &HashMap<String, usize>) -> Result<Joint> {
    let name = j.name.clone();
    let kind = match j.joint_type {
        urdf_rs::JointType::Revolute => JointKind::Revolute,
        urdf_rs::JointType::Continuous => JointKind::Continuous,
        urdf_rs::JointType::Prismatic => JointKind::Prismatic,
        urdf_rs::JointType::Fixed => JointKind::Fixed,
        ref other => {
            return Err(Error::UnsupportedJointType {
                joint: name,
                kind: format!("{other:?}").to_lowercase(),
            })
        }
    };
    let find = |link: &str, role| {
        link_map
            .get(link)
            .copied()
            .ok_or_else(|| Error::MissingLink {
                joint: name.clone(),
                link: link.to_owned(),
                role,
            })
    };
    let parent = find(&j.parent.link, LinkRole::Parent)?;
    let child = find(&j.child.link, LinkRole::Child)?;
    let origin = joint_origin(j)?;
    let axis = joint_axis(j, kind)?;
    let limits = joint_limits(j, kind)?;
    Ok(Joint {
        name,
        kind,
        parent,
        child,
        origin,
        axis,
        limits,
        dof_index: None,
    })
}

/// A joint's `<origin>` as an isometry; non-finite values are errors.
fn joint_origin(j: &urdf_rs::Joint) -> Result<Isometry3<f64>> {
    let non_finite = |field| Error::NonFiniteGeometry {
        joint: j.name.clone(),
        field,
    };
    if !finite3(&j.origin.xyz.0) {
        return Err(non_finite("origin xyz"));
    }
    if !finite3(&j.origin.rpy.0) {
        return Err(non_finite("origin rpy"));
    }
    let [x, y, z] = j.origin.xyz.0;
    let [roll, pitch, yaw] = j.origin.rpy.0;
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    ))
}

/// A movable joint's unit `<axis>` (x for a fixed joint, which has none
/// that matters); non-finite or zero axes are errors.
fn joint_axis(j: &urdf_rs::Joint, kind: JointKind) -> Result<Unit<Vector3<f64>>> {
    if !kind.is_movable() {
        return Ok(Vector3::x_axis());
    }
    if !finite3(&j.axis.xyz.0) {
        return Err(Error::NonFiniteGeometry {
            joint: j.name.clone(),
            field: "axis",
        });
    }
    Unit::try_new(Vector3::from(j.axis.xyz.0), 1e-9).ok_or_else(|| Error::ZeroAxis {
        joint: j.name.clone(),
    })
}

/// A revolute or prismatic joint's `<limit>` (urdf-rs fills a missing one
/// with zeros: all zero, or an infinite bound, is [`Error::MissingLimits`]);
/// unbounded for continuous and fixed joints. A velocity or effort of 0 or
/// less means no limit.
fn joint_limits(j: &urdf_rs::Joint, kind: JointKind) -> Result<JointLimits> {
    if !matches!(kind, JointKind::Revolute | JointKind::Prismatic) {
        return Ok(JointLimits::UNBOUNDED);
    }
    let l = &j.limit;
    let all_zero = l.lower == 0.0 && l.upper == 0.0 && l.effort == 0.0 && l.velocity == 0.0;
    if all_zero || l.lower.is_infinite() || l.upper.is_infinite() {
        return Err(Error::MissingLimits {
            joint: j.name.clone(),
            kind: kind.as_str(),
        });
    }
    if l.lower.is_nan() || l.upper.is_nan() || l.lower > l.upper {
        return Err(Error::InvalidLimits {
            joint: j.name.clone(),
            lower: l.lower,
            upper: l.upper,
        });
    }
    let positive_or_inf = |v: f64| if v > 0.0 { v } else { f64::INFINITY };
    Ok(JointLimits {
        lower: l.lower,
        upper: l.upper,
        velocity: positive_or_inf(l.velocity),
        effort: positive_or_inf(l.effort),
    })
}

/// [`Error::Cycle`] when the joints, at most one parent per link, do not
/// form a forest: a walk up from every link must end at a root.
fn check_acyclic(links: &[Link], joints: &[Joint]) -> Result<()> {
    // 0 = unvisited, 1 = on the current walk, 2 = leads to a root.
    let mut state = vec![0u8; links.len()];
    for start in 0..links.len() {
        let mut path = Vec::new();
        let mut cur = start;
        loop {
            match state[cur] {
                2 => break,
                1 => {
                    // `cur` is on the current walk: the cycle is the part
                    // of the walk from `cur` on.
                    let pos = path.iter().position(|&l| l == cur).unwrap_or(0);
                    let cycle = path[pos..]
                        .iter()
                        .filter_map(|&l: &usize| links[l].parent_joint)
                        .map(|j| joints[j].name.clone())
                        .collect();
                    return Err(Error::Cycle { joints: cycle });
                }
                _ => {}
            }
            state[cur] = 1;
            path.push(cur);
            match links[cur].parent_joint {
                Some(j) => cur = joints[j].parent,
                None => break,
            }
        }
        for l in path {
            state[l] = 2;
        }
    }
    Ok(())
}

/// The joints breadth first from `roots`, so that a parent's pose is always
/// known before its children's.
fn breadth_first_joints(links: &[Link], joints: &[Joint], roots: &[usize]) -> Vec<usize> {
    let mut order = Vec::with_capacity(joints.len());
    let mut queue: std::collections::VecDeque<usize> = roots.iter().copied().collect();
    while let Some(l) = queue.pop_front() {
        for &j in &links[l].child_joints {
            order.push(j);
            queue.push_back(joints[j].child);
        }
    }
    order
}

impl RobotModel {
    /// Reads and checks a URDF file. See [`RobotModel::from_urdf_str`].
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|io| Error::Io {
            path: path.to_path_buf(),
            io,
        })?;
        Self::from_urdf_str(&text)
    }

    /// Parses URDF text with urdf-rs and checks that it forms a kinematic
    /// tree.
    ///
    /// Only `<link>` and `<joint>` matter: meshes (`package://` paths),
    /// inertia, `<gazebo>`, `<transmission>` and leftover `xacro:` elements
    /// are ignored, so the public Nextage file loads as it is.
    ///
    /// Revolute and prismatic joints need a `<limit>`. urdf-rs fills a missing
    /// `<limit>` with zeros, so a limit with `lower = upper = effort =
    /// velocity = 0`, or an infinite one, is reported as
    /// [`Error::MissingLimits`]. Mimic tags are ignored: a mimic joint is an
    /// independent position here.
    pub fn from_urdf_str(text: &str) -> Result<Self> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| Error::MalformedUrdf {
            message: e.to_string(),
        })?;
        Self::from_urdf_robot(&robot)
    }

    /// Builds the model from an already parsed urdf-rs robot.
    pub fn from_urdf_robot(robot: &urdf_rs::Robot) -> Result<Self> {
        let (mut links, link_map) = read_links(&robot.links)?;
        let mut joints: Vec<Joint> = Vec::with_capacity(robot.joints.len());
        let mut joint_map = HashMap::with_capacity(robot.joints.len());
        let mut dofs = Vec::new();
        for j in &robot.joints {
            if joint_map.contains_key(&j.name) {
                return Err(Error::DuplicateJoint(j.name.clone()));
            }
            let mut joint = read_joint(j, &link_map)?;
            let idx = joints.len();
            if joint.kind.is_movable() {
                joint.dof_index = Some(dofs.len());
                dofs.push(idx);
            }
            let child = &mut links[joint.child];
            if let Some(first) = child.parent_joint {
                return Err(Error::MultipleParents {
                    link: child.name.clone(),
                    first: joints[first].name.clone(),
                    second: joint.name,
                });
            }
            child.parent_joint = Some(idx);
            links[joint.parent].child_joints.push(idx);
            joint_map.insert(joint.name.clone(), idx);
            joints.push(joint);
        }
        check_acyclic(&links, &joints)?;
        let roots: Vec<usize> = (0..links.len())
            .filter(|&l| links[l].parent_joint.is_none())
            .collect();
        let fk_order = breadth_first_joints(&links, &joints, &roots);
        Ok(RobotModel {
            name: robot.name.clone(),
            links,
            joints,
            roots,
            link_map,
            joint_map,
            dofs,
            fk_order,
        })
    }

    /// The `<robot name=...>`.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// All links, in file order.
    pub fn links(&self) -> &[Link] {
        &self.links
    }
    /// All joints, in file order.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }
    /// The first root link (the first link without a parent joint, in file
    /// order). For Nextage this is `WAIST`.
    pub fn root(&self) -> &str {
        // A model has at least one link and no cycles, so it has a root.
        self.roots
            .first()
            .map(|&r| self.links[r].name.as_str())
            .unwrap_or("")
    }
    /// Every root link; more than one when the file holds unconnected trees.
    pub fn roots(&self) -> impl Iterator<Item = &str> + '_ {
        self.roots.iter().map(|&r| self.links[r].name.as_str())
    }
    /// Number of movable joints: the length of the model's position vector.
    pub fn dof(&self) -> usize {
        self.dofs.len()
    }
    /// Names of the movable joints, in position-vector order (file order).
    pub fn dof_names(&self) -> impl Iterator<Item = &str> + '_ {
        self.dofs.iter().map(|&j| self.joints[j].name.as_str())
    }
    /// Limits of the movable joints, in position-vector order.
    pub fn dof_limits(&self) -> Vec<JointLimits> {
        self.dofs.iter().map(|&j| self.joints[j].limits).collect()
    }
    /// Index of a link by name.
    pub fn link_index(&self, name: &str) -> Result<usize> {
        self.link_map
            .get(name)
            .copied()
            .ok_or_else(|| Error::UnknownLink(name.to_owned()))
    }
    /// Whether the model has a link of this name.
    pub fn has_link(&self, name: &str) -> bool {
        self.link_map.contains_key(name)
    }
    /// A joint by name.
    pub fn joint(&self, name: &str) -> Result<&Joint> {
        self.joint_map
            .get(name)
            .map(|&j| &self.joints[j])
            .ok_or_else(|| Error::UnknownJoint(name.to_owned()))
    }
    /// Index of a movable joint in the position vector.
    pub fn dof_index(&self, joint: &str) -> Result<usize> {
        let j = self.joint(joint)?;
        j.dof_index
            .ok_or_else(|| Error::FixedJoint(joint.to_owned()))
    }

    /// A position vector with every joint at zero, clamped into its limits.
    pub fn zero_position(&self) -> Vec<f64> {
        self.dofs
            .iter()
            .map(|&j| self.joints[j].limits.clamp(0.0))
            .collect()
    }

    /// Builds a position vector from `(joint name, value)` pairs; joints not
    /// named are 0. Unknown or fixed names and non-finite values are errors.
    pub fn position_from_named(&self, values: &[(&str, f64)]) -> Result<Vec<f64>> {
        let mut q = vec![0.0; self.dof()];
        for &(name, value) in values {
            let i = self.dof_index(name)?;
            if !value.is_finite() {
                return Err(Error::NonFiniteAngle {
                    joint: name.to_owned(),
                    value,
                });
            }
            q[i] = value;
        }
        Ok(q)
    }

    /// Checks a model position vector: its length and that every value is
    /// finite.
    pub fn check_position(&self, q: &[f64]) -> Result<()> {
        if q.len() != self.dof() {
            return Err(Error::DimensionMismatch {
                what: format!("position vector of model `{}`", self.name),
                expected: self.dof(),
                got: q.len(),
            });
        }
        for (&j, &v) in self.dofs.iter().zip(q) {
            if !v.is_finite() {
                return Err(Error::NonFiniteAngle {
                    joint: self.joints[j].name.clone(),
                    value: v,
                });
            }
        }
        Ok(())
    }

    /// Checks that every position is inside its joint's limits, allowing
    /// [`LIMIT_TOLERANCE`].
    pub fn check_limits(&self, q: &[f64]) -> Result<()> {
        self.check_position(q)?;
        for (&j, &v) in self.dofs.iter().zip(q) {
            let joint = &self.joints[j];
            if !joint.limits.contains(v, LIMIT_TOLERANCE) {
                return Err(Error::OutOfLimits {
                    joint: joint.name.clone(),
                    value: v,
                    lower: joint.limits.lower,
                    upper: joint.limits.upper,
                });
            }
        }
        Ok(())
    }

    /// Clamps every position into its joint's limits, in place.
    pub fn clamp_position(&self, q: &mut [f64]) {
        for (&j, v) in self.dofs.iter().zip(q.iter_mut()) {
            *v = self.joints[j].limits.clamp(*v);
        }
    }

    /// Poses of every link at position `q` (model order), each in the frame
    /// of its tree's root.
    pub fn forward_kinematics(&self, q: &[f64]) -> Result<LinkPoses<'_>> {
        let mut poses = Vec::new();
        self.forward_kinematics_into(q, &mut poses)?;
        Ok(LinkPoses { model: self, poses })
    }

    /// Like [`RobotModel::forward_kinematics`], writing link poses (indexed
    /// like [`RobotModel::links`]) into `out`, which is resized and reused.
    pub fn forward_kinematics_into(&self, q: &[f64], out: &mut Vec<Isometry3<f64>>) -> Result<()> {
        self.check_position(q)?;
        out.clear();
        out.resize(self.links.len(), Isometry3::identity());
        for &j in &self.fk_order {
            let joint = &self.joints[j];
            let qj = joint.dof_index.map_or(0.0, |i| q[i]);
            out[joint.child] = out[joint.parent] * joint.transform(qj);
        }
        Ok(())
    }

    /// A serial chain from link `base` to link `tip`: the pose of `tip` in
    /// the frame of `base`, as a function of the joints between them. See
    /// [`Chain`].
    pub fn chain(&self, base: &str, tip: &str) -> Result<Chain> {
        let b = self.link_index(base)?;
        let t = self.link_index(tip)?;
        let up_from = |mut l: usize| {
            let mut v = vec![l];
            while let Some(j) = self.links[l].parent_joint {
                l = self.joints[j].parent;
                v.push(l);
            }
            v
        };
        let base_up = up_from(b);
        let tip_up = up_from(t);
        // Lowest common ancestor: the first link on the base's way up that is
        // also on the tip's way up.
        let Some((bi, ti)) = base_up
            .iter()
            .enumerate()
            .find_map(|(bi, l)| tip_up.iter().position(|x| x == l).map(|ti| (bi, ti)))
        else {
            return Err(Error::NotConnected {
                from: base.to_owned(),
                to: tip.to_owned(),
            });
        };
        // Joints crossed going up from the base (child to parent), then down
        // to the tip (parent to child).
        let up: Vec<usize> = base_up[..bi]
            .iter()
            .filter_map(|&l| self.links[l].parent_joint)
            .collect();
        let down: Vec<usize> = tip_up[..ti]
            .iter()
            .rev()
            .filter_map(|&l| self.links[l].parent_joint)
            .collect();
        Ok(Chain::from_path(self, base, tip, &up, &down))
    }
}

/// Poses of all links at one position vector; see
/// [`RobotModel::forward_kinematics`].
#[derive(Debug, Clone)]
pub struct LinkPoses<'a> {
    model: &'a RobotModel,
    poses: Vec<Isometry3<f64>>,
}

impl LinkPoses<'_> {
    /// The pose of a link by name, in its tree's root frame.
    pub fn get(&self, link: &str) -> Result<&Isometry3<f64>> {
        let i = self.model.link_index(link)?;
        Ok(&self.poses[i])
    }
    /// Poses indexed like [`RobotModel::links`].
    pub fn as_slice(&self) -> &[Isometry3<f64>] {
        &self.poses
    }
    /// `(link name, pose)` for every link, in file order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Isometry3<f64>)> + '_ {
        self.model
            .links
            .iter()
            .map(|l| l.name.as_str())
            .zip(self.poses.iter())
    }
}
