//! Everything the bridge needs to know about the robot's side, from one
//! file, with documented presets for the real Nextage Open, for Gazebo and
//! for the project's simulated cell (`examples/sim_ros_node.rs`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// How the bridge waits for the robot's state.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Sync {
    /// A real robot: use the newest joint state and frame; a joint state
    /// older than [`RosConfig::stale_after_s`] is a fault, and so is a frame
    /// older than [`CameraConfig::late_after_s`].
    Latest,
    /// A simulator that steps once per command (`sim_ros_node`): after each
    /// command wait, up to the same limits, for the state and frame the
    /// command produced. Trials then match the in-process ones step for
    /// step.
    Lockstep,
}

/// One joint group commanded through its own `JointTrajectory` topic
/// (`hrpsys_ros_bridge`'s `HrpsysJointTrajectoryBridge`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroupConfig {
    /// The group's name (`rarm`, `larm`, `torso`, `head`...).
    pub name: String,
    /// Its command topic, e.g. `/rarm_controller/command`.
    pub topic: String,
    /// Its joints, in the order the controller's rows carry them.
    pub joints: Vec<String>,
}

/// A crop of the camera image, in the source image's pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Crop {
    /// Left edge (px).
    pub x: u32,
    /// Top edge (px).
    pub y: u32,
    /// Width (px).
    pub width: u32,
    /// Height (px).
    pub height: u32,
}

/// The head camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// The `sensor_msgs/Image` topic.
    pub topic: String,
    /// The encoding the frames must have (`rgb8`); another is a fault.
    pub encoding: String,
    /// The size the frames must have, `[width, height]`; another is a
    /// fault. `None` accepts any size that holds the crop.
    pub expect_size: Option<[u32; 2]>,
    /// The window of the frame the CAE sees (`None`: the whole frame). It
    /// must frame the workspace the way the training frames were framed.
    pub crop: Option<Crop>,
    /// The size the (cropped) frame is box-filtered to, `[width, height]`:
    /// the CAE's input size.
    pub output_size: [u32; 2],
    /// A frame older than this (s) is late: the step gets no new frame and
    /// the controller reuses the last one, up to its limit. In lockstep,
    /// the longest wait for the frame a command produced.
    pub late_after_s: f64,
    /// No new frame for this long (s) is a fault.
    pub timeout_s: f64,
}

impl CameraConfig {
    /// The pinhole model of the frames the controller gets (cropped and
    /// box-filtered to `output_size`), from the full frame's calibration:
    /// its size and `K` (row-major, as `sensor_msgs/CameraInfo` has it,
    /// pixel centres at integers). With it and the camera's pose a
    /// `controller::ArmMask` masks the arms out of the frames, as in the
    /// frames the model was trained on.
    ///
    /// # Errors
    /// [`Error::Config`] when `K` is not a pinhole matrix with positive
    /// focal lengths, or the crop does not fit the frame.
    pub fn pinhole(
        &self,
        width: u32,
        height: u32,
        k: &[f64; 9],
    ) -> Result<controller::PinholeCamera> {
        let bad = |reason: String| Error::Config {
            what: "camera calibration".into(),
            reason,
        };
        if k.iter().any(|v| !v.is_finite()) || k[1] != 0.0 || k[3] != 0.0 || k[8] != 1.0 {
            return Err(bad(format!(
                "K = {k:?} is not [fx, 0, cx, 0, fy, cy, 0, 0, 1]"
            )));
        }
        let full = controller::PinholeCamera {
            width: width as usize,
            height: height as usize,
            fx: k[0],
            fy: k[4],
            cx: k[2] + 0.5,
            cy: k[5] + 0.5,
        };
        full.validate().map_err(|e| bad(e.0))?;
        let cropped = match &self.crop {
            Some(c) if c.x + c.width > width || c.y + c.height > height => {
                return Err(bad(format!(
                    "the crop {}x{} at ({}, {}) does not fit a {width}x{height} frame",
                    c.width, c.height, c.x, c.y
                )));
            }
            Some(c) => full.crop(
                c.x as usize,
                c.y as usize,
                c.width as usize,
                c.height as usize,
            ),
            None => full,
        };
        let [w, h] = self.output_size;
        Ok(cropped.resize(w as usize, h as usize))
    }
}

/// The grippers: `std_srvs/Empty` services, as `nextage_ros_bridge`'s
/// `dio_service.py` offers them. Right first, as in the controller's rows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    /// Service that opens each gripper, `[right, left]`.
    pub open: [String; 2],
    /// Service that closes each gripper, `[right, left]`.
    pub close: [String; 2],
    /// A target at or above this closes the gripper, below it opens it.
    pub close_threshold: f64,
    /// What the grippers are taken to be before the first command
    /// (0 open, 1 closed). ROS reports no gripper state, so the bridge
    /// reports the last commanded one.
    pub initial: [f64; 2],
    /// Longest wait for a service's reply (s).
    pub timeout_s: f64,
    /// Also publish each step's gripper targets as they are (0 open to 1
    /// closed) as a `JointTrajectory` on this topic, with the joint names
    /// `command_joints`. For a hand that takes an opening (the simulated
    /// cell draws its fingers from it); the Nextage's DIO hands have only
    /// the services. `None`: services alone.
    pub command_topic: Option<String>,
    /// The joint names of `command_topic`'s messages, `[right, left]`.
    pub command_joints: [String; 2],
}

/// The bridge's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RosConfig {
    /// The master's URI; `None` takes `ROS_MASTER_URI` from the environment
    /// (then `http://localhost:11311`), as every ROS tool does.
    pub master_uri: Option<String>,
    /// This node's name.
    pub node_name: String,
    /// How states are waited for.
    pub sync: Sync,
    /// The `sensor_msgs/JointState` topic.
    pub joint_states_topic: String,
    /// The groups commanded, in row order: their joints, concatenated, are
    /// the controller's joint channels (12 arm joints: right arm, then
    /// left).
    pub groups: Vec<GroupConfig>,
    /// `time_from_start` of each command's single trajectory point (s): how
    /// long the robot takes to reach it. The control period on a real
    /// robot.
    pub command_duration_s: f64,
    /// A joint state older than this (s) is a fault.
    pub stale_after_s: f64,
    /// Longest wait for the first joint state and frame after connecting
    /// (s).
    pub startup_timeout_s: f64,
    /// How often the master is checked (s); a master that does not answer
    /// is a fault.
    pub master_check_s: f64,
    /// The head camera.
    pub camera: CameraConfig,
    /// The grippers.
    pub grippers: GripperConfig,
    /// The simulator's control service (`motion_switching_msgs/Json`), when
    /// the robot is `sim_ros_node`; a real robot has none.
    pub sim_control: Option<String>,
    /// Publish nothing and call no service; log what would be commanded.
    pub dry_run: bool,
}

/// `RARM_JOINT0..5` then `LARM_JOINT0..5`: the controller's 12 arm joints.
pub fn arm_joints() -> Vec<String> {
    ["RARM", "LARM"]
        .iter()
        .flat_map(|arm| (0..6).map(move |k| format!("{arm}_JOINT{k}")))
        .collect()
}

fn arm_groups() -> Vec<GroupConfig> {
    let joints = arm_joints();
    vec![
        GroupConfig {
            name: "rarm".into(),
            topic: "/rarm_controller/command".into(),
            joints: joints[..6].to_vec(),
        },
        GroupConfig {
            name: "larm".into(),
            topic: "/larm_controller/command".into(),
            joints: joints[6..].to_vec(),
        },
    ]
}

fn dio_grippers() -> GripperConfig {
    let svc = |what: &str, side: &str| format!("/nextage_hand_dio/gripper_{what}_{side}");
    GripperConfig {
        open: [svc("open", "r"), svc("open", "l")],
        close: [svc("close", "r"), svc("close", "l")],
        close_threshold: 0.5,
        initial: [0.0, 0.0],
        timeout_s: 2.0,
        command_topic: None,
        command_joints: ["RHAND_GRIPPER".into(), "LHAND_GRIPPER".into()],
    }
}

impl RosConfig {
    /// The real Nextage Open: the `rarm`/`larm` controller topics,
    /// `/joint_states`, the left uEye camera (`/left/image_raw`, `rgb8`,
    /// 800 x 600) cropped to its central 600 x 600 and box-filtered to the
    /// CAE's 112 x 112, the `dio_service.py` gripper services, the latest
    /// state, and a 150 ms command duration (the paper's cycle). Check the
    /// crop against the training frames before a run (docs/real-robot.md).
    pub fn nextage_open() -> RosConfig {
        RosConfig {
            master_uri: None,
            node_name: "motion_switching".into(),
            sync: Sync::Latest,
            joint_states_topic: "/joint_states".into(),
            groups: arm_groups(),
            command_duration_s: 0.15,
            stale_after_s: 0.5,
            startup_timeout_s: 10.0,
            master_check_s: 1.0,
            camera: CameraConfig {
                topic: "/left/image_raw".into(),
                encoding: "rgb8".into(),
                expect_size: Some([800, 600]),
                crop: Some(Crop {
                    x: 100,
                    y: 0,
                    width: 600,
                    height: 600,
                }),
                output_size: [112, 112],
                late_after_s: 0.3,
                timeout_s: 1.0,
            },
            grippers: dio_grippers(),
            sim_control: None,
            dry_run: false,
        }
    }

    /// The Nextage Open in Gazebo: as [`RosConfig::nextage_open`] but the
    /// head camera is `/CAMERA_HEAD_L/image_raw`, 800 x 800, taken whole.
    pub fn gazebo() -> RosConfig {
        let mut c = RosConfig::nextage_open();
        c.camera.topic = "/CAMERA_HEAD_L/image_raw".into();
        c.camera.expect_size = Some([800, 800]);
        c.camera.crop = None;
        c
    }

    /// The project's simulated cell served by `examples/sim_ros_node.rs`:
    /// the real stack's topics and services, the head camera rendered at
    /// the CAE's size on `/CAMERA_HEAD_L/image_raw`, lockstep, the grippers'
    /// openings also on `/gripper_controller/command` (the simulator draws
    /// the fingers from them), and the simulator's control service
    /// `/foldsim/control`. This is the default
    /// of both the node and `fold_shirt --robot ros`.
    pub fn sim() -> RosConfig {
        let mut c = RosConfig::nextage_open();
        c.sync = Sync::Lockstep;
        c.camera.topic = "/CAMERA_HEAD_L/image_raw".into();
        c.camera.expect_size = Some([112, 112]);
        c.camera.crop = None;
        c.sim_control = Some("/foldsim/control".into());
        c.grippers.command_topic = Some("/gripper_controller/command".into());
        c.stale_after_s = 5.0;
        c.camera.late_after_s = 5.0;
        c.camera.timeout_s = 10.0;
        c
    }

    /// Reads a config file (JSON, every field given; start from one of the
    /// presets written by [`RosConfig::save`]).
    ///
    /// # Errors
    /// [`Error::Config`] naming the file and what is wrong.
    pub fn load(path: &Path) -> Result<RosConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::Config {
            what: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let c: RosConfig = serde_json::from_str(&text).map_err(|e| Error::Config {
            what: path.display().to_string(),
            reason: e.to_string(),
        })?;
        c.validate()?;
        Ok(c)
    }

    /// Writes the config as JSON, atomically.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be written.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| Error::Config {
            what: "config".into(),
            reason: e.to_string(),
        })?;
        controller::atomic_write(path, text.as_bytes())
            .map_err(|e| Error::Io(format!("{}: {e}", path.display())))
    }

    /// The master's URI: the setting, else `ROS_MASTER_URI`, else
    /// `http://localhost:11311`.
    pub fn master(&self) -> String {
        self.master_uri
            .clone()
            .or_else(|| std::env::var("ROS_MASTER_URI").ok())
            .unwrap_or_else(|| "http://localhost:11311".into())
    }

    /// Every joint commanded, in row order.
    pub fn joints(&self) -> Vec<String> {
        self.groups.iter().flat_map(|g| g.joints.clone()).collect()
    }

    /// Checks every value.
    ///
    /// # Errors
    /// [`Error::Config`] naming the setting.
    pub fn validate(&self) -> Result<()> {
        self.validate_topics()?;
        self.validate_groups()?;
        positive("command_duration_s", self.command_duration_s)?;
        positive("stale_after_s", self.stale_after_s)?;
        positive("startup_timeout_s", self.startup_timeout_s)?;
        positive("master_check_s", self.master_check_s)?;
        positive("camera.late_after_s", self.camera.late_after_s)?;
        positive("camera.timeout_s", self.camera.timeout_s)?;
        positive("grippers.timeout_s", self.grippers.timeout_s)?;
        self.validate_camera()?;
        let g = &self.grippers;
        if !(g.close_threshold.is_finite() && (0.0..=1.0).contains(&g.close_threshold)) {
            return bad(
                "grippers.close_threshold",
                format!("{} is not in [0, 1]", g.close_threshold),
            );
        }
        if g.initial.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return bad(
                "grippers.initial",
                format!("{:?} is not in [0, 1]", g.initial),
            );
        }
        Ok(())
    }

    /// Every topic is a global ROS name.
    fn validate_topics(&self) -> Result<()> {
        topic("joint_states_topic", &self.joint_states_topic)?;
        topic("camera.topic", &self.camera.topic)?;
        for k in 0..2 {
            topic("grippers.open", &self.grippers.open[k])?;
            topic("grippers.close", &self.grippers.close[k])?;
        }
        if let Some(s) = &self.sim_control {
            topic("sim_control", s)?;
        }
        if let Some(s) = &self.grippers.command_topic {
            topic("grippers.command_topic", s)?;
        }
        Ok(())
    }

    /// At least one group, each with a topic and joints, no joint in two.
    fn validate_groups(&self) -> Result<()> {
        if self.groups.is_empty() {
            return bad("groups", "no joint group to command".into());
        }
        let mut seen = std::collections::HashSet::new();
        for g in &self.groups {
            topic(&format!("groups.{}.topic", g.name), &g.topic)?;
            if g.joints.is_empty() {
                return bad(&format!("groups.{}.joints", g.name), "empty".into());
            }
            for j in &g.joints {
                if !seen.insert(j.clone()) {
                    return bad("groups", format!("joint '{j}' is in two groups"));
                }
            }
        }
        Ok(())
    }

    /// The output size, the crop (no smaller than the output, inside the
    /// expected frame) and the encoding.
    fn validate_camera(&self) -> Result<()> {
        let [w, h] = self.camera.output_size;
        if w == 0 || h == 0 {
            return bad("camera.output_size", format!("{w} x {h} is empty"));
        }
        if let Some(c) = self.camera.crop {
            if c.width < w || c.height < h {
                return bad(
                    "camera.crop",
                    format!(
                        "{} x {} is smaller than the output {w} x {h} (the bridge only shrinks)",
                        c.width, c.height
                    ),
                );
            }
            if let Some([ew, eh]) = self.camera.expect_size {
                if c.x + c.width > ew || c.y + c.height > eh {
                    return bad(
                        "camera.crop",
                        format!("{c:?} does not fit in the expected {ew} x {eh} frame"),
                    );
                }
            }
        }
        if self.camera.encoding != "rgb8" && self.camera.encoding != "bgr8" {
            return bad(
                "camera.encoding",
                format!("'{}' is not supported (rgb8 or bgr8)", self.camera.encoding),
            );
        }
        Ok(())
    }
}

/// A configuration error naming the setting.
fn bad(what: &str, reason: String) -> Result<()> {
    Err(Error::Config {
        what: what.into(),
        reason,
    })
}

/// `t` is a global ROS name: a leading '/', something after it, no
/// whitespace.
fn topic(what: &str, t: &str) -> Result<()> {
    if t.starts_with('/') && t.len() > 1 && !t.contains(char::is_whitespace) {
        Ok(())
    } else {
        bad(
            what,
            format!("'{t}' is not a global ROS name (it must start with '/')"),
        )
    }
}

/// `v` is a positive, finite number of seconds.
fn positive(what: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        bad(what, format!("{v} is not a positive number of seconds"))
    }
}

impl Default for RosConfig {
    /// [`RosConfig::sim`].
    fn default() -> Self {
        RosConfig::sim()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pinhole_model_follows_the_crop_and_the_box_filter() {
        // The real robot's preset: 800 x 600, the middle 600 x 600, to 112.
        let c = RosConfig::nextage_open().camera;
        let k = [700.0, 0.0, 399.5, 0.0, 700.0, 299.5, 0.0, 0.0, 1.0];
        let p = c.pinhole(800, 600, &k).unwrap();
        assert_eq!((p.width, p.height), (112, 112));
        let s = 112.0 / 600.0;
        assert!((p.fx - 700.0 * s).abs() < 1e-9 && (p.fy - 700.0 * s).abs() < 1e-9);
        // The optical axis met the middle of the full frame, which is the
        // middle of the crop and so of the output.
        assert!(
            (p.cx - 56.0).abs() < 1e-9 && (p.cy - 56.0).abs() < 1e-9,
            "{p:?}"
        );
        let e = c.pinhole(640, 480, &k).unwrap_err().to_string();
        assert!(e.contains("does not fit a 640x480 frame"), "{e}");
        let mut skew = k;
        skew[1] = 0.1;
        let e = c.pinhole(800, 600, &skew).unwrap_err().to_string();
        assert!(e.contains("is not [fx, 0, cx"), "{e}");
        let mut flat = k;
        flat[0] = 0.0;
        assert!(c.pinhole(800, 600, &flat).is_err());
    }

    #[test]
    fn every_preset_is_valid_and_round_trips_through_a_file() {
        let dir = tempfile::tempdir().unwrap();
        for c in [
            RosConfig::nextage_open(),
            RosConfig::gazebo(),
            RosConfig::sim(),
        ] {
            c.validate().unwrap();
            let p = dir.path().join("ros.json");
            c.save(&p).unwrap();
            assert_eq!(RosConfig::load(&p).unwrap(), c);
        }
        assert_eq!(RosConfig::sim().joints(), arm_joints());
    }

    #[test]
    fn bad_settings_are_named() {
        let mut c = RosConfig::sim();
        c.camera.topic = "camera".into();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("camera.topic"), "{e}");
        let mut c = RosConfig::nextage_open();
        c.groups[1].joints[0] = "RARM_JOINT0".into();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("two groups"), "{e}");
        let mut c = RosConfig::nextage_open();
        c.camera.crop = Some(Crop {
            x: 300,
            y: 0,
            width: 600,
            height: 600,
        });
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("camera.crop"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.json");
        std::fs::write(&p, "{\"node_name\": 3}").unwrap();
        let e = RosConfig::load(&p).unwrap_err().to_string();
        assert!(e.contains("bad.json"), "{e}");
    }
}
