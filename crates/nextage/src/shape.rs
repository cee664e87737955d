//! The arms' shape as capsules, for drawing them (the simulated camera) and
//! for masking them out of a camera image (the controller).
//!
//! The Nextage's arm is approximated link by link by capsules (a segment
//! with a radius), from the joint frames of the arm chain: the shoulder
//! joint, upper arm, elbow, forearm, wrist, hand and the two fingers. The
//! radii are those of the real arm's housings rounded up to the next
//! millimetre or so (0.05 m at the shoulder to 0.03 m at the hand); a mask
//! built from them should add a margin of its own for calibration error.

use nalgebra::{Isometry3, Vector3};

use crate::error::{Error, Result};
use crate::nextage::{Arm, ArmAngles, Nextage};

/// The part of the arm a [`Capsule`] stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ArmPart {
    /// The shoulder joint (`JOINT0`), a sphere.
    Shoulder,
    /// `JOINT1` to `JOINT2`.
    UpperArm,
    /// `JOINT2` to `JOINT3`.
    Elbow,
    /// `JOINT3` to `JOINT4`.
    Forearm,
    /// `JOINT4` to `JOINT5`.
    Wrist,
    /// `JOINT5` to the gripper's palm.
    Hand,
    /// One finger of the gripper.
    Finger,
}

/// A segment `a`-`b` swept by a sphere of `radius` (m), in the WAIST frame
/// (the chest joint at 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Capsule {
    /// One end (m).
    pub a: [f64; 3],
    /// The other end (m); equal to `a` for a sphere.
    pub b: [f64; 3],
    /// Radius (m).
    pub radius: f64,
    /// What it stands for.
    pub part: ArmPart,
}

/// Half the distance between the fingers' centre lines (m) at gripper
/// opening `g` (0 open, 1 closed).
pub fn finger_half_spacing(g: f64) -> f64 {
    0.028 - 0.022 * g.clamp(0.0, 1.0)
}

/// The palm's distance behind the tool point along the tool's z (m): the
/// hand ends there and the fingers start.
pub const PALM_BEHIND_TOOL: f64 = 0.045;

/// How far the fingertips reach past the tool point along the tool's z (m).
pub const FINGERTIP_PAST_TOOL: f64 = 0.012;

/// The finger capsules' radius (m).
pub const FINGER_RADIUS: f64 = 0.0065;

impl Nextage {
    /// One arm's shape at joint angles `q` and gripper opening `gripper`
    /// (0 open, 1 closed), appended to `out`: eight capsules in the order
    /// shoulder, upper arm, elbow, forearm, wrist, hand, finger, finger.
    ///
    /// # Errors
    /// When a joint angle is not finite.
    pub fn arm_capsules_into(
        &self,
        arm: Arm,
        q: &ArmAngles,
        gripper: f64,
        out: &mut Vec<Capsule>,
    ) -> Result<()> {
        let frames = self.arm_chain(arm).frames(q)?;
        capsules_from_frames(&frames, gripper, out)
    }

    /// [`Nextage::arm_capsules_into`] into a new vector.
    ///
    /// # Errors
    /// As [`Nextage::arm_capsules_into`].
    pub fn arm_capsules(&self, arm: Arm, q: &ArmAngles, gripper: f64) -> Result<Vec<Capsule>> {
        let mut out = Vec::with_capacity(8);
        self.arm_capsules_into(arm, q, gripper, &mut out)?;
        Ok(out)
    }
}

/// [`Nextage::arm_capsules_into`] from the arm chain's frames
/// ([`crate::Chain::frames`] of [`Nextage::arm_chain`]: the six joint frames
/// and the tool frame), for a caller that has them already.
///
/// # Errors
/// [`Error::DimensionMismatch`] unless there are 7 frames.
pub fn capsules_from_frames(
    frames: &[Isometry3<f64>],
    gripper: f64,
    out: &mut Vec<Capsule>,
) -> Result<()> {
    if frames.len() != 7 {
        return Err(Error::DimensionMismatch {
            what: "arm chain frames (six joints and the tool)".to_owned(),
            expected: 7,
            got: frames.len(),
        });
    }
    let o = |k: usize| {
        let v = frames[k].translation.vector;
        [v.x, v.y, v.z]
    };
    let tool = frames[6];
    let z = tool.rotation * Vector3::z();
    let y = tool.rotation * Vector3::y();
    let tp = o(6);
    let along = |d: f64| [tp[0] + d * z.x, tp[1] + d * z.y, tp[2] + d * z.z];
    let cap = |a, b, radius, part| Capsule { a, b, radius, part };
    out.push(cap(o(0), o(0), 0.05, ArmPart::Shoulder));
    out.push(cap(o(1), o(2), 0.045, ArmPart::UpperArm));
    out.push(cap(o(2), o(3), 0.042, ArmPart::Elbow));
    out.push(cap(o(3), o(4), 0.038, ArmPart::Forearm));
    out.push(cap(o(4), o(5), 0.034, ArmPart::Wrist));
    out.push(cap(o(5), along(-PALM_BEHIND_TOOL), 0.03, ArmPart::Hand));
    let half = finger_half_spacing(gripper);
    for s in [-1.0, 1.0] {
        let off = |p: [f64; 3]| {
            [
                p[0] + s * half * y.x,
                p[1] + s * half * y.y,
                p[2] + s * half * y.z,
            ]
        };
        out.push(cap(
            off(along(-PALM_BEHIND_TOOL)),
            off(along(FINGERTIP_PAST_TOOL)),
            FINGER_RADIUS,
            ArmPart::Finger,
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nextage::NamedPose;

    #[test]
    fn the_hand_ends_at_the_fingers_and_the_fingers_close() {
        let robot = Nextage::bundled().unwrap();
        let q = NamedPose::Initial.joints();
        let open = robot.arm_capsules(Arm::Right, &q.rarm, 0.0).unwrap();
        let shut = robot.arm_capsules(Arm::Right, &q.rarm, 1.0).unwrap();
        assert_eq!(open.len(), 8);
        assert_eq!(open[0].a, open[0].b);
        // The fingers start either side of the hand's end.
        for i in 0..3 {
            let mid = (open[6].a[i] + open[7].a[i]) / 2.0;
            assert!((mid - open[5].b[i]).abs() < 1e-12);
        }
        let gap = |c: &[Capsule]| {
            let d: f64 = (0..3).map(|i| (c[6].a[i] - c[7].a[i]).powi(2)).sum();
            d.sqrt()
        };
        assert!((gap(&open) - 0.056).abs() < 1e-9, "{}", gap(&open));
        assert!((gap(&shut) - 0.012).abs() < 1e-9, "{}", gap(&shut));
        // Everything else does not depend on the gripper.
        assert_eq!(open[..6], shut[..6]);
        assert!(robot
            .arm_capsules(Arm::Left, &[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], 0.0)
            .is_err());
    }
}
