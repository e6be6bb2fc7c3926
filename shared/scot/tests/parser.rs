//! Parser tests: every vocabulary value is accepted, every kind of format
//! error is rejected with its reason, and the spec's leniencies hold.

mod common;

use common::{base, obj, BASE};
use dualpath_scot::{
    parse_output, parse_scot, Certainty, CurrentLane, Distance, Lighting, Motion, ObjectClass, Output,
    ParseError, ParseErrorKind as K, Region, Route, ScotValueError, SideLane, Signal, Verb, Visibility,
    Weather, Zone,
};

fn err(text: &str) -> ParseError {
    match parse_output(text) {
        Ok(o) => panic!("expected an error, parsed {o:?} from\n{text}"),
        Err(e) => e,
    }
}

#[test]
fn baseline_parses_and_writes_back_canonically() {
    let text = base().render();
    let scot = parse_scot(&text).unwrap();
    assert_eq!(scot.to_string(), text);
    assert_eq!(parse_output(&text).unwrap(), Output::Slow(scot));
}

#[test]
fn every_vocabulary_value_is_accepted() {
    fn each<T: std::fmt::Display + Copy>(all: &[T], body: impl Fn(&str) -> common::Text) {
        for v in all {
            let t = body(&v.to_string()).render();
            parse_scot(&t).unwrap_or_else(|e| panic!("{v}: {e}\n{t}"));
        }
    }
    each(Weather::ALL, |v| {
        base().env(&format!("weather={v}; lighting=day; visibility=good; signal=none; zone=none"))
    });
    each(Lighting::ALL, |v| {
        base().env(&format!("weather=clear; lighting={v}; visibility=good; signal=none; zone=none"))
    });
    each(Visibility::ALL, |v| {
        base().env(&format!("weather=clear; lighting=day; visibility={v}; signal=none; zone=none"))
    });
    each(Signal::ALL, |v| {
        base().env(&format!("weather=clear; lighting=day; visibility=good; signal={v}; zone=none"))
    });
    each(Zone::ALL, |v| {
        base().env(&format!("weather=clear; lighting=day; visibility=good; signal=none; zone={v}"))
    });
    each(SideLane::ALL, |v| base().lanes(&format!("left={v}; current=free; right={v}; route=keep")));
    each(CurrentLane::ALL, |v| base().lanes(&format!("left=none; current={v}; right=none; route=keep")));
    each(Route::ALL, |v| base().lanes(&format!("left=none; current=free; right=none; route={v}")));
    each(ObjectClass::ALL, |v| base().objects(&obj(v, "ego_path", "near", "static")));
    each(Region::ALL, |v| base().objects(&obj("vehicle", v, "near", "static")));
    each(Distance::ALL, |v| base().objects(&obj("vehicle", "ego_path", v, "static")));
    each(Motion::ALL, |v| base().objects(&obj("vehicle", "ego_path", "near", v)));
    each(Certainty::ALL, |v| {
        base().objects(&format!("vehicle(region=ego_path, distance=near, motion=static, certainty={v})"))
    });
    each(Verb::ALL, |v| base().intention(v));
    for a in dualpath_scot::MetaAction::all() {
        let line = a.to_string();
        assert_eq!(parse_output(&line).unwrap(), Output::Fast(a));
        parse_scot(&base().line(5, &line).render()).unwrap();
    }
}

#[test]
fn whitespace_crlf_and_blank_lines_are_accepted() {
    let text = "\r\n  \n  environment :weather = clear ;lighting=day;  visibility=good ; signal=none;zone=none  \r\n\r\n\
         critical_objects:vehicle ( region = ego_path , distance=near,motion=leading , certainty=certain ) ; cone(region=periphery,distance=far,motion=static,certainty=certain)\r\n\
         \tlanes: left=available;current=free;right=none;route=keep\r\n\
         intention:follow ,keep_lane\r\n\n\n\
         reasoning:   Follow the car.  \r\n\
         action:lateral=straight;longitudinal=keep\r\n\r\n  \n";
    let scot = parse_scot(text).unwrap();
    assert_eq!(scot.critical_objects().len(), 2);
    assert_eq!(scot.reasoning.as_str(), "Follow the car.");
    let fast = parse_output("\n\r\n action : lateral = left ; longitudinal = stop \r\n\n").unwrap();
    assert_eq!(fast.to_string(), "action: lateral=left; longitudinal=stop");
}

#[test]
fn every_format_error_is_rejected_with_its_reason() {
    let nine = vec![obj("cone", "periphery", "far", "static"); 9].join("; ");
    let eight = vec![obj("cone", "periphery", "far", "static"); 8].join("; ");
    let eight_ok = parse_scot(&base().objects(&eight).render());
    assert!(eight_ok.is_ok(), "eight objects are allowed");

    // (name, text, line, field, kind)
    let table: Vec<(&str, String, usize, &str, K)> = vec![
        ("empty", "\n \r\n".into(), 1, "", K::Empty),
        (
            "line order",
            base().line(1, BASE[2]).line(2, BASE[1]).render(),
            2,
            "critical_objects",
            K::LineOutOfOrder { expected: "critical_objects", found: "lanes" },
        ),
        (
            "upper-case line key",
            base().line(0, &BASE[0].replace("environment", "Environment")).render(),
            1,
            "environment",
            K::KeyNotLowercase("Environment".into()),
        ),
        (
            "upper-case pair key",
            base().env("Weather=clear; lighting=day; visibility=good; signal=none; zone=none").render(),
            1,
            "environment.weather",
            K::KeyNotLowercase("Weather".into()),
        ),
        (
            "unknown line key",
            base().line(3, "plan: keep_lane").render(),
            4,
            "intention",
            K::UnknownLineKey { found: "plan".into(), expected: "intention" },
        ),
        (
            "unknown pair key",
            base().lanes("left=none; middle=free; right=none; route=keep").render(),
            3,
            "lanes.current",
            K::UnknownPairKey { found: "middle".into(), expected: "current" },
        ),
        (
            "pair order",
            base().env("weather=clear; visibility=good; lighting=day; signal=none; zone=none").render(),
            1,
            "environment.lighting",
            K::PairOutOfOrder { expected: "lighting", found: "visibility" },
        ),
        (
            "duplicate pair",
            base().env("weather=clear; weather=rain; visibility=good; signal=none; zone=none").render(),
            1,
            "environment.lighting",
            K::DuplicatePairKey("weather"),
        ),
        (
            "missing pair",
            base().env("weather=clear; lighting=day; visibility=good; signal=none").render(),
            1,
            "environment.zone",
            K::MissingPair("zone"),
        ),
        (
            "extra pair",
            base().action("straight", "keep; speed=3").render(),
            6,
            "action",
            K::ExtraPair("speed=3".into()),
        ),
        (
            "no equals",
            base().lanes("left=none; current free; right=none; route=keep").render(),
            3,
            "lanes.current",
            K::MissingEquals("current free".into()),
        ),
        (
            "no value",
            base().lanes("left=none; current=; right=none; route=keep").render(),
            3,
            "lanes.current",
            K::MissingValue("current"),
        ),
        ("no colon", base().line(4, "reasoning because").render(), 5, "reasoning", K::MissingColon),
        ("empty objects body (0 objects)", base().objects("").render(), 2, "critical_objects", K::EmptyBody),
        ("nine objects", base().objects(&nine).render(), 2, "critical_objects", K::TooManyObjects(9)),
        (
            "trailing `;` in objects",
            base().objects(&format!("{};", obj("cone", "periphery", "far", "static"))).render(),
            2,
            "critical_objects[2]",
            K::EmptyItem,
        ),
        (
            "doubled `;` in environment",
            base().env("weather=clear;; lighting=day; visibility=good; signal=none; zone=none").render(),
            1,
            "environment.lighting",
            K::EmptyItem,
        ),
        ("empty verb", base().intention("keep_lane,").render(), 4, "intention", K::EmptyItem),
        (
            "object without parentheses",
            base().objects("vehicle region=ego_path").render(),
            2,
            "critical_objects[1]",
            K::ObjectSyntax("no `(` after the class"),
        ),
        (
            "object without closing parenthesis",
            base()
                .objects("vehicle(region=ego_path, distance=near, motion=static, certainty=certain")
                .render(),
            2,
            "critical_objects[1]",
            K::ObjectSyntax("no closing `)`"),
        ),
        (
            "text after object",
            base().objects(&format!("{} now", obj("cone", "periphery", "far", "static"))).render(),
            2,
            "critical_objects[1]",
            K::ObjectSyntax("text after `)`"),
        ),
        (
            "object keys out of order",
            base().objects("cone(distance=far, region=periphery, motion=static, certainty=certain)").render(),
            2,
            "critical_objects[1].region",
            K::PairOutOfOrder { expected: "region", found: "distance" },
        ),
        (
            "object missing certainty",
            base().objects("cone(region=periphery, distance=far, motion=static)").render(),
            2,
            "critical_objects[1].certainty",
            K::MissingPair("certainty"),
        ),
        (
            "duplicate verb",
            base().intention("stop, stop").render(),
            4,
            "intention",
            K::Value(ScotValueError::DuplicateVerb(Verb::Stop)),
        ),
        (
            "two lateral verbs",
            base().intention("keep_lane, change_left").render(),
            4,
            "intention",
            K::Value(ScotValueError::SameKindVerbs { first: Verb::KeepLane, second: Verb::ChangeLeft }),
        ),
        (
            "three verbs",
            base().intention("keep_lane, stop, yield").render(),
            4,
            "intention",
            K::Value(ScotValueError::TooManyVerbs(3)),
        ),
        ("empty reasoning (0 characters)", base().reasoning("").render(), 5, "reasoning", K::EmptyBody),
        (
            "301-character reasoning",
            base().reasoning(&"a".repeat(301)).render(),
            5,
            "reasoning",
            K::Value(ScotValueError::ReasoningTooLong(301)),
        ),
        (
            "301 characters of two bytes each",
            base().reasoning(&"é".repeat(301)).render(),
            5,
            "reasoning",
            K::Value(ScotValueError::ReasoningTooLong(301)),
        ),
        ("text after action", format!("{}\n\nthanks", base().render()), 8, "", K::TextAfterAction),
        (
            "text after a fast action line",
            "action: lateral=left; longitudinal=keep\nreasoning: because".into(),
            2,
            "",
            K::TextAfterAction,
        ),
        ("missing final line", BASE[..5].join("\n"), 6, "action", K::MissingLine("action")),
    ];
    for (name, text, line, field, kind) in table {
        let e = err(&text);
        assert_eq!((e.line, e.field.as_str(), &e.kind), (line, field, &kind), "{name}: {e}\n{text}");
        assert!(!e.to_string().contains('\n'), "{name}: one-line reason");
    }
}

#[test]
fn unknown_values_name_the_field_and_the_choices() {
    let e = err(&base().objects(&obj("vehicle", "sidewalk", "near", "static")).render());
    assert_eq!(e.field, "critical_objects[1].region");
    assert_eq!(
        e.to_string(),
        "line 2 (critical_objects[1].region): unknown region value `sidewalk`; \
         expected one of: ego_path, left_lane, right_lane, periphery"
    );
    let e = err(&base().env("weather=Clear; lighting=day; visibility=good; signal=none; zone=none").render());
    assert!(matches!(e.kind, K::UnknownValue(_)), "values are case-sensitive: {e}");
    let e = err(&base()
        .objects("none; cone(region=periphery, distance=far, motion=static, certainty=certain)")
        .render());
    assert_eq!(e.kind, K::ObjectSyntax("`none` cannot be combined with objects"));
    let e = err(&base().intention("brake").render());
    assert!(e.to_string().starts_with("line 4 (intention): unknown intention verb value `brake`"), "{e}");
}

#[test]
fn reasoning_limits_are_counted_in_characters() {
    assert!(parse_scot(&base().reasoning(&"é".repeat(300)).render()).is_ok());
    assert!(parse_scot(&base().reasoning(&"漢".repeat(300)).render()).is_ok());
    assert!(parse_scot(&base().reasoning("x").render()).is_ok());
    // Colons and separators inside the reasoning are text.
    let s = parse_scot(&base().reasoning("note: a=b; c, (d)").render()).unwrap();
    assert_eq!(s.reasoning.as_str(), "note: a=b; c, (d)");
}

#[test]
fn fast_output_is_not_a_scot() {
    let e = parse_scot("action: lateral=straight; longitudinal=keep").unwrap_err();
    assert_eq!(e.kind, K::LineOutOfOrder { expected: "environment", found: "action" });
}
