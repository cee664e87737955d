//! Tests of the Nextage wrapper: documented poses, frames, IK, safety,
//! reachability, gripper and the tool-error conversion.

use nalgebra::{Isometry3, Point3, Vector3};
use nextage::{
    mirror_arm, Arm, Error, Gripper, IkOptions, IkTarget, NamedPose, Nextage, NextageJoints,
    LIMIT_TOLERANCE,
};

fn robot() -> Nextage {
    Nextage::bundled().expect("fixture loads")
}

fn close_iso(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
    (a.translation.vector - b.translation.vector).norm() < tol
        && a.rotation.angle_to(&b.rotation) < tol
}

#[test]
fn initial_pose_wrist_and_tool_positions() {
    let r = robot();
    let f = r.forward(&NamedPose::Initial.joints()).unwrap();
    let wr = f.wrist[Arm::Right.index()].translation.vector;
    let wl = f.wrist[Arm::Left.index()].translation.vector;
    assert!(
        (wr - Vector3::new(0.325575, -0.182363, 0.067625)).norm() < 1e-5,
        "{wr}"
    );
    assert!(
        (wl - Vector3::new(0.325575, 0.182363, 0.067625)).norm() < 1e-5,
        "{wl}"
    );
    // Tool point, 0.185 m along the hand.
    let tr = f.tool[0].translation.vector;
    let tl = f.tool[1].translation.vector;
    assert!(
        (tr - Vector3::new(0.33590, -0.18234, -0.11736)).norm() < 2e-5,
        "{tr}"
    );
    assert!(
        (tl - Vector3::new(0.33590, 0.18234, -0.11736)).norm() < 2e-5,
        "{tl}"
    );
    // The hand points down: tool z is close to -z of WAIST, tool x forward.
    for t in &f.tool {
        let z = t.rotation * Vector3::z();
        let x = t.rotation * Vector3::x();
        assert!(z.dot(&-Vector3::z()) > 0.9999, "{z}");
        assert!(x.dot(&Vector3::x()) > 0.9999, "{x}");
    }
    // tool_points agrees.
    let p = r.tool_points(&NamedPose::Initial.joints().arms()).unwrap();
    assert!((p[0].coords - tr).norm() < 1e-12);
    assert!((p[1].coords - tl).norm() < 1e-12);
}

#[test]
fn tool_frame_matches_documented_offset() {
    let r = robot();
    for arm in Arm::BOTH {
        let t = r.tool_in_wrist(arm);
        assert!((t.translation.vector - Vector3::new(-0.185, 0.0, -0.01)).norm() < 1e-12);
        // Tool +z is the approach direction, -x of the wrist link.
        assert!((t.rotation * Vector3::z() + Vector3::x()).norm() < 1e-12);
        let documented = Isometry3::from_parts(
            nalgebra::Translation3::from(Vector3::from(nextage::TOOL_OFFSET)),
            nalgebra::UnitQuaternion::from_euler_angles(
                nextage::TOOL_RPY[0],
                nextage::TOOL_RPY[1],
                nextage::TOOL_RPY[2],
            ),
        );
        assert!(close_iso(t, &documented, 1e-12));
    }
}

#[test]
fn head_camera_frame() {
    let r = robot();
    let f = r.forward(&NextageJoints::default()).unwrap();
    let c = f.head_camera;
    // Optical frame: z forward, x to the robot's right (image right), y down.
    assert!((c.rotation * Vector3::z() - Vector3::x()).norm() < 1e-12);
    assert!((c.rotation * Vector3::x() + Vector3::y()).norm() < 1e-12);
    assert!((c.rotation * Vector3::y() + Vector3::z()).norm() < 1e-12);
    assert!((c.translation.vector - Vector3::new(0.07, 0.0, 0.5695 + 0.06)).norm() < 1e-12);
    // Tilting the head down (HEAD_JOINT1 > 0 about +y) turns the view down.
    let mut j = NextageJoints::default();
    j.head[1] = 0.5;
    let c = r.forward(&j).unwrap().head_camera;
    assert!((c.rotation * Vector3::z()).z < -0.4);
}

#[test]
fn off_pose_is_accepted_within_the_tolerance() {
    let r = robot();
    let off = NamedPose::Off.joints();
    // -140 deg is a hair below the written limit -2.44346 ...
    let lower = r.arm_limits(Arm::Right)[1].lower;
    assert!(off.rarm[1] < lower);
    assert!(lower - off.rarm[1] < 1e-6);
    assert!(lower - off.rarm[1] < LIMIT_TOLERANCE);
    // ... and is accepted.
    r.check_limits(&off).unwrap();
    r.check_arm_limits(&off.arms()).unwrap();
    assert!(r.within_limits(&off));
    // A real violation is rejected, naming the joint.
    let mut bad = off;
    bad.larm[1] = lower - 1e-3;
    let e = r.check_limits(&bad).unwrap_err();
    assert!(
        matches!(&e, Error::OutOfLimits { joint, .. } if joint == "LARM_JOINT1"),
        "{e:?}"
    );
    assert!(e.to_string().contains("LARM_JOINT1"));
    // Clamping goes to the exact written limit.
    let c = r.clamp(&off);
    assert_eq!(c.rarm[1], lower);
    assert_eq!(c.rarm[0], off.rarm[0]);
}

#[test]
fn named_poses() {
    let r = robot();
    for p in NamedPose::ALL {
        r.check_limits(&p.joints()).unwrap();
        assert_eq!(p.name().parse::<NamedPose>().unwrap(), p);
    }
    assert_eq!(
        "InitialPose".parse::<NamedPose>().unwrap(),
        NamedPose::Initial
    );
    assert!(matches!(
        "dance".parse::<NamedPose>(),
        Err(Error::UnknownPose(_))
    ));
    let init = NamedPose::Initial.joints();
    assert!((init.rarm[2] - (-100f64).to_radians()).abs() < 1e-15);
    assert_eq!(mirror_arm(&init.rarm), init.larm);
    let off = NamedPose::Off.joints();
    assert_eq!(mirror_arm(&off.rarm), off.larm);
    let (_, _, rd, _) = off.to_degrees();
    assert!((rd[2] + 150.0).abs() < 1e-12);
}

#[test]
fn joint_layouts_round_trip() {
    let r = robot();
    let mut j = NamedPose::Initial.joints();
    j.chest = 0.2;
    j.head = [0.1, -0.1];
    let q = r.model_position(&j);
    assert_eq!(q.len(), 15);
    assert_eq!(r.joints_from_model_position(&q).unwrap(), j);
    let arms = j.arms();
    assert_eq!(&arms[..6], &j.rarm);
    assert_eq!(&arms[6..], &j.larm);
    let back = NextageJoints::from_arm_slice(&arms).unwrap();
    assert_eq!(back.rarm, j.rarm);
    assert!(matches!(
        NextageJoints::from_arm_slice(&arms[..11]),
        Err(Error::DimensionMismatch {
            expected: 12,
            got: 11,
            ..
        })
    ));
    // Model-level FK and the wrapper agree, chest included.
    let poses = r.model().forward_kinematics(&q).unwrap();
    let f = r.forward(&j).unwrap();
    assert!(close_iso(
        poses.get("RARM_TOOL_Link").unwrap(),
        &f.tool[0],
        1e-12
    ));
    assert!(close_iso(
        poses.get("LARM_JOINT5_Link").unwrap(),
        &f.wrist[1],
        1e-12
    ));
    assert!(close_iso(
        poses.get(nextage::HEAD_CAMERA_LINK).unwrap(),
        &f.head_camera,
        1e-12
    ));
}

#[test]
fn chest_rotates_both_arms() {
    let r = robot();
    let init = NamedPose::Initial.joints();
    let p0 = r.tool_pose(Arm::Right, &init.rarm, 0.0).unwrap();
    let p1 = r.tool_pose(Arm::Right, &init.rarm, 0.4).unwrap();
    let rz = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.4);
    assert!(close_iso(
        &p1,
        &(Isometry3::from_parts(Default::default(), rz) * p0),
        1e-12
    ));
    // The 7-joint chain with the chest first gives the same pose.
    let mut q7 = [0.0; 7];
    q7[0] = 0.4;
    q7[1..].copy_from_slice(&init.rarm);
    let p7 = r.arm_chain_with_chest(Arm::Right).forward(&q7).unwrap();
    assert!(close_iso(&p1, &p7, 1e-12));
    // And the arm Jacobian in WAIST equals the 7-joint one without its chest column.
    let j6 = r.arm_jacobian(Arm::Right, &init.rarm, 0.4).unwrap();
    let j7 = r.arm_chain_with_chest(Arm::Right).jacobian(&q7).unwrap();
    assert!((j6 - j7.columns(1, 6)).norm() < 1e-12);
    assert!(matches!(
        r.tool_pose(Arm::Left, &init.larm, f64::NAN),
        Err(Error::NonFiniteAngle { joint, .. }) if joint == "CHEST_JOINT0"
    ));
}

#[test]
fn ik_pointing_down_on_the_table() {
    let r = robot();
    let init = NamedPose::Initial.joints();
    let opts = IkOptions::default();
    for arm in Arm::BOTH {
        let s = if arm == Arm::Right { -1.0 } else { 1.0 };
        for (x, y, z) in [
            (0.30, 0.15, -0.15),
            (0.35, 0.10, -0.20),
            (0.25, 0.20, -0.10),
        ] {
            let target = IkTarget::pointing_down(Point3::new(x, s * y, z));
            let res = r.solve_ik(arm, &target, init.arm(arm), 0.0, &opts).unwrap();
            assert!(res.converged, "{arm:?} {x} {y} {z}: {res:?}");
            let q = res.q_array::<6>().unwrap();
            let t = r.tool_pose(arm, &q, 0.0).unwrap();
            assert!((t.translation.vector - target.position().coords).norm() < 1e-5);
            assert!((t.rotation * Vector3::z()).dot(&-Vector3::z()) > 1.0 - 1e-9);
            for (v, l) in q.iter().zip(r.arm_limits(arm)) {
                assert!(*v >= l.lower && *v <= l.upper);
            }
        }
    }
}

#[test]
fn ik_with_the_chest_free() {
    let r = robot();
    let init = NamedPose::Initial.joints();
    let mut goal = [0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    goal[1..].copy_from_slice(&init.larm);
    goal[2] -= 0.2;
    let target = IkTarget::Pose(r.arm_chain_with_chest(Arm::Left).forward(&goal).unwrap());
    let mut seed = [0.0; 7];
    seed[1..].copy_from_slice(&init.larm);
    let res = r
        .solve_ik_with_chest(Arm::Left, &target, &seed, &IkOptions::default())
        .unwrap();
    assert!(res.converged, "{res:?}");
    assert_eq!(res.q.len(), 7);
}

#[test]
fn ik_weights_free_an_axis() {
    let r = robot();
    let init = NamedPose::Initial.joints();
    let goal = r.tool_pose(Arm::Right, &init.rarm, 0.0).unwrap();
    // Ask for a position 30 cm below the reach but ignore z: only x and y count.
    let mut t = goal;
    t.translation.vector.z -= 0.3;
    let opts = IkOptions {
        weights: [1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        ..Default::default()
    };
    let res = r
        .solve_ik(Arm::Right, &IkTarget::Pose(t), &init.rarm, 0.0, &opts)
        .unwrap();
    assert!(res.converged, "{res:?}");
    assert_eq!(res.iterations, 0, "the seed already satisfies x and y");
}

#[test]
fn reachability_of_tool_targets() {
    let r = robot();
    let opts = IkOptions::default();
    // Inside the table-top workspace (FACTS: |y| <= 0.25 at x 0.20, z -0.20).
    for (x, y, z) in [
        (0.20, 0.22, -0.20),
        (0.35, 0.12, -0.20),
        (0.30, 0.05, -0.15),
        (0.40, 0.15, -0.15),
    ] {
        for arm in Arm::BOTH {
            let s = if arm == Arm::Right { -1.0 } else { 1.0 };
            let t = IkTarget::pointing_down(Point3::new(x, s * y, z));
            let rch = r.reachability(arm, &t, None, 0.0, &opts).unwrap();
            assert!(rch.reachable, "{arm:?} ({x}, {y}, {z}): {rch:?}");
            assert!(r.is_reachable(arm, &t).unwrap());
        }
    }
    // Too far, too low, or on the wrong side.
    let far = IkTarget::pointing_down(Point3::new(1.0, -0.2, 0.0));
    let low = IkTarget::pointing_down(Point3::new(0.30, -0.15, -0.50));
    assert!(!r.is_reachable(Arm::Right, &far).unwrap());
    assert!(!r.is_reachable(Arm::Right, &low).unwrap());
    let cross = IkTarget::pointing_down(Point3::new(0.30, 0.12, -0.15));
    let rch = r
        .reachability(Arm::Right, &cross, None, 0.0, &opts)
        .unwrap();
    assert!(!rch.on_own_side);
    assert!(!rch.reachable);
    assert!(r.is_reachable(Arm::Left, &cross).unwrap());
    let bad = IkTarget::Position(Point3::new(0.3, f64::NAN, 0.0));
    assert!(matches!(
        r.is_reachable(Arm::Left, &bad),
        Err(Error::InvalidTarget(_))
    ));
}

#[test]
fn safety_helpers() {
    let r = robot();
    let init = NamedPose::Initial.joints().arms();
    let mut wild = init;
    wild[2] = 5.0; // far beyond RARM_JOINT2's upper limit 0
    wild[7] = -5.0;
    let c = r.clamp_arms(&wild);
    assert_eq!(c[2], 0.0);
    assert_eq!(c[7], r.arm_limits(Arm::Left)[1].lower);
    r.check_arm_limits(&c).unwrap();
    assert!(
        matches!(r.check_arm_limits(&wild), Err(Error::OutOfLimits { joint, .. }) if joint == "RARM_JOINT2")
    );

    // Per-step cap: the largest change is the cap and the direction is kept.
    let mut next = init;
    next[0] += 0.2;
    next[6] -= 0.05;
    let capped = r.cap_step(&init, &next, 0.02).unwrap();
    assert!((capped[0] - init[0] - 0.02).abs() < 1e-12);
    assert!((capped[6] - init[6] + 0.005).abs() < 1e-12);
    let small = r.cap_step(&init, &next, 1.0).unwrap();
    assert_eq!(small, next);
    assert!(matches!(
        r.cap_step(&init, &next, 0.0),
        Err(Error::InvalidParameter { .. })
    ));

    // Velocity-based cap: the URDF allows 0.5 rad/s on every arm joint.
    let v = r.cap_step_by_velocity(&init, &next, 0.02).unwrap();
    assert!((v[0] - init[0] - 0.01).abs() < 1e-12, "{}", v[0] - init[0]);
    assert!(r.cap_step_by_velocity(&init, &next, -1.0).is_err());

    // The combined guard clamps, caps and rejects NaN.
    let cmd = r.safe_command(&init, &wild, 0.01).unwrap();
    for (a, b) in cmd.iter().zip(&init) {
        assert!((a - b).abs() <= 0.01 + 1e-12);
    }
    let mut nan = init;
    nan[9] = f64::NAN;
    assert!(matches!(
        r.safe_command(&init, &nan, 0.01),
        Err(Error::NonFiniteAngle { joint, .. }) if joint == "LARM_JOINT3"
    ));

    // Generic helpers.
    let mut q = vec![3.0, -3.0];
    let limits = [nextage::JointLimits {
        lower: -1.0,
        upper: 1.0,
        velocity: 1.0,
        effort: 1.0,
    }; 2];
    assert_eq!(
        nextage::safety::clamp_to_limits(&mut q, &limits).unwrap(),
        2
    );
    assert_eq!(q, [1.0, -1.0]);
    let out = nextage::safety::cap_step_per_joint(&[0.0, 0.0], &[1.0, 1.0], &[0.5, 0.1]).unwrap();
    assert!((out[0] - 0.1).abs() < 1e-12 && (out[1] - 0.1).abs() < 1e-12);
    assert!(nextage::safety::cap_step(&[0.0], &[1.0, 2.0], 0.1).is_err());
}

#[test]
fn gripper_scalar() {
    assert_eq!(Gripper::OPEN.value(), 0.0);
    assert_eq!(Gripper::CLOSED.value(), 1.0);
    assert!(Gripper::CLOSED.is_closed());
    assert!(!Gripper::OPEN.is_closed());
    assert!(Gripper::new(0.5).unwrap().is_closed());
    assert!(Gripper::new(1.2).is_err());
    assert!(Gripper::new(f64::NAN).is_err());
    assert_eq!(Gripper::saturating(1.7).unwrap(), Gripper::CLOSED);
    assert_eq!(Gripper::saturating(-0.1).unwrap(), Gripper::OPEN);
    assert!(Gripper::saturating(f64::NAN).is_err());
    assert_eq!(Gripper::OPEN.lerp(Gripper::CLOSED, 0.25).value(), 0.25);
    let g: f64 = Gripper::try_from(0.3).unwrap().into();
    assert_eq!(g, 0.3);
}

#[test]
fn joint_error_to_tool_error() {
    let r = robot();
    let init = NamedPose::Initial.joints().arms();
    let off = NamedPose::Off.joints().arms();
    let traj = vec![init, off, init];
    // No error, no tool error.
    let e = r.tool_error_cm(&traj, &traj).unwrap();
    assert_eq!((e.right_cm, e.left_cm), (0.0, 0.0));
    // A small constant offset on one joint: |J_p column| * delta.
    let mut offset = [0.0; 12];
    offset[3] = 1e-4;
    let e = r.tool_error_from_offset_cm(&[init], &offset).unwrap();
    let jac = r
        .arm_jacobian(Arm::Right, &NamedPose::Initial.joints().rarm, 0.0)
        .unwrap();
    let expected = 100.0 * 1e-4 * jac.fixed_view::<3, 1>(0, 3).norm();
    assert!(
        (e.right_cm - expected).abs() < 1e-6 * expected.max(1.0),
        "{e:?} vs {expected}"
    );
    assert_eq!(e.left_cm, 0.0);
    // Expected error for an isotropic joint MSE: E|J_p e|^2 = mse ||J_p||_F^2,
    // which is the sum over the six joints of the squared displacement from
    // an offset of sqrt(mse) on that joint alone.
    let mse = 1e-6;
    let e = r.tool_error_from_mse_cm(&[init], mse).unwrap();
    let mut sum2 = 0.0;
    for k in 0..6 {
        let mut o = [0.0; 12];
        o[k] = mse.sqrt();
        let d = r.tool_error_from_offset_cm(&[init], &o).unwrap().right_cm;
        sum2 += d * d;
    }
    assert!(
        (e.right_cm - sum2.sqrt()).abs() < 1e-3 * e.right_cm,
        "{} vs {}",
        e.right_cm,
        sum2.sqrt()
    );
    assert!((e.right_cm - e.left_cm).abs() < 1e-9);
    assert!(e.mean_cm() > 0.0);
    // Averaged over a trajectory.
    let two = r.tool_error_from_mse_cm(&[init, off], mse).unwrap();
    let o = r.tool_error_from_mse_cm(&[off], mse).unwrap();
    assert!((two.right_cm - 0.5 * (e.right_cm + o.right_cm)).abs() < 1e-12);
    // Errors.
    assert!(matches!(r.tool_error_cm(&[], &[]), Err(Error::Empty(_))));
    assert!(matches!(
        r.tool_error_cm(&traj, &traj[..2]),
        Err(Error::DimensionMismatch { .. })
    ));
    assert!(matches!(
        r.tool_error_from_mse_cm(&traj, -1.0),
        Err(Error::InvalidParameter { .. })
    ));
    let mut nan = init;
    nan[0] = f64::NAN;
    assert!(matches!(
        r.tool_error_cm(&[init], &[nan]),
        Err(Error::NonFiniteAngle { .. })
    ));
}

#[test]
fn move_tools_shifts_both_tool_frames_and_back() {
    let r = robot();
    let init = NamedPose::Initial.joints();
    let opts = IkOptions::default();
    // Both hands pointing down over the table, as in a fold.
    let mut start = init;
    for (arm, y) in [(Arm::Right, -0.12), (Arm::Left, 0.14)] {
        let target = IkTarget::pointing_down(Point3::new(0.31, y, -0.12));
        let res = r.solve_ik(arm, &target, init.arm(arm), 0.0, &opts).unwrap();
        *start.arm_mut(arm) = res.q_array::<6>().unwrap();
    }
    let q = start.arms();
    let before = r.tool_points(&q).unwrap();
    let d = Vector3::new(0.04, -0.02, 0.0);
    let there = r
        .move_tools(&q, &Isometry3::translation(d.x, d.y, d.z), &q)
        .unwrap();
    assert!(there.converged, "{there:?}");
    assert!(there.position_error <= 1e-6);
    let after = r.tool_points(&there.arms).unwrap();
    for k in 0..2 {
        assert!(((after[k] - before[k]) - d).norm() < 1e-5, "arm {k}");
    }
    // The orientation is kept: a translation moves no axis.
    for arm in Arm::BOTH {
        let a = r.tool_pose(arm, q_arm(&q, arm), 0.0).unwrap();
        let b = r.tool_pose(arm, q_arm(&there.arms, arm), 0.0).unwrap();
        assert!(a.rotation.angle_to(&b.rotation) < 1e-5);
    }
    let back = r
        .move_tools(
            &there.arms,
            &Isometry3::translation(-d.x, -d.y, -d.z),
            &there.arms,
        )
        .unwrap();
    assert!(back.converged);
    for (a, b) in back.arms.iter().zip(&q) {
        assert!((a - b).abs() < 1e-4, "{:?} against {q:?}", back.arms);
    }
    // An unreachable motion is reported, not hidden.
    let far = r
        .move_tools(&q, &Isometry3::translation(1.0, 0.0, 0.0), &q)
        .unwrap();
    assert!(!far.converged && far.position_error > 0.1, "{far:?}");
    let nan = [f64::NAN; 12];
    assert!(r.move_tools(&nan, &Isometry3::identity(), &q).is_err());
}

fn q_arm(q: &[f64; 12], arm: Arm) -> &[f64; 6] {
    let s = &q[arm.index() * 6..arm.index() * 6 + 6];
    s.try_into().unwrap()
}
