//! Vision-tower latency alone: a random `mid` (or `--preset`) checkpoint, a synthetic square
//! frame of `--side` pixels (default 256: 256 patches), `--runs` timed forwards (default 20)
//! after a warm-up. Prints the median and the fastest run.
//!
//! Run: `cargo run --release -p dualpath-qwen3vl --example encoder_speed -- --side 512`.

use std::time::Instant;

use dualpath_qwen3vl::candle_core::{DType, Device};
use dualpath_qwen3vl::preprocess::{preprocess_rgb8, ImageProcessorConfig};
use dualpath_qwen3vl::{init_checkpoint, Checkpoint, Preset, VisionModel};

fn arg(name: &str, default: &str) -> String {
    let args: Vec<String> = std::env::args().collect();
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1).cloned()).unwrap_or(default.into())
}

fn main() {
    let preset: Preset = arg("--preset", "mid").parse().expect("a preset name");
    let side: usize = arg("--side", "256").parse().expect("a side in pixels");
    let runs: usize = arg("--runs", "20").parse().expect("a run count");
    let dir = std::env::temp_dir().join(format!("encoder-speed-{}", std::process::id()));
    init_checkpoint(preset, &dir, 0).unwrap();
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &Device::Cpu).unwrap();
    let rgb: Vec<u8> = (0..side * side * 3).map(|i| ((i * 31) % 251) as u8).collect();
    let p = preprocess_rgb8(&rgb, side, side, &ImageProcessorConfig::default()).unwrap();
    let pixels = p.to_tensor(&Device::Cpu).unwrap();
    vision.forward(&pixels, &[p.grid_thw]).unwrap();
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            vision.forward(&pixels, &[p.grid_thw]).unwrap();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    println!(
        "{preset:?}: {} patches, {} threads, median of {runs}: {:.2} ms, fastest {:.2} ms",
        p.num_patches(),
        dualpath_qwen3vl::candle_core::utils::get_num_threads(),
        ms[runs / 2],
        ms[0]
    );
    let _ = std::fs::remove_dir_all(&dir);
}
