//! End-to-end tests of `dualpath datagen --resume`: an interrupted or extended run
//! ends with the files one run writes, and other settings are refused.

use std::path::{Path, PathBuf};
use std::process::Output;

mod cli;
use cli::dualpath;

fn tmp(name: &str) -> PathBuf {
    cli::fresh_dir("cli-datagen", name)
}

fn datagen(out: &Path, frames: &str, extra: &[&str]) -> Output {
    let base =
        ["datagen", "--frames", frames, "--seed", "9", "--width", "96", "--height", "48", "--no-progress"];
    dualpath(&[&base[..], &["--out", out.to_str().unwrap()], extra].concat())
}

#[test]
fn a_resumed_and_extended_run_ends_as_one_run_and_other_settings_are_refused() {
    let dir = tmp("resume");
    let (once, twice) = (dir.join("once"), dir.join("twice"));
    assert!(datagen(&once, "12", &[]).status.success());
    assert!(datagen(&twice, "7", &[]).status.success());
    // An interrupted write: the last world line cut in half.
    let world = twice.join("world.jsonl");
    let text = std::fs::read(&world).unwrap();
    std::fs::write(&world, &text[..text.len() - 40]).unwrap();
    let resumed = datagen(&twice, "12", &["--resume"]);
    let e = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "{e}");
    assert!(e.contains("6 kept from an earlier run, 6 made"), "{e}");
    for name in ["scenes.jsonl", "priors.jsonl", "world.jsonl", "images/f000006.png", "classes/f000011.png"] {
        assert_eq!(
            std::fs::read(once.join(name)).unwrap(),
            std::fs::read(twice.join(name)).unwrap(),
            "{name}"
        );
    }
    let other = datagen(&twice, "15", &["--resume", "--frames-per-scene", "2"]);
    assert_eq!(other.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&other.stderr).contains("datagen.json was written with other settings"));
    let fewer = datagen(&twice, "3", &["--resume"]);
    assert!(String::from_utf8_lossy(&fewer.stderr).contains("already holds 12 frames, more than --frames 3"));
    std::fs::remove_dir_all(&dir).ok();
}
