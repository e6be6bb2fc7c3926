//! The Chrome trace: stored events and the streaming JSON writer.
//!
//! Format: the JSON object form of the Trace Event Format, `{"traceEvents": [...], "displayTimeUnit":
//! "ms"}`, which chrome://tracing and Perfetto (ui.perfetto.dev) open. Events:
//!
//! - `process_name` / `thread_name` metadata (`"ph": "M"`) first: pid [`FRAMES_PID`] is the
//!   `frames` track; every pid given to `name_process` gets its name; every (pid, stage) pair that
//!   recorded a span gets a thread named after the stage.
//! - stage spans as complete events (`"ph": "X"`, `cat` `"stage"`, `name` the stage, `tid` the
//!   stage's [`stage_tid`], `args` `{frame_id, frame}`);
//! - frames as complete events on pid [`FRAMES_PID`] (`cat` `"frame"`, `name` the scene id). Frames
//!   in flight together overlap, and a trace viewer needs the slices of one thread to nest, so
//!   overlapping frames go to further lanes (`tid` 1, 2, ...: the first lane free at the frame's start);
//! - instant events (`"ph": "i"`, `"s": "p"`, process-wide, `cat` `"event"`).
//!
//! `ts` and `dur` are microseconds (floats, so ns precision is kept) from the earliest timestamp
//! recorded; events after the metadata are sorted by `ts`.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{self, BufWriter, Write};

use serde::Serialize;
use serde_json::Value;

use crate::summary::{stage_rank, STAGE_ORDER};

/// The pid of the trace's `frames` process (end-to-end frame latency); no OS process has pid 0.
pub const FRAMES_PID: u32 = 0;

/// The trace thread id of a known stage: its position in [`STAGE_ORDER`] + 1 (`preprocess` is 1).
///
/// Other stages get ids after these, in the order they first record a span; `None` here.
pub fn stage_tid(stage: &str) -> Option<u32> {
    stage_rank(stage).map(|r| r as u32 + 1)
}

/// One stored trace event (only when the profiler keeps a trace).
#[derive(Debug, Clone)]
enum Event {
    Span { tid: u32, pid: u32, frame_id: u64, frame: String, start_ns: u64, end_ns: u64 },
    Frame { frame_id: u64, frame: String, start_ns: u64, end_ns: u64 },
    Instant { name: String, pid: u32, ts_ns: u64, args: Value },
}

impl Event {
    fn ts_ns(&self) -> u64 {
        match self {
            Event::Span { start_ns, .. } | Event::Frame { start_ns, .. } => *start_ns,
            Event::Instant { ts_ns, .. } => *ts_ns,
        }
    }
}

/// The trace's state: names (always kept, they are few) and events (only with `keep`).
#[derive(Debug, Clone)]
pub(crate) struct Trace {
    keep: bool,
    /// Stage name -> tid.
    tids: BTreeMap<String, u32>,
    /// tid -> stage name.
    stage_names: BTreeMap<u32, String>,
    /// Next tid for a stage not in [`STAGE_ORDER`].
    next_tid: u32,
    /// (pid, tid) pairs that recorded a span: each gets a `thread_name`.
    threads: BTreeSet<(u32, u32)>,
    /// pid -> process name.
    processes: BTreeMap<u32, String>,
    events: Vec<Event>,
}

impl Trace {
    pub(crate) fn new(keep: bool) -> Trace {
        Trace {
            keep,
            tids: BTreeMap::new(),
            stage_names: BTreeMap::new(),
            next_tid: STAGE_ORDER.len() as u32 + 1,
            threads: BTreeSet::new(),
            processes: BTreeMap::new(),
            events: Vec::new(),
        }
    }

    pub(crate) fn keeps_events(&self) -> bool {
        self.keep
    }

    fn tid(&mut self, stage: &str) -> u32 {
        if let Some(tid) = self.tids.get(stage) {
            return *tid;
        }
        let tid = stage_tid(stage).unwrap_or_else(|| {
            self.next_tid += 1;
            self.next_tid - 1
        });
        self.tids.insert(stage.to_string(), tid);
        self.stage_names.insert(tid, stage.to_string());
        tid
    }

    pub(crate) fn span(
        &mut self,
        stage: &str,
        pid: u32,
        frame_id: u64,
        frame: String,
        start_ns: u64,
        end_ns: u64,
    ) {
        let tid = self.tid(stage);
        self.threads.insert((pid, tid));
        if self.keep {
            self.events.push(Event::Span { tid, pid, frame_id, frame, start_ns, end_ns });
        }
    }

    pub(crate) fn frame(&mut self, frame_id: u64, frame: &str, start_ns: u64, end_ns: u64) {
        if self.keep {
            self.events.push(Event::Frame { frame_id, frame: frame.to_string(), start_ns, end_ns });
        }
    }

    pub(crate) fn name_process(&mut self, pid: u32, name: &str) {
        if pid == FRAMES_PID {
            tracing::warn!(name, "pid 0 is the trace's frames track; process name ignored");
            return;
        }
        self.processes.insert(pid, name.to_string());
    }

    pub(crate) fn instant(&mut self, name: &str, pid: u32, ts_ns: u64, args: Value) {
        if !self.keep {
            return;
        }
        // The format wants an object: null becomes {}, any other non-object {"value": ..}.
        let args = match args {
            Value::Object(_) => args,
            Value::Null => Value::Object(serde_json::Map::new()),
            other => serde_json::json!({ "value": other }),
        };
        self.events.push(Event::Instant { name: name.to_string(), pid, ts_ns, args });
    }

    /// Streams the trace as JSON into `out` (buffered here; `out` need not be).
    pub(crate) fn write(&self, out: impl Write) -> io::Result<()> {
        let mut order: Vec<usize> = (0..self.events.len()).collect();
        order.sort_by_key(|&i| self.events[i].ts_ns());
        let origin = self.events.iter().map(Event::ts_ns).min().unwrap_or(0);
        let us = |ns: u64| ns.saturating_sub(origin) as f64 / 1_000.0;

        // Frame lanes, in start order: the first lane whose last frame has ended.
        let mut lane_of = vec![0u32; self.events.len()];
        let mut lane_end: Vec<u64> = Vec::new();
        for &i in &order {
            if let Event::Frame { start_ns, end_ns, .. } = &self.events[i] {
                let end = (*end_ns).max(*start_ns);
                let lane = match lane_end.iter().position(|&e| e <= *start_ns) {
                    Some(lane) => lane,
                    None => {
                        lane_end.push(0);
                        lane_end.len() - 1
                    }
                };
                lane_end[lane] = end;
                lane_of[i] = lane as u32;
            }
        }

        let mut w = EventWriter::new(BufWriter::new(out))?;
        w.metadata("process_name", FRAMES_PID, 0, "frames")?;
        for lane in 0..lane_end.len().max(1) {
            let name = if lane == 0 { "frames".to_string() } else { format!("frames #{lane}") };
            w.metadata("thread_name", FRAMES_PID, lane as u32, &name)?;
        }
        for (pid, name) in &self.processes {
            w.metadata("process_name", *pid, 0, name)?;
        }
        for (pid, tid) in &self.threads {
            w.metadata("thread_name", *pid, *tid, &self.stage_names[tid])?;
        }

        for &i in &order {
            let ev = match &self.events[i] {
                Event::Span { tid, pid, frame_id, frame, start_ns, end_ns } => Json {
                    name: &self.stage_names[tid],
                    ph: "X",
                    cat: Some("stage"),
                    ts: Some(us(*start_ns)),
                    dur: Some(end_ns.saturating_sub(*start_ns) as f64 / 1_000.0),
                    s: None,
                    pid: *pid,
                    tid: *tid,
                    args: Args::Frame { frame_id: *frame_id, frame },
                },
                Event::Frame { frame_id, frame, start_ns, end_ns } => Json {
                    name: frame,
                    ph: "X",
                    cat: Some("frame"),
                    ts: Some(us(*start_ns)),
                    dur: Some(end_ns.saturating_sub(*start_ns) as f64 / 1_000.0),
                    s: None,
                    pid: FRAMES_PID,
                    tid: lane_of[i],
                    args: Args::Frame { frame_id: *frame_id, frame },
                },
                Event::Instant { name, pid, ts_ns, args } => Json {
                    name,
                    ph: "i",
                    cat: Some("event"),
                    ts: Some(us(*ts_ns)),
                    dur: None,
                    s: Some("p"),
                    pid: *pid,
                    tid: 0,
                    args: Args::Json(args),
                },
            };
            w.event(&ev)?;
        }
        w.finish()
    }
}

/// One event as it is written.
#[derive(Serialize)]
struct Json<'a> {
    name: &'a str,
    ph: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    cat: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    ts: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    dur: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    s: Option<&'static str>,
    pid: u32,
    tid: u32,
    args: Args<'a>,
}

#[derive(Serialize)]
#[serde(untagged)]
enum Args<'a> {
    Frame { frame_id: u64, frame: &'a str },
    Name { name: &'a str },
    Json(&'a Value),
}

/// Writes the enclosing object and the comma-separated event array, one event a line.
struct EventWriter<W: Write> {
    out: W,
    first: bool,
}

impl<W: Write> EventWriter<W> {
    fn new(mut out: W) -> io::Result<Self> {
        out.write_all(b"{\"traceEvents\": [\n")?;
        Ok(EventWriter { out, first: true })
    }

    fn event(&mut self, ev: &Json<'_>) -> io::Result<()> {
        if !self.first {
            self.out.write_all(b",\n")?;
        }
        self.first = false;
        serde_json::to_writer(&mut self.out, ev)?;
        Ok(())
    }

    fn metadata(&mut self, kind: &'static str, pid: u32, tid: u32, name: &str) -> io::Result<()> {
        let ev = Json {
            name: kind,
            ph: "M",
            cat: None,
            ts: None,
            dur: None,
            s: None,
            pid,
            tid,
            args: Args::Name { name },
        };
        self.event(&ev)
    }

    fn finish(mut self) -> io::Result<()> {
        self.out.write_all(b"\n],\n\"displayTimeUnit\": \"ms\"}\n")?;
        self.out.flush()
    }
}
