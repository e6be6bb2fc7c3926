//! The error type of the ONNX encoder backend: every variant names what failed and, for
//! the runtime library, what to set.

use std::path::PathBuf;

/// Everything that can go wrong loading or running the ONNX encoder.
#[derive(Debug, thiserror::Error)]
pub enum OnnxEncoderError {
    /// Neither the config nor `ORT_DYLIB_PATH` says where onnxruntime is.
    #[error(
        "onnxruntime library not configured: set ORT_DYLIB_PATH to the path of libonnxruntime.so.* \
         (e.g. `export ORT_DYLIB_PATH=$(scripts/ort-dylib.sh)` after `pip install onnxruntime` into a venv) \
         or set `dylib_path` in the ONNX encoder config"
    )]
    RuntimeNotConfigured,
    /// The configured library file does not exist.
    #[error(
        "onnxruntime library {path} (from {origin}) does not exist; point {origin} at libonnxruntime.so.*"
    )]
    RuntimeNotFound {
        /// The path tried.
        path: PathBuf,
        /// Where the path came from: `ORT_DYLIB_PATH` or the config's `dylib_path`.
        origin: &'static str,
    },
    /// The library exists but could not be loaded (not onnxruntime, too old, wrong arch).
    #[error("cannot load onnxruntime from {path}: {reason}")]
    RuntimeLoad {
        /// The library.
        path: PathBuf,
        /// What the loader said.
        reason: String,
    },
    /// The `.onnx` file does not exist.
    #[error("ONNX model {0} does not exist")]
    ModelNotFound(PathBuf),
    /// onnxruntime refused the model or failed running it.
    #[error("onnxruntime ({path}): {reason}")]
    Runtime {
        /// The model.
        path: PathBuf,
        /// What onnxruntime said.
        reason: String,
    },
    /// The model does not follow the encoder contract (docs/onnx-encoder.md).
    #[error("ONNX model {path} breaks the encoder contract: {reason}")]
    Contract {
        /// The model.
        path: PathBuf,
        /// The missing or mistyped input/output.
        reason: String,
    },
    /// The config file could not be read or parsed.
    #[error("ONNX encoder config {path}: {reason}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// Inputs that do not fit the contract (shapes, grid).
    #[error("bad encoder input: {0}")]
    BadInput(String),
    /// A tensor conversion failed.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Shorthand for results of this crate.
pub type Result<T> = std::result::Result<T, OnnxEncoderError>;
