//! Subtasks, patterns and task sets as data, with Table I as the default.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::instruction::{Instruction, InstructionWindow, Vocabulary};
use crate::io::write_bytes_atomic;
use crate::schedule::{Schedule, Segment};

/// Default length of an instruction phase (robot held at the home pose).
pub const DEFAULT_INSTRUCTION_STEPS: usize = 20;
/// Default length of a behaviour phase.
pub const DEFAULT_BEHAVIOUR_STEPS: usize = 132;

/// The two phases of every subtask.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The robot is held at the home pose and the instruction may be on.
    Instruction,
    /// The robot performs the subtask; the instruction is off.
    Behaviour,
}

fn default_instruction_steps() -> usize {
    DEFAULT_INSTRUCTION_STEPS
}

fn default_behaviour_steps() -> usize {
    DEFAULT_BEHAVIOUR_STEPS
}

/// One subtask: an instruction phase followed by a behaviour phase.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Subtask {
    /// Short name, e.g. `"A"`.
    pub name: String,
    /// The instruction that calls for this subtask (Table I: A Right...).
    pub instruction: Instruction,
    /// Steps of the instruction phase (default 20).
    #[serde(default = "default_instruction_steps")]
    pub instruction_steps: usize,
    /// Steps of the behaviour phase (default 132).
    #[serde(default = "default_behaviour_steps")]
    pub behaviour_steps: usize,
    /// Free text describing the motion.
    #[serde(default)]
    pub description: String,
}

impl Subtask {
    /// A subtask with the default 20 + 132 steps and no description.
    pub fn new(name: impl Into<String>, instruction: Instruction) -> Self {
        Subtask {
            name: name.into(),
            instruction,
            instruction_steps: DEFAULT_INSTRUCTION_STEPS,
            behaviour_steps: DEFAULT_BEHAVIOUR_STEPS,
            description: String::new(),
        }
    }

    /// The same subtask with other phase lengths.
    pub fn with_steps(mut self, instruction_steps: usize, behaviour_steps: usize) -> Self {
        self.instruction_steps = instruction_steps;
        self.behaviour_steps = behaviour_steps;
        self
    }

    /// The same subtask with a description.
    pub fn with_description(mut self, description: impl Into<String>) -> Self {
        self.description = description.into();
        self
    }

    /// Total steps (instruction + behaviour).
    pub fn steps(&self) -> usize {
        self.instruction_steps + self.behaviour_steps
    }
}

/// One entry of a pattern: which subtask, under which instruction.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct PatternStep {
    /// Name of the subtask.
    pub subtask: String,
    /// The instruction given in the subtask's instruction phase.
    pub instruction: Instruction,
}

/// What a pattern is used for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// A training pattern.
    Train,
    /// A held-out test pattern.
    Test,
}

/// A named sequence of (subtask, instruction).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pattern {
    /// Name, e.g. `"pattern1"`.
    pub name: String,
    /// Training or test.
    pub role: Role,
    /// The subtasks in order, each with its instruction.
    pub steps: Vec<PatternStep>,
}

impl Pattern {
    /// A pattern from `(subtask name, instruction)` pairs.
    pub fn new<I, S>(name: impl Into<String>, role: Role, steps: I) -> Self
    where
        I: IntoIterator<Item = (S, Instruction)>,
        S: Into<String>,
    {
        Pattern {
            name: name.into(),
            role,
            steps: steps
                .into_iter()
                .map(|(s, i)| PatternStep {
                    subtask: s.into(),
                    instruction: i,
                })
                .collect(),
        }
    }

    /// The subtask names in order.
    pub fn subtask_names(&self) -> Vec<&str> {
        self.steps.iter().map(|s| s.subtask.as_str()).collect()
    }

    /// The pattern written as `A-B-C-D`.
    pub fn label(&self) -> String {
        self.subtask_names().join("-")
    }
}

/// A complete task definition: vocabulary, instruction window, subtasks and
/// patterns. Always valid once built (see [`TaskSet::new`]).
///
/// Serialises to and from JSON; deserialisation validates the same way.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TaskSetSpec", into = "TaskSetSpec")]
pub struct TaskSet {
    vocabulary: Vocabulary,
    window: InstructionWindow,
    subtasks: Vec<Subtask>,
    patterns: Vec<Pattern>,
}

/// Unvalidated mirror of [`TaskSet`] for serde.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct TaskSetSpec {
    vocabulary: Vocabulary,
    window: InstructionWindow,
    subtasks: Vec<Subtask>,
    patterns: Vec<Pattern>,
}

impl TryFrom<TaskSetSpec> for TaskSet {
    type Error = Error;
    fn try_from(s: TaskSetSpec) -> Result<Self> {
        TaskSet::new(s.vocabulary, s.window, s.subtasks, s.patterns)
    }
}

impl From<TaskSet> for TaskSetSpec {
    fn from(t: TaskSet) -> Self {
        TaskSetSpec {
            vocabulary: t.vocabulary,
            window: t.window,
            subtasks: t.subtasks,
            patterns: t.patterns,
        }
    }
}

impl TaskSet {
    /// Builds and validates a task set.
    ///
    /// # Errors
    /// * [`Error::DuplicateName`] for repeated subtask or pattern names;
    /// * [`Error::Invalid`] for a blank name, an empty pattern, a phase of
    ///   zero steps, or a window that does not fit a subtask's instruction
    ///   phase;
    /// * [`Error::UnknownSubtask`] when a pattern names a subtask that is not
    ///   defined;
    /// * [`Error::UnknownInstruction`] when an instruction is not in the
    ///   vocabulary.
    pub fn new(
        vocabulary: Vocabulary,
        window: InstructionWindow,
        subtasks: Vec<Subtask>,
        patterns: Vec<Pattern>,
    ) -> Result<Self> {
        for (i, s) in subtasks.iter().enumerate() {
            if s.name.trim().is_empty() {
                return Err(Error::invalid(
                    "subtask",
                    format!("subtask {i} has a blank name"),
                ));
            }
            if subtasks[..i].iter().any(|o| o.name == s.name) {
                return Err(Error::DuplicateName {
                    kind: "subtask",
                    name: s.name.clone(),
                });
            }
            check_subtask(s, &window)?;
            vocabulary.index_of(&s.instruction)?;
        }
        let mut set = TaskSet {
            vocabulary,
            window,
            subtasks,
            patterns: Vec::new(),
        };
        for p in patterns {
            set.add_pattern(p)?;
        }
        Ok(set)
    }

    /// Table I of the paper: subtasks A-E (A Right, B Left, C Up, D Right,
    /// E Left; 20 + 132 steps each), training patterns `pattern1`-`pattern3`
    /// (A-B-C-D, A-B-C-E, B-A-C-D) and test pattern `pattern4` (B-A-C-E), with
    /// the instruction on for the whole 20-step phase.
    pub fn table_one() -> Self {
        use Instruction as I;
        let subtasks = vec![
            Subtask::new("A", I::RIGHT)
                .with_description("the left arm folds the left sleeve to the right"),
            Subtask::new("B", I::LEFT)
                .with_description("the right arm folds the right sleeve to the left"),
            Subtask::new("C", I::UP).with_description("both arms fold the bottom half up"),
            Subtask::new("D", I::RIGHT).with_description("fold in half toward the right"),
            Subtask::new("E", I::LEFT).with_description("fold in half toward the left"),
        ];
        let mut set = TaskSet {
            vocabulary: Vocabulary::right_left_up(),
            window: InstructionWindow::default(),
            subtasks,
            patterns: Vec::new(),
        };
        for (name, role, seq) in [
            ("pattern1", Role::Train, ["A", "B", "C", "D"]),
            ("pattern2", Role::Train, ["A", "B", "C", "E"]),
            ("pattern3", Role::Train, ["B", "A", "C", "D"]),
            ("pattern4", Role::Test, ["B", "A", "C", "E"]),
        ] {
            let p = set
                .pattern_from_subtasks(name, role, &seq)
                .expect("Table I names only defined subtasks");
            set.add_pattern(p).expect("Table I patterns are valid");
        }
        set
    }

    /// The instruction vocabulary.
    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// The instruction window used in every instruction phase.
    pub fn window(&self) -> &InstructionWindow {
        &self.window
    }

    /// All subtasks.
    pub fn subtasks(&self) -> &[Subtask] {
        &self.subtasks
    }

    /// All patterns.
    pub fn patterns(&self) -> &[Pattern] {
        &self.patterns
    }

    /// The patterns with the given role, in order.
    pub fn patterns_with_role(&self, role: Role) -> impl Iterator<Item = &Pattern> {
        self.patterns.iter().filter(move |p| p.role == role)
    }

    /// The subtask called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownSubtask`] (with an empty pattern name) when absent.
    pub fn subtask(&self, name: &str) -> Result<&Subtask> {
        self.subtasks
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| self.unknown_subtask("", name))
    }

    /// The pattern called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownPattern`] when absent.
    pub fn pattern(&self, name: &str) -> Result<&Pattern> {
        self.patterns
            .iter()
            .find(|p| p.name == name)
            .ok_or_else(|| Error::UnknownPattern {
                pattern: name.to_string(),
                known: self.patterns.iter().map(|p| p.name.clone()).collect(),
            })
    }

    /// A pattern over `subtasks`, each under its own (Table I) instruction.
    ///
    /// # Errors
    /// [`Error::UnknownSubtask`] when a name is not defined.
    pub fn pattern_from_subtasks(
        &self,
        name: &str,
        role: Role,
        subtasks: &[&str],
    ) -> Result<Pattern> {
        let mut steps = Vec::with_capacity(subtasks.len());
        for s in subtasks {
            let st = self
                .subtasks
                .iter()
                .find(|x| x.name == *s)
                .ok_or_else(|| self.unknown_subtask(name, s))?;
            steps.push(PatternStep {
                subtask: st.name.clone(),
                instruction: st.instruction.clone(),
            });
        }
        Ok(Pattern {
            name: name.to_string(),
            role,
            steps,
        })
    }

    /// Adds a pattern after checking it.
    ///
    /// # Errors
    /// As [`TaskSet::new`] for patterns.
    pub fn add_pattern(&mut self, pattern: Pattern) -> Result<()> {
        if pattern.name.trim().is_empty() {
            return Err(Error::invalid("pattern", "a pattern has a blank name"));
        }
        if self.patterns.iter().any(|p| p.name == pattern.name) {
            return Err(Error::DuplicateName {
                kind: "pattern",
                name: pattern.name,
            });
        }
        self.check_pattern(&pattern)?;
        self.patterns.push(pattern);
        Ok(())
    }

    /// The schedule of the pattern called `name`.
    ///
    /// # Errors
    /// [`Error::UnknownPattern`] when absent.
    pub fn schedule(&self, name: &str) -> Result<Schedule> {
        self.schedule_for(self.pattern(name)?)
    }

    /// The schedule of any pattern (it need not be part of the set, but must
    /// name its subtasks and instructions).
    ///
    /// # Errors
    /// [`Error::UnknownSubtask`], [`Error::UnknownInstruction`] or
    /// [`Error::Invalid`] when the pattern does not fit the set.
    pub fn schedule_for(&self, pattern: &Pattern) -> Result<Schedule> {
        self.check_pattern(pattern)?;
        let segments = pattern
            .steps
            .iter()
            .map(|ps| {
                let st = self.subtask(&ps.subtask)?;
                Ok(Segment {
                    subtask: st.name.clone(),
                    instruction: ps.instruction.clone(),
                    instruction_steps: st.instruction_steps,
                    behaviour_steps: st.behaviour_steps,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Schedule::new(
            pattern.name.clone(),
            self.vocabulary.clone(),
            self.window,
            segments,
        )
    }

    /// Parses a task set from JSON (validated).
    ///
    /// # Errors
    /// [`Error::Json`] for malformed JSON; validation errors as
    /// [`TaskSet::new`] are reported inside it.
    pub fn from_json(text: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| Error::json("task set", e))
    }

    /// The task set as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a task set always serialises")
    }

    /// Reads a JSON task set from a file.
    ///
    /// # Errors
    /// [`Error::Io`] when it cannot be read; as [`TaskSet::from_json`].
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| Error::json(format!("task set '{}'", path.display()), e))
    }

    /// Writes the task set as JSON, atomically.
    ///
    /// # Errors
    /// [`Error::Io`] when the file cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_bytes_atomic(path.as_ref(), self.to_json().as_bytes())
    }

    fn unknown_subtask(&self, pattern: &str, subtask: &str) -> Error {
        Error::UnknownSubtask {
            pattern: pattern.to_string(),
            subtask: subtask.to_string(),
            known: self.subtasks.iter().map(|s| s.name.clone()).collect(),
        }
    }

    fn check_pattern(&self, pattern: &Pattern) -> Result<()> {
        if pattern.steps.is_empty() {
            return Err(Error::invalid(
                "pattern",
                format!("pattern '{}' has no subtasks", pattern.name),
            ));
        }
        for ps in &pattern.steps {
            if !self.subtasks.iter().any(|s| s.name == ps.subtask) {
                return Err(self.unknown_subtask(&pattern.name, &ps.subtask));
            }
            self.vocabulary.index_of(&ps.instruction)?;
        }
        Ok(())
    }
}

impl Default for TaskSet {
    fn default() -> Self {
        TaskSet::table_one()
    }
}

fn check_subtask(s: &Subtask, window: &InstructionWindow) -> Result<()> {
    if s.instruction_steps == 0 || s.behaviour_steps == 0 {
        return Err(Error::invalid(
            "subtask",
            format!(
                "subtask '{}' needs at least one step in each phase (has {} + {})",
                s.name, s.instruction_steps, s.behaviour_steps
            ),
        ));
    }
    window.validate(s.instruction_steps).map_err(|e| match e {
        Error::Invalid { reason, .. } => {
            Error::invalid("subtask", format!("subtask '{}': {reason}", s.name))
        }
        other => other,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_one_matches_the_paper() {
        let t = TaskSet::table_one();
        let labels: Vec<String> = t.patterns().iter().map(Pattern::label).collect();
        assert_eq!(labels, ["A-B-C-D", "A-B-C-E", "B-A-C-D", "B-A-C-E"]);
        assert_eq!(t.patterns_with_role(Role::Train).count(), 3);
        assert_eq!(
            t.patterns_with_role(Role::Test).next().unwrap().name,
            "pattern4"
        );
        let ins: Vec<&str> = t.subtasks().iter().map(|s| s.instruction.name()).collect();
        assert_eq!(ins, ["Right", "Left", "Up", "Right", "Left"]);
        assert!(t.subtasks().iter().all(|s| s.steps() == 152));
        let p4 = t.pattern("pattern4").unwrap();
        let p4i: Vec<&str> = p4.steps.iter().map(|s| s.instruction.name()).collect();
        assert_eq!(p4i, ["Left", "Right", "Up", "Left"]);
    }

    #[test]
    fn unknown_subtask_is_named() {
        let mut t = TaskSet::table_one();
        let bad = Pattern::new(
            "p5",
            Role::Test,
            [("A", Instruction::RIGHT), ("F", Instruction::UP)],
        );
        let e = t.add_pattern(bad).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, Error::UnknownSubtask { .. }));
        assert!(msg.contains("'p5'") && msg.contains("'F'"), "{msg}");
        assert!(t.pattern_from_subtasks("x", Role::Test, &["Z"]).is_err());
        assert!(matches!(
            t.schedule("nope"),
            Err(Error::UnknownPattern { .. })
        ));
    }

    #[test]
    fn json_round_trip_and_validation() {
        let t = TaskSet::table_one();
        let back = TaskSet::from_json(&t.to_json()).unwrap();
        assert_eq!(back, t);
        let mut v: serde_json::Value = serde_json::from_str(&t.to_json()).unwrap();
        v["patterns"][0]["steps"][1]["subtask"] = "Q".into();
        let e = TaskSet::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("unknown subtask 'Q'"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&t.to_json()).unwrap();
        v["window"]["length"] = 30.into();
        assert!(TaskSet::from_json(&v.to_string()).is_err());
        let mut v: serde_json::Value = serde_json::from_str(&t.to_json()).unwrap();
        v["patterns"][0]["steps"][0]["instruction"] = "Down".into();
        let e = TaskSet::from_json(&v.to_string()).unwrap_err().to_string();
        assert!(e.contains("Down"), "{e}");
        // Defaults apply to omitted step counts.
        let small = r#"{"vocabulary":["Go"],"window":{"start":1,"length":2},
            "subtasks":[{"name":"X","instruction":"Go"}],
            "patterns":[{"name":"p","role":"train","steps":[{"subtask":"X","instruction":"Go"}]}]}"#;
        let s = TaskSet::from_json(small).unwrap();
        assert_eq!(s.subtasks()[0].steps(), 152);
    }

    #[test]
    fn rejects_bad_definitions() {
        let v = Vocabulary::default();
        let w = InstructionWindow::default();
        let a = Subtask::new("A", Instruction::RIGHT);
        assert!(matches!(
            TaskSet::new(v.clone(), w, vec![a.clone(), a.clone()], vec![]),
            Err(Error::DuplicateName { .. })
        ));
        assert!(TaskSet::new(v.clone(), w, vec![a.clone().with_steps(10, 5)], vec![]).is_err());
        assert!(TaskSet::new(v.clone(), w, vec![a.clone().with_steps(20, 0)], vec![]).is_err());
        assert!(TaskSet::new(
            v.clone(),
            w,
            vec![Subtask::new("Z", Instruction::new("Down"))],
            vec![]
        )
        .is_err());
        let empty = Pattern::new("e", Role::Train, Vec::<(&str, Instruction)>::new());
        assert!(TaskSet::new(v.clone(), w, vec![a.clone()], vec![empty]).is_err());
        let p = Pattern::new("p", Role::Train, [("A", Instruction::RIGHT)]);
        assert!(matches!(
            TaskSet::new(v, w, vec![a], vec![p.clone(), p]),
            Err(Error::DuplicateName { .. })
        ));
    }
}
