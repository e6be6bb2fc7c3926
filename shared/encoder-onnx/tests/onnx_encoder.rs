//! The ONNX backend against the candle encoder on the tiny checkpoint, and its error
//! paths. Needs `ORT_DYLIB_PATH` (see docs/onnx-encoder.md).

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use common::{dylib, fixture, pixels};
use dualpath_encoder_onnx::{resolve_dylib, OnnxEncoder, OnnxEncoderConfig, OnnxEncoderError};
use dualpath_qwen3vl::checkpoint::{init_checkpoint, Weights};
use dualpath_qwen3vl::{Preset, Qwen3VLConfig, VisionModel, VisionOutput};

fn config(name: &str) -> OnnxEncoderConfig {
    OnnxEncoderConfig { model_path: fixture(name), dylib_path: Some(dylib()), intra_threads: Some(1) }
}

fn encoder(name: &str) -> OnnxEncoder {
    OnnxEncoder::load(&config(name), &Device::Cpu).unwrap()
}

/// The candle vision tower of `init_checkpoint(Tiny, seed 0)` with its weights rounded to
/// f16 and back, exactly as the fixture stores them.
fn candle_tiny() -> VisionModel {
    let dir = std::env::temp_dir().join(format!("encoder-onnx-tiny-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    init_checkpoint(Preset::Tiny, &dir, 0).unwrap();
    let cfg = Qwen3VLConfig::from_file(&dir.join("config.json")).unwrap();
    let tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .filter(|(k, _)| k.starts_with("model.visual."))
            .map(|(k, t)| (k, t.to_dtype(DType::F16).unwrap().to_dtype(DType::F32).unwrap()))
            .collect();
    let _ = std::fs::remove_dir_all(&dir);
    let w = Weights::new(tensors, dir, DType::F32);
    VisionModel::load(&w, &cfg.vision_config, &Device::Cpu).unwrap()
}

fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d: f32 = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    let m: f32 = b.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    d / m
}

fn maps(o: &VisionOutput) -> Vec<&Tensor> {
    o.feature_maps()
}

#[test]
fn onnx_export_matches_the_candle_encoder_on_several_grids() {
    let candle = candle_tiny();
    let mut onnx = encoder("tiny_vision_f16.onnx");
    assert_eq!(onnx.out_hidden_size(), Some(64));
    // The export grid, a smaller one and a tall one: the graph is grid-generic.
    for (k, grid) in [[1, 8, 12], [1, 4, 6], [1, 10, 4]].into_iter().enumerate() {
        let pv = pixels(grid, k as u64);
        let want = candle.forward(&pv, &[grid]).unwrap();
        let got = onnx.encode(&pv, grid).unwrap();
        assert_eq!(got.deepstack.len(), 3);
        for (level, (g, w)) in maps(&got).into_iter().zip(maps(&want)).enumerate() {
            assert_eq!(g.dims(), &[grid.iter().product::<usize>() / 4, 64]);
            let e = rel_err(g, w);
            eprintln!("grid {grid:?} level {level}: max |onnx - candle| / max |candle| = {e:.2e}");
            assert!(e < 1e-4, "grid {grid:?} level {level}: relative error {e}");
        }
    }
}

#[test]
fn inputs_off_the_contract_are_rejected_before_running() {
    let mut onnx = encoder("tiny_vision_f16.onnx");
    let narrow = Tensor::zeros((24, 1000), DType::F32, &Device::Cpu).unwrap();
    let err = onnx.encode(&narrow, [1, 4, 6]).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::BadInput(_)) && err.to_string().contains("1536"), "{err}");
    let err = onnx.encode(&pixels([1, 4, 6], 0), [1, 4, 8]).unwrap_err();
    assert!(err.to_string().contains("implies 32 patches"), "{err}");
    let err = onnx.encode(&pixels([1, 3, 6], 0), [1, 3, 6]).unwrap_err();
    assert!(err.to_string().contains("even"), "{err}");
    let rank3 = Tensor::zeros((1, 24, 1536), DType::F32, &Device::Cpu).unwrap();
    assert!(matches!(onnx.encode(&rank3, [1, 4, 6]), Err(OnnxEncoderError::BadInput(_))));
    // Still usable afterwards.
    assert!(onnx.encode(&pixels([1, 2, 2], 0), [1, 2, 2]).is_ok());
}

#[test]
fn a_graph_without_the_deepstack_outputs_is_rejected_at_load() {
    let err = OnnxEncoder::load(&config("wrong_contract.onnx"), &Device::Cpu).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::Contract { .. }), "{err}");
    assert!(err.to_string().contains("deepstack_0"), "{err}");
}

#[test]
fn an_expected_width_other_than_the_declared_one_is_refused() {
    let mut onnx = encoder("tiny_vision_f16.onnx");
    let err = onnx.expect_out_hidden_size(128).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::Contract { .. }), "{err}");
    assert!(err.to_string().contains("declared 64 wide, 128 expected"), "{err}");
    onnx.expect_out_hidden_size(64).unwrap();
    let out = onnx.encode(&pixels([1, 4, 6], 0), [1, 4, 6]).unwrap();
    assert_eq!(out.embeds.dims(), &[6, 64]);
}

#[test]
fn outputs_of_the_wrong_shape_are_rejected_at_run_time() {
    let mut onnx = encoder("bad_shapes.onnx");
    let err = onnx.encode(&pixels([1, 2, 2], 0), [1, 2, 2]).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::Contract { .. }), "{err}");
    assert!(err.to_string().contains("embeds") && err.to_string().contains("[1, out_hidden]"), "{err}");
}

#[test]
fn missing_or_unreadable_model_files_are_named() {
    let mut cfg = config("tiny_vision_f16.onnx");
    cfg.model_path = fixture("no_such_model.onnx");
    let err = OnnxEncoder::load(&cfg, &Device::Cpu).unwrap_err();
    assert!(
        matches!(err, OnnxEncoderError::ModelNotFound(_)) && err.to_string().contains("no_such_model.onnx"),
        "{err}"
    );
    // A file that is not ONNX: onnxruntime's refusal, naming the file.
    cfg.model_path = fixture("../common/mod.rs");
    let err = OnnxEncoder::load(&cfg, &Device::Cpu).unwrap_err();
    assert!(
        matches!(err, OnnxEncoderError::Runtime { .. }) && err.to_string().contains("common/mod.rs"),
        "{err}"
    );
}

#[test]
fn library_path_comes_from_config_then_environment_with_clear_errors() {
    // Neither set (or an empty variable): says what to set.
    for env in [None, Some("".into())] {
        let err = resolve_dylib(None, env).unwrap_err();
        assert!(matches!(err, OnnxEncoderError::RuntimeNotConfigured));
        let msg = err.to_string();
        assert!(msg.contains("ORT_DYLIB_PATH") && msg.contains("dylib_path"), "{msg}");
    }
    let err = resolve_dylib(None, Some("/nonexistent/libonnxruntime.so".into())).unwrap_err();
    assert!(
        err.to_string().contains("/nonexistent/libonnxruntime.so")
            && err.to_string().contains("from ORT_DYLIB_PATH"),
        "{err}"
    );
    // The config wins over the environment.
    let real = dylib();
    assert_eq!(resolve_dylib(Some(&real), Some("/nonexistent".into())).unwrap(), real);
    let err = resolve_dylib(Some(std::path::Path::new("/missing/lib.so")), Some(real.into_os_string()))
        .unwrap_err();
    assert!(err.to_string().contains("dylib_path"), "{err}");
    // Through the encoder: an error, not a panic.
    let mut cfg = config("tiny_vision_f16.onnx");
    cfg.dylib_path = Some("/nonexistent/libonnxruntime.so.1".into());
    let err = OnnxEncoder::load(&cfg, &Device::Cpu).unwrap_err();
    assert!(matches!(err, OnnxEncoderError::RuntimeNotFound { .. }), "{err}");
}

#[test]
fn config_reads_from_json() {
    let dir = std::env::temp_dir().join(format!("encoder-onnx-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("onnx.json");
    std::fs::write(&p, r#"{"model_path": "m.onnx", "intra_threads": 2}"#).unwrap();
    let cfg = OnnxEncoderConfig::from_file(&p).unwrap();
    assert_eq!(cfg.model_path, std::path::PathBuf::from("m.onnx"));
    assert_eq!((cfg.dylib_path, cfg.intra_threads), (None, Some(2)));
    std::fs::write(&p, r#"{"model": "m.onnx"}"#).unwrap();
    let err = OnnxEncoderConfig::from_file(&p).unwrap_err();
    assert!(err.to_string().contains("model"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}
