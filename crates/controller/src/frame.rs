//! The frame the policy's joints live in, and where the cloth lies.
//!
//! A policy trained on the robot's own joint angles has to learn, from a
//! handful of demonstrated shirt positions, how every fold moves with the
//! shirt: with four positions it learns four motions and blends them, and
//! between them the folds land short of the shirt (`docs/experiment.md`,
//! *The fold in the shirt's frame*). A [`MotorFrame`] takes that part
//! off the network: the policy reads and writes the joints that would do
//! the fold with the shirt at one reference place, and the frame moves
//! both tool frames by the shirt's measured displacement on the way to the
//! robot (and back on the way in), by the arm's inverse kinematics
//! ([`nextage::Nextage::move_tools`]). Where the shirt lies comes from the
//! camera: [`ClothLocator`] finds the cloth in a frame without the arms and
//! maps its centroid to the table, calibrated on frames of the shirt at
//! known places. Without the camera there is no displacement to apply, and
//! the fold goes to the reference place.

use std::sync::Arc;

use nextage::nalgebra::{Isometry3, Matrix3, Vector3};
use nextage::{DualArmAngles, Nextage, DUAL_ARM_DOF};

use crate::error::DeviceError;
use crate::traits::Image;

/// Maps the robot's joint angles into the frame the policy works in and
/// back. The [`crate::Controller`] calls [`MotorFrame::to_policy`] on every
/// measured state before it becomes the policy's input, and
/// [`MotorFrame::to_robot`] on every proposed command before the safety
/// filter (so that limits and step caps apply to what the robot is sent).
pub trait MotorFrame {
    /// Forgets the last solutions (a new episode).
    fn reset(&mut self);
    /// Measured robot joints, in place, into the policy's frame.
    ///
    /// # Errors
    /// When the joints do not fit or cannot be mapped.
    fn to_policy(&mut self, joints: &mut [f64]) -> Result<(), DeviceError>;
    /// The policy's joints, in place, into the robot's frame.
    ///
    /// # Errors
    /// When the joints do not fit or cannot be mapped.
    fn to_robot(&mut self, joints: &mut [f64]) -> Result<(), DeviceError>;
}

/// The policy works in the workspace moved by a rigid motion: its joints
/// put the Nextage's tool frames at `motion⁻¹ T` where the robot's put
/// them at `T`. Each mapping solves both arms' 6-D inverse kinematics from
/// the previous step's solution (the first from the joints themselves), so
/// the solution follows one branch; an unreachable pose gives the solver's
/// best inside the limits, and the largest position error met is kept
/// ([`MovedFrame::worst_error`]). The identity motion maps nothing.
#[derive(Clone)]
pub struct MovedFrame {
    robot: Arc<Nextage>,
    motion: Isometry3<f64>,
    identity: bool,
    last_policy: Option<DualArmAngles>,
    last_robot: Option<DualArmAngles>,
    worst_error: f64,
}

impl MovedFrame {
    /// The frame moved by `motion` (policy frame to robot frame).
    pub fn new(robot: Arc<Nextage>, motion: Isometry3<f64>) -> Self {
        MovedFrame {
            robot,
            identity: motion == Isometry3::identity(),
            motion,
            last_policy: None,
            last_robot: None,
            worst_error: 0.0,
        }
    }

    /// The frame shifted on the table by `shift` = `[dx, dy]` (m, WAIST
    /// axes): the shirt lies `shift` from the reference place.
    pub fn shifted(robot: Arc<Nextage>, shift: [f64; 2]) -> Self {
        MovedFrame::new(robot, Isometry3::translation(shift[0], shift[1], 0.0))
    }

    /// The motion from the policy's frame to the robot's.
    pub fn motion(&self) -> &Isometry3<f64> {
        &self.motion
    }

    /// The largest tool position error of any mapping so far (m).
    pub fn worst_error(&self) -> f64 {
        self.worst_error
    }

    fn map(&mut self, joints: &mut [f64], to_robot: bool) -> Result<(), DeviceError> {
        if self.identity {
            return Ok(());
        }
        let q: DualArmAngles = joints.try_into().map_err(|_| {
            DeviceError::new(format!(
                "the motor frame maps {DUAL_ARM_DOF} arm joints, got {}",
                joints.len()
            ))
        })?;
        let (motion, last) = if to_robot {
            (self.motion, &mut self.last_robot)
        } else {
            (self.motion.inverse(), &mut self.last_policy)
        };
        let seed = last.unwrap_or(q);
        let moved = self
            .robot
            .move_tools(&q, &motion, &seed)
            .map_err(|e| DeviceError::new(format!("motor frame: {e}")))?;
        *last = Some(moved.arms);
        self.worst_error = self.worst_error.max(moved.position_error);
        joints.copy_from_slice(&moved.arms);
        Ok(())
    }
}

impl MotorFrame for MovedFrame {
    fn reset(&mut self) {
        self.last_policy = None;
        self.last_robot = None;
    }
    fn to_policy(&mut self, joints: &mut [f64]) -> Result<(), DeviceError> {
        self.map(joints, false)
    }
    fn to_robot(&mut self, joints: &mut [f64]) -> Result<(), DeviceError> {
        self.map(joints, true)
    }
}

/// The colours a [`ClothLocator`] tells apart: a pixel is cloth by how
/// near (in RGB) it lies to the nearest of `cloth` rather than to the
/// nearest of `other` (the table, its edge, the floor, the robot).
#[derive(Debug, Clone, PartialEq)]
pub struct Palette {
    /// The cloth's colours.
    pub cloth: Vec<[u8; 3]>,
    /// Every other colour of the scene.
    pub other: Vec<[u8; 3]>,
}

impl Palette {
    /// How much of the pixel `p` is cloth, 0 to 1: a pixel between the
    /// nearest cloth colour `c` and the nearest other colour `o` (an edge
    /// the renderer or the lens blended) counts by where it lies on the
    /// segment from `o` to `c`, so that the centroid moves by less than a
    /// pixel when the cloth does.
    fn cloth_share(&self, p: &[u8]) -> f64 {
        let d = |c: &[u8; 3]| -> i32 {
            c.iter()
                .zip(p)
                .map(|(&a, &b)| (i32::from(a) - i32::from(b)).pow(2))
                .sum()
        };
        let nearest = |cs: &[[u8; 3]]| cs.iter().copied().min_by_key(|c| d(c));
        let (Some(c), Some(o)) = (nearest(&self.cloth), nearest(&self.other)) else {
            return 0.0;
        };
        let (mut num, mut den) = (0.0, 0.0);
        for k in 0..3 {
            let oc = f64::from(c[k]) - f64::from(o[k]);
            num += (f64::from(p[k]) - f64::from(o[k])) * oc;
            den += oc * oc;
        }
        if den == 0.0 {
            return 0.0;
        }
        (num / den).clamp(0.0, 1.0)
    }
}

/// Where the cloth lies, from a frame without the arms: the centroid of
/// the cloth's pixels ([`Palette`]), mapped to the table by an affine map
/// fitted (least squares) on frames of the cloth at known places. The map
/// absorbs the camera's perspective to first order and the offset between
/// the silhouette's centroid and the place's reference point, so it needs
/// no camera model; it holds for the cloth's starting shape (a flat shirt)
/// over the region it was calibrated on.
#[derive(Debug, Clone, PartialEq)]
pub struct ClothLocator {
    palette: Palette,
    /// Rows x and y: `[a, b, c]` with `x = a u + b v + c`.
    map: [[f64; 3]; 2],
    residual: f64,
}

/// Fewest cloth pixels a frame must show.
const MIN_CLOTH_PIXELS: usize = 16;

impl ClothLocator {
    /// The centroid (px, pixel centres at `i + 0.5`) of `frame`'s cloth
    /// pixels, each weighted by its share of cloth, and how many pixels
    /// are at least half cloth.
    ///
    /// # Errors
    /// When the frame shows fewer than 16 cloth pixels.
    pub fn pixel_centroid(
        palette: &Palette,
        frame: &Image,
    ) -> Result<([f64; 2], usize), DeviceError> {
        let (mut su, mut sv, mut sw, mut n) = (0.0, 0.0, 0.0, 0usize);
        for (k, p) in frame.data.chunks_exact(3).enumerate() {
            let w = palette.cloth_share(p);
            if w > 0.0 {
                su += w * ((k % frame.width) as f64 + 0.5);
                sv += w * ((k / frame.width) as f64 + 0.5);
                sw += w;
                n += usize::from(w >= 0.5);
            }
        }
        if n < MIN_CLOTH_PIXELS {
            return Err(DeviceError::new(format!(
                "the cloth locator found {n} cloth pixels in a {}x{} frame (at least {MIN_CLOTH_PIXELS} needed)",
                frame.width, frame.height
            )));
        }
        Ok(([su / sw, sv / sw], n))
    }

    /// Fits the map on `views`: frames without the arms, each with the
    /// place `[x, y]` (m) the cloth lay at.
    ///
    /// # Errors
    /// When fewer than three views are given, their centroids lie on a
    /// line, a place is not finite or a frame shows no cloth.
    pub fn calibrate(palette: Palette, views: &[(Image, [f64; 2])]) -> Result<Self, DeviceError> {
        if views.len() < 3 {
            return Err(DeviceError::new(format!(
                "the cloth locator needs at least 3 calibration views, got {}",
                views.len()
            )));
        }
        let mut rows = Vec::with_capacity(views.len());
        for (k, (frame, place)) in views.iter().enumerate() {
            if !place.iter().all(|v| v.is_finite()) {
                return Err(DeviceError::new(format!(
                    "calibration view {k}: the place {place:?} is not finite"
                )));
            }
            let (c, _) = Self::pixel_centroid(&palette, frame)
                .map_err(|e| DeviceError::new(format!("calibration view {k}: {e}")))?;
            rows.push((Vector3::new(c[0], c[1], 1.0), *place));
        }
        let ata: Matrix3<f64> = rows.iter().map(|(a, _)| a * a.transpose()).sum();
        // Well posed only when the centroids span the image plane: the
        // smallest eigenvalue of the (centred) scatter against the largest.
        let eig = ata.symmetric_eigenvalues();
        let (lo, hi) = (eig.min(), eig.max());
        let inv = ata
            .try_inverse()
            .filter(|_| lo > 1e-9 * hi)
            .ok_or_else(|| {
                DeviceError::new(
                    "the cloth locator's calibration views lie on a line: place the cloth at three or more places not in a row",
                )
            })?;
        let mut map = [[0.0; 3]; 2];
        for (axis, m) in map.iter_mut().enumerate() {
            let atb: Vector3<f64> = rows.iter().map(|(a, p)| a * p[axis]).sum();
            let w = inv * atb;
            *m = [w.x, w.y, w.z];
        }
        let mut locator = ClothLocator {
            palette,
            map,
            residual: 0.0,
        };
        let se: f64 = rows
            .iter()
            .map(|(a, p)| {
                let q = locator.apply([a.x, a.y]);
                (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)
            })
            .sum();
        locator.residual = (se / rows.len() as f64).sqrt();
        Ok(locator)
    }

    fn apply(&self, c: [f64; 2]) -> [f64; 2] {
        let m = &self.map;
        [
            m[0][0] * c[0] + m[0][1] * c[1] + m[0][2],
            m[1][0] * c[0] + m[1][1] * c[1] + m[1][2],
        ]
    }

    /// Where the cloth in `frame` (without the arms) lies: `[x, y]` (m).
    ///
    /// # Errors
    /// When the frame shows no cloth.
    pub fn locate(&self, frame: &Image) -> Result<[f64; 2], DeviceError> {
        let (c, _) = Self::pixel_centroid(&self.palette, frame)?;
        Ok(self.apply(c))
    }

    /// The calibration's RMS error over its own views (m).
    pub fn residual(&self) -> f64 {
        self.residual
    }
}
