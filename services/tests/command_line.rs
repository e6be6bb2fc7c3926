//! Each stage binary runs its own stage's command line: help, bad arguments and a config that
//! cannot be read each end the way `dualpath_pipeline::process::main` promises (exit 0, 2, 1),
//! naming the binary and what is wrong.

use std::process::{Command, Output};

const BINARIES: [(&str, &str); 6] = [
    ("preprocess", env!("CARGO_BIN_EXE_dualpath-preprocess")),
    ("encoder", env!("CARGO_BIN_EXE_dualpath-encoder")),
    ("arbiter", env!("CARGO_BIN_EXE_dualpath-arbiter")),
    ("fast-decoder", env!("CARGO_BIN_EXE_dualpath-fast-decoder")),
    ("slow-decoder", env!("CARGO_BIN_EXE_dualpath-slow-decoder")),
    ("decoder", env!("CARGO_BIN_EXE_dualpath-decoder")),
];

fn run(exe: &str, args: &[&str]) -> Output {
    Command::new(exe).args(args).env("RUST_LOG", "off").output().unwrap()
}

#[test]
fn help_names_the_binary_and_exits_0() {
    for (name, exe) in BINARIES {
        let out = run(exe, &["--help"]);
        assert_eq!(out.status.code(), Some(0), "{name}");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(text.starts_with(&format!("usage: dualpath-{name} --config FILE")), "{name}: {text}");
    }
}

#[test]
fn a_bad_argument_is_named_with_the_usage_and_exits_2() {
    for (name, exe) in BINARIES {
        let out = run(exe, &["--config", "c.toml", "--instance", "x", "--bogus"]);
        assert_eq!(out.status.code(), Some(2), "{name}");
        let text = String::from_utf8_lossy(&out.stderr);
        assert!(text.contains(&format!("dualpath-{name}: unexpected argument `--bogus`")), "{name}: {text}");
        assert!(text.contains("usage:"), "{name}: {text}");
    }
}

#[test]
fn a_config_that_cannot_be_read_is_named_and_exits_1() {
    let dir = std::env::temp_dir().join(format!("dualpath-services-{}", std::process::id()));
    let config = dir.join("absent.toml");
    for (name, exe) in BINARIES {
        let out =
            run(exe, &["--config", config.to_str().unwrap(), "--instance", "x", "--key-file", "/absent"]);
        assert_eq!(out.status.code(), Some(1), "{name}");
        let text = String::from_utf8_lossy(&out.stderr);
        assert!(text.contains(&format!("dualpath-{name}: error:")), "{name}: {text}");
        assert!(text.contains(&config.display().to_string()), "{name}: {text}");
    }
}
