//! Live serving end to end (`dualpath serve`, docs/serve.md): the shipped tiny checkpoints
//! behind the five stage binaries, Rust clients (`dualpath-client`) sending camera frames over
//! iceoryx2 and reading decisions.
//!
//! * start, a ready line, a connection file, a clean stop on SIGTERM with exit 0;
//! * every frame id a client sends is answered exactly once (decided, degraded or
//!   `dropped_stale`), for two clients at once, each seeing only its own;
//! * a malformed header is answered `bad_input` naming what is wrong, and serving goes on;
//! * SIGTERM with frames in flight answers them before the services go away;
//! * a client that dies mid-stream does not disturb the server or another client;
//! * a stage crash and a hang under serve: still one answer per frame, both restarted;
//! * systemd's `READY=1` and `WATCHDOG=1` reach `$NOTIFY_SOCKET`;
//! * stages started by a service manager (one unit each, `supervisor.stages = "external"`):
//!   watched by heartbeats, a hung one stops feeding its own watchdog and is decided around,
//!   and its restart (by the manager) is picked up;
//! * no shared-memory or iceoryx2 file of the instance is left.
//!
//! Every decision in `decisions.jsonl` keeps the invariants of `common::check_decision`.
//! Servers run one at a time (one lock), as in `services/tests/pipeline.rs`.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::{bin_dir, check_decision, repo};
use dualpath_client::{monotonic_ns, Client, Command as Nav, Decision, Ego, FrameMeta, PixelFormat};
use dualpath_tensorbus::{CameraFrameHeader, InstanceId, StageId};
use serde_json::Value;

static SERIAL: Mutex<()> = Mutex::new(());

/// A serving config over the tiny checkpoints with test timings; `extra` is appended to
/// `[serve]`.
fn write_config(dir: &Path, instance: &str, extra: &str) -> PathBuf {
    let serve =
        format!("\n[serve]\ninstance = \"{instance}\"\nsummary_every_s = 1\ndecision_text = true\n{extra}\n");
    let text =
        common::test_config(&repo().join("models"), &bin_dir(), "tau = 0.70\ndeadline_ms = 4000", &serve);
    let path = dir.join("serve.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// A unique instance name for a test.
fn instance(tag: &str) -> String {
    format!("t{}-{tag}", std::process::id())
}

/// A running `dualpath serve`.
struct Server {
    child: Child,
    out: PathBuf,
    instance: String,
}

/// A test that fails before `stop` must not leave its server (and five stages) running.
impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.child.try_wait(), Ok(None)) {
            // SAFETY: kill(2) on our own child.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            let _ = self.child.wait();
        }
    }
}

impl Server {
    /// Starts `dualpath serve` and waits for its ready line.
    fn start(dir: &Path, tag: &str, extra_toml: &str, args: &[&str], env: &[(&str, &str)]) -> Server {
        let instance = instance(tag);
        let cfg = write_config(dir, &instance, extra_toml);
        Server::start_with(&cfg, &dir.join(format!("out-{tag}")), instance, args, env)
    }

    /// [`Server::start`] on a config already written, serving `instance`, writing to `out`.
    fn start_with(cfg: &Path, out: &Path, instance: String, args: &[&str], env: &[(&str, &str)]) -> Server {
        let out = out.to_path_buf();
        let mut cmd = Command::new(common::dualpath());
        cmd.args(["serve", "--config"]).arg(cfg).arg("--out").arg(&out).args(args);
        std::fs::create_dir_all(&out).unwrap();
        let log = std::fs::File::create(out.join("serve.stderr")).unwrap();
        cmd.envs(env.iter().copied()).stdout(Stdio::piped()).stderr(log);
        let mut child = cmd.spawn().unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let line = rx.recv_timeout(Duration::from_secs(180)).unwrap_or_else(|e| {
            let log = std::fs::read_to_string(out.join("serve.stderr")).unwrap_or_default();
            let processes = StageId::WORKERS.map(StageId::name);
            let stages: String = processes
                .iter()
                .chain([&dualpath_pipeline::supervisor::SHARED_DECODER])
                .filter_map(|s| Some(format!("{s}: {}", std::fs::read_to_string(cfg.with_file_name(format!("{s}.stderr"))).ok()?)))
                .collect();
            panic!("no ready line from dualpath serve ({e}); its stderr:\n{log}\nexternal stages' stderr:\n{stages}")
        });
        assert!(line.starts_with("dualpath serve: ready"), "{line}");
        assert!(line.contains(&format!("frames=dualpath/{instance}/frames")), "{line}");
        assert!(out.join("serve.json").is_file());
        Server { child, out, instance }
    }

    fn client(&self) -> Client {
        Client::from_connection_file(&self.out.join("serve.json")).unwrap()
    }

    /// Waits until the rolling `summary.json` satisfies `done`, or `limit` has passed (the
    /// caller's assertions on the final summary then say what is missing).
    fn wait_for_summary(&self, limit: Duration, done: impl Fn(&Value) -> bool) {
        let until = Instant::now() + limit;
        while Instant::now() < until {
            let text = std::fs::read_to_string(self.out.join("summary.json")).unwrap_or_default();
            if serde_json::from_str::<Value>(&text).is_ok_and(|s| done(&s)) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// SIGTERM, wait, and the outputs; asserts a clean exit and no files left.
    fn stop(mut self) -> (Value, Vec<Value>) {
        // SAFETY: kill(2) on our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let until = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(Instant::now() < until, "dualpath serve did not stop after SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        };
        assert!(status.success(), "dualpath serve exited with {status}");
        let summary: Value =
            serde_json::from_str(&std::fs::read_to_string(self.out.join("summary.json")).unwrap()).unwrap();
        let decisions: Vec<Value> = std::fs::read_to_string(self.out.join("decisions.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        for d in &decisions {
            check_decision(d, 0.70);
        }
        assert_no_files_left(&self.instance);
        assert_eq!(summary["interrupted_by"], "SIGTERM");
        (summary, decisions)
    }
}

/// Asserts that nothing of `instance` is left in shared memory or the iceoryx2 folder.
fn assert_no_files_left(instance: &str) {
    let id = InstanceId::new(instance).unwrap();
    let files = dualpath_tensorbus::instance_files(&id, &dualpath_tensorbus::BusOptions::default()).unwrap();
    assert!(files.is_empty(), "instance {instance} left files: {files:?}");
}

/// A malformed-header case: frame id, what is broken, payload bytes, what the reason names.
type BadHeader<'a> = (u64, &'a dyn Fn(&mut CameraFrameHeader), usize, &'a str);

/// Decoded shipped frames: (width, height, rgb, ego, command).
fn frames(n: usize) -> Vec<(u32, u32, Vec<u8>, Ego, Nav)> {
    let src = repo().join("examples/replay");
    let text = std::fs::read_to_string(src.join("scenes.jsonl")).unwrap();
    text.lines()
        .take(n)
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            let img = image::open(src.join(v["image"].as_str().unwrap())).unwrap().to_rgb8();
            let ego = Ego {
                speed_mps: v["ego"]["speed_mps"].as_f64().unwrap(),
                accel_mps2: v["ego"]["accel_mps2"].as_f64().unwrap(),
                yaw_rate_rps: v["ego"]["yaw_rate_rps"].as_f64().unwrap(),
            };
            let nav = Nav::from_name(v["command"].as_str().unwrap()).unwrap();
            (img.width(), img.height(), img.into_raw(), ego, nav)
        })
        .collect()
}

/// Sends frame `id` (shipped frame `id % n`) now.
fn send(client: &Client, id: u64, f: &[(u32, u32, Vec<u8>, Ego, Nav)]) {
    let (w, h, rgb, ego, nav) = &f[id as usize % f.len()];
    let meta = FrameMeta::packed(id, PixelFormat::Rgb8, *w, *h).with_ego(*ego, *nav);
    client.send(&meta, rgb).unwrap();
}

/// Decisions for `ids` (each must come once) within `timeout`.
fn collect(client: &Client, ids: &[u64], timeout: Duration) -> Vec<Decision> {
    collect_from(client, ids, timeout, None)
}

/// As [`collect`]; a failure shows the tail of `server`'s log.
fn collect_from(client: &Client, ids: &[u64], timeout: Duration, server: Option<&Server>) -> Vec<Decision> {
    let until = Instant::now() + timeout;
    let mut got: Vec<Decision> = Vec::new();
    while got.len() < ids.len() {
        let left = until.saturating_duration_since(Instant::now());
        let log = || {
            let text = server
                .and_then(|s| std::fs::read_to_string(s.out.join("serve.stderr")).ok())
                .unwrap_or_default();
            text.lines().rev().take(30).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n")
        };
        assert!(
            !left.is_zero(),
            "only {} of {} decisions arrived: {:?}\nserver log:\n{}",
            got.len(),
            ids.len(),
            got.iter().map(|d| d.frame_id).collect::<Vec<_>>(),
            log()
        );
        if let Some(d) = client.decision_timeout(left).unwrap() {
            got.push(d);
        }
    }
    // Nothing more for this client: each frame once (a stopped server has no more either).
    match client.decision_timeout(Duration::from_millis(300)) {
        Ok(None) | Err(dualpath_client::ClientError::ServerGone { .. }) => {}
        other => panic!("a decision more than the frames sent: {other:?}"),
    }
    let mut seen: Vec<u64> = got.iter().map(|d| d.frame_id).collect();
    seen.sort_unstable();
    let mut want = ids.to_vec();
    want.sort_unstable();
    assert_eq!(seen, want, "each frame id answered exactly once");
    got
}

#[test]
fn two_clients_each_get_one_answer_per_frame_and_bad_headers_are_bad_input() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "two", "", &[], &[]);
    let f = frames(4);
    let (a, b) = (server.client(), server.client());
    assert_ne!(a.source_id(), b.source_id());
    // Faster than the debug-built pipeline decides: some frames are dropped as stale.
    let ids: Vec<u64> = (0..8).collect();
    for &i in &ids {
        send(&a, i, &f);
        send(&b, 100 + i, &f);
        std::thread::sleep(Duration::from_millis(40));
    }
    let got_a = collect(&a, &ids, Duration::from_secs(120));
    let got_b = collect(&b, &ids.iter().map(|i| 100 + i).collect::<Vec<_>>(), Duration::from_secs(120));
    for d in got_a.iter().chain(&got_b) {
        assert!(d.decided_ns >= d.capture_ns && d.latency_ms() < 60_000.0, "{:?}", d);
        let reason = d.degraded();
        assert!(
            matches!(reason, None | Some("dropped_stale" | "deadline" | "validation_failed" | "format")),
            "{:?}",
            d.record
        );
        assert_eq!(d.record["frame_id"].as_u64(), Some(d.frame_id));
        assert!(d.record["output"].is_string(), "decision_text = true puts the text in: {:?}", d.record);
    }
    assert!(
        got_a.iter().chain(&got_b).any(|d| d.degraded().is_none()),
        "some frames were decided by the model"
    );

    // Malformed headers, each answered `bad_input` with its reason.
    let good = || FrameMeta::packed(0, PixelFormat::Rgb8, f[0].0, f[0].1);
    let raw = |frame_id: u64, edit: &dyn Fn(&mut CameraFrameHeader), len: usize| {
        let m = good();
        let mut h = CameraFrameHeader {
            source_id: a.source_id(),
            frame_id,
            capture_ns: monotonic_ns(),
            pixel_format: PixelFormat::Rgb8.code(),
            width: m.width,
            height: m.height,
            stride: m.stride,
            ..CameraFrameHeader::new()
        };
        edit(&mut h);
        a.transport().send_raw(h, len, |buf| buf.fill(7)).unwrap();
    };
    let full = (f[0].0 * f[0].1 * 3) as usize;
    let cases: [BadHeader; 6] = [
        (50, &|h| h.magic = 0xdead_beef, full, "magic"),
        (51, &|h| h.pixel_format = 9, full, "pixel_format 9"),
        (52, &|h| h.width = 0, full, "width 0"),
        (53, &|_| {}, full - 1, "needs"),
        (54, &|h| h.speed_mps = f64::NAN, full, "ego.speed_mps"),
        (55, &|h| h.capture_ns = monotonic_ns() + 10_000_000_000, full, "capture_ns"),
    ];
    for (id, edit, len, _) in &cases {
        raw(*id, *edit, *len);
    }
    let bad = collect(&a, &cases.map(|c| c.0), Duration::from_secs(60));
    for (id, _, _, needle) in cases {
        let d = bad.iter().find(|d| d.frame_id == id).unwrap();
        assert_eq!(d.degraded(), Some("bad_input"), "{:?}", d.record);
        assert_eq!(d.action(), Some(("straight", "decelerate")), "the minimal-risk action");
        let detail = d.record["detail"].as_str().unwrap();
        assert!(detail.contains(needle), "frame {id}: `{detail}` should name `{needle}`");
    }
    // Still serving after them.
    send(&a, 60, &f);
    let after = collect(&a, &[60], Duration::from_secs(60));
    assert_ne!(after[0].degraded(), Some("bad_input"));

    // The rolling summary is there while serving (rewritten every second here).
    std::thread::sleep(Duration::from_millis(1200));
    let rolling: Value =
        serde_json::from_str(&std::fs::read_to_string(server.out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(rolling["frames"].as_u64(), Some(8 + 8 + 6 + 1), "{rolling}");
    assert!(rolling["profile"]["stages"]["preprocess"]["count"].as_u64().unwrap() > 0, "{rolling}");
    // A second server on the same instance is refused, naming the one serving.
    let second = Command::new(common::dualpath())
        .args(["serve", "--config"])
        .arg(tmp.path().join("serve.toml"))
        .arg("--out")
        .arg(tmp.path().join("second"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        !second.status.success() && err.contains("already served") && err.contains("dualpath-supervisor"),
        "{err}"
    );

    drop((a, b));
    let (summary, decisions) = server.stop();
    assert_eq!(summary["mode"], "serve");
    assert_eq!(summary["frames"].as_u64(), Some(8 + 8 + 6 + 1));
    assert_eq!(decisions.len(), 8 + 8 + 6 + 1, "decisions.jsonl has every answer");
    assert!(decisions
        .iter()
        .all(|d| d["capture_ns"].is_u64() && d["decided_ns"].is_u64() && d["source_id"].is_u64()));
}

#[test]
fn sigterm_with_frames_in_flight_answers_them_before_stopping() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "term", "stale = \"queue\"\nqueue_depth = 4", &[], &[]);
    let f = frames(2);
    let c = server.client();
    for i in 0..5 {
        send(&c, i, &f);
    }
    // The frames are in the pipeline or waiting: stop now.
    std::thread::sleep(Duration::from_millis(50));
    let pid = server.child.id();
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    let got = collect_from(&c, &[0, 1, 2, 3, 4], Duration::from_secs(60), Some(&server));
    assert!(got.iter().all(|d| d.action().is_some()));
    drop(c);
    let (summary, decisions) = server.stop();
    assert_eq!(summary["frames"].as_u64(), Some(5));
    assert_eq!(decisions.len(), 5);
}

#[test]
fn a_killed_server_restarted_on_the_same_out_folder_keeps_the_earlier_decisions() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let mut first = Server::start(tmp.path(), "restart", "", &[], &[]);
    let f = frames(2);
    let c = first.client();
    for i in 0..3 {
        send(&c, i, &f);
    }
    collect_from(&c, &[0, 1, 2], Duration::from_secs(60), Some(&first));
    drop(c);
    // A crash, as systemd's Restart=on-failure sees one: no chance to clean up.
    kill(&mut first.child, libc::SIGKILL);
    // Its stages follow it (PR_SET_PDEATHSIG); the next server clears what they leave.
    let until = Instant::now() + Duration::from_secs(30);
    while !stage_processes_of(&first.instance).is_empty() {
        assert!(Instant::now() < until, "the killed server's stages did not stop");
        std::thread::sleep(Duration::from_millis(50));
    }
    let cfg = tmp.path().join("serve.toml");
    let second = Server::start_with(&cfg, &first.out, first.instance.clone(), &[], &[]);
    let earlier = std::fs::read_to_string(first.out.join("decisions.1.jsonl")).unwrap();
    let ids: Vec<u64> = earlier
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap()["frame_id"].as_u64().unwrap())
        .collect();
    assert_eq!(ids, [0, 1, 2], "the killed run's decisions are kept, whole");
    let c = second.client();
    send(&c, 7, &f);
    collect_from(&c, &[7], Duration::from_secs(60), Some(&second));
    drop(c);
    let (summary, decisions) = second.stop();
    assert_eq!(decisions.len(), 1, "the new run's log has its own decisions only");
    let kept = summary["decision_log"]["earlier_log"].as_str().unwrap();
    assert!(kept.ends_with("decisions.1.jsonl"), "{summary}");
}

#[test]
fn a_stage_past_its_restart_bound_ends_serve_with_status_3_after_answering_every_frame() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    // The encoder crashes on each of the first six frames: the test config allows five
    // restarts, so the sixth loss is past the bound.
    let faults: Vec<String> = (0..6).map(|i| format!("encoder:crash@{i}")).collect();
    let args: Vec<&str> = faults.iter().flat_map(|f| ["--fault", f.as_str()]).collect();
    let mut server = Server::start(tmp.path(), "bound", "", &args, &[]);
    let f = frames(2);
    let c = server.client();
    for i in 0..6 {
        send(&c, i, &f);
        let d = collect_from(&c, &[i], Duration::from_secs(60), Some(&server));
        assert_eq!(d[0].degraded(), Some("stage_down:encoder"), "frame {i}");
    }
    // The client's node and ports are the instance's too.
    drop(c);
    let until = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = server.child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < until, "serve went on with its encoder down for good");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert_eq!(status.code(), Some(3), "{status}");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(server.out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["given_up_on"], "encoder", "{summary}");
    assert_eq!(summary["frames"], 6);
    assert_eq!(summary["decisions"], 6);
    assert_no_files_left(&server.instance);
}

#[test]
fn decisions_are_numbered_and_a_client_that_reads_too_late_counts_what_it_missed() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "seq", "", &[], &[]);
    let f = frames(2);
    let c = server.client();
    send(&c, 0, &f);
    let first = collect_from(&c, &[0], Duration::from_secs(60), Some(&server));
    let s0 = first[0].sequence().expect("a live decision has its sequence number");
    // More frames than the client's queue holds, and no reading until all are answered.
    for i in 1..=100 {
        send(&c, i, &f);
        std::thread::sleep(Duration::from_millis(2));
    }
    server.wait_for_summary(Duration::from_secs(60), |s| {
        s["decisions"].as_u64() >= Some(101) && s["decisions"] == s["frames"]
    });
    let answered = {
        let s: Value =
            serde_json::from_str(&std::fs::read_to_string(server.out.join("summary.json")).unwrap()).unwrap();
        s["decisions"].as_u64().unwrap()
    };
    let mut got = Vec::new();
    let mut sent = Vec::new();
    while let Some(d) = c.decision_timeout(Duration::from_millis(500)).unwrap() {
        got.push(d.sequence().unwrap());
        sent.push(d.record["send_sequence"].as_u64().unwrap());
    }
    // The client numbered its frames from 1; each answer echoes its frame's number.
    assert_eq!(first[0].record["send_sequence"], 1);
    assert!(sent.windows(2).all(|w| w[0] < w[1]) && sent.iter().all(|&n| (2..=101).contains(&n)), "{sent:?}");
    assert!(got.windows(2).all(|w| w[0] < w[1]), "in order: {got:?}");
    assert!(got.iter().all(|&n| n > s0));
    assert!(c.missed_decisions() > 0, "the queue of 64 overflowed");
    assert_eq!(
        got.len() as u64 + c.missed_decisions(),
        answered - 1,
        "every decision read or counted missed"
    );
    // One client: its own stream is the instance's, numbered from its first frame.
    assert_eq!(first[0].source_sequence(), Some(0));
    assert_eq!(c.missed_own_decisions(), c.missed_decisions());
    // A loss at the head of the stream: a client of the same source that reads nothing
    // before its first decision still counts the 101 published before it.
    let late = server.client().with_source_id(c.source_id());
    send(&late, 101, &f);
    let d = collect_from(&late, &[101], Duration::from_secs(60), Some(&server));
    assert_eq!(d[0].source_sequence(), Some(101));
    assert_eq!(late.missed_own_decisions(), 101);
    assert_eq!(late.missed_decisions(), 0, "the instance's numbers cannot tell it from joining late");
    drop((c, late));
    server.stop();
}

#[test]
fn a_client_notices_a_killed_server_within_a_second() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let mut server = Server::start(tmp.path(), "gone", "", &[], &[]);
    let f = frames(2);
    let c = server.client();
    send(&c, 0, &f);
    collect_from(&c, &[0], Duration::from_secs(60), Some(&server));
    kill(&mut server.child, libc::SIGKILL);
    let gone =
        |e: &dualpath_client::ClientError| matches!(e, dualpath_client::ClientError::ServerGone { .. });
    // Waiting for a decision ends with the server's absence, not the full timeout.
    let t0 = Instant::now();
    let e = c.decision_timeout(Duration::from_secs(30)).unwrap_err();
    assert!(gone(&e), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(2), "noticed after {:?}", t0.elapsed());
    // And so does sending: the frame would get no decision.
    let (w, h, rgb, ego, nav) = &f[0];
    let meta = FrameMeta::packed(1, PixelFormat::Rgb8, *w, *h).with_ego(*ego, *nav);
    std::thread::sleep(dualpath_client::LIVENESS_CHECK);
    let e = c.send(&meta, rgb).unwrap_err();
    assert!(gone(&e), "{e}");
}

#[test]
fn a_client_that_leaves_costs_the_stages_no_cpu() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "idle", "", &[], &[]);
    let f = frames(2);
    let c = server.client();
    send(&c, 0, &f);
    collect_from(&c, &[0], Duration::from_secs(60), Some(&server));
    // Its going leaves events on the instance's event services (a notifier dropped): they
    // must be read once, not wake a stage over and over.
    drop(c);
    std::thread::sleep(Duration::from_millis(500));
    let mut pids = stage_processes_of(&server.instance);
    assert_eq!(pids.len(), 5, "{pids:?}");
    pids.push(server.child.id());
    let before: Vec<u64> = pids.iter().map(|&p| cpu_ticks(p)).collect();
    std::thread::sleep(Duration::from_secs(2));
    for (&pid, b) in pids.iter().zip(before) {
        let used = cpu_ticks(pid) - b;
        // Clock ticks (1/100 s): heartbeats cost a few; a spinning wait costs about 200.
        assert!(used < 40, "pid {pid} used {used} ticks of CPU in 2 s with no client");
    }
    server.stop();
}

/// User plus system CPU time of `pid`, clock ticks (/proc/<pid>/stat fields 14 and 15).
fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The command name (field 2) may hold spaces; the fields after it do not.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

/// The pids of the stage processes (not the supervisor) serving `instance`.
fn stage_processes_of(instance: &str) -> Vec<u32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(cmdline) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let args: Vec<String> =
            cmdline.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let is_stage = args.first().is_some_and(|a| a.contains("dualpath-") && !a.ends_with("dualpath"));
        if is_stage && args.iter().any(|a| a == instance) {
            pids.push(pid);
        }
    }
    pids
}

/// The body of the client that dies (run as a child process of the test binary).
#[test]
fn client_that_dies_mid_stream_child() {
    let Ok(conn) = std::env::var("DUALPATH_TEST_DYING_CLIENT") else { return };
    let c = Client::from_connection_file(Path::new(&conn)).unwrap();
    let f = frames(2);
    for i in 0..3 {
        send(&c, i, &f);
        std::thread::sleep(Duration::from_millis(30));
    }
    // Gone without dropping anything: its node, ports and loaned memory stay behind.
    std::process::abort();
}

#[test]
fn a_client_that_dies_mid_stream_disturbs_no_one() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "dies", "", &[], &[]);
    let f = frames(2);
    let survivor = server.client();
    send(&survivor, 0, &f);
    let dying = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "client_that_dies_mid_stream_child", "--nocapture", "--test-threads", "1"])
        .env("DUALPATH_TEST_DYING_CLIENT", server.out.join("serve.json"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(!dying.success(), "the child client aborts");
    for i in 1..4 {
        send(&survivor, i, &f);
        std::thread::sleep(Duration::from_millis(100));
    }
    collect(&survivor, &[0, 1, 2, 3], Duration::from_secs(120));
    drop(survivor);
    let (summary, decisions) = server.stop();
    // The dead client's frames were answered too (to nobody): 4 + 3.
    assert_eq!(summary["frames"].as_u64(), Some(7));
    assert_eq!(decisions.len(), 7);
}

#[test]
fn a_stage_crash_and_a_hang_under_serve_still_answer_every_frame_once() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(
        tmp.path(),
        "crash",
        "",
        &["--fault", "encoder:crash@2", "--fault", "fast-decoder:hang@4"],
        &[],
    );
    let f = frames(3);
    let c = server.client();
    let mut got = Vec::new();
    // One frame at a time, so the crash hits frame 2 and later frames meet the restart.
    for i in 0..6 {
        send(&c, i, &f);
        got.extend(collect(&c, &[i], Duration::from_secs(120)));
    }
    assert_eq!(got[2].degraded(), Some("stage_down:encoder"), "{:?}", got[2].record);
    assert!(got[3..].iter().any(|d| d.degraded().is_none()), "frames after the restart are decided");
    // The hang is found on missed heartbeats, which can come after the last frame's answer
    // (a slow-path one does not wait for the fast decoder): wait for the restart to be counted.
    server.wait_for_summary(Duration::from_secs(30), |s| s["restarts"]["fast-decoder"].as_u64() >= Some(1));
    drop(c);
    let (summary, _) = server.stop();
    assert_eq!(summary["restarts"]["encoder"], 1);
    // The hung fast decoder was killed on its missed heartbeats and restarted.
    assert_eq!(summary["restarts"]["fast-decoder"], 1);
}

#[test]
fn frames_a_restarted_preprocess_never_saw_are_dropped_stale_not_bad_input() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start(tmp.path(), "overrun", "", &["--fault", "preprocess:crash@0"], &[]);
    let f = frames(3);
    let c = server.client();
    // All at once: the frames queued behind frame 0 were held by the preprocess process that
    // crashed on it; the restarted one subscribes after they were sent and never sees them.
    let ids: Vec<u64> = (0..6).collect();
    for &i in &ids {
        send(&c, i, &f);
    }
    let got = collect(&c, &ids, Duration::from_secs(120));
    assert_eq!(got.len(), ids.len(), "one answer per frame");
    for d in &got {
        assert_ne!(d.degraded(), Some("bad_input"), "a genuine frame became bad_input: {:?}", d.record);
    }
    assert!(
        got.iter().any(|d| d.degraded() == Some("dropped_stale")),
        "the frames the crash took are answered dropped_stale: {:?}",
        got.iter().map(|d| d.degraded()).collect::<Vec<_>>()
    );
    drop(c);
    let (summary, _) = server.stop();
    assert_eq!(summary["restarts"]["preprocess"], 1);
}

#[test]
fn systemd_hears_ready_and_the_watchdog() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let sock_path = tmp.path().join("notify.sock");
    let sock = std::os::unix::net::UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let server = Server::start(
        tmp.path(),
        "notify",
        "",
        &[],
        &[("NOTIFY_SOCKET", sock_path.to_str().unwrap()), ("WATCHDOG_USEC", "400000")],
    );
    let mut buf = [0u8; 512];
    let mut heard = Vec::new();
    let until = Instant::now() + Duration::from_secs(10);
    while Instant::now() < until && heard.iter().filter(|m: &&String| m.as_str() == "WATCHDOG=1").count() < 3
    {
        if let Ok(n) = sock.recv(&mut buf) {
            heard.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    }
    assert!(heard[0].starts_with("READY=1"), "{heard:?}");
    assert!(heard.iter().filter(|m| m.as_str() == "WATCHDOG=1").count() >= 3, "{heard:?}");
    // Only the supervisor talks to systemd: the stages do not inherit the socket.
    assert!(heard.iter().all(|m| m.starts_with("READY=1\nSTATUS=") || m == "WATCHDOG=1"), "{heard:?}");
    server.stop();
    let mut stopping = false;
    while let Ok(n) = sock.recv(&mut buf) {
        stopping |= &buf[..n] == b"STOPPING=1";
    }
    assert!(stopping, "STOPPING=1 on shutdown");
}

/// A stage process started the way its systemd unit starts it (deploy/units/).
fn start_stage(
    stage: &str,
    cfg: &Path,
    instance: &str,
    key: &Path,
    env: &[(&str, &str)],
    args: &[&str],
) -> Child {
    Command::new(bin_dir().join(format!("dualpath-{stage}")))
        .args(["--config"])
        .arg(cfg)
        .args(["--instance", instance, "--key-file"])
        .arg(key)
        .arg("--live")
        .args(args)
        .envs(env.iter().copied())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        // Beside the config: a failing test's stage says why.
        .stderr(std::fs::File::create(cfg.with_file_name(format!("{stage}.stderr"))).unwrap())
        .spawn()
        .unwrap()
}

fn kill(child: &mut Child, sig: i32) {
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, sig) };
    let _ = child.wait();
}

/// The one-unit-per-stage deployment without systemd: its config (`extra` added to the
/// test config, with external stages and a key file), the key, and a notification socket
/// standing in for systemd's, as a `Type=notify` unit with `WatchdogSec=` sees it.
struct Units {
    tmp: tempfile::TempDir,
    key: PathBuf,
    cfg: PathBuf,
    name: String,
    sock: std::os::unix::net::UnixDatagram,
    sock_path: PathBuf,
}

impl Units {
    fn new(tag: &str, extra: &str) -> Units {
        let tmp = tempfile::tempdir().unwrap();
        let key = tmp.path().join("run.key");
        dualpath_tensorbus::RunKey::create_file(&key).unwrap();
        // The [supervisor] table is written once: put the two keys into it.
        let name = instance(tag);
        let cfg = write_config(tmp.path(), &name, extra);
        let text = std::fs::read_to_string(&cfg).unwrap().replace(
            "[supervisor]\n",
            &format!("[supervisor]\nstages = \"external\"\nkey_file = \"{}\"\n", key.display()),
        );
        std::fs::write(&cfg, text).unwrap();
        let sock_path = tmp.path().join("notify.sock");
        let sock = std::os::unix::net::UnixDatagram::bind(&sock_path).unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
        Units { tmp, key, cfg, name, sock, sock_path }
    }

    /// The environment of the stage whose watchdog the test watches.
    fn watchdog_env(&self) -> [(&str, &str); 2] {
        [("NOTIFY_SOCKET", self.sock_path.to_str().unwrap()), ("WATCHDOG_USEC", "300000")]
    }

    fn start(&self, stage: &str, env: &[(&str, &str)], args: &[&str]) -> Child {
        start_stage(stage, &self.cfg, &self.name, &self.key, env, args)
    }

    /// `dualpath serve` with the same config (it starts nothing), once its ready line is out.
    fn serve(&self, out: &Path) -> Server {
        Server::start_with(&self.cfg, out, self.name.clone(), &[], &[])
    }

    /// What reached the notification socket within `for_`, appended to `beats`.
    fn listen(&self, beats: &mut Vec<(Instant, String)>, for_: Duration) {
        let until = Instant::now() + for_;
        let mut buf = [0u8; 256];
        while Instant::now() < until {
            if let Ok(n) = self.sock.recv(&mut buf) {
                beats.push((Instant::now(), String::from_utf8_lossy(&buf[..n]).into_owned()));
            }
        }
    }

    /// Sends frames from `first` until one is decided undegraded (a restarted stage is back);
    /// returns the next frame id.
    fn until_recovered(&self, c: &Client, f: &[(u32, u32, Vec<u8>, Ego, Nav)], first: u64) -> u64 {
        let until = Instant::now() + Duration::from_secs(60);
        let mut id = first;
        loop {
            send(c, id, f);
            let d = collect(c, &[id], Duration::from_secs(60));
            if d[0].degraded().is_none() {
                return id + 1;
            }
            assert!(Instant::now() < until, "frames after the restart are never decided: {:?}", d[0].record);
            id += 1;
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

#[test]
fn stages_started_by_a_service_manager_are_watched_and_a_hung_one_stops_feeding_its_watchdog() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let units = Units::new("units", "");
    // The encoder runs as a `Type=notify` unit with `WatchdogSec=`, and hangs at frame 1.
    let mut stages: Vec<(&str, Child)> = ["preprocess", "arbiter", "fast-decoder", "slow-decoder"]
        .into_iter()
        .map(|s| (s, units.start(s, &[], &[])))
        .collect();
    let mut encoder = units.start("encoder", &units.watchdog_env(), &["--fault", "encoder:hang@1"]);
    let out = units.tmp.path().join("out-units");
    let mut serve = units.serve(&out);
    let c = serve.client();
    let f = frames(2);
    let mut beats = Vec::new();
    let listen = |beats: &mut Vec<(Instant, String)>, for_: Duration| units.listen(beats, for_);
    send(&c, 0, &f);
    let first = collect(&c, &[0], Duration::from_secs(60));
    assert_eq!(first[0].degraded(), None, "{:?}", first[0].record);
    listen(&mut beats, Duration::from_millis(600));
    assert!(beats.iter().any(|(_, m)| m == "READY=1"), "{beats:?}");
    let fed = beats.iter().filter(|(_, m)| m == "WATCHDOG=1").count();
    assert!(fed >= 2, "a working stage feeds its watchdog: {beats:?}");

    // Frame 1 hangs the encoder: no more heartbeats, so no more WATCHDOG=1 (systemd would
    // kill it after WatchdogSec), and the supervisor decides the frame without it.
    send(&c, 1, &f);
    let hung = collect(&c, &[1], Duration::from_secs(60));
    assert_eq!(hung[0].degraded(), Some("stage_down:encoder"), "{:?}", hung[0].record);
    let before = beats.len();
    listen(&mut beats, Duration::from_millis(900));
    assert!(
        beats[before..].iter().all(|(_, m)| m != "WATCHDOG=1"),
        "a hung stage must stop feeding its watchdog: {:?}",
        &beats[before..]
    );
    // What systemd does then: kill it and start it again.
    kill(&mut encoder, libc::SIGKILL);
    let mut encoder = units.start("encoder", &[], &[]);
    let next = units.until_recovered(&c, &f, 2);
    drop(c);
    kill(&mut serve.child, libc::SIGTERM);
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"].as_u64(), Some(next));
    // The supervisor left its stages running (they are the units'): stop them as systemd would.
    assert!(encoder.try_wait().unwrap().is_none(), "an external stage outlives the supervisor");
    kill(&mut encoder, libc::SIGTERM);
    for (_, s) in &mut stages {
        kill(s, libc::SIGTERM);
    }
    assert_no_files_left(&units.name);
}

/// A supervisor restarted over stages a service manager runs binds them to its new run: they
/// follow its announcement and serve it with the models they loaded, and nothing signed in
/// the earlier run is taken in the new one (frame ids restart at 0 in each). The binding
/// itself is `bus.rs` `a_message_signed_in_one_supervisor_run_is_refused_in_the_next`.
#[test]
fn stages_started_by_a_service_manager_follow_a_restarted_supervisor_to_its_new_run() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let units = Units::new("rerun", "");
    let mut stages: Vec<Child> = ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder"]
        .into_iter()
        .map(|s| units.start(s, &[], &[]))
        .collect();
    let f = frames(2);
    for run in 1..=2 {
        let out = units.tmp.path().join(format!("out-run{run}"));
        let mut serve = units.serve(&out);
        let c = serve.client();
        for id in 0..2 {
            send(&c, id, &f);
        }
        let d = collect(&c, &[0, 1], Duration::from_secs(60));
        assert!(
            d.iter().all(|d| d.degraded().is_none()),
            "run {run}: {:?}",
            d.iter().map(|d| &d.record).collect::<Vec<_>>()
        );
        drop(c);
        kill(&mut serve.child, libc::SIGTERM);
        let summary: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
        assert_eq!(summary["transport"]["rejected_messages"], 0, "run {run}: {summary}");
    }
    for s in &mut stages {
        assert!(s.try_wait().unwrap().is_none(), "a stage outlives both supervisor runs");
        kill(s, libc::SIGTERM);
    }
    assert_no_files_left(&units.name);
}

/// The names of a process's threads.
fn thread_names(pid: u32) -> Vec<String> {
    std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("comm")).ok())
        .map(|n| n.trim().to_string())
        .collect()
}

/// A stage started by a service manager has no supervisor to give it `compute.threads`: it
/// applies its config itself, over a thread count its unit's environment sets. The encoder's
/// candle pool shows it: with 1 thread it has no worker (`candle-bp-*`), with 2 it has one.
#[test]
fn stages_started_by_a_service_manager_take_their_thread_count_from_the_config() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    for (threads, unit_env, workers) in [(1, "2", false), (2, "1", true)] {
        let units = Units::new(&format!("threads{threads}"), &format!("[compute]\nthreads = {threads}\n"));
        let env = [("RAYON_NUM_THREADS", unit_env)];
        let mut stages: Vec<Child> = ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder"]
            .into_iter()
            .map(|s| units.start(s, &env, &[]))
            .collect();
        let out = units.tmp.path().join("out-threads");
        let mut serve = units.serve(&out);
        let c = serve.client();
        send(&c, 0, &frames(1));
        let d = collect(&c, &[0], Duration::from_secs(60));
        assert_eq!(d[0].degraded(), None, "{:?}", d[0].record);
        let names = thread_names(stages[1].id());
        let pool = names.iter().any(|n| n.starts_with("candle-bp-"));
        assert_eq!(
            pool, workers,
            "threads = {threads}, RAYON_NUM_THREADS={unit_env}: encoder threads {names:?}"
        );
        drop(c);
        kill(&mut serve.child, libc::SIGTERM);
        for s in &mut stages {
            kill(s, libc::SIGTERM);
        }
        assert_no_files_left(&units.name);
    }
}

/// The shared decoder as a unit (`dualpath-stage@decoder`, deploy/units/dualpath-shared.target):
/// one process, one unit to systemd for both roles. It is ready once both roles are, and a
/// hang of either role stops its watchdog even though the other role still beats.
#[test]
fn the_shared_decoder_as_a_unit_is_ready_with_both_roles_and_one_hung_role_starves_its_watchdog() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let units = Units::new("shared-units", "\n[decoder]\nlayout = \"shared\"\n");
    // A separate decoder binary under this config, and the shared one under a separate-layout
    // config, each refuse to start, naming the layout.
    let wrong = Command::new(bin_dir().join("dualpath-fast-decoder"))
        .args(["--config"])
        .arg(&units.cfg)
        .args(["--instance", &units.name, "--key-file"])
        .arg(&units.key)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(!wrong.status.success() && err.contains("decoder.layout = \"shared\""), "{err}");
    let other = units.tmp.path().join("separate");
    std::fs::create_dir(&other).unwrap();
    let separate = write_config(&other, &units.name, "");
    let wrong = Command::new(bin_dir().join("dualpath-decoder"))
        .args(["--config"])
        .arg(&separate)
        .args(["--instance", &units.name, "--key-file"])
        .arg(&units.key)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(!wrong.status.success() && err.contains("decoder.layout is \"separate\""), "{err}");
    let mut stages: Vec<(&str, Child)> =
        ["preprocess", "encoder", "arbiter"].into_iter().map(|s| (s, units.start(s, &[], &[]))).collect();
    let mut decoder = units.start("decoder", &units.watchdog_env(), &["--fault", "fast-decoder:hang@1"]);
    let out = units.tmp.path().join("out-shared-units");
    let mut serve = units.serve(&out);
    let c = serve.client();
    let f = frames(2);
    let mut beats = Vec::new();
    send(&c, 0, &f);
    let first = collect(&c, &[0], Duration::from_secs(60));
    assert_eq!(first[0].degraded(), None, "{:?}", first[0].record);
    units.listen(&mut beats, Duration::from_millis(600));
    assert_eq!(
        beats.iter().filter(|(_, m)| m == "READY=1").count(),
        1,
        "one READY=1 for both roles: {beats:?}"
    );
    assert!(beats.iter().filter(|(_, m)| m == "WATCHDOG=1").count() >= 2, "{beats:?}");

    // Frame 1 hangs the fast role; the slow role goes on beating, yet the watchdog starves.
    send(&c, 1, &f);
    let hung = collect(&c, &[1], Duration::from_secs(60));
    assert_eq!(hung.len(), 1, "frame 1 is decided once");
    let before = beats.len();
    units.listen(&mut beats, Duration::from_millis(900));
    assert!(
        beats[before..].iter().all(|(_, m)| m != "WATCHDOG=1"),
        "one hung role must stop the shared process's watchdog: {:?}",
        &beats[before..]
    );
    kill(&mut decoder, libc::SIGKILL);
    let mut decoder = units.start("decoder", &[], &[]);
    units.until_recovered(&c, &f, 2);
    drop(c);
    kill(&mut serve.child, libc::SIGTERM);
    kill(&mut decoder, libc::SIGTERM);
    for (_, s) in &mut stages {
        kill(s, libc::SIGTERM);
    }
    assert_no_files_left(&units.name);
}
