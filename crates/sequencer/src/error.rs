//! The crate's error type.

use std::path::PathBuf;

use crate::source::EndReason;

/// Convenience alias used throughout the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in this crate.
///
/// Every variant names the offending item (subtask, pattern, channel, step,
/// file...) so that a message can be shown to a user as is. No function of
/// the crate panics on bad input; it returns one of these instead.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A pattern refers to a subtask that the task set does not define.
    #[error("pattern '{pattern}' names unknown subtask '{subtask}' (known subtasks: {known:?})")]
    UnknownSubtask {
        /// The pattern that holds the reference.
        pattern: String,
        /// The name that was not found.
        subtask: String,
        /// The subtasks that do exist.
        known: Vec<String>,
    },

    /// A pattern was asked for by a name that the task set does not define.
    #[error("unknown pattern '{pattern}' (known patterns: {known:?})")]
    UnknownPattern {
        /// The name that was not found.
        pattern: String,
        /// The patterns that do exist.
        known: Vec<String>,
    },

    /// An instruction is not part of the vocabulary in use.
    #[error("unknown instruction '{instruction}' (vocabulary: {vocabulary:?})")]
    UnknownInstruction {
        /// The instruction (or the text that was parsed) that was not found.
        instruction: String,
        /// The names in the vocabulary.
        vocabulary: Vec<String>,
    },

    /// A channel group was asked for by a name the layout does not define.
    #[error("unknown channel group '{group}' (groups: {known:?})")]
    UnknownGroup {
        /// The name that was not found.
        group: String,
        /// The groups that do exist.
        known: Vec<String>,
    },

    /// Two items of the same kind share a name.
    #[error("duplicate {kind} name '{name}'")]
    DuplicateName {
        /// What kind of item ("subtask", "pattern", "channel group"...).
        kind: &'static str,
        /// The repeated name.
        name: String,
    },

    /// A definition (vocabulary, window, subtask, layout, normaliser
    /// configuration...) is not valid.
    #[error("invalid {what}: {reason}")]
    Invalid {
        /// The kind of definition.
        what: &'static str,
        /// Why it is rejected.
        reason: String,
    },

    /// A step index lies outside a schedule.
    #[error("step {step} is out of range for a schedule of {len} steps")]
    StepOutOfRange {
        /// The step that was asked for.
        step: usize,
        /// The schedule length.
        len: usize,
    },

    /// An instruction source has no more instructions to give.
    ///
    /// For a [`ScriptedSource`](crate::ScriptedSource) this means the run
    /// went past the end of its script; for a
    /// [`ChannelSource`](crate::ChannelSource) that every sender was dropped.
    #[error("instruction source ended at step {step}: {reason}")]
    SourceEnded {
        /// The step that was asked for.
        step: usize,
        /// Why the source ended.
        reason: EndReason,
    },

    /// A number of channels does not match the channel layout.
    #[error("{context}: expected {expected} channels, got {got}")]
    ChannelCount {
        /// What was being checked.
        context: String,
        /// What the layout asks for.
        expected: usize,
        /// What was supplied.
        got: usize,
    },

    /// An array has the wrong shape or size.
    #[error("{context}: expected shape {expected}, got {got}")]
    Shape {
        /// What was being checked.
        context: String,
        /// The expected shape, in words.
        expected: String,
        /// The shape (or element count) that was supplied.
        got: String,
    },

    /// Per-subtask recordings do not fit the schedule they are joined by.
    #[error("recording {index} of pattern '{pattern}': {reason}")]
    Recording {
        /// The pattern being assembled.
        pattern: String,
        /// Position of the recording in the pattern.
        index: usize,
        /// What is wrong.
        reason: String,
    },

    /// A value is NaN or infinite.
    #[error(
        "non-finite value {value} at {}step {step}, channel {channel} ({label})",
        sequence.map(|s| format!("sequence {s}, ")).unwrap_or_default()
    )]
    NonFinite {
        /// The sequence, when the data holds several.
        sequence: Option<usize>,
        /// The time step (row) of the value.
        step: usize,
        /// The channel index.
        channel: usize,
        /// The channel's label, e.g. `joints/RARM_JOINT3`.
        label: String,
        /// The offending value.
        value: f32,
    },

    /// A dataset or normaliser file is corrupt, truncated or of the wrong kind.
    #[error("corrupt {what} '{}': {reason}", path.display())]
    Corrupt {
        /// What the file should have held ("dataset", "normaliser"...).
        what: &'static str,
        /// The file (or `<memory>` for byte buffers).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// A `.npy` file or buffer is malformed or of an unsupported kind.
    #[error("npy '{}': {reason}", path.display())]
    Npy {
        /// The file (or `<memory>` for byte buffers).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    /// Reading or writing a file failed.
    #[error("I/O error on '{}': {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// JSON could not be parsed or produced.
    #[error("JSON error in {context}: {source}")]
    Json {
        /// What was being (de)serialised.
        context: String,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },

    /// An instruction channel received something the source cannot use.
    #[error("instruction channel: {reason}")]
    Channel {
        /// What went wrong.
        reason: String,
    },
}

impl Error {
    pub(crate) fn invalid(what: &'static str, reason: impl Into<String>) -> Self {
        Error::Invalid {
            what,
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn json(context: impl Into<String>, source: serde_json::Error) -> Self {
        Error::Json {
            context: context.into(),
            source,
        }
    }

    pub(crate) fn shape(
        context: impl Into<String>,
        expected: impl Into<String>,
        got: impl Into<String>,
    ) -> Self {
        Error::Shape {
            context: context.into(),
            expected: expected.into(),
            got: got.into(),
        }
    }
}
