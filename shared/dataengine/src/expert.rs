//! The expert annotator: one trait, two implementations ([`TemplateExpert`]
//! here, [`crate::openai::OpenAiExpert`] for a served VLM).
//!
//! Annotation is action-anchored: the label's action is always the expert
//! driver's meta-action (the logged trajectory's). The expert first states
//! the meta-action ([`Expert::choose_action`]), then writes the other five
//! S-CoT lines conditioned on it ([`Expert::rationale`]); [`assemble`]
//! reorders the result into the inference order (reasoning before action). A
//! re-ask passes the previous answer and what was wrong with it as a
//! [`Reask`]; it may correct the facts and the rationale, never the action.

use std::fmt::{self, Write as _};
use std::path::PathBuf;

use dualpath_scot::{
    parse_output, CriticalObject, CurrentLane, Environment, Intention, Lanes, Lateral, Longitudinal,
    MetaAction, Motion, ObjectClass, Output, Reasoning, Region, Route, Scot, Signal, Verb, Zone,
};

use crate::facts::EngineFacts;

/// Why an expert call produced no answer to judge.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExpertError {
    /// The request budget is spent; the sample stays pending for a later run.
    #[error("request budget exhausted")]
    BudgetExhausted,
    /// The endpoint failed after every retry (network, 5xx, timeout, bad JSON,
    /// a client error that concerns this request only); the sample stays pending.
    #[error("endpoint failed after {attempts} attempts: {last}")]
    Transport {
        /// HTTP attempts made.
        attempts: u32,
        /// The last failure.
        last: String,
    },
    /// The circuit breaker is open: the endpoint could not be reached this
    /// many times in a row. The sample stays pending and the run stops.
    #[error("endpoint unreachable: {failures} consecutive connection failures")]
    EndpointDown {
        /// Consecutive connection failures seen.
        failures: u32,
    },
    /// The endpoint refused the request in a way every request will repeat
    /// (wrong model, wrong path, no authorisation). The run stops.
    #[error("endpoint rejected the request with HTTP {status}: {body}")]
    Rejected {
        /// HTTP status.
        status: u16,
        /// The start of the response body.
        body: String,
    },
    /// The answer stopped at the token limit (`finish_reason: length`); it is
    /// judged as truncated, never parsed as complete.
    #[error("answer truncated at the token limit")]
    Truncated {
        /// The partial answer.
        answer: String,
    },
    /// A file the request needs (the image) cannot be read: an input error.
    #[error("{path}: {message}")]
    Input {
        /// The file.
        path: PathBuf,
        /// Why.
        message: String,
    },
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

/// What was wrong with a rejected answer.
#[derive(Debug, Clone, PartialEq)]
pub enum Problem {
    /// The answer did not parse; the parser's message.
    Format(String),
    /// The answer stopped at the token limit.
    Truncated,
    /// The answer states an action other than the anchored one (the line it wrote).
    ActionChanged(String),
    /// The S-CoT broke these validator rules (ids).
    Violations(Vec<&'static str>),
}

impl Problem {
    /// The ids this problem adds to a record's `violations_seen` (and so to the
    /// report's `rule_triggers`): the rule ids, or `format`, `truncated`,
    /// `action_changed`.
    pub fn ids(&self) -> Vec<&'static str> {
        match self {
            Problem::Format(_) => vec!["format"],
            Problem::Truncated => vec!["truncated"],
            Problem::ActionChanged(_) => vec!["action_changed"],
            Problem::Violations(ids) => ids.clone(),
        }
    }

    /// What the re-ask tells the expert, given the anchored action.
    pub fn feedback(&self, anchor: MetaAction) -> String {
        match self {
            Problem::Format(why) => {
                format!("Your previous answer does not follow the format: {why}. Answer again in exactly the format asked for.")
            }
            Problem::Truncated => "Your previous answer was cut off at the token limit. Answer again, shorter: keep the reasoning to one brief sentence.".to_string(),
            Problem::ActionChanged(line) => format!(
                "Your previous answer states `{line}`, but the action is fixed to the expert driver's: `{anchor}`. It cannot be changed; answer again for that action."
            ),
            Problem::Violations(rules) => format!(
                "Your previous answer breaks these traffic rules together with the fixed action `{anchor}`: {}. The action cannot be changed. Correct the facts you misstated (check them against the image and the detections) and the rationale; keep every fact that is true.",
                rules.join(", ")
            ),
        }
    }
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Problem::Format(why) => write!(f, "format: {why}"),
            Problem::Truncated => f.write_str("truncated: the answer stopped at the token limit"),
            Problem::ActionChanged(line) => write!(f, "action_changed: the answer states `{line}`"),
            Problem::Violations(ids) => write!(f, "violations: {}", ids.join(", ")),
        }
    }
}

/// A re-ask: the previous answer and what was wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct Reask {
    /// The rejected answer, verbatim.
    pub previous: String,
    /// What was wrong.
    pub problem: Problem,
}

/// An expert annotator.
pub trait Expert: Send + Sync {
    /// A short name for reports.
    fn name(&self) -> &str;
    /// Step 1: the meta-action, stated before any rationale, as the answer
    /// text (one `action:` line). The engine accepts only the anchored action.
    fn choose_action(&self, req: &AnnotationRequest, reask: Option<&Reask>) -> Result<String, ExpertError>;
    /// Step 2: the five lines `environment` .. `reasoning` conditioned on the
    /// fixed `action`.
    fn rationale(
        &self,
        req: &AnnotationRequest,
        action: MetaAction,
        reask: Option<&Reask>,
    ) -> Result<String, ExpertError>;
    /// Whether a re-ask can change the answer. An expert whose facts are the
    /// perception priors' and whose text is deterministic has nothing to
    /// correct, so the engine decides on its first answer instead of
    /// repeating the question.
    fn reask_can_help(&self) -> bool {
        true
    }
}

/// The key of a `key: body` line, if it has one.
fn line_key(line: &str) -> Option<&str> {
    line.split_once(':').map(|(k, _)| k.trim())
}

/// The answer's lines that carry content (blank lines and Markdown fences dropped).
fn content_lines(answer: &str) -> impl Iterator<Item = &str> {
    answer.lines().map(str::trim).filter(|t| !t.is_empty() && !t.starts_with("```"))
}

/// Judges a step-1 answer: it must hold exactly one `action:` line and that
/// line must state the anchored action.
pub fn check_action_answer(answer: &str, anchor: MetaAction) -> Result<(), Problem> {
    let lines: Vec<&str> = content_lines(answer).filter(|l| line_key(l) == Some("action")).collect();
    let line = match lines.as_slice() {
        [] => return Err(Problem::Format("no `action:` line".into())),
        [one] => *one,
        _ => return Err(Problem::Format(format!("{} `action:` lines, expected one", lines.len()))),
    };
    match parse_output(line) {
        Ok(Output::Fast(a)) if a == anchor => Ok(()),
        Ok(_) => Err(Problem::ActionChanged(line.to_string())),
        Err(e) => Err(Problem::Format(format!("action line: {e}"))),
    }
}

/// Puts a step-2 answer into the inference order: its rationale lines, then
/// the anchored action line. An `action:` line in the answer is accepted only
/// when it restates the anchor; any other is a rejected answer, never a
/// relabelling.
pub fn assemble(rationale: &str, anchor: MetaAction) -> Result<String, Problem> {
    let mut lines = Vec::new();
    for line in content_lines(rationale) {
        if line_key(line) == Some("action") {
            match parse_output(line) {
                Ok(Output::Fast(a)) if a == anchor => continue,
                Ok(_) => return Err(Problem::ActionChanged(line.to_string())),
                Err(e) => return Err(Problem::Format(format!("action line: {e}"))),
            }
        }
        lines.push(line);
    }
    let action = anchor.to_string();
    lines.push(&action);
    Ok(lines.join("\n"))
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

/// The three fact lines the template expert writes an S-CoT over.
struct FactLines<'a> {
    environment: Environment,
    critical_objects: &'a [CriticalObject],
    lanes: Lanes,
}

/// The deterministic expert: writes the S-CoT from the filtered facts with
/// fixed rules, anchored on the trajectory's meta-action. Its facts are the
/// perception priors', so a re-ask has nothing to correct: where the anchored
/// action breaks a rule under those facts the engine drops the sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct TemplateExpert;

impl TemplateExpert {
    /// The S-CoT this expert writes for `action`.
    pub fn scot(&self, f: &EngineFacts, action: MetaAction) -> Scot {
        self.write(
            &FactLines { environment: f.environment, critical_objects: &f.critical_objects, lanes: f.lanes },
            action,
        )
    }

    /// The S-CoT this expert writes for `action` over the facts another S-CoT states (its
    /// environment, critical objects and lanes, kept as they are): the action-anchored
    /// annotation of a planner's own decoded facts, which trains the slow action to follow
    /// the logged action from what the planner believes it sees (docs/training.md).
    pub fn reanchor(&self, stated: &Scot, action: MetaAction) -> Scot {
        let facts = FactLines {
            environment: stated.environment,
            critical_objects: stated.critical_objects(),
            lanes: stated.lanes,
        };
        self.write(&facts, action)
    }

    fn write(&self, f: &FactLines<'_>, action: MetaAction) -> Scot {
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
        Scot::new(f.environment, f.critical_objects.to_vec(), f.lanes, intention, reasoning, action)
            .expect("at most 8 objects: the engine's selection and a parsed S-CoT both hold to it")
    }

    fn reasoning(&self, f: &FactLines<'_>, action: MetaAction) -> String {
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

    fn choose_action(&self, req: &AnnotationRequest, _reask: Option<&Reask>) -> Result<String, ExpertError> {
        Ok(req.facts.reference.to_string())
    }

    fn rationale(
        &self,
        req: &AnnotationRequest,
        action: MetaAction,
        _reask: Option<&Reask>,
    ) -> Result<String, ExpertError> {
        let scot = self.scot(&req.facts, action);
        Ok(scot.to_string().lines().take(5).collect::<Vec<_>>().join("\n"))
    }

    fn reask_can_help(&self) -> bool {
        false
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
        let step1 = t.choose_action(&r, None).unwrap();
        assert_eq!(check_action_answer(&step1, stop), Ok(()));
        let text = assemble(&t.rationale(&r, stop, None).unwrap(), stop).unwrap();
        let scot = parse_scot(&text).unwrap();
        assert_eq!(scot.action, stop);
        assert!(validate(&scot).is_empty(), "{:?}", validate(&scot).ids());
        assert!(text.lines().last().unwrap().starts_with("action:"), "reasoning before action");
    }

    #[test]
    fn template_keeps_the_anchor_and_its_facts_on_a_reask() {
        let keep = MetaAction::new(Lateral::Straight, Longitudinal::Keep);
        let r = req(facts(vec![], Signal::Red, keep));
        let t = TemplateExpert;
        let first = t.rationale(&r, keep, None).unwrap();
        let v = validate(&parse_scot(&assemble(&first, keep).unwrap()).unwrap());
        assert_eq!(v.ids(), vec!["right_of_way"]);
        let reask = Reask { previous: first.clone(), problem: Problem::Violations(v.ids()) };
        let again = t.rationale(&r, keep, Some(&reask)).unwrap();
        assert_eq!(again, first, "the template has nothing to correct");
        assert!(!t.reask_can_help());
        assert_eq!(parse_scot(&assemble(&again, keep).unwrap()).unwrap().action, keep);
    }

    #[test]
    fn an_answer_that_states_another_action_is_rejected_not_a_relabel() {
        let stop = MetaAction::new(Lateral::Straight, Longitudinal::Stop);
        let r = req(facts(vec![], Signal::Red, stop));
        let five = TemplateExpert.rationale(&r, stop, None).unwrap();
        // Restating the anchor is fine; changing it is not.
        let restated = format!("{five}\n{stop}");
        assert_eq!(assemble(&restated, stop).unwrap(), assemble(&five, stop).unwrap());
        let changed = format!("{five}\naction: lateral=straight; longitudinal=keep");
        assert_eq!(
            assemble(&changed, stop),
            Err(Problem::ActionChanged("action: lateral=straight; longitudinal=keep".into()))
        );
        assert!(matches!(assemble(&format!("{five}\naction: lateral=up"), stop), Err(Problem::Format(_))));
        // Step 1 likewise.
        assert_eq!(
            check_action_answer("action: lateral=left; longitudinal=stop", stop),
            Err(Problem::ActionChanged("action: lateral=left; longitudinal=stop".into()))
        );
        assert!(matches!(check_action_answer("I would stop.", stop), Err(Problem::Format(_))));
        assert!(matches!(check_action_answer(&format!("{stop}\n{stop}"), stop), Err(Problem::Format(_))));
        assert_eq!(check_action_answer(&format!("```\n{stop}\n```"), stop), Ok(()));
        assert_eq!(Problem::ActionChanged(String::new()).ids(), vec!["action_changed"]);
        assert!(Problem::Violations(vec!["right_of_way"]).feedback(stop).contains("cannot be changed"));
    }
}
