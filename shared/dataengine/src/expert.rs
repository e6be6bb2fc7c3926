//! The expert annotator: one trait, two implementations ([`TemplateExpert`]
//! here, [`crate::openai::OpenAiExpert`] for a served VLM).
//!
//! Annotation is action-anchored: the expert first fixes the meta-action
//! ([`Expert::choose_action`]), then writes the other five S-CoT lines
//! conditioned on it ([`Expert::rationale`]); [`assemble`] reorders the result
//! into the inference order (reasoning before action). A re-ask passes the
//! previous failure as [`Feedback`].

use std::fmt::Write as _;
use std::path::PathBuf;

use dualpath_scot::{
    CurrentLane, Intention, Lateral, Longitudinal, MetaAction, Motion, ObjectClass, Reasoning, Region, Route,
    Scot, Signal, Verb, Zone,
};

use crate::facts::EngineFacts;

/// Why an expert call produced nothing usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpertError {
    /// The request budget is spent; the sample stays pending for a later run.
    #[error("request budget exhausted")]
    BudgetExhausted,
    /// The endpoint failed after every retry (network, 5xx, timeout, bad JSON).
    #[error("endpoint failed after {attempts} attempts: {last}")]
    Transport {
        /// HTTP attempts made.
        attempts: u32,
        /// The last failure.
        last: String,
    },
    /// The answer is not what was asked (e.g. no parseable action line).
    #[error("unusable answer: {0}")]
    BadAnswer(String),
}

/// What the expert is told about one frame.
#[derive(Debug, Clone)]
pub struct AnnotationRequest {
    /// Frame id.
    pub id: String,
    /// The image file.
    pub image: PathBuf,
    /// The filtered facts.
    pub facts: EngineFacts,
}

/// Why the previous answer was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum Feedback {
    /// The six lines did not parse; the parser's message.
    Format(String),
    /// The S-CoT broke these validator rules (ids).
    Violations(Vec<&'static str>),
}

/// An expert annotator.
pub trait Expert: Send + Sync {
    /// A short name for reports.
    fn name(&self) -> &str;
    /// Step 1: the meta-action, fixed before any rationale.
    fn choose_action(&self, req: &AnnotationRequest) -> Result<MetaAction, ExpertError>;
    /// Step 2: the five lines `environment` .. `reasoning` conditioned on `action`.
    /// On a re-ask the answer may end with a revised `action:` line, which
    /// replaces the anchor (counted as a revision).
    fn rationale(
        &self,
        req: &AnnotationRequest,
        action: MetaAction,
        feedback: Option<&Feedback>,
    ) -> Result<String, ExpertError>;
}

/// Puts an answer into the inference order: the five rationale lines, then the
/// action line. Any `action:` line inside `rationale` is taken out; the last one
/// is returned as the revised action text.
pub fn assemble(rationale: &str, action: MetaAction) -> (String, Option<String>) {
    let mut lines = Vec::new();
    let mut revised = None;
    for line in rationale.lines() {
        let t = line.trim();
        if t.is_empty() || t.starts_with("```") {
            continue;
        }
        if t.starts_with("action") {
            revised = Some(t.to_string());
            continue;
        }
        lines.push(t.to_string());
    }
    let action_line = match &revised {
        Some(r) => r.clone(),
        None => action.to_string(),
    };
    lines.push(action_line);
    (lines.join("\n"), revised)
}

/// The structured facts as prompt text (class, region, depth order, ego state,
/// command, lanes), shared by every expert that reads text.
pub fn facts_prompt(f: &EngineFacts) -> String {
    let mut s = String::new();
    let e = &f.environment;
    let _ = writeln!(s, "ego: speed {:.1} m/s; navigation command: {}", f.ego_speed, command_str(f.command));
    let _ = writeln!(s, "environment (from image tags and detections): weather={}, lighting={}, visibility={}, signal={}, zone={}", e.weather, e.lighting, e.visibility, e.signal, e.zone);
    let l = &f.lanes;
    let _ = writeln!(
        s,
        "lanes (from the map and the detections in each lane): left={}, current={}, right={}, route={}",
        l.left, l.current, l.right, l.route
    );
    let mut objs: Vec<_> = f.objects.iter().collect();
    objs.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
    let _ =
        writeln!(s, "detected objects, nearest first (class, region from the critical-path filter, depth):");
    if objs.is_empty() {
        let _ = writeln!(s, "  none");
    }
    for (k, o) in objs.iter().enumerate() {
        let _ = writeln!(
            s,
            "  {}. {} region={} depth={:.1} m motion={} certainty={}",
            k + 1,
            o.class,
            o.region,
            o.distance_m,
            o.motion,
            o.certainty
        );
    }
    let _ = writeln!(s, "expert trajectory over the next 4 s gives: {}", f.reference);
    s
}

fn command_str(c: dualpath_world::scene::NavCommand) -> &'static str {
    c.as_str()
}

/// The deterministic expert: writes the S-CoT from the filtered facts with
/// fixed rules, anchored on the trajectory's meta-action. On a re-ask for
/// broken rules it keeps its facts and revises the action to the closest one
/// that breaks no rule (`dualpath_scot::closest_compliant_action`).
#[derive(Debug, Clone, Copy, Default)]
pub struct TemplateExpert;

impl TemplateExpert {
    /// The S-CoT this expert writes for `action`.
    pub fn scot(&self, f: &EngineFacts, action: MetaAction) -> Scot {
        let lateral = match action.lateral {
            Lateral::Straight => Verb::KeepLane,
            Lateral::Left if f.environment.zone == Zone::Intersection => Verb::TurnLeft,
            Lateral::Left => Verb::ChangeLeft,
            Lateral::Right if f.environment.zone == Zone::Intersection => Verb::TurnRight,
            Lateral::Right => Verb::ChangeRight,
        };
        let on_path = || f.critical_objects.iter().filter(|o| o.region == Region::EgoPath);
        let vru_or_crossing = on_path().any(|o| {
            o.class.is_vulnerable() || o.class == ObjectClass::Animal || o.motion == Motion::Crossing
        });
        let leader = on_path().any(|o| o.class.is_motor_vehicle() && o.motion == Motion::Leading);
        let longitudinal = match action.longitudinal {
            Longitudinal::Stop => Verb::Stop,
            Longitudinal::Decelerate
                if vru_or_crossing
                    || matches!(f.environment.signal, Signal::Yellow | Signal::Red | Signal::StopSign) =>
            {
                Verb::Yield
            }
            Longitudinal::Decelerate => Verb::Decelerate,
            Longitudinal::Keep if leader => Verb::Follow,
            Longitudinal::Keep => Verb::KeepSpeed,
            Longitudinal::Accelerate => Verb::Accelerate,
        };
        let intention =
            Intention::new([lateral, longitudinal]).expect("one lateral and one longitudinal verb");
        let reasoning =
            Reasoning::new(self.reasoning(f, action)).expect("template reasoning is short and trimmed");
        Scot::new(f.environment, f.critical_objects.clone(), f.lanes, intention, reasoning, action)
            .expect("selection keeps at most 8 objects")
    }

    fn reasoning(&self, f: &EngineFacts, action: MetaAction) -> String {
        let mut causes: Vec<String> = Vec::new();
        match f.environment.signal {
            Signal::Red => causes.push("the light governing our lane is red".into()),
            Signal::Yellow => causes.push("the light is turning yellow".into()),
            Signal::StopSign => causes.push("a stop sign controls our lane".into()),
            Signal::Green => causes.push("the light is green".into()),
            _ => {}
        }
        if let Some(o) = f.critical_objects.iter().find(|o| o.region == Region::EgoPath) {
            causes.push(format!("a {} {} is {} on our path", o.motion, o.class, o.distance));
        }
        if f.lanes.current == CurrentLane::Blocked {
            causes.push("our lane is blocked ahead".into());
        }
        if let Some(o) = f.critical_objects.iter().find(|o| o.motion == Motion::CutIn) {
            causes.push(format!("a {} is cutting in", o.class));
        }
        if f.environment.zone == Zone::Construction {
            causes.push("we are in a construction zone".into());
        }
        if f.lanes.route != Route::Keep {
            causes.push(format!("the route needs the {} side", f.lanes.route));
        }
        if f.environment.visibility != dualpath_scot::Visibility::Good {
            causes.push(format!(
                "visibility is {} in {} {}",
                f.environment.visibility, f.environment.lighting, f.environment.weather
            ));
        } else if f.environment.lighting == dualpath_scot::Lighting::Night {
            causes.push("it is night".into());
        }
        if causes.is_empty() {
            causes.push("the road ahead is clear".into());
        }
        let what = match (action.lateral, action.longitudinal) {
            (Lateral::Straight, Longitudinal::Keep) => "so we keep lane and speed".to_string(),
            (Lateral::Straight, l) => format!("so we keep lane and {l}"),
            (lat, Longitudinal::Keep) => format!("so we move {lat} at steady speed"),
            (lat, l) => format!("so we move {lat} and {l}"),
        };
        let mut text = causes.join("; ");
        if let Some(first) = text.get(0..1) {
            text = first.to_uppercase() + &text[1..];
        }
        let mut out = format!("{text}, {what}.");
        if out.chars().count() > 300 {
            out = out.chars().take(299).collect::<String>().trim_end().to_string() + ".";
        }
        out
    }
}

impl Expert for TemplateExpert {
    fn name(&self) -> &str {
        "template"
    }

    fn choose_action(&self, req: &AnnotationRequest) -> Result<MetaAction, ExpertError> {
        Ok(req.facts.reference)
    }

    fn rationale(
        &self,
        req: &AnnotationRequest,
        action: MetaAction,
        feedback: Option<&Feedback>,
    ) -> Result<String, ExpertError> {
        let scot = self.scot(&req.facts, action);
        // On a re-ask for broken rules, revise to the closest compliant action; the
        // rationale is then written for the revised action, which ends the answer.
        let revised = match feedback {
            Some(Feedback::Violations(_)) => {
                dualpath_scot::closest_compliant_action(&scot, action).filter(|r| *r != action)
            }
            _ => None,
        };
        let scot = match revised {
            Some(r) => self.scot(&req.facts, r),
            None => scot,
        };
        let mut out = scot.to_string().lines().take(5).collect::<Vec<_>>().join("\n");
        if let Some(r) = revised {
            out.push('\n');
            out.push_str(&r.to_string());
        }
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::facts::Risk;
    use dualpath_scot::*;
    use dualpath_world::scene::NavCommand;

    pub(crate) fn facts(objects: Vec<CriticalObject>, signal: Signal, reference: MetaAction) -> EngineFacts {
        EngineFacts {
            environment: Environment {
                weather: Weather::Clear,
                lighting: Lighting::Day,
                visibility: Visibility::Good,
                signal,
                zone: Zone::None,
            },
            lanes: Lanes {
                left: SideLane::None,
                current: CurrentLane::Free,
                right: SideLane::None,
                route: Route::Keep,
            },
            objects: vec![],
            critical_objects: objects,
            ego_speed: 8.0,
            command: NavCommand::Straight,
            reference,
            risk: Risk::default(),
        }
    }

    fn req(f: EngineFacts) -> AnnotationRequest {
        AnnotationRequest { id: "f1".into(), image: PathBuf::from("x.png"), facts: f }
    }

    #[test]
    fn template_annotation_parses_and_passes_when_the_anchor_fits() {
        let stop = MetaAction::new(Lateral::Straight, Longitudinal::Stop);
        let r = req(facts(vec![], Signal::Red, stop));
        let t = TemplateExpert;
        let a = t.choose_action(&r).unwrap();
        let (text, revised) = assemble(&t.rationale(&r, a, None).unwrap(), a);
        assert!(revised.is_none());
        let scot = parse_scot(&text).unwrap();
        assert_eq!(scot.action, stop);
        assert!(validate(&scot).is_empty(), "{:?}", validate(&scot).ids());
        assert!(text.lines().last().unwrap().starts_with("action:"), "reasoning before action");
    }

    #[test]
    fn template_revises_a_conflicting_anchor_on_reask() {
        let keep = MetaAction::new(Lateral::Straight, Longitudinal::Keep);
        let r = req(facts(vec![], Signal::Red, keep));
        let t = TemplateExpert;
        let (text, _) = assemble(&t.rationale(&r, keep, None).unwrap(), keep);
        let v = validate(&parse_scot(&text).unwrap());
        assert!(!v.is_empty());
        let fb = Feedback::Violations(v.ids());
        let (text, revised) = assemble(&t.rationale(&r, keep, Some(&fb)).unwrap(), keep);
        assert!(revised.is_some());
        let scot = parse_scot(&text).unwrap();
        assert!(validate(&scot).is_empty());
        assert_eq!(scot.action.longitudinal, Longitudinal::Stop);
    }
}
