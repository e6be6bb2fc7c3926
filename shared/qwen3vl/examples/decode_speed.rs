//! Decode throughput over a long answer: a random `mid` (or `--preset`) checkpoint, a
//! 149-token text prompt, then greedy decoding of `--tokens` tokens (default 256), median of
//! `--runs` (default 3). Prints tokens/s over the whole answer and over its last quarter,
//! where a KV cache that grows by concatenation copies the most.
//!
//! Run: `cargo run --release -p dualpath-qwen3vl --example decode_speed -- --tokens 256`.

use std::time::Instant;

use dualpath_qwen3vl::candle_core::{DType, Device};
use dualpath_qwen3vl::{init_checkpoint, Checkpoint, Preset, TextModel};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned()).unwrap_or(default.into())
}

fn main() {
    let preset: Preset = arg("--preset", "mid").parse().expect("a preset name");
    let tokens: usize = arg("--tokens", "256").parse().expect("a token count");
    let runs: usize = arg("--runs", "3").parse().expect("a run count");
    let dir = std::env::temp_dir().join(format!("decode-speed-{}", std::process::id()));
    init_checkpoint(preset, &dir, 0).unwrap();
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let ids: Vec<u32> = (0..149u32).map(|i| 300 + i % 200).collect();
    let mut text = TextModel::load(&ck.weights, &ck.config, &Device::Cpu, ids.len() + tokens + 1).unwrap();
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
    println!(
        "{preset:?}: prompt {} + {tokens} tokens, median of {runs}: {:.1} tokens/s overall, {:.1} tokens/s over the last quarter",
        ids.len(),
        whole[runs / 2],
        tail[runs / 2]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
