//! The pipeline against `--monolithic`: the same frames, model and gates, run as five
//! stage processes over iceoryx2 and as one process, in the same run.
//!
//! Run: `cargo build --release && cargo bench --bench pipeline` (the stage binaries are the
//! `dualpath-services` package, which a bench of this one does not build). `DP_BENCH_FRAMES=<n>` (default 60) picks how many of
//! the shipped frames (`examples/replay`) to replay; `DP_BENCH_CONFIG` another config
//! (default `configs/default.toml`); `DP_BENCH_THREADS=<n>` sets `[compute] threads` (candle's
//! threads per process, stage processes included) for every series. Each series writes its outputs under
//! `target/bench-pipeline/<series>/` and is read back from its `summary.json`.
//!
//! Series, one frame in flight unless named:
//! * `monolithic` (baseline) and `pipeline`, speculative fast decoding on (the default);
//! * the same two with speculative decoding off (the decoders run one after the other in both);
//! * `pipeline` with 2 frames in flight (throughput: stages of consecutive frames overlap).
//!
//! Printed: per series the end-to-end mean / p50 / p99 and throughput, then the ratios
//! pipeline / monolithic of mean latency (target at most 1.05 at the tiny preset) and of
//! throughput. Without `--bench` (`cargo test --all-targets`) it replays 3 frames per series.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

struct Series {
    name: &'static str,
    monolithic: bool,
    gates: &'static str,
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn scenes(dir: &Path, n: usize) -> PathBuf {
    let src = repo().join("examples/replay");
    let out = dir.join("scenes");
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    for file in ["scenes.jsonl", "labels.jsonl"] {
        let text = std::fs::read_to_string(src.join(file)).unwrap();
        let lines: Vec<&str> = text.lines().take(n).collect();
        std::fs::write(out.join(file), lines.join("\n") + "\n").unwrap();
    }
    // The image files themselves (hard links, else copies): a link to the folder resolves
    // outside the scenes folder, where images are refused.
    std::fs::create_dir_all(out.join("images")).unwrap();
    for entry in std::fs::read_dir(src.join("images")).unwrap() {
        let from = entry.unwrap().path();
        let to = out.join("images").join(from.file_name().unwrap());
        if std::fs::hard_link(&from, &to).is_err() {
            std::fs::copy(&from, &to).unwrap();
        }
    }
    out
}

/// The base config with `overrides` (`(section, "key = value")`) replacing or adding keys.
fn config(dir: &Path, base: &Path, overrides: &[(&str, String)], name: &str) -> PathBuf {
    let text = std::fs::read_to_string(base).unwrap();
    let key_of = |l: &str| l.split('=').next().unwrap_or("").trim().to_string();
    let mut out = String::new();
    let mut section = String::new();
    let mut pending: Vec<(&str, String)> = overrides.to_vec();
    let flush = |section: &str, pending: &mut Vec<(&str, String)>, out: &mut String| {
        pending.retain(|(s, line)| {
            if *s == section {
                out.push_str(line);
                out.push('\n');
                false
            } else {
                true
            }
        });
    };
    for line in text.lines() {
        let t = line.trim();
        if t.starts_with('[') {
            flush(&section, &mut pending, &mut out);
            section = t.trim_matches(|c| c == '[' || c == ']').to_string();
            out.push_str(line);
            out.push('\n');
            continue;
        }
        if overrides.iter().any(|(s, l)| *s == section && key_of(l) == key_of(t)) && t.contains('=') {
            continue;
        }
        out.push_str(line);
        out.push('\n');
    }
    flush(&section, &mut pending, &mut out);
    for (s, line) in pending {
        out.push_str(&format!("[{s}]\n{line}\n"));
    }
    // Relative model paths stay valid: the config is written next to the original.
    let base_dir = std::fs::canonicalize(base.parent().unwrap()).unwrap();
    let out = out.replace("\"../models/", &format!("\"{}/../models/", base_dir.display()));
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, out).unwrap();
    path
}

fn run(series: &Series, cfg: &Path, scenes: &Path, out: &Path) -> Value {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dualpath"));
    cmd.arg("run").arg("--quiet").arg("--config").arg(cfg).arg("--scenes").arg(scenes).arg("--out").arg(out);
    if series.monolithic {
        cmd.arg("--monolithic");
    }
    let status = cmd.stderr(std::process::Stdio::null()).status().unwrap();
    assert!(status.success(), "{} failed: {status}", series.name);
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

fn main() {
    let bench = std::env::args().any(|a| a == "--bench");
    let frames: usize = std::env::var("DP_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if bench { 60 } else { 3 });
    let base = std::env::var_os("DP_BENCH_CONFIG")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("configs/default.toml"));
    let dir = repo().join("target/bench-pipeline");
    std::fs::create_dir_all(&dir).unwrap();
    let sc = scenes(&dir, frames);
    let series = [
        Series {
            name: "monolithic",
            monolithic: true,
            gates: "speculative_fast = true\nframes_in_flight = 1",
        },
        Series {
            name: "pipeline",
            monolithic: false,
            gates: "speculative_fast = true\nframes_in_flight = 1",
        },
        Series {
            name: "monolithic-nospec",
            monolithic: true,
            gates: "speculative_fast = false\nframes_in_flight = 1",
        },
        Series {
            name: "pipeline-nospec",
            monolithic: false,
            gates: "speculative_fast = false\nframes_in_flight = 1",
        },
        Series {
            name: "pipeline-inflight2",
            monolithic: false,
            gates: "speculative_fast = true\nframes_in_flight = 2",
        },
    ];
    println!(
        "pipeline bench: {frames} frames of examples/replay, config {}, compute.threads {}",
        base.display(),
        std::env::var("DP_BENCH_THREADS").unwrap_or_else(|_| "(the config's)".into())
    );
    println!(
        "{:<20} {:>10} {:>10} {:>10} {:>12} {:>9}",
        "series", "mean ms", "p50 ms", "p99 ms", "frames/s", "degraded"
    );
    let mut results = Vec::new();
    for s in &series {
        let mut overrides: Vec<(&str, String)> = s.gates.lines().map(|l| ("gates", l.to_string())).collect();
        if let Ok(n) = std::env::var("DP_BENCH_THREADS") {
            overrides.push(("compute", format!("threads = {n}")));
        }
        let cfg = config(&dir, &base, &overrides, s.name);
        let out = dir.join(s.name);
        let summary = run(s, &cfg, &sc, &out);
        let e2e = &summary["profile"]["end_to_end"];
        let degraded: u64 = summary["degraded"]
            .as_object()
            .map(|m| m.iter().filter(|(k, _)| *k != "none").map(|(_, v)| v.as_u64().unwrap_or(0)).sum())
            .unwrap_or(0);
        println!(
            "{:<20} {:>10.2} {:>10.2} {:>10.2} {:>12.2} {:>9}",
            s.name,
            e2e["mean_ms"].as_f64().unwrap_or(0.0),
            e2e["p50_ms"].as_f64().unwrap_or(0.0),
            e2e["p99_ms"].as_f64().unwrap_or(0.0),
            summary["throughput_fps"].as_f64().unwrap_or(0.0),
            degraded
        );
        results.push((s.name, summary));
    }
    let get = |name: &str, f: &dyn Fn(&Value) -> f64| {
        results.iter().find(|(n, _)| *n == name).map(|(_, s)| f(s)).unwrap_or(f64::NAN)
    };
    let mean = |s: &Value| s["profile"]["end_to_end"]["mean_ms"].as_f64().unwrap_or(f64::NAN);
    let fps = |s: &Value| s["throughput_fps"].as_f64().unwrap_or(f64::NAN);
    println!(
        "latency ratio pipeline / monolithic (mean): {:.3} speculative, {:.3} not speculative (target <= 1.05)",
        get("pipeline", &mean) / get("monolithic", &mean),
        get("pipeline-nospec", &mean) / get("monolithic-nospec", &mean)
    );
    println!(
        "throughput ratio pipeline / monolithic: {:.3} (1 in flight), {:.3} (2 in flight)",
        get("pipeline", &fps) / get("monolithic", &fps),
        get("pipeline-inflight2", &fps) / get("monolithic", &fps)
    );
}
