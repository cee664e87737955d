//! The garment's dimensions and where it lies on the table.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Dimensions of the short-sleeved shirt, laid flat in a "T" (metres).
///
/// In the shirt's own frame `u` runs along the body from the hem (`-L/2`)
/// to the shoulders (`+L/2`) and `v` across it to the shirt's left (`+v`,
/// the robot's left when the collar points away from the robot). The body
/// is a `body_width` x `body_length` rectangle; each sleeve is a
/// `sleeve_length` x `sleeve_width` rectangle attached to the top of a
/// body side, so the seam is the straight line `|v| = body_width / 2`,
/// `u` in `[L/2 - sleeve_width, L/2]`. A notch `neck_width` wide and
/// `neck_depth` deep is cut at the collar.
///
/// The particles lie on a square grid of pitch `spacing`; every dimension
/// (and half of `body_width`, `body_length`, `sleeve_width`, `neck_width`)
/// must be a multiple of it, so that seams and the body's centre lines are
/// grid lines and folds along them are exact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShirtSpec {
    /// Body width across (m). Default 0.16.
    pub body_width: f64,
    /// Body length from hem to shoulders (m). Default 0.15.
    pub body_length: f64,
    /// How far each sleeve sticks out from the body (m). Default 0.07.
    pub sleeve_length: f64,
    /// Sleeve width along the body side, from the shoulder down (m).
    /// Default 0.06.
    pub sleeve_width: f64,
    /// Collar notch width (m). Default 0.06.
    pub neck_width: f64,
    /// Collar notch depth (m). Default 0.015.
    pub neck_depth: f64,
    /// Particle grid pitch (m). Default 0.005.
    pub spacing: f64,
}

impl Default for ShirtSpec {
    fn default() -> Self {
        ShirtSpec {
            body_width: 0.16,
            body_length: 0.15,
            sleeve_length: 0.07,
            sleeve_width: 0.06,
            neck_width: 0.06,
            neck_depth: 0.015,
            spacing: 0.005,
        }
    }
}

fn grid_steps(what: &str, value: f64, spacing: f64) -> Result<usize> {
    let n = value / spacing;
    let r = n.round();
    if !(value.is_finite() && value > 0.0) || (n - r).abs() > 1e-6 || r < 1.0 {
        return Err(Error::InvalidConfig {
            what: format!("shirt.{what}"),
            reason: format!(
                "{value} m must be finite, > 0 and a multiple of the grid spacing {spacing} m"
            ),
        });
    }
    Ok(r as usize)
}

impl ShirtSpec {
    /// Checks every dimension, returning the grid sizes in steps:
    /// `(half body width, half body length, sleeve length, sleeve width,
    /// half neck width, neck depth)`.
    pub(crate) fn grid(&self) -> Result<[usize; 6]> {
        let h = self.spacing;
        if !(h.is_finite() && (0.001..=0.02).contains(&h)) {
            return Err(Error::InvalidConfig {
                what: "shirt.spacing".into(),
                reason: format!("{h} m must be between 0.001 and 0.02 m"),
            });
        }
        let hw = grid_steps("body_width / 2", self.body_width / 2.0, h)?;
        let hl = grid_steps("body_length / 2", self.body_length / 2.0, h)?;
        let sl = grid_steps("sleeve_length", self.sleeve_length, h)?;
        let sw = grid_steps("sleeve_width", self.sleeve_width, h)?;
        let hn = grid_steps("neck_width / 2", self.neck_width / 2.0, h)?;
        let nd = grid_steps("neck_depth", self.neck_depth, h)?;
        if sw % 2 != 0 {
            return Err(Error::InvalidConfig {
                what: "shirt.sleeve_width".into(),
                reason: format!(
                    "{} m: half of it must also be a multiple of the spacing {h} m",
                    self.sleeve_width
                ),
            });
        }
        if sw > 2 * hl {
            return Err(Error::InvalidConfig {
                what: "shirt.sleeve_width".into(),
                reason: format!(
                    "{} m is longer than the body ({} m)",
                    self.sleeve_width, self.body_length
                ),
            });
        }
        if hn >= hw || nd >= hl {
            return Err(Error::InvalidConfig {
                what: "shirt.neck_width".into(),
                reason: "the collar notch must be narrower than the body and shallower than half its length"
                    .into(),
            });
        }
        Ok([hw, hl, sl, sw, hn, nd])
    }

    /// Checks every dimension.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the dimension.
    pub fn validate(&self) -> Result<()> {
        self.grid().map(|_| ())
    }

    /// Width from sleeve tip to sleeve tip (m).
    pub fn span(&self) -> f64 {
        self.body_width + 2.0 * self.sleeve_length
    }
}

/// Where the shirt lies: the centre of its body in WAIST (m) and its
/// rotation about the vertical (rad, 0 = collar pointing forward, +x).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShirtPosition {
    /// A name, e.g. `"p1"` or `"p12"` (between p1 and p2).
    pub label: String,
    /// Forward coordinate of the body centre (m).
    pub x: f64,
    /// Lateral coordinate of the body centre (m, + to the robot's left).
    pub y: f64,
    /// Rotation about the vertical (rad). Default 0.
    #[serde(default)]
    pub yaw: f64,
}

impl ShirtPosition {
    /// Most rotation accepted (rad): 20 degrees.
    pub const MAX_YAW: f64 = 0.35;

    /// A position without rotation.
    pub fn new(label: impl Into<String>, x: f64, y: f64) -> ShirtPosition {
        ShirtPosition {
            label: label.into(),
            x,
            y,
            yaw: 0.0,
        }
    }

    /// The same position rotated by `yaw` rad.
    pub fn with_yaw(mut self, yaw: f64) -> ShirtPosition {
        self.yaw = yaw;
        self
    }

    /// Checks that the numbers are finite and the rotation is at most
    /// [`ShirtPosition::MAX_YAW`].
    ///
    /// # Errors
    /// [`Error::InvalidPosition`].
    pub fn validate(&self) -> Result<()> {
        if !(self.x.is_finite() && self.y.is_finite() && self.yaw.is_finite()) {
            return Err(Error::InvalidPosition {
                position: self.label.clone(),
                reason: format!("non-finite value in ({}, {}, {})", self.x, self.y, self.yaw),
            });
        }
        if self.yaw.abs() > Self::MAX_YAW {
            return Err(Error::InvalidPosition {
                position: self.label.clone(),
                reason: format!(
                    "yaw {:.3} rad exceeds the {:.2} rad the demonstrator handles",
                    self.yaw,
                    Self::MAX_YAW
                ),
            });
        }
        Ok(())
    }
}

/// The four training positions (the paper trains at four shirt
/// positions): body centres on a zig-zag 2 cm apart in depth and 2 cm
/// apart sideways, `p1` (0.27, -0.01), `p2` (0.29, +0.01), `p3`
/// (0.31, -0.01), `p4` (0.33, +0.01) m in WAIST. With the default shirt
/// every waypoint of every subtask stays within the reach box and the
/// half-folds D/E keep each arm on its own side.
pub fn training_positions() -> Vec<ShirtPosition> {
    vec![
        ShirtPosition::new("p1", 0.27, -0.01),
        ShirtPosition::new("p2", 0.29, 0.01),
        ShirtPosition::new("p3", 0.31, -0.01),
        ShirtPosition::new("p4", 0.33, 0.01),
    ]
}

/// The six test positions (the paper's Fig. 3): the four training
/// positions plus `p12`, halfway between `p1` and `p2` (0.28, 0.00), and
/// `p34`, halfway between `p3` and `p4` (0.32, 0.00), in depth order.
pub fn test_positions() -> Vec<ShirtPosition> {
    let t = training_positions();
    vec![
        t[0].clone(),
        ShirtPosition::new("p12", 0.28, 0.0),
        t[1].clone(),
        t[2].clone(),
        ShirtPosition::new("p34", 0.32, 0.0),
        t[3].clone(),
    ]
}
