//! What the CLI's end-to-end tests share: the built `dualpath` binary run from the
//! repository root, its stderr as text, and a fresh temporary folder per test.

// Each test binary includes this module and uses part of it.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// Runs `dualpath` with `args` from the repository root and waits for it.
pub fn dualpath(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_dualpath"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("run dualpath")
}

/// A run's stderr, lossily as text.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// An empty path under the temporary folder, unique to the test binary (`suite`), the
/// test (`name`) and the process; whatever an earlier run left there is removed.
pub fn fresh_dir(suite: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dualpath-{suite}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}
