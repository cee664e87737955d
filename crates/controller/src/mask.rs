//! Masking the robot's own arms out of the camera frames.
//!
//! A network that sees its arms in the image features learns to steer by
//! them: in the demonstrations the arm in view is the teacher's, in closed
//! loop it is the network's own command echoed back (`docs/experiment.md`,
//! *E at p3*). [`ArmMask`] removes that echo the way a real robot can:
//! from the measured joint angles, the kinematic model ([`nextage`]) and
//! the calibrated head camera ([`PinholeCamera`] and its pose), it projects
//! the arms' capsules ([`nextage::Capsule`]) into the frame, and every pixel
//! they may cover shows what the camera last saw there while uncovered. The
//! same mask runs on the demonstrations' frames before training and on the
//! live frames inside the [`crate::Controller`] ([`FrameFilter`]), whatever
//! the [`crate::Camera`] is: the simulator or `nextage-ros`.
//!
//! Cloth that moves under an arm shows where it was until the arm uncovers
//! it. Before the first frame nothing is remembered: pixels covered in it
//! take the median colour of the pixels that are not (the table, mostly).

use std::sync::Arc;

use nextage::nalgebra::{Isometry3, Point3};
use nextage::{Arm, Capsule, Nextage, ARM_DOF, DUAL_ARM_DOF};
use serde::{Deserialize, Serialize};

use crate::error::DeviceError;
use crate::traits::{Image, RobotState};

/// Prepares each newly captured frame for the encoder, knowing the robot's
/// state when it was captured. The [`crate::Controller`] calls it between
/// capture and encoding (a reused frame is not filtered again).
pub trait FrameFilter {
    /// Forgets what earlier frames showed (a new episode).
    fn reset(&mut self);
    /// Filters `frame` in place; `state` is the robot's at capture time.
    ///
    /// # Errors
    /// When the frame or the state does not fit the filter.
    fn filter(&mut self, frame: &mut Image, state: &RobotState) -> Result<(), DeviceError>;
}

/// A pinhole camera's image size and intrinsics (px). A point `(x, y, z)`
/// of the optical frame (z along the view, x to the image's right, y down)
/// appears at `(fx x / z + cx, fy y / z + cy)`, with pixel `(i, j)`'s
/// centre at `(i + 0.5, j + 0.5)`. For ROS, `fx = K[0]`, `cx = K[2]`,
/// `fy = K[4]`, `cy = K[5]` of `sensor_msgs/CameraInfo` plus 0.5 (ROS puts
/// pixel centres at integers), then [`PinholeCamera::crop`] and
/// [`PinholeCamera::resize`] as the frames are cropped and resized.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    /// Image width (px).
    pub width: usize,
    /// Image height (px).
    pub height: usize,
    /// Focal length along x (px).
    pub fx: f64,
    /// Focal length along y (px).
    pub fy: f64,
    /// Principal point, x (px).
    pub cx: f64,
    /// Principal point, y (px).
    pub cy: f64,
}

impl PinholeCamera {
    /// Checks the size and that the intrinsics are finite, with positive
    /// focal lengths.
    ///
    /// # Errors
    /// A [`DeviceError`] naming the bad value.
    pub fn validate(&self) -> Result<(), DeviceError> {
        if self.width == 0 || self.height == 0 {
            return Err(DeviceError::new(format!(
                "a camera of {} x {} px has no pixels",
                self.width, self.height
            )));
        }
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(DeviceError::new(format!(
                "camera intrinsics fx {}, fy {}, cx {}, cy {}: need finite values and positive focal lengths",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        Ok(())
    }

    /// The camera of the window `width x height` at `(x0, y0)` of this
    /// one's image.
    pub fn crop(&self, x0: usize, y0: usize, width: usize, height: usize) -> PinholeCamera {
        PinholeCamera {
            width,
            height,
            cx: self.cx - x0 as f64,
            cy: self.cy - y0 as f64,
            ..*self
        }
    }

    /// The camera of this one's image scaled to `width x height`.
    pub fn resize(&self, width: usize, height: usize) -> PinholeCamera {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        PinholeCamera {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }
}

/// [`ArmMask`]'s settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmMaskConfig {
    /// Pixels within this distance (px) of a projected capsule are masked
    /// too. Default 1: it covers a rendered arm's anti-aliased rim (half a
    /// pixel) with half a pixel to spare; a real camera wants its
    /// calibration error on top.
    pub margin_px: f64,
    /// Whether each episode's memory starts from a view of the scene
    /// without the arms, which the caller gives with
    /// [`ArmMask::start_from`] (a frame taken with the arms out of the
    /// camera's view; the simulator renders it). Default false: the
    /// covered pixels of the first frame take the median colour of the
    /// others.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub background: bool,
}

impl Default for ArmMaskConfig {
    fn default() -> Self {
        ArmMaskConfig {
            margin_px: 1.0,
            background: false,
        }
    }
}

/// Masks the arms out of frames (see the module docs).
#[derive(Debug, Clone)]
pub struct ArmMask {
    robot: Arc<Nextage>,
    camera: PinholeCamera,
    to_camera: Isometry3<f64>,
    config: ArmMaskConfig,
    capsules: Vec<Capsule>,
    covered: Vec<bool>,
    memory: Option<Vec<u8>>,
}

/// Capsule ends closer to the camera than this (m) are clipped.
const NEAR: f64 = 0.01;

impl ArmMask {
    /// A mask for the camera `camera` whose optical frame is at
    /// `camera_pose` (optical frame to WAIST; for the Nextage's head
    /// camera, [`nextage::NextageFrames::head_camera`] at the head's
    /// angles).
    ///
    /// # Errors
    /// When the camera or the margin is invalid.
    pub fn new(
        robot: Arc<Nextage>,
        camera: PinholeCamera,
        camera_pose: Isometry3<f64>,
        config: ArmMaskConfig,
    ) -> Result<ArmMask, DeviceError> {
        camera.validate()?;
        if !(config.margin_px.is_finite() && (0.0..=50.0).contains(&config.margin_px)) {
            return Err(DeviceError::new(format!(
                "arm mask margin {} px must be between 0 and 50",
                config.margin_px
            )));
        }
        Ok(ArmMask {
            robot,
            camera,
            to_camera: camera_pose.inverse(),
            config,
            capsules: Vec::with_capacity(16),
            covered: vec![false; camera.width * camera.height],
            memory: None,
        })
    }

    /// Starts the memory from `background` (RGB8, the camera's size): the
    /// scene without the arms, as a frame taken with the arms out of the
    /// camera's view shows it. Until the next [`FrameFilter::reset`],
    /// covered pixels show it where nothing newer was seen.
    ///
    /// # Errors
    /// When the frame is not the camera's size.
    pub fn start_from(&mut self, background: &[u8]) -> Result<(), DeviceError> {
        let n = self.camera.width * self.camera.height * 3;
        if background.len() != n {
            return Err(DeviceError::new(format!(
                "the arm mask's background must be {n} bytes, got {}",
                background.len()
            )));
        }
        self.memory = Some(background.to_vec());
        Ok(())
    }

    /// The settings.
    pub fn config(&self) -> &ArmMaskConfig {
        &self.config
    }

    /// The camera it masks for.
    pub fn camera(&self) -> &PinholeCamera {
        &self.camera
    }

    /// Marks the pixels the arms may cover at `state` (12 joint angles,
    /// right arm then left, and 2 gripper openings) and returns them, row
    /// by row.
    ///
    /// # Errors
    /// When the state has the wrong length or a non-finite angle.
    pub fn covered(&mut self, state: &RobotState) -> Result<&[bool], DeviceError> {
        if state.joints.len() != DUAL_ARM_DOF || state.grippers.len() != 2 {
            return Err(DeviceError::new(format!(
                "the arm mask needs {DUAL_ARM_DOF} joints and 2 grippers, got {} and {}",
                state.joints.len(),
                state.grippers.len()
            )));
        }
        self.capsules.clear();
        for arm in Arm::BOTH {
            let i = arm.index();
            let mut q = [0.0; ARM_DOF];
            q.copy_from_slice(&state.joints[i * ARM_DOF..(i + 1) * ARM_DOF]);
            let g = state.grippers[i];
            if !g.is_finite() {
                return Err(DeviceError::new(format!("gripper {i} reads {g}")));
            }
            self.robot
                .arm_capsules_into(arm, &q, g, &mut self.capsules)
                .map_err(|e| DeviceError::new(format!("arm mask: {e}")))?;
        }
        self.covered.fill(false);
        for k in 0..self.capsules.len() {
            let c = self.capsules[k];
            self.cover(&c);
        }
        Ok(&self.covered)
    }

    /// Marks the pixels within the margin of one projected capsule.
    fn cover(&mut self, c: &Capsule) {
        let to_cam = |p: [f64; 3]| self.to_camera * Point3::new(p[0], p[1], p[2]);
        let (mut a, mut b) = (to_cam(c.a), to_cam(c.b));
        if a.z < NEAR && b.z < NEAR {
            return;
        }
        if a.z < NEAR || b.z < NEAR {
            let (lo, hi) = if a.z < NEAR { (&mut a, b) } else { (&mut b, a) };
            let t = (NEAR - hi.z) / (lo.z - hi.z);
            *lo = hi + (*lo - hi) * t;
        }
        let cam = &self.camera;
        let f = cam.fx.max(cam.fy);
        let pa = [cam.fx * a.x / a.z + cam.cx, cam.fy * a.y / a.z + cam.cy];
        let pb = [cam.fx * b.x / b.z + cam.cx, cam.fy * b.y / b.z + cam.cy];
        let m = self.config.margin_px;
        let (ra, rb) = (c.radius * f / a.z + m, c.radius * f / b.z + m);
        let big = ra.max(rb);
        let (w, h) = (cam.width as f64, cam.height as f64);
        let x0 = (pa[0].min(pb[0]) - big).floor().max(0.0);
        let x1 = (pa[0].max(pb[0]) + big).ceil().min(w - 1.0);
        let y0 = (pa[1].min(pb[1]) - big).floor().max(0.0);
        let y1 = (pa[1].max(pb[1]) + big).ceil().min(h - 1.0);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let ab = [pb[0] - pa[0], pb[1] - pa[1]];
        let len2 = ab[0] * ab[0] + ab[1] * ab[1];
        let inv = if len2 > 1e-12 { 1.0 / len2 } else { 0.0 };
        for y in y0 as usize..=y1 as usize {
            let py = y as f64 + 0.5;
            let row = &mut self.covered[y * cam.width..(y + 1) * cam.width];
            for (x, px_covered) in row
                .iter_mut()
                .enumerate()
                .take(x1 as usize + 1)
                .skip(x0 as usize)
            {
                let px = x as f64 + 0.5;
                let t = (((px - pa[0]) * ab[0] + (py - pa[1]) * ab[1]) * inv).clamp(0.0, 1.0);
                let qx = pa[0] + t * ab[0] - px;
                let qy = pa[1] + t * ab[1] - py;
                let r = ra + t * (rb - ra);
                if qx * qx + qy * qy < r * r {
                    *px_covered = true;
                }
            }
        }
    }

    /// Masks `frame` (RGB8, the camera's size) taken at `state`: covered
    /// pixels take the remembered value, the others update the memory.
    /// Returns how many pixels were covered.
    ///
    /// # Errors
    /// When the frame is not the camera's size, and as
    /// [`ArmMask::covered`].
    pub fn apply(&mut self, frame: &mut [u8], state: &RobotState) -> Result<usize, DeviceError> {
        let n = self.camera.width * self.camera.height;
        if frame.len() != n * 3 {
            return Err(DeviceError::new(format!(
                "the arm mask is for {} x {} RGB frames ({} bytes), got {} bytes",
                self.camera.width,
                self.camera.height,
                n * 3,
                frame.len()
            )));
        }
        self.covered(state)?;
        let memory = match &mut self.memory {
            Some(m) => m,
            None => {
                let fill = median_uncovered(frame, &self.covered);
                let mut m = frame.to_vec();
                for (px, &c) in m.chunks_exact_mut(3).zip(&self.covered) {
                    if c {
                        px.copy_from_slice(&fill);
                    }
                }
                self.memory.insert(m)
            }
        };
        let mut count = 0;
        for ((px, mem), &c) in frame
            .chunks_exact_mut(3)
            .zip(memory.chunks_exact_mut(3))
            .zip(&self.covered)
        {
            if c {
                px.copy_from_slice(mem);
                count += 1;
            } else {
                mem.copy_from_slice(px);
            }
        }
        Ok(count)
    }
}

/// Per-channel median of the pixels not covered (grey when all are).
fn median_uncovered(frame: &[u8], covered: &[bool]) -> [u8; 3] {
    let mut hist = [[0usize; 256]; 3];
    let mut n = 0;
    for (px, &c) in frame.chunks_exact(3).zip(covered) {
        if !c {
            for k in 0..3 {
                hist[k][px[k] as usize] += 1;
            }
            n += 1;
        }
    }
    if n == 0 {
        return [128; 3];
    }
    hist.map(|h| {
        let mut seen = 0;
        for (v, &count) in h.iter().enumerate() {
            seen += count;
            if 2 * seen > n {
                return v as u8;
            }
        }
        255
    })
}

impl FrameFilter for ArmMask {
    fn reset(&mut self) {
        self.memory = None;
    }
    fn filter(&mut self, frame: &mut Image, state: &RobotState) -> Result<(), DeviceError> {
        if (frame.width, frame.height) != (self.camera.width, self.camera.height) {
            return Err(DeviceError::new(format!(
                "the arm mask is for {} x {} frames, got {} x {}",
                self.camera.width, self.camera.height, frame.width, frame.height
            )));
        }
        self.apply(&mut frame.data, state).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nextage::{NamedPose, NextageJoints};

    fn head_camera(robot: &Nextage) -> Isometry3<f64> {
        let mut j = NamedPose::Initial.joints();
        j.head = [0.0, 1.22];
        robot.forward(&j).unwrap().head_camera
    }

    fn camera() -> PinholeCamera {
        PinholeCamera {
            width: 64,
            height: 48,
            fx: 80.0,
            fy: 80.0,
            cx: 32.0,
            cy: 10.0,
        }
    }

    fn state(robot_joints: &NextageJoints, g: f64) -> RobotState {
        RobotState {
            joints: robot_joints.arms().to_vec(),
            grippers: vec![g, g],
        }
    }

    #[test]
    fn covered_pixels_keep_what_was_seen_and_the_rest_updates() {
        let robot = Arc::new(Nextage::bundled().unwrap());
        let pose = head_camera(&robot);
        let mut mask = ArmMask::new(robot, camera(), pose, ArmMaskConfig::default()).unwrap();
        let home = state(&NamedPose::Initial.joints(), 0.0);
        let n = mask.covered(&home).unwrap().iter().filter(|&&c| c).count();
        assert!(n > 0 && n < 64 * 48, "{n} pixels covered at home");
        // First frame: covered pixels take the median of the others.
        let mut frame: Vec<u8> = (0..64 * 48 * 3).map(|i| (i % 7) as u8 * 30).collect();
        let first = frame.clone();
        assert_eq!(mask.apply(&mut frame, &home).unwrap(), n);
        let covered = mask.covered(&home).unwrap().to_vec();
        let fill = median_uncovered(&first, &covered);
        for (k, &c) in covered.iter().enumerate() {
            let want: &[u8] = if c { &fill } else { &first[k * 3..k * 3 + 3] };
            assert_eq!(&frame[k * 3..k * 3 + 3], want);
        }
        // Second frame, all white: the covered pixels remember the first.
        let mut white = vec![255u8; 64 * 48 * 3];
        mask.apply(&mut white, &home).unwrap();
        for (k, &c) in covered.iter().enumerate() {
            let want: &[u8] = if c { &fill } else { &[255; 3] };
            assert_eq!(&white[k * 3..k * 3 + 3], want);
        }
        // A background given: the covered pixels show it from the start.
        mask.reset();
        let background = vec![7u8; 64 * 48 * 3];
        mask.start_from(&background).unwrap();
        let mut white = vec![255u8; 64 * 48 * 3];
        mask.apply(&mut white, &home).unwrap();
        for (k, &c) in covered.iter().enumerate() {
            let want: &[u8] = if c { &[7; 3] } else { &[255; 3] };
            assert_eq!(&white[k * 3..k * 3 + 3], want);
        }
        assert!(mask
            .start_from(&[0u8; 5])
            .unwrap_err()
            .0
            .contains("9216 bytes"));
        // After a reset, the fill is the new frame's median.
        mask.reset();
        let mut white = vec![255u8; 64 * 48 * 3];
        mask.apply(&mut white, &home).unwrap();
        assert!(white.iter().all(|&v| v == 255));
    }

    #[test]
    fn a_wider_margin_covers_more_and_bad_input_is_named() {
        let robot = Arc::new(Nextage::bundled().unwrap());
        let pose = head_camera(&robot);
        let home = state(&NamedPose::Initial.joints(), 0.0);
        let count = |margin_px| {
            let mut m = ArmMask::new(
                robot.clone(),
                camera(),
                pose,
                ArmMaskConfig {
                    margin_px,
                    ..ArmMaskConfig::default()
                },
            )
            .unwrap();
            let n = m.covered(&home).unwrap().iter().filter(|&&c| c).count();
            n
        };
        assert!(count(0.0) < count(3.0));
        let mut m = ArmMask::new(robot.clone(), camera(), pose, ArmMaskConfig::default()).unwrap();
        let e = m
            .covered(&RobotState {
                joints: vec![0.0; 11],
                grippers: vec![0.0; 2],
            })
            .unwrap_err();
        assert!(e.0.contains("12 joints"), "{}", e.0);
        let mut nan = home.clone();
        nan.joints[3] = f64::NAN;
        assert!(m.covered(&nan).unwrap_err().0.contains("RARM_JOINT3"));
        let e = m.apply(&mut [0u8; 10], &home).unwrap_err();
        assert!(e.0.contains("9216 bytes"), "{}", e.0);
        for bad in [
            PinholeCamera {
                fx: 0.0,
                ..camera()
            },
            PinholeCamera {
                cy: f64::NAN,
                ..camera()
            },
            PinholeCamera {
                width: 0,
                ..camera()
            },
        ] {
            assert!(ArmMask::new(robot.clone(), bad, pose, ArmMaskConfig::default()).is_err());
        }
        let e = ArmMask::new(
            robot,
            camera(),
            pose,
            ArmMaskConfig {
                margin_px: -1.0,
                ..ArmMaskConfig::default()
            },
        )
        .unwrap_err();
        assert!(e.0.contains("margin"), "{}", e.0);
    }

    #[test]
    fn crop_and_resize_move_the_principal_point_and_scale_the_focal_lengths() {
        let c = camera().crop(8, 4, 32, 32).resize(64, 64);
        assert_eq!((c.width, c.height), (64, 64));
        assert_eq!((c.cx, c.cy), (48.0, 12.0));
        assert_eq!((c.fx, c.fy), (160.0, 160.0));
    }
}
