//! Schedule arithmetic against a brute-force timeline.

use proptest::prelude::*;
use sequencer::{
    Error, Instruction, InstructionWindow, Phase, Schedule, Segment, TaskSet, Vocabulary,
};

/// Expands segments into one (position, phase, step_in_phase) per step.
fn brute(segments: &[Segment]) -> Vec<(usize, Phase, usize)> {
    let mut v = Vec::new();
    for (i, s) in segments.iter().enumerate() {
        v.extend((0..s.instruction_steps).map(|k| (i, Phase::Instruction, k)));
        v.extend((0..s.behaviour_steps).map(|k| (i, Phase::Behaviour, k)));
    }
    v
}

fn segments() -> impl Strategy<Value = (InstructionWindow, Vec<Segment>)> {
    (1usize..6, 0usize..4, 0usize..3).prop_flat_map(|(len, start, ramp)| {
        let w = InstructionWindow::new(start, len.max(2 * ramp)).with_cosine_ramp(ramp);
        let min_instr = w.end();
        let seg = (min_instr..min_instr + 5, 1usize..20, 0usize..3).prop_map(|(i, b, k)| Segment {
            subtask: format!("S{k}"),
            instruction: [Instruction::RIGHT, Instruction::LEFT, Instruction::UP][k].clone(),
            instruction_steps: i,
            behaviour_steps: b,
        });
        (Just(w), prop::collection::vec(seg, 1..6))
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn matches_brute_force((w, segs) in segments()) {
        let s = Schedule::new("p", Vocabulary::default(), w, segs.clone()).unwrap();
        let want = brute(&segs);
        prop_assert_eq!(s.len(), want.len());
        let m = s.instruction_matrix();
        for (t, &(pos, phase, k)) in want.iter().enumerate() {
            let info = s.at(t).unwrap();
            prop_assert_eq!((info.position, info.phase, info.step_in_phase), (pos, phase, k));
            prop_assert_eq!(info.subtask, segs[pos].subtask.as_str());
            let amp = if phase == Phase::Instruction { w.amplitude(k) } else { 0.0 };
            let mut v = vec![0.0f32; 3];
            v[info.instruction_index] = amp;
            prop_assert_eq!(&s.instruction_vector(t).unwrap(), &v);
            prop_assert_eq!(&m[t * 3..t * 3 + 3], v.as_slice());
            let r = s.subtask_range(pos).unwrap();
            prop_assert!(r.contains(&t));
            prop_assert_eq!(t - r.start, info.step_in_subtask);
            prop_assert!(s.phase_range(pos, phase).unwrap().contains(&t));
        }
        let out_of_range = matches!(s.at(s.len()), Err(Error::StepOutOfRange { .. }));
        prop_assert!(out_of_range);
        prop_assert!(s.instruction_vector(usize::MAX).is_err());
    }
}

#[test]
fn all_table_one_patterns_are_608_steps() {
    let t = TaskSet::table_one();
    for p in t.patterns() {
        let s = t.schedule(&p.name).unwrap();
        assert_eq!(s.len(), 608, "{}", p.name);
        let on: usize = (0..608).filter(|&k| s.cue(k).unwrap().is_some()).count();
        assert_eq!(on, 80, "{}: 4 phases of 20 steps", p.name);
        for (i, seg) in s.segments().iter().enumerate() {
            let start = s.subtask_starts()[i];
            let cue = s.cue(start).unwrap().unwrap();
            assert_eq!(cue.instruction, seg.instruction);
            assert_eq!(s.at(start).unwrap().subtask, p.steps[i].subtask);
        }
    }
}

#[test]
fn configurable_window_with_ramp() {
    let w = InstructionWindow::new(5, 10).with_cosine_ramp(3);
    let t = TaskSet::new(
        Vocabulary::default(),
        w,
        TaskSet::table_one().subtasks().to_vec(),
        TaskSet::table_one().patterns().to_vec(),
    )
    .unwrap();
    let s = t.schedule("pattern3").unwrap(); // B-A-C-D: B first (Left)
    let left: Vec<f32> = (0..20)
        .map(|k| s.instruction_vector(k).unwrap()[1])
        .collect();
    assert_eq!(&left[..5], &[0.0; 5]);
    assert!(left[5] > 0.0 && left[5] < left[6] && left[6] < left[7] && left[7] < 1.0);
    assert_eq!(&left[8..12], &[1.0; 4]);
    assert!((left[12] - left[7]).abs() < 1e-6 && (left[14] - left[5]).abs() < 1e-6);
    assert_eq!(&left[15..], &[0.0; 5]);
    // JSON keeps the window.
    let back = TaskSet::from_json(&t.to_json()).unwrap();
    assert_eq!(back.window(), &w);
}

#[test]
fn other_vocabularies_work() {
    let v = Vocabulary::new(["Grasp", "Release", "Push", "Wait"]).unwrap();
    let segs = vec![Segment {
        subtask: "x".into(),
        instruction: Instruction::new("Push"),
        instruction_steps: 4,
        behaviour_steps: 2,
    }];
    let s = Schedule::new("q", v.clone(), InstructionWindow::full(4), segs.clone()).unwrap();
    assert_eq!(s.instruction_vector(0).unwrap(), [0.0, 0.0, 1.0, 0.0]);
    let mut bad = segs;
    bad[0].instruction = Instruction::RIGHT;
    let e = Schedule::new("q", v, InstructionWindow::full(4), bad).unwrap_err();
    assert!(e.to_string().contains("unknown instruction 'Right'"), "{e}");
}
