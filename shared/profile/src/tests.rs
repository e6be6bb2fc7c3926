//! Tests of the [`Profiler`] as a whole: summaries and the Chrome trace.

use serde_json::{json, Value};

use super::*;

const MS: u64 = 1_000_000;

fn span(stage: &str, frame_id: u64, start_ns: u64, end_ns: u64, pid: u32) -> Span {
    Span { stage: stage.into(), frame_id, frame: format!("f{frame_id:06}"), start_ns, end_ns, pid }
}

/// A small run: 4 frames through preprocess -> encoder -> fast-decoder, pipelined (frames overlap),
/// an encoder restart (new pid) and a fault instant.
fn run(keep_trace: bool) -> Profiler {
    let mut p = Profiler::new(keep_trace);
    p.name_process(100, "preprocess");
    p.name_process(200, "encoder");
    p.name_process(300, "fast-decoder");
    // Timestamps start far from zero, as a monotonic clock does.
    let base = 5_000 * MS;
    for f in 0..4u64 {
        let t0 = base + f * 10 * MS;
        let encoder_pid = if f < 2 { 200 } else { 201 };
        p.record_span(span("preprocess", f, t0, t0 + 2 * MS, 100));
        p.record_hop("preprocess->encoder", 30_000);
        p.record_span(span("encoder", f, t0 + 2 * MS, t0 + 17 * MS, encoder_pid));
        p.record_hop("encoder->fast-decoder", 40_000);
        p.record_span(span("fast-decoder", f, t0 + 17 * MS, t0 + 25 * MS + 500, 300));
        p.record_frame(f, &format!("f{f:06}"), t0, t0 + 26 * MS);
    }
    p.instant("fault crash", 200, base + 19 * MS, json!({"stage": "encoder", "frame_id": 1}));
    p.name_process(201, "encoder");
    p.instant("restart encoder", 201, base + 20 * MS, Value::Null);
    p
}

fn trace_of(p: &Profiler) -> Value {
    let mut bytes = Vec::new();
    p.write_chrome_trace_to(&mut bytes).unwrap();
    serde_json::from_slice(&bytes).expect("the trace is valid JSON")
}

fn events<'a>(trace: &'a Value, ph: &str) -> Vec<&'a Value> {
    trace["traceEvents"].as_array().unwrap().iter().filter(|e| e["ph"] == ph).collect()
}

#[test]
fn profiler_is_send() {
    fn send<T: Send>() {}
    send::<Profiler>();
    send::<ProfileSummary>();
}

#[test]
fn summary_has_every_stage_hop_and_frame() {
    let p = run(false);
    let s = p.summary();
    assert_eq!(s.stages.keys().collect::<Vec<_>>(), ["encoder", "fast-decoder", "preprocess"]);
    assert_eq!(s.stages["encoder"].count, 4);
    assert_eq!(s.stages["encoder"].max_ms, 15.0);
    // 8.0005 ms: max and mean are exact to the microsecond (rounded), not bucketed.
    assert_eq!(s.stages["fast-decoder"].max_ms, 8.001);
    assert_eq!(s.stages["fast-decoder"].mean_ms, 8.001);
    assert_eq!(s.hops["preprocess->encoder"].p99_ms, 0.03);
    assert_eq!(s.hops["encoder->fast-decoder"].count, 4);
    assert_eq!(s.end_to_end.count, 4);
    assert_eq!(s.end_to_end.p50_ms, 26.0);
    let table = s.render_table();
    let pos = |needle: &str| table.find(needle).unwrap_or_else(|| panic!("{needle} missing:\n{table}"));
    assert!(pos("preprocess ") < pos("encoder "));
    assert!(pos("encoder ") < pos("fast-decoder "));
    assert!(pos("preprocess->encoder") < pos("encoder->fast-decoder"));
    assert!(pos("encoder->fast-decoder") < pos("end-to-end"));
}

#[test]
fn counters_add_up() {
    let mut p = Profiler::new(false);
    p.add_count("route:fast", 3);
    p.add_count("route:slow", 1);
    p.add_count("route:fast", 2);
    let s = p.summary();
    assert_eq!(s.counts["route:fast"], 5);
    assert_eq!(s.counts["route:slow"], 1);
}

#[test]
fn empty_profile_has_zero_stats_and_a_metadata_only_trace() {
    let p = Profiler::new(true);
    let s = p.summary();
    assert!(s.stages.is_empty() && s.hops.is_empty() && s.counts.is_empty());
    assert_eq!(s.end_to_end, LatencyStats::default());
    let t = trace_of(&p);
    let all = t["traceEvents"].as_array().unwrap();
    // The frames process and its first lane.
    assert_eq!(all.len(), 2);
    assert!(all.iter().all(|e| e["ph"] == "M"));
}

#[test]
fn trace_has_the_right_events() {
    let p = run(true);
    assert!(p.keeps_trace());
    let t = trace_of(&p);
    assert_eq!(t["displayTimeUnit"], "ms");
    let complete = events(&t, "X");
    let stages: Vec<_> = complete.iter().filter(|e| e["cat"] == "stage").collect();
    let frames: Vec<_> = complete.iter().filter(|e| e["cat"] == "frame").collect();
    assert_eq!(stages.len(), 12);
    assert_eq!(frames.len(), 4);
    assert_eq!(complete.len(), 16);
    assert_eq!(events(&t, "i").len(), 2);

    // Metadata: the frames process + 4 named pids; threads: the frame lanes + one per (pid, stage).
    let meta = events(&t, "M");
    let names = |kind: &str| -> Vec<(u64, u64, String)> {
        meta.iter()
            .filter(|e| e["name"] == kind)
            .map(|e| {
                (
                    e["pid"].as_u64().unwrap(),
                    e["tid"].as_u64().unwrap(),
                    e["args"]["name"].as_str().unwrap().into(),
                )
            })
            .collect()
    };
    let procs = names("process_name");
    assert_eq!(
        procs,
        [
            (0, 0, "frames".to_string()),
            (100, 0, "preprocess".into()),
            (200, 0, "encoder".into()),
            (201, 0, "encoder".into()),
            (300, 0, "fast-decoder".into()),
        ]
    );
    let threads = names("thread_name");
    // Frames 0..4 start every 10 ms and last 26 ms: 3 lanes (f0, f1, f2 overlap; f3 reuses lane 0).
    assert_eq!(
        threads,
        [
            (0, 0, "frames".to_string()),
            (0, 1, "frames #1".into()),
            (0, 2, "frames #2".into()),
            (100, 1, "preprocess".into()),
            (200, 2, "encoder".into()),
            (201, 2, "encoder".into()),
            (300, 4, "fast-decoder".into()),
        ]
    );
    let lanes: Vec<u64> = frames.iter().map(|e| e["tid"].as_u64().unwrap()).collect();
    assert_eq!(lanes, [0, 1, 2, 0]);
    assert!(frames.iter().all(|e| e["pid"] == 0));
    // Metadata comes first.
    let all = t["traceEvents"].as_array().unwrap();
    let first_non_meta = all.iter().position(|e| e["ph"] != "M").unwrap();
    assert_eq!(first_non_meta, meta.len());
}

#[test]
fn trace_times_are_relative_microseconds_sorted_and_exact() {
    let p = run(true);
    let t = trace_of(&p);
    let timed: Vec<&Value> = t["traceEvents"].as_array().unwrap().iter().filter(|e| e["ph"] != "M").collect();
    let ts: Vec<f64> = timed.iter().map(|e| e["ts"].as_f64().unwrap()).collect();
    assert!(ts.iter().all(|&t| t >= 0.0));
    assert_eq!(ts[0], 0.0, "relative to the earliest timestamp");
    assert!(ts.windows(2).all(|w| w[0] <= w[1]), "sorted by ts: {ts:?}");

    // Frame 1's encoder span: starts 12 ms after the first frame, lasts 15 ms.
    let enc1 = timed.iter().find(|e| e["name"] == "encoder" && e["args"]["frame_id"] == 1).unwrap();
    assert_eq!(enc1["ts"].as_f64().unwrap(), 12_000.0);
    assert_eq!(enc1["dur"].as_f64().unwrap(), 15_000.0);
    assert_eq!(enc1["pid"], 200);
    assert_eq!(enc1["tid"], 2);
    assert_eq!(enc1["cat"], "stage");
    assert_eq!(enc1["args"]["frame"], "f000001");
    // Sub-microsecond precision is kept: 8 ms + 500 ns.
    let fast0 = timed.iter().find(|e| e["name"] == "fast-decoder" && e["args"]["frame_id"] == 0).unwrap();
    assert_eq!(fast0["dur"].as_f64().unwrap(), 8_000.5);
    // A frame slice: named after the scene, 26 ms.
    let f2 = timed.iter().find(|e| e["cat"] == "frame" && e["args"]["frame_id"] == 2).unwrap();
    assert_eq!(f2["name"], "f000002");
    assert_eq!(f2["ts"].as_f64().unwrap(), 20_000.0);
    assert_eq!(f2["dur"].as_f64().unwrap(), 26_000.0);
    // Instants: process scope, args always an object.
    let crash = timed.iter().find(|e| e["name"] == "fault crash").unwrap();
    assert_eq!((crash["ph"].as_str(), crash["s"].as_str()), (Some("i"), Some("p")));
    assert_eq!(crash["ts"].as_f64().unwrap(), 19_000.0);
    assert_eq!(crash["args"], json!({"stage": "encoder", "frame_id": 1}));
    assert!(crash.get("dur").is_none());
    let restart = timed.iter().find(|e| e["name"] == "restart encoder").unwrap();
    assert_eq!(restart["args"], json!({}));
    assert_eq!(restart["pid"], 201);
}

#[test]
fn trace_origin_is_the_earliest_timestamp_even_if_recorded_late() {
    let mut p = Profiler::new(true);
    p.record_span(span("encoder", 1, 10 * MS, 11 * MS, 7));
    p.record_span(span("preprocess", 0, 4 * MS, 5 * MS, 7));
    p.instant("odd", 7, 2 * MS, json!(42));
    let t = trace_of(&p);
    let timed: Vec<&Value> = t["traceEvents"].as_array().unwrap().iter().filter(|e| e["ph"] != "M").collect();
    let got: Vec<(&str, f64)> =
        timed.iter().map(|e| (e["name"].as_str().unwrap(), e["ts"].as_f64().unwrap())).collect();
    assert_eq!(got, [("odd", 0.0), ("preprocess", 2_000.0), ("encoder", 8_000.0)]);
    assert_eq!(timed[0]["args"], json!({"value": 42}));
}

#[test]
fn without_keep_trace_the_trace_is_metadata_only() {
    let p = run(false);
    assert!(!p.keeps_trace());
    let t = trace_of(&p);
    let all = t["traceEvents"].as_array().unwrap();
    assert!(all.iter().all(|e| e["ph"] == "M"), "{all:?}");
    // frames process + lane 0, 4 named processes, 4 (pid, stage) threads.
    assert_eq!(all.len(), 2 + 4 + 4);
    assert_eq!(t["displayTimeUnit"], "ms");
}

#[test]
fn unknown_stages_get_stable_small_tids_after_the_known_ones() {
    let mut p = Profiler::new(true);
    p.record_span(span("zeta", 0, 0, 1, 9));
    p.record_span(span("alpha", 0, 0, 1, 9));
    p.record_span(span("gate", 0, 0, 1, 9));
    p.record_span(span("zeta", 1, 2, 3, 9));
    let t = trace_of(&p);
    let tid = |name: &str| -> Vec<u64> {
        events(&t, "X").iter().filter(|e| e["name"] == name).map(|e| e["tid"].as_u64().unwrap()).collect()
    };
    let n = STAGE_ORDER.len() as u64;
    assert_eq!(tid("zeta"), [n + 1, n + 1]);
    assert_eq!(tid("alpha"), [n + 2]);
    assert_eq!(tid("gate"), [n]);
}

#[test]
fn reversed_span_counts_as_zero_length() {
    let mut p = Profiler::new(true);
    p.record_span(span("encoder", 0, 10 * MS, 9 * MS, 1));
    assert_eq!(p.summary().stages["encoder"].max_ms, 0.0);
    let t = trace_of(&p);
    assert_eq!(events(&t, "X")[0]["dur"].as_f64().unwrap(), 0.0);
}

#[test]
fn write_chrome_trace_writes_a_file() {
    let path = std::env::temp_dir().join(format!("dualpath-profile-trace-{}.json", std::process::id()));
    let p = run(true);
    p.write_chrome_trace(&path).unwrap();
    let t: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    std::fs::remove_file(&path).unwrap();
    assert_eq!(t, trace_of(&p));
}

#[test]
fn pid_zero_cannot_be_renamed() {
    let mut p = Profiler::new(false);
    p.name_process(0, "supervisor");
    let t = trace_of(&p);
    let procs: Vec<_> = events(&t, "M").into_iter().filter(|e| e["name"] == "process_name").collect();
    assert_eq!(procs.len(), 1);
    assert_eq!(procs[0]["args"]["name"], "frames");
}
