//! The connection: one ROS node with its subscriptions, publishers and
//! service clients, and the robot and camera handles the controller takes.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use controller::{Camera, Command, CommandError, DeviceError, Image, Robot, RobotState};
use roslibrust::ros1::{NodeHandle, Publisher, ServiceClient};
use roslibrust::GraphProvider;
use serde::{Deserialize, Serialize};

use crate::config::{RosConfig, Sync};
use crate::error::{Error, Fault, Result};
use crate::msg::{motion_switching_msgs, sensor_msgs, std_msgs, std_srvs, trajectory_msgs};

/// A fault as the bridge logged it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultRecord {
    /// Seconds since the bridge connected.
    pub t_s: f64,
    /// The fault.
    #[serde(flatten)]
    pub fault: Fault,
    /// Whether the last safe command was published once more to hold the
    /// robot (false in a dry run or before any command).
    pub held: bool,
}

/// One received joint state, by name.
#[derive(Clone, Debug)]
struct JointSample {
    at: Instant,
    names: Vec<String>,
    by_name: HashMap<String, f64>,
}

#[derive(Default)]
struct Shared {
    joints: Option<JointSample>,
    joint_count: u64,
    image: Option<(Instant, std::result::Result<Image, Fault>)>,
    image_count: u64,
    /// Lockstep: the counts a read and a capture must exceed.
    joint_after: u64,
    image_after: u64,
    master_error: Option<String>,
}

impl Shared {
    /// Whether a joint state a read may take has come: in lockstep, one
    /// newer than the last command; otherwise any.
    fn joints_ready(&self, sync: Sync) -> bool {
        match sync {
            Sync::Lockstep => self.joint_count > self.joint_after,
            Sync::Latest => self.joints.is_some(),
        }
    }

    /// The same for a frame.
    fn image_ready(&self, sync: Sync) -> bool {
        match sync {
            Sync::Lockstep => self.image_count > self.image_after,
            Sync::Latest => self.image.is_some(),
        }
    }
}

struct Inner {
    config: RosConfig,
    origin: Instant,
    shared: Mutex<Shared>,
    arrived: Condvar,
    latched: Mutex<Option<Fault>>,
    faults: Mutex<Vec<FaultRecord>>,
    dry_log: Mutex<Vec<String>>,
    interrupted: AtomicBool,
    last_command: Mutex<Option<Command>>,
    grippers: Mutex<[f64; 2]>,
    closed: Mutex<[Option<bool>; 2]>,
    publishers: Vec<Publisher<trajectory_msgs::JointTrajectory>>,
    gripper_publisher: Option<Publisher<trajectory_msgs::JointTrajectory>>,
    gripper_clients: Mutex<HashMap<String, ServiceClient<std_srvs::Empty>>>,
    sim: Option<ServiceClient<motion_switching_msgs::Json>>,
    node: NodeHandle,
    tasks: Mutex<Vec<tokio::task::JoinHandle<()>>>,
    // Last, so that it is dropped after everything that lives on it.
    runtime: tokio::runtime::Runtime,
}

/// A connection to the robot over ROS 1. Cheap handles for the controller
/// come from [`Bridge::robot`] and [`Bridge::camera`]; they share it.
///
/// Every wait is bounded by the configuration; every failure on the wire
/// is a [`Fault`], logged ([`Bridge::faults`]) and latched: the last safe
/// command is published once more so that the robot holds, and everything
/// after fails with the same fault.
#[derive(Clone)]
pub struct Bridge {
    inner: Arc<Inner>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn ros(e: impl std::fmt::Display) -> Error {
    Error::Ros(e.to_string())
}

fn device(f: Fault) -> DeviceError {
    DeviceError::new(f.to_string())
}

impl Bridge {
    /// Connects to the master and sets up every topic and service of
    /// `config`; the gripper services are looked up on first use.
    ///
    /// # Errors
    /// [`Error::Config`] for a bad config, [`Error::Ros`] when the master
    /// cannot be reached or a topic cannot be set up.
    pub fn connect(config: RosConfig) -> Result<Bridge> {
        config.validate()?;
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .thread_name("nextage-ros")
            .build()
            .map_err(ros)?;
        let master = config.master();
        let name = config.node_name.clone();
        let node = runtime
            .block_on(async {
                tokio::time::timeout(
                    Duration::from_secs_f64(config.startup_timeout_s),
                    NodeHandle::new(&master, &name),
                )
                .await
            })
            .map_err(|_| Error::Ros(format!("no ROS master answered at {master}")))?
            .map_err(|e| Error::Ros(format!("cannot reach the ROS master at {master}: {e}")))?;
        let publishers = runtime.block_on(async {
            let mut v = Vec::new();
            for g in &config.groups {
                let p = node
                    .advertise::<trajectory_msgs::JointTrajectory>(&g.topic, 10, false)
                    .await
                    .map_err(|e| Error::Ros(format!("cannot advertise {}: {e}", g.topic)))?;
                v.push(p);
            }
            Ok::<_, Error>(v)
        })?;
        let gripper_publisher = match &config.grippers.command_topic {
            Some(t) => Some(
                runtime
                    .block_on(node.advertise::<trajectory_msgs::JointTrajectory>(t, 10, false))
                    .map_err(|e| Error::Ros(format!("cannot advertise {t}: {e}")))?,
            ),
            None => None,
        };
        let sim = match &config.sim_control {
            Some(s) => Some(
                runtime
                    .block_on(node.service_client::<motion_switching_msgs::Json>(s))
                    .map_err(|e| Error::Ros(format!("cannot reach the service {s}: {e}")))?,
            ),
            None => None,
        };
        let grippers = config.grippers.initial;
        let inner = Arc::new(Inner {
            origin: Instant::now(),
            shared: Mutex::new(Shared::default()),
            arrived: Condvar::new(),
            latched: Mutex::new(None),
            faults: Mutex::new(Vec::new()),
            dry_log: Mutex::new(Vec::new()),
            interrupted: AtomicBool::new(false),
            last_command: Mutex::new(None),
            grippers: Mutex::new(grippers),
            closed: Mutex::new([None, None]),
            publishers,
            gripper_publisher,
            gripper_clients: Mutex::new(HashMap::new()),
            sim,
            node,
            tasks: Mutex::new(Vec::new()),
            runtime,
            config,
        });
        Inner::start(&inner)?;
        Ok(Bridge { inner })
    }

    /// The settings.
    pub fn config(&self) -> &RosConfig {
        &self.inner.config
    }

    /// The robot role.
    pub fn robot(&self) -> RosRobot {
        RosRobot {
            inner: self.inner.clone(),
        }
    }

    /// The camera role.
    pub fn camera(&self) -> RosCamera {
        RosCamera {
            inner: self.inner.clone(),
            since: None,
        }
    }

    /// Waits until a joint state and a frame have arrived (a real robot
    /// publishes both all the time; `sim_ros_node` on reset).
    ///
    /// # Errors
    /// [`Fault::StaleJointStates`] or [`Fault::CameraTimeout`] after
    /// `startup_timeout_s`.
    pub fn wait_ready(&self) -> Result<()> {
        let limit = Duration::from_secs_f64(self.inner.config.startup_timeout_s);
        let s = self
            .inner
            .wait(limit, |s| s.joints.is_some() && s.image.is_some());
        let came = (s.joints.is_some(), s.image.is_some());
        drop(s);
        self.inner.check()?;
        Ok(self.inner.missing(came, limit)?)
    }

    /// In lockstep: waits until the state and the frame of the last command
    /// (or simulator call) have arrived, without taking them, so that the
    /// simulator has done everything asked of it. At once otherwise.
    ///
    /// # Errors
    /// [`Fault::StaleJointStates`] or [`Fault::CameraTimeout`] when they do
    /// not come within the limits, or the latched fault.
    pub fn settle(&self) -> Result<()> {
        let inner = &self.inner;
        inner.check()?;
        if inner.config.sync != Sync::Lockstep {
            return Ok(());
        }
        let limit = Duration::from_secs_f64(
            inner
                .config
                .stale_after_s
                .max(inner.config.camera.late_after_s),
        );
        let came = inner.wait_updated(limit);
        inner.check()?;
        Ok(inner.missing(came, limit)?)
    }

    /// Lockstep with a simulator: makes sure both subscriptions are
    /// connected before anything relies on them. A message published
    /// before a subscriber's connection is up is lost, so this asks the
    /// simulator (`request` on `sim_control`) to publish its state again,
    /// every 250 ms, until a joint state and a frame have arrived.
    ///
    /// # Errors
    /// [`Error::Ros`] after `startup_timeout_s`, or when a call fails.
    pub fn handshake(&self, request: &str) -> Result<()> {
        let start = Instant::now();
        let limit = Duration::from_secs_f64(self.inner.config.startup_timeout_s);
        loop {
            self.sim_call(request, true)?;
            if self.inner.wait_updated(Duration::from_millis(250)) == (true, true) {
                return Ok(());
            }
            if start.elapsed() > limit {
                return Err(Error::Ros(format!(
                    "no joint state and frame from the simulator within {} s",
                    limit.as_secs_f64()
                )));
            }
        }
    }

    /// Publishes a trajectory with each command topic's joint names, no
    /// points and `id` as its header's `frame_id`, on every arm topic and
    /// the gripper command topic (when configured), and returns those
    /// topics: a probe that a simulator records and otherwise ignores, to
    /// learn that its command subscriptions are connected. roslibrust drops
    /// a message published before a subscriber's connection is up and
    /// cannot tell when it is, so without this a run's first command could
    /// be lost. Controllers that follow `joint_trajectory_controller` read
    /// an empty trajectory as "stop where you are"; this is meant for
    /// simulators, not a moving robot. Nothing is published in a dry run
    /// (and no topic returned).
    ///
    /// # Errors
    /// The latched fault, or [`Fault::PublishFailed`].
    pub fn probe_commands(&self, id: &str) -> Result<Vec<String>> {
        let inner = &self.inner;
        inner.check()?;
        if inner.config.dry_run {
            return Ok(Vec::new());
        }
        let c = &inner.config;
        let arms = c.groups.iter().zip(&inner.publishers);
        let arms = arms.map(|(g, p)| (&g.topic, g.joints.as_slice(), p));
        let gripper = c
            .grippers
            .command_topic
            .as_ref()
            .zip(inner.gripper_publisher.as_ref());
        let gripper = gripper.map(|(t, p)| (t, c.grippers.command_joints.as_slice(), p));
        let mut topics = Vec::new();
        for (topic, joints, p) in arms.chain(gripper) {
            let mut msg = inner.trajectory(joints, &[]);
            msg.points.clear();
            msg.header.frame_id = id.to_string();
            inner
                .runtime
                .block_on(p.publish(&msg))
                .map_err(|e| Fault::PublishFailed {
                    topic: topic.clone(),
                    reason: e.to_string(),
                })?;
            topics.push(topic.clone());
        }
        Ok(topics)
    }

    /// Forgets the grippers' commanded state: they are reported as
    /// `grippers.initial` again, and the next command calls both services.
    /// For a robot whose hands were reset behind the bridge's back (a
    /// simulator's reset, a person opening them).
    pub fn forget_grippers(&self) {
        *lock(&self.inner.grippers) = self.inner.config.grippers.initial;
        *lock(&self.inner.closed) = [None, None];
    }

    /// Stops the bridge as Ctrl-C does: the robot holds its last safe
    /// command and every later call fails with [`Fault::Interrupted`].
    pub fn interrupt(&self) {
        self.inner.interrupted.store(true, Ordering::SeqCst);
        self.inner.arrived.notify_all();
    }

    /// Whether Ctrl-C (or [`Bridge::interrupt`]) stopped the bridge.
    pub fn interrupted(&self) -> bool {
        self.inner.interrupted.load(Ordering::SeqCst)
    }

    /// Every fault so far, in order.
    pub fn faults(&self) -> Vec<FaultRecord> {
        lock(&self.inner.faults).clone()
    }

    /// The fault that stopped the bridge, if one did.
    pub fn fault(&self) -> Option<Fault> {
        lock(&self.inner.latched).clone()
    }

    /// In a dry run: what would have been commanded, one line per command.
    pub fn dry_run_log(&self) -> Vec<String> {
        lock(&self.inner.dry_log).clone()
    }

    /// One call of the simulator's control service (`sim_control`), a JSON
    /// request and its JSON reply. With `publishes` (a reset: the simulator
    /// publishes the new state and frame), the next read and capture wait,
    /// in lockstep, for what it published.
    ///
    /// # Errors
    /// [`Error::Config`] when there is no such service, [`Error::Ros`] when
    /// the call fails.
    pub fn sim_call(&self, request: &str, publishes: bool) -> Result<String> {
        let client = self.inner.sim.as_ref().ok_or_else(|| Error::Config {
            what: "sim_control".into(),
            reason: "no simulator control service is configured".into(),
        })?;
        if publishes {
            self.inner.expect_update();
        }
        let req = motion_switching_msgs::JsonRequest {
            request: request.to_string(),
        };
        let reply = self
            .inner
            .runtime
            .block_on(async {
                tokio::time::timeout(
                    Duration::from_secs_f64(self.inner.config.startup_timeout_s),
                    client.call(&req),
                )
                .await
            })
            .map_err(|_| Error::Ros("the simulator's control service timed out".into()))?
            .map_err(|e| Error::Ros(format!("the simulator's control service: {e}")))?;
        Ok(reply.response)
    }
}

/// A task of the bridge's runtime.
type Task = tokio::task::JoinHandle<()>;

impl Inner {
    /// Subscribes the joint states and the camera, and starts the tasks
    /// that keep the latest of each, watch the master and catch Ctrl-C.
    fn start(inner: &Arc<Inner>) -> Result<()> {
        let joints = Inner::watch_joint_states(inner)?;
        let images = Inner::watch_images(inner)?;
        let master = Inner::watch_master(inner);
        let interrupt = Inner::watch_interrupt(inner);
        lock(&inner.tasks).extend([joints, images, master, interrupt]);
        Ok(())
    }

    /// Subscribes `topic` (queue `queue`), naming it in the error.
    fn subscribe<T: roslibrust::RosMessageType>(
        &self,
        topic: &str,
        queue: usize,
    ) -> Result<roslibrust::ros1::Subscriber<T>> {
        self.runtime
            .block_on(self.node.subscribe::<T>(topic, queue))
            .map_err(|e| Error::Ros(format!("cannot subscribe {topic}: {e}")))
    }

    /// Keeps the latest joint state message, by joint name.
    fn watch_joint_states(inner: &Arc<Inner>) -> Result<Task> {
        let mut joints =
            inner.subscribe::<sensor_msgs::JointState>(&inner.config.joint_states_topic, 10)?;
        let w = Arc::downgrade(inner);
        Ok(inner.runtime.spawn(async move {
            while let Some(m) = joints.next().await {
                let Some(inner) = w.upgrade() else { break };
                let Ok(m) = m else { continue };
                let by_name = m
                    .name
                    .iter()
                    .cloned()
                    .zip(m.position.iter().copied())
                    .collect();
                let mut s = lock(&inner.shared);
                s.joints = Some(JointSample {
                    at: Instant::now(),
                    names: m.name,
                    by_name,
                });
                s.joint_count += 1;
                drop(s);
                inner.arrived.notify_all();
            }
        }))
    }

    /// Keeps the latest camera frame, converted (or the fault that kept
    /// it from converting).
    fn watch_images(inner: &Arc<Inner>) -> Result<Task> {
        let mut images = inner.subscribe::<sensor_msgs::Image>(&inner.config.camera.topic, 2)?;
        let w = Arc::downgrade(inner);
        Ok(inner.runtime.spawn(async move {
            while let Some(m) = images.next().await {
                let Some(inner) = w.upgrade() else { break };
                let frame = match m {
                    Ok(m) => crate::image::convert(
                        &inner.config.camera,
                        &m.encoding,
                        m.width,
                        m.height,
                        m.step,
                        &m.data,
                    ),
                    Err(e) => Err(Fault::BadImage(format!("cannot decode the message: {e}"))),
                };
                let mut s = lock(&inner.shared);
                s.image = Some((Instant::now(), frame));
                s.image_count += 1;
                drop(s);
                inner.arrived.notify_all();
            }
        }))
    }

    /// Asks the master for its topics every `master_check_s`, keeping the
    /// error when it does not answer in that time.
    fn watch_master(inner: &Arc<Inner>) -> Task {
        let w = Arc::downgrade(inner);
        let every = Duration::from_secs_f64(inner.config.master_check_s);
        inner.runtime.spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                let Some(inner) = w.upgrade() else { break };
                let node = inner.node.clone();
                drop(inner);
                let r = tokio::time::timeout(every, node.list_topics()).await;
                let Some(inner) = w.upgrade() else { break };
                let error = match r {
                    Ok(Ok(_)) => None,
                    Ok(Err(e)) => Some(e.to_string()),
                    Err(_) => Some(format!("no answer within {} s", every.as_secs_f64())),
                };
                if let Some(e) = error {
                    lock(&inner.shared).master_error = Some(e);
                    inner.arrived.notify_all();
                }
            }
        })
    }

    /// Marks the bridge interrupted on Ctrl-C.
    fn watch_interrupt(inner: &Arc<Inner>) -> Task {
        let w = Arc::downgrade(inner);
        inner.runtime.spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                if let Some(inner) = w.upgrade() {
                    inner.interrupted.store(true, Ordering::SeqCst);
                    inner.arrived.notify_all();
                }
            }
        })
    }

    fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }

    /// Waits up to `limit` until `ready` holds, the master is lost or
    /// Ctrl-C comes; the shared state then.
    fn wait(&self, limit: Duration, ready: impl Fn(&Shared) -> bool) -> MutexGuard<'_, Shared> {
        let s = lock(&self.shared);
        self.arrived
            .wait_timeout_while(s, limit, |s| {
                !ready(s) && s.master_error.is_none() && !self.interrupted.load(Ordering::SeqCst)
            })
            .unwrap_or_else(|p| p.into_inner())
            .0
    }

    /// Waits up to `limit` for a joint state and a frame newer than the
    /// lockstep marks; whether each came.
    fn wait_updated(&self, limit: Duration) -> (bool, bool) {
        let lockstep = Sync::Lockstep;
        let s = self.wait(limit, |s| {
            s.joints_ready(lockstep) && s.image_ready(lockstep)
        });
        (s.joints_ready(lockstep), s.image_ready(lockstep))
    }

    /// The fault for a joint state or frame that did not come (`came`:
    /// whether each did) within `limit`.
    fn missing(&self, came: (bool, bool), limit: Duration) -> std::result::Result<(), Fault> {
        match came {
            (false, _) => Err(self.fault(Fault::StaleJointStates {
                age_ms: u64::MAX,
                limit_ms: limit.as_millis() as u64,
            })),
            (true, false) => Err(self.fault(Fault::CameraTimeout {
                topic: self.config.camera.topic.clone(),
                waited_ms: limit.as_millis() as u64,
            })),
            (true, true) => Ok(()),
        }
    }

    /// Lockstep: the next read and capture must see newer messages.
    fn expect_update(&self) {
        if self.config.sync == Sync::Lockstep {
            let mut s = lock(&self.shared);
            s.joint_after = s.joint_count;
            s.image_after = s.image_count;
        }
    }

    /// Latches `fault` (the first one stays), holds the robot, logs it.
    fn fault(&self, fault: Fault) -> Fault {
        let mut latched = lock(&self.latched);
        if let Some(f) = latched.as_ref() {
            return f.clone();
        }
        *latched = Some(fault.clone());
        drop(latched);
        let held = match lock(&self.last_command).clone() {
            Some(c) if !self.config.dry_run && !matches!(fault, Fault::MasterLost { .. }) => {
                self.publish(&c).is_ok()
            }
            _ => false,
        };
        lock(&self.faults).push(FaultRecord {
            t_s: self.now_s(),
            fault: fault.clone(),
            held,
        });
        fault
    }

    /// The latched fault, or a new one from Ctrl-C or the master check.
    fn check(&self) -> std::result::Result<(), Fault> {
        if let Some(f) = lock(&self.latched).clone() {
            return Err(f);
        }
        if self.interrupted.load(Ordering::SeqCst) {
            return Err(self.fault(Fault::Interrupted));
        }
        let master = lock(&self.shared).master_error.clone();
        if let Some(reason) = master {
            return Err(self.fault(Fault::MasterLost {
                uri: self.config.master(),
                reason,
            }));
        }
        Ok(())
    }

    fn read(&self) -> std::result::Result<RobotState, Fault> {
        self.check()?;
        let limit = Duration::from_secs_f64(self.config.stale_after_s);
        let sync = self.config.sync;
        let s = self.wait(limit, |s| s.joints_ready(sync));
        let fresh = s.joints_ready(sync);
        let sample = s.joints.clone();
        drop(s);
        self.check()?;
        let age = sample.as_ref().map(|j| j.at.elapsed());
        if !fresh || age.is_none_or(|a| a > limit) {
            return Err(self.fault(Fault::StaleJointStates {
                age_ms: age.map_or(u64::MAX, |a| a.as_millis() as u64),
                limit_ms: limit.as_millis() as u64,
            }));
        }
        let sample = sample.expect("checked");
        let mut joints = Vec::with_capacity(12);
        for g in &self.config.groups {
            for j in &g.joints {
                match sample.by_name.get(j) {
                    Some(&q) if q.is_finite() => joints.push(q),
                    _ => {
                        return Err(self.fault(Fault::MissingJoint {
                            joint: j.clone(),
                            present: sample.names.clone(),
                        }))
                    }
                }
            }
        }
        Ok(RobotState {
            joints,
            grippers: lock(&self.grippers).to_vec(),
        })
    }

    /// The frame for this step; `since` is when the camera last gave one
    /// (for the timeout).
    fn capture(&self, since: &mut Option<Instant>) -> std::result::Result<Option<Image>, Fault> {
        self.check()?;
        let cam = &self.config.camera;
        let late = Duration::from_secs_f64(cam.late_after_s);
        let sync = self.config.sync;
        let s = self.wait(late, |s| s.image_ready(sync));
        let fresh = s.image_ready(sync)
            && (sync == Sync::Lockstep
                || s.image.as_ref().is_some_and(|(at, _)| at.elapsed() <= late));
        let frame = s.image.as_ref().filter(|_| fresh).map(|(_, f)| f.clone());
        drop(s);
        self.check()?;
        match frame {
            Some(Ok(image)) => {
                *since = Some(Instant::now());
                Ok(Some(image))
            }
            Some(Err(f)) => Err(self.fault(f)),
            None => {
                let waited = since.get_or_insert_with(Instant::now).elapsed();
                if waited > Duration::from_secs_f64(cam.timeout_s) {
                    return Err(self.fault(Fault::CameraTimeout {
                        topic: cam.topic.clone(),
                        waited_ms: waited.as_millis() as u64,
                    }));
                }
                Ok(None)
            }
        }
    }

    fn trajectory(&self, joints: &[String], positions: &[f64]) -> trajectory_msgs::JointTrajectory {
        let stamp =
            roslibrust::codegen::integral_types::Time::try_from(std::time::SystemTime::now())
                .unwrap_or_default();
        let secs = self.config.command_duration_s;
        trajectory_msgs::JointTrajectory {
            header: std_msgs::Header {
                seq: 0,
                stamp,
                frame_id: String::new(),
            },
            joint_names: joints.to_vec(),
            points: vec![trajectory_msgs::JointTrajectoryPoint {
                positions: positions.to_vec(),
                velocities: Vec::new(),
                accelerations: Vec::new(),
                effort: Vec::new(),
                time_from_start: roslibrust::codegen::integral_types::Duration {
                    sec: secs.trunc() as i32,
                    nsec: (secs.fract() * 1e9).round() as i32,
                },
            }],
        }
    }

    /// Publishes `c`: the gripper openings first (when configured), then
    /// each group's joints.
    fn publish(&self, c: &Command) -> std::result::Result<(), Fault> {
        let failed = |topic: &str, e: &dyn std::fmt::Display| Fault::PublishFailed {
            topic: topic.to_string(),
            reason: e.to_string(),
        };
        if let (Some(p), Some(t)) = (&self.gripper_publisher, &self.config.grippers.command_topic) {
            let msg = self.trajectory(&self.config.grippers.command_joints, &c.grippers);
            self.runtime
                .block_on(p.publish(&msg))
                .map_err(|e| failed(t, &e))?;
        }
        let mut k = 0;
        for (g, p) in self.config.groups.iter().zip(&self.publishers) {
            let n = g.joints.len();
            let msg = self.trajectory(&g.joints, &c.joints[k..k + n]);
            k += n;
            self.runtime
                .block_on(p.publish(&msg))
                .map_err(|e| failed(&g.topic, &e))?;
        }
        Ok(())
    }

    fn gripper(&self, side: usize, close: bool) -> std::result::Result<(), Fault> {
        let g = &self.config.grippers;
        let name = if close { &g.close[side] } else { &g.open[side] }.clone();
        let timeout = Duration::from_secs_f64(g.timeout_s);
        let mut clients = lock(&self.gripper_clients);
        let r = self.runtime.block_on(async {
            tokio::time::timeout(timeout, async {
                if !clients.contains_key(&name) {
                    let c = self
                        .node
                        .service_client::<std_srvs::Empty>(&name)
                        .await
                        .map_err(|e| e.to_string())?;
                    clients.insert(name.clone(), c);
                }
                clients[&name]
                    .call(&std_srvs::EmptyRequest {})
                    .await
                    .map_err(|e| e.to_string())
            })
            .await
        });
        match r {
            Ok(Ok(_)) => Ok(()),
            Ok(Err(reason)) => Err(Fault::GripperService {
                service: name,
                reason,
            }),
            Err(_) => Err(Fault::GripperService {
                service: name,
                reason: format!("no reply within {} s", timeout.as_secs_f64()),
            }),
        }
    }

    fn command(&self, c: &Command) -> std::result::Result<(), Fault> {
        self.check()?;
        let n = self
            .config
            .groups
            .iter()
            .map(|g| g.joints.len())
            .sum::<usize>();
        if c.joints.len() != n || c.grippers.len() != 2 {
            return Err(self.fault(Fault::PublishFailed {
                topic: "(all)".into(),
                reason: format!(
                    "a command of {} joints and {} grippers; the config has {n} and 2",
                    c.joints.len(),
                    c.grippers.len()
                ),
            }));
        }
        let bad = c
            .joints
            .iter()
            .enumerate()
            .map(|(i, v)| ("joint", i, v))
            .chain(
                c.grippers
                    .iter()
                    .enumerate()
                    .map(|(i, v)| ("gripper", i, v)),
            )
            .find(|(_, _, v)| !v.is_finite());
        if let Some((what, index, v)) = bad {
            return Err(self.fault(Fault::NonFiniteCommand {
                what: what.into(),
                index,
                value: v.to_string(),
            }));
        }
        let threshold = self.config.grippers.close_threshold;
        let want = [c.grippers[0] >= threshold, c.grippers[1] >= threshold];
        if self.config.dry_run {
            lock(&self.dry_log).push(format!(
                "t={:.3}s joints {:?} grippers {:?}",
                self.now_s(),
                c.joints,
                want.map(|w| if w { "closed" } else { "open" })
            ));
        } else {
            for (side, &w) in want.iter().enumerate() {
                if lock(&self.closed)[side] != Some(w) {
                    self.gripper(side, w).map_err(|f| self.fault(f))?;
                    lock(&self.closed)[side] = Some(w);
                }
            }
            self.expect_update();
            self.publish(c).map_err(|f| self.fault(f))?;
        }
        // Reported back as the opening the hand takes: within [0, 1].
        *lock(&self.grippers) = [c.grippers[0].clamp(0.0, 1.0), c.grippers[1].clamp(0.0, 1.0)];
        *lock(&self.last_command) = Some(c.clone());
        Ok(())
    }
}

impl Drop for Inner {
    fn drop(&mut self) {
        // A publish only queues the message for the connection's task; the
        // runtime goes with the bridge, so give those tasks a moment to put
        // the last command (a fault's hold, above all) on the wire.
        if !self.config.dry_run && lock(&self.last_command).is_some() {
            std::thread::sleep(Duration::from_millis(100));
        }
        for t in lock(&self.tasks).drain(..) {
            t.abort();
        }
    }
}

/// The robot role over ROS: joints from `/joint_states` (by name), commands
/// to the groups' `JointTrajectory` topics, grippers through their
/// services.
#[derive(Clone)]
pub struct RosRobot {
    inner: Arc<Inner>,
}

impl Robot for RosRobot {
    fn read(&mut self) -> std::result::Result<RobotState, DeviceError> {
        self.inner.read().map_err(device)
    }

    fn command(&mut self, command: &Command) -> std::result::Result<(), CommandError> {
        self.inner
            .command(command)
            .map_err(|f| CommandError::Failed(f.to_string()))
    }
}

/// The camera role over ROS: the configured image topic, checked, cropped
/// and resized to the CAE's input.
pub struct RosCamera {
    inner: Arc<Inner>,
    since: Option<Instant>,
}

impl Camera for RosCamera {
    fn capture(&mut self) -> std::result::Result<Option<Image>, DeviceError> {
        self.inner.capture(&mut self.since).map_err(device)
    }
}
