//! Kinematic model of the Kawada Nextage Open, loaded from URDF.
//!
//! * [`RobotModel`] reads any URDF through urdf-rs (the public
//!   `NextageOpen.urdf` as it is, with its `package://` meshes and xacro
//!   leftovers) and checks that it forms a tree.
//! * [`Chain`] is a serial chain between any two links, precomputed as a flat
//!   list of fixed transforms and joint axes: forward kinematics, the
//!   geometric Jacobian and damped-least-squares IK ([`Chain::solve_ik`]) in
//!   6-D pose or 5-D "tool z axis along a direction, any yaw" form.
//! * [`Nextage`] holds both arms (RARM joints 0..5 then LARM 0..5, the
//!   dataset's order), tool points in WAIST, named poses ([`NamedPose`]),
//!   safety helpers and the joint-error to tool-error conversion.
//! * [`Gripper`] is the chuck hand as a scalar command, 0 open to 1 closed.
//!
//! Units are metres and radians. Errors are [`Error`] values that name the
//! offending link, joint or value; nothing panics on user input.
//!
//! # Example
//!
//! ```
//! use nextage::{Arm, IkOptions, IkTarget, NamedPose, Nextage};
//! use nalgebra::Point3;
//!
//! let urdf = concat!(env!("CARGO_MANIFEST_DIR"), "/../../fixtures/nextage/nextage_open.urdf");
//! let robot = Nextage::from_urdf_file(urdf)?;
//!
//! // The documented initial pose puts the right wrist here in WAIST:
//! let init = NamedPose::Initial.joints();
//! let frames = robot.forward(&init)?;
//! let wrist = frames.wrist[Arm::Right.index()].translation.vector;
//! assert!((wrist - nalgebra::Vector3::new(0.325575, -0.182363, 0.067625)).norm() < 1e-5);
//!
//! // Point the right tool straight down 15 cm below WAIST, any yaw.
//! let target = IkTarget::pointing_down(Point3::new(0.30, -0.15, -0.15));
//! let ik = robot.solve_ik(Arm::Right, &target, &init.rarm, 0.0, &IkOptions::default())?;
//! assert!(ik.converged, "{ik:?}");
//! let tool = robot.tool_pose(Arm::Right, &ik.q_array().unwrap(), 0.0)?;
//! assert!((tool.translation.vector - target.position().coords).norm() < 1e-5);
//! # Ok::<(), nextage::Error>(())
//! ```
#![deny(missing_docs)]

mod chain;
mod error;
mod gripper;
mod ik;
mod model;
mod nextage;
pub mod safety;
mod shape;

pub use chain::Chain;
pub use error::{Error, LinkRole, Result};
pub use gripper::Gripper;
pub use ik::{IkOptions, IkResult, IkTarget};
pub use model::{Joint, JointKind, JointLimits, Link, LinkPoses, RobotModel, LIMIT_TOLERANCE};
pub use nextage::{
    mirror_arm, Arm, ArmAngles, DualArmAngles, MovedArms, NamedPose, Nextage, NextageFrames,
    NextageJoints, Reachability, ToolError, ARM_DOF, BUNDLED_URDF, CHEST_JOINT, CHEST_LINK,
    DUAL_ARM_DOF, FLOOR_BELOW_WAIST, HEAD_CAMERA_LINK, HEAD_CAMERA_OFFSET, HEAD_CAMERA_OPTICAL_RPY,
    HEAD_JOINTS, HEAD_LINK, SIDE_MARGIN, TOOL_OFFSET, TOOL_RPY, WAIST,
};
pub use shape::{
    capsules_from_frames, finger_half_spacing, ArmPart, Capsule, FINGERTIP_PAST_TOOL,
    FINGER_RADIUS, PALM_BEHIND_TOOL,
};

/// Re-export of the nalgebra version used in the public API.
pub use nalgebra;
