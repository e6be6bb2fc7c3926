//! Configuration of the ONNX encoder backend (serde, e.g. a section of a stage config).

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{OnnxEncoderError, Result};

/// Environment variable naming the onnxruntime shared library.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// Where the model and the runtime library are, and how to run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnnxEncoderConfig {
    /// The exported vision tower (`.onnx`, contract in docs/onnx-encoder.md).
    pub model_path: PathBuf,
    /// libonnxruntime.so.*; when absent, `ORT_DYLIB_PATH` is used.
    #[serde(default)]
    pub dylib_path: Option<PathBuf>,
    /// Threads of onnxruntime's intra-op pool (absent: onnxruntime's default).
    #[serde(default)]
    pub intra_threads: Option<usize>,
}

impl OnnxEncoderConfig {
    /// A config for `model_path` with the library from `ORT_DYLIB_PATH`.
    pub fn new(model_path: impl Into<PathBuf>) -> Self {
        Self { model_path: model_path.into(), dylib_path: None, intra_threads: None }
    }

    /// Reads a JSON config file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let bad = |reason: String| OnnxEncoderError::Config { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        serde_json::from_str(&text).map_err(|e| bad(e.to_string()))
    }

    /// The library to load: the config's `dylib_path`, else `ORT_DYLIB_PATH`.
    pub fn resolve_dylib(&self) -> Result<PathBuf> {
        resolve_dylib(self.dylib_path.as_deref(), std::env::var_os(ORT_DYLIB_ENV))
    }
}

/// The library path from an explicit setting or the environment value, checked to exist.
pub fn resolve_dylib(configured: Option<&Path>, env: Option<OsString>) -> Result<PathBuf> {
    let (path, origin) = match (configured, env) {
        (Some(p), _) => (p.to_path_buf(), "the config's dylib_path"),
        (None, Some(v)) if !v.is_empty() => (PathBuf::from(v), ORT_DYLIB_ENV),
        _ => return Err(OnnxEncoderError::RuntimeNotConfigured),
    };
    if !path.is_file() {
        return Err(OnnxEncoderError::RuntimeNotFound { path, origin });
    }
    Ok(path)
}
