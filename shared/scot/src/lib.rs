//! S-CoT v1: the one crate that knows the structured chain-of-thought format.
//!
//! It owns the meta-action and S-CoT types ([`types`], [`vocab`]), the strict
//! parser and canonical writer ([`parse`], `Display`), the grammars constrained
//! decoders sample under ([`grammar`]), the nine validator rules ([`validate`]),
//! the perception items ([`perception`]), the label and
//! prediction records ([`records`]) and the evaluation metrics ([`metrics`]),
//! exactly as `docs/scot.md` defines them, and the decoder prompts that ask for
//! the format ([`prompt`]).
//!
//! It must not do I/O (no files, sockets, clocks or logging): callers feed it
//! text and get values back, so the run-time gate, the rewards, the data
//! engine and `dualpath eval` share one implementation that is cheap to call
//! and trivially testable.

pub mod grammar;
pub mod metrics;
pub mod parse;
pub mod perception;
pub mod prompt;
pub mod records;
pub mod types;
pub mod validate;
pub mod vocab;

pub use metrics::{evaluate, EvalReport, LatencyReport, LatencyStats, RoutingReport};
pub use parse::{parse_output, parse_scot, ParseError, ParseErrorKind};
pub use perception::{f1_per, PerceptionItem, PerceptionItems};
pub use prompt::{ChatMessage, ContentPart, EgoState, PromptError, PromptTemplate};
pub use records::{Label, LineOutcome, OutputRecord, Prediction, RecordDecoder, SkippedLine};
pub use types::{
    CriticalObject, Environment, Intention, Lanes, MetaAction, Output, Reasoning, Scot, ScotValueError,
    MAX_CRITICAL_OBJECTS, MAX_REASONING_CHARS,
};
pub use validate::{
    check_output, closest_compliant_action, expresses_ambiguity, intention_allows, scene_violations,
    validate, Checked, FormatFailure, Rule, Violations,
};
pub use vocab::{
    Certainty, CurrentLane, DecodePath, Distance, Lateral, Lighting, Longitudinal, Motion, ObjectClass,
    Region, Route, SideLane, Signal, UnknownValue, Verb, VerbKind, Visibility, Weather, Zone,
};
