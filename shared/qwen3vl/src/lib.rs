//! Qwen3-VL for dualpath: the model compute behind the preprocess, encoder and decoder
//! stages.
//!
//! This crate owns: Qwen3-VL's image preprocessing ([`preprocess`]), the Hugging Face
//! checkpoint format ([`config`], [`checkpoint`], [`tokenizer`]), the vision tower with
//! its DeepStack levels ([`vision`]), the text decoder with interleaved MRoPE, DeepStack
//! injection, KV cache and sampling ([`text`]), and prompt template files ([`prompts`]; the
//! templates themselves are `dualpath_scot::prompt`).
//! It implements Qwen3-VL on candle-core/candle-nn itself rather than using
//! candle-transformers' `qwen3_vl` (private vision tower, no causal prefill mask, 1-D
//! RoPE). It must not touch transport, routing, validation or the Arbiter: those live in
//! other crates and read this crate's tensors.
//!
//! CPU runs f32 through the crate's own kernels (`ops`: column-split gemm on one thread
//! pool, fused attention, row-parallel norms and activations), which put the vision tower
//! and the decoder ahead of transformers on the same threads (docs/PERFORMANCE.md); the
//! `cuda` feature compiles the same model code for a GPU, where every op is candle's.

use std::path::{Path, PathBuf};

pub mod checkpoint;
pub mod config;
pub mod device;
pub mod file;
pub mod io;
mod ops;
pub mod preprocess;
pub mod prompts;
pub mod text;
pub mod tokenizer;
pub mod vision;

/// The candle version the crate's tensors come from (for callers without their own dependency).
pub use candle_core;
pub use checkpoint::{init_checkpoint, Checkpoint};
pub use config::{Preset, Qwen3VLConfig};
pub use device::{DeviceSpec, Precision, TextWeights};
pub use preprocess::{ImageProcessorConfig, Preprocessed};
pub use text::{GenerateOptions, Generation, TextModel};
pub use vision::{VisionModel, VisionOutput, FEATURE_MAP_NAMES};

/// Everything that can fail in this crate; each variant names the file, tensor or field.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error (not a `source`: the message already carries it).
        error: std::io::Error,
    },
    /// An image file is not a decodable PNG or JPEG.
    #[error("{path}: unreadable image: {reason}")]
    Unreadable {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        reason: String,
    },
    /// An image with a zero width or height.
    #[error("{path}: zero-sized image")]
    ZeroSized {
        /// The file.
        path: PathBuf,
    },
    /// An image whose header declares more pixels than allowed (not decoded).
    #[error("{path}: image declares {width} x {height} pixels, over the limit of {limit}")]
    OverPixelLimit {
        /// The file.
        path: PathBuf,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The configured limit in pixels.
        limit: u64,
    },
    /// A decoded image the processor cannot take (e.g. aspect ratio over 200).
    #[error("{path}: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A bad or inconsistent configuration value.
    #[error("bad config: {0}")]
    Config(String),
    /// A checkpoint folder is missing a file, a tensor, or has a tensor of the wrong shape.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// The folder or file.
        path: PathBuf,
        /// What is missing or inconsistent.
        reason: String,
    },
    /// The tokenizer failed to load, encode or decode.
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    /// A device that cannot be opened: the build, a library or the device itself is missing.
    #[error("{0}")]
    Device(String),
    /// Inputs that do not fit the model (wrong shapes, token counts, ids).
    #[error("bad input: {0}")]
    Input(String),
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl Error {
    pub(crate) fn io(path: &Path, error: std::io::Error) -> Self {
        Self::Io { path: path.to_path_buf(), error }
    }
}

/// Result alias of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
