//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in this crate. Every variant says what was
/// wrong and where; nothing in the crate panics on bad user input.
#[derive(Debug, thiserror::Error)]
pub enum MtrnnError {
    /// The configuration is inconsistent.
    #[error("invalid MTRNN configuration: {0}")]
    Config(String),
    /// A neuron group name that the configuration does not have.
    #[error("unknown neuron group `{0}`")]
    UnknownGroup(String),
    /// An IO channel group name that the configuration does not have.
    #[error("unknown IO channel group `{0}`")]
    UnknownChannelGroup(String),
    /// A tensor, vector or sequence has the wrong size.
    #[error("shape mismatch for {what}: expected {expected}, got {got}")]
    Shape {
        /// What was being checked.
        what: String,
        /// The expected shape.
        expected: String,
        /// The shape found.
        got: String,
    },
    /// A NaN or infinite value where finite numbers are required.
    #[error("non-finite value ({value}) in {what} at index {index}")]
    NonFinite {
        /// Where it was found.
        what: String,
        /// Flat index of the first bad element.
        index: usize,
        /// The value, as text.
        value: String,
    },
    /// Invalid data or arguments (empty data set, bad schedule...).
    #[error("invalid input: {0}")]
    Invalid(String),
    /// A file could not be read or written.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file is not a valid model or checkpoint (truncated, corrupted,
    /// missing tensors, wrong dtype, config mismatch...).
    #[error("invalid file {path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
}

/// Result alias for this crate.
pub type Result<T, E = MtrnnError> = std::result::Result<T, E>;

/// Returns an error naming the first non-finite element of `xs`.
pub(crate) fn check_finite<T: crate::Float>(xs: &[T], what: &str) -> Result<()> {
    match xs.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(index) => Err(MtrnnError::NonFinite {
            what: what.to_string(),
            index,
            value: format!("{:?}", xs[index]),
        }),
    }
}
