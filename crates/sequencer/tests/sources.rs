//! The scripted and channel-fed instruction sources.

use std::sync::mpsc;
use std::thread;
use std::time::Duration;

use sequencer::{
    ChannelSource, Cycle, EndReason, Error, Instruction, InstructionWindow, Pick, ScriptedSource,
    TaskSet, Vocabulary, Wait,
};

fn small_cycle() -> Cycle {
    // 6 + 4 steps; window on steps 2..5 of the instruction phase.
    Cycle::new(6, 4, InstructionWindow::new(2, 3)).unwrap()
}

#[test]
fn scripted_source_follows_the_schedule() {
    let tasks = TaskSet::table_one();
    let schedule = tasks.schedule("pattern2").unwrap();
    let mut src = ScriptedSource::new(schedule.clone());
    for t in 0..608 {
        assert_eq!(
            src.vector(t).unwrap(),
            schedule.instruction_vector(t).unwrap()
        );
    }
    let r = src.report();
    assert!(r.completed() && !r.ended_early() && !r.overran);
    assert_eq!(r.subtasks_reached, 4);
    assert!(matches!(
        src.instruction(608),
        Err(Error::SourceEnded {
            reason: EndReason::ScriptFinished { len: 608 },
            ..
        })
    ));
    assert!(ScriptedSource::from_pattern(&tasks, "pattern9").is_err());
}

#[test]
fn a_run_stopped_early_is_reported() {
    let mut src = ScriptedSource::from_pattern(&TaskSet::table_one(), "pattern1").unwrap();
    for t in 0..400 {
        src.instruction(t).unwrap();
    }
    let r = src.report();
    assert!(r.ended_early());
    assert_eq!(
        (r.furthest_step, r.subtasks_reached, r.pattern.as_str()),
        (Some(399), 3, "pattern1")
    );
}

#[test]
fn channel_source_latches_at_window_start() {
    let (tx, mut src) = ChannelSource::channel(Vocabulary::default(), small_cycle());
    // Nothing sent: the first cycle runs without an instruction.
    for t in 0..10 {
        assert_eq!(src.instruction(t).unwrap(), None);
    }
    tx.send(Instruction::LEFT).unwrap();
    // Steps before the window do not consume it.
    assert_eq!(src.instruction(10).unwrap(), None);
    assert_eq!(src.instruction(11).unwrap(), None);
    let c = src.instruction(12).unwrap().unwrap();
    assert_eq!(
        (c.instruction.clone(), c.index, c.amplitude),
        (Instruction::LEFT, 1, 1.0)
    );
    // Sent mid-window: used next cycle, not this one.
    tx.send(Instruction::UP).unwrap();
    assert_eq!(src.vector(13).unwrap(), [0.0, 1.0, 0.0]);
    assert_eq!(src.vector(14).unwrap(), [0.0, 1.0, 0.0]);
    assert_eq!(src.vector(15).unwrap(), [0.0; 3]);
    assert_eq!(src.vector(18).unwrap(), [0.0; 3]);
    assert_eq!(src.vector(22).unwrap(), [0.0, 0.0, 1.0]);
    assert_eq!(
        src.history(),
        &[(1, Instruction::LEFT), (2, Instruction::UP)]
    );
    // Going back to an earlier cycle is an error.
    assert!(matches!(src.instruction(3), Err(Error::Channel { .. })));
    // Closed and drained: the next window ends the source.
    drop(tx);
    assert_eq!(src.instruction(30).unwrap(), None);
    let e = src.instruction(32).unwrap_err();
    assert!(
        matches!(
            e,
            Error::SourceEnded {
                step: 32,
                reason: EndReason::Disconnected
            }
        ),
        "{e}"
    );
}

#[test]
fn pick_oldest_queues_and_latest_replaces() {
    let (tx, mut q) = ChannelSource::channel(Vocabulary::default(), small_cycle());
    for i in [Instruction::RIGHT, Instruction::LEFT, Instruction::UP] {
        tx.send(i).unwrap();
    }
    let got: Vec<_> = (0..3)
        .map(|c| q.instruction(c * 10 + 2).unwrap().unwrap().instruction)
        .collect();
    assert_eq!(
        got,
        [Instruction::RIGHT, Instruction::LEFT, Instruction::UP]
    );

    let (tx, src) = ChannelSource::channel(Vocabulary::default(), small_cycle());
    let mut l = src.with_pick(Pick::Latest);
    for i in [Instruction::RIGHT, Instruction::LEFT, Instruction::UP] {
        tx.send(i).unwrap();
    }
    assert_eq!(
        l.instruction(2).unwrap().unwrap().instruction,
        Instruction::UP
    );
    assert_eq!(l.instruction(12).unwrap(), None);
    // Messages sent before closing are still used.
    tx.send(Instruction::LEFT).unwrap();
    drop(tx);
    assert_eq!(
        l.instruction(22).unwrap().unwrap().instruction,
        Instruction::LEFT
    );
    assert!(l.instruction(32).is_err());
}

#[test]
fn a_person_typing_steers_a_blocking_source() {
    let vocab = Vocabulary::default();
    let (tx, rx) = mpsc::channel();
    let typist = {
        let vocab = vocab.clone();
        thread::spawn(move || {
            for line in ["r", "L", "up"] {
                thread::sleep(Duration::from_millis(5));
                tx.send(vocab.parse(line).unwrap()).unwrap();
            }
        })
    };
    let mut src = ChannelSource::new(vocab, Cycle::default(), rx).with_wait(Wait::Forever);
    let mut seen = Vec::new();
    for t in 0..152 * 3 {
        if let Some(c) = src.instruction(t).unwrap() {
            if seen.last() != Some(&(t / 152, c.instruction.clone())) {
                seen.push((t / 152, c.instruction));
            }
        }
    }
    typist.join().unwrap();
    assert_eq!(
        seen,
        [
            (0, Instruction::RIGHT),
            (1, Instruction::LEFT),
            (2, Instruction::UP)
        ]
    );
    // The typist is gone: a blocking source ends instead of hanging.
    assert!(matches!(
        src.instruction(152 * 3),
        Err(Error::SourceEnded { .. })
    ));
}

#[test]
fn timeout_goes_on_without_instruction() {
    let (tx, src) = ChannelSource::channel(Vocabulary::default(), small_cycle());
    let mut src = src.with_wait(Wait::Timeout(Duration::from_millis(10)));
    assert_eq!(src.instruction(2).unwrap(), None);
    assert_eq!(src.instruction(3).unwrap(), None); // same cycle: no second wait
    tx.send(Instruction::new("Down")).unwrap();
    let e = src.instruction(12).unwrap_err();
    assert!(matches!(e, Error::UnknownInstruction { .. }), "{e}");
}

#[test]
fn ramped_window_shapes_channel_cues() {
    let cycle = Cycle::new(8, 2, InstructionWindow::new(0, 8).with_cosine_ramp(2)).unwrap();
    let (tx, mut src) = ChannelSource::channel(Vocabulary::default(), cycle);
    tx.send(Instruction::UP).unwrap();
    let amps: Vec<f32> = (0..8)
        .map(|t| src.instruction(t).unwrap().unwrap().amplitude)
        .collect();
    assert!((amps[0] - 0.25).abs() < 1e-6 && amps[3] == 1.0 && (amps[7] - 0.25).abs() < 1e-6);
}
