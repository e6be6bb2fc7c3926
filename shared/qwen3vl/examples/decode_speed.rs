//! Decode throughput over a long answer: a random `mid` (or `--preset`) checkpoint in
//! `--dtype` (f32, bf16, f16) with `--text-weights` (dense, q8_0, q4k), a 149-token text
//! prompt, then greedy decoding of `--tokens` tokens (default 256), median of `--runs`
//! (default 3). Prints tokens/s over the whole answer and over its last quarter, where a KV
//! cache that grows by concatenation copies the most, and the roofline: the weight bytes one
//! token reads, against this machine's memory bandwidth measured by a 256 MiB copy.
//!
//! Run: `cargo run --release -p dualpath-qwen3vl --example decode_speed -- --tokens 256
//! --dtype f32 --text-weights q8_0`.

use std::time::Instant;

use dualpath_qwen3vl::candle_core::Device;
use dualpath_qwen3vl::{
    init_checkpoint, Checkpoint, Precision, Preset, Qwen3VLConfig, TextModel, TextWeights,
};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned()).unwrap_or(default.into())
}

fn main() {
    let preset: Preset = arg("--preset", "mid").parse().expect("a preset name");
    let tokens: usize = arg("--tokens", "256").parse().expect("a token count");
    let runs: usize = arg("--runs", "3").parse().expect("a run count");
    let precision: Precision = arg("--dtype", "f32").parse().expect("a dtype");
    let weights: TextWeights = arg("--text-weights", "dense").parse().expect("a weight format");
    let dir = std::env::temp_dir().join(format!("decode-speed-{}", std::process::id()));
    init_checkpoint(preset, &dir, 0).unwrap();
    let ck = Checkpoint::load(&dir, &Device::Cpu, precision.dtype()).unwrap();
    let ids: Vec<u32> = (0..149u32).map(|i| 300 + i % 200).collect();
    let mut text = TextModel::load(&ck.weights, &ck.config, &Device::Cpu, ids.len() + tokens + 1).unwrap();
    text.quantize(weights).unwrap();
    let (mut whole, mut tail) = (Vec::new(), Vec::new());
    for _ in 0..runs {
        let mut logits = text.prefill_last(&ids, None).unwrap();
        let start = Instant::now();
        let mut tail_start = start;
        for i in 0..tokens {
            if i == tokens * 3 / 4 {
                tail_start = Instant::now();
            }
            let tok = logits.argmax(0).unwrap().to_scalar::<u32>().unwrap();
            logits = text.decode_step(tok).unwrap();
        }
        whole.push(tokens as f64 / start.elapsed().as_secs_f64());
        tail.push((tokens - tokens * 3 / 4) as f64 / tail_start.elapsed().as_secs_f64());
    }
    whole.sort_by(f64::total_cmp);
    tail.sort_by(f64::total_cmp);
    let bytes = weight_bytes_per_token(&ck.config, precision, weights);
    let bandwidth = copy_bandwidth();
    let roofline = bandwidth / bytes;
    println!(
        "{preset:?} {precision} {weights}: prompt {} + {tokens} tokens, median of {runs}: {:.1} tokens/s overall, \
         {:.1} tokens/s over the last quarter; {:.1} MB of weights a token, memory {:.1} GB/s, \
         roofline {:.1} tokens/s ({:.0} % reached)",
        ids.len(),
        whole[runs / 2],
        tail[runs / 2],
        bytes / 1e6,
        bandwidth / 1e9,
        roofline,
        100.0 * whole[runs / 2] / roofline
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The bytes of weights one decoded token reads: every linear layer of the text decoder and
/// the LM head, in their format (the embedding lookup and norms are a few rows).
fn weight_bytes_per_token(cfg: &Qwen3VLConfig, precision: Precision, weights: TextWeights) -> f64 {
    let t = &cfg.text_config;
    let (d, hd) = (t.hidden_size, t.head_dim);
    let (nq, nkv) = (t.num_attention_heads * hd, t.num_key_value_heads * hd);
    let per_layer = d * (nq + 2 * nkv) + nq * d + 2 * t.intermediate_size * d + t.intermediate_size * d;
    let params = (per_layer * t.num_hidden_layers + t.vocab_size * d) as f64;
    let bytes_per_weight = match (weights, precision) {
        (TextWeights::Q8_0, _) => 34.0 / 32.0,
        (TextWeights::Q4K, _) => 144.0 / 256.0,
        (TextWeights::Dense, Precision::F32) => 4.0,
        (TextWeights::Dense, _) => 2.0,
    };
    params * bytes_per_weight
}

/// Memory bandwidth in bytes/s: the best of 5 copies of 256 MiB, counting the bytes read and
/// written (a copy streams both, as a decode streams its weights in).
fn copy_bandwidth() -> f64 {
    let n = 256 << 20;
    let src = vec![1u8; n];
    let mut dst = vec![0u8; n];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let start = Instant::now();
        dst.copy_from_slice(&src);
        best = best.min(start.elapsed().as_secs_f64());
        std::hint::black_box(&dst);
    }
    2.0 * n as f64 / best
}
