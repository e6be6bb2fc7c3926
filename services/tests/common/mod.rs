//! What the pipeline's integration tests share: the invariants every decision keeps, whether
//! it came from a replay (`services/tests/pipeline.rs`) or a live client
//! (`services/tests/serve.rs`).
// Each test crate uses part of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use dualpath_scot::{check_output, parse_output, Output};
use serde_json::Value;

/// The repository: the models, configs and examples the tests run on.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The folder of the built binaries: the stage binaries of this package, and `dualpath`
/// (the root package's), which Cargo builds beside them when the workspace is tested or
/// built. `dualpath` is another package's, so this checks it is there.
pub fn bin_dir() -> PathBuf {
    let dir = Path::new(env!("CARGO_BIN_EXE_dualpath-encoder")).parent().unwrap().to_path_buf();
    let cli = dir.join("dualpath");
    assert!(
        cli.is_file(),
        "{}: not built; the end-to-end tests run the `dualpath` CLI of the root package: \
         `cargo test --workspace` (or `cargo build -p dualpath` first)",
        cli.display()
    );
    dir
}

/// Gives `to` the image files of `from`: hard links (a copy across file systems). Not a link
/// to the folder: a scenes folder's images must resolve inside it.
pub fn link_images(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let src = entry.unwrap().path();
        let dst = to.join(src.file_name().unwrap());
        if std::fs::hard_link(&src, &dst).is_err() {
            std::fs::copy(&src, &dst).unwrap();
        }
    }
}

/// The `dualpath` CLI: `run` and `serve` drive the pipeline in these tests.
pub fn dualpath() -> PathBuf {
    bin_dir().join("dualpath")
}

/// A run config over the tiny checkpoints in `models` with the test timings (heartbeats and
/// backoffs short, so faults resolve in a second); `gates` is the body of `[gates]`, `extra`
/// is appended (more tables).
pub fn test_config(models: &Path, bins: &Path, gates: &str, extra: &str) -> String {
    format!(
        r#"[models]
planner = "{planner}"
arbiter = "{arbiter}"

[preprocess]
min_pixels = 16384
max_pixels = 65536

[gates]
{gates}

[supervisor]
heartbeat_interval_ms = 50
heartbeat_timeout_ms = 700
backoff_initial_ms = 50
backoff_max_ms = 200
restart_intensity = 5
bin_dir = "{bins}"
{extra}"#,
        planner = models.join("tiny-planner").display(),
        arbiter = models.join("tiny-arbiter").display(),
        bins = bins.display(),
    )
}

/// Every invariant a decision must keep, whatever happened.
pub fn check_decision(d: &Value, tau: f64) {
    let route = d["route"].as_str().unwrap();
    if let Some(p) = d["p_complex"].as_f64() {
        assert_eq!(route, if p >= tau { "slow" } else { "fast" }, "{d}");
    }
    let out = d["output"].as_str().unwrap();
    let parsed = parse_output(out).unwrap_or_else(|e| panic!("emitted output does not parse ({e}): {d}"));
    let action: dualpath_scot::MetaAction = serde_json::from_value(d["action"].clone()).unwrap();
    assert_eq!(parsed.action(), action, "{d}");
    if d["degraded"].is_null() {
        assert_eq!(d["action_source"], "model", "{d}");
        match parsed {
            Output::Slow(_) => {
                let checked = check_output(out).unwrap();
                assert!(checked.passes(), "a failing S-CoT was emitted as validated: {d}");
                assert_eq!(d["validation"]["pass"], true, "{d}");
            }
            Output::Fast(_) => assert_eq!(route, "fast", "{d}"),
        }
    } else {
        assert_ne!(d["action_source"], "model", "{d}");
    }
}
