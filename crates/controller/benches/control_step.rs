//! One control step of the online loop at 112 x 112: capture (the simulated
//! head camera), CAE encode, assembly and normalisation, MTRNN step
//! (27/80/20), denormalisation, safety through `nextage`, and the command
//! to the simulated cell. The models have random weights: the time does not
//! depend on what they learned.
//!
//! The loop runs under every kernel set the CPU has (`cae::set_isa` and
//! `mtrnn::set_isa` together), next to the machine's fp32 GEMM peak
//! measured in the same run (`benches-common/peak.rs`).
//!
//! `cargo bench -p controller --bench control_step` (`-- --runs N --steps M`
//! to change the repetitions). Prints per-phase medians and, as its last
//! lines, one per kernel set, the default (`MOTION_SWITCHING_ISA`, else
//! detected) last, `p50_ms=<median over runs> p99_ms=<median over runs>
//! isa=<set> peak_gflops=<all cores> peak_frac=<FLOPs per step at p50 /
//! the peak of the threads the step uses> peak1_gflops=<1 core>
//! portable_fp_ratio=<AVX2 + FMA multiply-add / the portable path's, 1
//! core>` (the last field only where the CPU has AVX2 + FMA).

#[path = "../../../benches-common/peak.rs"]
mod peak;

use std::time::Duration;

use cae::model::{KERNEL, STRIDE};
use controller::adapters::{CaeEncoder, MtrnnPolicy, NextageSafety, ScriptedInstructions};
use controller::sim::SimCell;
use controller::{Controller, ControllerConfig, Identity, SystemClock, Timing};
use foldsim::{training_positions, World, WorldConfig};
use mtrnn::{InitialState, Mtrnn, MtrnnConfig};
use sequencer::{ScriptedSource, TaskSet};

#[path = "../../../benches-common/stats.rs"]
mod stats;
use stats::{arg, median};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Floating-point operations of one control step's matrix products, from
/// the layer shapes: the CAE encoder forward on one frame (a `K x K`,
/// stride-2 conv from `c_in` to `c_out` channels with an `oh x ow` output
/// sums `K^2 c_in` products per output value: `oh ow c_out c_in K^2`
/// multiply-adds; a linear layer `n_in n_out`; batch norm is folded into
/// the convs) plus one MTRNN step (`1 x N` by `N x N`, `N^2`), two
/// operations per multiply-add: 80.15 + 0.03 MFLOP for Table II and
/// 27/80/20. Dense shapes: the encoder skips fc1's zero inputs (about
/// half), so it does up to 4% fewer; capture, assembly, safety (IK) and
/// the command are not counted.
fn step_flops(c: &cae::CaeConfig, n: usize) -> f64 {
    let (mut h, mut w, mut cin) = (c.height, c.width, c.channels);
    let mut macs = 0.0;
    for &cout in &c.conv_channels {
        (h, w) = (h / STRIDE, w / STRIDE);
        macs += (h * w * cout * cin * KERNEL * KERNEL) as f64;
        cin = cout;
    }
    macs += (c.flat_len() * c.hidden + c.hidden * c.features) as f64;
    macs += (n * n) as f64;
    2.0 * macs
}

/// Medians over the runs of each run's p50 and p99 step time (ms), and
/// every step's phase times (ms), under the kernel sets in use now.
struct Timings {
    p50: f64,
    p99: f64,
    phases: [Vec<f64>; 5],
}

fn control_loop(
    runs: usize,
    steps: usize,
    world: &World,
    models: (&cae::Cae, &Mtrnn<f32>, &nextage::Nextage),
    tasks: &TaskSet,
) -> Result<Timings, Box<dyn std::error::Error>> {
    let (cae, mtrnn, robot) = models;
    let (mut p50s, mut p99s) = (Vec::new(), Vec::new());
    let mut phases = [(); 5].map(|_| Vec::new());
    for run in 0..=runs {
        let cell = SimCell::new(world.clone());
        let mut ctl = Controller::new(
            cell.camera(),
            CaeEncoder::new(cae)?,
            MtrnnPolicy::new(mtrnn.clone(), InitialState::Learned(0))?,
            cell.robot(),
            ScriptedInstructions(ScriptedSource::from_pattern(tasks, "pattern4")?),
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
    println!(
        "per-run p50 {:?} ms",
        p50s.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>()
    );
    println!(
        "per-run p99 {:?} ms",
        p99s.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>()
    );
    Ok(Timings {
        p50: median(p50s),
        p99: median(p99s),
        phases,
    })
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let runs = arg("--runs", 7);
    let steps = arg("--steps", 608);
    let mut peak = peak::Peak::measure();
    let world = World::new(WorldConfig::default(), &training_positions()[0])?;
    let cae = cae::Cae::new(cae::CaeConfig::default(), 1)?;
    let mtrnn = Mtrnn::<f32>::new(MtrnnConfig::default(), 1)?;
    let robot = nextage::Nextage::bundled()?;
    let tasks = TaskSet::table_one();
    println!(
        "control step, 112x112 CAE (Table II, BN) + MTRNN 27/80/20 + nextage safety, {runs} runs x {steps} steps"
    );
    let flops = step_flops(cae.config(), mtrnn.neurons());
    // The same kernel set for both crates: every one the CPU has (the two
    // crates' lists agree: the same CPU checks), the default last.
    let default_cae = cae::set_isa(None);
    let mut levels: Vec<cae::Isa> = cae::Isa::available()
        .into_iter()
        .filter(|&l| l != default_cae)
        .collect();
    levels.push(default_cae);
    let (mut lines, mut results) = (Vec::new(), Vec::new());
    for (i, &level) in levels.iter().enumerate() {
        let last = i + 1 == levels.len();
        let (cae_level, mtrnn_level) = if last {
            (cae::set_isa(None), mtrnn::set_isa(None))
        } else {
            let m: mtrnn::Isa = level.to_string().parse()?;
            (cae::set_isa(Some(level)), mtrnn::set_isa(Some(m)))
        };
        println!("-- kernels: cae {cae_level}, mtrnn {mtrnn_level}");
        let t = control_loop(runs, steps, &world, (&cae, &mtrnn, &robot), &tasks)?;
        peak.resample();
        for (name, v) in [
            "capture",
            "encode",
            "read+assemble+policy",
            "safety",
            "command",
        ]
        .iter()
        .zip(t.phases)
        {
            println!("{name:<22} median {:.4} ms", median(v));
        }
        // The step runs on this thread and, with it, the encoder's helper.
        let threads = cae::FrameEncoder::new(&cae)?.threads();
        let rate = peak::gflops(flops, t.p50 / 1e3);
        println!(
            "{:.2} MFLOP per step, {rate:.2} GFLOP/s at p50 ({threads} threads)",
            flops / 1e6
        );
        // One name when both crates run the same level (always, unless
        // their CPU checks disagree).
        let isa = if cae_level.to_string() == mtrnn_level.to_string() {
            cae_level.to_string()
        } else {
            format!("{cae_level}/{mtrnn_level}")
        };
        results.push((t.p50, t.p99, isa, threads, rate));
    }
    // The fractions against the peak sampled over the whole run.
    peak.print_final();
    for (p50, p99, isa, threads, rate) in results {
        let (p, name) = peak.for_threads(threads);
        println!("{isa:<8}: peak_frac against the {name} peak ({threads} threads)");
        lines.push(format!(
            "p50_ms={p50:.3} p99_ms={p99:.3} isa={isa} peak_gflops={:.1} peak_frac={:.4} peak1_gflops={:.1}{}",
            peak.all,
            rate / p,
            peak.one,
            peak.fp_ratio_field()
        ));
    }
    if let Ok(l) = std::fs::read_to_string("/proc/loadavg") {
        println!(
            "load average {}",
            l.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
        );
    }
    for line in lines {
        println!("{line}");
    }
    Ok(())
}
