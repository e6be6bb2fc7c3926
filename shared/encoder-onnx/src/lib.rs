//! A second vision-encoder backend for dualpath: runs a Qwen3-VL vision tower exported to
//! ONNX (contract in docs/onnx-encoder.md; exporter `scripts/export_vision_onnx.py`) with
//! onnxruntime through `ort`, and returns the candle encoder's [`VisionOutput`] (the
//! visual embeddings and three DeepStack levels).
//!
//! The onnxruntime library is loaded at run time (`ort`'s `load-dynamic`): the path comes
//! from the config's `dylib_path` or `ORT_DYLIB_PATH` (the `onnxruntime` wheel's
//! `capi/libonnxruntime.so.*`; `scripts/ort-dylib.sh` prints it). When neither is set the
//! backend returns [`OnnxEncoderError::RuntimeNotConfigured`], never a panic.
//!
//! This crate owns only the ONNX backend; it must not touch the candle model code in
//! `dualpath-qwen3vl` (whose output type it reuses), preprocessing, or the Arbiter.

pub mod config;
pub mod encoder;
pub mod error;

pub use config::{resolve_dylib, OnnxEncoderConfig, ORT_DYLIB_ENV};
pub use dualpath_qwen3vl::VisionOutput;
pub use encoder::{OnnxEncoder, INPUTS, MERGE_UNIT, OUTPUTS, PATCH_DIM};
pub use error::{OnnxEncoderError, Result};
