//! Lower precision against f32 on random checkpoints: the same image and prompt through the
//! vision tower and the text decoder in bf16, in f16 and with block-quantized text weights
//! give logits close to f32's, and a format a layer cannot take is refused by name.

use candle_core::{Device, Tensor};
use dualpath_qwen3vl::preprocess::{preprocess_rgb8, ImageProcessorConfig};
use dualpath_qwen3vl::{init_checkpoint, Checkpoint, Precision, Preset, TextModel, TextWeights, VisionModel};

/// The last-position logits of one image + 40-token prompt, and the first 4 greedy tokens.
fn run(preset: Preset, precision: Precision, weights: TextWeights) -> Result<(Tensor, Vec<u32>), String> {
    let dir = std::env::temp_dir().join(format!(
        "qwen3vl-precision-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    init_checkpoint(preset, &dir, 5).unwrap();
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&dir, &dev, precision.dtype()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let rgb: Vec<u8> = (0..96 * 64 * 3).map(|i| (i * 13 % 256) as u8).collect();
    let cfg = ImageProcessorConfig { min_pixels: 1024, ..Default::default() };
    let p = preprocess_rgb8(&rgb, 96, 64, &cfg).unwrap();
    let grids = [p.grid_thw];
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &dev).unwrap();
    let vis = vision.forward(&p.to_tensor(&dev).unwrap(), &grids).unwrap();
    let image_pad = ck.config.image_token_id;
    let vision_start = ck.config.vision_start_token_id;
    let mut ids: Vec<u32> = (0..20).map(|i| 10 + i * 3).collect();
    ids.push(vision_start);
    ids.extend(std::iter::repeat_n(image_pad, p.num_patches() / 4));
    ids.extend((0..20).map(|i| 30 + i * 5));
    let mut text = TextModel::load(&ck.weights, &ck.config, &dev, ids.len() + 8).unwrap();
    text.quantize(weights).map_err(|e| e.to_string())?;
    let logits = text.prefill_last(&ids, Some((&vis, &grids))).unwrap();
    let mut tokens = Vec::new();
    let mut next = logits.clone();
    for _ in 0..4 {
        let t = next.argmax(0).unwrap().to_scalar::<u32>().unwrap();
        tokens.push(t);
        next = text.decode_step(t).unwrap();
    }
    Ok((logits, tokens))
}

/// Largest |a - b| over the logits, relative to f32's spread of them.
fn relative_error(a: &Tensor, reference: &Tensor) -> f32 {
    let diff: f32 = (a - reference).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    let spread: f32 = reference.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    diff / spread.max(1e-6)
}

#[test]
fn lower_precisions_stay_close_to_f32() {
    let (reference, _) = run(Preset::Small, Precision::F32, TextWeights::Dense).unwrap();
    for (precision, weights, bound) in [
        (Precision::Bf16, TextWeights::Dense, 0.08),
        (Precision::F16, TextWeights::Dense, 0.02),
        (Precision::F32, TextWeights::Q8_0, 0.03),
    ] {
        let (logits, _) = run(Preset::Small, precision, weights).unwrap();
        assert_eq!(logits.dims(), reference.dims());
        let err = relative_error(&logits, &reference);
        assert!(
            err < bound,
            "{precision} {weights}: logits off f32 by {err:.4} of their spread (bound {bound})"
        );
        assert!(err > 0.0, "{precision} {weights}: bit-identical to f32, so the setting was not applied");
    }
}

#[test]
fn q4k_runs_where_every_width_is_a_multiple_of_256_and_is_refused_by_name_elsewhere() {
    // The small preset's hidden width is 128: Q4_K's 256-weight blocks do not fit it.
    let e = run(Preset::Small, Precision::F32, TextWeights::Q4K).unwrap_err();
    assert!(e.contains("text_weights = \"q4k\"") && e.contains("layer 0") && e.contains("256"), "{e}");
    // The mid preset's (512, 1536) do. 4-bit blocks of random Gaussian weights lose more
    // than trained ones, over 8 layers: the bound is loose, and tighter for Q8_0 beside it.
    let (reference, _) = run(Preset::Mid, Precision::F32, TextWeights::Dense).unwrap();
    let (q4, _) = run(Preset::Mid, Precision::F32, TextWeights::Q4K).unwrap();
    let (q8, _) = run(Preset::Mid, Precision::F32, TextWeights::Q8_0).unwrap();
    let (e4, e8) = (relative_error(&q4, &reference), relative_error(&q8, &reference));
    assert!(e8 > 0.0 && e8 < 0.05, "q8_0 logits off f32 by {e8:.4} of their spread");
    assert!(e4 > e8 && e4 < 0.5, "q4k logits off f32 by {e4:.4} of their spread (q8_0: {e8:.4})");
}
