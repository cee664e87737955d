//! Success judged from the cloth.

mod common;

use common::{perform, world_at};
use foldsim::nextage::Arm;
use foldsim::{
    record::{record_sequence, RecordOptions},
    test_positions, training_positions, Error, FoldLine, Judge, Slip, SlipMode, Snapshot, Subtask,
    SuccessCriteria,
};

#[test]
fn jittered_demonstrations_succeed() {
    for (k, p) in test_positions().iter().enumerate() {
        let mut world = world_at(p);
        let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
        let order = if k % 2 == 0 {
            [Subtask::A, Subtask::B, Subtask::C, Subtask::D]
        } else {
            [Subtask::B, Subtask::A, Subtask::C, Subtask::E]
        };
        for (i, s) in order.into_iter().enumerate() {
            let start = world.snapshot();
            perform(&mut world, s, Some(100 + 10 * k as u64 + i as u64));
            let v = judge.subtask(s, &start, &world.snapshot()).unwrap();
            let c = v.comparison.unwrap();
            assert!(v.success, "{} {s}: {:?}", p.label, v.reason);
            assert!(
                c.iou > 0.85 && c.moved_displacement < 0.01,
                "{} {s}: {c:?}",
                p.label
            );
        }
    }
}

#[test]
fn wrong_missing_and_partial_folds_fail() {
    let p = &test_positions()[1];
    let mut world = world_at(p);
    let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
    let flat = world.snapshot();
    // Nothing done.
    let v = judge.subtask(Subtask::A, &flat, &flat).unwrap();
    assert!(!v.success);
    assert!(v.reason.unwrap().contains("from the reference"));
    // A slip that holds nothing.
    world.inject_slip(Slip {
        arm: Some(Arm::Left),
        mode: SlipMode::HoldNothing,
    });
    perform(&mut world, Subtask::A, Some(1));
    assert!(
        !judge
            .subtask(Subtask::A, &flat, &world.snapshot())
            .unwrap()
            .success
    );
    // An early release.
    world.reset(p).unwrap();
    world.inject_slip(Slip {
        arm: None,
        mode: SlipMode::ReleaseAfter { steps: 20 },
    });
    perform(&mut world, Subtask::A, Some(1));
    let v = judge.subtask(Subtask::A, &flat, &world.snapshot()).unwrap();
    assert!(!v.success, "{v:?}");
    // The other sleeve.
    world.reset(p).unwrap();
    perform(&mut world, Subtask::B, Some(1));
    assert!(
        !judge
            .subtask(Subtask::A, &flat, &world.snapshot())
            .unwrap()
            .success
    );
    // E where D was asked for.
    world.reset(p).unwrap();
    for s in [Subtask::A, Subtask::B, Subtask::C] {
        perform(&mut world, s, Some(2));
    }
    let before_half = world.snapshot();
    perform(&mut world, Subtask::E, Some(2));
    let v = judge
        .subtask(Subtask::D, &before_half, &world.snapshot())
        .unwrap();
    assert!(!v.success);
    assert!(v.comparison.unwrap().iou < 0.5, "{v:?}");
    assert!(
        judge
            .subtask(Subtask::E, &before_half, &world.snapshot())
            .unwrap()
            .success
    );
}

#[test]
fn the_tolerances_take_a_sloppy_fold_but_not_a_wrong_one() {
    let world = world_at(&training_positions()[1]);
    let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
    let start = world.snapshot();
    let lm = *start.cloth.landmarks();
    let pos = |i: usize| start.cloth.positions()[i];
    let seam =
        FoldLine::through(pos(lm.left_seam[0]), pos(lm.left_seam[1]), pos(lm.centre)).unwrap();
    let fold_at = |offset: f64| {
        let mut c = start.cloth.clone();
        let line = FoldLine {
            point: [seam.point[0], seam.point[1] - offset],
            normal: seam.normal,
        };
        c.fold(&line);
        Snapshot {
            cloth: c,
            holding: [false; 2],
            step: 0,
        }
    };
    for (offset, ok) in [
        (0.0, true),
        (0.008, true),
        (-0.008, true),
        (0.03, false),
        (-0.03, false),
    ] {
        let v = judge.subtask(Subtask::A, &start, &fold_at(offset)).unwrap();
        assert_eq!(v.success, ok, "fold line {offset} m off the seam: {v:?}");
    }
    // Still holding at the end is not done.
    let mut held = fold_at(0.0);
    held.holding = [false, true];
    let v = judge.subtask(Subtask::A, &start, &held).unwrap();
    assert!(!v.success && v.reason.unwrap().contains("holds"));
}

#[test]
fn a_trial_succeeds_when_all_four_subtasks_do_in_order() {
    let p = &test_positions()[4];
    let mut world = world_at(p);
    let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
    let opts = RecordOptions {
        instruction_steps: 20,
        frames: false,
    };
    let order = [Subtask::B, Subtask::A, Subtask::C, Subtask::E];
    let rec = record_sequence(&mut world, "pattern4", &order, p, 9, &opts).unwrap();
    let mut snaps: Vec<Snapshot> = rec.subtasks.iter().map(|s| s.start.clone()).collect();
    snaps.push(rec.subtasks[3].end.clone());
    let v = judge.trial(&order, &snaps).unwrap();
    assert!(v.success, "{v:?}");
    assert_eq!(v.completed, 4);

    // A slip in the second subtask fails the trial there.
    world.reset(p).unwrap();
    let mut snaps = vec![world.snapshot()];
    for (k, s) in order.into_iter().enumerate() {
        if k == 1 {
            world.inject_slip(Slip {
                arm: None,
                mode: SlipMode::HoldNothing,
            });
        }
        perform(&mut world, s, Some(k as u64));
        snaps.push(world.snapshot());
    }
    let v = judge.trial(&order, &snaps).unwrap();
    assert!(!v.success);
    assert_eq!(v.completed, 1);
    assert!(!v.subtasks[1].success);

    let e = judge.trial(&order, &snaps[..3]).unwrap_err();
    assert!(
        matches!(
            e,
            Error::SnapshotCount {
                expected: 5,
                got: 3,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn repeating_a_slipped_subtask_recovers_the_outcome() {
    let p = &test_positions()[0];
    let mut world = world_at(p);
    let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
    let start = world.snapshot();
    perform(&mut world, Subtask::B, Some(1));
    world.inject_slip(Slip {
        arm: Some(Arm::Left),
        mode: SlipMode::HoldNothing,
    });
    perform(&mut world, Subtask::A, Some(2));
    let order = [Subtask::B, Subtask::A, Subtask::C, Subtask::E];
    let mut unrecovered = world.clone();
    for s in [Subtask::C, Subtask::E] {
        perform(&mut unrecovered, s, Some(3));
    }
    assert!(
        !judge
            .outcome(&order, &start, &unrecovered.snapshot())
            .unwrap()
            .success
    );
    perform(&mut world, Subtask::A, Some(4)); // the instruction is given again
    for s in [Subtask::C, Subtask::E] {
        perform(&mut world, s, Some(5));
    }
    let v = judge.outcome(&order, &start, &world.snapshot()).unwrap();
    assert!(v.success, "{v:?}");
}

#[test]
fn a_state_the_demonstrator_cannot_fold_from_is_a_failure_not_an_error() {
    // Folding in half first lays the body's left side onto its right side:
    // the landmarks of the bottom fold coincide.
    let mut world = world_at(&test_positions()[2]);
    let mut judge = Judge::for_world(&world, SuccessCriteria::default()).unwrap();
    perform(&mut world, Subtask::D, Some(1));
    let s = world.snapshot();
    let v = judge.subtask(Subtask::C, &s, &s).unwrap();
    assert!(!v.success && v.comparison.is_none(), "{v:?}");
    assert!(v.reason.unwrap().starts_with("no reference"));
}

#[test]
fn bad_criteria_are_refused() {
    let world = world_at(&training_positions()[0]);
    let bad = SuccessCriteria {
        min_iou: 1.5,
        ..SuccessCriteria::default()
    };
    assert!(matches!(
        Judge::for_world(&world, bad),
        Err(Error::InvalidConfig { .. })
    ));
}
