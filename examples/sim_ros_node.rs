//! The simulated folding cell served over ROS 1 behind the same topics and
//! services as the Nextage Open stack, so that the controller drives it
//! through `nextage-ros` exactly as it would drive the real robot.
//!
//! ```text
//! cargo run --release --example sim_ros_node [-- --config ros.json] [--rate-hz 20]
//! ```
//!
//! - subscribes each group's `JointTrajectory` topic (`/rarm_controller/command`,
//!   `/larm_controller/command`) and the grippers' opening topic;
//! - serves the gripper services (`/nextage_hand_dio/gripper_{open,close}_{r,l}`);
//! - publishes `/joint_states` (the 15 joints) and the head camera's
//!   `rgb8` frame (`/CAMERA_HEAD_L/image_raw`);
//! - serves the simulator's control channel (`/foldsim/control`,
//!   `motion_switching_msgs/Json`): `reset` (world settings and shirt
//!   position), `snapshot` (the cloth, for the success judge), `slip`,
//!   `events`, `render`, `publish` (the state and frame again, for a new
//!   subscriber's handshake).
//!
//! In lockstep (the `sim` preset's `sync`), the world steps once for each
//! complete command (every group, and the grippers' topic when configured)
//! and then publishes its state and frame: trials over ROS then match the
//! in-process ones step for step. Otherwise it steps and publishes at
//! `--rate-hz` towards the latest targets, as a real controller does.
//! The master comes from `ROS_MASTER_URI` (or the config), as for every
//! ROS tool. Ctrl-C stops it.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use anyhow::{anyhow, Context, Result};
use clap::Parser;
use foldsim::{training_positions, ShirtPosition, Slip, World, WorldConfig};
use nextage_ros::msg::{motion_switching_msgs, sensor_msgs, std_msgs, std_srvs, trajectory_msgs};
use nextage_ros::roslibrust::ros1::{NodeHandle, ServiceServer};
use nextage_ros::{RosConfig, Sync};
use serde::Deserialize;

#[derive(Parser, Debug)]
#[command(about = "The simulated folding cell behind the Nextage Open stack's ROS 1 topics")]
struct Args {
    /// Topics, services and sync as a `nextage-ros` config file (JSON);
    /// default: the `sim` preset.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Steps per second when not in lockstep.
    #[arg(long, default_value_t = 20.0)]
    rate_hz: f64,
    /// This node's name.
    #[arg(long, default_value = "foldsim_cell")]
    name: String,
}

/// A request on the control channel.
#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
enum Request {
    Reset {
        world: Box<WorldConfig>,
        position: ShirtPosition,
    },
    Snapshot,
    Slip {
        slip: Slip,
    },
    Events,
    Render,
    /// Publish the state and frame again (a new subscriber's handshake).
    Publish,
    /// The `frame_id` of the last probe (a trajectory without points) on
    /// each command topic, by topic: a bridge's proof that its commands
    /// reach the cell.
    Probes,
}

struct Cell {
    world: World,
    /// The commanded targets by joint name, and which topics have spoken
    /// since the last step.
    targets: HashMap<String, f64>,
    heard: HashSet<String>,
    grippers: [f64; 2],
    /// The last probe's `frame_id` by command topic.
    probes: HashMap<String, String>,
}

const OTHERS: [(&str, usize); 3] = [("CHEST_JOINT0", 0), ("HEAD_JOINT0", 1), ("HEAD_JOINT1", 2)];

impl Cell {
    fn new(world: World) -> Cell {
        let grippers = *world.grippers();
        Cell {
            world,
            targets: HashMap::new(),
            heard: HashSet::new(),
            grippers,
            probes: HashMap::new(),
        }
    }

    /// Takes a command heard on `topic`: its last point's positions become
    /// targets (the gripper joints' go to the grippers). A trajectory
    /// without points is a probe: its `frame_id` is kept, and `false` says
    /// that nothing was commanded.
    fn take_command(
        &mut self,
        topic: &str,
        m: &trajectory_msgs::JointTrajectory,
        grippers: &[String],
    ) -> bool {
        let Some(point) = m.points.last() else {
            self.probes
                .insert(topic.to_string(), m.header.frame_id.clone());
            return false;
        };
        for (n, &q) in m.joint_names.iter().zip(&point.positions) {
            match grippers.iter().position(|g| g == n) {
                Some(side) => self.grippers[side] = q,
                None => {
                    self.targets.insert(n.clone(), q);
                }
            }
        }
        self.heard.insert(topic.to_string());
        true
    }

    /// One world step towards the targets.
    fn step(&mut self, joints: &[String]) {
        let q: Vec<f64> = joints
            .iter()
            .zip(self.world.joints())
            .map(|(n, &now)| self.targets.get(n).copied().unwrap_or(now))
            .collect();
        if let Err(e) = self.world.command(&q, &self.grippers) {
            eprintln!("sim_ros_node: command refused: {e}");
        }
        self.heard.clear();
    }

    fn joint_state(&self, joints: &[String]) -> sensor_msgs::JointState {
        let camera = self.world.config().camera;
        let mut name = joints.to_vec();
        let mut position = self.world.joints().to_vec();
        for (n, k) in OTHERS {
            name.push(n.to_string());
            position.push([0.0, camera.head_pan, camera.head_tilt][k]);
        }
        sensor_msgs::JointState {
            header: header(),
            name,
            position,
            velocity: Vec::new(),
            effort: Vec::new(),
        }
    }

    fn image(&mut self) -> sensor_msgs::Image {
        let frame = self.world.render();
        let (w, h) = (frame.width(), frame.height());
        sensor_msgs::Image {
            header: header(),
            height: h,
            width: w,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: w * 3,
            data: frame.into_data(),
        }
    }

    fn handle(&mut self, request: &str) -> Result<(String, bool)> {
        let r: Request = serde_json::from_str(request).context("a control request")?;
        Ok(match r {
            Request::Reset { world, position } => {
                *self = Cell::new(World::new(*world, &position)?);
                ("\"ok\"".into(), true)
            }
            Request::Snapshot => (serde_json::to_string(&self.world.snapshot())?, false),
            Request::Slip { slip } => {
                self.world.inject_slip(slip);
                ("\"ok\"".into(), false)
            }
            Request::Events => (serde_json::to_string(&self.world.take_events())?, false),
            Request::Render => (
                serde_json::to_string(&self.world.render().into_data())?,
                false,
            ),
            Request::Publish => ("\"ok\"".into(), true),
            Request::Probes => (serde_json::to_string(&self.probes)?, false),
        })
    }
}

fn header() -> std_msgs::Header {
    std_msgs::Header {
        seq: 0,
        stamp: nextage_ros::roslibrust::codegen::integral_types::Time::try_from(
            std::time::SystemTime::now(),
        )
        .unwrap_or_default(),
        frame_id: String::new(),
    }
}

fn main() -> Result<()> {
    let args = Args::parse();
    let config = match &args.config {
        Some(p) => RosConfig::load(p)?,
        None => RosConfig::sim(),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(serve(config, args))
}

/// The cell, shared by the subscribers, the services and the stepping loop.
type Shared = Arc<Mutex<Cell>>;

/// A request to publish the cell's state and frame (one per step or reset).
type PublishRequests = tokio::sync::mpsc::UnboundedSender<()>;

async fn serve(config: RosConfig, args: Args) -> Result<()> {
    let master = config.master();
    let node = NodeHandle::new(&master, &args.name)
        .await
        .map_err(|e| anyhow!("cannot reach the ROS master at {master}: {e}"))?;
    let world = World::new(WorldConfig::default(), &training_positions()[0])?;
    let cell: Shared = Arc::new(Mutex::new(Cell::new(world)));
    let joints = nextage_ros::arm_joints();
    let publish = spawn_publisher(&node, &config, &cell, &joints).await?;
    let lockstep = config.sync == Sync::Lockstep;
    subscribe_commands(&node, &config, &cell, &joints, &publish, lockstep).await?;
    let mut servers = serve_grippers(&node, &config, &cell).await?;
    if let Some(name) = &config.sim_control {
        servers.push(serve_control(&node, name, &cell, &publish).await?);
    }
    let _ = publish.send(());
    eprintln!(
        "sim_ros_node: serving the simulated cell on {master} ({})",
        if lockstep {
            "lockstep".to_string()
        } else {
            format!("{} Hz", args.rate_hz)
        }
    );
    println!("ready");
    if lockstep {
        tokio::signal::ctrl_c().await?;
    } else {
        step_at_rate(&cell, &joints, &publish, args.rate_hz).await;
    }
    drop(servers);
    Ok(())
}

/// Advertises the joint states and the camera, and spawns the one task
/// that publishes both, in order, on each request it is sent.
async fn spawn_publisher(
    node: &NodeHandle,
    config: &RosConfig,
    cell: &Shared,
    joints: &[String],
) -> Result<PublishRequests> {
    let states = node
        .advertise::<sensor_msgs::JointState>(&config.joint_states_topic, 10, false)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let images = node
        .advertise::<sensor_msgs::Image>(&config.camera.topic, 2, false)
        .await
        .map_err(|e| anyhow!("{e}"))?;
    let (publish, mut requests) = tokio::sync::mpsc::unbounded_channel::<()>();
    let (cell, joints) = (cell.clone(), joints.to_vec());
    tokio::spawn(async move {
        while requests.recv().await.is_some() {
            let (state, image) = {
                let mut c = cell.lock().expect("the cell's lock");
                (c.joint_state(&joints), c.image())
            };
            if let Err(e) = states.publish(&state).await {
                eprintln!("sim_ros_node: joint states: {e}");
            }
            if let Err(e) = images.publish(&image).await {
                eprintln!("sim_ros_node: image: {e}");
            }
        }
    });
    Ok(publish)
}

/// Subscribes every command topic (each group's, and the grippers' when
/// configured). In lockstep the cell steps once every topic has spoken.
async fn subscribe_commands(
    node: &NodeHandle,
    config: &RosConfig,
    cell: &Shared,
    joints: &[String],
    publish: &PublishRequests,
    lockstep: bool,
) -> Result<()> {
    let mut topics: Vec<String> = config.groups.iter().map(|g| g.topic.clone()).collect();
    if let Some(t) = &config.grippers.command_topic {
        topics.push(t.clone());
    }
    for topic in &topics {
        let mut sub = node
            .subscribe::<trajectory_msgs::JointTrajectory>(topic, 100)
            .await
            .map_err(|e| anyhow!("cannot subscribe {topic}: {e}"))?;
        let (cell, joints, topics, topic, publish, grippers) = (
            cell.clone(),
            joints.to_vec(),
            topics.clone(),
            topic.clone(),
            publish.clone(),
            config.grippers.command_joints.clone(),
        );
        tokio::spawn(async move {
            while let Some(m) = sub.next().await {
                let Ok(m) = m else { continue };
                let mut c = cell.lock().expect("the cell's lock");
                if c.take_command(&topic, &m, &grippers)
                    && lockstep
                    && topics.iter().all(|t| c.heard.contains(t))
                {
                    c.step(&joints);
                    let _ = publish.send(());
                }
            }
        });
    }
    Ok(())
}

/// Serves each gripper's open and close services.
async fn serve_grippers(
    node: &NodeHandle,
    config: &RosConfig,
    cell: &Shared,
) -> Result<Vec<ServiceServer>> {
    let mut servers = Vec::new();
    for side in 0..2 {
        for (close, name) in [
            (false, &config.grippers.open[side]),
            (true, &config.grippers.close[side]),
        ] {
            let cell = cell.clone();
            let server = node
                .advertise_service::<std_srvs::Empty, _>(name, move |_req| {
                    cell.lock().expect("the cell's lock").grippers[side] =
                        if close { 1.0 } else { 0.0 };
                    Ok(std_srvs::EmptyResponse {})
                })
                .await
                .map_err(|e| anyhow!("cannot serve {name}: {e}"))?;
            servers.push(server);
        }
    }
    Ok(servers)
}

/// Serves the simulator's control channel (`Request`s as JSON).
async fn serve_control(
    node: &NodeHandle,
    name: &str,
    cell: &Shared,
    publish: &PublishRequests,
) -> Result<ServiceServer> {
    let (cell, publish) = (cell.clone(), publish.clone());
    node.advertise_service::<motion_switching_msgs::Json, _>(name, move |req| {
        let mut c = cell.lock().expect("the cell's lock");
        let (response, publishes) = c.handle(&req.request)?;
        drop(c);
        if publishes {
            let _ = publish.send(());
        }
        Ok(motion_switching_msgs::JsonResponse { response })
    })
    .await
    .map_err(|e| anyhow!("cannot serve {name}: {e}"))
}

/// Steps the cell towards its latest targets at `rate_hz`, publishing
/// after each step, until Ctrl-C.
async fn step_at_rate(cell: &Shared, joints: &[String], publish: &PublishRequests, rate_hz: f64) {
    let mut tick = tokio::time::interval(std::time::Duration::from_secs_f64(1.0 / rate_hz));
    loop {
        tokio::select! {
            _ = tick.tick() => {
                cell.lock().expect("the cell's lock").step(joints);
                let _ = publish.send(());
            }
            _ = tokio::signal::ctrl_c() => break,
        }
    }
}
