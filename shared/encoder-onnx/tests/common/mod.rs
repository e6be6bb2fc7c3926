//! Helpers shared by the ONNX encoder tests.
#![allow(dead_code)]

use std::path::PathBuf;

use candle_core::{Device, Tensor};

/// A committed fixture.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

/// The onnxruntime library from `ORT_DYLIB_PATH`; the tests that run models fail loudly
/// without it rather than pass silently.
pub fn dylib() -> PathBuf {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => panic!(
            "ORT_DYLIB_PATH is not set: the ONNX encoder tests need onnxruntime. \
             Run `python3 -m venv .venv-ort && .venv-ort/bin/pip install onnxruntime` \
             and `export ORT_DYLIB_PATH=$(scripts/ort-dylib.sh)`"
        ),
    }
}

/// Deterministic pixel rows in [-1, 1] for a grid.
pub fn pixels(grid: [usize; 3], seed: u64) -> Tensor {
    let n = grid.iter().product::<usize>();
    let vals: Vec<f32> = (0..n * 1536)
        .map(|i| {
            let x = (i as u64).wrapping_mul(2654435761).wrapping_add(seed * 40503) % 10007;
            x as f32 / 5003.5 - 1.0
        })
        .collect();
    Tensor::from_vec(vals, (n, 1536), &Device::Cpu).unwrap()
}
