//! The multi-process pipeline end to end (`docs/pipeline.md`): `dualpath run` over the
//! shipped tiny checkpoints and shipped scenes, with the five stage binaries of this package.
//!
//! * one decision per frame, in input order, ids matching; routing by tau; nothing marked as a
//!   passing model answer whose text fails the validator; bad input and skipped lines;
//! * for each stage a crash and a hang mid-stream: still one decision per frame, the affected
//!   frames `stage_down:<stage>`, the stage restarted twice and later frames answered;
//! * a corrupt header is rejected without a crash; garbage and slow faults;
//! * the monolithic mode decides exactly what the pipeline decides;
//! * no shared-memory file of the instance is left behind.
//!
//! Runs are sequential (one lock): each starts five processes, and the hang tests depend on
//! heartbeat timing that parallel runs on a 2-core machine would disturb.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;

mod common;

use common::{bin_dir, check_decision, repo};
use serde_json::Value;

static SERIAL: Mutex<()> = Mutex::new(());

/// The checkpoints under test: the shipped `models/` (`DUALPATH_TEST_MODELS` names another
/// folder with `tiny-planner/` and `tiny-arbiter/`, to run this suite on other checkpoints).
fn models() -> PathBuf {
    std::env::var_os("DUALPATH_TEST_MODELS").map(PathBuf::from).unwrap_or_else(|| repo().join("models"))
}

/// A config over the models under test with test timings; `gates` is TOML for `[gates]`.
fn write_config(dir: &Path, gates: &str) -> PathBuf {
    write_config_with(dir, gates, "")
}

/// As [`write_config`], with `extra` TOML after `[supervisor]` (a table header in it starts
/// another table).
fn write_config_with(dir: &Path, gates: &str, extra: &str) -> PathBuf {
    let gates = if gates.contains("deadline_ms") {
        gates.to_string()
    } else {
        format!("{gates}\ndeadline_ms = 4000")
    };
    let path = dir.join("run.toml");
    std::fs::write(&path, common::test_config(&models(), &bin_dir(), &gates, extra)).unwrap();
    path
}

/// A scenes folder with the first `n` shipped frames (images linked), plus `extra` lines.
fn scenes(dir: &Path, n: usize, extra: &[&str]) -> PathBuf {
    let src = repo().join("examples/replay");
    let out = dir.join("scenes");
    std::fs::create_dir_all(&out).unwrap();
    let text = std::fs::read_to_string(src.join("scenes.jsonl")).unwrap();
    let mut lines: Vec<String> = text.lines().take(n).map(String::from).collect();
    lines.extend(extra.iter().map(|s| s.to_string()));
    std::fs::write(out.join("scenes.jsonl"), lines.join("\n") + "\n").unwrap();
    let labels = std::fs::read_to_string(src.join("labels.jsonl")).unwrap();
    let labels: Vec<&str> = labels.lines().take(n).collect();
    std::fs::write(out.join("labels.jsonl"), labels.join("\n") + "\n").unwrap();
    common::link_images(&src.join("images"), &out.join("images"));
    out
}

/// `dualpath run --quiet --config .. --scenes .. --out ..`, to be completed and started.
fn dualpath_run(config: &Path, scenes: &Path, out: &Path) -> Command {
    let mut cmd = Command::new(common::dualpath());
    cmd.args(["run", "--quiet", "--config"]).arg(config).arg("--scenes").arg(scenes).arg("--out").arg(out);
    cmd
}

struct Run {
    decisions: Vec<Value>,
    summary: Value,
    out: PathBuf,
}

fn run(dir: &Path, config: &Path, scenes: &Path, args: &[&str]) -> Run {
    let out = dir.join(format!("out{}", args.join("_").replace(['/', ':', '@'], "-")));
    let done = dualpath_run(config, scenes, &out).args(args).output().unwrap();
    assert!(
        done.status.success(),
        "dualpath run {args:?} failed: {}\n{}",
        done.status,
        String::from_utf8_lossy(&done.stderr)
    );
    let r = read_outputs(&out);
    assert_no_leftovers(&r);
    r
}

/// The decisions and the summary a run wrote to `out`.
fn read_outputs(out: &Path) -> Run {
    let decisions = std::fs::read_to_string(out.join("decisions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let summary = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    Run { decisions, summary, out: out.to_path_buf() }
}

/// Starts `dualpath run` on `scenes` into `out` in the background (stderr dropped).
fn spawn_run(config: &Path, scenes: &Path, out: &Path, args: &[&str]) -> std::process::Child {
    dualpath_run(config, scenes, out).args(args).stderr(std::process::Stdio::null()).spawn().unwrap()
}

fn assert_no_leftovers(r: &Run) {
    let Some(instance) = r.summary["instance"].as_str() else { return };
    let id = dualpath_tensorbus::InstanceId::new(instance).unwrap();
    let files = dualpath_tensorbus::instance_files(&id, &dualpath_tensorbus::BusOptions::default()).unwrap();
    assert!(files.is_empty(), "instance {instance} left files: {files:?}");
}

fn ids(r: &Run) -> Vec<String> {
    r.decisions.iter().map(|d| d["id"].as_str().unwrap().to_string()).collect()
}

fn shipped_ids(n: usize) -> Vec<String> {
    let text = std::fs::read_to_string(repo().join("examples/replay/scenes.jsonl")).unwrap();
    text.lines()
        .take(n)
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["id"].as_str().unwrap().to_string())
        .collect()
}

fn degraded(r: &Run, i: usize) -> Option<String> {
    r.decisions[i]["degraded"].as_str().map(String::from)
}

#[test]
fn end_to_end_one_decision_per_frame_in_order() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let extra = [
        r#"{"id":"bad-speed","image":"images/f000000.png","ego":{"speed_mps":99,"accel_mps2":0,"yaw_rate_rps":0},"command":"left"}"#,
        "this is not json",
        r#"{"id":"no-image","image":"images/missing.png","ego":{"speed_mps":5,"accel_mps2":0,"yaw_rate_rps":0},"command":"straight"}"#,
        r#"{"image":"images/f000000.png"}"#,
        r#"{"id":"bad-command","image":"images/f000001.png","ego":{"speed_mps":5,"accel_mps2":0,"yaw_rate_rps":0},"command":"north"}"#,
    ];
    let sc = scenes(tmp.path(), 16, &extra);
    let r = run(tmp.path(), &cfg, &sc, &["--trace"]);
    let mut want = shipped_ids(16);
    want.extend(["bad-speed", "no-image", "bad-command"].map(String::from));
    assert_eq!(ids(&r), want);
    for d in &r.decisions {
        check_decision(d, 0.70);
    }
    for i in 16..19 {
        assert_eq!(degraded(&r, i).as_deref(), Some("bad_input"), "{}", r.decisions[i]);
        assert_eq!(r.decisions[i]["action"]["longitudinal"], "decelerate");
    }
    assert!(r.decisions[17]["detail"].as_str().unwrap().contains("missing.png"));
    let s = &r.summary;
    assert_eq!(s["frames"], 19);
    assert_eq!(s["decisions"], 19);
    assert_eq!(s["skipped_lines"].as_array().unwrap().len(), 2);
    assert_eq!(s["mode"], "pipeline");
    assert!(s["eval"]["samples"].as_u64().unwrap() >= 16, "labels are present: metrics computed");
    for stage in ["preprocess", "encoder", "arbiter"] {
        assert!(s["profile"]["stages"][stage]["count"].as_u64().unwrap() >= 16, "{stage}");
    }
    // The speculative fast decoder may be cancelled on a frame whose slow answer came first.
    assert!(s["profile"]["stages"]["fast-decoder"]["count"].as_u64().unwrap() > 0);
    assert!(s["profile"]["hops"]["encoder->arbiter"]["count"].as_u64().unwrap() >= 16);
    assert!(s["transport"]["bytes_copied_per_frame"]["encoder"].as_f64().unwrap() > 0.0);
    let trace: Value =
        serde_json::from_str(&std::fs::read_to_string(r.out.join("trace.json")).unwrap()).unwrap();
    assert!(trace["traceEvents"].as_array().unwrap().len() > 16 * 4);
    for d in r.decisions.iter().take(16) {
        assert!(d["stages_ms"]["encoder"].as_f64().is_some_and(|ms| ms > 0.0), "{d}");
        // The decoder whose answer was decided has its time, however late its report came.
        if d["degraded"].is_null() {
            let decoder = if d["route"] == "slow" { "slow" } else { "fast" };
            assert!(d["stages_ms"][decoder].as_f64().is_some(), "{d}");
            assert!(d["stages_ms"]["arbiter"].as_f64().is_some(), "{d}");
        }
    }
}

/// A crash at frame 2 and a hang at frame 6 of one stage (the restarted process has the same
/// fault list, so its frame 6 hangs).
fn crash_and_hang(stage: &str, tau: &str) {
    crash_and_hang_with(stage, tau, "");
}

/// As [`crash_and_hang`] under the config's `extra` TOML; returns the run.
fn crash_and_hang_with(stage: &str, tau: &str, extra: &str) -> Run {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config_with(tmp.path(), tau, extra);
    let sc = scenes(tmp.path(), 10, &[]);
    let crash = format!("{stage}:crash@2");
    let hang = format!("{stage}:hang@6");
    let r = run(tmp.path(), &cfg, &sc, &["--fault", &crash, "--fault", &hang]);
    assert_eq!(ids(&r), shipped_ids(10), "one decision per frame, in order");
    let tau: f64 = tau.trim_start_matches("tau = ").parse().unwrap();
    for d in &r.decisions {
        check_decision(d, tau);
    }
    let down = format!("stage_down:{stage}");
    assert_eq!(degraded(&r, 2).as_deref(), Some(down.as_str()), "{}", r.decisions[2]);
    assert_eq!(degraded(&r, 6).as_deref(), Some(down.as_str()), "{}", r.decisions[6]);
    assert!(r.decisions[2]["detail"].as_str().unwrap().contains("exited"), "{}", r.decisions[2]);
    assert!(r.decisions[6]["detail"].as_str().unwrap().contains("hung"), "{}", r.decisions[6]);
    for i in [0, 1, 3, 4, 5, 7, 8, 9] {
        let d = degraded(&r, i).unwrap_or_default();
        assert!(!d.starts_with("stage_down"), "frame {i} was answered normally: {}", r.decisions[i]);
    }
    assert_eq!(r.summary["restarts"][stage], 2, "{}", r.summary);
    assert!(r.summary["stages_down"].as_array().unwrap().is_empty());
    r
}

#[test]
fn preprocess_crash_and_hang() {
    crash_and_hang("preprocess", "tau = 0.70");
}

#[test]
fn encoder_crash_and_hang() {
    crash_and_hang("encoder", "tau = 0.70");
}

#[test]
fn arbiter_crash_and_hang() {
    crash_and_hang("arbiter", "tau = 0.70");
}

#[test]
fn fast_decoder_crash_and_hang() {
    // Every frame routed fast: the fast decoder's answers are the ones emitted.
    crash_and_hang("fast-decoder", "tau = 1.0");
}

#[test]
fn slow_decoder_crash_and_hang() {
    // Every frame routed slow.
    crash_and_hang("slow-decoder", "tau = 0.0");
}

const SHARED_DECODER: &str = "\n[decoder]\nlayout = \"shared\"\n";

#[test]
fn shared_decoder_layout_slow_role_crash_and_hang_restart_the_process_with_both_roles() {
    // One process serves both decoders: losing it loses both roles, and both come back.
    let r = crash_and_hang_with("slow-decoder", "tau = 0.0", SHARED_DECODER);
    assert_eq!(r.summary["restarts"]["fast-decoder"], 2, "{}", r.summary);
    for stage in ["preprocess", "encoder", "arbiter"] {
        assert_eq!(r.summary["restarts"][stage], 0, "{stage}: {}", r.summary);
    }
}

#[test]
fn shared_decoder_layout_fast_role_crash_and_hang() {
    let r = crash_and_hang_with("fast-decoder", "tau = 1.0", SHARED_DECODER);
    assert_eq!(r.summary["restarts"]["slow-decoder"], 2, "{}", r.summary);
}

#[test]
fn shared_decoder_layout_decides_what_one_process_per_decoder_decides() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let sc = scenes(tmp.path(), 12, &[]);
    let separate = run(tmp.path(), &write_config(tmp.path(), "tau = 0.5"), &sc, &[]);
    let shared_dir = tmp.path().join("shared");
    std::fs::create_dir_all(&shared_dir).unwrap();
    let shared = run(&shared_dir, &write_config_with(&shared_dir, "tau = 0.5", SHARED_DECODER), &sc, &[]);
    let key = |r: &Run| -> Vec<(Value, Value, Value)> {
        r.decisions.iter().map(|d| (d["id"].clone(), d["output"].clone(), d["action"].clone())).collect()
    };
    assert_eq!(key(&separate), key(&shared));
    for d in &shared.decisions {
        check_decision(d, 0.5);
    }
}

#[test]
fn corrupt_header_is_rejected_garbage_is_format_and_slow_is_deadline() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.0\ndeadline_ms = 4000");
    let sc = scenes(tmp.path(), 6, &[]);
    let r = run(
        tmp.path(),
        &cfg,
        &sc,
        &[
            "--fault",
            "encoder:corrupt@1",
            "--fault",
            "slow-decoder:garbage@3",
            "--fault",
            "slow-decoder:slow@5:5000",
        ],
    );
    assert_eq!(ids(&r), shipped_ids(6));
    for d in &r.decisions {
        check_decision(d, 0.0);
    }
    // The corrupt features never reach a model: the frame runs out of time; nobody crashed.
    assert_eq!(degraded(&r, 1).as_deref(), Some("deadline"), "{}", r.decisions[1]);
    assert_eq!(r.summary["restarts"]["encoder"], 0);
    assert_eq!(r.summary["restarts"]["arbiter"], 0);
    let log = std::fs::read_to_string(r.out.join("logs/arbiter.0.log")).unwrap();
    assert!(log.contains("rejected tensor message"), "the arbiter logs the rejection");
    // Junk text from the slow decoder: never emitted, `format`.
    assert_eq!(degraded(&r, 3).as_deref(), Some("format"), "{}", r.decisions[3]);
    assert_eq!(r.decisions[3]["rejected_output"], dualpath_pipeline::fault::GARBAGE_TEXT);
    // A frame after the garbage one is answered by the model again.
    assert!(
        degraded(&r, 4).is_none_or(|d| !d.starts_with("stage_down") && d != "deadline"),
        "{}",
        r.decisions[4]
    );
    // 5 s on a 4 s budget: the deadline's fallback, never the late answer.
    assert_eq!(degraded(&r, 5).as_deref(), Some("deadline"), "{}", r.decisions[5]);
    assert!(r.decisions[5]["latency_ms"].as_f64().unwrap() < 4900.0);
}

#[test]
fn monolithic_decides_what_the_pipeline_decides() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let sc = scenes(tmp.path(), 12, &[]);
    let p = run(tmp.path(), &cfg, &sc, &[]);
    let m = run(tmp.path(), &cfg, &sc, &["--monolithic"]);
    assert_eq!(m.summary["mode"], "monolithic");
    assert_eq!(ids(&p), ids(&m));
    for (a, b) in p.decisions.iter().zip(&m.decisions) {
        for key in ["route", "output", "action", "degraded", "validation", "action_source"] {
            assert_eq!(a[key], b[key], "{key}: pipeline {a} vs monolithic {b}");
        }
        let (pa, pb) = (a["p_complex"].as_f64().unwrap(), b["p_complex"].as_f64().unwrap());
        assert!((pa - pb).abs() < 1e-5, "p_complex {pa} vs {pb}");
    }
}

#[test]
fn voted_slow_samples_decide_every_frame_alike_in_both_modes_and_one_sample_is_greedy() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let sc = scenes(tmp.path(), 4, &[]);
    let gates = "tau = 0.0\ndeadline_ms = 20000";
    let greedy = run(tmp.path(), &write_config(tmp.path(), gates), &sc, &[]);
    let one = tmp.path().join("one");
    std::fs::create_dir_all(&one).unwrap();
    let cfg = write_config_with(&one, gates, "[decoder]\nslow_samples = 1\nslow_temperature = 3.0\n");
    let explicit = run(&one, &cfg, &sc, &[]);
    let voted_dir = tmp.path().join("voted");
    std::fs::create_dir_all(&voted_dir).unwrap();
    let cfg = write_config_with(&voted_dir, gates, "[decoder]\nslow_samples = 3\nslow_temperature = 1.5\n");
    let p = run(&voted_dir, &cfg, &sc, &[]);
    let m = run(&voted_dir, &cfg, &sc, &["--monolithic"]);
    assert_eq!(ids(&p), shipped_ids(4));
    for (((g, e), a), b) in
        greedy.decisions.iter().zip(&explicit.decisions).zip(&p.decisions).zip(&m.decisions)
    {
        assert_eq!(g["output"], e["output"], "one sample is the greedy answer, whatever the temperature");
        for d in [a, b] {
            assert_eq!(d["route"], "slow", "{d}");
            check_decision(d, 0.0);
        }
        // The samples are seeded per answer: the same frame gets the same vote in either mode.
        for key in ["output", "action", "degraded", "validation"] {
            assert_eq!(a[key], b[key], "{key}: pipeline {a} vs monolithic {b}");
        }
    }
}

/// The ONNX export the encoder backend's own tests run (`shared/encoder-onnx`).
fn onnx_fixture() -> PathBuf {
    repo().join("shared/encoder-onnx/tests/fixtures/tiny_vision_f16.onnx")
}

/// A models folder whose planner is the checkpoint [`onnx_fixture`] was exported from: the
/// tiny preset at seed 0, with its vision weights rounded to f16 as the export stores them;
/// beside it the shipped tiny Arbiter.
fn onnx_fixture_models(dir: &Path) -> PathBuf {
    use candle_core::{DType, Device};
    let folder = dir.join("onnx-models");
    let planner = folder.join("tiny-planner");
    dualpath_qwen3vl::checkpoint::init_checkpoint(dualpath_qwen3vl::Preset::Tiny, &planner, 0).unwrap();
    let file = planner.join("model.safetensors");
    let tensors: std::collections::HashMap<String, candle_core::Tensor> =
        candle_core::safetensors::load(&file, &Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(k, t)| match k.starts_with("model.visual.") {
                true => (k, t.to_dtype(DType::F16).unwrap().to_dtype(DType::F32).unwrap()),
                false => (k, t),
            })
            .collect();
    candle_core::safetensors::save(&tensors, &file).unwrap();
    std::os::unix::fs::symlink(models().join("tiny-arbiter"), folder.join("tiny-arbiter")).unwrap();
    folder
}

/// `[encoder]` for the ONNX backend over `model`, with `more` lines.
fn onnx_encoder(model: &Path, more: &str) -> String {
    format!("\n[encoder]\nbackend = \"onnx\"\nonnx_model = \"{}\"\n{more}", model.display())
}

#[test]
fn the_onnx_encoder_backend_decides_what_the_candle_one_decides_in_both_modes() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let models = onnx_fixture_models(tmp.path());
    let config = |name: &str, extra: &str| {
        let path = tmp.path().join(name);
        let text = common::test_config(&models, &bin_dir(), "tau = 0.70\ndeadline_ms = 4000", extra);
        std::fs::write(&path, text).unwrap();
        path
    };
    let candle = config("candle.toml", "");
    let onnx = config("onnx.toml", &onnx_encoder(&onnx_fixture(), ""));
    let sc = scenes(tmp.path(), 12, &[]);
    let c = run(tmp.path(), &candle, &sc, &["--monolithic"]);
    let o = run(tmp.path(), &onnx, &sc, &[]);
    let m = run(tmp.path(), &onnx, &sc, &["--monolithic"]);
    assert_eq!(ids(&o), shipped_ids(12));
    assert_eq!(
        (c.summary["encoder"].as_str(), m.summary["encoder"].as_str()),
        (Some("candle"), Some("onnx"))
    );
    assert_eq!(o.summary["encoder"], "onnx");
    for (name, r) in [("pipeline", &o), ("monolithic", &m)] {
        assert_eq!(ids(r), ids(&c));
        for (a, b) in r.decisions.iter().zip(&c.decisions) {
            check_decision(a, 0.70);
            assert!(a["stages_ms"]["encoder"].is_number(), "{name}: the encoder ran: {a}");
            for key in ["route", "output", "action", "degraded", "validation", "action_source"] {
                assert_eq!(a[key], b[key], "{key}: onnx {name} {a} vs candle {b}");
            }
            // The two backends agree to 1e-4 on the maps (the backend's own test).
            let (pa, pb) = (a["p_complex"].as_f64().unwrap(), b["p_complex"].as_f64().unwrap());
            assert!((pa - pb).abs() < 1e-4, "{name}: p_complex {pa} (onnx) vs {pb} (candle)");
        }
    }
}

#[test]
fn an_onnx_encoder_that_cannot_serve_the_planner_fails_the_run_at_startup() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let sc = scenes(tmp.path(), 2, &[]);
    let small = tmp.path().join("small");
    std::fs::create_dir_all(&small).unwrap();
    for name in ["tiny-planner", "tiny-arbiter"] {
        let shipped = name.replace("tiny", "small");
        std::os::unix::fs::symlink(repo().join("models").join(shipped), small.join(name)).unwrap();
    }
    let (shipped, missing) = (models(), tmp.path().join("no-such.onnx"));
    let no_runtime = tmp.path().join("libonnxruntime.so.0");
    // (models, [encoder], the message, whether ORT_DYLIB_PATH is removed)
    let cases = [
        // The tiny export beside the small planner, which reads 128-wide maps.
        (small.as_path(), onnx_encoder(&onnx_fixture(), ""), "writes maps 64 wide, but the planner", false),
        (shipped.as_path(), onnx_encoder(&missing, ""), "encoder.onnx_model:", false),
        (
            shipped.as_path(),
            onnx_encoder(&onnx_fixture(), &format!("ort_dylib = \"{}\"\n", no_runtime.display())),
            "(from encoder.ort_dylib) does not exist",
            false,
        ),
        // A good export with no runtime library named anywhere.
        (
            shipped.as_path(),
            onnx_encoder(&onnx_fixture(), ""),
            "set encoder.ort_dylib or ORT_DYLIB_PATH",
            true,
        ),
    ];
    for (i, (models, extra, want, unset)) in cases.into_iter().enumerate() {
        let cfg = tmp.path().join(format!("run{i}.toml"));
        std::fs::write(&cfg, common::test_config(models, &bin_dir(), "tau = 0.70", &extra)).unwrap();
        for mode in [None, Some("--monolithic")] {
            let out_dir = tmp.path().join(format!("out{i}{}", mode.unwrap_or("")));
            let mut cmd = dualpath_run(&cfg, &sc, &out_dir);
            if unset {
                cmd.env_remove("ORT_DYLIB_PATH");
            }
            let out = cmd.args(mode).output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "case {i} {mode:?}: the run succeeded");
            assert!(err.contains(want), "case {i} {mode:?}: wanted {want:?} in {err}");
            // Refused by the config check, no output is opened; by the stage at load, none is
            // written.
            let decided = std::fs::read_to_string(out_dir.join("decisions.jsonl")).unwrap_or_default();
            assert!(decided.is_empty(), "case {i} {mode:?}: a frame was decided: {decided}");
        }
    }
}

#[test]
fn a_missing_model_fails_the_run_with_a_message_naming_it() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let text = std::fs::read_to_string(&cfg).unwrap().replace("tiny-arbiter", "no-such-arbiter");
    std::fs::write(&cfg, text).unwrap();
    let sc = scenes(tmp.path(), 2, &[]);
    let out = dualpath_run(&cfg, &sc, &tmp.path().join("o")).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("arbiter") && err.contains("no-such-arbiter"), "{err}");
}

#[test]
fn a_tokenizer_the_grammars_cannot_read_fails_the_run_at_startup_not_per_frame() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    // The tiny planner with a tokenizer whose decoder says neither byte level nor byte
    // fallback: it still encodes and decodes, but no token's bytes can be known.
    let planner = tmp.path().join("tiny-planner");
    std::fs::create_dir_all(&planner).unwrap();
    for entry in std::fs::read_dir(models().join("tiny-planner")).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), planner.join(entry.file_name())).unwrap();
    }
    let path = planner.join("tokenizer.json");
    let mut tok: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    tok["decoder"] = serde_json::json!({"type": "Metaspace", "replacement": "▁", "prepend_scheme": "never", "split": true});
    std::fs::write(&path, tok.to_string()).unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text =
        text.replace(&models().join("tiny-planner").display().to_string(), &planner.display().to_string());
    std::fs::write(&cfg, &text).unwrap();
    let sc = scenes(tmp.path(), 2, &[]);
    let out = dualpath_run(&cfg, &sc, &tmp.path().join("o")).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("during startup") && err.contains("tokenizer.json"), "{err}");
    let decided =
        std::fs::metadata(tmp.path().join("o/decisions.jsonl")).map(|m| m.len() > 0).unwrap_or(false);
    assert!(!decided, "no frame was decided");
    // Unconstrained, the same folder runs.
    std::fs::write(&cfg, format!("{text}\n[decoder]\nconstrain = \"none\"\n")).unwrap();
    let r = run(tmp.path(), &cfg, &sc, &[]);
    assert_eq!(r.decisions.len(), 2);
}

#[test]
fn an_arbiter_narrower_than_the_planner_fails_the_run_at_startup_in_both_modes() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    // A planner of the small preset writes 128-wide maps; the tiny Arbiter reads 64.
    let wide = tmp.path().join("small-planner");
    let init = Command::new(common::dualpath())
        .args(["model", "init", "--preset", "small", "--out"])
        .arg(&wide)
        .output()
        .unwrap();
    assert!(init.status.success(), "{}", String::from_utf8_lossy(&init.stderr));
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let planner = models().join("tiny-planner").display().to_string();
    let text = std::fs::read_to_string(&cfg).unwrap().replace(&planner, &wide.display().to_string());
    std::fs::write(&cfg, text).unwrap();
    let sc = scenes(tmp.path(), 2, &[]);
    for (mode, extra) in [("pipeline", None), ("monolithic", Some("--monolithic"))] {
        let out_dir = tmp.path().join(mode);
        let mut cmd = dualpath_run(&cfg, &sc, &out_dir);
        cmd.args(extra);
        let out = cmd.output().unwrap();
        assert!(!out.status.success(), "{mode}: the run succeeded");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("reads maps of width 64") && err.contains("writes 128"), "{mode}: {err}");
        assert!(!out_dir.join("decisions.jsonl").exists(), "{mode}: a frame was decided");
    }
}

/// Sends `sig` to `pid`, a process this test started (or its run did).
fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) has no memory-safety preconditions.
    assert_eq!(unsafe { libc::kill(pid as libc::pid_t, sig) }, 0, "kill({pid}, {sig})");
}

/// Waits until a run writing to `out` has written `n` decisions.
fn wait_decisions(out: &Path, n: usize) {
    let started = std::time::Instant::now();
    while std::fs::read_to_string(out.join("decisions.jsonl")).map(|t| t.lines().count()).unwrap_or(0) < n {
        assert!(started.elapsed().as_secs() < 120, "fewer than {n} decisions after 120 s");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

#[test]
fn sigterm_mid_run_keeps_what_was_decided_and_cleans_up() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let sc = scenes(tmp.path(), 300, &[]);
    let out = tmp.path().join("o");
    let mut child = spawn_run(&cfg, &sc, &out, &[]);
    wait_decisions(&out, 3);
    signal(child.id(), libc::SIGTERM);
    let status = child.wait().unwrap();
    // An interrupted run is not a success: the shell's 128 + SIGTERM.
    assert_eq!(status.code(), Some(128 + libc::SIGTERM), "{status}");
    let r = read_outputs(&out);
    let got = ids(&r);
    assert!(got.len() >= 3 && got.len() < 300, "{} decisions", got.len());
    assert_eq!(got, shipped_ids(got.len()), "a prefix of the input, in order");
    assert_eq!(r.summary["decisions"].as_u64().unwrap() as usize, got.len());
    assert_eq!(r.summary["interrupted_by"], "SIGTERM");
    assert!(r.summary["eval"].is_null(), "no metrics over a partial run: {}", r.summary["eval"]);
    assert_no_leftovers(&r);
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", path.display());
}

#[test]
fn hostile_image_paths_are_bad_input_and_planted_output_links_are_not_followed() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let line = |id: &str, image: &str| {
        format!(
            r#"{{"id":"{id}","image":"{image}","ego":{{"speed_mps":5,"accel_mps2":0,"yaw_rate_rps":0}},"command":"straight"}}"#
        )
    };
    let hostile = [
        ("fifo", "extra/fifo.png", "a FIFO"),
        // A link out of the folder, to a device: refused before anything opens it.
        ("zero", "extra/zero.png", "outside the scenes folder"),
        ("dir", "extra", "a directory"),
        ("climb", "../../../../etc/passwd", "outside the scenes folder"),
        ("absolute", "/proc/self/environ", "outside the scenes folder"),
    ];
    let extra: Vec<String> = hostile.iter().map(|(id, image, _)| line(id, image)).collect();
    let extra: Vec<&str> = extra.iter().map(String::as_str).collect();
    let sc = scenes(tmp.path(), 2, &extra);
    std::fs::create_dir_all(sc.join("extra")).unwrap();
    mkfifo(&sc.join("extra/fifo.png"));
    std::os::unix::fs::symlink("/dev/zero", sc.join("extra/zero.png")).unwrap();
    // Planted links where the run writes its outputs.
    let victim = tmp.path().join("victim");
    std::fs::write(&victim, "keep").unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir_all(out.join("logs")).unwrap();
    for planted in ["decisions.jsonl", "summary.json", "logs/preprocess.0.log"] {
        std::os::unix::fs::symlink(&victim, out.join(planted)).unwrap();
    }
    let done = dualpath_run(&cfg, &sc, &out).output().unwrap();
    assert!(done.status.success(), "{}\n{}", done.status, String::from_utf8_lossy(&done.stderr));
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "keep", "an output was written through a link");
    let r = read_outputs(&out);
    assert_eq!(r.decisions.len(), 2 + hostile.len());
    for (d, (id, _, why)) in r.decisions[2..].iter().zip(hostile) {
        check_decision(d, 0.70);
        assert_eq!(d["id"], id);
        assert_eq!(d["degraded"], "bad_input", "{d}");
        assert!(d["detail"].as_str().unwrap().contains(why), "{id}: {d}");
    }
    let restarts = &r.summary["restarts"]["preprocess"];
    assert_eq!(restarts, 0, "a special file took the stage down: {}", r.summary);
    assert_no_leftovers(&r);
    // In one process too: nothing blocks on the FIFO, every frame decides the same.
    let mono = run(tmp.path(), &cfg, &sc, &["--monolithic"]);
    for (p, m) in r.decisions.iter().zip(&mono.decisions) {
        assert_eq!((&p["id"], &p["degraded"]), (&m["id"], &m["degraded"]), "{m}");
    }
}

#[test]
fn a_fifo_or_a_device_as_scenes_file_fails_the_run_at_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let fifo = tmp.path().join("fifo-scenes");
    std::fs::create_dir_all(&fifo).unwrap();
    mkfifo(&fifo.join("scenes.jsonl"));
    let zero = tmp.path().join("zero-scenes");
    std::fs::create_dir_all(&zero).unwrap();
    std::os::unix::fs::symlink("/dev/zero", zero.join("scenes.jsonl")).unwrap();
    for (dir, why) in [(&fifo, "a FIFO"), (&zero, "character device")] {
        for mode in [&[][..], &["--monolithic"][..]] {
            let mut child = dualpath_run(&cfg, dir, &tmp.path().join("o"))
                .args(mode)
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            let started = std::time::Instant::now();
            let status = loop {
                if let Some(status) = child.try_wait().unwrap() {
                    break status;
                }
                if started.elapsed().as_secs() > 30 {
                    child.kill().unwrap();
                    panic!("{why} as scenes file {mode:?}: still running after 30 s");
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
            };
            let mut stderr = String::new();
            std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
            assert!(!status.success() && stderr.contains(why), "{why} {mode:?}: {status}\n{stderr}");
        }
    }
}

#[test]
fn past_its_restart_bound_a_stage_stays_down_and_the_run_goes_on() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let text =
        std::fs::read_to_string(&cfg).unwrap().replace("restart_intensity = 5", "restart_intensity = 2");
    std::fs::write(&cfg, text).unwrap();
    let sc = scenes(tmp.path(), 7, &[]);
    let r = run(
        tmp.path(),
        &cfg,
        &sc,
        &["--fault", "encoder:crash@1", "--fault", "encoder:crash@2", "--fault", "encoder:crash@3"],
    );
    assert_eq!(ids(&r), shipped_ids(7), "one decision per frame, in order");
    for d in &r.decisions {
        check_decision(d, 0.70);
    }
    assert!(degraded(&r, 0).is_none_or(|d| !d.starts_with("stage_down")));
    for i in 1..7 {
        assert_eq!(degraded(&r, i).as_deref(), Some("stage_down:encoder"), "{}", r.decisions[i]);
        assert_eq!(r.decisions[i]["action_source"], "minimal_risk");
        let detail = r.decisions[i]["detail"].as_str().unwrap_or_default();
        assert!(detail.starts_with("encoder:"), "a stage_down decision says why: {}", r.decisions[i]);
    }
    assert_eq!(r.summary["restarts"]["encoder"], 2);
    assert_eq!(r.summary["stages_down"], serde_json::json!(["encoder"]));
}

/// The instance a `dualpath run` with process id `pid` serves (its files carry the id).
fn instance_of(pid: u32) -> Option<dualpath_tensorbus::InstanceId> {
    let prefix = format!("dp_run-{pid}-");
    std::fs::read_dir(dualpath_tensorbus::SHM_DIR)
        .ok()?
        .flatten()
        .find_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let rest = name.strip_prefix("dp_")?;
            rest.starts_with(&prefix[3..]).then(|| rest.split('_').next().map(str::to_string)).flatten()
        })
        .and_then(|id| dualpath_tensorbus::InstanceId::new(&id).ok())
}

#[test]
fn a_forging_process_of_the_same_user_cannot_answer_for_a_decoder() {
    use dualpath_tensorbus::*;
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.0");
    let sc = scenes(tmp.path(), 60, &[]);
    let out = tmp.path().join("o");
    // A crash of the slow decoder opens a window in which its publisher place is free.
    let mut child = spawn_run(&cfg, &sc, &out, &["--fault", "slow-decoder:crash@20"]);
    let started = std::time::Instant::now();
    // Once the run serves (a same-user process that takes a topic's publisher place before
    // its stage has started keeps that stage from starting: denial of service, which a
    // process of the same user can always do, by signals too; docs/SECURITY.md).
    wait_decisions(&out, 1);
    let instance = instance_of(child.id()).expect("the run's instance files");
    // What the forger of the threat model does: join the instance (its id is on every stage's
    // command line), read the frames and answer them on the slow decoder's topic. It has no
    // key, and the topic's one publisher place is taken.
    let forged = "FORGED";
    let bus = Bus::open(&instance, StageId::SlowDecoder, BusOptions::named("forger")).unwrap();
    let frames = MessageSubscriber::<FrameTask>::new(&bus, Topic::Tasks).unwrap();
    let mut refused = 0;
    let mut sent = 0;
    while child.try_wait().unwrap().is_none() && started.elapsed().as_secs() < 120 {
        match MessagePublisher::<DecoderAnswer>::new(&bus, Topic::SlowAnswer) {
            Err(_) => refused += 1,
            Ok(p) => {
                while let Some(task) = frames.next_valid() {
                    let a = DecoderAnswer::new(
                        task.frame_id,
                        dualpath_scot::DecodePath::Slow,
                        ReportStatus::Ok,
                        forged,
                        1,
                        1,
                        2,
                    );
                    sent += p.send(a).unwrap_or(0);
                }
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    drop((frames, bus));
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(refused > 0, "the forger was never refused a publisher");
    let r = read_outputs(&out);
    assert_eq!(r.decisions.len(), 60);
    for d in &r.decisions {
        check_decision(d, 0.0);
        assert!(!d["output"].as_str().unwrap().contains(forged), "a forged answer was decided: {d}");
    }
    let rejected = r.summary["transport"]["rejected_messages"].as_u64().unwrap();
    eprintln!("forger: refused {refused} times, {sent} forged answers queued, {rejected} messages rejected");
}

#[test]
fn a_stopped_supervisor_still_uses_the_answers_sent_before_the_deadline() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    // Every frame fast (tau 1): its answer needs no message from the supervisor, so the frame
    // in flight is answered in full while the supervisor is stopped. (A slow frame waits for
    // the supervisor's route and rightly misses its deadline.)
    let cfg = write_config(tmp.path(), "tau = 1.0\ndeadline_ms = 1500");
    let sc = scenes(tmp.path(), 8, &[]);
    let out = tmp.path().join("o");
    let mut child = spawn_run(&cfg, &sc, &out, &[]);
    wait_decisions(&out, 1);
    // The next frame is in flight: its stages answer while the supervisor cannot read.
    signal(child.id(), libc::SIGSTOP);
    std::thread::sleep(std::time::Duration::from_millis(2500));
    signal(child.id(), libc::SIGCONT);
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let decided = read_outputs(&out).decisions;
    assert_eq!(decided.len(), 8);
    for d in &decided {
        check_decision(d, 1.0);
        assert_ne!(d["degraded"], "deadline", "an answer sent in time was judged by its read time: {d}");
    }
}

/// Each stage process gets the `[compute]` settings in its environment: the thread count, and
/// a spin limit of 0 when none is configured (the stages share the cores).
#[test]
fn stage_processes_get_the_compute_settings_in_their_environment() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config_with(tmp.path(), "tau = 0.7", "\n[compute]\nthreads = 2\n");
    let sc = scenes(tmp.path(), 4, &[]);
    let out = tmp.path().join("o");
    let mut child = spawn_run(&cfg, &sc, &out, &[]);
    wait_decisions(&out, 1);
    let pid = stage_pid(child.id(), "encoder").expect("no encoder process");
    let environ = std::fs::read(format!("/proc/{pid}/environ")).unwrap();
    let vars: Vec<&[u8]> = environ.split(|&b| b == 0).collect();
    for want in ["RAYON_NUM_THREADS=2", "CANDLE_BARRIER_POOL_SPIN_LIMIT=0"] {
        assert!(vars.contains(&want.as_bytes()), "the encoder's environment lacks {want}");
    }
    assert!(child.wait().unwrap().success());
    assert_eq!(read_outputs(&out).decisions.len(), 4);
}

/// The pid of the stage process `stage` (e.g. `encoder`) that the `dualpath run` with pid
/// `parent` started, if it runs.
fn stage_pid(parent: u32, stage: &str) -> Option<u32> {
    let want = format!("dualpath-{stage}");
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let ppid: u32 = stat.rsplit_once(") ")?.1.split_whitespace().nth(1)?.parse().ok()?;
        let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
        let argv0 = cmdline.split(|&b| b == 0).next()?;
        (ppid == parent && argv0.ends_with(want.as_bytes())).then_some(pid)
    })
}

/// A few pseudo-random milliseconds below `max` (the moment of an outside kill), printed so a
/// failure can be replayed.
fn random_ms(max: u64) -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
    let ms = t.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407) % max;
    eprintln!("random moment: {ms} ms");
    ms
}

/// Every stage under every fault it can have: a crash, a hang, work slow past the deadline, a
/// corrupt message, NaN feature maps (encoder), garbage text (decoders) and a SIGKILL from
/// outside at a random moment. In every cell: one decision per frame, in input order, each
/// keeping `check_decision`; the faulted frame degraded for the right reason and no other
/// frame losing a stage; a killed stage restarted once, its recovery (loss seen to `Ready`
/// again) measured and printed; nothing left of the instance (`run`). The 300 ms bound on
/// recovery is a figure, not an assertion (timings are not asserted in tests): the test
/// prints each cell's and `scripts/soak.py` reports the slowest over a long run.
#[test]
fn fault_matrix_every_stage_under_every_fault() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // An outside kill gets more frames after it, so the restarted stage is back (and its
    // recovery measured) before the run ends.
    let frames_of = |kind: &str| if kind == "sigkill" { 20 } else { 5 };
    let stages = ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder"];
    let kinds = ["crash", "hang", "slow", "corrupt", "nan", "garbage", "sigkill"];
    let mut cells = 0;
    for stage in stages {
        let decoder = stage.ends_with("decoder");
        // Route every frame to the faulted decoder, so its answer is the one needed.
        let tau = match stage {
            "fast-decoder" => 1.0,
            "slow-decoder" => 0.0,
            _ => 0.7,
        };
        for kind in kinds {
            if (kind == "nan" && stage != "encoder") || (kind == "garbage" && !decoder) {
                continue;
            }
            cells += 1;
            eprintln!("cell {stage} x {kind}");
            let tmp = tempfile::tempdir().unwrap();
            let cfg = write_config(tmp.path(), &format!("tau = {tau}\ndeadline_ms = 1500"));
            let frames = frames_of(kind);
            let sc = scenes(tmp.path(), frames, &[]);
            let (decisions, summary) = if kind == "sigkill" {
                let out = tmp.path().join("o");
                let mut child = spawn_run(&cfg, &sc, &out, &[]);
                wait_decisions(&out, 1);
                std::thread::sleep(std::time::Duration::from_millis(random_ms(100)));
                let pid = stage_pid(child.id(), stage).unwrap_or_else(|| panic!("no {stage} process"));
                signal(pid, libc::SIGKILL);
                assert!(child.wait().unwrap().success(), "{stage} x sigkill: the run failed");
                let r = read_outputs(&out);
                assert_no_leftovers(&r);
                (r.decisions, r.summary)
            } else {
                let fault = match kind {
                    "slow" => format!("{stage}:slow@2:2000"),
                    _ => format!("{stage}:{kind}@2"),
                };
                let r = run(tmp.path(), &cfg, &sc, &["--fault", &fault]);
                (r.decisions, r.summary)
            };
            let cell = format!("{stage} x {kind}");
            let got: Vec<&str> = decisions.iter().map(|d| d["id"].as_str().unwrap()).collect();
            assert_eq!(got, shipped_ids(frames), "{cell}: one decision per frame, in order");
            for d in &decisions {
                check_decision(d, tau);
            }
            let reason = |i: usize| decisions[i]["degraded"].as_str().unwrap_or("none").to_string();
            let down = format!("stage_down:{stage}");
            let expected = match kind {
                "crash" | "hang" => Some(down.clone()),
                "slow" | "corrupt" => Some("deadline".to_string()),
                // The stages that read the maps refuse them; the Arbiter is the first.
                "nan" => Some("stage_down:arbiter".to_string()),
                "garbage" => Some("format".to_string()),
                _ => None,
            };
            match &expected {
                Some(want) => assert_eq!(&reason(2), want, "{cell}: {}", decisions[2]),
                // Killed at a random moment: at most the frame in hand is lost.
                None => {
                    assert!((0..frames).filter(|&i| reason(i) == down).count() <= 1, "{cell}: {decisions:?}")
                }
            }
            for i in (0..frames).filter(|&i| i != 2 || expected.is_none()) {
                let r = reason(i);
                assert!(!r.starts_with("stage_down") || r == down, "{cell}: frame {i}: {}", decisions[i]);
            }
            let restarts = summary["restarts"][stage].as_u64().unwrap();
            let lost = matches!(kind, "crash" | "hang" | "sigkill");
            assert_eq!(restarts, u64::from(lost), "{cell}: {summary}");
            if lost {
                let recoveries = summary["recovery_ms"][stage].as_array().unwrap();
                assert_eq!(recoveries.len(), 1, "{cell}: {summary}");
                let ms = recoveries[0].as_f64().unwrap();
                assert!(ms > 0.0, "{cell}: {summary}");
                eprintln!("{cell}: serving again {ms:.0} ms after the loss was seen (bound: 300 ms)");
            }
        }
    }
    assert_eq!(cells, 28);
}

/// The supervisor itself killed (SIGKILL) at random moments, from its start to mid-run: its
/// stages die with it (`PR_SET_PDEATHSIG`), no process of the run is left, and a new run in
/// the same place works.
#[test]
fn a_supervisor_killed_at_random_leaves_no_process_and_a_new_run_works() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let cfg = write_config(tmp.path(), "tau = 0.70");
    let sc = scenes(tmp.path(), 40, &[]);
    // Where `run` below writes, so the new run starts over the killed runs' outputs.
    let out = tmp.path().join("out");
    for max_ms in [50, 400, 1500] {
        let mut child = spawn_run(&cfg, &sc, &out, &[]);
        std::thread::sleep(std::time::Duration::from_millis(random_ms(max_ms)));
        let stages: Vec<u32> = ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder"]
            .iter()
            .filter_map(|s| stage_pid(child.id(), s))
            .collect();
        child.kill().unwrap();
        child.wait().unwrap();
        let started = std::time::Instant::now();
        // A stage that was still starting up may take a moment to see its parent gone.
        while stages.iter().any(|p| std::path::Path::new(&format!("/proc/{p}")).exists()) {
            // A zombie is reaped by init; only a live process is an orphan.
            let alive = stages.iter().any(|p| {
                std::fs::read_to_string(format!("/proc/{p}/stat"))
                    .map(|s| !s.rsplit_once(") ").is_some_and(|(_, r)| r.starts_with('Z')))
                    .unwrap_or(false)
            });
            if !alive {
                break;
            }
            assert!(started.elapsed().as_secs() < 5, "stages {stages:?} outlived their supervisor by 5 s");
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
    }
    let r = run(tmp.path(), &cfg, &sc, &[]);
    assert_eq!(ids(&r), shipped_ids(40), "a new run after the kills");
}

/// The soak's CI size: 500 frames with random faults (1 %) through `scripts/soak.py --check`,
/// which fails on a lost or doubled decision, restarts other than the crashes and hangs that
/// fired, or a frame whose needed stage failed decided as if it had not. The 10,000-frame soak
/// is the same script, run by hand (docs/SECURITY.md).
#[test]
fn soak_500_frames_with_random_faults() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let done = Command::new("python3")
        .arg(repo().join("scripts/soak.py"))
        .args(["--frames", "500", "--fault-rate", "0.01", "--seed", "1", "--check", "--out"])
        .arg(tmp.path())
        .arg("--bin-dir")
        .arg(bin_dir())
        .env("DUALPATH_SOAK_MODELS", models())
        .output()
        .unwrap();
    assert!(
        done.status.success(),
        "soak failed: {}\n{}\n{}",
        done.status,
        String::from_utf8_lossy(&done.stdout),
        String::from_utf8_lossy(&done.stderr)
    );
}
