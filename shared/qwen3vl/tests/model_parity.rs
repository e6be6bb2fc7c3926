//! The tiny checkpoint written by `init_checkpoint(Tiny, seed 0)` against Hugging Face
//! transformers' `Qwen3VLForConditionalGeneration` on the same folder
//! (fixtures from `scripts/make_model_fixtures.py`): vision embeddings, the three
//! DeepStack levels, prefill logits, greedy tokens and decode-step logits.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use dualpath_qwen3vl::checkpoint::{init_checkpoint, Checkpoint};
use dualpath_qwen3vl::text::rope_index;
use dualpath_qwen3vl::{Preset, TextModel, VisionModel};

fn fixture() -> std::collections::HashMap<String, Tensor> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model/tiny.safetensors");
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

/// max |a - b| / max |b|.
fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    let d: f32 = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    let m: f32 = b.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    d / m
}

fn load_tiny() -> Checkpoint {
    let dir = std::env::temp_dir().join(format!("qwen3vl-parity-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    init_checkpoint(Preset::Tiny, &dir, 0).unwrap();
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    ck
}

#[test]
fn tiny_model_matches_transformers() {
    let fx = fixture();
    let ck = load_tiny();
    // Same checkpoint as the one transformers ran? (sorted names, f64 sums)
    let names: Vec<String> = serde_json::from_str(
        &std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/model/tiny_weight_names.json"),
        )
        .unwrap(),
    )
    .unwrap();
    let sums: Vec<f64> = fx["weight_sums"].to_vec1().unwrap();
    let shapes: std::collections::HashMap<_, _> =
        dualpath_qwen3vl::checkpoint::tensor_shapes(&ck.config).into_iter().collect();
    assert_eq!(names.len(), shapes.len(), "tensor set differs from the fixture's");
    for (n, want) in names.iter().zip(&sums) {
        let t = ck.weights.get(n, &shapes[n]).unwrap();
        let got: f64 = t.to_dtype(DType::F64).unwrap().sum_all().unwrap().to_scalar().unwrap();
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1.0),
            "{n}: checkpoint drifted from the fixture; rerun scripts/make_model_fixtures.py"
        );
    }

    let dev = Device::Cpu;
    let pixels = fx["pixel_values_f16"].to_dtype(DType::F32).unwrap();
    let g: Vec<i64> = fx["image_grid_thw"].flatten_all().unwrap().to_vec1().unwrap();
    let grid = [[g[0] as usize, g[1] as usize, g[2] as usize]];
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &dev).unwrap();
    let out = vision.forward(&pixels, &grid).unwrap();
    let mut report = Vec::new();
    let e = rel_err(&out.embeds, &fx["embeds"]);
    report.push(("embeds", e));
    for i in 0..3 {
        report.push(("deepstack", rel_err(&out.deepstack[i], &fx[&format!("deepstack_{i}")])));
    }

    let ids: Vec<i64> = fx["input_ids"].to_vec1().unwrap();
    let ids: Vec<u32> = ids.iter().map(|&i| i as u32).collect();
    let ri = rope_index(&ids, &grid, ck.config.image_token_id, ck.config.vision_start_token_id, 2).unwrap();
    let want_pos: Vec<Vec<i64>> = fx["position_ids"].to_vec2().unwrap();
    assert_eq!(ri.positions.to_vec(), want_pos, "rope index");
    let want_delta: Vec<i64> = fx["rope_delta"].to_vec1().unwrap();
    assert_eq!(ri.delta, want_delta[0]);

    let mut text = TextModel::load(&ck.weights, &ck.config, &dev, 1024).unwrap();
    let logits = text.prefill(&ids, Some((&out, &grid))).unwrap();
    report.push(("prefill_logits", rel_err(&logits, &fx["prefill_logits"])));

    // Greedy decode: the same tokens, and each step's logits.
    let want_tokens: Vec<i64> = fx["decode_tokens"].to_vec1().unwrap();
    let want_logits = &fx["decode_logits"];
    let mut last = logits.get(logits.dim(0).unwrap() - 1).unwrap();
    for (step, &want) in want_tokens.iter().enumerate() {
        report.push(("step_logits", rel_err(&last, &want_logits.get(step).unwrap())));
        let tok = last.argmax(0).unwrap().to_scalar::<u32>().unwrap();
        assert_eq!(tok as i64, want, "greedy token {step}");
        if step + 1 < want_tokens.len() {
            last = text.decode_step(tok).unwrap();
        }
    }
    for (name, e) in &report {
        eprintln!("{name}: rel err {e:.2e}");
        assert!(*e <= 1e-4, "{name}: relative error {e} > 1e-4");
    }

    // The cache is reusable: reset + the same prefill gives the same logits.
    let again = text.prefill(&ids, Some((&out, &grid))).unwrap();
    assert_eq!(rel_err(&again, &logits), 0.0);
}
