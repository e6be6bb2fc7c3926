//! Action-anchored labels over a planner's own facts.
//!
//! Teacher forcing trains the slow action on the label's true facts, so at run time it
//! follows the facts the planner itself decoded, right or wrong. Re-anchoring keeps the
//! planner's decoded `environment`, `critical_objects` and `lanes` lines as they are and
//! writes the intention, reasoning and action with the template expert for the logged
//! action, exactly as the engine annotates (the action is never changed). A re-anchored
//! S-CoT that breaks a rule under the planner's facts is dropped, as the engine drops an
//! anchor that breaks a rule under its own facts, so training on these labels never
//! teaches an inconsistent answer.

use dualpath_scot::{parse_output, validate, Label, Output, Violations};

use crate::expert::TemplateExpert;

/// What re-anchoring one decoded output gave.
#[derive(Debug, Clone, PartialEq)]
pub enum Reanchored {
    /// The label with the planner's facts and the logged action's rationale.
    Label(Label),
    /// The output is a fast answer (one action line): there are no facts to keep.
    FastOutput,
    /// The output is not a valid S-CoT; the reason.
    Unparseable(String),
    /// The re-anchored S-CoT breaks these rules under the planner's facts.
    BreaksRules(Violations),
}

/// Re-anchors the planner's decoded `output` for the frame of `label` on the label's
/// (logged) action; `label.complex` is kept.
pub fn reanchor(label: &Label, output: &str) -> Reanchored {
    let stated = match parse_output(output) {
        Ok(Output::Slow(scot)) => scot,
        Ok(Output::Fast(_)) => return Reanchored::FastOutput,
        Err(e) => return Reanchored::Unparseable(e.to_string()),
    };
    let scot = TemplateExpert.reanchor(&stated, label.action);
    let violations = validate(&scot);
    if !violations.is_empty() {
        return Reanchored::BreaksRules(violations);
    }
    Reanchored::Label(Label {
        id: label.id.clone(),
        complex: label.complex,
        action: label.action,
        scot: Some(scot),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dualpath_scot::{parse_scot, Lateral, Longitudinal, MetaAction, Rule};

    const STATED: &str =
        "environment: weather=clear; lighting=day; visibility=good; signal=none; zone=none\n\
        critical_objects: vehicle(region=left_lane, distance=near, motion=leading, certainty=certain)\n\
        lanes: left=conditional; current=free; right=none; route=keep\n\
        intention: keep_lane, accelerate\n\
        reasoning: The road ahead is clear, so we keep lane and accelerate.\n\
        action: lateral=straight; longitudinal=accelerate";

    fn label(action: MetaAction) -> Label {
        // The truth differs from what the planner stated (a truck on the path, a red light).
        let truth = "environment: weather=clear; lighting=day; visibility=good; signal=red; zone=none\n\
            critical_objects: truck(region=ego_path, distance=near, motion=static, certainty=certain)\n\
            lanes: left=available; current=occupied; right=none; route=keep\n\
            intention: keep_lane, stop\n\
            reasoning: The light governing our lane is red, so we keep lane and stop.\n\
            action: lateral=straight; longitudinal=stop";
        let scot = parse_scot(truth).unwrap().with_action(action);
        Label { id: "f1".into(), complex: true, action, scot: Some(scot) }
    }

    #[test]
    fn keeps_the_planners_facts_and_the_logged_action() {
        let decel = MetaAction::new(Lateral::Straight, Longitudinal::Decelerate);
        let Reanchored::Label(out) = reanchor(&label(decel), STATED) else { panic!("not re-anchored") };
        let scot = out.scot.unwrap();
        let stated = parse_scot(STATED).unwrap();
        assert_eq!(scot.environment, stated.environment, "the planner's environment, not the truth's");
        assert_eq!(scot.critical_objects(), stated.critical_objects());
        assert_eq!(scot.lanes, stated.lanes);
        assert_eq!(scot.action, decel);
        assert_eq!(out.action, decel);
        assert_eq!(scot.intention.to_string(), "keep_lane, decelerate");
        assert!(
            scot.reasoning.as_str().ends_with("so we keep lane and decelerate."),
            "{}",
            scot.reasoning.as_str()
        );
    }

    #[test]
    fn an_anchor_that_breaks_a_rule_under_the_planners_facts_is_dropped() {
        // A red light the planner states (wrongly or not) forbids the logged `accelerate`.
        let red = STATED.replace("signal=none", "signal=red");
        let go = MetaAction::new(Lateral::Straight, Longitudinal::Accelerate);
        match reanchor(&label(go), &red) {
            Reanchored::BreaksRules(v) => assert!(v.contains(Rule::RightOfWay), "{:?}", v.ids()),
            other => panic!("expected a rule break, got {other:?}"),
        }
    }

    #[test]
    fn fast_and_broken_outputs_are_told_apart() {
        let keep = MetaAction::new(Lateral::Straight, Longitudinal::Keep);
        assert_eq!(
            reanchor(&label(keep), "action: lateral=straight; longitudinal=keep"),
            Reanchored::FastOutput
        );
        assert!(matches!(reanchor(&label(keep), "environment: weather=sunny"), Reanchored::Unparseable(_)));
    }
}
