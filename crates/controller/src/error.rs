//! Errors.

/// A device (camera, encoder, robot, policy) failed; the message says how.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DeviceError(pub String);

impl DeviceError {
    /// An error with this message.
    pub fn new(msg: impl Into<String>) -> Self {
        Self(msg.into())
    }
}

/// Why the online loop stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The configuration or the parts do not fit together.
    #[error("controller set-up: {0}")]
    Setup(String),
    /// No frame for more steps than allowed (or none at all yet).
    #[error("no camera frame at step {step}: {missing} consecutive frames missing, limit {limit}")]
    NoFrame {
        /// The step.
        step: usize,
        /// Consecutive missing frames.
        missing: usize,
        /// The configured reuse limit.
        limit: usize,
    },
    /// The policy produced NaN or infinity: the robot holds its last safe
    /// command and the loop stops.
    #[error("non-finite policy output at step {step} in channel {channel} ({value}); holding the last safe command")]
    NonFinite {
        /// The step.
        step: usize,
        /// The channel (in the policy's row).
        channel: usize,
        /// The value.
        value: f32,
    },
    /// The instruction source ended and the configuration says to stop.
    #[error("instruction source ended at step {step}")]
    SourceEnded {
        /// The step.
        step: usize,
    },
    /// A device failed.
    #[error("{part} failed at step {step}: {message}")]
    Device {
        /// Which part.
        part: &'static str,
        /// The step.
        step: usize,
        /// The device's message.
        message: String,
    },
    /// Telemetry could not be written.
    #[error("telemetry: {0}")]
    Telemetry(String),
}
