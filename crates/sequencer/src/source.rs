//! Concrete instruction sources: one scripted from a schedule, one steered
//! at run time through a channel.
//!
//! The controller crate owns the `InstructionSource` trait; it adapts these
//! types to it. Both share one inherent API:
//!
//! * `instruction(&mut self, step) -> Result<Option<Cue>>`: the instruction
//!   that is on at absolute step `step` (`Ok(None)`: no instruction, i.e. a
//!   zero vector), or [`Error::SourceEnded`] once the source has nothing
//!   more to give;
//! * `vector(&mut self, step) -> Result<Vec<f32>>`: the same as a vector as
//!   wide as the vocabulary;
//! * `vocabulary(&self) -> &Vocabulary`.

use std::fmt;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender, TryRecvError};
use std::time::Duration;

use crate::error::{Error, Result};
use crate::instruction::{Cue, Instruction, InstructionWindow, Vocabulary};
use crate::schedule::Schedule;
use crate::task::{Phase, Subtask, TaskSet, DEFAULT_BEHAVIOUR_STEPS, DEFAULT_INSTRUCTION_STEPS};

/// Why a source has ended.
#[derive(Clone, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum EndReason {
    /// A scripted source was asked for a step past its last one.
    ScriptFinished {
        /// Length of the script in steps.
        len: usize,
    },
    /// Every sender of a channel source's channel was dropped and nothing
    /// was left to read.
    Disconnected,
}

impl fmt::Display for EndReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EndReason::ScriptFinished { len } => {
                write!(f, "the script of {len} steps has finished")
            }
            EndReason::Disconnected => f.write_str("the instruction channel was closed"),
        }
    }
}

/// How far a [`ScriptedSource`] has been played, for reporting a run that
/// ended before (or went past) its script.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ScriptReport {
    /// Pattern name of the script.
    pub pattern: String,
    /// Script length in steps.
    pub len: usize,
    /// Highest step asked for inside the script, if any.
    pub furthest_step: Option<usize>,
    /// Subtasks whose first step was reached.
    pub subtasks_reached: usize,
    /// Subtasks in the script.
    pub subtasks_total: usize,
    /// Whether a step past the end was asked for.
    pub overran: bool,
}

impl ScriptReport {
    /// Whether the last step of the script was reached.
    pub fn completed(&self) -> bool {
        self.furthest_step == Some(self.len - 1)
    }

    /// Whether the run stopped before the script's last step.
    pub fn ended_early(&self) -> bool {
        !self.completed()
    }
}

/// An instruction source that plays a [`Schedule`]: at each step it gives
/// the pattern's instruction inside the instruction windows and nothing
/// elsewhere. Asked for a step past the end it returns
/// [`Error::SourceEnded`] with [`EndReason::ScriptFinished`]; its
/// [`ScriptReport`] tells whether a run ended early.
#[derive(Clone, Debug)]
pub struct ScriptedSource {
    schedule: Schedule,
    furthest: Option<usize>,
    overran: bool,
}

impl ScriptedSource {
    /// A source playing `schedule`.
    pub fn new(schedule: Schedule) -> Self {
        ScriptedSource {
            schedule,
            furthest: None,
            overran: false,
        }
    }

    /// A source playing the pattern `name` of `tasks`.
    ///
    /// # Errors
    /// [`Error::UnknownPattern`] when absent.
    pub fn from_pattern(tasks: &TaskSet, name: &str) -> Result<Self> {
        Ok(ScriptedSource::new(tasks.schedule(name)?))
    }

    /// The schedule being played.
    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// The instruction vocabulary.
    pub fn vocabulary(&self) -> &Vocabulary {
        self.schedule.vocabulary()
    }

    /// Script length in steps.
    pub fn len(&self) -> usize {
        self.schedule.len()
    }

    /// Always `false`: a schedule has at least one step.
    pub fn is_empty(&self) -> bool {
        self.schedule.is_empty()
    }

    /// The instruction on at `step`, if any.
    ///
    /// # Errors
    /// [`Error::SourceEnded`] (reason [`EndReason::ScriptFinished`]) when
    /// `step >= len()`.
    pub fn instruction(&mut self, step: usize) -> Result<Option<Cue>> {
        if step >= self.schedule.len() {
            self.overran = true;
            return Err(Error::SourceEnded {
                step,
                reason: EndReason::ScriptFinished {
                    len: self.schedule.len(),
                },
            });
        }
        self.furthest = Some(self.furthest.map_or(step, |f| f.max(step)));
        self.schedule.cue(step)
    }

    /// The instruction vector at `step`.
    ///
    /// # Errors
    /// As [`ScriptedSource::instruction`].
    pub fn vector(&mut self, step: usize) -> Result<Vec<f32>> {
        let cue = self.instruction(step)?;
        Ok(cue_vector(cue.as_ref(), self.vocabulary().len()))
    }

    /// How far the script has been played.
    pub fn report(&self) -> ScriptReport {
        let subtasks_reached = match self.furthest {
            None => 0,
            Some(f) => self
                .schedule
                .subtask_starts()
                .iter()
                .filter(|&&s| s <= f)
                .count(),
        };
        ScriptReport {
            pattern: self.schedule.pattern().to_string(),
            len: self.schedule.len(),
            furthest_step: self.furthest,
            subtasks_reached,
            subtasks_total: self.schedule.segments().len(),
            overran: self.overran,
        }
    }

    /// Forgets how far the script was played, to run it again.
    pub fn reset(&mut self) {
        self.furthest = None;
        self.overran = false;
    }
}

fn cue_vector(cue: Option<&Cue>, dim: usize) -> Vec<f32> {
    cue.map_or_else(|| vec![0.0; dim], |c| c.vector(dim))
}

/// The repeating timing an open-ended run follows: every `period()` steps
/// an instruction phase (with its window) then a behaviour phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cycle {
    instruction_steps: usize,
    behaviour_steps: usize,
    window: InstructionWindow,
}

impl Cycle {
    /// A cycle of the given phase lengths and window.
    ///
    /// # Errors
    /// [`Error::Invalid`] for a phase of zero steps or a window that does
    /// not fit the instruction phase.
    pub fn new(
        instruction_steps: usize,
        behaviour_steps: usize,
        window: InstructionWindow,
    ) -> Result<Self> {
        if instruction_steps == 0 || behaviour_steps == 0 {
            return Err(Error::invalid(
                "cycle",
                "both phases need at least one step",
            ));
        }
        window.validate(instruction_steps)?;
        Ok(Cycle {
            instruction_steps,
            behaviour_steps,
            window,
        })
    }

    /// The cycle of a subtask's phase lengths.
    ///
    /// # Errors
    /// As [`Cycle::new`].
    pub fn of_subtask(subtask: &Subtask, window: InstructionWindow) -> Result<Self> {
        Cycle::new(subtask.instruction_steps, subtask.behaviour_steps, window)
    }

    /// Steps of the instruction phase.
    pub fn instruction_steps(&self) -> usize {
        self.instruction_steps
    }

    /// Steps of the behaviour phase.
    pub fn behaviour_steps(&self) -> usize {
        self.behaviour_steps
    }

    /// The instruction window.
    pub fn window(&self) -> &InstructionWindow {
        &self.window
    }

    /// Steps per cycle.
    pub fn period(&self) -> usize {
        self.instruction_steps + self.behaviour_steps
    }

    /// For absolute `step`: the cycle index, the phase, and the step within
    /// the phase.
    pub fn locate(&self, step: usize) -> (usize, Phase, usize) {
        let c = step / self.period();
        let k = step % self.period();
        if k < self.instruction_steps {
            (c, Phase::Instruction, k)
        } else {
            (c, Phase::Behaviour, k - self.instruction_steps)
        }
    }
}

impl Default for Cycle {
    /// 20 + 132 steps with the instruction on for the whole 20.
    fn default() -> Self {
        Cycle {
            instruction_steps: DEFAULT_INSTRUCTION_STEPS,
            behaviour_steps: DEFAULT_BEHAVIOUR_STEPS,
            window: InstructionWindow::default(),
        }
    }
}

/// What a [`ChannelSource`] does when an instruction window opens and no
/// instruction is waiting.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wait {
    /// Go on without an instruction for this cycle.
    Never,
    /// Block until an instruction arrives (or the channel closes).
    Forever,
    /// Block at most this long, then go on without one.
    Timeout(Duration),
}

/// Which waiting instruction a [`ChannelSource`] takes when a window opens.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Pick {
    /// The oldest one: instructions queue up, one used per cycle, so a
    /// person can type ahead.
    Oldest,
    /// The newest one; older ones are dropped, so a person can correct a
    /// slip before the window opens.
    Latest,
}

/// An instruction source steered at run time through a
/// [`std::sync::mpsc`] channel, e.g. by a person typing `R`, `L` or `U`
/// (parse with [`Vocabulary::parse`] before sending).
///
/// Steps follow a repeating [`Cycle`]. When the instruction window of a
/// cycle opens (the first step asked for inside it), the source takes one
/// waiting instruction (see [`Pick`] and [`Wait`]) and keeps it on for the
/// rest of that window, shaped by the window's ramp; outside windows it
/// gives nothing. If no instruction is there, the cycle runs without one,
/// as the paper's sensory-driven switching does. Once every sender is
/// dropped and nothing is waiting, the next window gives
/// [`Error::SourceEnded`] with [`EndReason::Disconnected`].
#[derive(Debug)]
pub struct ChannelSource {
    vocabulary: Vocabulary,
    cycle: Cycle,
    receiver: Receiver<Instruction>,
    wait: Wait,
    pick: Pick,
    latched: Option<(usize, Option<(Instruction, usize)>)>,
    closed: bool,
    history: Vec<(usize, Instruction)>,
}

impl ChannelSource {
    /// A source reading `receiver`, with [`Wait::Never`] and
    /// [`Pick::Oldest`].
    pub fn new(vocabulary: Vocabulary, cycle: Cycle, receiver: Receiver<Instruction>) -> Self {
        ChannelSource {
            vocabulary,
            cycle,
            receiver,
            wait: Wait::Never,
            pick: Pick::Oldest,
            latched: None,
            closed: false,
            history: Vec::new(),
        }
    }

    /// A new channel and the source reading it.
    pub fn channel(vocabulary: Vocabulary, cycle: Cycle) -> (Sender<Instruction>, Self) {
        let (tx, rx) = mpsc::channel();
        (tx, ChannelSource::new(vocabulary, cycle, rx))
    }

    /// The same source with another waiting policy.
    pub fn with_wait(mut self, wait: Wait) -> Self {
        self.wait = wait;
        self
    }

    /// The same source with another picking policy.
    pub fn with_pick(mut self, pick: Pick) -> Self {
        self.pick = pick;
        self
    }

    /// The instruction vocabulary.
    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// The timing followed.
    pub fn cycle(&self) -> &Cycle {
        &self.cycle
    }

    /// The instructions taken so far, with the cycle each was used in.
    pub fn history(&self) -> &[(usize, Instruction)] {
        &self.history
    }

    /// The instruction on at `step`, if any.
    ///
    /// # Errors
    /// * [`Error::SourceEnded`] (reason [`EndReason::Disconnected`]) when a
    ///   window opens after the channel was closed and drained;
    /// * [`Error::UnknownInstruction`] when the instruction received is not
    ///   in the vocabulary (it is dropped; a later step of the same window
    ///   takes the next one, so a caller may report the slip and go on);
    /// * [`Error::Channel`] when `step` lies in an earlier cycle than one
    ///   already played.
    pub fn instruction(&mut self, step: usize) -> Result<Option<Cue>> {
        let (cycle, phase, k) = self.cycle.locate(step);
        if let Some((c, _)) = self.latched {
            if cycle < c {
                return Err(Error::Channel {
                    reason: format!(
                        "step {step} lies in cycle {cycle}, before cycle {c} already played"
                    ),
                });
            }
        }
        let amplitude = self.cycle.window.amplitude(k);
        if phase != Phase::Instruction || amplitude == 0.0 {
            return Ok(None);
        }
        let current = match &self.latched {
            Some((c, v)) if *c == cycle => v.clone(),
            _ => {
                let got = self.take(step)?;
                let v = match got {
                    Some(i) => {
                        let index = self.vocabulary.index_of(&i)?;
                        self.history.push((cycle, i.clone()));
                        Some((i, index))
                    }
                    None => None,
                };
                self.latched = Some((cycle, v.clone()));
                v
            }
        };
        Ok(current.map(|(instruction, index)| Cue {
            instruction,
            index,
            amplitude,
        }))
    }

    /// The instruction vector at `step`.
    ///
    /// # Errors
    /// As [`ChannelSource::instruction`].
    pub fn vector(&mut self, step: usize) -> Result<Vec<f32>> {
        let cue = self.instruction(step)?;
        Ok(cue_vector(cue.as_ref(), self.vocabulary.len()))
    }

    fn ended(step: usize) -> Error {
        Error::SourceEnded {
            step,
            reason: EndReason::Disconnected,
        }
    }

    /// Takes one instruction according to the pick and wait policies.
    fn take(&mut self, step: usize) -> Result<Option<Instruction>> {
        if self.closed {
            return Err(Self::ended(step));
        }
        let mut first = match self.receiver.try_recv() {
            Ok(i) => Some(i),
            Err(TryRecvError::Disconnected) => {
                self.closed = true;
                return Err(Self::ended(step));
            }
            Err(TryRecvError::Empty) => None,
        };
        if first.is_none() {
            first = match self.wait {
                Wait::Never => None,
                Wait::Forever => match self.receiver.recv() {
                    Ok(i) => Some(i),
                    Err(_) => {
                        self.closed = true;
                        return Err(Self::ended(step));
                    }
                },
                Wait::Timeout(d) => match self.receiver.recv_timeout(d) {
                    Ok(i) => Some(i),
                    Err(RecvTimeoutError::Timeout) => None,
                    Err(RecvTimeoutError::Disconnected) => {
                        self.closed = true;
                        return Err(Self::ended(step));
                    }
                },
            };
        }
        if self.pick == Pick::Latest {
            if let Some(mut last) = first.take() {
                loop {
                    match self.receiver.try_recv() {
                        Ok(i) => last = i,
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => {
                            // Use what was sent; report the end next time.
                            break;
                        }
                    }
                }
                first = Some(last);
            }
        }
        Ok(first)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scripted_plays_and_reports() {
        let mut s = ScriptedSource::from_pattern(&TaskSet::table_one(), "pattern4").unwrap();
        assert_eq!(s.len(), 608);
        assert!(s.report().ended_early());
        let c = s.instruction(3).unwrap().unwrap();
        assert_eq!(c.instruction, Instruction::LEFT);
        assert_eq!(s.vector(3).unwrap(), [0.0, 1.0, 0.0]);
        assert_eq!(s.instruction(30).unwrap(), None);
        assert_eq!(s.vector(160).unwrap(), [1.0, 0.0, 0.0]);
        let r = s.report();
        assert_eq!(
            (r.furthest_step, r.subtasks_reached, r.subtasks_total),
            (Some(160), 2, 4)
        );
        assert!(r.ended_early() && !r.overran);
        assert!(s.instruction(607).unwrap().is_none());
        assert!(s.report().completed());
        let e = s.instruction(608).unwrap_err();
        assert!(matches!(
            e,
            Error::SourceEnded {
                step: 608,
                reason: EndReason::ScriptFinished { len: 608 }
            }
        ));
        assert!(e.to_string().contains("finished"));
        assert!(s.report().overran);
        s.reset();
        assert_eq!(s.report().furthest_step, None);
    }

    #[test]
    fn cycle_locates() {
        let c = Cycle::default();
        assert_eq!(c.period(), 152);
        assert_eq!(c.locate(0), (0, Phase::Instruction, 0));
        assert_eq!(c.locate(20), (0, Phase::Behaviour, 0));
        assert_eq!(c.locate(153), (1, Phase::Instruction, 1));
        assert!(Cycle::new(0, 5, InstructionWindow::new(0, 1)).is_err());
        assert!(Cycle::new(5, 5, InstructionWindow::new(3, 3)).is_err());
    }
}
