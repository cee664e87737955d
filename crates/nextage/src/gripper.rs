//! The chuck-hand gripper as a scalar command.

use crate::error::{Error, Result};

/// A gripper command from 0 (fully open) to 1 (fully closed).
///
/// The Nextage Open chuck hand is not part of the kinematic model: it has no
/// joint in the URDF, and the tool frame stays at the grasp point whatever
/// the gripper does. The project models each hand as this scalar; the real
/// hand's open/close signal is [`Gripper::is_closed`], i.e. the command
/// thresholded at [`Gripper::THRESHOLD`]. Values in between are kept for
/// learning and simulation (e.g. a network's output, or a partly closed
/// simulated hand).
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Default)]
pub struct Gripper(f64);

impl Gripper {
    /// Fully open (0).
    pub const OPEN: Gripper = Gripper(0.0);
    /// Fully closed (1).
    pub const CLOSED: Gripper = Gripper(1.0);
    /// Commands at or above this count as "closed" for a binary hand.
    pub const THRESHOLD: f64 = 0.5;

    /// A command in `[0, 1]`; NaN or values outside are errors.
    pub fn new(value: f64) -> Result<Gripper> {
        if value.is_nan() || !(0.0..=1.0).contains(&value) {
            return Err(Error::InvalidParameter {
                name: "gripper",
                value,
                reason: "must be in [0, 1] (0 open, 1 closed)",
            });
        }
        Ok(Gripper(value))
    }

    /// A command clamped into `[0, 1]`; NaN is an error.
    pub fn saturating(value: f64) -> Result<Gripper> {
        if value.is_nan() {
            return Err(Error::InvalidParameter {
                name: "gripper",
                value,
                reason: "must not be NaN",
            });
        }
        Ok(Gripper(value.clamp(0.0, 1.0)))
    }

    /// The command value in `[0, 1]`.
    pub fn value(self) -> f64 {
        self.0
    }

    /// Whether a binary hand should be closed (value >= 0.5).
    pub fn is_closed(self) -> bool {
        self.0 >= Self::THRESHOLD
    }

    /// Linear interpolation towards `other`: `t = 0` gives `self`, `t = 1`
    /// gives `other` (`t` is clamped to `[0, 1]`; NaN counts as 0).
    pub fn lerp(self, other: Gripper, t: f64) -> Gripper {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        Gripper(self.0 + (other.0 - self.0) * t)
    }
}

impl TryFrom<f64> for Gripper {
    type Error = Error;
    fn try_from(value: f64) -> Result<Gripper> {
        Gripper::new(value)
    }
}

impl From<Gripper> for f64 {
    fn from(g: Gripper) -> f64 {
        g.0
    }
}
