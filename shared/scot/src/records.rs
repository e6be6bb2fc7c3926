//! The JSON-lines records of scot.md section 6: labels, predictions and the
//! `{id, output}` lines `dualpath validate` reads.
//!
//! Decoding is pure: the caller reads lines (from a file, stdin, a socket) and
//! feeds them one by one to a [`RecordDecoder`], which tracks line numbers and
//! ids already seen. A bad line becomes a [`SkippedLine`] with its number and
//! reason and never stops the caller.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::parse::parse_scot;
use crate::types::{MetaAction, Scot};
use crate::vocab::DecodePath;

/// One labelled sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    /// Sample id.
    pub id: String,
    /// Whether the scene is complex (the routing ground truth).
    pub complex: bool,
    /// The reference meta-action.
    pub action: MetaAction,
    /// The reference S-CoT; required for complex samples.
    pub scot: Option<Scot>,
}

/// Writes the labels-file line of scot.md section 6: `scot` as its canonical
/// six-line text, `null` when absent. [`RecordDecoder::label`] reads it back.
impl Serialize for Label {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let mut st = s.serialize_struct("Label", 4)?;
        st.serialize_field("id", &self.id)?;
        st.serialize_field("complex", &self.complex)?;
        st.serialize_field("action", &self.action)?;
        st.serialize_field("scot", &self.scot.as_ref().map(ToString::to_string))?;
        st.end()
    }
}

/// One model prediction (a `decisions.jsonl` line is a superset).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Prediction {
    /// Sample id.
    pub id: String,
    /// The path the arbiter chose.
    pub route: DecodePath,
    /// The arbiter's complexity probability, when recorded.
    pub p_complex: Option<f64>,
    /// Raw decoder text.
    pub output: String,
    /// End-to-end latency, when recorded.
    pub latency_ms: Option<f64>,
}

/// One `{id, output}` line for `dualpath validate`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputRecord {
    /// Sample id.
    pub id: String,
    /// Raw decoder text.
    pub output: String,
}

/// A line that was reported and skipped.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SkippedLine {
    /// 1-based line number in its file.
    pub line: usize,
    /// Why it was skipped, one line.
    pub reason: String,
}

/// What one input line turned into.
#[derive(Debug, Clone, PartialEq)]
pub enum LineOutcome<T> {
    /// A blank line, ignored.
    Blank,
    /// A decoded record.
    Record(T),
    /// A bad line.
    Skipped(SkippedLine),
}

#[derive(Deserialize)]
struct RawLabel {
    id: Option<String>,
    complex: Option<bool>,
    action: Option<MetaAction>,
    scot: Option<String>,
}

#[derive(Deserialize)]
struct RawPrediction {
    id: Option<String>,
    route: Option<DecodePath>,
    p_complex: Option<f64>,
    output: Option<String>,
    latency_ms: Option<f64>,
}

#[derive(Deserialize)]
struct RawOutput {
    id: Option<String>,
    output: Option<String>,
}

/// Decodes the lines of one file in order, tracking line numbers and the ids
/// already seen (a repeated id is skipped, the first occurrence kept).
#[derive(Debug, Default)]
pub struct RecordDecoder {
    line: usize,
    seen: HashMap<String, usize>,
}

impl RecordDecoder {
    /// A decoder at line 0 with no ids seen.
    pub fn new() -> Self {
        Self::default()
    }

    /// Decodes the next line of a labels file.
    ///
    /// Besides the spec's reasons (invalid JSON, no `id`, repeated `id`), a
    /// label is skipped when `complex` or `action` is missing, when its `scot`
    /// does not parse or states another action than `action`, and when a
    /// complex label has no `scot` (F1_per needs the reference).
    pub fn label(&mut self, text: &str) -> LineOutcome<Label> {
        self.decode(text, |raw: RawLabel| {
            let id = raw.id.ok_or("missing `id`")?;
            let complex = raw.complex.ok_or("missing `complex`")?;
            let action = raw.action.ok_or("missing `action`")?;
            let scot = match raw.scot {
                None => None,
                Some(text) => {
                    let scot = parse_scot(&text).map_err(|e| format!("`scot` is not a valid S-CoT: {e}"))?;
                    if scot.action != action {
                        return Err(format!(
                            "`scot` ends with action `{}` but `action` is `{}`",
                            scot.action, action
                        ));
                    }
                    Some(scot)
                }
            };
            if complex && scot.is_none() {
                return Err("complex label without `scot`".into());
            }
            Ok((id.clone(), Label { id, complex, action, scot }))
        })
    }

    /// Decodes the next line of a predictions (or decisions) file. Unknown
    /// extra fields are allowed; `route` and `output` are required, `p_complex`
    /// must lie in [0, 1] and `latency_ms` must be finite and non-negative.
    pub fn prediction(&mut self, text: &str) -> LineOutcome<Prediction> {
        self.decode(text, |raw: RawPrediction| {
            let id = raw.id.ok_or("missing `id`")?;
            let output = raw.output.ok_or("missing `output`")?;
            let route = raw.route.ok_or("missing `route`")?;
            if let Some(p) = raw.p_complex {
                if !(0.0..=1.0).contains(&p) {
                    return Err(format!("`p_complex` {p} is outside [0, 1]"));
                }
            }
            if let Some(ms) = raw.latency_ms {
                if !ms.is_finite() || ms < 0.0 {
                    return Err(format!("`latency_ms` {ms} is not a finite non-negative number"));
                }
            }
            let p = Prediction {
                id: id.clone(),
                route,
                p_complex: raw.p_complex,
                output,
                latency_ms: raw.latency_ms,
            };
            Ok((id, p))
        })
    }

    /// Decodes the next `{id, output}` line (extra fields allowed).
    pub fn output_record(&mut self, text: &str) -> LineOutcome<OutputRecord> {
        self.decode(text, |raw: RawOutput| {
            let id = raw.id.ok_or("missing `id`")?;
            let output = raw.output.ok_or("missing `output`")?;
            Ok::<_, &str>((id.clone(), OutputRecord { id, output }))
        })
    }

    /// Counts a line the caller could not even turn into text (e.g. invalid
    /// UTF-8) and returns it as skipped, so line numbers stay right.
    pub fn undecodable(&mut self, reason: impl Into<String>) -> SkippedLine {
        self.line += 1;
        SkippedLine { line: self.line, reason: reason.into() }
    }

    fn decode<R, T, E>(
        &mut self,
        text: &str,
        build: impl FnOnce(R) -> Result<(String, T), E>,
    ) -> LineOutcome<T>
    where
        R: for<'de> Deserialize<'de>,
        E: Into<String>,
    {
        self.line += 1;
        let line = self.line;
        let text = text.trim_end_matches(['\r', '\n']);
        if text.trim().is_empty() {
            return LineOutcome::Blank;
        }
        let skip = |reason: String| LineOutcome::Skipped(SkippedLine { line, reason });
        let raw: R = match serde_json::from_str(text) {
            Ok(raw) => raw,
            Err(e) if e.is_data() => return skip(format!("bad field: {}", json_reason(&e))),
            Err(e) => return skip(format!("not valid JSON: {}", json_reason(&e))),
        };
        let (id, record) = match build(raw) {
            Ok(ok) => ok,
            Err(reason) => return skip(reason.into()),
        };
        if let Some(first) = self.seen.get(&id) {
            return skip(format!("repeats id `{id}` (first on line {first})"));
        }
        self.seen.insert(id, line);
        LineOutcome::Record(record)
    }
}

/// serde_json's message with its position given as a column of this line
/// (its "line 1" would be misread as the file's line 1).
fn json_reason(e: &serde_json::Error) -> String {
    let text = e.to_string();
    let suffix = format!(" at line {} column {}", e.line(), e.column());
    let reason = text.strip_suffix(&suffix).unwrap_or(&text);
    format!("{reason} (column {})", e.column())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn skipped<T: std::fmt::Debug>(o: LineOutcome<T>) -> SkippedLine {
        match o {
            LineOutcome::Skipped(s) => s,
            other => panic!("expected a skipped line, got {other:?}"),
        }
    }

    #[test]
    fn prediction_lines() {
        let mut d = RecordDecoder::new();
        let ok = d.prediction(r#"{"id":"a","route":"fast","output":"x","extra":1}"#);
        assert!(matches!(ok, LineOutcome::Record(Prediction { ref id, .. }) if id == "a"));
        assert_eq!(d.prediction("   \r"), LineOutcome::Blank);
        let s = skipped(d.prediction(r#"{"id":"a","route":"fast","output":"y"}"#));
        assert_eq!((s.line, s.reason.as_str()), (3, "repeats id `a` (first on line 1)"));
        assert!(skipped(d.prediction("{not json")).reason.starts_with("not valid JSON"));
        assert_eq!(skipped(d.prediction(r#"{"route":"fast","output":"x"}"#)).reason, "missing `id`");
        assert_eq!(skipped(d.prediction(r#"{"id":"b","route":"fast"}"#)).reason, "missing `output`");
        assert!(skipped(d.prediction(r#"{"id":"b","route":"medium","output":""}"#))
            .reason
            .starts_with("bad field"));
        assert!(skipped(d.prediction(r#"{"id":7,"route":"fast","output":""}"#))
            .reason
            .starts_with("bad field"));
        assert!(skipped(d.prediction(r#"{"id":"b","route":"slow","output":"","p_complex":1.5}"#))
            .reason
            .contains("outside [0, 1]"));
        assert!(skipped(d.prediction(r#"{"id":"b","route":"slow","output":"","latency_ms":-1}"#))
            .reason
            .contains("latency_ms"));
        // A bad line does not reserve its id.
        assert!(matches!(d.prediction(r#"{"id":"b","route":"slow","output":""}"#), LineOutcome::Record(_)));
    }

    #[test]
    fn written_labels_read_back() {
        let scot = crate::parse_scot(
            "environment: weather=clear; lighting=day; visibility=good; signal=red; zone=none\n\
             critical_objects: none\n\
             lanes: left=none; current=free; right=none; route=keep\n\
             intention: stop\n\
             reasoning: Red light.\n\
             action: lateral=straight; longitudinal=stop",
        )
        .unwrap();
        let label = Label { id: "f1".into(), complex: true, action: scot.action, scot: Some(scot) };
        let line = serde_json::to_string(&label).unwrap();
        assert!(line.starts_with(r#"{"id":"f1","complex":true,"action":{"lateral":"straight","#), "{line}");
        assert_eq!(RecordDecoder::new().label(&line), LineOutcome::Record(label));
    }

    #[test]
    fn label_lines() {
        let mut d = RecordDecoder::new();
        let simple = r#"{"id":"s","complex":false,"action":{"lateral":"straight","longitudinal":"keep"}}"#;
        assert!(matches!(d.label(simple), LineOutcome::Record(Label { complex: false, scot: None, .. })));
        let complex =
            r#"{"id":"c","complex":true,"action":{"lateral":"straight","longitudinal":"keep"},"scot":null}"#;
        assert_eq!(skipped(d.label(complex)).reason, "complex label without `scot`");
        let bad = r#"{"id":"d","complex":true,"action":{"lateral":"straight","longitudinal":"keep"},"scot":"action: lateral=left"}"#;
        assert!(skipped(d.label(bad)).reason.starts_with("`scot` is not a valid S-CoT: line 1"));
    }
}
