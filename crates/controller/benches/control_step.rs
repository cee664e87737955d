//! One control step of the online loop at 112 x 112: capture (the simulated
//! head camera), CAE encode, assembly and normalisation, MTRNN step
//! (27/80/20), denormalisation, safety through `nextage`, and the command
//! to the simulated cell. The models have random weights: the time does not
//! depend on what they learned.
//!
//! `cargo bench -p controller --bench control_step` (`-- --runs N --steps M`
//! to change the repetitions). Prints per-phase medians and, as its last
//! line, `p50_ms=<median over runs> p99_ms=<median over runs>`.

use std::time::Duration;

use controller::adapters::{CaeEncoder, MtrnnPolicy, NextageSafety, ScriptedInstructions};
use controller::sim::SimCell;
use controller::{Controller, ControllerConfig, Identity, SystemClock, Timing};
use foldsim::{training_positions, World, WorldConfig};
use mtrnn::{InitialState, Mtrnn, MtrnnConfig};
use sequencer::{ScriptedSource, TaskSet};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs = arg("--runs", 7);
    let steps = arg("--steps", 608);
    let world = World::new(WorldConfig::default(), &training_positions()[0])?;
    let cae = cae::Cae::new(cae::CaeConfig::default(), 1)?;
    let mtrnn = Mtrnn::<f32>::new(MtrnnConfig::default(), 1)?;
    let robot = nextage::Nextage::bundled()?;
    let tasks = TaskSet::table_one();
    let (mut p50s, mut p99s) = (Vec::new(), Vec::new());
    let mut phases = [(); 5].map(|_| Vec::new());
    println!(
        "control step, 112x112 CAE (Table II, BN) + MTRNN 27/80/20 + nextage safety, {runs} runs x {steps} steps"
    );
    for run in 0..=runs {
        let cell = SimCell::new(world.clone());
        let mut ctl = Controller::new(
            cell.camera(),
            CaeEncoder::new(&cae)?,
            MtrnnPolicy::new(mtrnn.clone(), InitialState::Learned(0))?,
            cell.robot(),
            ScriptedInstructions(ScriptedSource::from_pattern(&tasks, "pattern4")?),
            SystemClock::default(),
            Box::new(Identity),
            Box::new(NextageSafety::new(robot.clone(), 0.1)),
            ControllerConfig {
                timing: Timing::AsFastAsPossible,
                ..ControllerConfig::default()
            },
        )?;
        ctl.run(steps)?;
        if run == 0 {
            continue; // warm-up
        }
        let records = ctl.telemetry().records();
        let mut total: Vec<f64> = records.iter().map(|r| r.timings.total * 1e3).collect();
        p50s.push(percentile(&mut total, 0.5));
        p99s.push(percentile(&mut total, 0.99));
        for r in records {
            let t = &r.timings;
            for (k, v) in [t.capture, t.encode, t.policy, t.safety, t.command]
                .into_iter()
                .enumerate()
            {
                phases[k].push(v * 1e3);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    for (name, v) in [
        "capture",
        "encode",
        "read+assemble+policy",
        "safety",
        "command",
    ]
    .iter()
    .zip(phases)
    {
        println!("{name:<22} median {:.4} ms", median(v));
    }
    println!(
        "per-run p50 {:?} ms",
        p50s.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>()
    );
    println!(
        "per-run p99 {:?} ms",
        p99s.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>()
    );
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!(
            "load average {}",
            l.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
        );
    }
    println!("p50_ms={:.3} p99_ms={:.3}", median(p50s), median(p99s));
    Ok(())
}
