//! The run's summary (`summary.json`): profile, routing mix, degraded counts, restarts and
//! transport figures. The runners build it ([`crate::run::RunRecorder::finish`]); the command line
//! adds `dualpath eval`'s metrics when the scenes folder has `labels.jsonl` and writes it.

use std::collections::BTreeMap;

use dualpath_profile::ProfileSummary;
use dualpath_scot::{DecodePath, EvalReport};
use serde::Serialize;

use crate::decision::Decision;
use crate::decision_log::DecisionLogSummary;
use crate::scene::SkippedScene;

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
    /// The encoder's backend: `candle` or `onnx` (`[encoder] backend`).
    pub encoder: String,
    /// Pipeline instance id (`null` for monolithic).
    pub instance: Option<String>,
    /// Frames in the scenes file (lines with an id).
    pub frames: usize,
    /// Decisions written.
    pub decisions: usize,
    /// Scenes lines reported and skipped: `{line, error}`.
    pub skipped_lines: Vec<SkippedScene>,
    /// How the decisions came out (routing mix, degraded, sources, validation).
    #[serde(flatten)]
    pub counts: DecisionCounts,
    /// Restarts per stage.
    pub restarts: BTreeMap<String, u32>,
    /// Per stage, each restart's recovery time: from the supervisor seeing the loss (exit or
    /// missed heartbeats) to the new process's `Ready`, milliseconds (restart backoff
    /// included).
    pub recovery_ms: BTreeMap<String, Vec<f64>>,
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
    /// `dualpath eval`'s metrics of `decisions.jsonl` against `labels.jsonl`, when present
    /// (filled in by the command line).
    pub eval: Option<EvalReport>,
    /// The signal (`SIGTERM`, `SIGINT`) that ended the run before every frame was decided;
    /// `null` for a run that finished. An interrupted run has no `eval`.
    pub interrupted_by: Option<String>,
    /// Frames clients numbered (`sequence` of the frame header) that the server never read:
    /// pushed out of its `frames` queue by a flood, so they have no decision. `null` for a
    /// replay.
    pub frames_lost_before_read: Option<u64>,
    /// The stage whose restart bound ended a serving run (`serve.exit_on_stage_down`);
    /// `null` otherwise.
    pub given_up_on: Option<String>,
    /// How `decisions.jsonl` fared: lines written and lost, the earlier run's log kept.
    pub decision_log: DecisionLogSummary,
}

/// How a run's decisions came out, counted as they are written.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DecisionCounts {
    /// Routing mix.
    pub routing: RoutingMix,
    /// Decisions by `degraded` reason (`null` reasons as "none").
    pub degraded: BTreeMap<String, usize>,
    /// Decisions by action source.
    pub action_source: BTreeMap<String, usize>,
    /// Slow answers validated.
    pub validated: usize,
    /// Slow answers that passed the validator.
    pub validation_passed: usize,
}

impl DecisionCounts {
    /// No decisions yet, in a run with threshold `tau`.
    pub fn new(tau: f64) -> DecisionCounts {
        DecisionCounts { routing: RoutingMix { tau, ..RoutingMix::default() }, ..DecisionCounts::default() }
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
    }
}
