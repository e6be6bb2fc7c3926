//! Generation on the tiny random checkpoint: the KV cache agrees with a full prefill,
//! greedy stops on the stop token, seeded sampling repeats, prompts fit the model.

use candle_core::{DType, Device, Tensor};
use dualpath_qwen3vl::preprocess::{preprocess_rgb8, ImageProcessorConfig};
use dualpath_qwen3vl::prompts::{EgoState, PromptTemplate};
use dualpath_qwen3vl::tokenizer::Tokenizer;
use dualpath_qwen3vl::{init_checkpoint, Checkpoint, GenerateOptions, Preset, TextModel, VisionModel};
use dualpath_scot::DecodePath;

fn tiny() -> (Checkpoint, Tokenizer) {
    let dir = std::env::temp_dir().join(format!(
        "qwen3vl-gen-{}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    init_checkpoint(Preset::Tiny, &dir, 3).unwrap();
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let tok = ck.tokenizer().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (ck, tok)
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
}

#[test]
fn cached_decode_equals_full_prefill_and_generation_behaves() {
    let (ck, tok) = tiny();
    let dev = Device::Cpu;
    let rgb: Vec<u8> = (0..96 * 64 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let cfg = ImageProcessorConfig { min_pixels: 1024, ..Default::default() };
    let p = preprocess_rgb8(&rgb, 96, 64, &cfg).unwrap();
    let grids = [p.grid_thw];
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &dev).unwrap();
    let vis = vision.forward(&p.to_tensor(&dev).unwrap(), &grids).unwrap();
    assert_eq!(vis.feature_maps().len(), 4);
    let ego = EgoState { speed_mps: 3.0, accel_mps2: 0.0, yaw_rate_rps: 0.0 };
    let prompt = PromptTemplate::builtin(DecodePath::Fast).render(&ego, "straight", p.num_patches() / 4);
    let ids = tok.encode(&prompt).unwrap();

    let mut text = TextModel::load(&ck.weights, &ck.config, &dev, 512).unwrap();
    // Prefill + 3 cached steps must equal one prefill over the extended sequence.
    let mut logits = text.prefill_last(&ids, Some((&vis, &grids))).unwrap();
    let mut seq = ids.clone();
    for _ in 0..3 {
        let next = logits.argmax(0).unwrap().to_scalar::<u32>().unwrap();
        seq.push(next);
        logits = text.decode_step(next).unwrap();
    }
    assert_eq!(text.cache_len(), seq.len());
    let full = text.prefill(&seq, Some((&vis, &grids))).unwrap();
    let last = full.get(seq.len() - 1).unwrap();
    assert!(max_diff(&logits, &last) < 1e-4, "cached decode differs from full prefill");

    // Greedy generation reproduces those tokens and stops on a stop token.
    let greedy = GenerateOptions { max_new_tokens: 3, ..Default::default() };
    let g = text.generate(&ids, Some((&vis, &grids)), &greedy).unwrap();
    assert_eq!(g.tokens, seq[ids.len()..].to_vec());
    assert!(!g.stopped && g.ttft <= g.total && g.prompt_tokens == ids.len());
    let stop = GenerateOptions { max_new_tokens: 10, stop_tokens: vec![g.tokens[0]], ..Default::default() };
    let s = text.generate(&ids, Some((&vis, &grids)), &stop).unwrap();
    assert!(s.stopped);
    assert_eq!(s.tokens, g.tokens[..1].to_vec());

    // Truncated back to the prompt, decoding goes on as from a fresh prefill of it.
    let first = text.prefill_last(&ids, Some((&vis, &grids))).unwrap();
    let a = text.decode_step(seq[ids.len()]).unwrap();
    text.decode_step(0).unwrap();
    text.truncate(ids.len()).unwrap();
    assert_eq!(text.cache_len(), ids.len());
    let b = text.decode_step(seq[ids.len()]).unwrap();
    assert!(max_diff(&a, &b) < 1e-5, "a truncated cache decodes differently");
    assert_eq!(first.argmax(0).unwrap().to_scalar::<u32>().unwrap(), seq[ids.len()]);
    for bad in [0, text.cache_len() + 1] {
        let err = text.truncate(bad).unwrap_err();
        assert!(err.to_string().contains("truncate the KV cache"), "{err}");
    }

    // Seeded sampling: same seed, same tokens.
    let hot =
        GenerateOptions { max_new_tokens: 8, temperature: 1.5, top_p: 0.95, seed: 11, stop_tokens: vec![] };
    let a = text.generate(&ids, Some((&vis, &grids)), &hot).unwrap();
    let b = text.generate(&ids, Some((&vis, &grids)), &hot).unwrap();
    assert_eq!(a.tokens, b.tokens);
    assert_eq!(a.tokens.len(), 8);
    assert!(a.decode_tokens_per_s() > 0.0);

    // Mismatched image-token count is a clear error.
    let short: Vec<u32> = ids.iter().copied().filter(|&t| t != ck.config.image_token_id).collect();
    let err = text.prefill(&short, Some((&vis, &grids))).unwrap_err();
    assert!(err.to_string().contains("image tokens"), "{err}");
}

#[test]
fn text_only_prompt_uses_plain_positions() {
    let (ck, tok) = tiny();
    let mut text = TextModel::load(&ck.weights, &ck.config, &Device::Cpu, 64).unwrap();
    let ids = tok.encode("<|im_start|>user\nspeed 3 m/s<|im_end|>\n<|im_start|>assistant\n").unwrap();
    let full = text.prefill(&ids, None).unwrap();
    // Causality: the logits of a prefix do not depend on later tokens.
    let prefix = text.prefill(&ids[..5], None).unwrap();
    let scale: f32 = full.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
    let d = max_diff(&prefix, &full.narrow(0, 0, 5).unwrap());
    assert!(d <= 1e-5 * scale, "prefix logits moved by {d} (scale {scale})");
    let err = text.decode_step(u32::MAX).unwrap_err();
    assert!(err.to_string().contains("vocabulary"), "{err}");
}

#[test]
fn the_kv_cache_is_fixed_at_load_refuses_overflow_and_forks_decode_independently() {
    let (ck, tok) = tiny();
    let ids = tok.encode("<|im_start|>user\nspeed 3 m/s<|im_end|>\n<|im_start|>assistant\n").unwrap();
    let n = ids.len();
    let mut text = TextModel::load(&ck.weights, &ck.config, &Device::Cpu, n + 2).unwrap();
    assert_eq!(text.cache_capacity(), n + 2);
    let mut logits = text.prefill_last(&ids, None).unwrap();
    for _ in 0..2 {
        let next = logits.argmax(0).unwrap().to_scalar::<u32>().unwrap();
        logits = text.decode_step(next).unwrap();
    }
    assert_eq!(text.cache_len(), n + 2);
    let err = text.decode_step(1).unwrap_err().to_string();
    assert!(err.contains("do not fit the KV cache of") && err.contains(&format!("{}", n + 2)), "{err}");
    assert!(TextModel::load(&ck.weights, &ck.config, &Device::Cpu, 0).is_err());
    let too_long: Vec<u32> = ids.iter().cycle().take(n + 3).copied().collect();
    assert!(text.prefill(&too_long, None).unwrap_err().to_string().contains("KV cache"));

    // A fork shares the weights and has a cache of its own: interleaving two sequences
    // gives each the logits it gets alone.
    let mut a = TextModel::load(&ck.weights, &ck.config, &Device::Cpu, 64).unwrap();
    let mut b = a.fork(64).unwrap();
    let other = tok.encode("<|im_start|>user\nturn left<|im_end|>\n").unwrap();
    let alone_a = a.prefill_last(&ids, None).unwrap();
    let alone_b = b.prefill_last(&other, None).unwrap();
    let step_b_alone = b.decode_step(5).unwrap();
    a.prefill_last(&ids, None).unwrap();
    b.prefill_last(&other, None).unwrap();
    let step_a = a.decode_step(7).unwrap();
    let step_b = b.decode_step(5).unwrap();
    assert!(max_diff(&step_b, &step_b_alone) < 1e-6);
    let mut c = a.fork(64).unwrap();
    assert!(max_diff(&c.prefill_last(&ids, None).unwrap(), &alone_a) < 1e-6);
    assert!(max_diff(&c.decode_step(7).unwrap(), &step_a) < 1e-6);
    assert!(max_diff(&alone_b, &b.prefill_last(&other, None).unwrap()) < 1e-6);
}
