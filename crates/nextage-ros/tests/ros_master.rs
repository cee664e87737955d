//! The bridge against a real ROS master and a peer written with the
//! reference client (rospy, `tests/peer.py`), fault cases included.
//!
//! Needs a master at `ROS_MASTER_URI` (`.ci/run` starts `roscore`) and
//! Debian's rospy. Without them every test here prints why it is skipped
//! and passes, so `cargo test` works on a machine without ROS; with
//! `MOTION_SWITCHING_REQUIRE_ROS=1` (as `.ci/run` sets it) a missing master
//! or rospy fails them instead.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command as Process, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use controller::{Camera, Command, Robot};
use nextage_ros::{Bridge, RosConfig, Sync};

/// The tests share the master's topic names: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn master_uri() -> String {
    std::env::var("ROS_MASTER_URI").unwrap_or_else(|_| "http://127.0.0.1:11311".into())
}

fn reachable(uri: &str) -> bool {
    let hostport = uri
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_string();
    use std::net::ToSocketAddrs;
    hostport
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .is_some_and(|a| {
            std::net::TcpStream::connect_timeout(&a, Duration::from_millis(500)).is_ok()
        })
}

/// Whether the tests can run; prints why not (or panics when required).
fn ros_available(test: &str) -> bool {
    let required = std::env::var("MOTION_SWITCHING_REQUIRE_ROS").is_ok_and(|v| v == "1");
    let uri = master_uri();
    let why = if !reachable(&uri) {
        Some(format!("no ROS master answers at {uri}"))
    } else if !Path::new("/usr/bin/python3").exists()
        || !Process::new("/usr/bin/python3")
            .args([
                "-c",
                "import rospy, sensor_msgs.msg, trajectory_msgs.msg, std_srvs.srv",
            ])
            .status()
            .is_ok_and(|s| s.success())
    {
        Some("Debian's rospy and message packages are not installed".into())
    } else {
        None
    };
    match why {
        None => true,
        Some(w) if required => panic!("{test}: MOTION_SWITCHING_REQUIRE_ROS=1 but {w}"),
        Some(w) => {
            eprintln!("skipped {test}: {w} (start roscore to run it)");
            false
        }
    }
}

/// The test's turn on the master (one at a time), or `None` (and why,
/// printed) when ROS is not available.
fn serial(test: &str) -> Option<std::sync::MutexGuard<'static, ()>> {
    let turn = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    ros_available(test).then_some(turn)
}

/// A bridge with `config`, once a joint state and a frame have come.
fn ready(config: RosConfig) -> Bridge {
    let bridge = Bridge::connect(config).unwrap();
    bridge.wait_ready().unwrap();
    bridge
}

struct Peer {
    child: Child,
    /// The peer's lines after `ready`, read by a thread of their own so
    /// that a wait can end on a deadline.
    lines: std::sync::mpsc::Receiver<String>,
    /// The commands the peer has reported: topic and first joint value.
    reports: Vec<(String, Option<f64>)>,
    out: PathBuf,
    _dir: tempfile::TempDir,
}

/// How long a test waits for a line of the peer's before it fails.
const PEER_LINE_TIMEOUT: Duration = Duration::from_secs(30);

impl Peer {
    fn start(args: &[&str]) -> Peer {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("peer.json");
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/peer.py");
        let mut child = Process::new("/usr/bin/python3")
            .arg(script)
            .arg("--out")
            .arg(&out)
            .args(args)
            .env("ROS_MASTER_URI", master_uri())
            .env("ROS_IP", "127.0.0.1")
            .env("ROS_HOME", dir.path())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the rospy peer");
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "ready", "the peer did not start");
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in stdout.lines() {
                let Ok(line) = line else { return };
                if tx.send(line.trim().to_string()).is_err() {
                    return;
                }
            }
        });
        Peer {
            child,
            lines,
            reports: Vec::new(),
            out,
            _dir: dir,
        }
    }

    /// Waits until the peer's command subscriptions are connected to the
    /// bridge: a command published before then is lost, and the tests
    /// count commands.
    fn connected(&mut self) {
        assert!(
            self.wait_for(PEER_LINE_TIMEOUT, |l| l == "connected"),
            "the peer never connected"
        );
    }

    /// Waits until the peer has reported `n` copies of a command whose
    /// first joint is `q0` on `topic`: a message published just before the
    /// peer is stopped may otherwise still be in flight, on a loaded
    /// machine.
    fn received(&mut self, topic: &str, q0: f64, n: usize) {
        while self.copies(topic, q0) < n {
            let got = self.wait_for(PEER_LINE_TIMEOUT, |_| false);
            assert!(
                got,
                "the peer had {} of {n} commands {q0} on {topic}",
                self.copies(topic, q0)
            );
        }
    }

    /// Reads the peer's lines (counting its command reports) until one
    /// `done` accepts, or a command report comes (then true as well, so
    /// that a caller can look at the counts), or `limit` passes without a
    /// line (false); panics when the peer ends first.
    fn wait_for(&mut self, limit: Duration, done: impl Fn(&str) -> bool) -> bool {
        let deadline = Instant::now() + limit;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let line = match self.lines.recv_timeout(left) {
                Ok(l) => l,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => return false,
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    panic!("the peer ended (after {} commands)", self.reports.len())
                }
            };
            if let Some(rest) = line.strip_prefix("commands ") {
                let mut words = rest.split(' ').skip(1);
                let topic = words.next().unwrap_or_default().to_string();
                let q0 = words.next().and_then(|q| q.parse::<f64>().ok());
                self.reports.push((topic, q0));
                return true;
            }
            if done(&line) {
                return true;
            }
        }
    }

    /// Commands the peer has reported on `topic` whose first joint is `q0`.
    fn copies(&self, topic: &str, q0: f64) -> usize {
        let same = |q: &Option<f64>| q.is_some_and(|q| (q - q0).abs() < 1e-9);
        self.reports
            .iter()
            .filter(|(t, q)| t == topic && same(q))
            .count()
    }

    /// Stops the peer and returns what it received.
    fn finish(mut self) -> serde_json::Value {
        let _ = Process::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
        let text = std::fs::read_to_string(&self.out).expect("the peer's record");
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The two arm topics of [`config`].
const ARM_TOPICS: [&str; 2] = ["/rarm_controller/command", "/larm_controller/command"];

/// The first joint of each arm group in a command, in [`ARM_TOPICS`]'
/// order: what the peer reports of it.
fn first_joints(c: &Command) -> [f64; 2] {
    [c.joints[0], c.joints[6]]
}

/// Commands `c` until the peer has reported it on both arm topics.
/// roslibrust (0.26) starts sending to a subscriber a moment after the
/// subscriber sees the connection (it writes its header, then joins the
/// new connection to the topic's queue), and what is published in between
/// is dropped, or, as seen in CI, arrives a second late; a real robot is
/// commanded every control period and shrugs it off. So a test sends
/// this first command until it is through, and then tells its own
/// commands from it by their joints, not by counting.
fn deliver(peer: &mut Peer, robot: &mut impl Robot, c: &Command) {
    let seen = |peer: &Peer| {
        ARM_TOPICS
            .iter()
            .zip(first_joints(c))
            .all(|(t, q)| peer.copies(t, q) > 0)
    };
    for attempt in 0..30 {
        if attempt > 0 {
            eprintln!("deliver: not on both arm topics within 1 s; sending again");
        }
        robot.command(c).unwrap();
        let deadline = Instant::now() + Duration::from_secs(1);
        while !seen(peer) {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || !peer.wait_for(left, |_| false) {
                break;
            }
        }
        if seen(peer) {
            return;
        }
    }
    panic!("the peer never received a command on both arm topics");
}

/// `c` with both arms' first joints moved by `by`: a command the peer's
/// reports tell apart from `c`.
fn moved(c: &Command, by: f64) -> Command {
    let mut m = c.clone();
    m.joints[0] += by;
    m.joints[6] += by;
    m
}

/// The real robot's settings (newest state, stale limits) on the peer's
/// topics, with short limits so that faults show quickly.
fn config() -> RosConfig {
    let mut c = RosConfig::sim();
    c.sync = Sync::Latest;
    c.sim_control = None;
    c.master_uri = Some(master_uri());
    c.node_name = format!("bridge_test_{}", std::process::id());
    c.stale_after_s = 0.5;
    c.camera.late_after_s = 0.3;
    c.camera.timeout_s = 1.0;
    c.master_check_s = 0.3;
    c.startup_timeout_s = 5.0;
    c
}

fn peer_pose() -> Vec<f64> {
    (0..12)
        .map(|i| {
            if i < 6 {
                0.1 * i as f64
            } else {
                -0.1 * (i - 6) as f64
            }
        })
        .collect()
}

fn close(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
}

/// Reads until the joints are `want` (or 3 s pass); returns the time it took.
fn read_until(robot: &mut impl Robot, want: &[f64]) -> Duration {
    let t = Instant::now();
    loop {
        let s = robot.read().unwrap();
        if close(&s.joints, want) {
            return t.elapsed();
        }
        assert!(
            t.elapsed() < Duration::from_secs(3),
            "never saw {want:?}, last {:?}",
            s.joints
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn reads_by_name_takes_frames_and_commands_arms_and_grippers() {
    let Some(_serial) = serial("reads_by_name_takes_frames_and_commands_arms_and_grippers") else {
        return;
    };
    let mut peer = Peer::start(&[]);
    let bridge = ready(config());
    peer.connected();
    let (mut robot, mut camera) = (bridge.robot(), bridge.camera());
    // The peer shuffles the names in every message.
    let s = robot.read().unwrap();
    assert!(close(&s.joints, &peer_pose()), "{:?}", s.joints);
    assert_eq!(s.grippers, vec![0.0, 0.0]);
    let frame = camera.capture().unwrap().expect("a frame");
    assert_eq!((frame.width, frame.height), (112, 112));
    assert_eq!(&frame.data[..6], &[0, 0, 0, 7, 7, 7]);
    let mut target = peer_pose();
    target[0] = 0.25;
    target[11] = -0.75;
    let command = Command {
        joints: target.clone(),
        grippers: vec![1.0, 0.2],
    };
    deliver(&mut peer, &mut robot, &command);
    let rt = read_until(&mut robot, &target);
    eprintln!(
        "round trip (command -> state) {:.2} ms",
        rt.as_secs_f64() * 1e3
    );
    assert_eq!(robot.read().unwrap().grippers, vec![1.0, 0.2]);
    drop(bridge);
    let got = peer.finish();
    let cmds = got["commands"].as_array().unwrap();
    let rarm = cmds
        .iter()
        .find(|c| c["topic"] == "/rarm_controller/command")
        .expect("a right-arm command");
    let names: Vec<String> = (0..6).map(|k| format!("RARM_JOINT{k}")).collect();
    assert_eq!(rarm["joint_names"], serde_json::json!(names));
    assert_eq!(rarm["points"][0]["positions"][0], 0.25);
    assert!((rarm["points"][0]["time_from_start"].as_f64().unwrap() - 0.15).abs() < 1e-9);
    let larm = cmds
        .iter()
        .find(|c| c["topic"] == "/larm_controller/command")
        .expect("a left-arm command");
    assert_eq!(larm["points"][0]["positions"][5], -0.75);
    assert_eq!(got["grippers"], serde_json::json!(["close_r", "open_l"]));
}

#[test]
fn stale_joint_states_are_a_fault_and_the_robot_holds() {
    let Some(_serial) = serial("stale_joint_states_are_a_fault_and_the_robot_holds") else {
        return;
    };
    let mut peer = Peer::start(&["--stop-states-after", "1.0"]);
    let bridge = ready(config());
    peer.connected();
    let mut robot = bridge.robot();
    let s = robot.read().unwrap();
    let hold = Command {
        joints: s.joints.clone(),
        grippers: vec![0.0, 0.0],
    };
    // Through once the connection is up; then the command to hold.
    deliver(&mut peer, &mut robot, &hold);
    let hold = moved(&hold, 0.01);
    robot.command(&hold).unwrap();
    std::thread::sleep(Duration::from_millis(1700));
    let e = robot.read().unwrap_err().to_string();
    assert!(e.starts_with("stale_joint_states"), "{e}");
    // Latched: commands fail with the same fault.
    let e = robot.command(&hold).unwrap_err().to_string();
    assert!(e.contains("stale_joint_states"), "{e}");
    let faults = bridge.faults();
    assert_eq!(faults.len(), 1);
    assert!(faults[0].held, "the last safe command was published again");
    // Both arms: the command and its hold, delivered while the bridge lives.
    for (t, q) in ARM_TOPICS.iter().zip(first_joints(&hold)) {
        peer.received(t, q, 2);
    }
    drop(bridge);
    let got = peer.finish();
    let rarm: Vec<_> = got["commands"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["topic"] == "/rarm_controller/command")
        .collect();
    let last = rarm.last().expect("right-arm commands");
    let held: Vec<_> = rarm
        .iter()
        .filter(|c| c["points"] == last["points"])
        .collect();
    assert_eq!(held.len(), 2, "the command, its hold, nothing after");
    assert_eq!(last["points"][0]["positions"][0], hold.joints[0]);
}

#[test]
fn a_joint_missing_from_the_joint_states_is_named() {
    let Some(_serial) = serial("a_joint_missing_from_the_joint_states_is_named") else {
        return;
    };
    let _peer = Peer::start(&["--omit", "LARM_JOINT3"]);
    let bridge = ready(config());
    let e = bridge.robot().read().unwrap_err().to_string();
    assert!(e.starts_with("missing_joint: 'LARM_JOINT3'"), "{e}");
    assert_eq!(bridge.fault().unwrap().name(), "missing_joint");
}

#[test]
fn images_of_the_wrong_encoding_or_size_are_faults() {
    let Some(_serial) = serial("images_of_the_wrong_encoding_or_size_are_faults") else {
        return;
    };
    for (args, says) in [
        (["--encoding", "bgr8"], "encoding 'bgr8', expected 'rgb8'"),
        (
            ["--size", "120x112"],
            "120 x 112 pixels, expected 112 x 112",
        ),
    ] {
        let _peer = Peer::start(&args);
        let bridge = ready(config());
        let e = bridge.camera().capture().unwrap_err().to_string();
        assert!(e.starts_with("bad_image") && e.contains(says), "{e}");
    }
}

#[test]
fn a_missing_camera_is_late_first_then_a_fault() {
    let Some(_serial) = serial("a_missing_camera_is_late_first_then_a_fault") else {
        return;
    };
    let _peer = Peer::start(&["--no-images"]);
    let bridge = Bridge::connect(config()).unwrap();
    let e = bridge.wait_ready().unwrap_err().to_string();
    assert!(e.starts_with("camera_timeout"), "{e}");
    // A fresh bridge: late (no frame for the step) before the fault.
    let bridge = Bridge::connect(config()).unwrap();
    let mut camera = bridge.camera();
    assert!(
        camera.capture().unwrap().is_none(),
        "late: reuse the last frame"
    );
    let t = Instant::now();
    let e = loop {
        match camera.capture() {
            Ok(None) => assert!(t.elapsed() < Duration::from_secs(5)),
            Ok(Some(_)) => panic!("the peer sends no frames"),
            Err(e) => break e.to_string(),
        }
    };
    assert!(e.starts_with("camera_timeout"), "{e}");
}

#[test]
fn a_nan_command_is_refused_and_the_last_safe_one_held() {
    let Some(_serial) = serial("a_nan_command_is_refused_and_the_last_safe_one_held") else {
        return;
    };
    let mut peer = Peer::start(&[]);
    let bridge = ready(config());
    peer.connected();
    let mut robot = bridge.robot();
    let good = Command {
        joints: peer_pose(),
        grippers: vec![0.0, 0.0],
    };
    // Through once the connection is up; then the good command.
    deliver(&mut peer, &mut robot, &good);
    let good = moved(&good, 0.01);
    robot.command(&good).unwrap();
    let mut bad = good.clone();
    bad.joints[4] = f64::NAN;
    let e = robot.command(&bad).unwrap_err().to_string();
    assert!(e.contains("non_finite_command: joint 4 is NaN"), "{e}");
    assert!(bridge.faults()[0].held);
    for (t, q) in ARM_TOPICS.iter().zip(first_joints(&good)) {
        peer.received(t, q, 2);
    }
    drop(bridge);
    let got = peer.finish();
    let cmds = got["commands"].as_array().unwrap();
    let first = |c: &serde_json::Value| c["points"][0]["positions"][0].as_f64();
    let goods = cmds
        .iter()
        .filter(|c| first(c) == Some(good.joints[0]) || first(c) == Some(good.joints[6]))
        .count();
    assert_eq!(goods, 4, "two groups, the good command and its hold");
    for c in cmds {
        for q in c["points"][0]["positions"].as_array().unwrap() {
            assert!(q.as_f64().is_some_and(f64::is_finite), "{c}");
        }
    }
}

#[test]
fn a_dry_run_publishes_nothing_and_logs_what_it_would_command() {
    let Some(_serial) = serial("a_dry_run_publishes_nothing_and_logs_what_it_would_command") else {
        return;
    };
    let peer = Peer::start(&[]);
    let mut c = config();
    c.dry_run = true;
    let bridge = ready(c);
    let mut robot = bridge.robot();
    for k in 0..3 {
        let mut j = peer_pose();
        j[0] += 0.01 * k as f64;
        robot
            .command(&Command {
                joints: j,
                grippers: vec![1.0, 1.0],
            })
            .unwrap();
    }
    let log = bridge.dry_run_log();
    assert_eq!(log.len(), 3);
    assert!(log[0].contains("closed"), "{}", log[0]);
    drop(bridge);
    let got = peer.finish();
    assert_eq!(got["commands"], serde_json::json!([]));
    assert_eq!(got["grippers"], serde_json::json!([]));
}

#[test]
fn the_master_going_away_is_a_fault() {
    let Some(_serial) = serial("the_master_going_away_is_a_fault") else {
        return;
    };
    // A master of our own, to stop.
    let port = 11411 + (std::process::id() % 400) as u16;
    let dir = tempfile::tempdir().unwrap();
    let mut master = Process::new("rosmaster")
        .args(["--core", "-p", &port.to_string()])
        .env("ROS_HOME", dir.path())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start rosmaster");
    let uri = format!("http://127.0.0.1:{port}");
    let t = Instant::now();
    while !reachable(&uri) {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "rosmaster did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut c = config();
    c.master_uri = Some(uri);
    let bridge = Bridge::connect(c).unwrap();
    let _ = Process::new("kill")
        .args(["-TERM", &master.id().to_string()])
        .status();
    let _ = master.wait();
    let t = Instant::now();
    let e = loop {
        match bridge.robot().read() {
            Err(e) if e.to_string().starts_with("master_lost") => break e.to_string(),
            _ => assert!(
                t.elapsed() < Duration::from_secs(10),
                "the lost master was not noticed"
            ),
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(e.contains("does not answer"), "{e}");
}

#[test]
fn ctrl_c_stops_the_hold_loop_cleanly_and_holds() {
    let Some(_serial) = serial("ctrl_c_stops_the_hold_loop_cleanly_and_holds") else {
        return;
    };
    let peer = Peer::start(&[]);
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("ros.json");
    let mut c = config();
    c.node_name = format!("check_{}", std::process::id());
    c.save(&cfg).unwrap();
    let mut check = Process::new(env!("CARGO_BIN_EXE_nextage_ros_check"))
        .arg("--config")
        .arg(&cfg)
        .args(["--period-ms", "20", "--nudge", "0.01"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(check.stdout.take().unwrap());
    let mut lines = Vec::new();
    loop {
        let mut l = String::new();
        assert!(
            out.read_line(&mut l).unwrap() > 0,
            "the check ended early: {lines:?}"
        );
        let ready = l.trim() == "ready";
        lines.push(l);
        if ready {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(800));
    let _ = Process::new("kill")
        .args(["-INT", &check.id().to_string()])
        .status();
    let status = check.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut out, &mut rest).unwrap();
    assert!(status.success(), "exit {status:?}: {rest}");
    assert!(rest.contains("stopped: interrupted"), "{rest}");
    assert!(rest.contains("\"fault\":\"interrupted\""), "{rest}");
    assert!(rest.contains("\"held\":true"), "{rest}");
    let got = peer.finish();
    assert!(got["commands"].as_array().unwrap().len() >= 4, "{got}");
}
