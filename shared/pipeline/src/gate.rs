//! The routing and validation gates and the fallback chain (`docs/pipeline.md`,
//! "Gates"). Pure functions of the answers; the one validator is `dualpath_scot`'s
//! (`parse_output`, `validate`, `scene_violations`, `closest_compliant_action`), the same code
//! `dualpath validate`, `dualpath eval` and the rewards use.

use std::fmt;

use dualpath_scot::{
    closest_compliant_action, parse_output, scene_violations, validate, DecodePath, MetaAction, Output, Scot,
};
use dualpath_tensorbus::StageId;
use serde::Serialize;

use crate::config::FallbackPolicy;

/// P_complex >= tau sends a frame to the slow decoder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoutingGate {
    /// The threshold.
    pub tau: f64,
}

impl RoutingGate {
    /// The route of a frame with complexity `p`.
    pub fn route(&self, p: f64) -> DecodePath {
        if p >= self.tau {
            DecodePath::Slow
        } else {
            DecodePath::Fast
        }
    }
}

/// Why a decision's action did not come from a validated (slow) or parsed (fast) model answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Degraded {
    /// Image missing, unreadable or over the pixel limit; ego value missing, non-finite or out
    /// of bounds; unknown command.
    BadInput,
    /// The answer was not ready within the frame's budget.
    Deadline,
    /// A stage the frame needed died, hung or is down past its restart bound.
    StageDown(StageId),
    /// The slow answer parsed but breaks a rule.
    ValidationFailed,
    /// The answer does not parse.
    Format,
    /// A live frame never processed: a newer frame replaced it while the pipeline was busy
    /// (`dualpath serve`'s stale-frame policy).
    DroppedStale,
}

impl fmt::Display for Degraded {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Degraded::BadInput => f.write_str("bad_input"),
            Degraded::Deadline => f.write_str("deadline"),
            Degraded::StageDown(s) => write!(f, "stage_down:{}", s.name()),
            Degraded::ValidationFailed => f.write_str("validation_failed"),
            Degraded::Format => f.write_str("format"),
            Degraded::DroppedStale => f.write_str("dropped_stale"),
        }
    }
}

impl Serialize for Degraded {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

/// Where a decision's action came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSource {
    /// The routed decoder's answer, emitted as is.
    Model,
    /// Fallback 1: the fast answer (consistent with the facts the slow answer stated).
    FastAnswer,
    /// Fallback 2: the closest action that breaks no rule in the stated scene.
    ClosestCompliant,
    /// Fallback 3: `straight, decelerate`.
    MinimalRisk,
}

/// The validator's verdict on the answer that was checked.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ValidationRecord {
    /// The answer parsed and breaks no rule.
    pub pass: bool,
    /// Broken rules, in table order (ids as `dualpath validate` prints them).
    pub violations: Vec<String>,
    /// The parse error, when the answer does not parse.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What the gates decided for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GateOutcome {
    /// The emitted text: the model answer as is, or the fallback action's line.
    pub output: String,
    /// The decided action.
    pub action: MetaAction,
    /// Verdict on the checked answer (`None` when no answer was checked).
    pub validation: Option<ValidationRecord>,
    /// Why the action is not a validated model answer.
    pub degraded: Option<Degraded>,
    /// Where the action came from.
    pub source: ActionSource,
    /// A model answer that was rejected (kept for debugging, never emitted as `output`).
    pub rejected_output: Option<String>,
}

/// The validation gate with its fallback policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ValidationGate {
    /// What applies when an answer cannot be used.
    pub policy: FallbackPolicy,
}

/// The verdict on an answer that parsed as an S-CoT.
fn checked(scot: &Scot) -> ValidationRecord {
    let v = validate(scot);
    ValidationRecord {
        pass: v.is_empty(),
        violations: v.into_iter().map(|r| r.to_string()).collect(),
        error: None,
    }
}

/// The verdict on an answer that is not an S-CoT.
fn unparsed(error: String) -> ValidationRecord {
    ValidationRecord { pass: false, violations: Vec::new(), error: Some(error) }
}

impl ValidationGate {
    /// The answer of the routed decoder. A fast answer that parses as an action line is emitted
    /// as is; an S-CoT (from either decoder) is validated and emitted only if it passes;
    /// anything else gets the fallback, marked `format` or `validation_failed`.
    /// `fast_answer` is the speculative fast answer for a slow frame.
    pub fn decide(&self, route: DecodePath, answer: &str, fast_answer: Option<&str>) -> GateOutcome {
        let (reason, stated, checked) = match parse_output(answer) {
            Ok(Output::Fast(action)) if route == DecodePath::Fast => {
                return model(answer, action);
            }
            // A lone action line from the slow decoder has no S-CoT to validate.
            Ok(Output::Fast(_)) => (
                Degraded::Format,
                None,
                unparsed("fast output (a lone action line) has no S-CoT to validate".into()),
            ),
            Ok(Output::Slow(scot)) => {
                let rec = checked(&scot);
                if rec.pass {
                    return GateOutcome { validation: Some(rec), ..model(answer, scot.action) };
                }
                (Degraded::ValidationFailed, Some(scot), rec)
            }
            Err(e) => (Degraded::Format, None, unparsed(e.to_string())),
        };
        // An unparseable answer falls back to the fast answer on the slow route only.
        let fast_answer = fast_answer.filter(|_| route == DecodePath::Slow || reason != Degraded::Format);
        let mut o = self.fallback(reason, stated.as_ref(), fast_answer);
        o.validation = Some(checked);
        o.rejected_output = Some(answer.to_string());
        o
    }

    /// The fallback chain for `reason`: (1) the fast answer, if it parses as an action line and
    /// breaks no scene rule over the facts `stated` by the slow answer (with no stated facts
    /// there is nothing for it to contradict), (2) the action closest to the stated one that
    /// breaks no rule, (3) the minimal-risk action. The policy can skip (1) or (1) and (2).
    pub fn fallback(
        &self,
        reason: Degraded,
        stated: Option<&Scot>,
        fast_answer: Option<&str>,
    ) -> GateOutcome {
        let fast = fast_answer.and_then(|t| match parse_output(t) {
            Ok(Output::Fast(a)) => Some((a, t)),
            _ => None,
        });
        if self.policy == FallbackPolicy::Chain {
            if let Some((a, text)) = fast {
                if stated.is_none_or(|s| scene_violations(s, a).is_empty()) {
                    return outcome(text.to_string(), a, reason, ActionSource::FastAnswer);
                }
            }
        }
        if self.policy != FallbackPolicy::MinimalRisk {
            if let Some(a) = stated.and_then(|s| closest_compliant_action(s, s.action)) {
                return outcome(a.to_string(), a, reason, ActionSource::ClosestCompliant);
            }
        }
        let a = MetaAction::MINIMAL_RISK;
        outcome(a.to_string(), a, reason, ActionSource::MinimalRisk)
    }
}

/// A model answer emitted as is.
fn model(answer: &str, action: MetaAction) -> GateOutcome {
    GateOutcome {
        output: answer.to_string(),
        action,
        validation: None,
        degraded: None,
        source: ActionSource::Model,
        rejected_output: None,
    }
}

fn outcome(output: String, action: MetaAction, reason: Degraded, source: ActionSource) -> GateOutcome {
    GateOutcome { output, action, validation: None, degraded: Some(reason), source, rejected_output: None }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dualpath_scot::{Lateral, Longitudinal};

    const PASSING: &str =
        "environment: weather=clear; lighting=day; visibility=good; signal=none; zone=crosswalk\n\
critical_objects: pedestrian(region=ego_path, distance=near, motion=crossing, certainty=certain)\n\
lanes: left=none; current=blocked; right=none; route=keep\n\
intention: keep_lane, yield\n\
reasoning: A pedestrian crosses near on our path, so we keep lane and stop.\n\
action: lateral=straight; longitudinal=stop";

    fn gate(policy: FallbackPolicy) -> ValidationGate {
        ValidationGate { policy }
    }

    #[test]
    fn routing_is_p_at_or_above_tau() {
        let g = RoutingGate { tau: 0.7 };
        assert_eq!(g.route(0.7), DecodePath::Slow);
        assert_eq!(g.route(0.6999), DecodePath::Fast);
    }

    #[test]
    fn passing_slow_answer_is_emitted_as_is() {
        let o = gate(FallbackPolicy::Chain).decide(DecodePath::Slow, PASSING, None);
        assert_eq!((o.source, o.degraded), (ActionSource::Model, None));
        assert_eq!(o.output, PASSING);
        assert!(o.validation.unwrap().pass);
    }

    #[test]
    fn failing_slow_answer_falls_back_in_chain_order() {
        // Accelerating into a crossing pedestrian breaks a rule.
        let bad = PASSING.replace("longitudinal=stop", "longitudinal=accelerate");
        let g = gate(FallbackPolicy::Chain);
        // (1) a consistent fast answer
        let o = g.decide(DecodePath::Slow, &bad, Some("action: lateral=straight; longitudinal=stop"));
        assert_eq!((o.source, o.degraded), (ActionSource::FastAnswer, Some(Degraded::ValidationFailed)));
        assert_eq!(o.rejected_output.as_deref(), Some(bad.as_str()));
        assert!(!o.validation.as_ref().unwrap().pass);
        // (2) an inconsistent fast answer: the closest compliant action instead
        let o = g.decide(DecodePath::Slow, &bad, Some("action: lateral=straight; longitudinal=accelerate"));
        assert_eq!(o.source, ActionSource::ClosestCompliant);
        assert_ne!(o.action.longitudinal, Longitudinal::Accelerate);
        assert_eq!(parse_output(&o.output).unwrap().action(), o.action);
        // policies skip steps
        let o = gate(FallbackPolicy::ClosestCompliant).decide(
            DecodePath::Slow,
            &bad,
            Some("action: lateral=straight; longitudinal=stop"),
        );
        assert_eq!(o.source, ActionSource::ClosestCompliant);
        let o = gate(FallbackPolicy::MinimalRisk).decide(DecodePath::Slow, &bad, None);
        assert_eq!((o.source, o.action), (ActionSource::MinimalRisk, MetaAction::MINIMAL_RISK));
    }

    #[test]
    fn unparseable_answers_are_format_failures() {
        let g = gate(FallbackPolicy::Chain);
        let o = g.decide(DecodePath::Fast, "drive drive", None);
        assert_eq!((o.source, o.degraded), (ActionSource::MinimalRisk, Some(Degraded::Format)));
        assert!(o.validation.unwrap().error.is_some());
        let o = g.decide(DecodePath::Slow, "junk", Some("action: lateral=left; longitudinal=keep"));
        assert_eq!((o.source, o.degraded), (ActionSource::FastAnswer, Some(Degraded::Format)));
        assert_eq!(o.action, MetaAction::new(Lateral::Left, Longitudinal::Keep));
        // a lone action line on the slow route is not an S-CoT
        let o = g.decide(DecodePath::Slow, "action: lateral=left; longitudinal=keep", None);
        assert_eq!(o.degraded, Some(Degraded::Format));
        // a fast answer emitted as is
        let o = g.decide(DecodePath::Fast, "action: lateral=left; longitudinal=keep", None);
        assert_eq!((o.source, o.degraded, o.validation), (ActionSource::Model, None, None));
    }

    #[test]
    fn degraded_spellings_match_the_contract() {
        assert_eq!(Degraded::StageDown(StageId::SlowDecoder).to_string(), "stage_down:slow-decoder");
        assert_eq!(Degraded::ValidationFailed.to_string(), "validation_failed");
        assert_eq!(Degraded::BadInput.to_string(), "bad_input");
    }
}
