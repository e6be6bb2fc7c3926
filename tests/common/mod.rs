//! What the pipeline's integration tests share: the invariants every decision keeps, whether
//! it came from a replay (`tests/pipeline.rs`) or a live client (`tests/serve.rs`).

use std::path::Path;

use dualpath_scot::{check_output, parse_output, Output};
use serde_json::Value;

/// The folder of the built binaries: `dualpath` and the stage binaries of the
/// `dualpath-services` package, which Cargo builds beside it when the workspace is tested (or
/// built). The stage binaries are another package's, so this checks they are there.
pub fn bin_dir() -> std::path::PathBuf {
    let dir = Path::new(env!("CARGO_BIN_EXE_dualpath")).parent().unwrap().to_path_buf();
    let encoder = dir.join("dualpath-encoder");
    assert!(
        encoder.is_file(),
        "{}: not built; the stage binaries are the dualpath-services package: \
         `cargo test --workspace` (or `cargo build -p dualpath-services` first)",
        encoder.display()
    );
    dir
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
