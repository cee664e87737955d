//! Timing of forward kinematics, the Jacobian and IK on the Nextage arm.
//!
//! `cargo bench -p nextage --bench kinematics`. Each quantity is timed in
//! many batches; a batch's time divided by its repetitions is one sample, and
//! the median sample is reported. The last line is
//! `fk_us=<median> jacobian_us=<median> ik_us=<median>`.

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{Isometry3, Matrix6xX};
use nextage::{Arm, Chain, IkOptions, IkTarget, NamedPose, Nextage};

/// Median per-call time in microseconds of `f`, over `batches` batches of
/// `reps` calls each (after one warm-up batch).
fn median_us(batches: usize, reps: usize, mut f: impl FnMut(usize)) -> f64 {
    for i in 0..reps {
        f(i);
    }
    let mut samples: Vec<f64> = (0..batches)
        .map(|b| {
            let start = Instant::now();
            for i in 0..reps {
                f(b * reps + i);
            }
            start.elapsed().as_secs_f64() * 1e6 / reps as f64
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

/// A small deterministic generator (no extra dependency): values in [-1, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

fn main() {
    let robot = match Nextage::bundled() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("cannot load the fixture: {e}");
            std::process::exit(1);
        }
    };
    let init = NamedPose::Initial.joints();
    let chain = robot.arm_chain_with_chest(Arm::Right);
    let mut rng = Lcg(42);
    let states = chain_states(chain, &init.rarm, &mut rng);

    let fk_us = median_us(201, 20_000, |i| {
        let q = &states[i % states.len()];
        black_box(chain.forward(black_box(q)).ok());
    });

    let mut jac = Matrix6xX::zeros(chain.dof());
    let jacobian_us = median_us(201, 10_000, |i| {
        let q = &states[i % states.len()];
        black_box(chain.jacobian_into(black_box(q), &mut jac).ok());
    });

    let opts = IkOptions::default();
    let warm = pose_targets(&robot, &init.rarm, &mut rng, &opts);
    let ik_us = time_ik(&robot, &warm.targets, &init.rarm, (101, 2_000), &opts);
    let down = down_targets(&mut rng);
    let ik5_us = time_ik(&robot, &down, &init.rarm, (51, 1_000), &opts);

    let fk_all_q = robot.model_position(&init);
    let mut poses: Vec<Isometry3<f64>> = Vec::new();
    let fk_all_us = median_us(101, 5_000, |_| {
        black_box(
            robot
                .model()
                .forward_kinematics_into(black_box(&fk_all_q), &mut poses)
                .ok(),
        );
    });

    println!(
        "arm chain WAIST -> RARM tool: {} joints; IK warm starts: {}/{} converged, {:.2} iterations on average",
        chain.dof(),
        warm.converged,
        warm.targets.len(),
        warm.iterations as f64 / warm.targets.len() as f64
    );
    println!(
        "fk all {} links: {fk_all_us:.3} us",
        robot.model().links().len()
    );
    println!("ik 5-D pointing down from the initial pose: {ik5_us:.3} us");
    println!("fk_us={fk_us:.3} jacobian_us={jacobian_us:.3} ik_us={ik_us:.3}");
}

/// 64 joint states near the initial pose (chest first, 7 joints).
fn chain_states(chain: &Chain, rarm: &[f64; 6], rng: &mut Lcg) -> Vec<[f64; 7]> {
    (0..64)
        .map(|_| {
            let mut q = [0.0; 7];
            q[0] = 0.05 * rng.next();
            for k in 0..6 {
                q[k + 1] = rarm[k] + 0.3 * rng.next();
            }
            chain.clamp(&mut q);
            q
        })
        .collect()
}

/// IK targets, and how the solver did on them from the initial pose.
struct WarmTargets {
    targets: Vec<IkTarget>,
    iterations: usize,
    converged: usize,
}

/// 64 6-D tool pose targets a few cm and degrees away from a warm start at
/// the initial pose (arm chain, chest held at 0).
fn pose_targets(robot: &Nextage, rarm: &[f64; 6], rng: &mut Lcg, opts: &IkOptions) -> WarmTargets {
    let mut warm = WarmTargets {
        targets: Vec::new(),
        iterations: 0,
        converged: 0,
    };
    while warm.targets.len() < 64 {
        let mut q = *rarm;
        for v in q.iter_mut() {
            *v += 0.1 * rng.next();
        }
        let Ok(pose) = robot.tool_pose(Arm::Right, &q, 0.0) else {
            continue;
        };
        let t = IkTarget::Pose(pose);
        if let Ok(r) = robot.solve_ik(Arm::Right, &t, rarm, 0.0, opts) {
            warm.iterations += r.iterations;
            warm.converged += usize::from(r.converged);
        }
        warm.targets.push(t);
    }
    warm
}

/// 64 5-D pointing-down targets on the table-top workspace, for reference.
fn down_targets(rng: &mut Lcg) -> Vec<IkTarget> {
    (0..64)
        .map(|_| {
            let p = nalgebra::Point3::new(
                0.325 + 0.03 * rng.next(),
                -0.18 + 0.03 * rng.next(),
                -0.12 + 0.03 * rng.next(),
            );
            IkTarget::pointing_down(p)
        })
        .collect()
}

/// Median IK time in microseconds over `targets` from the initial pose,
/// in `(batches, reps)`.
fn time_ik(
    robot: &Nextage,
    targets: &[IkTarget],
    rarm: &[f64; 6],
    (batches, reps): (usize, usize),
    opts: &IkOptions,
) -> f64 {
    median_us(batches, reps, |i| {
        let t = &targets[i % targets.len()];
        black_box(
            robot
                .solve_ik(Arm::Right, black_box(t), rarm, 0.0, opts)
                .ok(),
        );
    })
}
