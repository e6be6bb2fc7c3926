//! The dualpath run profile: how long each stage, each IPC hop and each frame took.
//!
//! The supervisor owns one [`Profiler`] and feeds it what it learns from the stages: a [`Span`] per
//! unit of work of a stage on a frame, the publish-to-receive time of each hop, the end-to-end time
//! of each frame, process names (a restarted stage gets a new pid) and instant events (restarts,
//! injected faults). At the end of a run it produces
//!
//! - a [`ProfileSummary`]: per-stage, per-hop and end-to-end [`LatencyStats`] (count, mean, p50, p95,
//!   p99, max, in ms) from HDR histograms, plus named counters such as the routing mix; serialisable
//!   (the JSON written next to the decisions) and printable ([`ProfileSummary::render_table`]);
//! - a Chrome trace ([`Profiler::write_chrome_trace`]) that opens in Perfetto or chrome://tracing
//!   (format in the [`trace`] module).
//!
//! The crate knows nothing of models, gates or the transport: timestamps are nanoseconds on any clock
//! the caller uses for all of them (CLOCK_MONOTONIC is shared by every process of a host, so the
//! stages' own timestamps can be mixed with the supervisor's). It does no I/O but the explicit
//! `write_*` functions, and it is single-threaded: the owner is `&mut`, the type is [`Send`].
//!
//! ```
//! use dualpath_profile::{Profiler, Span};
//!
//! let mut profiler = Profiler::new(true);
//! profiler.name_process(4242, "encoder");
//! let ms = 1_000_000; // timestamps are ns
//! for frame_id in 0..10u64 {
//!     let t0 = frame_id * 100 * ms;
//!     let frame = format!("f{frame_id:06}");
//!     profiler.record_span(Span {
//!         stage: "encoder".into(),
//!         frame_id,
//!         frame: frame.clone(),
//!         start_ns: t0,
//!         end_ns: t0 + 40 * ms,
//!         pid: 4242,
//!     });
//!     profiler.record_hop("encoder->arbiter", 50_000);
//!     profiler.record_frame(frame_id, &frame, t0, t0 + 60 * ms);
//!     profiler.add_count("route:fast", 1);
//! }
//! profiler.instant("restart encoder", 4242, 350 * ms, serde_json::json!({"attempt": 1}));
//!
//! let summary = profiler.summary();
//! assert_eq!(summary.stages["encoder"].count, 10);
//! assert_eq!(summary.stages["encoder"].max_ms, 40.0);
//! assert_eq!(summary.hops["encoder->arbiter"].p50_ms, 0.05);
//! assert_eq!(summary.end_to_end.mean_ms, 60.0);
//! assert!(summary.render_table().contains("encoder->arbiter"));
//!
//! // write_chrome_trace(path) does the same into a file.
//! let mut trace = Vec::new();
//! profiler.write_chrome_trace_to(&mut trace)?;
//! let trace: serde_json::Value = serde_json::from_slice(&trace)?;
//! assert_eq!(trace["displayTimeUnit"], "ms");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::collections::BTreeMap;
use std::io::{self, Write};
use std::path::Path;

pub mod stats;
pub mod summary;
pub mod trace;

pub use stats::LatencyStats;
pub use summary::{ProfileSummary, STAGE_ORDER};
pub use trace::FRAMES_PID;

use stats::Recorder;
use trace::Trace;

/// One unit of work of a stage on a frame (a tracing span's worth).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Span {
    /// The stage, e.g. `"encoder"` (see [`STAGE_ORDER`] for the names reports put first).
    pub stage: String,
    /// The frame's sequence number in the run.
    pub frame_id: u64,
    /// The frame's scene id (`"f000123"`), for the trace's args.
    pub frame: String,
    /// Start, ns. An `end_ns` before `start_ns` counts as a zero-length span.
    pub start_ns: u64,
    /// End, ns.
    pub end_ns: u64,
    /// The OS pid of the stage process that did the work (the trace's process).
    pub pid: u32,
}

/// The run's profile: latency histograms and, optionally, the events of a Chrome trace.
///
/// Single-threaded: one owner (the supervisor) records everything. Memory is bounded by the number of
/// distinct stage, hop and counter names unless the trace is kept, in which case every span, frame
/// and instant event is stored until the trace is written.
#[derive(Debug, Clone)]
pub struct Profiler {
    stages: BTreeMap<String, Recorder>,
    hops: BTreeMap<String, Recorder>,
    end_to_end: Recorder,
    counts: BTreeMap<String, u64>,
    trace: Trace,
}

impl Profiler {
    /// A new, empty profile. With `keep_trace == false` only the histograms, counters and names are
    /// kept (no per-span storage): the Chrome trace then holds metadata events only.
    pub fn new(keep_trace: bool) -> Profiler {
        Profiler {
            stages: BTreeMap::new(),
            hops: BTreeMap::new(),
            end_to_end: Recorder::new(),
            counts: BTreeMap::new(),
            trace: Trace::new(keep_trace),
        }
    }

    /// Whether spans, frames and instants are stored for the Chrome trace.
    pub fn keeps_trace(&self) -> bool {
        self.trace.keeps_events()
    }

    /// Records a stage's span: its duration goes into the stage's histogram and, with a kept trace,
    /// the span becomes a trace event.
    pub fn record_span(&mut self, span: Span) {
        let Span { stage, frame_id, frame, start_ns, end_ns, pid } = span;
        let ns = end_ns.saturating_sub(start_ns);
        match self.stages.get_mut(&stage) {
            Some(r) => r.record(ns),
            None => {
                let mut r = Recorder::new();
                r.record(ns);
                self.stages.insert(stage.clone(), r);
            }
        }
        self.trace.span(&stage, pid, frame_id, frame, start_ns, end_ns);
    }

    /// Records one IPC hop's time, e.g. `"encoder->arbiter"` publish-to-receive, in ns.
    ///
    /// Name hops `"<from>-><to>"` with stage names: the table orders them by those stages.
    pub fn record_hop(&mut self, hop: &str, ns: u64) {
        match self.hops.get_mut(hop) {
            Some(r) => r.record(ns),
            None => {
                let mut r = Recorder::new();
                r.record(ns);
                self.hops.insert(hop.to_string(), r);
            }
        }
    }

    /// Records a frame's end-to-end time (into the end-to-end histogram and, with a kept trace, a
    /// slice on the trace's `frames` track named after the scene id `frame`).
    pub fn record_frame(&mut self, frame_id: u64, frame: &str, start_ns: u64, end_ns: u64) {
        self.end_to_end.record(end_ns.saturating_sub(start_ns));
        self.trace.frame(frame_id, frame, start_ns, end_ns);
    }

    /// Names a process in the trace (`process_name` metadata); naming a pid again renames it.
    ///
    /// A restarted stage has a new pid: name that too. pid [`FRAMES_PID`] (0) is the trace's
    /// `frames` track and cannot be renamed (logged and ignored).
    pub fn name_process(&mut self, pid: u32, name: &str) {
        self.trace.name_process(pid, name);
    }

    /// Adds a process-wide instant event to a kept trace (e.g. `"restart encoder"`, `"fault crash"`);
    /// ignored when the trace is not kept.
    ///
    /// `args` should be a JSON object; `null` is written as `{}` and any other value as
    /// `{"value": args}`.
    pub fn instant(&mut self, name: &str, pid: u32, ts_ns: u64, args: serde_json::Value) {
        self.trace.instant(name, pid, ts_ns, args);
    }

    /// Adds `n` to the counter `key` (e.g. the routing mix: `"route:fast"`, `"route:slow"`). Counters
    /// are reported in [`ProfileSummary::counts`].
    pub fn add_count(&mut self, key: &str, n: u64) {
        match self.counts.get_mut(key) {
            Some(c) => *c += n,
            None => {
                self.counts.insert(key.to_string(), n);
            }
        }
    }

    /// The statistics recorded so far.
    pub fn summary(&self) -> ProfileSummary {
        ProfileSummary {
            stages: self.stages.iter().map(|(k, r)| (k.clone(), r.stats())).collect(),
            hops: self.hops.iter().map(|(k, r)| (k.clone(), r.stats())).collect(),
            end_to_end: self.end_to_end.stats(),
            counts: self.counts.clone(),
        }
    }

    /// Writes the Chrome trace to `path` (created or truncated), streamed through a buffer.
    pub fn write_chrome_trace(&self, path: &Path) -> io::Result<()> {
        self.write_chrome_trace_to(std::fs::File::create(path)?)
    }

    /// Writes the Chrome trace into `out` (buffered here, so `out` need not be). The format is
    /// described in the [`trace`] module.
    pub fn write_chrome_trace_to(&self, out: impl Write) -> io::Result<()> {
        self.trace.write(out)
    }
}

/// The README's example, compiled and run as a doctest.
#[cfg(doctest)]
#[doc = include_str!("../README.md")]
pub struct ReadmeDoctests;

#[cfg(test)]
mod tests;
