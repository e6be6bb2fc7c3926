//! The run's outputs: `decisions.jsonl` (appended and flushed per decision, so a killed run
//! keeps what it decided), `summary.json` (profile, routing mix, degraded counts, restarts,
//! transport figures, and the metrics of `dualpath eval` when the scenes folder has
//! `labels.jsonl`), the optional Chrome trace, and the end-of-run table.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use dualpath_profile::{ProfileSummary, Profiler};
use dualpath_scot::{evaluate, DecodePath, EvalReport, LineOutcome, Prediction, RecordDecoder};
use serde::Serialize;

use crate::decision::Decision;
use crate::run::RunOptions;
use crate::PipelineError;

/// Appends decisions to `decisions.jsonl`, one flushed line each.
#[derive(Debug)]
pub struct DecisionWriter {
    path: PathBuf,
    file: File,
    written: usize,
}

impl DecisionWriter {
    /// Creates (truncates) `<out>/decisions.jsonl`.
    pub fn create(out: &Path) -> Result<DecisionWriter, PipelineError> {
        std::fs::create_dir_all(out)
            .map_err(|error| PipelineError::Os { what: format!("cannot create {}", out.display()), error })?;
        let path = out.join("decisions.jsonl");
        let file = File::create(&path).map_err(|error| PipelineError::Os {
            what: format!("cannot create {}", path.display()),
            error,
        })?;
        Ok(DecisionWriter { path, file, written: 0 })
    }

    /// Writes and flushes one decision.
    pub fn write(&mut self, d: &Decision) -> Result<(), PipelineError> {
        let mut line = d.to_json_line();
        line.push('\n');
        self.file.write_all(line.as_bytes()).and_then(|_| self.file.flush()).map_err(|error| {
            PipelineError::Os { what: format!("cannot write {}", self.path.display()), error }
        })?;
        self.written += 1;
        Ok(())
    }

    /// Decisions written.
    pub fn written(&self) -> usize {
        self.written
    }
}

/// Writes `<out>/trace.json` when the run was asked for a trace.
pub fn write_trace(profiler: &Profiler, opts: &RunOptions) -> Result<(), PipelineError> {
    if !opts.trace {
        return Ok(());
    }
    let path = opts.out.join("trace.json");
    profiler
        .write_chrome_trace(&path)
        .map_err(|error| PipelineError::Os { what: format!("cannot write {}", path.display()), error })
}

/// Routing mix.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RoutingMix {
    /// The threshold used.
    pub tau: f64,
    /// Frames routed fast.
    pub fast: usize,
    /// Frames routed slow (the arbiter's choice).
    pub slow: usize,
    /// Frames with no arbiter score (bad input, arbiter down), recorded as slow.
    pub unrouted: usize,
}

/// Transport figures of a pipeline run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TransportSummary {
    /// Bytes stages copied into or out of shared memory, per decided frame, by stage.
    pub bytes_copied_per_frame: BTreeMap<String, f64>,
    /// Messages rejected by the supervisor's readers (bad header or fields).
    pub rejected_messages: u64,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// `pipeline` or `monolithic`.
    pub mode: String,
    /// Pipeline instance id (`null` for monolithic).
    pub instance: Option<String>,
    /// Frames in the scenes file (lines with an id).
    pub frames: usize,
    /// Decisions written.
    pub decisions: usize,
    /// Scenes lines reported and skipped: `{line, error}`.
    pub skipped_lines: Vec<SkippedScene>,
    /// Routing mix.
    pub routing: RoutingMix,
    /// Decisions by `degraded` reason (`null` reasons as "none").
    pub degraded: BTreeMap<String, usize>,
    /// Decisions by action source.
    pub action_source: BTreeMap<String, usize>,
    /// Slow answers validated / passed.
    pub validated: usize,
    /// Slow answers that passed the validator.
    pub validation_passed: usize,
    /// Restarts per stage.
    pub restarts: BTreeMap<String, u32>,
    /// Stages down past their restart bound at the end.
    pub stages_down: Vec<String>,
    /// Faults injected.
    pub faults: Vec<String>,
    /// Messages for already-decided frames (late answers), dropped.
    pub late_messages: u64,
    /// Transport figures (pipeline mode).
    pub transport: Option<TransportSummary>,
    /// Wall time of the run (frames only, not model loading), seconds.
    pub wall_s: f64,
    /// Decisions per second of wall time.
    pub throughput_fps: f64,
    /// Per-stage, per-hop and end-to-end latency.
    pub profile: ProfileSummary,
    /// `dualpath eval` metrics against `labels.jsonl`, when present.
    pub eval: Option<EvalReport>,
}

/// A skipped scenes line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SkippedScene {
    /// 1-based line.
    pub line: usize,
    /// Why.
    pub error: String,
}

/// Tallies decisions as they are written.
#[derive(Debug, Clone, Default)]
pub struct DecisionTally {
    /// Routing mix.
    pub routing: RoutingMix,
    /// By degraded reason.
    pub degraded: BTreeMap<String, usize>,
    /// By action source.
    pub action_source: BTreeMap<String, usize>,
    /// Slow answers validated.
    pub validated: usize,
    /// Of which passed.
    pub validation_passed: usize,
    /// The predictions, for the eval.
    pub predictions: Vec<Prediction>,
}

impl DecisionTally {
    /// An empty tally of a run with threshold `tau`.
    pub fn new(tau: f64) -> DecisionTally {
        DecisionTally { routing: RoutingMix { tau, ..RoutingMix::default() }, ..DecisionTally::default() }
    }

    /// Counts one decision.
    pub fn add(&mut self, d: &Decision) {
        match (d.p_complex, d.route) {
            (None, _) => self.routing.unrouted += 1,
            (Some(_), DecodePath::Fast) => self.routing.fast += 1,
            (Some(_), DecodePath::Slow) => self.routing.slow += 1,
        }
        let reason = d.degraded.map_or_else(|| "none".to_string(), |r| r.to_string());
        *self.degraded.entry(reason).or_default() += 1;
        let src = serde_json::to_value(d.action_source).ok().and_then(|v| v.as_str().map(String::from));
        *self.action_source.entry(src.unwrap_or_default()).or_default() += 1;
        if let Some(v) = &d.validation {
            if v.error.is_none() {
                self.validated += 1;
                self.validation_passed += v.pass as usize;
            }
        }
        self.predictions.push(Prediction {
            id: d.id.clone(),
            route: d.route,
            p_complex: d.p_complex,
            output: d.output.clone(),
            latency_ms: Some(d.latency_ms),
        });
    }
}

/// `dualpath eval`'s report of the run's decisions against `<scenes>/labels.jsonl`, if the file
/// exists. Skipped label lines are logged and counted, as `dualpath eval` does.
pub fn eval_against_labels(
    scenes: &Path,
    predictions: &[Prediction],
) -> Result<Option<EvalReport>, PipelineError> {
    let path = scenes.join("labels.jsonl");
    if !path.is_file() {
        return Ok(None);
    }
    let file = File::open(&path)
        .map_err(|error| PipelineError::Os { what: format!("cannot open {}", path.display()), error })?;
    let mut decoder = RecordDecoder::new();
    let mut labels = Vec::new();
    let mut skipped = 0;
    for line in BufReader::new(file).lines() {
        let line = line
            .map_err(|error| PipelineError::Os { what: format!("cannot read {}", path.display()), error })?;
        match decoder.label(&line) {
            LineOutcome::Blank => {}
            LineOutcome::Record(l) => labels.push(l),
            LineOutcome::Skipped(s) => {
                skipped += 1;
                tracing::warn!(file = %path.display(), line = s.line, reason = %s.reason, "label skipped");
            }
        }
    }
    Ok(Some(evaluate(&labels, predictions, skipped)))
}

impl RunSummary {
    /// Writes `<out>/summary.json`.
    pub fn write(&self, out: &Path) -> Result<(), PipelineError> {
        let path = out.join("summary.json");
        let text = serde_json::to_string_pretty(self).expect("summary serializes");
        std::fs::write(&path, text + "\n")
            .map_err(|error| PipelineError::Os { what: format!("cannot write {}", path.display()), error })
    }

    /// The end-of-run table: latency percentiles per stage and hop, routing mix, degraded
    /// counts, restarts, and the eval table when labels were present.
    pub fn render(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "{} run: {} frames, {} decisions in {:.2} s ({:.2} frames/s){}\n",
            self.mode,
            self.frames,
            self.decisions,
            self.wall_s,
            self.throughput_fps,
            self.instance.as_ref().map(|i| format!(", instance {i}")).unwrap_or_default()
        ));
        s.push_str(&self.profile.render_table());
        let r = &self.routing;
        s.push_str(&format!(
            "routing (tau {:.2}): fast {}  slow {}  unrouted {}\n",
            r.tau, r.fast, r.slow, r.unrouted
        ));
        let join = |m: &BTreeMap<String, usize>| {
            m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join("  ")
        };
        s.push_str(&format!("degraded: {}\n", join(&self.degraded)));
        s.push_str(&format!("action source: {}\n", join(&self.action_source)));
        s.push_str(&format!(
            "slow answers validated: {} passed of {}\n",
            self.validation_passed, self.validated
        ));
        if !self.restarts.is_empty() || !self.stages_down.is_empty() {
            let restarts =
                self.restarts.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join("  ");
            s.push_str(&format!("restarts: {restarts}  down: [{}]\n", self.stages_down.join(", ")));
        }
        if let Some(t) = &self.transport {
            let copied = t
                .bytes_copied_per_frame
                .iter()
                .map(|(k, v)| format!("{k} {:.1} KiB", v / 1024.0))
                .collect::<Vec<_>>()
                .join("  ");
            s.push_str(&format!(
                "bytes copied per frame: {copied}  rejected messages: {}\n",
                t.rejected_messages
            ));
        }
        if !self.skipped_lines.is_empty() {
            s.push_str(&format!("scenes lines skipped: {}\n", self.skipped_lines.len()));
        }
        if let Some(e) = &self.eval {
            s.push_str(&e.render_table());
        }
        s
    }
}
