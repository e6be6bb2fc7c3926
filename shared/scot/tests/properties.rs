//! Property tests: valid S-CoT round-trips through the writer and the parser,
//! arbitrary text never panics the parser, and the metrics agree with a direct
//! count over what was generated.

use dualpath_scot::*;
use proptest::prelude::*;

fn pick<T: Copy + std::fmt::Debug + 'static>(all: &'static [T]) -> impl Strategy<Value = T> {
    proptest::sample::select(all)
}

fn object() -> impl Strategy<Value = CriticalObject> {
    (pick(ObjectClass::ALL), pick(Region::ALL), pick(Distance::ALL), pick(Motion::ALL), pick(Certainty::ALL))
        .prop_map(|(class, region, distance, motion, certainty)| CriticalObject {
            class,
            region,
            distance,
            motion,
            certainty,
        })
}

fn intention() -> impl Strategy<Value = Intention> {
    let lateral: Vec<Verb> = Verb::ALL.iter().copied().filter(|v| v.kind() == VerbKind::Lateral).collect();
    let longitudinal: Vec<Verb> =
        Verb::ALL.iter().copied().filter(|v| v.kind() == VerbKind::Longitudinal).collect();
    (
        proptest::option::of(proptest::sample::select(lateral)),
        proptest::option::of(proptest::sample::select(longitudinal)),
        any::<bool>(),
    )
        .prop_filter_map("at least one verb", |(a, b, swap)| {
            let mut verbs: Vec<Verb> = a.into_iter().chain(b).collect();
            if swap {
                verbs.reverse();
            }
            Intention::new(verbs).ok()
        })
}

fn reasoning() -> impl Strategy<Value = Reasoning> {
    "[a-zA-Z0-9 ,.;:=()éß漢\t-]{1,300}".prop_filter_map("trimmed", |s| Reasoning::new(s).ok())
}

fn action() -> impl Strategy<Value = MetaAction> {
    (pick(Lateral::ALL), pick(Longitudinal::ALL)).prop_map(|(l, g)| MetaAction::new(l, g))
}

fn scot() -> impl Strategy<Value = Scot> {
    let env =
        (pick(Weather::ALL), pick(Lighting::ALL), pick(Visibility::ALL), pick(Signal::ALL), pick(Zone::ALL))
            .prop_map(|(weather, lighting, visibility, signal, zone)| Environment {
                weather,
                lighting,
                visibility,
                signal,
                zone,
            });
    let lanes = (pick(SideLane::ALL), pick(CurrentLane::ALL), pick(SideLane::ALL), pick(Route::ALL))
        .prop_map(|(left, current, right, route)| Lanes { left, current, right, route });
    (env, proptest::collection::vec(object(), 0..=8), lanes, intention(), reasoning(), action())
        .prop_map(|(e, o, l, i, r, a)| Scot::new(e, o, l, i, r, a).unwrap())
}

/// Rewrites canonical text with the whitespace the spec allows: spaces around
/// separators (not inside the reasoning), CRLF, indentation and blank lines.
fn noisy(text: &str, seed: u8) -> String {
    let mut out = String::from(if seed & 1 == 1 { "\r\n  \n" } else { "" });
    for line in text.split('\n') {
        let line = if line.starts_with("reasoning:") {
            line.replacen(':', " :   ", 1)
        } else {
            let mut l = String::new();
            for c in line.chars() {
                match c {
                    ':' | ';' | ',' | '=' | '(' | ')' => {
                        l.push_str(if seed & 2 == 2 { " " } else { "\t" });
                        l.push(c);
                        l.push(' ');
                    }
                    ' ' => {}
                    c => l.push(c),
                }
            }
            l
        };
        out.push_str("  ");
        out.push_str(&line);
        out.push_str(if seed & 4 == 4 { " \r\n" } else { "\n\n" });
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn written_scot_parses_back(s in scot(), seed in any::<u8>()) {
        let text = s.to_string();
        prop_assert_eq!(parse_scot(&text).unwrap(), s.clone());
        prop_assert_eq!(parse_output(&text).unwrap(), Output::Slow(s.clone()));
        prop_assert_eq!(parse_scot(&noisy(&text, seed)).unwrap(), s.clone());
        // JSON round-trip of the typed value as well.
        let json = serde_json::to_string(&s).unwrap();
        prop_assert_eq!(serde_json::from_str::<Scot>(&json).unwrap(), s);
    }

    #[test]
    fn written_fast_output_parses_back(a in action()) {
        prop_assert_eq!(parse_output(&a.to_string()).unwrap(), Output::Fast(a));
    }

    #[test]
    fn arbitrary_text_never_panics(text in "\\PC*") {
        let _ = parse_output(&text);
        let _ = check_output(&text);
    }

    #[test]
    fn mutated_valid_text_never_panics(s in scot(), cut in any::<prop::sample::Index>(), insert in "[\\PC\n]{0,3}") {
        let mut chars: Vec<char> = s.to_string().chars().collect();
        let at = cut.index(chars.len());
        chars.splice(at..at + 1, insert.chars());
        let mutated: String = chars.into_iter().collect();
        if let Ok(Output::Slow(parsed)) = parse_output(&mutated) {
            // Whatever parses must write back to something that parses to the same value.
            prop_assert_eq!(parse_scot(&parsed.to_string()).unwrap(), parsed);
        }
    }
}

/// What the generator decided for one sample, known without parsing.
#[derive(Debug, Clone)]
enum Generated {
    Missing,
    Garbage(DecodePath),
    Fast(DecodePath, MetaAction),
    Slow(DecodePath, Scot),
}

fn route() -> impl Strategy<Value = DecodePath> {
    pick(DecodePath::ALL)
}

fn generated() -> impl Strategy<Value = Generated> {
    prop_oneof![
        Just(Generated::Missing),
        route().prop_map(Generated::Garbage),
        (route(), action()).prop_map(|(r, a)| Generated::Fast(r, a)),
        (route(), scot()).prop_map(|(r, s)| Generated::Slow(r, s)),
    ]
}

fn sample() -> impl Strategy<Value = (bool, Scot, Generated, Option<f64>)> {
    (any::<bool>(), scot(), generated(), proptest::option::of(0.0f64..2000.0))
}

fn close(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(a), Some(b)) => (a - b).abs() < 1e-9,
        _ => false,
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn metrics_agree_with_a_direct_count(samples in proptest::collection::vec(sample(), 0..40)) {
        let mut labels = Vec::new();
        let mut predictions = Vec::new();
        for (i, (complex, reference, generated, latency)) in samples.iter().enumerate() {
            let id = format!("s{i}");
            labels.push(Label { id: id.clone(), complex: *complex, action: reference.action, scot: Some(reference.clone()) });
            let (route, output) = match generated {
                Generated::Missing => continue,
                Generated::Garbage(r) => (*r, "I think we should go.".to_owned()),
                Generated::Fast(r, a) => (*r, a.to_string()),
                Generated::Slow(r, s) => (*r, s.to_string()),
            };
            predictions.push(Prediction { id, route, p_complex: None, output, latency_ms: *latency });
        }
        predictions.push(Prediction { id: "nobody".into(), route: DecodePath::Slow, p_complex: None, output: String::new(), latency_ms: Some(1.0) });
        let report = evaluate(&labels, &predictions, 3);

        let n = samples.len();
        let predicted = |g: &Generated| match g {
            Generated::Fast(_, a) => Some(*a),
            Generated::Slow(_, s) => Some(s.action),
            _ => None,
        };
        let route_of = |g: &Generated| match g {
            Generated::Missing => DecodePath::Fast,
            Generated::Garbage(r) | Generated::Fast(r, _) | Generated::Slow(r, _) => *r,
        };
        let frac = |num: usize, den: usize| (den > 0).then(|| num as f64 / den as f64);

        let correct = samples.iter().filter(|(_, r, g, _)| predicted(g) == Some(r.action)).count();
        prop_assert!(close(report.planning_accuracy, frac(correct, n)));

        for (value, got) in [
            (Lateral::Straight, report.lateral_f1.straight),
            (Lateral::Left, report.lateral_f1.left),
            (Lateral::Right, report.lateral_f1.right),
        ] {
            let tp = samples.iter().filter(|(_, r, g, _)| r.action.lateral == value && predicted(g).map(|a| a.lateral) == Some(value)).count();
            let fp = samples.iter().filter(|(_, r, g, _)| r.action.lateral != value && predicted(g).map(|a| a.lateral) == Some(value)).count();
            let fn_ = samples.iter().filter(|(_, r, g, _)| r.action.lateral == value && predicted(g).map(|a| a.lateral) != Some(value)).count();
            prop_assert!(close(got, frac(2 * tp, 2 * tp + fp + fn_)), "{value}");
        }
        for (value, got) in [
            (Longitudinal::Keep, report.longitudinal_f1.keep),
            (Longitudinal::Accelerate, report.longitudinal_f1.accelerate),
            (Longitudinal::Decelerate, report.longitudinal_f1.decelerate),
            (Longitudinal::Stop, report.longitudinal_f1.stop),
        ] {
            let p = |g: &Generated| predicted(g).map(|a| a.longitudinal);
            let tp = samples.iter().filter(|(_, r, g, _)| r.action.longitudinal == value && p(g) == Some(value)).count();
            let fp = samples.iter().filter(|(_, r, g, _)| r.action.longitudinal != value && p(g) == Some(value)).count();
            let fn_ = samples.iter().filter(|(_, r, g, _)| r.action.longitudinal == value && p(g) != Some(value)).count();
            prop_assert!(close(got, frac(2 * tp, 2 * tp + fp + fn_)), "{value}");
        }

        let complex: Vec<_> = samples.iter().filter(|(c, ..)| *c).collect();
        let passing = |g: &Generated| matches!(g, Generated::Slow(_, s) if validate(s).is_empty());
        let slow_complex: Vec<_> = complex.iter().filter(|(_, _, g, _)| route_of(g) == DecodePath::Slow).collect();
        prop_assert!(close(report.lcs, frac(slow_complex.iter().filter(|(_, _, g, _)| passing(g)).count(), slow_complex.len())));
        prop_assert!(close(report.lcs_strict, frac(complex.iter().filter(|(_, _, g, _)| passing(g)).count(), complex.len())));

        // F1_per by explicit item sets (strings), not the bitset.
        let items = |s: &Scot| -> std::collections::BTreeSet<String> {
            let e = &s.environment;
            let l = &s.lanes;
            let mut set: std::collections::BTreeSet<String> = [
                format!("env:weather={}", e.weather), format!("env:lighting={}", e.lighting),
                format!("env:visibility={}", e.visibility), format!("env:signal={}", e.signal),
                format!("env:zone={}", e.zone), format!("lane:left={}", l.left),
                format!("lane:current={}", l.current), format!("lane:right={}", l.right),
            ].into_iter().collect();
            set.extend(s.critical_objects().iter().map(|o| format!("obj:{}@{}", o.class, o.region)));
            set
        };
        let f1_sum: f64 = complex.iter().map(|(_, r, g, _)| match g {
            Generated::Slow(_, s) => {
                let (p, q) = (items(s), items(r));
                2.0 * p.intersection(&q).count() as f64 / (p.len() + q.len()) as f64
            }
            _ => 0.0,
        }).sum();
        prop_assert!(close(report.f1_per, (!complex.is_empty()).then(|| f1_sum / complex.len() as f64)));

        let tp = complex.iter().filter(|(_, _, g, _)| route_of(g) == DecodePath::Slow).count();
        let fn_ = complex.len() - tp;
        let fp = samples.iter().filter(|(c, _, g, _)| !*c && route_of(g) == DecodePath::Slow).count();
        prop_assert!(close(report.routing.f1, frac(2 * tp, 2 * tp + fp + fn_)));
        prop_assert!(close(report.routing.fnr, frac(fn_, tp + fn_)));
        prop_assert!(close(report.routing.precision, frac(tp, tp + fp)));
        prop_assert!(close(report.routing.recall, frac(tp, tp + fn_)));
        prop_assert!(close(report.routing.slow_share, frac(tp + fp, n)));

        let lat: Vec<f64> = samples.iter().filter(|(_, _, g, _)| !matches!(g, Generated::Missing)).filter_map(|(.., l)| *l).collect();
        prop_assert_eq!(report.latency_ms.all.as_ref().map(|s| s.max), lat.iter().copied().reduce(f64::max));
        prop_assert!(close(report.latency_ms.all.as_ref().map(|s| s.mean), (!lat.is_empty()).then(|| lat.iter().sum::<f64>() / lat.len() as f64)));

        prop_assert_eq!(report.samples, n);
        prop_assert_eq!(report.missing_predictions, samples.iter().filter(|(_, _, g, _)| matches!(g, Generated::Missing)).count());
        prop_assert_eq!(report.unknown_ids, 1);
        prop_assert_eq!(report.skipped_lines, 3);
    }
}
