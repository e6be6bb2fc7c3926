//! A file that exists but is not onnxruntime: a `RuntimeLoad` error naming it. Its own
//! test binary, because onnxruntime is loaded once per process.

mod common;

use candle_core::Device;
use dualpath_encoder_onnx::{OnnxEncoder, OnnxEncoderConfig, OnnxEncoderError};

#[test]
fn a_library_that_is_not_onnxruntime_is_a_load_error() {
    let cfg = OnnxEncoderConfig {
        model_path: common::fixture("tiny_vision_f16.onnx"),
        // Exists, is not a shared library.
        dylib_path: Some(common::fixture("wrong_contract.onnx")),
        intra_threads: None,
    };
    let err = OnnxEncoder::load(&cfg, &Device::Cpu).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::RuntimeLoad { .. }), "{err}");
    assert!(err.to_string().contains("wrong_contract.onnx"), "{err}");
}
