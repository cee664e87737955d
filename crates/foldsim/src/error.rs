//! The crate's error type.

use nextage::Arm;

use crate::subtask::Subtask;

/// Convenience alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in the simulated cell.
///
/// Each variant names what is wrong (the subtask, the position, the arm, the
/// channel, the value) so that the message can be shown to a user as it is.
/// Nothing in the crate panics on bad input; it returns one of these.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A subtask name that is not one of A-E.
    #[error("unknown subtask '{0}' (known subtasks: A, B, C, D, E)")]
    UnknownSubtask(String),

    /// A sequence of subtasks with nothing in it.
    #[error("empty subtask sequence '{0}'")]
    EmptySequence(String),

    /// A shirt position that the demonstrator cannot work at: a tool point
    /// outside the cell's reach box or on the other arm's side, or a point
    /// the inverse kinematics cannot reach.
    #[error(
        "shirt position '{position}' ({x:.3}, {y:.3}) m is out of reach: subtask {subtask}, \
         {arm:?} arm, {what} at ({:.3}, {:.3}, {:.3}) m: {reason}",
        point[0], point[1], point[2]
    )]
    OutOfReach {
        /// Label of the position.
        position: String,
        /// Forward coordinate of the shirt centre (m, WAIST).
        x: f64,
        /// Lateral coordinate of the shirt centre (m, WAIST).
        y: f64,
        /// The subtask whose motion failed.
        subtask: Subtask,
        /// The arm that cannot reach.
        arm: Arm,
        /// Which waypoint (`"grasp"`, `"release"`, `"step 57"`...).
        what: String,
        /// The tool point, in WAIST (m).
        point: [f64; 3],
        /// Why it is out of reach.
        reason: String,
    },

    /// A shirt position that is not usable at all (non-finite, rotated too
    /// far, or not lying on the table).
    #[error("invalid shirt position '{position}': {reason}")]
    InvalidPosition {
        /// Label of the position.
        position: String,
        /// Why it is rejected.
        reason: String,
    },

    /// A configuration value that is not usable.
    #[error("invalid {what}: {reason}")]
    InvalidConfig {
        /// The setting (e.g. `"shirt.spacing"`).
        what: String,
        /// Why it is rejected.
        reason: String,
    },

    /// A vector with the wrong number of channels.
    #[error("{what}: expected {expected} channels, got {got}")]
    ChannelCount {
        /// What was passed (e.g. `"joint command"`).
        what: &'static str,
        /// How many channels are needed.
        expected: usize,
        /// How many were given.
        got: usize,
    },

    /// A NaN or infinite value in a command.
    #[error("{what} channel {index} is not finite ({value})")]
    NonFinite {
        /// What was passed.
        what: &'static str,
        /// The channel index.
        index: usize,
        /// The value.
        value: f64,
    },

    /// A joint command outside the joint's limits.
    #[error(
        "joint {joint} command {value:.4} rad is outside its limits [{lower:.4}, {upper:.4}] rad"
    )]
    JointLimit {
        /// URDF joint name.
        joint: &'static str,
        /// The commanded angle (rad).
        value: f64,
        /// Lower limit (rad).
        lower: f64,
        /// Upper limit (rad).
        upper: f64,
    },

    /// A pixel buffer of the wrong size.
    #[error("image buffer for {width}x{height} RGB needs {expected} bytes, got {got}")]
    ImageSize {
        /// Image width (px).
        width: u32,
        /// Image height (px).
        height: u32,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        got: usize,
    },

    /// Two cloth states that do not belong to the same garment mesh.
    #[error("cloth states differ in {what}: {a} vs {b}")]
    ClothMismatch {
        /// What differs.
        what: &'static str,
        /// The first value.
        a: usize,
        /// The second value.
        b: usize,
    },

    /// A trial's snapshots do not match its subtasks.
    #[error("a trial of {subtasks} subtasks needs {expected} cloth snapshots, got {got}")]
    SnapshotCount {
        /// Subtasks in the trial.
        subtasks: usize,
        /// Snapshots needed (one before each subtask and one at the end).
        expected: usize,
        /// Snapshots given.
        got: usize,
    },

    /// An error from the kinematic model.
    #[error("kinematics: {0}")]
    Kinematics(#[from] nextage::Error),
}
