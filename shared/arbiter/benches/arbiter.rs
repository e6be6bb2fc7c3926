//! The Arbiter's cost against the fast path's at the same preset (docs/arbiter.md,
//! "Lightweight 4B Arbiter").
//!
//! 1. criterion: the Arbiter's forward pass on random features, `tiny` at 4 x 55 tokens (the
//!    shipped 640 x 320 frames) and the lightweight `qwen3vl-4b` at 4 x 1400 tokens (a
//!    1600 x 900 frame: 100 x 56 patches, merged 2 x 2).
//! 2. the same-run reference (skipped when `ARBITER_BENCH_SKIP_FAST_PATH` is set): median
//!    times of the `qwen3vl-4b` Arbiter and of the fast path's unavoidable part at the 4B
//!    preset, the text model's prefill over the frame's 1400 visual tokens + the fast prompt.
//!    A full 4B text model is 36 layers and 16 GB of f32 weights, more than this 2-core
//!    machine can hold beside other work, so the prefill is timed once with 1 and once with 2
//!    layers of the 4B shape (random weights; ~0.3 TFLOP per layer) and extrapolated linearly,
//!    `T36 = T1 + 35 * (T2 - T1)`; the vision tower (shared by both paths, before the
//!    Arbiter) and the ~10 decode steps are left out, so the fast path is *under*-estimated
//!    and the printed ratio Arbiter / fast path is an upper bound.
//!
//! Run: `cargo bench -p dualpath-arbiter --bench arbiter` (write `uptime` beside the figures).

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use criterion::Criterion;
use dualpath_arbiter::{Arbiter, ArbiterConfig, FeatureMaps};
use dualpath_qwen3vl::checkpoint::{tensor_shapes, Weights};
use dualpath_qwen3vl::{Preset, Qwen3VLConfig, TextModel, VisionOutput};

/// Visual tokens of a 1600 x 900 frame: 1600 x 896 after resizing to multiples of 32, 100 x 56
/// patches of 16, 1400 tokens after the 2 x 2 merge.
const GRID: [usize; 3] = [1, 56, 100];
const TOKENS: usize = 1400;

fn frame(cfg: &ArbiterConfig, n: usize) -> FeatureMaps {
    let maps = (0..cfg.num_levels)
        .map(|_| Tensor::randn(0f32, 1.0, (n, cfg.feature_dim), &Device::Cpu).unwrap())
        .collect();
    FeatureMaps::new(maps).unwrap()
}

fn bench_arbiter(c: &mut Criterion) {
    let mut g = c.benchmark_group("arbiter");
    g.sample_size(10);
    for (preset, n) in [("tiny", 55), ("qwen3vl-4b", TOKENS)] {
        let cfg = ArbiterConfig::preset(preset).unwrap();
        let arbiter = Arbiter::init(cfg.clone(), 0, &Device::Cpu).unwrap();
        let f = frame(&cfg, n);
        g.bench_function(format!("{preset}/4x{n}"), |b| b.iter(|| arbiter.score(&f).unwrap()));
    }
    g.finish();
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median prefill time (ms) of a 4B-shaped text model with `layers` layers over the frame.
fn prefill_ms(layers: usize, runs: usize) -> f64 {
    let mut cfg = Qwen3VLConfig::preset(Preset::Qwen4B, None);
    cfg.text_config.num_hidden_layers = layers;
    let d = cfg.text_config.hidden_size;
    let dev = Device::Cpu;
    let mut tensors = HashMap::new();
    for (name, shape) in tensor_shapes(&cfg) {
        if name.starts_with("model.visual") {
            continue;
        }
        let t = if name.contains("norm") {
            Tensor::ones(shape.as_slice(), DType::F32, &dev).unwrap()
        } else {
            let fan_in: usize = shape[1..].iter().product::<usize>().max(1);
            Tensor::randn(0f32, (1.0 / (fan_in as f64).sqrt()) as f32, shape.as_slice(), &dev).unwrap()
        };
        tensors.insert(name, t);
    }
    let weights = Weights::new(tensors, "random 4B-shaped text model".into(), DType::F32);
    let mut text = TextModel::load(&weights, &cfg, &dev, TOKENS + 128).unwrap();
    let vision = VisionOutput {
        embeds: Tensor::randn(0f32, 1.0, (TOKENS, d), &dev).unwrap(),
        deepstack: (0..3).map(|_| Tensor::randn(0f32, 1.0, (TOKENS, d), &dev).unwrap()).collect(),
    };
    // The fast prompt's text is about 100 tokens around the image: any ids outside the image
    // span cost the same.
    let mut ids: Vec<u32> = (0..60).map(|i| 1000 + i).collect();
    ids.push(cfg.vision_start_token_id);
    ids.extend(std::iter::repeat_n(cfg.image_token_id, TOKENS));
    ids.push(cfg.vision_end_token_id);
    ids.extend((0..40).map(|i| 2000 + i));
    let grids = [GRID];
    let mut times = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        text.prefill_last(&ids, Some((&vision, &grids))).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    median(times)
}

fn fast_path_reference() {
    let cfg = ArbiterConfig::preset("qwen3vl-4b").unwrap();
    let arbiter = Arbiter::init(cfg.clone(), 0, &Device::Cpu).unwrap();
    let f = frame(&cfg, TOKENS);
    arbiter.score(&f).unwrap();
    let arbiter_ms = median(
        (0..5)
            .map(|_| {
                let t = Instant::now();
                arbiter.score(&f).unwrap();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    let t1 = prefill_ms(1, 1);
    let t2 = prefill_ms(2, 1);
    let t36 = t1 + 35.0 * (t2 - t1);
    println!(
        "{{\"arbiter\": \"qwen3vl-4b\", \"arbiter_params\": {}, \"tokens\": \"4x{TOKENS}\", \"arbiter_ms\": {arbiter_ms:.1}, \
         \"prefill_1_layer_ms\": {t1:.0}, \"prefill_2_layers_ms\": {t2:.0}, \"fast_path_prefill_36_layers_ms_extrapolated\": {t36:.0}, \
         \"arbiter_over_fast_path\": {:.4}}}",
        arbiter.num_parameters(),
        arbiter_ms / t36
    );
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    bench_arbiter(&mut c);
    c.final_summary();
    if std::env::var_os("ARBITER_BENCH_SKIP_FAST_PATH").is_none() {
        fast_path_reference();
    }
}
