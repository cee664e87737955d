//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in this crate. Each variant names the
/// problem; none of the public functions panics on user input.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Images of the wrong height or width for the model.
    #[error("wrong image size: the model takes {expected_height}x{expected_width} images, got {height}x{width}")]
    ImageSize {
        /// Height the model was built for.
        expected_height: usize,
        /// Width the model was built for.
        expected_width: usize,
        /// Height that was given.
        height: usize,
        /// Width that was given.
        width: usize,
    },
    /// Images with the wrong number of colour channels for the model.
    #[error("wrong channel count: the model takes {expected}-channel images, got {got} channels")]
    Channels {
        /// Channels the model was built for.
        expected: usize,
        /// Channels that were given.
        got: usize,
    },
    /// A tensor handed to the model has the wrong rank or dtype.
    #[error("bad input tensor: {0}")]
    BadInput(String),
    /// A configuration value that cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A pixel buffer whose length does not fit the stated frame geometry.
    #[error(
        "frame buffer of {len} bytes is not a whole number of {height}x{width}x{channels} frames"
    )]
    FrameBuffer {
        /// Buffer length in bytes.
        len: usize,
        /// Frame height.
        height: usize,
        /// Frame width.
        width: usize,
        /// Channels per pixel.
        channels: usize,
    },
    /// A buffer of the wrong length for what it must hold (one frame's
    /// bytes, a feature output slice).
    #[error("wrong length of the {what}: expected {expected}, got {got}")]
    BufferLength {
        /// What the buffer is for.
        what: String,
        /// The length it must have.
        expected: usize,
        /// The length it has.
        got: usize,
    },
    /// A frame index past the end of the frame set.
    #[error("frame index {index} is out of range for {len} frames")]
    FrameIndex {
        /// The index asked for.
        index: usize,
        /// How many frames there are.
        len: usize,
    },
    /// There is nothing to train or evaluate on.
    #[error("empty data: {0}")]
    Empty(String),
    /// Labels and features that do not line up, or a label never seen in fitting.
    #[error("label error: {0}")]
    Labels(String),
    /// A weights file or checkpoint that does not belong to this model
    /// (different configuration, missing, extra or differently shaped tensors).
    #[error("checkpoint {path} does not match the model: {reason}")]
    CheckpointMismatch {
        /// The file.
        path: PathBuf,
        /// What differs.
        reason: String,
    },
    /// A file that ends before the data its header announces.
    #[error("truncated file {path}: {got} bytes, but its header announces {expected}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Bytes the header announces (or at least 8, the header length field).
        expected: u64,
        /// Bytes actually present.
        got: u64,
    },
    /// A file that is not what this crate wrote (bad header, wrong format tag, bad JSON).
    #[error("corrupt or foreign file {path}: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// An I/O error, with the path it happened on.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The loss became NaN or infinite.
    #[error("training diverged: loss is {loss} at epoch {epoch}, step {step}")]
    Diverged {
        /// Epoch (1-based).
        epoch: usize,
        /// Global step.
        step: usize,
        /// The offending loss value.
        loss: f64,
    },
    /// An error from candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

/// `Result` with this crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
