//! S-CoT gate and evaluation costs on one core, against these targets:
//! - parse + validate one typical slow output: under 5 µs;
//! - `eval` on 100k samples (JSON decoding of both files + metrics): under 1 s.
//!
//! Each group also times a baseline in the same run, so results read as ratios
//! on any machine: scanning the text's lines (the least any parser must do),
//! and decoding the JSON lines into `serde_json::Value` (the least any reader
//! of the files must do).
//!
//! Run: `cargo bench --bench scot`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dualpath_scot::{check_output, evaluate, LineOutcome, MetaAction, RecordDecoder};

/// A typical slow answer: three objects, a reasoning of ~150 characters.
const TYPICAL: &str = "environment: weather=rain; lighting=dusk; visibility=reduced; signal=green; zone=intersection
critical_objects: vehicle(region=ego_path, distance=near, motion=leading, certainty=certain); pedestrian(region=periphery, distance=near, motion=crossing, certainty=uncertain); cyclist(region=right_lane, distance=far, motion=leading, certainty=certain)
lanes: left=available; current=occupied; right=conditional; route=keep
intention: keep_lane, follow
reasoning: A car leads us closely through the wet intersection while a pedestrian waits at the curb; keep the lane and follow at a safe gap without speeding up.
action: lateral=straight; longitudinal=decelerate";

fn gate(c: &mut Criterion) {
    assert!(check_output(TYPICAL).unwrap().passes());
    let mut g = c.benchmark_group("gate");
    g.throughput(Throughput::Elements(1));
    g.bench_function("baseline_line_scan", |b| {
        b.iter(|| black_box(TYPICAL).split('\n').map(|l| l.trim().len()).sum::<usize>())
    });
    g.bench_function("parse_validate_typical", |b| {
        b.iter(|| check_output(black_box(TYPICAL)).unwrap().passes())
    });
    g.finish();
}

/// 100k label and prediction lines: a mix of fast answers, passing and failing
/// S-CoT, and garbage, generated deterministically.
fn dataset(n: usize) -> (Vec<String>, Vec<String>) {
    let actions: Vec<MetaAction> = MetaAction::all().collect();
    let failing = TYPICAL.replace("longitudinal=decelerate", "longitudinal=accelerate");
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut labels = Vec::with_capacity(n);
    let mut predictions = Vec::with_capacity(n);
    for i in 0..n {
        let r = next();
        let complex = r % 3 == 0;
        let reference = if complex {
            serde_json::json!({"id": format!("s{i:06}"), "complex": true,
                "action": {"lateral": "straight", "longitudinal": "decelerate"}, "scot": TYPICAL})
        } else {
            let a = actions[(r >> 8) as usize % actions.len()];
            serde_json::json!({"id": format!("s{i:06}"), "complex": false, "action": a})
        };
        labels.push(reference.to_string());
        let (route, output) = match (r >> 20) % 4 {
            0 => ("fast", actions[(r >> 30) as usize % actions.len()].to_string()),
            1 => ("slow", TYPICAL.to_owned()),
            2 => ("slow", failing.clone()),
            _ => ("fast", "straight ahead, I think".to_owned()),
        };
        let latency = 30.0 + (r >> 40) as f64 % 500.0;
        predictions.push(
            serde_json::json!({"id": format!("s{i:06}"), "route": route, "p_complex": 0.5,
                "output": output, "latency_ms": latency})
            .to_string(),
        );
    }
    (labels, predictions)
}

fn eval(c: &mut Criterion) {
    let (labels, predictions) = dataset(100_000);
    let mut g = c.benchmark_group("eval_100k");
    g.sample_size(10);
    g.throughput(Throughput::Elements(labels.len() as u64));
    g.bench_function("baseline_json_values", |b| {
        b.iter(|| {
            let mut n = 0usize;
            for line in labels.iter().chain(&predictions) {
                let v: serde_json::Value = serde_json::from_str(line).unwrap();
                n += v.as_object().map_or(0, |o| o.len());
            }
            n
        })
    });
    g.bench_function("decode_and_evaluate", |b| {
        b.iter(|| {
            let mut d = RecordDecoder::new();
            let labels: Vec<_> = labels
                .iter()
                .filter_map(|l| match d.label(l) {
                    LineOutcome::Record(r) => Some(r),
                    _ => None,
                })
                .collect();
            let mut d = RecordDecoder::new();
            let predictions: Vec<_> = predictions
                .iter()
                .filter_map(|l| match d.prediction(l) {
                    LineOutcome::Record(r) => Some(r),
                    _ => None,
                })
                .collect();
            assert_eq!(labels.len(), 100_000);
            evaluate(&labels, &predictions, 0)
        })
    });
    g.finish();
}

criterion_group!(benches, gate, eval);
criterion_main!(benches);
