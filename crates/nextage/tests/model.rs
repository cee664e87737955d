//! Loader, model and chain tests, including every error case.

use std::path::PathBuf;

use nalgebra::{Isometry3, Vector3};
use nextage::{Error, JointKind, LinkRole, Nextage, RobotModel};

fn fixture() -> PathBuf {
    Nextage::bundled_urdf_path()
}

fn public_file() -> Option<PathBuf> {
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/nextage/NextageOpen.urdf");
    if p.exists() {
        Some(p)
    } else {
        println!(
            "note: {} is absent; skipping the public-model check",
            p.display()
        );
        None
    }
}

fn close_iso(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
    (a.translation.vector - b.translation.vector).norm() < tol
        && a.rotation.angle_to(&b.rotation) < tol
}

/// A small URDF with the given joints (links l0..l{n} are declared).
fn urdf(links: usize, joints: &str) -> String {
    let mut s = String::from("<robot name=\"t\">\n");
    for i in 0..links {
        s.push_str(&format!("  <link name=\"l{i}\"/>\n"));
    }
    s.push_str(joints);
    s.push_str("</robot>\n");
    s
}

fn rev(name: &str, parent: &str, child: &str) -> String {
    format!(
        r#"<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>
           <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
           <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
"#
    )
}

#[test]
fn fixture_loads_with_expected_structure() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    assert_eq!(m.name(), "NextageOpen");
    assert_eq!(m.root(), "WAIST");
    assert_eq!(m.roots().count(), 1);
    assert_eq!(m.dof(), 15);
    let names: Vec<&str> = m.dof_names().collect();
    assert_eq!(names[0], "CHEST_JOINT0");
    assert_eq!(&names[1..3], &["HEAD_JOINT0", "HEAD_JOINT1"]);
    assert_eq!(names[3], "LARM_JOINT0");
    assert_eq!(names[9], "RARM_JOINT0");
    for j in m.joints() {
        if j.kind().is_movable() {
            assert_eq!(j.kind(), JointKind::Revolute, "{}", j.name());
        }
    }
    for l in [
        "RARM_TOOL_Link",
        "LARM_TOOL_Link",
        "HEAD_CAMERA_Link",
        "HEAD_CAMERA_OPTICAL_Link",
    ] {
        assert!(m.has_link(l), "{l}");
    }
    assert_eq!(m.links().len(), 20);
}

#[test]
fn public_file_loads_as_is_and_matches_the_fixture() {
    let Some(p) = public_file() else { return };
    let public = RobotModel::from_urdf_file(&p).unwrap();
    let fixture = RobotModel::from_urdf_file(fixture()).unwrap();
    assert_eq!(public.links().len(), 16);
    assert_eq!(public.joints().len(), 15);
    assert_eq!(public.root(), "WAIST");
    assert!(public.dof_names().eq(fixture.dof_names()));
    // Same origins, axes and limits for all 15 revolute joints.
    for pj in public.joints() {
        let fj = fixture.joint(pj.name()).unwrap();
        assert_eq!(pj.kind(), JointKind::Revolute);
        assert_eq!(fj.kind(), pj.kind());
        assert!(close_iso(pj.origin(), fj.origin(), 1e-12), "{}", pj.name());
        assert!((pj.axis().into_inner() - fj.axis().into_inner()).norm() < 1e-12);
        assert_eq!(pj.limits(), fj.limits(), "{}", pj.name());
        assert_eq!(
            public.links()[pj.parent()].name(),
            fixture.links()[fj.parent()].name()
        );
        assert_eq!(
            public.links()[pj.child()].name(),
            fixture.links()[fj.child()].name()
        );
    }
    // Forward kinematics of every shared link agrees.
    let mut q = public.zero_position();
    for (k, v) in q.iter_mut().enumerate() {
        *v += 0.1 * (k as f64 - 7.0) / 7.0;
    }
    public.clamp_position(&mut q);
    let a = public.forward_kinematics(&q).unwrap();
    let b = fixture.forward_kinematics(&q).unwrap();
    for (name, pose) in a.iter() {
        assert!(close_iso(pose, b.get(name).unwrap(), 1e-12), "{name}");
    }
    // The Nextage wrapper works on the public file with the documented
    // tool and camera offsets and gives the fixture's frames.
    let np = Nextage::from_urdf_file(&p).unwrap();
    let nf = Nextage::bundled().unwrap();
    let j = nextage::NamedPose::Initial.joints();
    let (fp, ff) = (np.forward(&j).unwrap(), nf.forward(&j).unwrap());
    for k in 0..2 {
        assert!(close_iso(&fp.tool[k], &ff.tool[k], 1e-12));
        assert!(close_iso(&fp.wrist[k], &ff.wrist[k], 1e-12));
    }
    assert!(close_iso(&fp.head_camera, &ff.head_camera, 1e-12));
}

#[test]
fn all_frames_match_chains() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let q: Vec<f64> = (0..m.dof()).map(|k| 0.05 * k as f64 - 0.3).collect();
    let poses = m.forward_kinematics(&q).unwrap();
    assert_eq!(poses.as_slice().len(), m.links().len());
    for link in [
        "RARM_TOOL_Link",
        "LARM_JOINT3_Link",
        "HEAD_CAMERA_OPTICAL_Link",
        "WAIST",
    ] {
        let c = m.chain("WAIST", link).unwrap();
        let cq = c.gather(&q).unwrap();
        let t = c.forward(&cq).unwrap();
        assert!(close_iso(&t, poses.get(link).unwrap(), 1e-12), "{link}");
    }
    // The WAIST -> tool chain includes the chest joint.
    let c = m.chain("WAIST", "RARM_TOOL_Link").unwrap();
    assert_eq!(c.dof(), 7);
    assert_eq!(c.joint_names()[0], "CHEST_JOINT0");
    assert!(c.reversed().iter().all(|r| !r));
}

#[test]
fn chain_frames_are_the_joint_frames() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let q = [0.2, -0.1, -0.5, -1.4, 0.3, 0.4, -0.2];
    let c = m.chain("WAIST", "LARM_TOOL_Link").unwrap();
    let frames = c.frames(&q).unwrap();
    assert_eq!(frames.len(), 8);
    assert!(close_iso(
        frames.last().unwrap(),
        &c.forward(&q).unwrap(),
        1e-12
    ));
    // Frame k is the child link of joint k.
    let child = [
        "CHEST_JOINT0_Link",
        "LARM_JOINT0_Link",
        "LARM_JOINT1_Link",
        "LARM_JOINT2_Link",
        "LARM_JOINT3_Link",
        "LARM_JOINT4_Link",
        "LARM_JOINT5_Link",
    ];
    for (k, link) in child.iter().enumerate() {
        let sub = m.chain("WAIST", link).unwrap();
        assert!(
            close_iso(&frames[k], &sub.forward(&q[..=k]).unwrap(), 1e-12),
            "{link}"
        );
    }
}

#[test]
fn chain_between_arms_crosses_joints_backwards() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let q: Vec<f64> = (0..m.dof()).map(|k| 0.07 * k as f64 - 0.5).collect();
    let poses = m.forward_kinematics(&q).unwrap();
    let c = m.chain("LARM_TOOL_Link", "RARM_TOOL_Link").unwrap();
    assert_eq!(c.dof(), 12);
    assert_eq!(c.joint_names()[0], "LARM_JOINT5");
    assert_eq!(c.joint_names()[5], "LARM_JOINT0");
    assert_eq!(c.joint_names()[6], "RARM_JOINT0");
    assert_eq!(c.reversed().iter().filter(|r| **r).count(), 6);
    let expected =
        poses.get("LARM_TOOL_Link").unwrap().inverse() * poses.get("RARM_TOOL_Link").unwrap();
    let t = c.forward(&c.gather(&q).unwrap()).unwrap();
    assert!(close_iso(&t, &expected, 1e-12));
    // Writing chain values back gives the same model vector.
    let mut q2 = vec![0.0; m.dof()];
    c.scatter(&c.gather(&q).unwrap(), &mut q2).unwrap();
    for &i in c.model_indices() {
        assert_eq!(q2[i], q[i]);
    }
    // A chain from a link to itself is the identity.
    let id = m.chain("RARM_JOINT2_Link", "RARM_JOINT2_Link").unwrap();
    assert_eq!(id.dof(), 0);
    assert!(close_iso(
        &id.forward(&[]).unwrap(),
        &Isometry3::identity(),
        1e-15
    ));
}

#[test]
fn locking_joints_folds_them_into_fixed_transforms() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let full = m.chain("WAIST", "LARM_TOOL_Link").unwrap();
    let locked = full
        .lock_joints(&[("CHEST_JOINT0", 0.3), ("LARM_JOINT3", -0.4)])
        .unwrap();
    assert_eq!(locked.dof(), 5);
    assert!(!locked.joint_names().iter().any(|n| n == "LARM_JOINT3"));
    let q5 = [0.1, -0.2, -1.0, 0.2, 0.3];
    let q7 = [0.3, 0.1, -0.2, -1.0, -0.4, 0.2, 0.3];
    assert!(close_iso(
        &locked.forward(&q5).unwrap(),
        &full.forward(&q7).unwrap(),
        1e-12
    ));
    let j5 = locked.jacobian(&q5).unwrap();
    let j7 = full.jacobian(&q7).unwrap();
    for (c5, c7) in [(0, 1), (1, 2), (2, 3), (3, 5), (4, 6)] {
        assert!((j5.column(c5) - j7.column(c7)).norm() < 1e-12);
    }
    assert!(matches!(
        full.lock_joints(&[("NOPE", 0.0)]),
        Err(Error::UnknownJoint(n)) if n == "NOPE"
    ));
    assert!(matches!(
        full.lock_joints(&[("LARM_JOINT2", 0.5)]),
        Err(Error::OutOfLimits { joint, .. }) if joint == "LARM_JOINT2"
    ));
    assert!(matches!(
        full.lock_joints(&[("LARM_JOINT2", f64::NAN)]),
        Err(Error::NonFiniteAngle { joint, .. }) if joint == "LARM_JOINT2"
    ));
}

#[test]
fn tip_and_base_offsets() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let wrist = m.chain("CHEST_JOINT0_Link", "RARM_JOINT5_Link").unwrap();
    let tool = m.chain("CHEST_JOINT0_Link", "RARM_TOOL_Link").unwrap();
    let offset = m
        .chain("RARM_JOINT5_Link", "RARM_TOOL_Link")
        .unwrap()
        .forward(&[])
        .unwrap();
    let moved = wrist.with_tip_offset(&offset, "tool");
    assert_eq!(moved.tip(), "tool");
    let q = [0.1, -0.3, -1.2, 0.4, 0.2, -0.1];
    assert!(close_iso(
        &moved.forward(&q).unwrap(),
        &tool.forward(&q).unwrap(),
        1e-12
    ));
    let base = Isometry3::translation(0.0, 0.0, 0.97);
    let rebased = tool.with_base_offset(&base, "shifted");
    assert_eq!(rebased.base(), "shifted");
    let d = rebased.forward(&q).unwrap().translation.vector
        - tool.forward(&q).unwrap().translation.vector;
    assert!((d - Vector3::new(0.0, 0.0, -0.97)).norm() < 1e-12);
}

#[test]
fn prismatic_and_continuous_joints() {
    let text = urdf(
        3,
        r#"<joint name="slide" type="prismatic"><parent link="l0"/><child link="l1"/>
             <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
             <limit lower="0" upper="0.5" effort="1" velocity="1"/></joint>
           <joint name="spin" type="continuous"><parent link="l1"/><child link="l2"/>
             <origin xyz="0 0.2 0" rpy="0 0 0"/><axis xyz="0 0 1"/></joint>"#,
    );
    let m = RobotModel::from_urdf_str(&text).unwrap();
    assert_eq!(m.dof(), 2);
    let c = m.chain("l0", "l2").unwrap();
    let t = c.forward(&[0.3, 10.0]).unwrap();
    assert!((t.translation.vector - Vector3::new(0.3, 0.2, 0.0)).norm() < 1e-12);
    assert!(c.limits()[1].upper.is_infinite());
    let j = c.jacobian(&[0.3, 1.0]).unwrap();
    assert!((j.column(0) - nalgebra::Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0)).norm() < 1e-12);
    // Reversed prismatic joint moves the other way.
    let back = m.chain("l2", "l0").unwrap();
    let tb = back.forward(&[10.0, 0.3]).unwrap();
    assert!(close_iso(&tb, &t.inverse(), 1e-12));
}

#[test]
fn malformed_xml_is_an_error() {
    for text in [
        "<robot name=\"x\"><link name=\"a\"></robot>",
        "not xml at all",
        "",
    ] {
        let e = RobotModel::from_urdf_str(text).unwrap_err();
        assert!(
            matches!(e, Error::MalformedUrdf { .. } | Error::NoLinks),
            "{e:?}"
        );
    }
    let e = RobotModel::from_urdf_str("<robot name=\"x\"><link name=\"a\"></robot>").unwrap_err();
    assert!(e.to_string().starts_with("malformed URDF"), "{e}");
}

#[test]
fn missing_file_names_the_path() {
    let e = RobotModel::from_urdf_file("/nonexistent/dir/robot.urdf").unwrap_err();
    assert!(matches!(e, Error::Io { .. }));
    assert!(e.to_string().contains("/nonexistent/dir/robot.urdf"), "{e}");
}

#[test]
fn missing_parent_or_child_link() {
    let e = RobotModel::from_urdf_str(&urdf(2, &rev("j", "ghost", "l1"))).unwrap_err();
    assert!(
        matches!(&e, Error::MissingLink { joint, link, role: LinkRole::Parent } if joint == "j" && link == "ghost"),
        "{e:?}"
    );
    assert!(e.to_string().contains("parent link `ghost`"), "{e}");
    let e = RobotModel::from_urdf_str(&urdf(2, &rev("j", "l0", "ghost"))).unwrap_err();
    assert!(
        matches!(
            &e,
            Error::MissingLink {
                role: LinkRole::Child,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn joint_cycle_is_an_error() {
    let joints = rev("a", "l0", "l1") + &rev("b", "l1", "l2") + &rev("c", "l2", "l0");
    let e = RobotModel::from_urdf_str(&urdf(3, &joints)).unwrap_err();
    match &e {
        Error::Cycle { joints } => {
            let mut j = joints.clone();
            j.sort();
            assert_eq!(j, ["a", "b", "c"]);
        }
        other => panic!("expected a cycle, got {other:?}"),
    }
    assert!(e.to_string().contains("cycle"));
    // A cycle beside a proper tree is found too, and so is a self-loop.
    let joints = rev("a", "l0", "l1") + &rev("b", "l2", "l3") + &rev("c", "l3", "l2");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(4, &joints)),
        Err(Error::Cycle { .. })
    ));
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(1, &rev("self", "l0", "l0"))),
        Err(Error::Cycle { .. })
    ));
}

#[test]
fn unconnected_chain_is_an_error() {
    let joints = rev("a", "l0", "l1") + &rev("b", "l2", "l3");
    let m = RobotModel::from_urdf_str(&urdf(4, &joints)).unwrap();
    assert_eq!(m.roots().collect::<Vec<_>>(), ["l0", "l2"]);
    let e = m.chain("l1", "l3").unwrap_err();
    assert!(
        matches!(&e, Error::NotConnected { from, to } if from == "l1" && to == "l3"),
        "{e:?}"
    );
    assert!(m.chain("l0", "l1").is_ok());
    assert!(matches!(m.chain("l0", "nope"), Err(Error::UnknownLink(n)) if n == "nope"));
}

#[test]
fn revolute_joint_without_limits_is_an_error() {
    let joint = r#"<joint name="free" type="revolute"><parent link="l0"/><child link="l1"/>
                   <axis xyz="0 0 1"/></joint>"#;
    let e = RobotModel::from_urdf_str(&urdf(2, joint)).unwrap_err();
    assert!(
        matches!(&e, Error::MissingLimits { joint, kind: "revolute" } if joint == "free"),
        "{e:?}"
    );
    assert!(e.to_string().contains("`free`"));
    // URDF 1.2 spells missing limits as infinities.
    let text = urdf(
        2,
        r#"<joint name="free" type="prismatic"><parent link="l0"/><child link="l1"/>
                   <axis xyz="0 0 1"/><limit effort="1" velocity="1"/></joint>"#,
    )
    .replace("<robot name=\"t\">", "<robot name=\"t\" version=\"1.2\">");
    assert!(matches!(
        RobotModel::from_urdf_str(&text),
        Err(Error::MissingLimits {
            kind: "prismatic",
            ..
        })
    ));
    // Continuous and fixed joints need none.
    let joint = r#"<joint name="c" type="continuous"><parent link="l0"/><child link="l1"/>
                   <axis xyz="0 0 1"/></joint>"#;
    assert!(RobotModel::from_urdf_str(&urdf(2, joint)).is_ok());
}

#[test]
fn other_structural_errors() {
    // Duplicate names.
    let text = "<robot name=\"t\"><link name=\"a\"/><link name=\"a\"/></robot>";
    assert!(matches!(RobotModel::from_urdf_str(text), Err(Error::DuplicateLink(n)) if n == "a"));
    let joints = rev("j", "l0", "l1") + &rev("j", "l1", "l2");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(3, &joints)),
        Err(Error::DuplicateJoint(n)) if n == "j"
    ));
    // Two parents.
    let joints = rev("a", "l0", "l2") + &rev("b", "l1", "l2");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(3, &joints)),
        Err(Error::MultipleParents { link, .. }) if link == "l2"
    ));
    // Floating joints are not modelled.
    let joint = r#"<joint name="f" type="floating"><parent link="l0"/><child link="l1"/></joint>"#;
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(2, joint)),
        Err(Error::UnsupportedJointType { joint, .. }) if joint == "f"
    ));
    // Zero axis.
    let joint = rev("z", "l0", "l1").replace("0 0 1", "0 0 0");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(2, &joint)),
        Err(Error::ZeroAxis { joint }) if joint == "z"
    ));
    // NaN in an origin.
    let joint = rev("n", "l0", "l1").replace("xyz=\"0 0 0.1\"", "xyz=\"0 NaN 0.1\"");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(2, &joint)),
        Err(Error::NonFiniteGeometry { joint, field: "origin xyz" }) if joint == "n"
    ));
    // lower > upper.
    let joint =
        rev("bad", "l0", "l1").replace("lower=\"-1\" upper=\"1\"", "lower=\"1\" upper=\"-1\"");
    assert!(matches!(
        RobotModel::from_urdf_str(&urdf(2, &joint)),
        Err(Error::InvalidLimits { joint, .. }) if joint == "bad"
    ));
    // A model that is not a Nextage.
    let e = Nextage::from_urdf_str(&urdf(2, &rev("j", "l0", "l1"))).unwrap_err();
    assert!(matches!(e, Error::NotNextage(_)), "{e:?}");
}

#[test]
fn unknown_joint_names_are_errors() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    assert!(matches!(m.joint("RARM_JOINT9"), Err(Error::UnknownJoint(n)) if n == "RARM_JOINT9"));
    assert!(matches!(m.dof_index("ELBOW"), Err(Error::UnknownJoint(_))));
    assert!(matches!(
        m.dof_index("RARM_TOOL_JOINT"),
        Err(Error::FixedJoint(_))
    ));
    assert!(matches!(
        m.position_from_named(&[("CHEST_JOINT0", 0.1), ("WRIST", 0.0)]),
        Err(Error::UnknownJoint(n)) if n == "WRIST"
    ));
    let q = m.position_from_named(&[("CHEST_JOINT0", 0.1)]).unwrap();
    assert_eq!(q[m.dof_index("CHEST_JOINT0").unwrap()], 0.1);
    let mut j = nextage::NextageJoints::default();
    assert!(matches!(
        j.set("RARM_JOINT6", 0.0),
        Err(Error::UnknownJoint(_))
    ));
    assert!(matches!(j.set("HAND", 0.0), Err(Error::UnknownJoint(_))));
    j.set("LARM_JOINT4", 0.25).unwrap();
    assert_eq!(j.larm[4], 0.25);
}

#[test]
fn nan_angles_are_errors() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let mut q = m.zero_position();
    q[4] = f64::NAN;
    let e = m.forward_kinematics(&q).unwrap_err();
    assert!(
        matches!(&e, Error::NonFiniteAngle { joint, .. } if joint == "LARM_JOINT1"),
        "{e:?}"
    );
    assert!(e.to_string().contains("LARM_JOINT1"));
    let c = m.chain("CHEST_JOINT0_Link", "RARM_TOOL_Link").unwrap();
    let bad = [0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0];
    assert!(
        matches!(c.forward(&bad), Err(Error::NonFiniteAngle { joint, .. }) if joint == "RARM_JOINT2")
    );
    assert!(matches!(
        c.jacobian(&bad),
        Err(Error::NonFiniteAngle { .. })
    ));
    let target = nextage::IkTarget::Position(nalgebra::Point3::new(0.3, -0.2, 0.0));
    assert!(matches!(
        c.solve_ik(&target, &bad, &Default::default()),
        Err(Error::NonFiniteAngle { .. })
    ));
    assert!(matches!(
        c.forward(&[f64::INFINITY; 6]),
        Err(Error::NonFiniteAngle { .. })
    ));
    assert!(matches!(
        m.position_from_named(&[("CHEST_JOINT0", f64::NAN)]),
        Err(Error::NonFiniteAngle { .. })
    ));
    // Wrong lengths.
    assert!(matches!(
        c.forward(&[0.0; 5]),
        Err(Error::DimensionMismatch {
            expected: 6,
            got: 5,
            ..
        })
    ));
    assert!(matches!(
        m.forward_kinematics(&[0.0; 3]),
        Err(Error::DimensionMismatch { .. })
    ));
}

#[test]
fn invalid_ik_inputs_are_errors() {
    let m = RobotModel::from_urdf_file(fixture()).unwrap();
    let c = m.chain("CHEST_JOINT0_Link", "RARM_TOOL_Link").unwrap();
    let seed = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0];
    let t = nextage::IkTarget::Position(nalgebra::Point3::new(f64::NAN, 0.0, 0.0));
    assert!(matches!(
        c.solve_ik(&t, &seed, &Default::default()),
        Err(Error::InvalidTarget(_))
    ));
    let t = nextage::IkTarget::Position(nalgebra::Point3::new(0.3, -0.2, 0.0));
    let opts = nextage::IkOptions {
        damping: -1.0,
        ..Default::default()
    };
    assert!(matches!(
        c.solve_ik(&t, &seed, &opts),
        Err(Error::InvalidParameter {
            name: "damping",
            ..
        })
    ));
    let opts = nextage::IkOptions {
        weights: [1.0, 1.0, f64::NAN, 1.0, 1.0, 1.0],
        ..Default::default()
    };
    assert!(matches!(
        c.solve_ik(&t, &seed, &opts),
        Err(Error::InvalidParameter {
            name: "weights",
            ..
        })
    ));
}
