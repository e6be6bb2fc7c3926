//! Rendering and expert-rollout cost per frame (`cargo bench -p dualpath-world`).

// criterion_group! generates an undocumented function.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use dualpath_world::dataset::{generate_clip, GenConfig};
use dualpath_world::{
    generate, render, rollout, ActionThresholds, Camera, ExpertConfig, ExpertState, Preset,
};

fn bench(c: &mut Criterion) {
    let scene = generate(5, Preset::DenseUrban);
    for (w, h) in [(640, 320), (1600, 900)] {
        let cam = Camera::with_size(w, h);
        c.bench_function(&format!("render {w}x{h} dense_urban"), |b| b.iter(|| render(&scene, &cam)));
    }
    c.bench_function("expert rollout 4 s", |b| {
        b.iter(|| {
            rollout(&scene, &ExpertState::default(), &ExpertConfig::default(), &ActionThresholds::default())
        })
    });
    let cfg = GenConfig::default();
    c.bench_function("generate_clip 3 frames 640x320 (no I/O)", |b| b.iter(|| generate_clip(&cfg, 1, 0, 3)));
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
