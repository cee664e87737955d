//! The cell's physics: grasps, misses, slips, and bad commands.

mod common;

use common::{dist, perform, play, world_at};
use foldsim::nextage::Arm;
use foldsim::{
    home_joints, test_positions, training_positions, Cloth, Error, GraspEventKind, ShirtPosition,
    Slip, SlipChance, SlipMode, Subtask, World, WorldConfig,
};

#[test]
fn a_grasp_far_from_the_cloth_changes_nothing() {
    let p = &training_positions()[0];
    let mut world = world_at(p);
    let before = world.cloth().clone();
    // Plan the sleeve fold for a shirt lying 10 cm further left, and play it
    // on the real one: the gripper closes 10 cm beside the sleeve.
    let ghost = Cloth::new(
        &world.config().shirt,
        &ShirtPosition::new("ghost", p.x, p.y + 0.10),
    )
    .unwrap();
    let demo = world.demonstrator().plan(Subtask::A, &ghost, None).unwrap();
    play(&mut world, &demo);
    assert_eq!(world.cloth(), &before);
    let kinds: Vec<_> = world.events().iter().map(|e| e.kind).collect();
    assert!(
        matches!(kinds.as_slice(), [GraspEventKind::Missed { distance, .. }] if *distance > 0.05),
        "{kinds:?}"
    );
}

#[test]
fn a_grasp_closed_too_high_changes_nothing() {
    let mut world = world_at(&test_positions()[1]);
    let before = world.cloth().clone();
    let mut demo = world
        .demonstrator()
        .plan(Subtask::B, world.cloth(), Some(4))
        .unwrap();
    // Close at the pre-grasp point, 6 cm above the sleeve, and keep it closed
    // through the descent and the fold.
    let b = demo.phases.boundaries();
    for g in &mut demo.grippers[b[1]..b[5]] {
        g[Arm::Right.index()] = 1.0;
    }
    play(&mut world, &demo);
    assert_eq!(world.cloth(), &before);
    assert!(matches!(
        world.events()[0].kind,
        GraspEventKind::Missed { height, .. } if height > 0.04
    ));
}

#[test]
fn a_slip_that_holds_nothing_changes_nothing() {
    let mut world = world_at(&training_positions()[2]);
    let before = world.cloth().clone();
    world.inject_slip(Slip {
        arm: Some(Arm::Left),
        mode: SlipMode::HoldNothing,
    });
    perform(&mut world, Subtask::A, Some(9));
    assert_eq!(world.cloth(), &before);
    assert!(world.pending_slips().is_empty());
    assert_eq!(
        world.events()[0].kind,
        GraspEventKind::Slipped {
            mode: SlipMode::HoldNothing
        }
    );
    // The slip was used up: the next attempt folds.
    perform(&mut world, Subtask::A, Some(10));
    assert!(world.cloth().max_displacement(&before).unwrap() > 0.05);
}

#[test]
fn an_early_release_leaves_a_partial_fold() {
    let mut full = world_at(&training_positions()[3]);
    let start = full.cloth().clone();
    perform(&mut full, Subtask::B, None);
    let mut world = world_at(&training_positions()[3]);
    world.inject_slip(Slip {
        arm: None,
        mode: SlipMode::ReleaseAfter { steps: 14 },
    });
    perform(&mut world, Subtask::B, None);
    let partial = world.cloth();
    assert_ne!(partial, &start);
    assert!(partial.mean_displacement(full.cloth()).unwrap() > 0.003);
    let events: Vec<_> = world.events().iter().map(|e| e.kind).collect();
    assert!(matches!(events[0], GraspEventKind::Grasped { .. }));
    assert_eq!(
        events[1],
        GraspEventKind::Slipped {
            mode: SlipMode::ReleaseAfter { steps: 14 }
        }
    );
    assert_eq!(
        events.len(),
        2,
        "no release after the slip: the gripper held nothing"
    );
}

#[test]
fn the_held_cloth_follows_the_gripper_and_the_fold_stays() {
    let mut world = world_at(&test_positions()[4]);
    let demo = world
        .demonstrator()
        .plan(Subtask::A, world.cloth(), Some(2))
        .unwrap();
    let b = demo.phases.boundaries();
    let mut held = None;
    let mut after_release = None;
    for (t, (q, g)) in demo.joints.iter().zip(&demo.grippers).enumerate() {
        world.command(q, g).unwrap();
        if world.holding(Arm::Left) {
            let tool = world.tool_points()[Arm::Left.index()];
            let near =
                *held.get_or_insert_with(|| world.cloth().nearest([tool[0], tool[1]]).unwrap().0);
            // The reflection takes the grasp start onto the gripper.
            // The reflection takes the grasp start onto the gripper, so the
            // particle nearest the grasp stays as near the gripper (up to
            // the first few millimetres, before the fold line passes it).
            let p = world.cloth().positions()[near];
            assert!(
                dist(p, [tool[0], tool[1]]) < 0.011,
                "step {t}: held particle {p:?} vs tool {tool:?}"
            );
            assert!(!world.held_particles(Arm::Left).is_empty());
            if t > b[3] + 5 && t < b[4] - 5 {
                assert!(
                    !world.cloth().is_resting(),
                    "the flap is lifted during the arc"
                );
            }
        } else if held.is_some() && after_release.is_none() {
            after_release = Some(world.cloth().clone());
        }
    }
    let after_release = after_release.expect("the gripper let go");
    assert!(after_release.is_resting());
    assert_eq!(
        world.cloth(),
        &after_release,
        "retreating home moves nothing"
    );
    assert!(!world.holding(Arm::Left));
}

#[test]
fn slip_chances_are_seeded() {
    let p = &training_positions()[0];
    let outcome = |seed: u64, probability: f64| -> Vec<bool> {
        let mut world = world_at(p);
        world
            .set_slip_chance(Some(SlipChance {
                probability,
                mode: SlipMode::HoldNothing,
                seed,
            }))
            .unwrap();
        (0..6)
            .map(|k| {
                world.reset(p).unwrap();
                let before = world.cloth().clone();
                perform(&mut world, Subtask::B, Some(k));
                world.cloth() == &before
            })
            .collect()
    };
    assert_eq!(outcome(1, 0.0), vec![false; 6]);
    assert_eq!(outcome(1, 1.0), vec![true; 6]);
    let a = outcome(5, 0.5);
    assert_eq!(a, outcome(5, 0.5));
    assert!(a.contains(&true) && a.contains(&false), "{a:?}");
    let mut world = world_at(p);
    assert!(matches!(
        world.set_slip_chance(Some(SlipChance {
            probability: 1.5,
            mode: SlipMode::HoldNothing,
            seed: 0
        })),
        Err(Error::InvalidConfig { .. })
    ));
}

#[test]
fn bad_commands_get_clear_errors_and_change_nothing() {
    let mut world = world_at(&training_positions()[0]);
    let home = home_joints();
    let step = world.step();
    let e = world.command(&home[..11], &[0.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ChannelCount {
                expected: 12,
                got: 11,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("expected 12 channels, got 11"));
    let e = world.command(&home, &[0.0, 0.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ChannelCount {
                expected: 2,
                got: 3,
                ..
            }
        ),
        "{e}"
    );
    let mut bad = home;
    bad[7] = f64::NAN;
    let e = world.command(&bad, &[0.0, 0.0]).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 7, .. }), "{e}");
    let e = world.command(&home, &[f64::INFINITY, 0.0]).unwrap_err();
    assert!(matches!(e, Error::NonFinite { index: 0, .. }), "{e}");
    let mut bad = home;
    bad[2] = 0.5; // RARM_JOINT2 upper limit is 0.
    let e = world.command(&bad, &[0.0, 0.0]).unwrap_err();
    assert!(
        matches!(
            e,
            Error::JointLimit {
                joint: "RARM_JOINT2",
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(world.step(), step);
    assert_eq!(world.joints(), &home);
    let mut small = vec![0u8; 10];
    let e = world.render_into(&mut small).unwrap_err();
    assert!(
        matches!(
            e,
            Error::ImageSize {
                expected: 37632,
                got: 10,
                ..
            }
        ),
        "{e}"
    );
    // Gripper commands are clamped into [0, 1].
    world.command(&home, &[1.7, -0.2]).unwrap();
    assert_eq!(world.grippers(), &[1.0, 0.0]);
}

#[test]
fn unknown_subtasks_are_named() {
    let e = "F".parse::<Subtask>().unwrap_err();
    assert!(matches!(&e, Error::UnknownSubtask(s) if s == "F"));
    assert!(e.to_string().contains("unknown subtask 'F'"));
    assert_eq!(
        Subtask::parse_sequence("B-A-C-E").unwrap(),
        vec![Subtask::B, Subtask::A, Subtask::C, Subtask::E]
    );
    assert_eq!(Subtask::parse_sequence("abcd").unwrap()[3], Subtask::D);
    assert!(matches!(Subtask::parse_sequence("A-B-X"), Err(Error::UnknownSubtask(s)) if s == "X"));
    assert!(matches!(
        Subtask::parse_sequence(""),
        Err(Error::EmptySequence(_))
    ));
}

#[test]
fn positions_out_of_reach_are_refused() {
    let config = WorldConfig::default();
    let far = ShirtPosition::new("far", 0.48, 0.0);
    let e = World::new(config.clone(), &far).unwrap_err();
    assert!(
        matches!(&e, Error::OutOfReach { position, .. } if position == "far"),
        "{e}"
    );
    assert!(e.to_string().contains("out of reach"), "{e}");
    let aside = ShirtPosition::new("aside", 0.30, 0.12);
    assert!(matches!(
        World::new(config.clone(), &aside),
        Err(Error::OutOfReach { .. })
    ));
    let off = ShirtPosition::new("off the table", 0.95, 0.0);
    assert!(matches!(
        World::new(config.clone(), &off),
        Err(Error::InvalidPosition { .. })
    ));
    let nan = ShirtPosition::new("nan", f64::NAN, 0.0);
    assert!(matches!(
        World::new(config.clone(), &nan),
        Err(Error::InvalidPosition { .. })
    ));
    let twisted = ShirtPosition::new("twisted", 0.30, 0.0).with_yaw(1.0);
    assert!(matches!(
        World::new(config.clone(), &twisted),
        Err(Error::InvalidPosition { .. })
    ));
    // Without the check the shirt can be put anywhere on the table.
    let mut world = world_at(&training_positions()[0]);
    world.reset_unchecked(&far).unwrap();
    assert!(world.reset(&far).is_err());
}

#[test]
fn a_small_rotation_is_handled() {
    let p = ShirtPosition::new("rotated", 0.30, 0.0).with_yaw(0.15);
    let mut world = world_at(&p);
    for s in [Subtask::A, Subtask::B, Subtask::C, Subtask::E] {
        let before = world.cloth().clone();
        perform(&mut world, s, Some(1));
        assert!(
            world.cloth().max_displacement(&before).unwrap() > 0.04,
            "{s} folded"
        );
    }
}

#[test]
fn reset_lays_the_shirt_flat_again() {
    let p = &training_positions()[1];
    let mut world = world_at(p);
    let flat = world.cloth().clone();
    perform(&mut world, Subtask::C, Some(3));
    assert_ne!(world.cloth(), &flat);
    world.reset(p).unwrap();
    assert_eq!(world.cloth(), &flat);
    assert_eq!(world.joints(), &home_joints());
    assert!(world.events().is_empty());
    let snap = world.snapshot();
    perform(&mut world, Subtask::A, Some(3));
    let after_a = world.snapshot();
    world.reset_to(&snap).unwrap();
    assert_eq!(world.cloth(), &flat);
    world.reset_to(&after_a).unwrap();
    assert_eq!(world.cloth(), &after_a.cloth);
}
