//! Recording sequences and the paper's data sets.

use std::collections::HashSet;

use foldsim::record::{record_sequence, RecordOptions};
use foldsim::{
    home_joints, test_positions, training_positions, CameraConfig, DatasetPlan, Error, Subtask,
    World, WorldConfig,
};

#[test]
fn a_sequence_has_608_steps_with_frames_and_holds_home_while_instructed() {
    // A small camera keeps this quick in debug builds.
    let config = WorldConfig {
        camera: CameraConfig {
            width: 24,
            height: 24,
            supersample: 1,
            ..CameraConfig::default()
        },
        ..WorldConfig::default()
    };
    let p = &training_positions()[2];
    let mut world = World::new(config, p).unwrap();
    let order = Subtask::parse_sequence("A-B-C-D").unwrap();
    let rec = record_sequence(
        &mut world,
        "pattern1",
        &order,
        p,
        42,
        &RecordOptions::default(),
    )
    .unwrap();
    assert_eq!(rec.steps(), 608);
    assert_eq!(rec.order(), order);
    let home = home_joints();
    for s in &rec.subtasks {
        assert_eq!(s.steps(), 152);
        assert_eq!(s.frames.as_ref().unwrap().len(), 152 * 24 * 24 * 3);
        for t in 0..20 {
            assert_eq!(&s.joints[t * 12..(t + 1) * 12], &home[..]);
            assert_eq!(&s.grippers[t * 2..(t + 1) * 2], &[0.0, 0.0]);
        }
        assert_eq!(
            &s.joints[151 * 12..],
            &home[..],
            "each subtask ends at home"
        );
        assert!(s
            .events
            .iter()
            .any(|e| matches!(e.kind, foldsim::GraspEventKind::Grasped { .. })));
    }
    // Frames are static while instructed and change while folding.
    let f = |t: usize| rec.frame(t).unwrap();
    assert_eq!(f(0), f(19));
    assert_ne!(f(0), f(152));
    assert!(rec.frame(608).is_none());
    // The same seed gives the same recording.
    let again = record_sequence(
        &mut world,
        "pattern1",
        &order,
        p,
        42,
        &RecordOptions::default(),
    )
    .unwrap();
    for (a, b) in again.subtasks.iter().zip(&rec.subtasks) {
        assert!(
            a.joints == b.joints && a.grippers == b.grippers,
            "same commands"
        );
        assert!(a.frames == b.frames, "same frames");
        assert!(a.end.cloth == b.end.cloth, "same cloth");
    }
    let other = record_sequence(
        &mut world,
        "pattern1",
        &order,
        p,
        43,
        &RecordOptions::default(),
    )
    .unwrap();
    assert_ne!(other.subtasks[0].joints, rec.subtasks[0].joints);
    assert!(matches!(
        record_sequence(&mut world, "empty", &[], p, 1, &RecordOptions::default()),
        Err(Error::EmptySequence(_))
    ));
}

#[test]
fn the_paper_plans_cover_table_one() {
    let train = DatasetPlan::paper_training(7);
    let test = DatasetPlan::paper_test(7);
    assert_eq!(train.sequences.len(), 12);
    assert_eq!(test.sequences.len(), 6);
    let names: HashSet<_> = train.sequences.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, HashSet::from(["pattern1", "pattern2", "pattern3"]));
    assert!(test
        .sequences
        .iter()
        .all(|s| s.name == "pattern4"
            && s.subtasks == [Subtask::B, Subtask::A, Subtask::C, Subtask::E]));
    let test_labels: Vec<_> = test
        .sequences
        .iter()
        .map(|s| s.position.label.as_str())
        .collect();
    assert_eq!(test_labels, ["p1", "p12", "p2", "p3", "p34", "p4"]);
    let seeds: HashSet<u64> = train
        .sequences
        .iter()
        .chain(&test.sequences)
        .map(|s| s.seed)
        .collect();
    assert_eq!(seeds.len(), 18, "every sequence has its own seed");
    // The between positions lie between their neighbours.
    let t = test_positions();
    let tr = training_positions();
    assert!((t[1].x - (tr[0].x + tr[1].x) / 2.0).abs() < 1e-12);
    assert!((t[4].y - (tr[2].y + tr[3].y) / 2.0).abs() < 1e-12);
}
