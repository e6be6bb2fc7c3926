//! End-to-end tests of `dualpath reward` on the shipped labels and on bad input.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

use dualpath_scot::{Lateral, Longitudinal, MetaAction};
use serde_json::{json, Value};

fn dualpath(args: &[&str], stdin: &[u8]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_dualpath"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run dualpath");
    let mut input = child.stdin.take().unwrap();
    input.write_all(stdin).unwrap();
    drop(input);
    child.wait_with_output().unwrap()
}

fn reward(labels: &str, completions: &[Value]) -> (Vec<Value>, String) {
    let text: String = completions.iter().map(|c| format!("{c}\n")).collect();
    let out = dualpath(&["reward", "--labels", labels, "--completions", "-"], text.as_bytes());
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(out.status.code(), Some(0), "{stderr}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    for line in stdout.lines() {
        // The id comes first, then the mode (a parsed Value sorts its keys).
        let scored = line.starts_with(r#"{"id":"#) && line.contains(r#","mode":"#);
        assert!(scored || line.starts_with(r#"{"line":"#), "{line}");
    }
    let lines = stdout.lines().map(|l| serde_json::from_str(l).expect(l)).collect();
    (lines, stderr)
}

fn temp(name: &str, bytes: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dualpath-reward-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// The reference S-CoT of a shipped label, with `action` in place of its own.
fn scot_with(id: &str, action: MetaAction) -> String {
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/labels.jsonl")).unwrap();
    let line = text.lines().find(|l| l.contains(&format!("\"id\": \"{id}\""))).expect(id);
    let label: Value = serde_json::from_str(line).unwrap();
    let scot = dualpath_scot::parse_scot(label["scot"].as_str().unwrap()).unwrap();
    scot.with_action(action).to_string()
}

#[test]
fn the_reference_outscores_a_wrong_action_and_unparseable_text() {
    let stop = MetaAction::new(Lateral::Straight, Longitudinal::Stop);
    let go = MetaAction::new(Lateral::Straight, Longitudinal::Accelerate);
    let completions = [
        json!({"id": "c001", "output": scot_with("c001", stop)}),
        json!({"id": "c001", "output": scot_with("c001", go)}),
        json!({"id": "c001", "output": "stop at the red light"}),
        json!({"id": "s004", "output": "action: lateral=left; longitudinal=keep"}),
        json!({"id": "s004", "output": "action: lateral=straight; longitudinal=keep"}),
        json!({"id": "s004", "output": ""}),
    ];
    let (lines, stderr) = reward("examples/labels.jsonl", &completions);
    assert_eq!(lines.len(), 6, "{lines:?}");
    for (line, c) in lines.iter().zip(&completions) {
        assert_eq!(line["id"], c["id"]);
        let mut keys: Vec<&str> = line.as_object().unwrap().keys().map(String::as_str).collect();
        keys.sort_unstable();
        assert_eq!(keys, ["facts", "id", "mode", "parts", "terms", "total"], "{line}");
        let t = &line["terms"];
        let sum = t["base"].as_f64().unwrap() + t["logic"].as_f64().unwrap() + t["risk"].as_f64().unwrap();
        assert!((sum - line["total"].as_f64().unwrap()).abs() < 1e-12, "{line}");
    }
    let total = |i: usize| lines[i]["total"].as_f64().unwrap();
    assert!(total(0) > total(1) && total(1) > total(2), "{lines:?}");
    assert!(total(3) > total(4) && total(4) > total(5), "{lines:?}");
    assert_eq!(lines[0]["mode"], "slow");
    assert_eq!(lines[3]["mode"], "fast");
    // Accelerating through a red light behind a stopped car breaks three rules.
    assert_eq!(
        lines[1]["facts"]["violations"],
        json!(["right_of_way", "following_risk", "intention_action"])
    );
    assert_eq!(lines[2]["facts"]["violations"], json!(["format"]));
    assert!(lines[5]["facts"]["format_error"].as_str().unwrap().contains("empty"), "{}", lines[5]);
    assert!(stderr.contains("reward: 6 completions scored"), "{stderr}");
}

#[test]
fn the_mode_defaults_to_the_labels_and_can_be_asked() {
    let line = "action: lateral=straight; longitudinal=stop";
    let (lines, _) = reward(
        "examples/labels.jsonl",
        &[json!({"id": "c010", "output": line}), json!({"id": "c010", "output": line, "mode": "fast"})],
    );
    assert_eq!(lines[0]["facts"]["format_error"], "a lone action line where the slow mode asks for an S-CoT");
    assert_eq!(lines[1]["mode"], "fast");
    assert!(lines[1]["facts"]["format_error"].is_null());
    assert_eq!(lines[1]["terms"]["logic"], 0.0);
    assert!(lines[1]["total"].as_f64().unwrap() > lines[0]["total"].as_f64().unwrap());
}

#[test]
fn bad_completions_and_labels_get_clear_errors_and_lose_nothing_else() {
    let labels = temp(
        "labels.jsonl",
        concat!(
            r#"{"id": "ok", "complex": false, "action": {"lateral": "straight", "longitudinal": "keep"}}"#,
            "\n",
            r#"{"id": "noscot", "complex": true, "action": {"lateral": "straight", "longitudinal": "keep"}}"#,
            "\n"
        )
        .as_bytes(),
    );
    let labels = labels.to_str().unwrap();
    let (lines, stderr) = reward(
        labels,
        &[
            json!({"id": "ok", "output": 42}),
            json!({"id": "noscot", "output": "action: lateral=straight; longitudinal=keep"}),
            json!({"id": "nobody", "output": "x"}),
            json!({"id": "ok", "output": "x", "mode": "medium"}),
            json!({"id": "ok", "output": "action: lateral=straight; longitudinal=keep"}),
        ],
    );
    assert!(stderr.contains(":2: skipped: complex label without `scot`"), "{stderr}");
    assert_eq!(lines[0], json!({"line": 1, "error": "`output` is a number, not text"}));
    assert_eq!(
        lines[1],
        json!({"line": 2, "id": "noscot",
               "error": "the label of id `noscot` (labels line 2) was skipped: complex label without `scot`"})
    );
    assert_eq!(lines[2], json!({"line": 3, "id": "nobody", "error": "no label with id `nobody`"}));
    assert_eq!(lines[3]["line"], 4);
    assert!(lines[3]["error"].as_str().unwrap().contains("`mode` must be"), "{}", lines[3]);
    assert_eq!(lines[4]["total"], 2.0);
    assert!(stderr.contains("1 completions scored"), "{stderr}");
    assert!(stderr.contains("2 lines skipped; 2 without a label"), "{stderr}");
}

#[test]
fn a_bad_config_or_a_missing_file_stops_with_a_reason() {
    let bad = temp("rewards.toml", b"[weights]\nlogic = 1.0\n");
    let out = dualpath(
        &[
            "reward",
            "--labels",
            "examples/labels.jsonl",
            "--completions",
            "-",
            "--config",
            bad.to_str().unwrap(),
        ],
        b"",
    );
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("rewards.toml") && stderr.contains("risk"), "{stderr}");
    let out = dualpath(&["reward", "--labels", "no/such/labels.jsonl", "--completions", "-"], b"");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot open no/such/labels.jsonl"));
}
