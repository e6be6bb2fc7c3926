//! Forward latency of the Arbiter on random features.
//!
//! `cargo run --release -p dualpath-arbiter --example arbiter_bench -- [PRESET] [N] [BATCH] [ITERS]`
//! (defaults: qwen3vl-4b, 256 tokens per map, batch 1, 5 iterations after one warm-up).

use std::time::Instant;

use candle_core::{Device, Tensor};
use dualpath_arbiter::{Arbiter, ArbiterConfig, FeatureMaps};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset = args.first().map(String::as_str).unwrap_or("qwen3vl-4b");
    let n: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(256);
    let batch: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let iters: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let device = if cfg!(feature = "cuda") { Device::new_cuda(0)? } else { Device::Cpu };
    let cfg = ArbiterConfig::preset(preset)?;
    let t0 = Instant::now();
    let arbiter = Arbiter::init(cfg.clone(), 0, &device)?;
    let init_s = t0.elapsed().as_secs_f64();
    let frames = (0..batch)
        .map(|_| {
            let maps = (0..cfg.num_levels)
                .map(|_| Tensor::randn(0f32, 1.0, (n, cfg.feature_dim), &device))
                .collect::<Result<Vec<_>, _>>()?;
            Ok(FeatureMaps::new(maps)?)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    arbiter.score_batch(&frames)?;
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        let p = arbiter.score_batch(&frames)?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{{\"preset\": \"{preset}\", \"params\": {}, \"tokens_per_map\": {n}, \"levels\": {}, \"batch\": {batch}, \"device\": \"{:?}\", \"init_s\": {init_s:.2}, \"median_ms\": {:.2}, \"min_ms\": {:.2}, \"max_ms\": {:.2}}}",
        arbiter.num_parameters(),
        cfg.num_levels,
        device.location(),
        times[times.len() / 2],
        times[0],
        times[times.len() - 1]
    );
    Ok(())
}
