//! The crate's error type.

use std::path::PathBuf;

/// Which end of a joint a link name was given for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkRole {
    /// The `<parent link=...>` of a joint.
    Parent,
    /// The `<child link=...>` of a joint.
    Child,
}

impl std::fmt::Display for LinkRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            LinkRole::Parent => "parent",
            LinkRole::Child => "child",
        })
    }
}

/// Everything that can go wrong when loading a model or evaluating kinematics.
///
/// Every variant names the offending file, link, joint or value, so the message
/// alone tells the user what to fix. Nothing in this crate panics on user data.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The URDF file could not be read.
    #[error("cannot read URDF file `{}`: {io}", path.display())]
    Io {
        /// The file that was asked for.
        path: PathBuf,
        /// The underlying I/O error (already part of the message).
        io: std::io::Error,
    },
    /// The text is not well-formed XML or not a URDF urdf-rs can read.
    #[error("malformed URDF: {message}")]
    MalformedUrdf {
        /// The parser's description of the problem.
        message: String,
    },
    /// The model has no `<link>` at all.
    #[error("the URDF has no links")]
    NoLinks,
    /// Two `<link>` elements share a name.
    #[error("duplicate link name `{0}`")]
    DuplicateLink(String),
    /// Two `<joint>` elements share a name.
    #[error("duplicate joint name `{0}`")]
    DuplicateJoint(String),
    /// A joint names a parent or child link that the file does not define.
    #[error("joint `{joint}` names {role} link `{link}`, which does not exist")]
    MissingLink {
        /// The joint that refers to the link.
        joint: String,
        /// The missing link's name.
        link: String,
        /// Whether it was the joint's parent or child.
        role: LinkRole,
    },
    /// A link is the child of more than one joint, so the model is not a tree.
    #[error("link `{link}` is the child of two joints, `{first}` and `{second}`")]
    MultipleParents {
        /// The link with two parents.
        link: String,
        /// The first joint that names it as child.
        first: String,
        /// The second joint that names it as child.
        second: String,
    },
    /// Following parent joints from a link comes back to the same link.
    #[error("joint cycle: {}", joints.join(" -> "))]
    Cycle {
        /// The joints on the cycle, in order.
        joints: Vec<String>,
    },
    /// The joint type is not one this crate models (floating, planar, spherical).
    #[error("joint `{joint}` has unsupported type `{kind}`")]
    UnsupportedJointType {
        /// The joint's name.
        joint: String,
        /// The URDF type attribute.
        kind: String,
    },
    /// A movable joint has an axis of (near) zero length.
    #[error("joint `{joint}` has a zero-length axis")]
    ZeroAxis {
        /// The joint's name.
        joint: String,
    },
    /// A joint origin or axis contains NaN or infinity.
    #[error("joint `{joint}` has a non-finite {field}")]
    NonFiniteGeometry {
        /// The joint's name.
        joint: String,
        /// `origin xyz`, `origin rpy` or `axis`.
        field: &'static str,
    },
    /// A revolute or prismatic joint has no `<limit>` (or an infinite one).
    #[error("joint `{joint}` ({kind}) needs position limits but has none")]
    MissingLimits {
        /// The joint's name.
        joint: String,
        /// `revolute` or `prismatic`.
        kind: &'static str,
    },
    /// A joint's limits are NaN or have `lower > upper`.
    #[error("joint `{joint}` has invalid limits [{lower}, {upper}]")]
    InvalidLimits {
        /// The joint's name.
        joint: String,
        /// The lower limit as read.
        lower: f64,
        /// The upper limit as read.
        upper: f64,
    },
    /// A link name that the model does not have.
    #[error("unknown link `{0}`")]
    UnknownLink(String),
    /// A joint name that the model (or chain) does not have.
    #[error("unknown joint `{0}`")]
    UnknownJoint(String),
    /// A joint name that is in the model but is fixed, so it has no angle.
    #[error("joint `{0}` is fixed and has no position")]
    FixedJoint(String),
    /// A named pose this crate does not know.
    #[error("unknown named pose `{0}` (known: initial, off, zero)")]
    UnknownPose(String),
    /// The two links are in different trees of the model.
    #[error("links `{from}` and `{to}` are not connected by joints")]
    NotConnected {
        /// The chain's base link.
        from: String,
        /// The chain's tip link.
        to: String,
    },
    /// A joint vector has the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    DimensionMismatch {
        /// What the vector was for (a chain, the model, a trajectory...).
        what: String,
        /// The length that was needed.
        expected: usize,
        /// The length that was given.
        got: usize,
    },
    /// A joint angle is NaN or infinite.
    #[error("joint `{joint}` has a non-finite position {value}")]
    NonFiniteAngle {
        /// The joint's name.
        joint: String,
        /// The value given.
        value: f64,
    },
    /// A joint angle is outside the joint's limits (beyond the tolerance).
    #[error("joint `{joint}` position {value} is outside its limits [{lower}, {upper}]")]
    OutOfLimits {
        /// The joint's name.
        joint: String,
        /// The value given.
        value: f64,
        /// The lower limit.
        lower: f64,
        /// The upper limit.
        upper: f64,
    },
    /// A target pose, point or direction contains NaN or infinity, or a
    /// direction has zero length.
    #[error("invalid target: {0}")]
    InvalidTarget(String),
    /// A numeric parameter is out of its valid range.
    #[error("invalid parameter `{name}` = {value}: {reason}")]
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// The value given.
        value: f64,
        /// What it must satisfy.
        reason: &'static str,
    },
    /// An input that must not be empty (a trajectory) is empty.
    #[error("{0} is empty")]
    Empty(&'static str),
    /// The model lacks a link or joint that the Nextage wrapper needs.
    #[error("not a Nextage model: {0}")]
    NotNextage(String),
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
