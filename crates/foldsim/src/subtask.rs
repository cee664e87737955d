//! The five folding subtasks of the task.

use std::fmt;
use std::str::FromStr;

use nextage::Arm;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// One of the five folding subtasks (Suzuki, Mori & Ogata, Table I).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Subtask {
    /// The left arm folds the left sleeve to the right.
    A,
    /// The right arm folds the right sleeve to the left.
    B,
    /// Both arms fold the bottom half up (away from the robot).
    C,
    /// Fold in half toward the right: the left arm folds the left half over.
    D,
    /// Fold in half toward the left: the right arm folds the right half over.
    E,
}

impl Subtask {
    /// All five, in name order.
    pub const ALL: [Subtask; 5] = [Subtask::A, Subtask::B, Subtask::C, Subtask::D, Subtask::E];

    /// `"A"` to `"E"`.
    pub fn name(self) -> &'static str {
        match self {
            Subtask::A => "A",
            Subtask::B => "B",
            Subtask::C => "C",
            Subtask::D => "D",
            Subtask::E => "E",
        }
    }

    /// What the subtask does, in words.
    pub fn description(self) -> &'static str {
        match self {
            Subtask::A => "the left arm folds the left sleeve to the right",
            Subtask::B => "the right arm folds the right sleeve to the left",
            Subtask::C => "both arms fold the bottom half up",
            Subtask::D => "the left arm folds the shirt in half toward the right",
            Subtask::E => "the right arm folds the shirt in half toward the left",
        }
    }

    /// The arms that move, in dataset order (right first).
    pub fn arms(self) -> &'static [Arm] {
        match self {
            Subtask::A | Subtask::D => &[Arm::Left],
            Subtask::B | Subtask::E => &[Arm::Right],
            Subtask::C => &[Arm::Right, Arm::Left],
        }
    }

    /// Parses a sequence such as `"A-B-C-D"`, `"A B C D"`, `"a,b,c,d"` or
    /// `"ABCD"`.
    ///
    /// # Errors
    /// [`Error::UnknownSubtask`] naming the first unknown item and
    /// [`Error::EmptySequence`] for an empty text.
    pub fn parse_sequence(text: &str) -> Result<Vec<Subtask>> {
        let seps = |c: char| c == '-' || c == ',' || c.is_whitespace();
        let items: Vec<&str> = if text.contains(seps) {
            text.split(seps).filter(|s| !s.is_empty()).collect()
        } else {
            text.char_indices()
                .map(|(i, c)| &text[i..i + c.len_utf8()])
                .collect()
        };
        if items.is_empty() {
            return Err(Error::EmptySequence(text.to_owned()));
        }
        items.into_iter().map(str::parse).collect()
    }
}

impl fmt::Display for Subtask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Subtask {
    type Err = Error;
    /// Case-insensitive `A`-`E`, surrounding spaces ignored.
    fn from_str(s: &str) -> Result<Subtask> {
        match s.trim().to_ascii_uppercase().as_str() {
            "A" => Ok(Subtask::A),
            "B" => Ok(Subtask::B),
            "C" => Ok(Subtask::C),
            "D" => Ok(Subtask::D),
            "E" => Ok(Subtask::E),
            _ => Err(Error::UnknownSubtask(s.to_owned())),
        }
    }
}
