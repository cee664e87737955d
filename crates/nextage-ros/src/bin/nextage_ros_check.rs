//! Checks the wiring to a robot over ROS before a policy drives it: connect,
//! read the joints by name, take a frame, then hold the arms where they are
//! (the read joints, commanded again every period) until Ctrl-C or
//! `--steps`, and print the round trip (command published -> state seen)
//! and every fault as JSON.
//!
//! ```text
//! nextage_ros_check [--config ros.json | --preset nextage-open|gazebo|sim]
//!                   [--dry-run] [--steps N] [--period-ms 150] [--nudge RAD]
//! ```
//!
//! `--nudge` adds a small offset to `RARM_JOINT0` on every other command so
//! that each command is visible in the joint states (the round trip is
//! measured from it); leave it at 0 on a real robot unless the arm is free
//! to move by that much. Exit code 0 when it stopped by Ctrl-C or after
//! `--steps`, 1 on any other fault, 2 on a bad argument.

use std::time::{Duration, Instant};

use controller::{Camera, Command, Robot};
use nextage_ros::{Bridge, RosConfig};

struct Args {
    config: RosConfig,
    steps: Option<usize>,
    period: Duration,
    nudge: f64,
}

fn parse() -> Result<Args, String> {
    let mut config = RosConfig::nextage_open();
    let (mut steps, mut period, mut nudge, mut dry) = (None, 150u64, 0.0, false);
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = || it.next().ok_or(format!("{a} needs a value"));
        match a.as_str() {
            "--config" => {
                config =
                    RosConfig::load(std::path::Path::new(&value()?)).map_err(|e| e.to_string())?
            }
            "--preset" => {
                config = match value()?.as_str() {
                    "nextage-open" => RosConfig::nextage_open(),
                    "gazebo" => RosConfig::gazebo(),
                    "sim" => RosConfig::sim(),
                    p => return Err(format!("unknown preset '{p}'")),
                }
            }
            "--dry-run" => dry = true,
            "--steps" => steps = Some(value()?.parse().map_err(|e| format!("--steps: {e}"))?),
            "--period-ms" => period = value()?.parse().map_err(|e| format!("--period-ms: {e}"))?,
            "--nudge" => nudge = value()?.parse().map_err(|e| format!("--nudge: {e}"))?,
            _ => return Err(format!("unknown argument '{a}'")),
        }
    }
    config.dry_run |= dry;
    Ok(Args {
        config,
        steps,
        period: Duration::from_millis(period),
        nudge,
    })
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let args = match parse() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    };
    let bridge = match Bridge::connect(args.config.clone()) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let code = run(&bridge, &args);
    println!(
        "faults {}",
        serde_json::to_string(&bridge.faults()).unwrap_or_default()
    );
    if bridge.config().dry_run {
        for line in bridge.dry_run_log().iter().take(5) {
            println!("dry run: would command {line}");
        }
    }
    std::process::exit(code);
}

fn run(bridge: &Bridge, args: &Args) -> i32 {
    // Ctrl-C is a clean stop whichever call noticed it (a command's
    // error reads "robot failure: interrupted ...", a read's "interrupted
    // ..."): one message, exit 0.
    let fail = |e: &dyn std::fmt::Display| {
        if bridge.interrupted() {
            println!("stopped: interrupted (Ctrl-C)");
            0
        } else {
            println!("stopped: {e}");
            1
        }
    };
    // A simulator (`sim_ros_node`) publishes only when asked: ask until
    // both subscriptions are connected.
    if bridge.config().sim_control.is_some() {
        if let Err(e) = bridge.handshake(r#"{"op": "publish"}"#) {
            return fail(&e);
        }
    }
    if let Err(e) = bridge.wait_ready() {
        return fail(&e);
    }
    let (mut robot, mut camera) = (bridge.robot(), bridge.camera());
    let home = match robot.read() {
        Ok(s) => s,
        Err(e) => return fail(&e),
    };
    println!("joints {:?}", home.joints);
    match camera.capture() {
        Ok(Some(f)) => println!("frame {} x {}", f.width, f.height),
        Ok(None) => println!("frame late"),
        Err(e) => return fail(&e),
    }
    println!("ready");
    let mut round_trip_ms = Vec::new();
    let mut k = 0usize;
    let start = Instant::now();
    while args.steps.is_none_or(|n| k < n) {
        let mut joints = home.joints.clone();
        if k % 2 == 1 {
            joints[0] += args.nudge;
        }
        let sent = Instant::now();
        let c = Command {
            joints: joints.clone(),
            grippers: home.grippers.clone(),
        };
        if let Err(e) = robot.command(&c) {
            return fail(&e);
        }
        // Wait, within the period, for the state to show the command.
        let deadline = start + args.period * (k as u32 + 1);
        loop {
            match robot.read() {
                Ok(s) if args.nudge != 0.0 && (s.joints[0] - joints[0]).abs() < 1e-9 => {
                    round_trip_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                    break;
                }
                Ok(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_micros(200))
                }
                Ok(_) => break,
                Err(e) => return fail(&e),
            }
        }
        if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        k += 1;
    }
    let n = round_trip_ms.len();
    println!(
        "round_trip_p50_ms={:.3} round_trip_p99_ms={:.3} samples={n} commands={k}",
        percentile(&mut round_trip_ms.clone(), 0.5),
        percentile(&mut round_trip_ms, 0.99)
    );
    0
}
