//! Qwen3-VL encoder and decoder on CPU: latency per image, prefill and decode
//! tokens/s at the `tiny` and `mid` presets, against Hugging Face transformers on the
//! same weights, inputs and thread count in the same run (target: not slower).
//!
//! For each preset the bench writes a random checkpoint and the inputs (a 256 x 256
//! frame preprocessed to 256 patches = 64 visual tokens, the fast prompt around it) to a
//! temporary folder, times the Rust side (median of `ITERS` runs after `WARMUP` rounds), then
//! runs `scripts/bench_hf.py` on the same folder with the same thread count, when a
//! Python with torch and transformers is found (`DUALPATH_HF_PYTHON`, else
//! `.venv/bin/python`); otherwise it prints only the Rust figures.
//!
//! Run: `cargo bench --bench qwen3vl` (`QWEN3VL_BENCH_PRESETS=tiny` to limit,
//! `QWEN3VL_BENCH_IMAGE=512` for a 512 x 512 frame: 1024 patches).

use std::path::{Path, PathBuf};
use std::time::Instant;

use dualpath_qwen3vl::candle_core::{DType, Device, Tensor};
use dualpath_qwen3vl::preprocess::{preprocess_rgb8, ImageProcessorConfig};
use dualpath_qwen3vl::prompts::{EgoState, PromptTemplate};
use dualpath_qwen3vl::tokenizer::Tokenizer;
use dualpath_qwen3vl::{init_checkpoint, Checkpoint, Preset, TextModel, VisionModel};
use dualpath_scot::DecodePath;

const ITERS: usize = 7;
/// Untimed rounds before the timed ones, on both sides: a serving process's steady state.
/// The first rounds of a new process run up to 25 % slower (the allocator is still growing
/// its heap: fresh pages fault in and are zeroed), which one warm-up round did not cover.
const WARMUP: usize = 3;
const DECODE_TOKENS: usize = 16;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn fastest(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

struct Figures {
    encoder_ms: f64,
    prefill_ms: f64,
    prefill_tps: f64,
    decode_tps: f64,
    /// The fastest run of each: on a shared VM whose speed drifts by 20-30 % between runs
    /// the minimum is the steadier estimate of each side's own speed.
    encoder_min_ms: f64,
    prefill_min_ms: f64,
}

fn rust_side(dir: &Path, ids: &[u32], pixels: &Tensor, grid: [usize; 3]) -> Figures {
    let dev = Device::Cpu;
    let ck = Checkpoint::load(dir, &dev, DType::F32).unwrap();
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &dev).unwrap();
    let mut text = TextModel::load(&ck.weights, &ck.config, &dev, ids.len() + DECODE_TOKENS).unwrap();
    let grids = [grid];
    let out = vision.forward(pixels, &grids).unwrap();
    let (mut enc, mut pre, mut dec) = (Vec::new(), Vec::new(), Vec::new());
    for round in 0..WARMUP + ITERS {
        if round == WARMUP {
            (enc, pre, dec) = (Vec::new(), Vec::new(), Vec::new());
        }
        let t = Instant::now();
        let out = vision.forward(pixels, &grids).unwrap();
        enc.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let mut logits = text.prefill_last(ids, Some((&out, &grids))).unwrap();
        pre.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        for _ in 0..DECODE_TOKENS {
            let tok = logits.argmax(0).unwrap().to_scalar::<u32>().unwrap();
            logits = text.decode_step(tok).unwrap();
        }
        dec.push(t.elapsed().as_secs_f64());
    }
    drop(out);
    let (e_min, p_min) = (fastest(&enc), fastest(&pre));
    let (e, p, d) = (median(enc), median(pre), median(dec));
    Figures {
        encoder_ms: e * 1e3,
        prefill_ms: p * 1e3,
        prefill_tps: ids.len() as f64 / p,
        decode_tps: DECODE_TOKENS as f64 / d,
        encoder_min_ms: e_min * 1e3,
        prefill_min_ms: p_min * 1e3,
    }
}

fn hf_side(dir: &Path, inputs: &Path, threads: usize) -> Option<Figures> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("DUALPATH_HF_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    if !python.exists() {
        eprintln!("  (no Python at {}: Hugging Face side skipped)", python.display());
        return None;
    }
    let out = std::process::Command::new(&python)
        .arg(root.join("scripts/bench_hf.py"))
        .args(["--model".as_ref(), dir.as_os_str(), "--inputs".as_ref(), inputs.as_os_str()])
        .args(["--threads", &threads.to_string(), "--iters", &ITERS.to_string()])
        .args(["--warmup", &WARMUP.to_string()])
        .args(["--decode-tokens", &DECODE_TOKENS.to_string()])
        .output()
        .ok()?;
    if !out.status.success() {
        eprintln!(
            "  (bench_hf.py failed: {})",
            String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or("")
        );
        return None;
    }
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    Some(Figures {
        encoder_ms: j["encoder_ms"].as_f64()?,
        prefill_ms: j["prefill_ms"].as_f64()?,
        prefill_tps: j["prefill_tps"].as_f64()?,
        decode_tps: j["decode_tps"].as_f64()?,
        encoder_min_ms: j["encoder_min_ms"].as_f64()?,
        prefill_min_ms: j["prefill_min_ms"].as_f64()?,
    })
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let presets = std::env::var("QWEN3VL_BENCH_PRESETS").unwrap_or_else(|_| "tiny,mid".into());
    let threads = dualpath_qwen3vl::candle_core::utils::get_num_threads();
    println!("qwen3vl CPU bench, {threads} threads, median of {ITERS} after {WARMUP} warm-up rounds, decode {DECODE_TOKENS} tokens");
    for name in presets.split(',') {
        let preset: Preset = name.parse().unwrap();
        let dir = std::env::temp_dir().join(format!("qwen3vl-bench-{name}-{}", std::process::id()));
        init_checkpoint(preset, &dir, 0).unwrap();
        // Inputs: a synthetic square frame (256 x 256 unless `QWEN3VL_BENCH_IMAGE` gives the
        // side in pixels, a multiple of 32) and the fast prompt around it.
        let side: usize = match std::env::var("QWEN3VL_BENCH_IMAGE") {
            Ok(s) => s.parse().ok().filter(|s| s % 32 == 0 && *s > 0).unwrap_or_else(|| {
                panic!("QWEN3VL_BENCH_IMAGE={s}: expected a side in pixels, a multiple of 32")
            }),
            Err(_) => 256,
        };
        let (w, h) = (side, side);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| ((i * 31) % 251) as u8).collect();
        let p = preprocess_rgb8(&rgb, w, h, &ImageProcessorConfig::default()).unwrap();
        let tok = Tokenizer::from_file(&dir.join("tokenizer.json")).unwrap();
        let ego = EgoState { speed_mps: 8.2, accel_mps2: -0.3, yaw_rate_rps: 0.01 };
        let prompt = PromptTemplate::builtin(DecodePath::Fast).render(&ego, "left", p.num_patches() / 4);
        let ids = tok.encode(&prompt).unwrap();
        let pixels = p.to_tensor(&Device::Cpu).unwrap();
        let inputs = dir.join("bench_inputs.safetensors");
        let ids_i64: Vec<i64> = ids.iter().map(|&i| i as i64).collect();
        let n = ids.len();
        dualpath_qwen3vl::io::save(
            &inputs,
            &[
                ("pixel_values", pixels.clone()),
                (
                    "image_grid_thw",
                    Tensor::from_vec(
                        p.grid_thw.iter().map(|&g| g as i64).collect::<Vec<_>>(),
                        (1, 3),
                        &Device::Cpu,
                    )
                    .unwrap(),
                ),
                ("input_ids", Tensor::from_vec(ids_i64, n, &Device::Cpu).unwrap()),
            ],
        )
        .unwrap();
        let ours = rust_side(&dir, &ids, &pixels, p.grid_thw);
        let hf = hf_side(&dir, &inputs, threads);
        println!("\n[{name}] {} patches, prompt {n} tokens", p.num_patches());
        println!("{:<22}{:>14}{:>14}{:>10}", "", "dualpath", "transformers", "ratio");
        let row = |label: &str, a: f64, b: Option<f64>, lower_better: bool| {
            let r = b.map(|b| if lower_better { b / a } else { a / b });
            println!(
                "{label:<22}{a:>14.2}{:>14}{:>10}",
                b.map(|b| format!("{b:.2}")).unwrap_or("-".into()),
                r.map(|r| format!("{r:.2}x")).unwrap_or("-".into())
            );
        };
        row("encoder ms/image", ours.encoder_ms, hf.as_ref().map(|h| h.encoder_ms), true);
        row("prefill ms", ours.prefill_ms, hf.as_ref().map(|h| h.prefill_ms), true);
        row("prefill tokens/s", ours.prefill_tps, hf.as_ref().map(|h| h.prefill_tps), false);
        row("decode tokens/s", ours.decode_tps, hf.as_ref().map(|h| h.decode_tps), false);
        row("encoder fastest ms", ours.encoder_min_ms, hf.as_ref().map(|h| h.encoder_min_ms), true);
        row("prefill fastest ms", ours.prefill_min_ms, hf.as_ref().map(|h| h.prefill_min_ms), true);
        let _ = std::fs::remove_dir_all(&dir);
    }
    println!("\n(ratio > 1: dualpath faster; medians, then the fastest run of each side)");
}
