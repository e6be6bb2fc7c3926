//! End-to-end tests of `dualpath annotate` (docs/dataengine.md): the exit
//! status of runs that finish, that leave everything pending, and that the
//! endpoint refuses.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Output;

mod cli;
use cli::{dualpath, stderr};

fn tmp(name: &str) -> PathBuf {
    cli::fresh_dir("cli-annotate", name)
}

/// A small generated dataset (12 frames, 160x80).
fn dataset(dir: &Path) {
    let d = dir.to_str().unwrap();
    let args = ["datagen", "--frames", "12", "--seed", "5", "--out", d, "--width", "160", "--height", "80"];
    let out = dualpath(&[&args[..], &["--no-progress"]].concat());
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
}

fn report(out: &Output) -> serde_json::Value {
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str::<serde_json::Value>(text.lines().last().expect("a JSON line"))
        .expect("the report is JSON")["report"]
        .clone()
}

/// A server on a free port that answers every request with `status` and `body`.
fn refusing_server(status: u16, body: &'static str) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { return };
            let mut reader = BufReader::new(stream.try_clone().unwrap());
            let (mut line, mut length) = (String::new(), 0usize);
            loop {
                line.clear();
                if reader.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
                    break;
                }
                if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                    length = v.trim().parse().unwrap();
                }
            }
            let mut request = vec![0u8; length];
            let _ = reader.read_exact(&mut request);
            let _ = write!(
                stream,
                "HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
        }
    });
    url
}

#[test]
fn a_template_run_exits_zero_and_labels_every_frame() {
    let (input, out) = (tmp("tpl-in"), tmp("tpl-out"));
    dataset(&input);
    let run = dualpath(&[
        "annotate",
        "--in",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-progress",
    ]);
    assert_eq!(run.status.code(), Some(0), "{}", stderr(&run));
    let r = report(&run);
    assert_eq!(r["samples"], 12);
    assert_eq!(r["pending"], 0);
    assert!(r.get("anchored_conflicts").is_some() && r.get("revised_actions").is_none());
    for d in [input, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn an_unreachable_endpoint_stops_the_run_with_the_pending_count_and_a_nonzero_exit() {
    let (input, out) = (tmp("down-in"), tmp("down-out"));
    dataset(&input);
    let port = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/v1", port.local_addr().unwrap());
    drop(port);
    let run = dualpath(&[
        "annotate",
        "--in",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--expert",
        "openai",
        "--endpoint",
        &url,
        "--backoff-ms",
        "1",
        "--breaker",
        "3",
        "--jobs",
        "1",
        "--no-progress",
    ]);
    let err = stderr(&run);
    assert_ne!(run.status.code(), Some(0), "{err}");
    let r = report(&run);
    assert_eq!(r["stopped"]["reason"], "endpoint_down", "{r}");
    let pending = r["pending"].as_u64().unwrap();
    assert!(pending > 0 && r["annotated"] == 0, "{r}");
    assert!(err.contains(&format!("{pending} samples pending")), "{err}");
    // The breaker opened after exactly the configured run of failures and spared the
    // rest: no sample was finished and the run stopped there.
    assert!(err.contains("(3 consecutive connection failures)"), "{err}");
    for d in [input, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn a_wrong_model_name_stops_the_run_naming_status_and_body() {
    let (input, out) = (tmp("model-in"), tmp("model-out"));
    dataset(&input);
    let url = refusing_server(404, "{\"message\": \"The model `nope` does not exist.\"}");
    let run = dualpath(&[
        "annotate",
        "--in",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--expert",
        "openai",
        "--endpoint",
        &url,
        "--model",
        "nope",
        "--budget",
        "1000",
        "--no-progress",
    ]);
    let err = stderr(&run);
    assert_ne!(run.status.code(), Some(0), "{err}");
    assert!(err.contains("HTTP 404") && err.contains("does not exist"), "{err}");
    let r = report(&run);
    assert_eq!(r["stopped"]["reason"], "rejected", "{r}");
    assert_eq!(r["stopped"]["status"], 404);
    assert_eq!((r["todo"].as_u64(), r["expert_finished"].as_u64()), (Some(12), Some(0)), "{r}");
    assert!(r["pending"].as_u64().unwrap() > 0, "{r}");
    for d in [input, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}

#[test]
fn a_spent_budget_that_finishes_nothing_exits_nonzero_with_the_pending_count() {
    let (input, out) = (tmp("budget-in"), tmp("budget-out"));
    dataset(&input);
    let url = refusing_server(503, "{\"error\": \"overloaded\"}");
    let run = dualpath(&[
        "annotate",
        "--in",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--expert",
        "openai",
        "--endpoint",
        &url,
        "--budget",
        "2",
        "--backoff-ms",
        "1",
        "--no-progress",
    ]);
    let err = stderr(&run);
    let r = report(&run);
    let pending = r["pending"].as_u64().unwrap();
    assert!(pending > 0, "the generated set has complex frames: {r}");
    assert_eq!(r["expert_finished"], 0, "{r}");
    assert_ne!(run.status.code(), Some(0), "{err}");
    assert!(err.contains(&format!("all {pending} complex samples are pending")), "{err}");
    for d in [input, out] {
        std::fs::remove_dir_all(d).unwrap();
    }
}
