//! Instructions, their vocabulary, and the window in which they are on.

use std::borrow::Cow;
use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A symbolic instruction such as `Right`, `Left` or `Up`.
///
/// An instruction is identified by its name; where it sits in the one-hot
/// vector is decided by a [`Vocabulary`]. The paper's three instructions are
/// available as constants; any other name can be made with
/// [`Instruction::new`] for other tasks.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Instruction(Cow<'static, str>);

impl Instruction {
    /// `Right`: one-hot `[1, 0, 0]` in the default vocabulary.
    pub const RIGHT: Instruction = Instruction(Cow::Borrowed("Right"));
    /// `Left`: one-hot `[0, 1, 0]` in the default vocabulary.
    pub const LEFT: Instruction = Instruction(Cow::Borrowed("Left"));
    /// `Up`: one-hot `[0, 0, 1]` in the default vocabulary.
    pub const UP: Instruction = Instruction(Cow::Borrowed("Up"));

    /// An instruction with any name (for vocabularies other than the paper's).
    pub fn new(name: impl Into<String>) -> Self {
        Instruction(Cow::Owned(name.into()))
    }

    /// The instruction's name.
    pub fn name(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Instruction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl From<&str> for Instruction {
    fn from(name: &str) -> Self {
        Instruction::new(name)
    }
}

/// The ordered set of instructions a task uses; position `i` is one-hot
/// channel `i`.
///
/// Serialises as a JSON list of names. The default is `[Right, Left, Up]`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "Vec<Instruction>", into = "Vec<Instruction>")]
pub struct Vocabulary {
    names: Vec<Instruction>,
}

impl Vocabulary {
    /// A vocabulary from names in one-hot order.
    ///
    /// # Errors
    /// [`Error::Invalid`] when the list is empty or a name is blank, and
    /// [`Error::DuplicateName`] when a name repeats.
    pub fn new<I, T>(names: I) -> Result<Self>
    where
        I: IntoIterator<Item = T>,
        T: Into<Instruction>,
    {
        let names: Vec<Instruction> = names.into_iter().map(Into::into).collect();
        if names.is_empty() {
            return Err(Error::invalid(
                "vocabulary",
                "it must name at least one instruction",
            ));
        }
        for (i, n) in names.iter().enumerate() {
            if n.name().trim().is_empty() {
                return Err(Error::invalid(
                    "vocabulary",
                    format!("instruction {i} has a blank name"),
                ));
            }
            if names[..i].contains(n) {
                return Err(Error::DuplicateName {
                    kind: "instruction",
                    name: n.to_string(),
                });
            }
        }
        Ok(Vocabulary { names })
    }

    /// The paper's vocabulary: `Right`, `Left`, `Up`.
    pub fn right_left_up() -> Self {
        Vocabulary {
            names: vec![Instruction::RIGHT, Instruction::LEFT, Instruction::UP],
        }
    }

    /// Number of instructions, i.e. the width of the one-hot vector.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// Always `false`: a vocabulary holds at least one instruction.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// The instructions in one-hot order.
    pub fn instructions(&self) -> &[Instruction] {
        &self.names
    }

    /// The names in one-hot order.
    pub fn names(&self) -> Vec<String> {
        self.names.iter().map(|n| n.to_string()).collect()
    }

    /// Whether the vocabulary holds `instruction`.
    pub fn contains(&self, instruction: &Instruction) -> bool {
        self.names.contains(instruction)
    }

    /// The one-hot position of `instruction`.
    ///
    /// # Errors
    /// [`Error::UnknownInstruction`] when it is not in the vocabulary.
    pub fn index_of(&self, instruction: &Instruction) -> Result<usize> {
        self.names
            .iter()
            .position(|n| n == instruction)
            .ok_or_else(|| Error::UnknownInstruction {
                instruction: instruction.to_string(),
                vocabulary: self.names(),
            })
    }

    /// The instruction at one-hot position `index`, if any.
    pub fn get(&self, index: usize) -> Option<&Instruction> {
        self.names.get(index)
    }

    /// The one-hot vector of `instruction`.
    ///
    /// # Errors
    /// [`Error::UnknownInstruction`] when it is not in the vocabulary.
    pub fn one_hot(&self, instruction: &Instruction) -> Result<Vec<f32>> {
        let i = self.index_of(instruction)?;
        let mut v = vec![0.0; self.len()];
        v[i] = 1.0;
        Ok(v)
    }

    /// Parses what a person typed: a full name (any case) or an unambiguous
    /// prefix of one, so `r`, `R` and `right` all give `Right` in the default
    /// vocabulary. Surrounding white space is ignored.
    ///
    /// # Errors
    /// [`Error::UnknownInstruction`] when nothing, or more than one name,
    /// matches.
    pub fn parse(&self, text: &str) -> Result<Instruction> {
        let t = text.trim().to_lowercase();
        let unknown = || Error::UnknownInstruction {
            instruction: text.trim().to_string(),
            vocabulary: self.names(),
        };
        if t.is_empty() {
            return Err(unknown());
        }
        if let Some(n) = self.names.iter().find(|n| n.name().to_lowercase() == t) {
            return Ok(n.clone());
        }
        let mut hits = self
            .names
            .iter()
            .filter(|n| n.name().to_lowercase().starts_with(&t));
        match (hits.next(), hits.next()) {
            (Some(n), None) => Ok(n.clone()),
            _ => Err(unknown()),
        }
    }

    /// Reads an instruction back from a vector (e.g. the network's
    /// instruction outputs): the arg-max, if its value exceeds `threshold`.
    ///
    /// # Errors
    /// [`Error::ChannelCount`] when `vector` is not as long as the
    /// vocabulary; [`Error::NonFinite`] when it holds NaN or infinity.
    pub fn decode(&self, vector: &[f32], threshold: f32) -> Result<Option<Instruction>> {
        if vector.len() != self.len() {
            return Err(Error::ChannelCount {
                context: "instruction vector".into(),
                expected: self.len(),
                got: vector.len(),
            });
        }
        let mut best = 0;
        for (i, &v) in vector.iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::NonFinite {
                    sequence: None,
                    step: 0,
                    channel: i,
                    label: format!("instruction/{}", self.names[i]),
                    value: v,
                });
            }
            if v > vector[best] {
                best = i;
            }
        }
        Ok((vector[best] > threshold).then(|| self.names[best].clone()))
    }
}

impl Default for Vocabulary {
    fn default() -> Self {
        Vocabulary::right_left_up()
    }
}

impl TryFrom<Vec<Instruction>> for Vocabulary {
    type Error = Error;
    fn try_from(names: Vec<Instruction>) -> Result<Self> {
        Vocabulary::new(names)
    }
}

impl From<Vocabulary> for Vec<Instruction> {
    fn from(v: Vocabulary) -> Self {
        v.names
    }
}

/// Where, inside an instruction phase, the instruction is on.
///
/// Steps are counted from the start of the instruction phase. Inside
/// `[start, start + length)` the signal is 1, except that with
/// `ramp_steps = r > 0` the first and last `r` steps of the window rise and
/// fall along a raised cosine: at distance `d` (1-based) from the nearer
/// edge the amplitude is `0.5 - 0.5 cos(pi d / (r + 1))`, which reaches 1 one
/// step after the ramp. Outside the window the signal is 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct InstructionWindow {
    /// First step of the window, counted from the start of the phase.
    pub start: usize,
    /// Number of steps the window lasts (at least 1).
    pub length: usize,
    /// Steps of cosine ramp at each edge; 0 for a rectangular window.
    #[serde(default)]
    pub ramp_steps: usize,
}

impl InstructionWindow {
    /// A rectangular window of `length` steps from `start`.
    pub fn new(start: usize, length: usize) -> Self {
        InstructionWindow {
            start,
            length,
            ramp_steps: 0,
        }
    }

    /// A rectangular window covering a whole phase of `phase_steps`.
    pub fn full(phase_steps: usize) -> Self {
        InstructionWindow::new(0, phase_steps)
    }

    /// The same window with a cosine ramp of `steps` at each edge.
    pub fn with_cosine_ramp(mut self, steps: usize) -> Self {
        self.ramp_steps = steps;
        self
    }

    /// One past the last step of the window.
    pub fn end(&self) -> usize {
        self.start + self.length
    }

    /// Checks that the window fits a phase of `phase_steps`.
    ///
    /// # Errors
    /// [`Error::Invalid`] when the window is empty, runs past the phase, or
    /// its two ramps overlap (`2 * ramp_steps > length`).
    pub fn validate(&self, phase_steps: usize) -> Result<()> {
        if self.length == 0 {
            return Err(Error::invalid(
                "instruction window",
                "its length must be at least 1",
            ));
        }
        if self.start.saturating_add(self.length) > phase_steps {
            return Err(Error::invalid(
                "instruction window",
                format!(
                    "steps {}..{} do not fit an instruction phase of {} steps",
                    self.start,
                    self.start.saturating_add(self.length),
                    phase_steps
                ),
            ));
        }
        if self.ramp_steps.saturating_mul(2) > self.length {
            return Err(Error::invalid(
                "instruction window",
                format!(
                    "two ramps of {} steps do not fit a window of {} steps",
                    self.ramp_steps, self.length
                ),
            ));
        }
        Ok(())
    }

    /// The signal amplitude, in `[0, 1]`, at `step_in_phase`.
    pub fn amplitude(&self, step_in_phase: usize) -> f32 {
        if step_in_phase < self.start || step_in_phase >= self.end() {
            return 0.0;
        }
        if self.ramp_steps == 0 {
            return 1.0;
        }
        let from_start = step_in_phase - self.start + 1;
        let from_end = self.end() - step_in_phase;
        let d = from_start.min(from_end);
        if d > self.ramp_steps {
            1.0
        } else {
            let x = std::f64::consts::PI * d as f64 / (self.ramp_steps + 1) as f64;
            (0.5 - 0.5 * x.cos()) as f32
        }
    }
}

impl Default for InstructionWindow {
    /// The whole default 20-step instruction phase, without ramp.
    fn default() -> Self {
        InstructionWindow::full(crate::task::DEFAULT_INSTRUCTION_STEPS)
    }
}

/// An instruction that is on at some step, with its one-hot position and
/// the window amplitude at that step.
#[derive(Clone, Debug, PartialEq)]
pub struct Cue {
    /// The instruction.
    pub instruction: Instruction,
    /// Its one-hot position in the vocabulary.
    pub index: usize,
    /// The signal strength in `(0, 1]` (1 unless inside a cosine ramp).
    pub amplitude: f32,
}

impl Cue {
    /// The instruction vector of width `dim`: zero except `amplitude` at
    /// `index` (nothing set if `index >= dim`).
    pub fn vector(&self, dim: usize) -> Vec<f32> {
        let mut v = vec![0.0; dim];
        if let Some(x) = v.get_mut(self.index) {
            *x = self.amplitude;
        }
        v
    }
}

/// Writes the instruction vector of `cue` into `out`: all zeros for `None`
/// (no instruction at this step), else zeros with the cue's amplitude at its
/// index.
///
/// # Errors
/// [`Error::ChannelCount`] when the cue's index does not fit `out`.
pub fn write_cue(cue: Option<&Cue>, out: &mut [f32]) -> Result<()> {
    out.fill(0.0);
    if let Some(c) = cue {
        let n = out.len();
        let slot = out.get_mut(c.index).ok_or_else(|| Error::ChannelCount {
            context: format!("instruction vector for '{}'", c.instruction),
            expected: c.index + 1,
            got: n,
        })?;
        *slot = c.amplitude;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_hot_default() {
        let v = Vocabulary::default();
        assert_eq!(v.one_hot(&Instruction::RIGHT).unwrap(), [1.0, 0.0, 0.0]);
        assert_eq!(v.one_hot(&Instruction::LEFT).unwrap(), [0.0, 1.0, 0.0]);
        assert_eq!(v.one_hot(&Instruction::UP).unwrap(), [0.0, 0.0, 1.0]);
        assert!(matches!(
            v.one_hot(&Instruction::new("Down")),
            Err(Error::UnknownInstruction { .. })
        ));
    }

    #[test]
    fn parse_and_decode() {
        let v = Vocabulary::default();
        assert_eq!(v.parse(" r ").unwrap(), Instruction::RIGHT);
        assert_eq!(v.parse("LEFT").unwrap(), Instruction::LEFT);
        assert_eq!(v.parse("u").unwrap(), Instruction::UP);
        assert!(v.parse("x").is_err());
        assert!(v.parse("").is_err());
        let amb = Vocabulary::new(["Lift", "Left"]).unwrap();
        assert!(amb.parse("l").is_err());
        assert_eq!(amb.parse("li").unwrap(), Instruction::new("Lift"));
        assert_eq!(
            v.decode(&[0.1, 0.8, 0.2], 0.5).unwrap(),
            Some(Instruction::LEFT)
        );
        assert_eq!(v.decode(&[0.1, 0.3, 0.2], 0.5).unwrap(), None);
        assert!(v.decode(&[0.1, 0.3], 0.5).is_err());
        assert!(v.decode(&[0.1, f32::NAN, 0.3], 0.5).is_err());
    }

    #[test]
    fn vocabulary_rejects_bad_lists() {
        assert!(Vocabulary::new(Vec::<&str>::new()).is_err());
        assert!(matches!(
            Vocabulary::new(["A", "A"]),
            Err(Error::DuplicateName { .. })
        ));
        assert!(Vocabulary::new(["A", " "]).is_err());
        let json = serde_json::to_string(&Vocabulary::default()).unwrap();
        assert_eq!(json, r#"["Right","Left","Up"]"#);
        assert!(serde_json::from_str::<Vocabulary>(r#"["a","a"]"#).is_err());
    }

    #[test]
    fn window_amplitudes() {
        let w = InstructionWindow::new(2, 6);
        let a: Vec<f32> = (0..10).map(|k| w.amplitude(k)).collect();
        assert_eq!(a, [0., 0., 1., 1., 1., 1., 1., 1., 0., 0.]);
        let r = InstructionWindow::new(0, 8).with_cosine_ramp(2);
        let a: Vec<f32> = (0..8).map(|k| r.amplitude(k)).collect();
        assert!((a[0] - 0.25).abs() < 1e-6, "{a:?}");
        assert!((a[1] - 0.75).abs() < 1e-6);
        assert_eq!(&a[2..6], &[1.0; 4]);
        assert!((a[6] - 0.75).abs() < 1e-6);
        assert!((a[7] - 0.25).abs() < 1e-6);
        assert!(w.validate(8).is_ok());
        assert!(w.validate(7).is_err());
        assert!(InstructionWindow::new(0, 0).validate(20).is_err());
        assert!(InstructionWindow::new(0, 4)
            .with_cosine_ramp(3)
            .validate(20)
            .is_err());
    }

    #[test]
    fn cue_vectors() {
        let c = Cue {
            instruction: Instruction::UP,
            index: 2,
            amplitude: 0.5,
        };
        assert_eq!(c.vector(3), [0.0, 0.0, 0.5]);
        let mut out = [9.0; 3];
        write_cue(None, &mut out).unwrap();
        assert_eq!(out, [0.0; 3]);
        write_cue(Some(&c), &mut out).unwrap();
        assert_eq!(out, [0.0, 0.0, 0.5]);
        assert!(write_cue(Some(&c), &mut [0.0; 2]).is_err());
    }
}
