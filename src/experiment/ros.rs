//! The trials over ROS 1: the simulated cell served by
//! `examples/sim_ros_node.rs`, driven through `nextage-ros` as the real
//! robot would be, and read back through the node's control channel for
//! the success judge.

use anyhow::{Context, Result};
use foldsim::{GraspEvent, ShirtPosition, Slip, Snapshot, WorldConfig};
use nextage_ros::{Bridge, RosCamera, RosRobot};
use serde_json::json;

use super::trial::TrialCell;

/// Connects to the simulated cell over ROS with `config` and waits until
/// both subscriptions hear it. A simulator renders at the experiment's own
/// camera size, so an uncropped simulator config takes the frames at that
/// size.
///
/// # Errors
/// When the camera's output size is not the experiment's, or the node does
/// not answer.
pub fn connect(config: &nextage_ros::RosConfig, world: &WorldConfig) -> Result<Bridge> {
    let size = [world.camera.width, world.camera.height];
    let mut config = config.clone();
    if config.sim_control.is_some() && config.camera.crop.is_none() {
        config.camera.expect_size = Some(size);
        config.camera.output_size = size;
    }
    anyhow::ensure!(
        config.camera.output_size == size,
        "the ROS camera's output size {:?} is not the experiment's camera size {size:?}",
        config.camera.output_size
    );
    let bridge = Bridge::connect(config)
        .context("connecting to the simulated cell over ROS (is sim_ros_node running?)")?;
    bridge
        .handshake(r#"{"op": "publish"}"#)
        .context("the simulated cell over ROS")?;
    reach_commands(&bridge).context("the simulated cell over ROS")?;
    Ok(bridge)
}

/// Probes the command topics until the cell reports this bridge's probe on
/// every one of them: a command published before the cell's subscription
/// is connected would be lost, and in lockstep the cell would never step.
fn reach_commands(bridge: &Bridge) -> Result<()> {
    let id = format!("{}/{}", bridge.config().node_name, std::process::id());
    let limit = std::time::Duration::from_secs_f64(bridge.config().startup_timeout_s);
    let start = std::time::Instant::now();
    loop {
        let topics = bridge.probe_commands(&id)?;
        std::thread::sleep(std::time::Duration::from_millis(20));
        let reply = bridge.sim_call(r#"{"op": "probes"}"#, false)?;
        let heard: std::collections::HashMap<String, String> =
            serde_json::from_str(&reply).context("the simulator's reply to 'probes'")?;
        let missing: Vec<_> = topics
            .iter()
            .filter(|t| heard.get(*t) != Some(&id))
            .collect();
        if missing.is_empty() {
            return Ok(());
        }
        anyhow::ensure!(
            start.elapsed() < limit,
            "the cell does not hear the commands on {missing:?} within {} s",
            limit.as_secs_f64()
        );
    }
}

/// One trial's cell over ROS: the node's world, reset to the trial's
/// settings and shirt position.
pub struct RosCell<'a> {
    bridge: &'a Bridge,
}

impl<'a> RosCell<'a> {
    /// Resets the node's world to `world` with the shirt at `position`.
    ///
    /// # Errors
    /// When the node does not answer or refuses the settings.
    pub fn reset(
        bridge: &'a Bridge,
        world: &WorldConfig,
        position: &ShirtPosition,
    ) -> Result<RosCell<'a>> {
        let reply = bridge.sim_call(
            &json!({"op": "reset", "world": world, "position": position}).to_string(),
            true,
        )?;
        anyhow::ensure!(
            reply == "\"ok\"",
            "the simulator refused the reset: {reply}"
        );
        // The new world's hands are open.
        bridge.forget_grippers();
        Ok(RosCell { bridge })
    }

    fn call<T: serde::de::DeserializeOwned>(&self, op: serde_json::Value) -> Result<T> {
        // Everything commanded so far has reached the world first.
        self.bridge.settle()?;
        let what = op["op"].as_str().unwrap_or("?").to_string();
        let reply = self.bridge.sim_call(&op.to_string(), false)?;
        serde_json::from_str(&reply).with_context(|| format!("the simulator's reply to '{what}'"))
    }
}

impl TrialCell for RosCell<'_> {
    type Robot = RosRobot;
    type Camera = RosCamera;
    fn robot(&self) -> RosRobot {
        self.bridge.robot()
    }
    fn camera(&self) -> RosCamera {
        self.bridge.camera()
    }
    fn snapshot(&self) -> Result<Snapshot> {
        self.call(json!({"op": "snapshot"}))
    }
    fn render(&self) -> Result<Vec<u8>> {
        self.call(json!({"op": "render"}))
    }
    // The view without the arms: the trait's default, taken as on the real
    // robot, by moving the arms out of the camera's view over ROS and back.
    fn inject_slip(&self, slip: Slip) -> Result<()> {
        let _: String = self.call(json!({"op": "slip", "slip": slip}))?;
        Ok(())
    }
    fn take_events(&self) -> Result<Vec<GraspEvent>> {
        self.call(json!({"op": "events"}))
    }
}
