//! The step-by-step timeline of one pattern.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::instruction::{Cue, Instruction, InstructionWindow, Vocabulary};
use crate::task::Phase;

/// One subtask as placed in a schedule.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Segment {
    /// Subtask name.
    pub subtask: String,
    /// Instruction given during its instruction phase.
    pub instruction: Instruction,
    /// Steps of the instruction phase.
    pub instruction_steps: usize,
    /// Steps of the behaviour phase.
    pub behaviour_steps: usize,
}

impl Segment {
    /// Total steps of the segment.
    pub fn steps(&self) -> usize {
        self.instruction_steps + self.behaviour_steps
    }
}

/// Where a step of a schedule falls.
#[derive(Clone, Debug, PartialEq)]
pub struct StepInfo<'a> {
    /// The step asked about.
    pub step: usize,
    /// Position of the subtask in the pattern (0-based).
    pub position: usize,
    /// Subtask name.
    pub subtask: &'a str,
    /// Instruction or behaviour phase.
    pub phase: Phase,
    /// Step counted from the start of the phase.
    pub step_in_phase: usize,
    /// Step counted from the start of the subtask.
    pub step_in_subtask: usize,
    /// The subtask's instruction (whether or not it is on at this step).
    pub instruction: &'a Instruction,
    /// One-hot position of that instruction.
    pub instruction_index: usize,
    /// Instruction amplitude at this step: 0 in the behaviour phase and
    /// outside the window.
    pub amplitude: f32,
}

impl StepInfo<'_> {
    /// The instruction that is on at this step, if any.
    pub fn cue(&self) -> Option<Cue> {
        (self.amplitude > 0.0).then(|| Cue {
            instruction: self.instruction.clone(),
            index: self.instruction_index,
            amplitude: self.amplitude,
        })
    }
}

/// The timeline of a pattern: answers, for any step `t`, which subtask and
/// phase it is in, the step within them, and the instruction vector.
///
/// Built with [`TaskSet::schedule`](crate::TaskSet::schedule) or
/// [`Schedule::new`]. Serialises to JSON (with the pattern name, vocabulary,
/// window and segments) and validates when deserialised.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ScheduleSpec", into = "ScheduleSpec")]
pub struct Schedule {
    pattern: String,
    vocabulary: Vocabulary,
    window: InstructionWindow,
    segments: Vec<Segment>,
    starts: Vec<usize>,
    indices: Vec<usize>,
    len: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct ScheduleSpec {
    pattern: String,
    vocabulary: Vocabulary,
    window: InstructionWindow,
    segments: Vec<Segment>,
}

impl TryFrom<ScheduleSpec> for Schedule {
    type Error = Error;
    fn try_from(s: ScheduleSpec) -> Result<Self> {
        Schedule::new(s.pattern, s.vocabulary, s.window, s.segments)
    }
}

impl From<Schedule> for ScheduleSpec {
    fn from(s: Schedule) -> Self {
        ScheduleSpec {
            pattern: s.pattern,
            vocabulary: s.vocabulary,
            window: s.window,
            segments: s.segments,
        }
    }
}

impl Schedule {
    /// Builds a schedule from explicit segments.
    ///
    /// # Errors
    /// [`Error::Invalid`] for no segments, a phase of zero steps or a window
    /// that does not fit an instruction phase; [`Error::UnknownInstruction`]
    /// for an instruction outside the vocabulary.
    pub fn new(
        pattern: impl Into<String>,
        vocabulary: Vocabulary,
        window: InstructionWindow,
        segments: Vec<Segment>,
    ) -> Result<Self> {
        let pattern = pattern.into();
        if segments.is_empty() {
            return Err(Error::invalid(
                "schedule",
                format!("pattern '{pattern}' has no subtasks"),
            ));
        }
        let mut starts = Vec::with_capacity(segments.len());
        let mut indices = Vec::with_capacity(segments.len());
        let mut len = 0usize;
        for (i, s) in segments.iter().enumerate() {
            if s.instruction_steps == 0 || s.behaviour_steps == 0 {
                return Err(Error::invalid(
                    "schedule",
                    format!(
                        "segment {i} ('{}') needs at least one step in each phase",
                        s.subtask
                    ),
                ));
            }
            window.validate(s.instruction_steps)?;
            indices.push(vocabulary.index_of(&s.instruction)?);
            starts.push(len);
            len = len
                .checked_add(s.steps())
                .ok_or_else(|| Error::invalid("schedule", "total length overflows"))?;
        }
        Ok(Schedule {
            pattern,
            vocabulary,
            window,
            segments,
            starts,
            indices,
            len,
        })
    }

    /// Name of the pattern this schedule plays.
    pub fn pattern(&self) -> &str {
        &self.pattern
    }

    /// The instruction vocabulary (its length is the instruction width).
    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// The instruction window.
    pub fn window(&self) -> &InstructionWindow {
        &self.window
    }

    /// The subtasks in order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// First step of each subtask.
    pub fn subtask_starts(&self) -> &[usize] {
        &self.starts
    }

    /// Total number of steps (608 for a Table I pattern).
    pub fn len(&self) -> usize {
        self.len
    }

    /// Always `false`: a schedule has at least one subtask.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Where step `step` falls.
    ///
    /// # Errors
    /// [`Error::StepOutOfRange`] when `step >= len()`.
    pub fn at(&self, step: usize) -> Result<StepInfo<'_>> {
        if step >= self.len {
            return Err(Error::StepOutOfRange {
                step,
                len: self.len,
            });
        }
        let position = self.starts.partition_point(|&s| s <= step) - 1;
        let seg = &self.segments[position];
        let step_in_subtask = step - self.starts[position];
        let (phase, step_in_phase, amplitude) = if step_in_subtask < seg.instruction_steps {
            (
                Phase::Instruction,
                step_in_subtask,
                self.window.amplitude(step_in_subtask),
            )
        } else {
            (
                Phase::Behaviour,
                step_in_subtask - seg.instruction_steps,
                0.0,
            )
        };
        Ok(StepInfo {
            step,
            position,
            subtask: &seg.subtask,
            phase,
            step_in_phase,
            step_in_subtask,
            instruction: &seg.instruction,
            instruction_index: self.indices[position],
            amplitude,
        })
    }

    /// The instruction that is on at `step`, if any.
    ///
    /// # Errors
    /// [`Error::StepOutOfRange`] when `step >= len()`.
    pub fn cue(&self, step: usize) -> Result<Option<Cue>> {
        Ok(self.at(step)?.cue())
    }

    /// The instruction vector at `step` (width = vocabulary length).
    ///
    /// # Errors
    /// [`Error::StepOutOfRange`] when `step >= len()`.
    pub fn instruction_vector(&self, step: usize) -> Result<Vec<f32>> {
        let mut v = vec![0.0; self.vocabulary.len()];
        self.write_instruction(step, &mut v)?;
        Ok(v)
    }

    /// Writes the instruction vector at `step` into `out`.
    ///
    /// # Errors
    /// [`Error::StepOutOfRange`] when `step >= len()`;
    /// [`Error::ChannelCount`] when `out` is not as wide as the vocabulary.
    pub fn write_instruction(&self, step: usize, out: &mut [f32]) -> Result<()> {
        if out.len() != self.vocabulary.len() {
            return Err(Error::ChannelCount {
                context: "instruction vector".into(),
                expected: self.vocabulary.len(),
                got: out.len(),
            });
        }
        let info = self.at(step)?;
        out.fill(0.0);
        out[info.instruction_index] = info.amplitude;
        Ok(())
    }

    /// All instruction vectors, row-major `[len(), vocabulary().len()]`.
    pub fn instruction_matrix(&self) -> Vec<f32> {
        let v = self.vocabulary.len();
        let mut m = vec![0.0; self.len * v];
        for (i, seg) in self.segments.iter().enumerate() {
            for k in 0..seg.instruction_steps {
                let row = self.starts[i] + k;
                m[row * v + self.indices[i]] = self.window.amplitude(k);
            }
        }
        m
    }

    /// The steps of the subtask at `position`.
    ///
    /// # Errors
    /// [`Error::Invalid`] when there is no such position.
    pub fn subtask_range(&self, position: usize) -> Result<Range<usize>> {
        let seg = self.segment(position)?;
        let s = self.starts[position];
        Ok(s..s + seg.steps())
    }

    /// The steps of one phase of the subtask at `position`.
    ///
    /// # Errors
    /// [`Error::Invalid`] when there is no such position.
    pub fn phase_range(&self, position: usize, phase: Phase) -> Result<Range<usize>> {
        let seg = self.segment(position)?;
        let s = self.starts[position];
        Ok(match phase {
            Phase::Instruction => s..s + seg.instruction_steps,
            Phase::Behaviour => s + seg.instruction_steps..s + seg.steps(),
        })
    }

    fn segment(&self, position: usize) -> Result<&Segment> {
        self.segments.get(position).ok_or_else(|| {
            Error::invalid(
                "subtask position",
                format!(
                    "pattern '{}' has {} subtasks, position {position} asked for",
                    self.pattern,
                    self.segments.len()
                ),
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::TaskSet;

    #[test]
    fn table_one_arithmetic() {
        let t = TaskSet::table_one();
        let s = t.schedule("pattern1").unwrap();
        assert_eq!(s.len(), 608);
        assert_eq!(s.subtask_starts(), &[0, 152, 304, 456]);
        let i = s.at(0).unwrap();
        assert_eq!(
            (i.position, i.subtask, i.phase, i.step_in_phase),
            (0, "A", Phase::Instruction, 0)
        );
        let i = s.at(19).unwrap();
        assert_eq!(
            (i.phase, i.step_in_phase, i.amplitude),
            (Phase::Instruction, 19, 1.0)
        );
        let i = s.at(20).unwrap();
        assert_eq!(
            (i.phase, i.step_in_phase, i.amplitude),
            (Phase::Behaviour, 0, 0.0)
        );
        let i = s.at(151).unwrap();
        assert_eq!(
            (i.subtask, i.phase, i.step_in_phase, i.step_in_subtask),
            ("A", Phase::Behaviour, 131, 151)
        );
        let i = s.at(152).unwrap();
        assert_eq!(
            (i.position, i.subtask, i.phase),
            (1, "B", Phase::Instruction)
        );
        let i = s.at(607).unwrap();
        assert_eq!((i.position, i.subtask, i.step_in_phase), (3, "D", 131));
        assert!(matches!(
            s.at(608),
            Err(Error::StepOutOfRange {
                step: 608,
                len: 608
            })
        ));
        assert_eq!(s.instruction_vector(5).unwrap(), [1.0, 0.0, 0.0]);
        assert_eq!(s.instruction_vector(160).unwrap(), [0.0, 1.0, 0.0]);
        assert_eq!(s.instruction_vector(310).unwrap(), [0.0, 0.0, 1.0]);
        assert_eq!(s.instruction_vector(460).unwrap(), [1.0, 0.0, 0.0]);
        assert_eq!(s.instruction_vector(480).unwrap(), [0.0; 3]);
        assert_eq!(s.phase_range(2, Phase::Behaviour).unwrap(), 324..456);
        assert_eq!(s.subtask_range(3).unwrap(), 456..608);
        assert!(s.subtask_range(4).is_err());
        let mut short = [0.0; 2];
        assert!(matches!(
            s.write_instruction(0, &mut short),
            Err(Error::ChannelCount { .. })
        ));
    }

    #[test]
    fn matrix_matches_per_step_vectors() {
        let w = InstructionWindow::new(3, 10).with_cosine_ramp(2);
        let segs = vec![
            Segment {
                subtask: "X".into(),
                instruction: Instruction::UP,
                instruction_steps: 15,
                behaviour_steps: 7,
            },
            Segment {
                subtask: "Y".into(),
                instruction: Instruction::LEFT,
                instruction_steps: 13,
                behaviour_steps: 1,
            },
        ];
        let s = Schedule::new("p", Vocabulary::default(), w, segs).unwrap();
        assert_eq!(s.len(), 36);
        let m = s.instruction_matrix();
        for t in 0..s.len() {
            assert_eq!(
                &m[t * 3..t * 3 + 3],
                s.instruction_vector(t).unwrap().as_slice(),
                "step {t}"
            );
        }
        assert_eq!(s.instruction_vector(2).unwrap(), [0.0; 3]);
        assert_eq!(s.instruction_vector(13).unwrap(), [0.0; 3]);
        assert!(s.cue(5).unwrap().unwrap().amplitude == 1.0);
        let json = serde_json::to_string(&s).unwrap();
        let back: Schedule = serde_json::from_str(&json).unwrap();
        assert_eq!(back, s);
        let bad = json.replace("\"instruction_steps\":13", "\"instruction_steps\":12");
        assert!(serde_json::from_str::<Schedule>(&bad).is_err());
    }
}
