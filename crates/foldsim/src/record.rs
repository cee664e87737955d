//! Recording demonstrations: joint angles, gripper commands and camera
//! frames for whole sequences of subtasks, and the paper's data sets.

use nextage::DUAL_ARM_DOF;
use serde::{Deserialize, Serialize};

use crate::demo::{home_joints, PlannedGrasp};
use crate::error::{Error, Result};
use crate::shirt::{test_positions, training_positions, ShirtPosition};
use crate::subtask::Subtask;
use crate::world::{GraspEvent, Snapshot, World};

/// What to record.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RecordOptions {
    /// Steps of the instruction phase recorded before each behaviour phase,
    /// with the robot held at home (default 20). With 0 only the behaviour
    /// phase is recorded.
    pub instruction_steps: usize,
    /// Whether to render a camera frame at every step. Default true.
    pub frames: bool,
}

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            instruction_steps: 20,
            frames: true,
        }
    }
}

/// One recorded subtask: the instruction phase (held at home) then the
/// demonstration, one row per step. The observation at step `t` is the
/// state after the command of step `t`.
#[derive(Debug, Clone, PartialEq)]
pub struct SubtaskRecord {
    /// The subtask.
    pub subtask: Subtask,
    /// The seed of the demonstration's variation (`None`: nominal).
    pub seed: Option<u64>,
    /// Steps of the instruction phase at the start of the record.
    pub instruction_steps: usize,
    /// Joint angles, `[steps, 12]` row-major (rad).
    pub joints: Vec<f64>,
    /// Gripper commands, `[steps, 2]` row-major.
    pub grippers: Vec<f64>,
    /// Camera frames, `[steps, height, width, 3]` RGB8, if recorded.
    pub frames: Option<Vec<u8>>,
    /// The state before the subtask.
    pub start: Snapshot,
    /// The state after it.
    pub end: Snapshot,
    /// Where the demonstrator grasped and released.
    pub grasps: Vec<PlannedGrasp>,
    /// What the grippers did.
    pub events: Vec<GraspEvent>,
}

impl SubtaskRecord {
    /// Number of steps.
    pub fn steps(&self) -> usize {
        self.joints.len() / DUAL_ARM_DOF
    }
}

/// One recorded sequence of subtasks at one shirt position.
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceRecord {
    /// The pattern's name.
    pub name: String,
    /// Where the shirt lay.
    pub position: ShirtPosition,
    /// The sequence's seed.
    pub seed: u64,
    /// Frame width (px).
    pub width: u32,
    /// Frame height (px).
    pub height: u32,
    /// The subtasks, in order.
    pub subtasks: Vec<SubtaskRecord>,
}

impl SequenceRecord {
    /// Total number of steps.
    pub fn steps(&self) -> usize {
        self.subtasks.iter().map(SubtaskRecord::steps).sum()
    }

    /// The subtask order.
    pub fn order(&self) -> Vec<Subtask> {
        self.subtasks.iter().map(|s| s.subtask).collect()
    }

    /// The frame of step `t` of the whole sequence, if frames were
    /// recorded.
    pub fn frame(&self, mut t: usize) -> Option<&[u8]> {
        let len = self.width as usize * self.height as usize * 3;
        for s in &self.subtasks {
            if t < s.steps() {
                return s.frames.as_ref().map(|f| &f[t * len..(t + 1) * len]);
            }
            t -= s.steps();
        }
        None
    }
}

/// A 64-bit mix (SplitMix64's finaliser), for deriving seeds.
pub fn mix_seed(a: u64, b: u64) -> u64 {
    let mut z = a ^ b.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Records one subtask from the world's current state: the instruction
/// phase at home (grippers open), then the demonstration planned from the
/// cloth as it is now (`seed: None` for the nominal motion).
///
/// # Errors
/// [`Error::OutOfReach`] when the demonstration cannot be planned.
pub fn record_subtask(
    world: &mut World,
    subtask: Subtask,
    seed: Option<u64>,
    options: &RecordOptions,
) -> Result<SubtaskRecord> {
    let start = world.snapshot();
    let demo = world.demonstrator().plan(subtask, world.cloth(), seed)?;
    let steps = options.instruction_steps + demo.len();
    let frame_len = world.config().camera.frame_len();
    let mut joints = Vec::with_capacity(steps * DUAL_ARM_DOF);
    let mut grippers = Vec::with_capacity(steps * 2);
    let mut frames = options.frames.then(|| vec![0u8; steps * frame_len]);
    let home = home_joints();
    world.take_events();
    for t in 0..steps {
        let (q, g) = if t < options.instruction_steps {
            (&home, &[0.0, 0.0])
        } else {
            let k = t - options.instruction_steps;
            (&demo.joints[k], &demo.grippers[k])
        };
        world.command(q, g)?;
        joints.extend_from_slice(q);
        grippers.extend_from_slice(g);
        if let Some(f) = frames.as_mut() {
            world.render_into(&mut f[t * frame_len..(t + 1) * frame_len])?;
        }
    }
    Ok(SubtaskRecord {
        subtask,
        seed,
        instruction_steps: options.instruction_steps,
        joints,
        grippers,
        frames,
        start,
        end: world.snapshot(),
        grasps: demo.grasps,
        events: world.take_events(),
    })
}

/// Records a sequence: lays the shirt at `position`, then records each
/// subtask in order, with seeds [`mix_seed`]`(seed, k)` for the `k`-th.
///
/// # Errors
/// [`Error::EmptySequence`] for no subtasks, and as [`World::reset`] and
/// [`record_subtask`].
pub fn record_sequence(
    world: &mut World,
    name: &str,
    subtasks: &[Subtask],
    position: &ShirtPosition,
    seed: u64,
    options: &RecordOptions,
) -> Result<SequenceRecord> {
    if subtasks.is_empty() {
        return Err(Error::EmptySequence(name.to_owned()));
    }
    world.reset(position)?;
    let mut out = Vec::with_capacity(subtasks.len());
    for (k, &s) in subtasks.iter().enumerate() {
        out.push(record_subtask(
            world,
            s,
            Some(mix_seed(seed, k as u64)),
            options,
        )?);
    }
    let c = world.config().camera;
    Ok(SequenceRecord {
        name: name.to_owned(),
        position: position.clone(),
        seed,
        width: c.width,
        height: c.height,
        subtasks: out,
    })
}

/// One sequence to record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SequenceSpec {
    /// The pattern's name.
    pub name: String,
    /// The subtasks, in order.
    pub subtasks: Vec<Subtask>,
    /// Where the shirt lies.
    pub position: ShirtPosition,
    /// The sequence's seed.
    pub seed: u64,
}

/// A list of sequences to record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetPlan {
    /// The sequences, in order.
    pub sequences: Vec<SequenceSpec>,
}

/// Table I of the paper as subtask orders: training patterns 1-3
/// (A-B-C-D, A-B-C-E, B-A-C-D) and test pattern 4 (B-A-C-E). The
/// `sequencer` crate holds the task definition itself; this copy lets the
/// simulator's benchmark and tests run without it.
pub const TABLE_ONE: [(&str, [Subtask; 4], bool); 4] = [
    (
        "pattern1",
        [Subtask::A, Subtask::B, Subtask::C, Subtask::D],
        true,
    ),
    (
        "pattern2",
        [Subtask::A, Subtask::B, Subtask::C, Subtask::E],
        true,
    ),
    (
        "pattern3",
        [Subtask::B, Subtask::A, Subtask::C, Subtask::D],
        true,
    ),
    (
        "pattern4",
        [Subtask::B, Subtask::A, Subtask::C, Subtask::E],
        false,
    ),
];

impl DatasetPlan {
    /// Every pattern at every position, pattern-major, sequence `(i, j)`
    /// (pattern `i`, position `j`) seeded with
    /// `mix_seed(mix_seed(base_seed, i), j)`.
    pub fn cross(
        patterns: &[(String, Vec<Subtask>)],
        positions: &[ShirtPosition],
        base_seed: u64,
    ) -> DatasetPlan {
        let mut sequences = Vec::new();
        for (i, (name, subtasks)) in patterns.iter().enumerate() {
            for (j, p) in positions.iter().enumerate() {
                sequences.push(SequenceSpec {
                    name: name.clone(),
                    subtasks: subtasks.clone(),
                    position: p.clone(),
                    seed: mix_seed(mix_seed(base_seed, i as u64), j as u64),
                });
            }
        }
        DatasetPlan { sequences }
    }

    /// The paper's training set: patterns 1-3 of [`TABLE_ONE`] at the four
    /// [`training_positions`] (12 sequences).
    pub fn paper_training(base_seed: u64) -> DatasetPlan {
        let patterns: Vec<_> = TABLE_ONE
            .iter()
            .filter(|p| p.2)
            .map(|p| (p.0.to_owned(), p.1.to_vec()))
            .collect();
        DatasetPlan::cross(&patterns, &training_positions(), base_seed)
    }

    /// The test references: pattern 4 at the six [`test_positions`]
    /// (seeded apart from the training set).
    pub fn paper_test(base_seed: u64) -> DatasetPlan {
        let patterns: Vec<_> = TABLE_ONE
            .iter()
            .filter(|p| !p.2)
            .map(|p| (p.0.to_owned(), p.1.to_vec()))
            .collect();
        DatasetPlan::cross(&patterns, &test_positions(), mix_seed(base_seed, 0x7e57))
    }

    /// Records every sequence in `world`.
    ///
    /// # Errors
    /// As [`record_sequence`].
    pub fn record(
        &self,
        world: &mut World,
        options: &RecordOptions,
    ) -> Result<Vec<SequenceRecord>> {
        self.sequences
            .iter()
            .map(|s| record_sequence(world, &s.name, &s.subtasks, &s.position, s.seed, options))
            .collect()
    }
}
