//! `fold_shirt --quick --robot ros` against `examples/sim_ros_node.rs`
//! over a real ROS master: the bridge end to end. The trials over ROS must
//! equal the in-process ones (lockstep: the same commands, frames and
//! cloth), every figure but the control step's time.
//!
//! Needs a master at `ROS_MASTER_URI` (`.ci/run` starts `roscore`);
//! without one it prints why it is skipped and passes, unless
//! `MOTION_SWITCHING_REQUIRE_ROS=1` (as `.ci/run` sets it).

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use motion_switching::experiment::cli::main_with_args;

fn master_uri() -> String {
    std::env::var("ROS_MASTER_URI").unwrap_or_else(|_| "http://127.0.0.1:11311".into())
}

fn master_reachable() -> bool {
    use std::net::ToSocketAddrs;
    master_uri()
        .trim_start_matches("http://")
        .trim_end_matches('/')
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .is_some_and(|a| {
            std::net::TcpStream::connect_timeout(&a, Duration::from_millis(500)).is_ok()
        })
}

/// `target/<profile>/examples/sim_ros_node`, which `cargo test` builds.
fn node_binary() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let profile = exe.parent().and_then(|d| d.parent()).unwrap();
    profile.join("examples").join("sim_ros_node")
}

fn trials(dir: &std::path::Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("trials.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_quick_run_over_ros_matches_the_in_process_one() {
    let required = std::env::var("MOTION_SWITCHING_REQUIRE_ROS").is_ok_and(|v| v == "1");
    if !master_reachable() {
        assert!(
            !required,
            "MOTION_SWITCHING_REQUIRE_ROS=1 but no master at {}",
            master_uri()
        );
        eprintln!(
            "skipped: no ROS master answers at {} (start roscore to run it)",
            master_uri()
        );
        return;
    }
    let node = node_binary();
    assert!(node.is_file(), "{} is not built", node.display());
    let dir = tempfile::tempdir().unwrap();
    // As the camera gives the frames, and with the arms masked out as by
    // default (the controller's mask, from the joints the bridge reads,
    // started from a frame taken with the arms moved out of the camera's
    // view over ROS and back, where the in-process cell renders the scene
    // without them: the real-robot path masks as the in-process one does).
    let settings: [&[&str]; 2] = [&["--arm-mask", "off"], &[]];
    let runs: Vec<(Vec<String>, std::path::PathBuf, _, _)> = settings
        .iter()
        .enumerate()
        .map(|(k, extra)| {
            let out = dir.path().join(format!("run{k}"));
            let mut args: Vec<String> =
                ["fold_shirt", "--quick", "--quiet", "--no-figures", "--out"]
                    .iter()
                    .map(|s| s.to_string())
                    .collect();
            args.push(out.to_str().unwrap().to_string());
            args.extend(extra.iter().map(|s| s.to_string()));
            let local = main_with_args(args.clone()).unwrap().unwrap();
            assert_eq!(local.robot, "in-process");
            let t = trials(&out);
            (args, out, local, t)
        })
        .collect();

    let mut child = Command::new(&node)
        .arg("--name")
        .arg(format!("foldsim_test_{}", std::process::id()))
        .env("ROS_IP", "127.0.0.1")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert_eq!(line.trim(), "ready");
    // The same run directories: every stage is reused, the trials run again.
    let over_ros: Vec<_> = runs
        .iter()
        .map(|(args, _, _, _)| {
            let args = [&args[..], &["--robot".to_string(), "ros".to_string()]].concat();
            main_with_args(args)
        })
        .collect();
    let _ = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status();
    let _ = child.wait();
    for ((args, out, local, local_trials), over_ros) in runs.iter().zip(over_ros) {
        let over_ros = over_ros.unwrap().unwrap();
        assert_eq!(over_ros.robot, "ros");
        assert_eq!(over_ros.successes, local.successes, "{args:?}");
        assert_eq!(
            over_ros.mse_per_joint_step, local.mse_per_joint_step,
            "{args:?}"
        );
        assert_eq!(over_ros.tip_error_cm, local.tip_error_cm, "{args:?}");
        assert_eq!(over_ros.blind_successes, local.blind_successes, "{args:?}");
        let ros_trials = trials(out);
        assert_eq!(ros_trials.len(), local_trials.len());
        for (a, b) in local_trials.iter().zip(&ros_trials) {
            for key in [
                "success",
                "subtask_success",
                "mse_per_joint_step",
                "tip_error_cm",
                "steps",
            ] {
                assert_eq!(a[key], b[key], "{key} of {} ({args:?})", a["spec"]["label"]);
            }
        }
    }
}
