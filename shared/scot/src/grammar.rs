//! The S-CoT output format as Lark grammars, for decoders that sample only tokens the
//! format allows (the `llguidance` dialect of Lark: JSON-escaped string literals,
//! `/regex/` terminals, `start` as the top rule).
//!
//! Every word comes from [`crate::vocab`], so a grammar cannot drift from the parser.
//! The grammars accept the *canonical* spelling only (the one `Display` writes and the
//! training labels use: one space after `:` and after `;` and `,`, no blank lines), a
//! subset of what [`crate::parse_output`] accepts, so every accepted text parses.
//!
//! [`rule_safe_rest`] adds the nine rules: once the scene facts are written,
//! the rest of the output may only name an intention for which some meta-action passes
//! every rule, and then only such an action.

use std::collections::BTreeMap;
use std::fmt::Write;

use crate::types::{Intention, MetaAction, Scot, MAX_CRITICAL_OBJECTS, MAX_REASONING_CHARS};
use crate::validate::{intention_allows, scene_violations};
use crate::vocab::*;

/// A Lark string literal (JSON escaping, as the dialect reads it).
fn lit(s: &str) -> String {
    serde_json::to_string(s).expect("a string serializes")
}

/// `name: "a" | "b" | ...` over a vocabulary's spellings.
fn choice_rule(out: &mut String, name: &str, words: &[&str]) {
    let alts: Vec<String> = words.iter().map(|w| lit(w)).collect();
    writeln!(out, "{name}: {}", alts.join(" | ")).expect("writing to a String");
}

/// The fast output, `action: lateral=<l>; longitudinal=<l>`, and nothing after it.
pub fn fast_output() -> String {
    let mut g = String::from("start: action_line\n");
    action_rules(&mut g);
    g
}

/// The six-line slow output (an S-CoT), in canonical spelling, and nothing after it.
pub fn slow_output() -> String {
    let mut g = String::new();
    g.push_str(
        "start: environment_line \"\\n\" objects_line \"\\n\" lanes_line \"\\n\" intention_line \"\\n\" reasoning_line \"\\n\" action_line\n",
    );
    fact_rules(&mut g);
    writeln!(g, "intention_line: \"intention: \" intention").expect("writing to a String");
    intention_rules(&mut g);
    reasoning_rules(&mut g);
    action_rules(&mut g);
    g
}

/// How many lines of a slow output state the scene facts (environment, critical
/// objects, lanes); [`rule_safe_rest`] takes over after them.
pub const FACT_LINES: usize = 3;

/// The rest of a slow output after its fact lines (from `intention:` on), restricted
/// by the nine rules: an intention line naming only verb lists for which at least one
/// meta-action passes all nine rules (section 4 of the contract) in these facts, a
/// reasoning line, and an action line naming only the actions that pass all nine rules
/// with that intention. `facts` is the S-CoT the fact lines parse to (its intention,
/// reasoning and action are ignored).
///
/// The text depends only on which actions pass with which intention, so equal texts
/// can share one compiled grammar. It constrains the intention and the action, not the
/// reasoning's form: it is meant to run beside [`slow_output`], a token being allowed when
/// both allow it, and their intersection is what every property test checks.
///
/// Returns `None` when no (intention, action) pair passes: the facts alone break a
/// rule whatever is decided (the caller keeps the plain format grammar and the
/// validation gate decides).
pub fn rule_safe_rest(facts: &Scot) -> Option<String> {
    rule_safe(None, &scene_compliant(facts))
}

/// The meta-actions that break none of the eight scene rules in `facts`.
fn scene_compliant(facts: &Scot) -> Vec<MetaAction> {
    MetaAction::all().filter(|&a| scene_violations(facts, a).is_empty()).collect()
}

/// As [`rule_safe_rest`], for the whole output: `facts_text` (the three fact lines, each
/// ending in `\n`, exactly as decoded) literally, then the rule-safe rest. For a decoder
/// whose last token runs past the end of the fact lines.
pub fn rule_safe_slow_output(facts_text: &str, facts: &Scot) -> Option<String> {
    rule_safe(Some(facts_text), &scene_compliant(facts))
}

/// All nine rules are the eight scene rules, which read the facts and the action (run once
/// per action, `scene_ok`), and `intention_action`, run here per (intention, action).
fn rule_safe(facts_text: Option<&str>, scene_ok: &[MetaAction]) -> Option<String> {
    // In `MetaAction::all` order whatever the caller's: equal sets give equal texts.
    let scene_ok: Vec<MetaAction> = MetaAction::all().filter(|a| scene_ok.contains(a)).collect();
    // Intention lists grouped by the set of actions that pass with them.
    let mut by_actions: BTreeMap<Vec<String>, Vec<String>> = BTreeMap::new();
    for intention in all_intentions() {
        let passing: Vec<String> =
            scene_ok.iter().filter(|&&a| intention_allows(&intention, a)).map(|a| a.to_string()).collect();
        if !passing.is_empty() {
            by_actions.entry(passing).or_default().push(intention.to_string());
        }
    }
    if by_actions.is_empty() {
        return None;
    }
    let mut g = String::new();
    let alts: Vec<String> = (0..by_actions.len()).map(|i| format!("safe_{i}")).collect();
    let prefix = facts_text.map(|t| format!("{} ", lit(t))).unwrap_or_default();
    writeln!(g, "start: {prefix}({})", alts.join(" | ")).expect("writing to a String");
    for (i, (actions, intentions)) in by_actions.iter().enumerate() {
        let intentions: Vec<String> = intentions.iter().map(|s| lit(s)).collect();
        let actions: Vec<String> = actions.iter().map(|s| lit(s)).collect();
        writeln!(
            g,
            "safe_{i}: \"intention: \" ({}) \"\\n\" reasoning_line \"\\n\" ({})",
            intentions.join(" | "),
            actions.join(" | ")
        )
        .expect("writing to a String");
    }
    // The reasoning's length and trimming stay with the format grammar, which a decoder
    // runs beside this one (the allowed tokens are those both allow): here any one line.
    // A bounded count here would be a second, cold copy of the format grammar's costliest
    // lexer state for every rule-safe shape.
    g.push_str("reasoning_line: \"reasoning: \" REASONING_ANY\nREASONING_ANY: /[^\\r\\n]+/\n");
    Some(g)
}

/// Every intention the format allows: one verb, or two of different kinds in either order.
pub fn all_intentions() -> impl Iterator<Item = Intention> {
    let singles = Verb::ALL.iter().map(|&v| Intention::new([v]));
    let pairs = Verb::ALL.iter().flat_map(|&a| Verb::ALL.iter().map(move |&b| Intention::new([a, b])));
    singles.chain(pairs).filter_map(Result::ok)
}

/// `name: "<prefix>f1=" r1 "<sep>f2=" r2 ... "<suffix>"`, one `key=value` pair per field in
/// the contract's order, and a choice rule per value vocabulary (once each).
fn pairs_rule(
    g: &mut String,
    name: &str,
    prefix: &str,
    sep: &str,
    suffix: &str,
    fields: &[(&str, &str, &[&str])],
) {
    let mut body = String::new();
    for (i, (key, rule, _)) in fields.iter().enumerate() {
        let lead = if i == 0 { prefix.to_string() } else { sep.to_string() };
        write!(body, "{} {rule} ", lit(&format!("{lead}{key}="))).expect("writing to a String");
    }
    if !suffix.is_empty() {
        body.push_str(&lit(suffix));
    }
    writeln!(g, "{name}: {}", body.trim_end()).expect("writing to a String");
    let mut seen = Vec::new();
    for (_, rule, words) in fields {
        if !seen.contains(rule) {
            seen.push(*rule);
            choice_rule(g, rule, words);
        }
    }
}

fn fact_rules(g: &mut String) {
    pairs_rule(
        g,
        "environment_line",
        "environment: ",
        "; ",
        "",
        &[
            ("weather", "weather", Weather::NAMES),
            ("lighting", "lighting", Lighting::NAMES),
            ("visibility", "visibility", Visibility::NAMES),
            ("signal", "signal", Signal::NAMES),
            ("zone", "zone", Zone::NAMES),
        ],
    );
    // `none`, or 1..=MAX_CRITICAL_OBJECTS objects: objects_n is one object and at most
    // n - 1 more.
    writeln!(g, "objects_line: \"critical_objects: \" (\"none\" | objects_{MAX_CRITICAL_OBJECTS})")
        .expect("writing to a String");
    writeln!(g, "objects_1: object").expect("writing to a String");
    for n in 2..=MAX_CRITICAL_OBJECTS {
        writeln!(g, "objects_{n}: object (\"; \" objects_{})?", n - 1).expect("writing to a String");
    }
    writeln!(g, "object: object_class object_fields").expect("writing to a String");
    choice_rule(g, "object_class", ObjectClass::NAMES);
    pairs_rule(
        g,
        "object_fields",
        "(",
        ", ",
        ")",
        &[
            ("region", "region", Region::NAMES),
            ("distance", "distance", Distance::NAMES),
            ("motion", "motion", Motion::NAMES),
            ("certainty", "certainty", Certainty::NAMES),
        ],
    );
    pairs_rule(
        g,
        "lanes_line",
        "lanes: ",
        "; ",
        "",
        &[
            ("left", "side_lane", SideLane::NAMES),
            ("current", "current_lane", CurrentLane::NAMES),
            ("right", "side_lane", SideLane::NAMES),
            ("route", "route", Route::NAMES),
        ],
    );
}

fn intention_rules(g: &mut String) {
    let of_kind = |kind: VerbKind| -> Vec<&'static str> {
        Verb::ALL.iter().filter(|v| v.kind() == kind).map(|v| v.as_str()).collect()
    };
    g.push_str(
        "intention: lateral_verb (\", \" longitudinal_verb)? | longitudinal_verb (\", \" lateral_verb)?\n",
    );
    choice_rule(g, "lateral_verb", &of_kind(VerbKind::Lateral));
    choice_rule(g, "longitudinal_verb", &of_kind(VerbKind::Longitudinal));
}

fn reasoning_rules(g: &mut String) {
    // 1..=300 characters, no line break, no whitespace at either end (the parser trims
    // the line; `Reasoning::new` refuses untrimmed text).
    writeln!(
        g,
        "reasoning_line: \"reasoning: \" REASONING\nREASONING: /\\S([^\\r\\n]{{0,{}}}\\S)?/",
        MAX_REASONING_CHARS - 2
    )
    .expect("writing to a String");
}

fn action_rules(g: &mut String) {
    pairs_rule(
        g,
        "action_line",
        "action: ",
        "; ",
        "",
        &[("lateral", "lateral", Lateral::NAMES), ("longitudinal", "longitudinal", Longitudinal::NAMES)],
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{parse_scot, validate};

    #[test]
    fn every_vocabulary_word_is_in_the_slow_grammar() {
        let g = slow_output();
        for words in
            [Weather::NAMES, Signal::NAMES, ObjectClass::NAMES, Motion::NAMES, SideLane::NAMES, Verb::NAMES]
        {
            for w in words {
                assert!(g.contains(&lit(w)), "{w} missing");
            }
        }
    }

    #[test]
    fn all_intentions_are_the_valid_verb_lists() {
        let n = Verb::ALL.len();
        let lateral = Verb::ALL.iter().filter(|v| v.kind() == VerbKind::Lateral).count();
        assert_eq!(all_intentions().count(), n + 2 * lateral * (n - lateral));
    }

    #[test]
    fn rule_safe_pairs_are_exactly_those_the_validator_passes() {
        let text = "environment: weather=fog; lighting=night; visibility=poor; signal=none; zone=merge\n\
             critical_objects: cyclist(region=ego_path, distance=far, motion=leading, certainty=certain)\n\
             lanes: left=available; current=occupied; right=blocked; route=left\n\
             intention: keep_lane\nreasoning: x\naction: lateral=straight; longitudinal=keep";
        let facts = parse_scot(text).unwrap();
        let g = rule_safe_rest(&facts).unwrap();
        for intention in all_intentions() {
            for action in MetaAction::all() {
                let mut s = facts.clone().with_action(action);
                s.intention = intention;
                let named = g.lines().any(|l| {
                    l.contains(&lit(&intention.to_string())) && l.contains(&lit(&action.to_string()))
                });
                assert_eq!(named, validate(&s).is_empty(), "{intention} / {action}");
            }
        }
    }

    #[test]
    fn rule_safe_grammar_names_only_passing_pairs() {
        let facts = parse_scot(
            "environment: weather=clear; lighting=day; visibility=good; signal=red; zone=none\n\
             critical_objects: none\n\
             lanes: left=none; current=free; right=available; route=keep\n\
             intention: keep_lane\nreasoning: x\naction: lateral=straight; longitudinal=keep",
        )
        .unwrap();
        let g = rule_safe_slow_output("facts\n", &facts).unwrap();
        // A red light: only stop passes; no left (none); accelerate never appears.
        assert!(g.contains(&lit("action: lateral=straight; longitudinal=stop")));
        assert!(g.contains(&lit("action: lateral=right; longitudinal=stop")));
        assert!(!g.contains("longitudinal=keep"));
        assert!(!g.contains("lateral=left"));
        assert!(!g.contains(&lit("accelerate")));
        assert!(!g.contains(&lit("change_left")));
        assert!(g.starts_with(&format!("start: {} (", lit("facts\n"))));
        let rest = rule_safe_rest(&facts).unwrap();
        let mut reversed = scene_compliant(&facts);
        reversed.reverse();
        assert_eq!(rule_safe(None, &reversed).unwrap(), rest, "the text names the set, not its order");
        assert_eq!(rest, g.replacen(&format!("{} ", lit("facts\n")), "", 1));
    }
}
