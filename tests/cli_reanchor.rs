//! End-to-end test of `dualpath reanchor` on the shipped examples: every written label
//! keeps the prediction's facts and the label's action and passes the validator; every
//! other answer is counted by why it was dropped.

use std::collections::HashMap;
use std::process::Command;

use dualpath_scot::{check_output, parse_scot, LineOutcome, RecordDecoder};

fn records<T>(path: &str, mut decode: impl FnMut(&mut RecordDecoder, &str) -> LineOutcome<T>) -> Vec<T> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut decoder = RecordDecoder::new();
    text.lines()
        .filter_map(|l| match decode(&mut decoder, l) {
            LineOutcome::Record(r) => Some(r),
            _ => None,
        })
        .collect()
}

#[test]
fn reanchor_keeps_the_planners_facts_and_the_logged_action() {
    let root = env!("CARGO_MANIFEST_DIR");
    let out = std::env::temp_dir().join(format!("dualpath-reanchor-{}.jsonl", std::process::id()));
    let run = Command::new(env!("CARGO_BIN_EXE_dualpath"))
        .current_dir(root)
        .args(["reanchor", "--labels", "examples/labels.jsonl", "--decisions", "examples/predictions.jsonl"])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(0), "{stderr}");

    let labels: HashMap<_, _> = records("examples/labels.jsonl", RecordDecoder::label)
        .into_iter()
        .map(|l| (l.id.clone(), l))
        .collect();
    let predictions: HashMap<_, _> = records("examples/predictions.jsonl", RecordDecoder::prediction)
        .into_iter()
        .map(|p| (p.id.clone(), p))
        .collect();
    let written = records(out.to_str().unwrap(), RecordDecoder::label);
    assert!(!written.is_empty());
    for l in &written {
        let scot = l.scot.as_ref().expect("a re-anchored label has an S-CoT");
        let stated = parse_scot(&predictions[&l.id].output).unwrap();
        assert_eq!(l.action, labels[&l.id].action, "{}: the logged action", l.id);
        assert_eq!(scot.action, l.action);
        assert_eq!(l.complex, labels[&l.id].complex);
        assert_eq!((scot.environment, scot.lanes), (stated.environment, stated.lanes), "{}", l.id);
        assert_eq!(scot.critical_objects(), stated.critical_objects(), "{}", l.id);
        assert!(check_output(&scot.to_string()).unwrap().passes(), "{}", l.id);
    }
    // Every decided answer is written or counted once.
    let count = |what: &str| -> usize {
        let at = stderr.find(what).unwrap_or_else(|| panic!("`{what}` not in: {stderr}"));
        stderr[..at].rsplit(|c: char| !c.is_ascii_digit()).next().unwrap().parse().unwrap()
    };
    assert_eq!(count(" re-anchored"), written.len());
    let dropped = count(" break a rule")
        + count(" fast answers")
        + count(" not a valid S-CoT")
        + count(" without a label");
    assert_eq!(written.len() + dropped, predictions.len(), "{stderr}");
    let _ = std::fs::remove_file(&out);
}

#[test]
fn reanchor_names_a_missing_input() {
    let run = Command::new(env!("CARGO_BIN_EXE_dualpath"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["reanchor", "--labels", "examples/labels.jsonl", "--decisions", "no/such.jsonl", "--out", "-"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("no/such.jsonl"));
}
