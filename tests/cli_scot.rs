//! End-to-end tests of `dualpath validate` and `dualpath eval` on the shipped
//! examples and on bad input (scot.md section 7).

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

fn dualpath(args: &[&str], stdin: Option<&[u8]>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dualpath"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run dualpath");
    let mut input = child.stdin.take().unwrap();
    if let Some(bytes) = stdin {
        input.write_all(bytes).unwrap();
    }
    drop(input);
    child.wait_with_output().unwrap()
}

fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).expect(l)).collect()
}

fn temp(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dualpath-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn validate_examples_fires_every_rule_and_reports_skipped_lines() {
    let out = dualpath(&["validate", "examples/predictions.jsonl"], None);
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let lines = json_lines(&out);
    let mut fired = std::collections::BTreeSet::new();
    for v in &lines {
        if let Some(list) = v["violations"].as_array() {
            let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
            assert_eq!(keys.len(), 4, "{v}");
            assert_eq!(v["pass"].as_bool().unwrap(), list.is_empty());
            fired.extend(list.iter().map(|x| x.as_str().unwrap().to_owned()));
            assert_eq!(v["error"].is_null(), list.iter().all(|x| x != "format"), "{v}");
        }
    }
    for rule in dualpath_scot::Rule::ALL {
        assert!(fired.contains(rule.id()), "{} never fires on the examples", rule.id());
    }
    assert!(fired.contains("format"));
    let skipped: Vec<u64> = lines.iter().filter_map(|v| v["line"].as_u64()).collect();
    assert_eq!(skipped, [40, 41, 42]);
    assert!(lines.iter().filter(|v| v.get("line").is_some()).all(|v| v["error"].is_string()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("3 lines skipped"), "{stderr}");
}

#[test]
fn validate_reads_stdin_crlf_and_survives_bad_bytes() {
    let mut input = Vec::new();
    input.extend_from_slice(b"{\"id\":\"a\",\"output\":\"action: lateral=left; longitudinal=keep\"}\r\n");
    input.extend_from_slice(b"\xff\xfe not utf-8\n");
    input.extend_from_slice(b"\n");
    input.extend_from_slice(b"{\"id\":\"b\",\"output\":\"environment: weather=clear\"}");
    let out = dualpath(&["validate", "-"], Some(&input));
    assert_eq!(out.status.code(), Some(0));
    let lines = json_lines(&out);
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[0]["violations"][0], "format");
    assert_eq!(lines[1], serde_json::json!({"line": 2, "error": "not valid UTF-8"}));
    assert_eq!(lines[2]["id"], "b");
    assert!(lines[2]["error"].as_str().unwrap().starts_with("line 1 (environment.lighting): missing key"));
}

#[test]
fn unreadable_input_is_exit_status_2_naming_the_file() {
    let out = dualpath(&["validate", "no/such/file.jsonl"], None);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no/such/file.jsonl"));
    let out =
        dualpath(&["eval", "--labels", "examples/labels.jsonl", "--predictions", "missing.jsonl"], None);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.jsonl"));
}

#[test]
fn eval_examples_has_the_contract_shape() {
    let out = dualpath(
        &["eval", "--labels", "examples/labels.jsonl", "--predictions", "examples/predictions.jsonl"],
        None,
    );
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let keys = |v: &serde_json::Value| {
        v.as_object().unwrap().keys().cloned().collect::<std::collections::BTreeSet<_>>()
    };
    let set = |ks: &[&str]| ks.iter().map(|s| s.to_string()).collect::<std::collections::BTreeSet<_>>();
    assert_eq!(
        keys(&r),
        set(&[
            "samples",
            "planning_accuracy",
            "lateral_f1",
            "longitudinal_f1",
            "f1_per",
            "lcs",
            "lcs_strict",
            "routing",
            "latency_ms",
            "skipped_lines",
            "missing_predictions",
            "unknown_ids"
        ])
    );
    assert_eq!(keys(&r["lateral_f1"]), set(&["straight", "left", "right"]));
    assert_eq!(keys(&r["longitudinal_f1"]), set(&["keep", "accelerate", "decelerate", "stop"]));
    assert_eq!(keys(&r["routing"]), set(&["f1", "fnr", "precision", "recall", "slow_share"]));
    for group in ["all", "fast", "slow"] {
        assert_eq!(keys(&r["latency_ms"][group]), set(&["mean", "p50", "p95", "p99", "max"]));
    }
    assert_eq!(r["samples"], 38);
    assert_eq!(r["skipped_lines"], 3);
    assert_eq!(r["missing_predictions"], 1);
    assert_eq!(r["unknown_ids"], 1);
    // 11 of 38 predicted actions equal the reference (counted by hand on the examples).
    let approx = |v: &serde_json::Value, x: f64| (v.as_f64().unwrap() - x).abs() < 1e-12;
    assert!(approx(&r["planning_accuracy"], 11.0 / 38.0));
    // Routing: 28 of 31 complex routed slow, one simple routed slow.
    assert!(approx(&r["routing"]["recall"], 28.0 / 31.0));
    assert!(approx(&r["routing"]["precision"], 28.0 / 29.0));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("examples/predictions.jsonl:41: skipped: not valid JSON"), "{stderr}");
    assert!(stderr.contains("Plan.Acc"), "{stderr}");
}

#[test]
fn eval_gives_null_for_undefined_ratios() {
    let labels = temp(
        "simple.jsonl",
        b"{\"id\":\"a\",\"complex\":false,\"action\":{\"lateral\":\"straight\",\"longitudinal\":\"keep\"}}\n",
    );
    let predictions = temp("none.jsonl", b"");
    let out = dualpath(
        &[
            "eval",
            "--labels",
            labels.to_str().unwrap(),
            "--predictions",
            predictions.to_str().unwrap(),
            "--quiet",
        ],
        None,
    );
    assert_eq!(out.status.code(), Some(0));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["planning_accuracy"], 0.0);
    assert!(r["f1_per"].is_null() && r["lcs"].is_null() && r["lcs_strict"].is_null());
    assert!(r["routing"]["f1"].is_null() && r["routing"]["fnr"].is_null());
    assert_eq!(r["routing"]["slow_share"], 0.0);
    assert_eq!(r["lateral_f1"]["straight"], 0.0);
    assert!(r["lateral_f1"]["left"].is_null());
    assert!(r["latency_ms"]["all"].is_null());
    assert_eq!(r["missing_predictions"], 1);
    assert!(out.stderr.is_empty(), "--quiet prints nothing");
}
