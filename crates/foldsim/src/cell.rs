//! The work cell: the table, the reach box, the grasp rule and the fold
//! line geometry.

use nextage::Arm;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// The table in front of the robot and the reachable region on it (WAIST
/// frame, metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CellConfig {
    /// Height of the tabletop (m, WAIST z). Default -0.16: 0.16 m below
    /// WAIST, inside the 0.10-0.20 m the Nextage reaches pointing down, and
    /// 4.3 cm under the tool points of the initial pose.
    pub table_top_z: f64,
    /// Table extent forward, `[near edge, far edge]` (m). Default
    /// `[0.12, 0.62]`.
    pub table_x: [f64; 2],
    /// Table extent sideways, `[right edge, left edge]` (m). Default
    /// `[-0.45, 0.45]`.
    pub table_y: [f64; 2],
    /// Where tool points may go: `[min, max]` forward (m). Default
    /// `[0.20, 0.40]`.
    pub reach_x: [f64; 2],
    /// Largest `|y|` of a tool point (m). Default 0.30.
    pub reach_y: f64,
    /// How far over the midline an arm may reach into the other arm's side
    /// (m): right-arm tool points need `y <= side_margin`, left-arm ones
    /// `y >= -side_margin`. Default 0.05 ([`nextage::SIDE_MARGIN`]).
    pub side_margin: f64,
    /// Thickness of one cloth layer (m), used for stacking heights.
    /// Default 0.001.
    pub cloth_thickness: f64,
    /// The grasp rule.
    pub grasp: GraspConfig,
}

impl Default for CellConfig {
    fn default() -> Self {
        CellConfig {
            table_top_z: -0.16,
            table_x: [0.12, 0.62],
            table_y: [-0.45, 0.45],
            reach_x: [0.20, 0.40],
            reach_y: 0.30,
            side_margin: nextage::SIDE_MARGIN,
            cloth_thickness: 0.001,
            grasp: GraspConfig::default(),
        }
    }
}

/// When a closing gripper takes hold of the cloth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraspConfig {
    /// A gripper grasps when, at the step it closes, a cloth particle lies
    /// within this horizontal distance of its tool point (m). It then holds
    /// every particle within this radius. Default 0.02.
    pub radius: f64,
    /// ... and its tool point is at most this far above the cloth surface
    /// there (m). Default 0.02.
    pub height_tolerance: f64,
    /// Horizontal moves of a holding gripper shorter than this (m) fold
    /// nothing: the fold line is undefined when the gripper is back at its
    /// grasp point. Default 0.002.
    pub min_fold_distance: f64,
    /// Gripper commands at or above this count as closed. Default 0.5
    /// ([`nextage::Gripper::THRESHOLD`]).
    pub close_threshold: f64,
}

impl Default for GraspConfig {
    fn default() -> Self {
        GraspConfig {
            radius: 0.02,
            height_tolerance: 0.02,
            min_fold_distance: 0.002,
            close_threshold: nextage::Gripper::THRESHOLD,
        }
    }
}

fn positive(what: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::InvalidConfig {
            what: what.to_owned(),
            reason: format!("{v} must be finite and > 0"),
        })
    }
}

fn range(what: &str, r: [f64; 2]) -> Result<()> {
    if r[0].is_finite() && r[1].is_finite() && r[0] < r[1] {
        Ok(())
    } else {
        Err(Error::InvalidConfig {
            what: what.to_owned(),
            reason: format!("[{}, {}] must be finite with min < max", r[0], r[1]),
        })
    }
}

impl CellConfig {
    /// Checks every value.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        if !(self.table_top_z.is_finite() && (-0.35..=-0.05).contains(&self.table_top_z)) {
            return Err(Error::InvalidConfig {
                what: "cell.table_top_z".into(),
                reason: format!(
                    "{} m: the Nextage reaches a tabletop between 0.05 and 0.35 m below WAIST",
                    self.table_top_z
                ),
            });
        }
        range("cell.table_x", self.table_x)?;
        range("cell.table_y", self.table_y)?;
        range("cell.reach_x", self.reach_x)?;
        positive("cell.reach_y", self.reach_y)?;
        if !(self.side_margin.is_finite() && self.side_margin >= 0.0) {
            return Err(Error::InvalidConfig {
                what: "cell.side_margin".into(),
                reason: format!("{} must be finite and >= 0", self.side_margin),
            });
        }
        positive("cell.cloth_thickness", self.cloth_thickness)?;
        positive("cell.grasp.radius", self.grasp.radius)?;
        positive("cell.grasp.height_tolerance", self.grasp.height_tolerance)?;
        positive("cell.grasp.min_fold_distance", self.grasp.min_fold_distance)?;
        if !(self.grasp.close_threshold > 0.0 && self.grasp.close_threshold <= 1.0) {
            return Err(Error::InvalidConfig {
                what: "cell.grasp.close_threshold".into(),
                reason: format!("{} must be in (0, 1]", self.grasp.close_threshold),
            });
        }
        Ok(())
    }

    /// Why a tool point is outside the reach box or on the other arm's
    /// side, allowing `slack` metres; `None` when it is fine.
    pub fn reach_violation(&self, arm: Arm, p: [f64; 3], slack: f64) -> Option<String> {
        if p[0] < self.reach_x[0] - slack || p[0] > self.reach_x[1] + slack {
            return Some(format!(
                "x {:.3} m is outside the reach box [{:.2}, {:.2}] m",
                p[0], self.reach_x[0], self.reach_x[1]
            ));
        }
        if p[1].abs() > self.reach_y + slack {
            return Some(format!(
                "|y| {:.3} m exceeds the reach box's {:.2} m",
                p[1].abs(),
                self.reach_y
            ));
        }
        let own = match arm {
            Arm::Right => p[1] <= self.side_margin + slack,
            Arm::Left => p[1] >= -self.side_margin - slack,
        };
        if !own {
            return Some(format!(
                "y {:.3} m crosses more than {:.2} m into the other arm's side",
                p[1], self.side_margin
            ));
        }
        None
    }

    /// Whether a horizontal point lies on the table.
    pub fn on_table(&self, p: [f64; 2]) -> bool {
        (self.table_x[0]..=self.table_x[1]).contains(&p[0])
            && (self.table_y[0]..=self.table_y[1]).contains(&p[1])
    }
}

/// A fold line in the table plane, with a direction: cloth on the side
/// *behind* the normal (negative signed distance, the side of the grasp
/// start) is folded over to the side the normal points to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FoldLine {
    /// A point on the line (m, WAIST x-y).
    pub point: [f64; 2],
    /// Unit normal, pointing from the grasped side to where it is folded.
    pub normal: [f64; 2],
}

impl FoldLine {
    /// The perpendicular bisector of a grasp start and the gripper's current
    /// projected position, oriented from `start` toward `current`. `None`
    /// when they are closer than `min_distance`.
    pub fn bisector(start: [f64; 2], current: [f64; 2], min_distance: f64) -> Option<FoldLine> {
        let d = [current[0] - start[0], current[1] - start[1]];
        let n = d[0].hypot(d[1]);
        if !(n >= min_distance && n > 0.0) {
            return None;
        }
        Some(FoldLine {
            point: [(start[0] + current[0]) / 2.0, (start[1] + current[1]) / 2.0],
            normal: [d[0] / n, d[1] / n],
        })
    }

    /// A line through `point` with (normalised) `normal`; `None` for a zero
    /// or non-finite normal.
    pub fn new(point: [f64; 2], normal: [f64; 2]) -> Option<FoldLine> {
        let n = normal[0].hypot(normal[1]);
        if !(n.is_finite() && n > 0.0 && point[0].is_finite() && point[1].is_finite()) {
            return None;
        }
        Some(FoldLine {
            point,
            normal: [normal[0] / n, normal[1] / n],
        })
    }

    /// Signed distance of `p` (m): negative on the grasped side.
    #[inline]
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        (p[0] - self.point[0]) * self.normal[0] + (p[1] - self.point[1]) * self.normal[1]
    }

    /// Mirror image of `p` in the line.
    #[inline]
    pub fn reflect(&self, p: [f64; 2]) -> [f64; 2] {
        let d = 2.0 * self.signed_distance(p);
        [p[0] - d * self.normal[0], p[1] - d * self.normal[1]]
    }

    /// The line through two points, oriented so that `toward` is on the
    /// positive side; `None` for coincident points or a `toward` on the
    /// line.
    pub fn through(a: [f64; 2], b: [f64; 2], toward: [f64; 2]) -> Option<FoldLine> {
        let line = FoldLine::new(a, [-(b[1] - a[1]), b[0] - a[0]])?;
        let s = line.signed_distance(toward);
        if s.abs() < 1e-12 {
            return None;
        }
        Some(if s > 0.0 {
            line
        } else {
            FoldLine {
                point: a,
                normal: [-line.normal[0], -line.normal[1]],
            }
        })
    }
}
