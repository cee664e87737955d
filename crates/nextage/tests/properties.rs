//! Property tests: FK -> IK round trips, Jacobian vs finite differences, IK
//! inside the limits, and left/right mirror symmetry.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use nextage::{mirror_arm, Arm, Chain, IkOptions, IkTarget, Nextage};
use proptest::prelude::*;

fn robot() -> &'static Nextage {
    static R: OnceLock<Nextage> = OnceLock::new();
    R.get_or_init(|| Nextage::bundled().expect("fixture loads"))
}

fn arm_strategy() -> impl Strategy<Value = Arm> {
    prop_oneof![Just(Arm::Right), Just(Arm::Left)]
}

/// Joint values inside `chain`'s limits, `margin` rad away from each limit,
/// from unit-interval samples.
fn within(chain: &Chain, u: &[f64], margin: f64) -> Vec<f64> {
    chain
        .limits()
        .iter()
        .zip(u)
        .map(|(l, &u)| l.lower + margin + u * (l.upper - l.lower - 2.0 * margin))
        .collect()
}

fn rotation_error(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>) -> f64 {
    a.angle_to(b)
}

/// Central-difference Jacobian of `chain` at `q` (linear rows from the tip
/// position, angular rows from the rotation change).
fn numeric_jacobian(chain: &Chain, q: &[f64], h: f64) -> nalgebra::Matrix6xX<f64> {
    let mut j = nalgebra::Matrix6xX::zeros(chain.dof());
    for k in 0..chain.dof() {
        let mut qp = q.to_vec();
        let mut qm = q.to_vec();
        qp[k] += h;
        qm[k] -= h;
        let tp = chain.forward(&qp).unwrap();
        let tm = chain.forward(&qm).unwrap();
        let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
        let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
        j.column_mut(k)
            .copy_from_slice(&[v.x, v.y, v.z, w.x, w.y, w.z]);
    }
    j
}

fn check_jacobian(chain: &Chain, q: &[f64]) -> Result<(), TestCaseError> {
    let analytic = chain.jacobian(q).unwrap();
    let numeric = numeric_jacobian(chain, q, 1e-6);
    let diff = (&analytic - &numeric).abs().max();
    prop_assert!(
        diff < 1e-7,
        "chain {} -> {}: max |J - J_fd| = {diff:e}",
        chain.base(),
        chain.tip()
    );
    // The pose returned with the Jacobian is the FK pose.
    let mut buf = nalgebra::Matrix6xX::zeros(0);
    let t = chain.jacobian_into(q, &mut buf).unwrap();
    let f = chain.forward(q).unwrap();
    prop_assert!((t.translation.vector - f.translation.vector).norm() < 1e-14);
    Ok(())
}

fn mirror_iso(t: &Isometry3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let m = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, 1.0));
    let r = t.rotation.to_rotation_matrix().into_inner();
    (m * t.translation.vector, m * r * m)
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 256,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// FK then 6-D IK from a warm start within 0.05 rad (3 degrees) per joint
    /// gives back the pose.
    #[test]
    fn fk_ik_round_trip_pose(
        arm in arm_strategy(),
        u in prop::array::uniform6(0.0f64..1.0),
        noise in prop::array::uniform6(-0.05f64..0.05),
    ) {
        let r = robot();
        let chain = r.arm_chain(arm);
        let q_true = within(chain, &u, 0.05);
        let q_true: [f64; 6] = q_true.try_into().unwrap();
        let goal = r.tool_pose(arm, &q_true, 0.0).unwrap();
        let mut seed = q_true;
        for (s, n) in seed.iter_mut().zip(noise) {
            *s += n;
        }
        let res = r.solve_ik(arm, &IkTarget::Pose(goal), &seed, 0.0, &IkOptions::default()).unwrap();
        prop_assert!(res.converged, "{res:?} for q_true {q_true:?}");
        let got = r.tool_pose(arm, &res.q_array().unwrap(), 0.0).unwrap();
        prop_assert!((got.translation.vector - goal.translation.vector).norm() < 1e-5);
        prop_assert!(rotation_error(&got.rotation, &goal.rotation) < 1e-4);
        prop_assert!(res.position_error <= 1e-6 && res.orientation_error <= 1e-5);
    }

    /// FK then 5-D IK (tool z along the direction it had, any yaw).
    #[test]
    fn fk_ik_round_trip_aim(
        arm in arm_strategy(),
        u in prop::array::uniform6(0.0f64..1.0),
        noise in prop::array::uniform6(-0.05f64..0.05),
    ) {
        let r = robot();
        let chain = r.arm_chain(arm);
        let q_true: [f64; 6] = within(chain, &u, 0.05).try_into().unwrap();
        let goal = r.tool_pose(arm, &q_true, 0.0).unwrap();
        let target = IkTarget::Aim {
            position: Point3::from(goal.translation.vector),
            direction: Unit::new_normalize(goal.rotation * Vector3::z()),
        };
        let mut seed = q_true;
        for (s, n) in seed.iter_mut().zip(noise) {
            *s += n;
        }
        let res = r.solve_ik(arm, &target, &seed, 0.0, &IkOptions::default()).unwrap();
        prop_assert!(res.converged, "{res:?}");
        let got = r.tool_pose(arm, &res.q_array().unwrap(), 0.0).unwrap();
        prop_assert!((got.translation.vector - goal.translation.vector).norm() < 1e-5);
        let z = got.rotation * Vector3::z();
        prop_assert!(z.dot(&(goal.rotation * Vector3::z())) > 1.0 - 1e-8);
    }

    /// Table-top grasp targets pointing straight down, anywhere in the
    /// documented reachable box, are solved from the reach seeds.
    #[test]
    fn pointing_down_targets_in_the_table_box(
        arm in arm_strategy(),
        x in 0.22f64..0.35,
        y in 0.0f64..0.15,
        z in -0.20f64..-0.15,
    ) {
        let r = robot();
        let s = if arm == Arm::Right { -1.0 } else { 1.0 };
        let target = IkTarget::pointing_down(Point3::new(x, s * y, z));
        let rch = r.reachability(arm, &target, None, 0.0, &IkOptions::default()).unwrap();
        prop_assert!(rch.reachable, "{rch:?}");
        let q: [f64; 6] = rch.best.q_array().unwrap();
        let t = r.tool_pose(arm, &q, 0.0).unwrap();
        prop_assert!((t.translation.vector - target.position().coords).norm() < 1e-5);
        prop_assert!((t.rotation * Vector3::z()).z < -1.0 + 1e-9);
    }

    /// The analytic Jacobian matches central differences of FK: on the
    /// 7-joint arm chain, on the 12-joint tool-to-tool chain (which crosses
    /// six joints backwards) and on the head camera chain.
    #[test]
    fn jacobian_matches_finite_differences(
        arm in arm_strategy(),
        u in prop::collection::vec(0.0f64..1.0, 12),
    ) {
        let r = robot();
        let c7 = r.arm_chain_with_chest(arm);
        check_jacobian(c7, &within(c7, &u[..7], 0.0))?;
        let m = r.model();
        let both = m.chain(arm.tool_link(), arm.other().tool_link()).unwrap();
        check_jacobian(&both, &within(&both, &u, 0.0))?;
        let head = r.head_camera_chain();
        check_jacobian(head, &within(head, &u[..3], 0.0))?;
        // Nextage::arm_jacobian with a chest angle.
        let q6: [f64; 6] = within(r.arm_chain(arm), &u[..6], 0.0).try_into().unwrap();
        let chest = u[6] - 0.5;
        let mut q7 = [chest; 7];
        q7[1..].copy_from_slice(&q6);
        let j6 = r.arm_jacobian(arm, &q6, chest).unwrap();
        let j7 = numeric_jacobian(c7, &q7, 1e-6);
        prop_assert!((j6 - j7.columns(1, 6)).abs().max() < 1e-7);
    }

    /// Whatever the target (reachable or not) and wherever the seed (inside
    /// the limits or not), every IK result lies inside the joint limits.
    #[test]
    fn ik_results_stay_inside_limits(
        arm in arm_strategy(),
        p in prop::array::uniform3(-0.8f64..0.8),
        rpy in prop::array::uniform3(-3.1f64..3.1),
        seed in prop::array::uniform6(-4.0f64..4.0),
        five_d in any::<bool>(),
    ) {
        let r = robot();
        let position = Point3::new(p[0] + 0.3, p[1], p[2]);
        let target = if five_d {
            IkTarget::pointing_down(position)
        } else {
            IkTarget::Pose(Isometry3::from_parts(
                Translation3::from(position.coords),
                UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
            ))
        };
        let opts = IkOptions { max_iterations: 40, ..IkOptions::default() };
        let res = r.solve_ik(arm, &target, &seed, 0.0, &opts).unwrap();
        prop_assert_eq!(res.q.len(), 6);
        for (v, l) in res.q.iter().zip(r.arm_limits(arm)) {
            prop_assert!(*v >= l.lower && *v <= l.upper, "{} not in [{}, {}]", v, l.lower, l.upper);
        }
        prop_assert!(res.iterations <= 40);
        prop_assert!(res.residual.is_finite());
    }

    /// The left arm is the mirror image of the right arm in the WAIST x-z
    /// plane: mirrored angles are inside the left limits and give mirrored
    /// tool and wrist frames.
    #[test]
    fn left_and_right_arms_are_mirror_images(u in prop::array::uniform6(0.0f64..1.0)) {
        let r = robot();
        let qr: [f64; 6] = within(r.arm_chain(Arm::Right), &u, 0.0).try_into().unwrap();
        let ql = mirror_arm(&qr);
        for (v, l) in ql.iter().zip(r.arm_limits(Arm::Left)) {
            prop_assert!(*v >= l.lower && *v <= l.upper);
        }
        for (tr, tl) in [
            (r.tool_pose(Arm::Right, &qr, 0.0).unwrap(), r.tool_pose(Arm::Left, &ql, 0.0).unwrap()),
            (r.wrist_pose(Arm::Right, &qr, 0.0).unwrap(), r.wrist_pose(Arm::Left, &ql, 0.0).unwrap()),
        ] {
            let (p, rot) = mirror_iso(&tr);
            prop_assert!((p - tl.translation.vector).norm() < 1e-12);
            let rl = tl.rotation.to_rotation_matrix().into_inner();
            prop_assert!((rot - rl).abs().max() < 1e-12);
        }
        prop_assert_eq!(mirror_arm(&ql), qr);
    }

    /// The flat chains agree with full-model forward kinematics.
    #[test]
    fn chains_agree_with_model_fk(u in prop::collection::vec(0.0f64..1.0, 15)) {
        let r = robot();
        let m = r.model();
        let q: Vec<f64> = m
            .dof_limits()
            .iter()
            .zip(&u)
            .map(|(l, &u)| l.lower + u * (l.upper - l.lower))
            .collect();
        let poses = m.forward_kinematics(&q).unwrap();
        let j = r.joints_from_model_position(&q).unwrap();
        let f = r.forward(&j).unwrap();
        for arm in Arm::BOTH {
            let a = poses.get(arm.tool_link()).unwrap();
            let b = &f.tool[arm.index()];
            prop_assert!((a.translation.vector - b.translation.vector).norm() < 1e-12);
            prop_assert!(a.rotation.angle_to(&b.rotation) < 1e-9);
        }
    }
}

/// A small deterministic generator for the statistics test: values in [0, 1).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// From farther warm starts (up to 0.3 rad per joint) the solver still
/// converges on at least 99% of random reachable 6-D and 5-D targets; the
/// rare misses are targets next to a joint limit or a singularity where the
/// seed falls into another basin. Every converged result reproduces the
/// target.
#[test]
fn ik_converges_from_farther_warm_starts() {
    let r = robot();
    let mut rng = Lcg(2024);
    let trials = 1000;
    for arm in Arm::BOTH {
        for five_d in [false, true] {
            let mut ok = 0;
            let mut iterations = 0;
            for _ in 0..trials {
                let u: Vec<f64> = (0..6).map(|_| rng.next()).collect();
                let q: [f64; 6] = within(r.arm_chain(arm), &u, 0.05).try_into().unwrap();
                let goal = r.tool_pose(arm, &q, 0.0).unwrap();
                let target = if five_d {
                    IkTarget::Aim {
                        position: Point3::from(goal.translation.vector),
                        direction: Unit::new_normalize(goal.rotation * Vector3::z()),
                    }
                } else {
                    IkTarget::Pose(goal)
                };
                let mut seed = q;
                for s in seed.iter_mut() {
                    *s += 0.3 * (2.0 * rng.next() - 1.0);
                }
                let res = r
                    .solve_ik(arm, &target, &seed, 0.0, &IkOptions::default())
                    .unwrap();
                iterations += res.iterations;
                if res.converged {
                    ok += 1;
                    let got = r.tool_pose(arm, &res.q_array().unwrap(), 0.0).unwrap();
                    assert!((got.translation.vector - goal.translation.vector).norm() < 1e-5);
                }
            }
            let rate = ok as f64 / trials as f64;
            println!(
                "{arm:?} {}: {ok}/{trials} converged, {:.2} iterations on average",
                if five_d { "5-D" } else { "6-D" },
                iterations as f64 / trials as f64
            );
            assert!(rate >= 0.99, "{arm:?} five_d={five_d}: success rate {rate}");
        }
    }
}
