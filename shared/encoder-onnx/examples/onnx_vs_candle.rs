//! Latency and output difference of the ONNX backend against the candle encoder on the
//! same checkpoint and pixels.
//!
//! `ORT_DYLIB_PATH=$(scripts/ort-dylib.sh) cargo run -p dualpath-encoder-onnx --example onnx_vs_candle -- CKPT_DIR MODEL.onnx [H W] [ITERS]`
//! (H, W in patches, even; default 32 x 32 = 1024 patches; three rounds of ITERS (default 5)
//! timed runs of each backend after a warm-up, medians over all).

use std::path::PathBuf;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use dualpath_encoder_onnx::{OnnxEncoder, OnnxEncoderConfig};
use dualpath_qwen3vl::checkpoint::Checkpoint;
use dualpath_qwen3vl::VisionModel;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 2, "usage: onnx_vs_candle CKPT_DIR MODEL.onnx [H W] [ITERS]");
    let (h, w): (usize, usize) = match (args.get(2), args.get(3)) {
        (Some(h), Some(w)) => (h.parse()?, w.parse()?),
        _ => (32, 32),
    };
    let iters: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let dev = Device::Cpu;
    let ck = Checkpoint::load(&PathBuf::from(&args[0]), &dev, DType::F32)?;
    let candle = VisionModel::load(&ck.weights, &ck.config.vision_config, &dev)?;
    let mut onnx = OnnxEncoder::load(&OnnxEncoderConfig::new(&args[1]), &dev)?;
    let grid = [1, h, w];
    let pv = Tensor::rand(-1f32, 1.0, (h * w, 1536), &dev)?;
    let (mut tc, mut to) = (Vec::new(), Vec::new());
    // Rounds of `iters` runs of one backend, then of the other, three times: runs of the two
    // interleaved one by one measure each against the other's thread pool, whose workers
    // still spin from the previous run (candle measured 81 ms that way and 41 ms alone).
    let mut a = candle.forward(&pv, &[grid])?;
    let mut b = onnx.encode(&pv, grid)?;
    for _ in 0..3 {
        for _ in 0..iters {
            let t = Instant::now();
            a = candle.forward(&pv, &[grid])?;
            tc.push(t.elapsed().as_secs_f64() * 1e3);
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
        for _ in 0..iters {
            let t = Instant::now();
            b = onnx.encode(&pv, grid)?;
            to.push(t.elapsed().as_secs_f64() * 1e3);
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let mut worst = 0f32;
    for (x, y) in b.feature_maps().into_iter().zip(a.feature_maps()) {
        let d: f32 = (x - y)?.abs()?.max_all()?.to_scalar()?;
        let m: f32 = y.abs()?.max_all()?.to_scalar()?;
        worst = worst.max(d / m);
    }
    println!(
        "{{\"patches\": {}, \"candle_median_ms\": {:.2}, \"onnx_median_ms\": {:.2}, \"max_rel_diff\": {worst:.2e}}}",
        h * w,
        median(tc),
        median(to)
    );
    Ok(())
}
