//! The error type of the Arbiter crate: every variant names what failed.

use std::path::PathBuf;

/// Everything that can go wrong building, loading, saving or running the Arbiter.
#[derive(Debug, thiserror::Error)]
pub enum ArbiterError {
    /// A file could not be read or written.
    #[error("{path}: {cause}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying I/O error (in the message, so not also a `source`).
        cause: std::io::Error,
    },
    /// `config.json` is not valid JSON for [`crate::ArbiterConfig`].
    #[error("{path}: not an Arbiter config: {cause}")]
    ConfigParse {
        /// The config file.
        path: PathBuf,
        /// The JSON error (names the field and line).
        cause: serde_json::Error,
    },
    /// The config parsed but its values are inconsistent.
    #[error("invalid Arbiter config: {0}")]
    InvalidConfig(String),
    /// An unknown preset name was asked for.
    #[error("unknown Arbiter preset `{0}` (expected `tiny`, `small`, `mid`, `qwen3vl-2b`, `qwen3vl-4b` or `qwen3vl-4b-wide`)")]
    UnknownPreset(String),
    /// A tensor the model needs is not in the weights file.
    #[error("{path}: missing tensor `{name}` (expected shape {expected:?})")]
    MissingTensor {
        /// The weights file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// The shape the config implies.
        expected: Vec<usize>,
    },
    /// A tensor has a shape other than the config implies.
    #[error("{path}: tensor `{name}` has shape {found:?}, expected {expected:?} from the config")]
    ShapeMismatch {
        /// The weights file.
        path: PathBuf,
        /// The tensor name.
        name: String,
        /// The shape the config implies.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// The weights file holds a tensor the model does not have (wrong file or config).
    #[error("{path}: unexpected tensor `{name}`: not part of an Arbiter with this config")]
    UnexpectedTensor {
        /// The weights file.
        path: PathBuf,
        /// The tensor name.
        name: String,
    },
    /// A features file lacks one of the configured feature maps.
    #[error("{path}: missing feature map `{name}`")]
    MissingFeature {
        /// The features file.
        path: PathBuf,
        /// The map name (e.g. `deepstack_1`).
        name: String,
    },
    /// A feature dump (index or shard) is unusable: wrong width, NaN, missing shard, ...
    #[error("{path}: {reason}")]
    Dataset {
        /// The dump folder or shard file.
        path: PathBuf,
        /// What is wrong, naming the frame and map where one is at fault.
        reason: String,
    },
    /// The feature maps given to the forward pass do not fit the config.
    #[error("bad Arbiter input: {0}")]
    BadInput(String),
    /// A tensor operation failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, ArbiterError>;

impl ArbiterError {
    pub(crate) fn io(path: impl Into<PathBuf>, cause: std::io::Error) -> Self {
        Self::Io { path: path.into(), cause }
    }
}
