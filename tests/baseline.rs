//! End-to-end tests of `dualpath baseline idm-mobil`, privileged and
//! perception-level (docs/dataengine.md, "Baseline"), on a small generated set.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

mod cli;
use cli::dualpath;

fn ok(out: &Output) -> String {
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout.clone()).unwrap()
}

/// A 24-frame datagen folder at 160 x 80, written once per test binary.
fn data() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("dualpath-baseline-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let d = dir.to_str().unwrap();
        ok(&dualpath(&[
            "datagen",
            "--frames",
            "24",
            "--seed",
            "11",
            "--width",
            "160",
            "--height",
            "80",
            "--out",
            d,
            "--no-progress",
            "--no-depth",
        ]));
        dir
    })
}

/// The ids and actions of a predictions file, checking every line is a fast-path prediction.
fn predictions(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect(l);
            assert_eq!(v["route"], "fast", "{l}");
            assert!(v["latency_ms"].as_f64().is_some(), "{l}");
            let output = v["output"].as_str().unwrap().to_string();
            assert!(
                matches!(dualpath_scot::parse_output(&output), Ok(dualpath_scot::Output::Fast(_))),
                "not a fast output: {output}"
            );
            (v["id"].as_str().unwrap().to_string(), output)
        })
        .collect()
}

fn scene_ids(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("scenes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["id"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn both_planners_predict_every_frame_in_order() {
    let d = data().to_str().unwrap();
    let ids = scene_ids(data());
    let privileged = predictions(&ok(&dualpath(&["baseline", "idm-mobil", "--scenes", d])));
    let perception = predictions(&ok(&dualpath(&["baseline", "idm-mobil", "--perception", "--scenes", d])));
    let got: Vec<_> = privileged.iter().map(|p| p.0.clone()).collect();
    assert_eq!(got, ids);
    let got: Vec<_> = perception.iter().map(|p| p.0.clone()).collect();
    assert_eq!(got, ids);
}

#[test]
fn perception_priors_come_from_another_folder_by_id_and_a_missing_one_is_named() {
    // A split-like folder: scenes.jsonl only; one frame's priors are removed.
    let split = data().join("split");
    std::fs::create_dir_all(&split).unwrap();
    std::fs::copy(data().join("scenes.jsonl"), split.join("scenes.jsonl")).unwrap();
    let priors_dir = data().join("priors-but-one");
    std::fs::create_dir_all(&priors_dir).unwrap();
    let priors = std::fs::read_to_string(data().join("priors.jsonl")).unwrap();
    let ids = scene_ids(data());
    let kept: Vec<&str> = priors.lines().filter(|l| !l.contains(&format!("\"id\":\"{}\"", ids[3]))).collect();
    assert_eq!(kept.len(), ids.len() - 1);
    std::fs::write(priors_dir.join("priors.jsonl"), kept.join("\n") + "\n").unwrap();

    let (s, p) = (split.to_str().unwrap(), priors_dir.to_str().unwrap());
    // Without --priors the split folder has no priors.jsonl: a clear error.
    let out = dualpath(&["baseline", "idm-mobil", "--perception", "--scenes", s]);
    assert_ne!(out.status.code(), Some(0));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("priors.jsonl") && err.contains("--priors"), "{err}");

    let out = dualpath(&["baseline", "idm-mobil", "--perception", "--scenes", s, "--priors", p]);
    let got = predictions(&ok(&out));
    assert_eq!(got.len(), ids.len() - 1);
    assert!(got.iter().all(|(id, _)| id != &ids[3]));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("`{}` has no line in", ids[3])), "{err}");
    assert!(err.contains("1 frames without a line"), "{err}");
}

#[test]
fn help_names_the_privileged_planner_and_priors_needs_perception() {
    let help = ok(&dualpath(&["baseline", "--help"]));
    assert!(help.contains("privileged") && help.contains("--perception"), "{help}");
    let d = data().to_str().unwrap();
    let out = dualpath(&["baseline", "idm-mobil", "--scenes", d, "--priors", d]);
    assert_eq!(out.status.code(), Some(2), "clap rejects --priors without --perception");
    let out =
        dualpath(&["baseline", "idm-mobil", "--perception", "--scenes", d, "--assumed-speed-limit", "0"]);
    assert_ne!(out.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--assumed-speed-limit"));
}
