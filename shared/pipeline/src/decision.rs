//! One `decisions.jsonl` line (`docs/pipeline.md`, "Input and output"): a superset of
//! `dualpath eval`'s prediction format. Keys are written in the contract's order; the extra
//! keys (`action_source`, `rejected_output`, `detail`) come last.

use dualpath_scot::{DecodePath, MetaAction};
use serde::Serialize;

use crate::gate::{ActionSource, Degraded, ValidationRecord};

/// Milliseconds each stage spent on the frame (`null`: the stage did not run for it).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct StagesMs {
    /// Preprocess.
    pub preprocess: Option<f64>,
    /// Vision encoder.
    pub encoder: Option<f64>,
    /// Arbiter.
    pub arbiter: Option<f64>,
    /// Fast decoder.
    pub fast: Option<f64>,
    /// Slow decoder.
    pub slow: Option<f64>,
    /// Routing + validation gates in the supervisor.
    pub gate: Option<f64>,
}

/// The ids and CLOCK_MONOTONIC stamps of a live frame (`dualpath serve`), written into its
/// decision record so a client can match it and measure capture-to-decision latency.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct LiveStamp {
    /// The client's source id.
    pub source_id: u64,
    /// The client's frame id.
    pub frame_id: u64,
    /// The capture time from the frame header (the deadline counts from it).
    pub capture_ns: u64,
    /// When the decision was made.
    pub decided_ns: u64,
    /// The decision's place among every decision the instance published since it started,
    /// from 0 (all clients' together): a client that sees a number skipped knows it missed
    /// a decision (its queue overflowed), not that the server was silent.
    pub sequence: u64,
    /// The decision's place among the decisions the instance published for this
    /// `source_id`, from 0: a client whose first decision has a number above 0 knows it
    /// lost the ones before, which `sequence` cannot tell from joining late.
    pub source_sequence: u64,
    /// This answers a repeated send of a `(source_id, frame_id)` still in the pipeline
    /// (`bad_input`), not the frame that holds the id, whose own answer comes separately.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub repeated: bool,
    /// The frame header's `sequence`: the client's count of frames sent from this source
    /// (0, not written: the client does not count).
    #[serde(skip_serializing_if = "is_zero")]
    pub send_sequence: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// The decision for one frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Decision {
    /// Scene id.
    pub id: String,
    /// The arbiter's route; `slow` when the arbiter gave none (bad input, arbiter down): an
    /// unrouted frame is treated as complex.
    pub route: DecodePath,
    /// The arbiter's P_complex, when it gave one.
    pub p_complex: Option<f64>,
    /// The emitted text (a model answer as is, or the fallback action's line).
    pub output: String,
    /// The decided meta-action.
    pub action: MetaAction,
    /// The validator's verdict on the checked answer (`null`: nothing was validated, e.g. a
    /// fast answer, which has no S-CoT).
    pub validation: Option<ValidationRecord>,
    /// `null`, or why the action is not a validated model answer.
    pub degraded: Option<Degraded>,
    /// Dispatch to decision, milliseconds.
    pub latency_ms: f64,
    /// Per-stage times.
    pub stages_ms: StagesMs,
    /// Where the action came from (the model, or which fallback).
    pub action_source: ActionSource,
    /// The model answer the gates rejected, when one was.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rejected_output: Option<String>,
    /// Details of a degraded decision (bad-input reason, failing stage's message).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub detail: Option<String>,
    /// A live frame's ids and clock stamps (`dualpath serve`; absent in a replay).
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    pub live: Option<LiveStamp>,
    /// Pipeline frame id (not written: the line's position says it).
    #[serde(skip)]
    pub frame_id: u64,
    /// CLOCK_MONOTONIC ns of the dispatch (not written; `latency_ms` is decided - dispatched).
    #[serde(skip)]
    pub admitted_ns: u64,
    /// CLOCK_MONOTONIC ns of the decision (not written).
    #[serde(skip)]
    pub decided_ns: u64,
}
