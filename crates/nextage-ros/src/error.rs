//! Errors and the named faults of the wire.

use serde::{Deserialize, Serialize};

/// What went wrong on the wire. Each fault latches: the bridge holds the
/// last safe command (it publishes it once more and then nothing), and
/// every later read, capture or command fails with the same fault, so the
/// controller stops cleanly.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[serde(tag = "fault", rename_all = "snake_case")]
pub enum Fault {
    /// The newest joint state is older than the limit (or none came).
    #[error("stale_joint_states: the newest joint state is {age_ms} ms old (limit {limit_ms} ms)")]
    StaleJointStates {
        /// Its age (ms); `u64::MAX` when none ever came.
        age_ms: u64,
        /// The limit (ms).
        limit_ms: u64,
    },
    /// A commanded joint is not in `/joint_states`.
    #[error("missing_joint: '{joint}' is not in the joint states (they name {present:?})")]
    MissingJoint {
        /// The joint.
        joint: String,
        /// The names the message had.
        present: Vec<String>,
    },
    /// No camera frame for longer than the controller may reuse the last.
    #[error("camera_timeout: no new frame on {topic} for {waited_ms} ms")]
    CameraTimeout {
        /// The topic.
        topic: String,
        /// How long (ms).
        waited_ms: u64,
    },
    /// A frame of the wrong encoding, size or length.
    #[error("bad_image: {0}")]
    BadImage(String),
    /// The master stopped answering.
    #[error("master_lost: the ROS master at {uri} does not answer ({reason})")]
    MasterLost {
        /// Its URI.
        uri: String,
        /// The error.
        reason: String,
    },
    /// A command with NaN or infinity in it.
    #[error("non_finite_command: {what} {index} is {value}")]
    NonFiniteCommand {
        /// `joint` or `gripper`.
        what: String,
        /// Its index in the command.
        index: usize,
        /// The value, as text (`NaN`, `inf`).
        value: String,
    },
    /// Ctrl-C (SIGINT) or [`crate::Bridge::interrupt`].
    #[error("interrupted: stopped by Ctrl-C")]
    Interrupted,
    /// A gripper service failed or timed out.
    #[error("gripper_service: {service}: {reason}")]
    GripperService {
        /// The service.
        service: String,
        /// Why.
        reason: String,
    },
    /// A command could not be published.
    #[error("publish_failed: {topic}: {reason}")]
    PublishFailed {
        /// The topic.
        topic: String,
        /// Why.
        reason: String,
    },
}

impl Fault {
    /// The fault's name, as in the telemetry (`stale_joint_states`...).
    pub fn name(&self) -> &'static str {
        match self {
            Fault::StaleJointStates { .. } => "stale_joint_states",
            Fault::MissingJoint { .. } => "missing_joint",
            Fault::CameraTimeout { .. } => "camera_timeout",
            Fault::BadImage(_) => "bad_image",
            Fault::MasterLost { .. } => "master_lost",
            Fault::NonFiniteCommand { .. } => "non_finite_command",
            Fault::Interrupted => "interrupted",
            Fault::GripperService { .. } => "gripper_service",
            Fault::PublishFailed { .. } => "publish_failed",
        }
    }
}

/// The crate's errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A bad setting or config file.
    #[error("ROS config: {what}: {reason}")]
    Config {
        /// The setting or file.
        what: String,
        /// Why.
        reason: String,
    },
    /// The master could not be reached, or a topic or service could not be
    /// set up.
    #[error("ROS: {0}")]
    Ros(String),
    /// A fault on the wire.
    #[error("{0}")]
    Fault(#[from] Fault),
    /// A file could not be read or written.
    #[error("{0}")]
    Io(String),
}

/// The crate's result.
pub type Result<T, E = Error> = std::result::Result<T, E>;
