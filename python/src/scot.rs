//! The S-CoT text contract for Python: prompt rendering (`dualpath_scot::prompt`), the
//! strict parser (`parse_output`), the action line (`MetaAction`'s writer) and the
//! vocabularies, so that the training script renders and reads text exactly as the
//! runtime does instead of keeping copies of its own.

use std::path::PathBuf;
use std::str::FromStr;

use dualpath_scot::parse::SLOW_KEYS;
use dualpath_scot::prompt::{ContentPart, EgoState, PromptTemplate};
use dualpath_scot::{
    parse_output as parse, Certainty, CurrentLane, DecodePath, Distance, Lateral, Lighting, Longitudinal,
    MetaAction, Motion, ObjectClass, Output, Region, Route, SideLane, Signal, Verb, Visibility, Weather,
    Zone,
};
use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

pyo3::create_exception!(
    dualpath_rewards,
    ParseError,
    PyValueError,
    "A text that is not S-CoT v1 (a fast or a slow output). `str(e)` is the Rust parser's \
     message; `e.line` is the 1-based line, `e.field` the field that failed (`environment.weather`, \
     `critical_objects[2].motion`; empty when none) and `e.reason` the message without its place."
);

/// The decoder a prompt is for.
fn decode_path(kind: &str) -> PyResult<DecodePath> {
    DecodePath::from_str(kind).map_err(|_| {
        PyValueError::new_err(format!(
            "kind `{kind}` is not a decoder; expected one of: {}",
            DecodePath::NAMES.join(", ")
        ))
    })
}

/// The template to render: the file at `template_path` when given (read whole; its
/// placeholders checked), else the built-in one of `kind`.
fn template(kind: &str, template_path: Option<PathBuf>) -> PyResult<PromptTemplate> {
    let path = decode_path(kind)?;
    let Some(file) = template_path else {
        return Ok(PromptTemplate::builtin(path));
    };
    let name = file.display();
    let text = std::fs::read_to_string(&file)
        .map_err(|e| PyOSError::new_err(format!("{name}: cannot read the prompt template: {e}")))?;
    PromptTemplate::parse(&text).map_err(|e| PyValueError::new_err(format!("{name}: {e}")))
}

/// The ego state; every value must be finite (the runtime refuses other frames before
/// it renders, so such a prompt never occurs there).
fn ego(speed_mps: f64, accel_mps2: f64, yaw_rate_rps: f64) -> PyResult<EgoState> {
    for (name, x) in [("speed_mps", speed_mps), ("accel_mps2", accel_mps2), ("yaw_rate_rps", yaw_rate_rps)] {
        if !x.is_finite() {
            return Err(PyValueError::new_err(format!("{name} = {x} is not a finite number")));
        }
    }
    Ok(EgoState { speed_mps, accel_mps2, yaw_rate_rps })
}

/// `render_prompt(kind, speed_mps, accel_mps2, yaw_rate_rps, command, image_tokens,
/// template_path=None)`: the decoder prompt exactly as the runtime renders it, for
/// `kind` `fast` or `slow` (the built-in `configs/prompts/<kind>.txt`, or the template file),
/// with `image_tokens` visual tokens.
#[pyfunction]
#[pyo3(signature = (kind, speed_mps, accel_mps2, yaw_rate_rps, command, image_tokens, template_path=None))]
pub fn render_prompt(
    kind: &str,
    speed_mps: f64,
    accel_mps2: f64,
    yaw_rate_rps: f64,
    command: &str,
    image_tokens: i64,
    template_path: Option<PathBuf>,
) -> PyResult<String> {
    let t = template(kind, template_path)?;
    let ego = ego(speed_mps, accel_mps2, yaw_rate_rps)?;
    let tokens = usize::try_from(image_tokens)
        .map_err(|_| PyValueError::new_err(format!("image_tokens = {image_tokens} is negative")))?;
    Ok(t.render(&ego, command, tokens))
}

/// One content part crossing to Python: `("text", text)` or `("image", None)`.
type Part = (&'static str, Option<String>);

/// `chat_messages(kind, speed_mps, accel_mps2, yaw_rate_rps, command, template_path=None)`:
/// the prompt as `(role, [(type, text)])` chat messages, which the Qwen chat template
/// renders back to `render_prompt(..., image_tokens=1)`. A template outside that layout
/// is a `ValueError`.
#[pyfunction]
#[pyo3(signature = (kind, speed_mps, accel_mps2, yaw_rate_rps, command, template_path=None))]
pub fn chat_messages(
    kind: &str,
    speed_mps: f64,
    accel_mps2: f64,
    yaw_rate_rps: f64,
    command: &str,
    template_path: Option<PathBuf>,
) -> PyResult<Vec<(String, Vec<Part>)>> {
    let name = template_path.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default();
    let t = template(kind, template_path)?;
    let messages = t
        .chat_messages(&ego(speed_mps, accel_mps2, yaw_rate_rps)?, command)
        .map_err(|e| PyValueError::new_err(format!("{name}{e}")))?;
    Ok(messages
        .into_iter()
        .map(|m| {
            let parts = m
                .content
                .into_iter()
                .map(|p| match p {
                    ContentPart::Text(t) => ("text", Some(t)),
                    ContentPart::Image => ("image", None),
                })
                .collect();
            (m.role, parts)
        })
        .collect())
}

/// `parse_output_json(text)`: a decoder output parsed by the runtime's strict parser, as JSON:
/// `{"form": "fast"|"slow", "action": {"lateral", "longitudinal"}, "scot": {...}|null,
/// "canonical": str}`. Raises `ParseError` for a text that is neither form.
#[pyfunction]
pub fn parse_output_json(py: Python<'_>, text: &str) -> PyResult<String> {
    let output = parse(text).map_err(|e| {
        let err = ParseError::new_err(e.to_string());
        let value = err.value(py);
        let set = value
            .setattr("line", e.line)
            .and_then(|_| value.setattr("field", e.field.as_str()))
            .and_then(|_| value.setattr("reason", e.kind.to_string()));
        match set {
            Ok(()) => err,
            Err(failed) => failed,
        }
    })?;
    let (form, scot) = match &output {
        Output::Fast(_) => ("fast", serde_json::Value::Null),
        Output::Slow(s) => (
            "slow",
            serde_json::to_value(s).map_err(|e| PyValueError::new_err(format!("S-CoT to JSON: {e}")))?,
        ),
    };
    let value = serde_json::json!({
        "form": form,
        "action": output.action(),
        "scot": scot,
        "canonical": output.to_string(),
    });
    Ok(value.to_string())
}

/// `action_line(lateral, longitudinal)`: the fast output
/// `action: lateral=<l>; longitudinal=<l>`, as the runtime writes it.
#[pyfunction]
pub fn action_line(lateral: &str, longitudinal: &str) -> PyResult<String> {
    let err = |e: dualpath_scot::UnknownValue| PyValueError::new_err(e.to_string());
    let action = MetaAction::new(lateral.parse().map_err(err)?, longitudinal.parse().map_err(err)?);
    Ok(action.to_string())
}

/// `vocabularies()`: every closed vocabulary of S-CoT v1 by the snake_case name of its
/// Rust type (`lateral`, `side_lane`, `object_class`, `decode_path`, ...), each in the
/// spec's order, and `slow_keys`, the six line keys of a slow output in order.
#[pyfunction]
pub fn vocabularies(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    let lists: [(&str, &[&str]); 18] = [
        ("lateral", Lateral::NAMES),
        ("longitudinal", Longitudinal::NAMES),
        ("weather", Weather::NAMES),
        ("lighting", Lighting::NAMES),
        ("visibility", Visibility::NAMES),
        ("signal", Signal::NAMES),
        ("zone", Zone::NAMES),
        ("side_lane", SideLane::NAMES),
        ("current_lane", CurrentLane::NAMES),
        ("route", Route::NAMES),
        ("object_class", ObjectClass::NAMES),
        ("region", Region::NAMES),
        ("distance", Distance::NAMES),
        ("motion", Motion::NAMES),
        ("certainty", Certainty::NAMES),
        ("verb", Verb::NAMES),
        ("decode_path", DecodePath::NAMES),
        ("slow_keys", &SLOW_KEYS),
    ];
    for (name, values) in lists {
        d.set_item(name, values.to_vec())?;
    }
    Ok(d)
}

/// Adds this file's functions, the exception and the format's limits to the module.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(render_prompt, m)?)?;
    m.add_function(wrap_pyfunction!(chat_messages, m)?)?;
    m.add_function(wrap_pyfunction!(parse_output_json, m)?)?;
    m.add_function(wrap_pyfunction!(action_line, m)?)?;
    m.add_function(wrap_pyfunction!(vocabularies, m)?)?;
    m.add("ParseError", m.py().get_type::<ParseError>())?;
    m.add("MAX_CRITICAL_OBJECTS", dualpath_scot::MAX_CRITICAL_OBJECTS)?;
    m.add("MAX_REASONING_CHARS", dualpath_scot::MAX_REASONING_CHARS)?;
    Ok(())
}
