//! The deployment files (deploy/): the systemd units pass `systemd-analyze verify` with the
//! binaries of this build in place of /opt/dualpath/bin; the one-unit-per-stage config
//! parses; the container file copies what exists; and `dualpath serve` runs under
//! `systemd-run --user --scope` where a user manager is available (skipped, with a message,
//! where it is not, as in most CI containers).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The folder of `dualpath` and, when the workspace is built, the stage binaries.
fn bin_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_dualpath")).parent().unwrap().to_path_buf()
}

/// A unit file with the install paths pointed at this build and a temp env file.
fn localised(text: &str, env_file: &Path) -> String {
    text.replace("/opt/dualpath/bin/", &format!("{}/", bin_dir().display()))
        .replace("/etc/dualpath/dualpath.env", &env_file.display().to_string())
        .replace("WorkingDirectory=/opt/dualpath", &format!("WorkingDirectory={}", repo().display()))
}

#[test]
fn the_units_pass_systemd_analyze_verify() {
    if Command::new("systemd-analyze").arg("--version").stdout(Stdio::null()).status().is_err() {
        eprintln!("deploy: skipped: systemd-analyze is not installed");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let env_file = tmp.path().join("dualpath.env");
    std::fs::copy(repo().join("deploy/dualpath.env"), &env_file).unwrap();
    let mut files = Vec::new();
    let mut put = |name: &str, src: &Path| {
        let text = std::fs::read_to_string(src).unwrap();
        let path = tmp.path().join(name);
        std::fs::write(&path, localised(&text, &env_file)).unwrap();
        files.push(path);
    };
    put("dualpath-serve.service", &repo().join("deploy/dualpath-serve.service"));
    put("dualpath.target", &repo().join("deploy/units/dualpath.target"));
    put("dualpath-shared.target", &repo().join("deploy/units/dualpath-shared.target"));
    put("dualpath-supervisor.service", &repo().join("deploy/units/dualpath-supervisor.service"));
    // The template, once per stage (verify checks each instance's ExecStart binary).
    for stage in ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder", "decoder"] {
        put(&format!("dualpath-stage@{stage}.service"), &repo().join("deploy/units/dualpath-stage@.service"));
    }
    let out = Command::new("systemd-analyze").arg("verify").args(&files).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Only what concerns these units (a container's own units may draw warnings).
    let ours: Vec<&str> = stderr.lines().filter(|l| l.contains("dualpath")).collect();
    assert!(out.status.success() && ours.is_empty(), "systemd-analyze verify: {}\n{stderr}", out.status);
}

#[test]
fn the_one_unit_per_stage_config_parses_with_external_stages() {
    let cfg = dualpath_pipeline::PipelineConfig::from_file(&repo().join("deploy/units/units.toml")).unwrap();
    assert_eq!(cfg.supervisor.stages, dualpath_pipeline::config::StageLaunch::External);
    assert!(cfg.supervisor.key_file.is_some());
    assert_eq!(cfg.serve.instance, "vehicle");
    // The shared-decoder variant it documents: the commented table, uncommented, parses.
    let text = std::fs::read_to_string(repo().join("deploy/units/units.toml")).unwrap();
    assert!(text.contains("# [decoder]\n# layout = \"shared\"\n"), "the shared layout's lines moved");
    let shared = text.replace("# [decoder]\n# layout = \"shared\"\n", "[decoder]\nlayout = \"shared\"\n");
    let parsed = dualpath_pipeline::PipelineConfig::from_toml(&shared, &repo().join("deploy/units")).unwrap();
    assert_eq!(parsed.decoder.layout, dualpath_pipeline::config::DecoderLayout::Shared);
    assert_eq!(parsed.supervisor.stages, dualpath_pipeline::config::StageLaunch::External);
    // And the instance the stage units join is the same.
    let unit = std::fs::read_to_string(repo().join("deploy/units/dualpath-stage@.service")).unwrap();
    assert!(unit.contains("--instance vehicle") && unit.contains("--key-file /etc/dualpath/run.key"));
}

#[test]
fn every_unit_has_the_same_private_runtime_folder() {
    // The fallback root under /tmp can be created first by another user; each unit gets
    // /run/dualpath (0700) instead, and all name the same one, so the supervisor and the
    // stages of the one-unit-per-stage layout meet in it.
    for unit in [
        "deploy/dualpath-serve.service",
        "deploy/units/dualpath-stage@.service",
        "deploy/units/dualpath-supervisor.service",
    ] {
        let text = std::fs::read_to_string(repo().join(unit)).unwrap();
        for line in [
            "RuntimeDirectory=dualpath",
            "RuntimeDirectoryMode=0700",
            "RuntimeDirectoryPreserve=yes",
            "Environment=XDG_RUNTIME_DIR=/run/dualpath",
        ] {
            assert!(text.lines().any(|l| l == line), "{unit} lacks `{line}`");
        }
    }
}

#[test]
fn the_container_file_copies_what_the_repository_has() {
    let text = std::fs::read_to_string(repo().join("deploy/Containerfile")).unwrap();
    let copies = text.split("\nCOPY ").skip(1).map(|c| {
        c.split("\n")
            .take_while(|l| !l.trim().is_empty() && !l.starts_with("USER"))
            .collect::<Vec<_>>()
            .join(" ")
    });
    let mut checked = 0;
    for c in copies {
        let words: Vec<&str> = c.split_whitespace().filter(|w| *w != "\\").collect();
        for src in &words[..words.len() - 1] {
            // The release binaries are built before the image; the rest is in the repository.
            if !src.starts_with("target/") {
                assert!(repo().join(src).exists(), "Containerfile copies {src}, which does not exist");
                checked += 1;
            }
        }
    }
    assert!(checked >= 3, "no COPY source checked");
    assert!(text.contains("--shm-size") && text.contains("--ipc"), "the IPC settings are documented");
}

#[test]
fn serve_runs_under_systemd_run_where_a_user_manager_is() {
    let probe = Command::new("systemd-run").args(["--user", "--scope", "--quiet", "true"]).output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            eprintln!(
                "deploy: skipped: no systemd user manager ({})",
                String::from_utf8_lossy(&o.stderr).trim()
            );
            return;
        }
        Err(e) => {
            eprintln!("deploy: skipped: systemd-run: {e}");
            return;
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let m = repo().join("models");
    let cfg = tmp.path().join("serve.toml");
    std::fs::write(
        &cfg,
        format!(
            "[models]\nplanner = \"{}\"\narbiter = \"{}\"\n[preprocess]\nmin_pixels = 16384\nmax_pixels = 65536\n[supervisor]\nbin_dir = \"{}\"\n[serve]\ninstance = \"sd{}\"\n",
            m.join("tiny-planner").display(),
            m.join("tiny-arbiter").display(),
            bin_dir().display(),
            std::process::id()
        ),
    )
    .unwrap();
    let out = tmp.path().join("out");
    let mut child = Command::new("systemd-run")
        .args(["--user", "--scope", "--quiet", "--"])
        .arg(env!("CARGO_BIN_EXE_dualpath"))
        .args(["serve", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(child.stdout.take().unwrap()), &mut line)
        .unwrap();
    assert!(line.starts_with("dualpath serve: ready"), "{line}");
    // SAFETY: kill(2) on our own child (the scope's main process is serve itself).
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert!(child.wait().unwrap().success());
}
