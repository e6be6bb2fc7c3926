//! Replays a scenes folder into a serving pipeline at a fixed rate, as a camera driver would,
//! and measures what comes back:
//!
//!     cargo run --release -p dualpath-client --example replay -- \
//!         --connection out/serve/serve.json --scenes examples/replay --hz 10 --seconds 300
//!
//! Every image is decoded before the clock starts (decoding is not the camera's job), then
//! frame `i` is captured (stamped) at `start + i / hz` and sent; the folder is looped as long
//! as `--seconds` (or `--frames`) asks. At the end it prints a JSON summary: frames sent,
//! decisions received, ids missing or answered twice, capture-to-decision p50/p99/max and the
//! count of each `degraded` reason. Exit 1 when a frame got no decision or two.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Parser;
use dualpath_client::{monotonic_ns, Client, Command, Ego, FrameMeta, PixelFormat};

/// Replay a scenes folder into `dualpath serve` at a fixed rate.
#[derive(Debug, Parser)]
struct Args {
    /// The server's connection file (`<out>/serve.json`).
    #[arg(long)]
    connection: PathBuf,
    /// Replay folder (`scenes.jsonl` + images).
    #[arg(long)]
    scenes: PathBuf,
    /// Frames per second.
    #[arg(long, default_value_t = 10.0)]
    hz: f64,
    /// How long to send, seconds (the folder is looped).
    #[arg(long)]
    seconds: Option<f64>,
    /// How many frames to send (default: the folder once, unless --seconds).
    #[arg(long)]
    frames: Option<usize>,
    /// How long to wait for the last decisions, seconds.
    #[arg(long, default_value_t = 30.0)]
    drain_s: f64,
    /// Print one line per decision.
    #[arg(long)]
    verbose: bool,
    /// Write the summary JSON here too.
    #[arg(long)]
    out: Option<PathBuf>,
}

struct Scene {
    ego: Ego,
    command: Command,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
}

fn load(dir: &std::path::Path) -> Result<Vec<Scene>, String> {
    let path = dir.join("scenes.jsonl");
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let at = || format!("{} line {}", path.display(), i + 1);
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| format!("{}: {e}", at()))?;
        let image = v["image"].as_str().ok_or_else(|| format!("{}: no `image`", at()))?;
        let img = image::open(dir.join(image)).map_err(|e| format!("{}: {image}: {e}", at()))?.to_rgb8();
        let num = |k: &str| v["ego"][k].as_f64().ok_or_else(|| format!("{}: no `ego.{k}`", at()));
        let command = v["command"].as_str().and_then(Command::from_name).unwrap_or(Command::Unknown);
        out.push(Scene {
            ego: Ego {
                speed_mps: num("speed_mps")?,
                accel_mps2: num("accel_mps2")?,
                yaw_rate_rps: num("yaw_rate_rps")?,
            },
            command,
            width: img.width(),
            height: img.height(),
            rgb: img.into_raw(),
        });
    }
    if out.is_empty() {
        return Err(format!("{}: no frames", path.display()));
    }
    Ok(out)
}

/// What came back so far.
#[derive(Default)]
struct Tally {
    verbose: bool,
    got: HashMap<u64, usize>,
    /// Capture to decision of the frames the pipeline worked on (not the dropped ones).
    latencies: Vec<f64>,
    degraded: BTreeMap<String, usize>,
}

impl Tally {
    fn add(&mut self, d: dualpath_client::Decision) {
        *self.got.entry(d.frame_id).or_default() += 1;
        let reason = d.degraded().unwrap_or("none").to_string();
        if self.verbose {
            println!("frame {:>6}  {:?}  {reason}  {:.1} ms", d.frame_id, d.action(), d.latency_ms());
        }
        if reason != "dropped_stale" {
            self.latencies.push(d.latency_ms());
        }
        *self.degraded.entry(reason).or_default() += 1;
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() as f64 - 1.0) * q).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    if !(args.hz > 0.0 && args.hz <= 1000.0) {
        return Err(format!("--hz {} is outside (0, 1000]", args.hz).into());
    }
    let scenes = load(&args.scenes)?;
    let total = match (args.frames, args.seconds) {
        (Some(n), _) => n,
        (None, Some(s)) => (s * args.hz).round() as usize,
        (None, None) => scenes.len(),
    };
    let client = Client::from_connection_file(&args.connection)?;
    let period = Duration::from_secs_f64(1.0 / args.hz);
    let mut t = Tally { verbose: args.verbose, ..Tally::default() };
    let start = Instant::now();
    for i in 0..total {
        let due = start + period.mul_f64(i as f64);
        // Between frames: take decisions until the next capture is due.
        loop {
            let left = due.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            if let Some(d) = client.decision_timeout(left)? {
                t.add(d);
            }
        }
        let s = &scenes[i % scenes.len()];
        let meta = FrameMeta::packed(i as u64, PixelFormat::Rgb8, s.width, s.height)
            .with_ego(s.ego, s.command)
            .captured_at(monotonic_ns());
        client.send(&meta, &s.rgb)?;
    }
    let sent_s = start.elapsed().as_secs_f64();
    let until = Instant::now() + Duration::from_secs_f64(args.drain_s);
    while t.got.len() < total {
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        if let Some(d) = client.decision_timeout(left)? {
            t.add(d);
        }
    }
    let Tally { got, mut latencies, degraded, .. } = t;
    latencies.sort_by(f64::total_cmp);
    let missing: Vec<u64> = (0..total as u64).filter(|i| !got.contains_key(i)).collect();
    let twice: Vec<u64> = got.iter().filter(|(_, &n)| n > 1).map(|(&i, _)| i).collect();
    let summary = serde_json::json!({
        "frames_sent": total,
        "hz": args.hz,
        "send_s": sent_s,
        "decisions": got.values().sum::<usize>(),
        "missing": missing.len(),
        "missing_ids": missing.iter().take(20).collect::<Vec<_>>(),
        "answered_twice": twice.len(),
        // Decisions the server published that this client never read (sequence gaps).
        "missed_decisions": client.missed_decisions(),
        // This client's own decisions it never read, from its first (head losses too); the
        // rest of `missing` the server never read (its `frames_lost_before_read`).
        "missed_own_decisions": client.missed_own_decisions(),
        "missing_not_published": (missing.len() as u64).saturating_sub(client.missed_own_decisions()),
        "degraded": degraded,
        "capture_to_decision_ms": {
            "decided_frames": latencies.len(),
            "p50": percentile(&latencies, 0.5),
            "p99": percentile(&latencies, 0.99),
            "max": latencies.last().copied().unwrap_or(f64::NAN),
        },
    });
    let text = serde_json::to_string_pretty(&summary)?;
    println!("{text}");
    if let Some(out) = &args.out {
        std::fs::write(out, &text)?;
    }
    if !missing.is_empty() || !twice.is_empty() {
        std::process::exit(1);
    }
    Ok(())
}
