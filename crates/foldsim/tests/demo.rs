//! The demonstrator: reach, timing, variation.

mod common;

use common::perform;
use foldsim::nextage::{Arm, Nextage};
use foldsim::{
    home_joints, min_jerk, test_positions, Cloth, DemoConfig, Demonstrator, Error, PhaseSteps,
    Subtask, WorldConfig,
};
use proptest::prelude::*;
use std::sync::Arc;

fn demonstrator() -> Demonstrator {
    Demonstrator::new(
        Arc::new(Nextage::bundled().unwrap()),
        &WorldConfig::default(),
    )
    .unwrap()
}

/// The per-step joint change the Nextage's 0.5 rad/s velocity limit allows
/// at the paper's 0.15 s control period.
const MAX_STEP: f64 = 0.5 * 0.15;

#[test]
fn every_subtask_at_every_test_position_is_reachable_by_ik() {
    let d = demonstrator();
    let cfg = WorldConfig::default();
    let robot = d.robot().clone();
    for p in test_positions() {
        d.check_position(&p)
            .unwrap_or_else(|e| panic!("{}: {e}", p.label));
        // Nominal and jittered demonstrations, in both subtask orders, each
        // from the cloth the previous folds leave.
        for chain in [
            [Subtask::A, Subtask::B, Subtask::C, Subtask::D],
            [Subtask::B, Subtask::A, Subtask::C, Subtask::E],
        ] {
            for seed in [None, Some(1), Some(2), Some(3)] {
                let mut cloth = Cloth::new(&cfg.shirt, &p).unwrap();
                for (k, &s) in chain.iter().enumerate() {
                    let demo = d
                        .plan(s, &cloth, seed.map(|x| x * 10 + k as u64))
                        .unwrap_or_else(|e| panic!("{} {s} {seed:?}: {e}", p.label));
                    assert_eq!(demo.len(), 132);
                    for (t, q) in demo.joints.iter().enumerate() {
                        robot.check_arm_limits(q).unwrap();
                        let tp = robot.tool_points(q).unwrap();
                        for &arm in s.arms() {
                            let pt = tp[arm.index()];
                            let slack = if seed.is_some() { 0.005 } else { 0.0 };
                            if let Some(why) =
                                cfg.cell.reach_violation(arm, [pt.x, pt.y, pt.z], slack)
                            {
                                panic!("{} {s} {seed:?} step {t}: {why}", p.label);
                            }
                            assert!(
                                pt.z > cfg.cell.table_top_z,
                                "the tool stays above the table"
                            );
                        }
                    }
                    assert!(
                        demo.max_joint_step() <= MAX_STEP,
                        "{} {s}: a joint moves {:.3} rad in one step",
                        p.label,
                        demo.max_joint_step()
                    );
                    cloth.fold(&demo.nominal.line);
                }
            }
        }
    }
}

#[test]
fn demonstrations_start_and_end_at_home_and_grasp_once() {
    let d = demonstrator();
    let cloth = Cloth::new(&WorldConfig::default().shirt, &test_positions()[2]).unwrap();
    let home = home_joints();
    for s in Subtask::ALL {
        let demo = d.plan(s, &cloth, Some(5)).unwrap();
        assert_eq!(demo.joints[0], home, "{s}");
        assert_eq!(demo.joints[131], home, "{s}");
        assert_eq!(demo.phases.total(), 131);
        for arm in Arm::BOTH {
            let g: Vec<f64> = demo.grippers.iter().map(|g| g[arm.index()]).collect();
            let closings = g.windows(2).filter(|w| w[0] < 0.5 && w[1] >= 0.5).count();
            let openings = g.windows(2).filter(|w| w[0] >= 0.5 && w[1] < 0.5).count();
            let moving = s.arms().contains(&arm);
            assert_eq!(closings, moving as usize, "{s} {arm:?}");
            assert_eq!(openings, moving as usize, "{s} {arm:?}");
            assert_eq!((g[0], g[131]), (0.0, 0.0));
            if !moving {
                let off = arm.index() * 6;
                assert!(demo
                    .joints
                    .iter()
                    .all(|q| q[off..off + 6] == home[off..off + 6]));
            }
        }
    }
}

#[test]
fn seeds_vary_the_demonstrations() {
    let d = demonstrator();
    let cloth = Cloth::new(&WorldConfig::default().shirt, &test_positions()[0]).unwrap();
    let a = d.plan(Subtask::C, &cloth, Some(1)).unwrap();
    let b = d.plan(Subtask::C, &cloth, Some(2)).unwrap();
    let a2 = d.plan(Subtask::C, &cloth, Some(1)).unwrap();
    let n = d.plan(Subtask::C, &cloth, None).unwrap();
    assert_eq!(a, a2);
    assert_ne!(a.joints, b.joints);
    assert_ne!(a.grasps, b.grasps);
    assert_eq!(n.grasps, n.nominal.grasps);
    assert_eq!(n.phases, PhaseSteps::default());
    // The variation is small: grasps within the jitter of the nominal ones.
    let j = WorldConfig::default().demo.jitter.position;
    for (g, m) in a.grasps.iter().zip(&n.grasps) {
        for k in 0..2 {
            assert!((g.grasp[k] - m.grasp[k]).abs() <= j + 1e-12);
            assert!((g.release[k] - m.release[k]).abs() <= j + 1e-12);
        }
    }
    let differing = (0..20)
        .map(|s| d.plan(Subtask::A, &cloth, Some(s)).unwrap().phases)
        .collect::<std::collections::HashSet<_>>()
        .len();
    assert!(
        differing > 10,
        "timing varies: {differing} distinct phase sets"
    );
}

#[test]
fn corrective_approaches_arrive_off_target_and_grasp_on_it() {
    let mut cfg = WorldConfig::default();
    let plain = demonstrator();
    cfg.demo.jitter.approach = 0.02;
    cfg.demo.validate().unwrap();
    let d = Demonstrator::new(Arc::new(Nextage::bundled().unwrap()), &cfg).unwrap();
    let mut widest: f64 = 0.0;
    for p in test_positions() {
        let mut cloth = Cloth::new(&cfg.shirt, &p).unwrap();
        for (k, s) in [Subtask::B, Subtask::A, Subtask::C, Subtask::E]
            .into_iter()
            .enumerate()
        {
            let seed = Some(40 + k as u64);
            let demo = d.plan(s, &cloth, seed).unwrap();
            let b = demo.phases.boundaries();
            for g in &demo.grasps {
                let i = g.arm.index();
                let pre = demo.tool_points[b[1]][i];
                let at = demo.tool_points[b[2]][i];
                // On the grasp point when the gripper closes ...
                assert!(
                    (at[0] - g.grasp[0]).hypot(at[1] - g.grasp[1]) < 1e-3,
                    "{} {s}: grasps {at:?}, planned {:?}",
                    p.label,
                    g.grasp
                );
                // ... after arriving above it off target, by at most the
                // amplitude along each axis.
                let off = [pre[0] - g.grasp[0], pre[1] - g.grasp[1]];
                assert!(off.iter().all(|o| o.abs() <= 0.02 + 1e-3), "{off:?}");
                widest = widest.max(off[0].hypot(off[1]));
            }
            assert!(demo.max_joint_step() <= MAX_STEP, "{} {s}", p.label);
            // Without the setting the arm arrives straight above the grasp.
            let straight = plain.plan(s, &cloth, seed).unwrap();
            let b = straight.phases.boundaries();
            for g in &straight.grasps {
                let pre = straight.tool_points[b[1]][g.arm.index()];
                assert!((pre[0] - g.grasp[0]).hypot(pre[1] - g.grasp[1]) < 1e-3);
            }
            cloth.fold(&demo.nominal.line);
        }
    }
    assert!(widest > 0.01, "the offsets vary: widest {widest}");
    // The nominal demonstration has no offset, and a bad amplitude is
    // named.
    let cloth = Cloth::new(&cfg.shirt, &test_positions()[0]).unwrap();
    assert_eq!(
        d.plan(Subtask::C, &cloth, None).unwrap(),
        plain.plan(Subtask::C, &cloth, None).unwrap()
    );
    cfg.demo.jitter.approach = f64::NAN;
    let e = cfg.demo.validate().unwrap_err().to_string();
    assert!(e.contains("jitter.approach"), "{e}");
}

#[test]
fn the_fold_plans_follow_the_cloth() {
    let mut world = common::world_at(&test_positions()[3]);
    let d = world.demonstrator().clone();
    let flat_plan = d.fold_plan(Subtask::D, world.cloth()).unwrap();
    for s in [Subtask::A, Subtask::B, Subtask::C] {
        perform(&mut world, s, Some(7));
    }
    let folded = d.fold_plan(Subtask::D, world.cloth()).unwrap();
    // After the bottom half is folded up, the half fold grasps further
    // forward, in the middle of what is left.
    assert!(folded.grasps[0].grasp[0] > flat_plan.grasps[0].grasp[0] + 0.03);
    assert_eq!(folded.grasps[0].arm, Arm::Left);
    let e = d.fold_plan(Subtask::E, world.cloth()).unwrap();
    assert_eq!(e.grasps[0].arm, Arm::Right);
    assert!(
        e.grasps[0].release[1] <= 0.05 - 0.006 + 1e-9,
        "E stays on the right arm's side"
    );
}

#[test]
fn bad_demo_settings_are_refused() {
    let mut cfg = WorldConfig::default();
    cfg.demo.phases.fold += 1;
    let robot = Arc::new(Nextage::bundled().unwrap());
    let e = Demonstrator::new(robot.clone(), &cfg).unwrap_err();
    assert!(matches!(e, Error::InvalidConfig { .. }), "{e}");
    assert!(e.to_string().contains("sum to 132"), "{e}");
    let cfg = WorldConfig {
        demo: DemoConfig {
            behaviour_steps: 100,
            phases: PhaseSteps::from_array([20, 9, 4, 30, 6, 4, 8, 18]),
            ..DemoConfig::default()
        },
        ..WorldConfig::default()
    };
    let d = Demonstrator::new(robot.clone(), &cfg).unwrap();
    let cloth = Cloth::new(&cfg.shirt, &test_positions()[0]).unwrap();
    assert_eq!(d.plan(Subtask::B, &cloth, Some(1)).unwrap().len(), 100);
    let mut cfg = WorldConfig::default();
    cfg.shirt.body_width = 0.163;
    assert!(matches!(
        Demonstrator::new(robot, &cfg),
        Err(Error::InvalidConfig { .. })
    ));
}

proptest! {
    #[test]
    fn minimum_jerk_is_smooth_and_monotonic(a in 0.0f64..1.0, b in 0.0f64..1.0) {
        let (lo, hi) = if a < b { (a, b) } else { (b, a) };
        prop_assert!(min_jerk(lo) <= min_jerk(hi) + 1e-15);
        prop_assert!((min_jerk(a) + min_jerk(1.0 - a) - 1.0).abs() < 1e-12);
    }
}

#[test]
fn minimum_jerk_ends() {
    assert_eq!(min_jerk(0.0), 0.0);
    assert_eq!(min_jerk(1.0), 1.0);
    assert_eq!(min_jerk(-1.0), 0.0);
    assert_eq!(min_jerk(0.5), 0.5);
}
