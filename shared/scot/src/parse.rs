//! The strict S-CoT v1 parser (scot.md section 2).
//!
//! The parser accepts exactly the grammar of the spec and nothing else. Its
//! only leniencies are the ones the spec grants: optional whitespace around the
//! separators `:` `;` `,` `=` `(` `)`, ignored leading/trailing whitespace of a
//! line, `\r\n` line ends and blank lines anywhere. Whitespace means Unicode
//! white space (`str::trim`), the same notion [`Reasoning::new`] uses, so that
//! the writer's output always parses back to the same value.
//!
//! Every error carries the 1-based line number of the input, the field that
//! failed (`environment.weather`, `critical_objects[2].motion`, ...) and a
//! typed reason.

use std::fmt;
use std::str::FromStr;

use crate::types::{
    CriticalObject, Environment, Intention, Lanes, MetaAction, Output, Reasoning, Scot, ScotValueError,
    MAX_CRITICAL_OBJECTS,
};
use crate::vocab::{UnknownValue, Verb};

/// The six line keys of a slow output, in their required order.
pub const SLOW_KEYS: [&str; 6] =
    ["environment", "critical_objects", "lanes", "intention", "reasoning", "action"];

const ENVIRONMENT_KEYS: [&str; 5] = ["weather", "lighting", "visibility", "signal", "zone"];
const LANES_KEYS: [&str; 4] = ["left", "current", "right", "route"];
const ACTION_KEYS: [&str; 2] = ["lateral", "longitudinal"];
const OBJECT_KEYS: [&str; 4] = ["region", "distance", "motion", "certainty"];

/// Why a text is not a valid S-CoT v1 output.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseErrorKind {
    /// The text has no non-blank line.
    #[error("empty output")]
    Empty,
    /// A line without the `key:` prefix.
    #[error("no `:` after the line key")]
    MissingColon,
    /// A line key or pair key in the wrong case (`Weather`).
    #[error("key `{0}` must be lower-case")]
    KeyNotLowercase(String),
    /// A line key that is not one of the six.
    #[error("unknown line key `{found}`; expected `{expected}`")]
    UnknownLineKey {
        /// The key that was found.
        found: String,
        /// The key required at this position.
        expected: &'static str,
    },
    /// A known line key at the wrong position.
    #[error("expected the `{expected}` line, found `{found}`")]
    LineOutOfOrder {
        /// The key required at this position.
        expected: &'static str,
        /// The known key that was found instead.
        found: &'static str,
    },
    /// The text ends before all six lines were read.
    #[error("missing the `{0}` line (the output ends early)")]
    MissingLine(&'static str),
    /// A non-blank line after the `action` line.
    #[error("text after the `action` line")]
    TextAfterAction,
    /// `key:` with nothing after it.
    #[error("empty line body")]
    EmptyBody,
    /// An empty item: a trailing or doubled `;` or `,`.
    #[error("empty item (a trailing or doubled separator)")]
    EmptyItem,
    /// A `key=value` item without `=`.
    #[error("`{0}` is not a `key=value` pair")]
    MissingEquals(String),
    /// `key=` with no value.
    #[error("no value after `{0}=`")]
    MissingValue(&'static str),
    /// A pair key that the line does not have.
    #[error("unknown key `{found}`; expected `{expected}`")]
    UnknownPairKey {
        /// The key that was found.
        found: String,
        /// The key required at this position.
        expected: &'static str,
    },
    /// A pair key that already appeared on this line.
    #[error("key `{0}` appears twice")]
    DuplicatePairKey(&'static str),
    /// A pair key of this line at the wrong position.
    #[error("expected key `{expected}`, found `{found}` (pairs must be in the spec's order)")]
    PairOutOfOrder {
        /// The key required at this position.
        expected: &'static str,
        /// The key that was found.
        found: &'static str,
    },
    /// The line ends before a required pair.
    #[error("missing key `{0}`")]
    MissingPair(&'static str),
    /// More pairs than the line has keys.
    #[error("unexpected pair `{0}` after the last key")]
    ExtraPair(String),
    /// A value outside the field's vocabulary.
    #[error(transparent)]
    UnknownValue(#[from] UnknownValue),
    /// More than eight critical objects.
    #[error("{0} critical objects; at most 8")]
    TooManyObjects(usize),
    /// An object not of the form `<class>(region=.., distance=.., motion=.., certainty=..)`.
    #[error("{0}; expected `<class>(region=<r>, distance=<d>, motion=<m>, certainty=<c>)`")]
    ObjectSyntax(&'static str),
    /// An intention or reasoning value that breaks the rules of its field.
    #[error(transparent)]
    Value(#[from] ScotValueError),
}

/// A parse failure: where (line and field) and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ParseError {
    /// 1-based line number in the input text (the line after the last one when
    /// the text ends early; 1 for an empty text).
    pub line: usize,
    /// The field that failed: a line key, `line.pair` or `critical_objects[i].key`;
    /// empty when the failure is not about one field (empty output, text after
    /// the action line).
    pub field: String,
    /// The reason.
    pub kind: ParseErrorKind,
}

impl fmt::Display for ParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "line {}: {}", self.line, self.kind)
        } else {
            write!(f, "line {} ({}): {}", self.line, self.field, self.kind)
        }
    }
}

impl std::error::Error for ParseError {}

/// Parses a decoder output: the fast form (one action line) or the slow form
/// (the six S-CoT lines). The form is decided by the first non-blank line: an
/// `action` line starts a fast output, anything else must be a slow one.
pub fn parse_output(text: &str) -> Result<Output, ParseError> {
    let mut lines = Lines::new(text);
    let Some(first) = lines.peek_key() else {
        return Err(ParseError { line: 1, field: String::new(), kind: ParseErrorKind::Empty });
    };
    if first == "action" {
        let line = lines.expect("action")?;
        let action = parse_action(&line)?;
        lines.expect_end()?;
        Ok(Output::Fast(action))
    } else {
        parse_slow(lines).map(Output::Slow)
    }
}

/// Parses a slow output only; a lone action line is rejected (as the `environment`
/// line being out of order), since it carries no S-CoT.
pub fn parse_scot(text: &str) -> Result<Scot, ParseError> {
    parse_slow(Lines::new(text))
}

fn parse_slow(mut lines: Lines<'_>) -> Result<Scot, ParseError> {
    if lines.peek_key().is_none() {
        return Err(ParseError { line: 1, field: String::new(), kind: ParseErrorKind::Empty });
    }
    let environment = parse_environment(&lines.expect("environment")?)?;
    let critical_objects = parse_objects(&lines.expect("critical_objects")?)?;
    let lanes = parse_lanes(&lines.expect("lanes")?)?;
    let intention = parse_intention(&lines.expect("intention")?)?;
    let reasoning = parse_reasoning(&lines.expect("reasoning")?)?;
    let action = parse_action(&lines.expect("action")?)?;
    lines.expect_end()?;
    // The object count was checked while parsing, so this cannot fail; map it anyway.
    Scot::new(environment, critical_objects, lanes, intention, reasoning, action).map_err(|e| ParseError {
        line: 2,
        field: "critical_objects".into(),
        kind: e.into(),
    })
}

/// One `key: body` line with its position.
struct KeyedLine<'a> {
    number: usize,
    key: &'static str,
    body: &'a str,
}

impl KeyedLine<'_> {
    fn error(&self, field: impl Into<String>, kind: ParseErrorKind) -> ParseError {
        ParseError { line: self.number, field: field.into(), kind }
    }
}

/// The non-blank lines of the input, trimmed, with their 1-based numbers.
struct Lines<'a> {
    text: &'a str,
    rest: std::str::Split<'a, char>,
    number: usize,
    peeked: Option<(usize, &'a str)>,
}

impl<'a> Lines<'a> {
    fn new(text: &'a str) -> Self {
        let mut lines = Lines { text, rest: text.split('\n'), number: 0, peeked: None };
        lines.peeked = lines.advance();
        lines
    }

    fn advance(&mut self) -> Option<(usize, &'a str)> {
        for raw in self.rest.by_ref() {
            self.number += 1;
            let line = raw.trim();
            if !line.is_empty() {
                return Some((self.number, line));
            }
        }
        None
    }

    fn next(&mut self) -> Option<(usize, &'a str)> {
        let current = self.peeked.take();
        if current.is_some() {
            self.peeked = self.advance();
        }
        current
    }

    /// The line number after the last line, for "the text ends early" errors.
    fn end_line(&self) -> usize {
        self.text.bytes().filter(|b| *b == b'\n').count() + 2
    }

    /// The key of the next non-blank line, as written (may be invalid).
    fn peek_key(&self) -> Option<&'a str> {
        self.peeked.map(|(_, l)| l.split_once(':').map_or(l, |(k, _)| k.trim()))
    }

    /// Reads the next line, which must be `expected: <non-empty body>`.
    fn expect(&mut self, expected: &'static str) -> Result<KeyedLine<'a>, ParseError> {
        let Some((number, line)) = self.next() else {
            return Err(ParseError {
                line: self.end_line(),
                field: expected.into(),
                kind: ParseErrorKind::MissingLine(expected),
            });
        };
        let err = |kind| ParseError { line: number, field: expected.into(), kind };
        let Some((key, body)) = line.split_once(':') else {
            return Err(err(ParseErrorKind::MissingColon));
        };
        let key = key.trim();
        if key != expected {
            return Err(err(classify_key(
                key,
                &SLOW_KEYS,
                |found| ParseErrorKind::UnknownLineKey { found, expected },
                |found| ParseErrorKind::LineOutOfOrder { expected, found },
            )));
        }
        let body = body.trim();
        if body.is_empty() {
            return Err(err(ParseErrorKind::EmptyBody));
        }
        Ok(KeyedLine { number, key: expected, body })
    }

    fn expect_end(&mut self) -> Result<(), ParseError> {
        match self.next() {
            None => Ok(()),
            Some((number, _)) => {
                Err(ParseError { line: number, field: String::new(), kind: ParseErrorKind::TextAfterAction })
            }
        }
    }
}

/// Explains why `found` is not the `expected` key among `keys`.
fn classify_key(
    found: &str,
    keys: &[&'static str],
    unknown: impl FnOnce(String) -> ParseErrorKind,
    out_of_order: impl FnOnce(&'static str) -> ParseErrorKind,
) -> ParseErrorKind {
    if let Some(known) = keys.iter().find(|k| **k == found) {
        return out_of_order(known);
    }
    let lower = found.to_lowercase();
    if found != lower && keys.contains(&lower.as_str()) {
        return ParseErrorKind::KeyNotLowercase(found.to_owned());
    }
    unknown(found.to_owned())
}

/// Where a `key=value` list sits, for error messages: a line, or the `i`-th
/// object (0-based). Rendered only when an error is reported.
#[derive(Clone, Copy)]
enum Scope {
    Line(&'static str),
    Object(usize),
}

impl Scope {
    fn name(self) -> String {
        match self {
            Scope::Line(key) => key.to_owned(),
            Scope::Object(i) => format!("critical_objects[{}]", i + 1),
        }
    }

    fn field(self, key: &str) -> String {
        format!("{}.{key}", self.name())
    }
}

/// Parses `k1=v1 <sep> k2=v2 ...` with exactly `keys`, in order; returns the values.
fn pairs<'a, const N: usize>(
    line: &KeyedLine<'a>,
    body: &'a str,
    sep: char,
    keys: [&'static str; N],
    scope: Scope,
) -> Result<[&'a str; N], ParseError> {
    let mut values = [""; N];
    let mut count = 0;
    for (i, item) in body.split(sep).enumerate() {
        count = i + 1;
        let item = item.trim();
        let at = keys.get(i).copied().unwrap_or(keys[N - 1]);
        if item.is_empty() {
            return Err(line.error(scope.field(at), ParseErrorKind::EmptyItem));
        }
        let Some((key, value)) = item.split_once('=') else {
            return Err(line.error(scope.field(at), ParseErrorKind::MissingEquals(item.to_owned())));
        };
        let key = key.trim();
        let value = value.trim();
        let Some(&expected) = keys.get(i) else {
            let kind = match keys.iter().find(|k| **k == key) {
                Some(known) => ParseErrorKind::DuplicatePairKey(known),
                None => ParseErrorKind::ExtraPair(item.to_owned()),
            };
            return Err(line.error(scope.name(), kind));
        };
        if key != expected {
            let kind = match keys[..i].iter().find(|k| **k == key) {
                Some(earlier) => ParseErrorKind::DuplicatePairKey(earlier),
                None => classify_key(
                    key,
                    &keys,
                    |found| ParseErrorKind::UnknownPairKey { found, expected },
                    |found| ParseErrorKind::PairOutOfOrder { expected, found },
                ),
            };
            return Err(line.error(scope.field(expected), kind));
        }
        if value.is_empty() {
            return Err(line.error(scope.field(expected), ParseErrorKind::MissingValue(expected)));
        }
        values[i] = value;
    }
    if count < N {
        let missing = keys[count];
        return Err(line.error(scope.field(missing), ParseErrorKind::MissingPair(missing)));
    }
    Ok(values)
}

/// Parses one vocabulary value, attributing a failure to `field`.
fn value<T: FromStr<Err = UnknownValue>>(
    line: &KeyedLine<'_>,
    text: &str,
    field: impl FnOnce() -> String,
) -> Result<T, ParseError> {
    text.parse().map_err(|e: UnknownValue| line.error(field(), e.into()))
}

fn parse_environment(line: &KeyedLine<'_>) -> Result<Environment, ParseError> {
    let [w, l, v, s, z] = pairs(line, line.body, ';', ENVIRONMENT_KEYS, Scope::Line(line.key))?;
    let f = |k: &'static str| move || format!("environment.{k}");
    Ok(Environment {
        weather: value(line, w, f("weather"))?,
        lighting: value(line, l, f("lighting"))?,
        visibility: value(line, v, f("visibility"))?,
        signal: value(line, s, f("signal"))?,
        zone: value(line, z, f("zone"))?,
    })
}

fn parse_lanes(line: &KeyedLine<'_>) -> Result<Lanes, ParseError> {
    let [l, c, r, route] = pairs(line, line.body, ';', LANES_KEYS, Scope::Line(line.key))?;
    let f = |k: &'static str| move || format!("lanes.{k}");
    Ok(Lanes {
        left: value(line, l, f("left"))?,
        current: value(line, c, f("current"))?,
        right: value(line, r, f("right"))?,
        route: value(line, route, f("route"))?,
    })
}

fn parse_action(line: &KeyedLine<'_>) -> Result<MetaAction, ParseError> {
    let [lat, lon] = pairs(line, line.body, ';', ACTION_KEYS, Scope::Line(line.key))?;
    Ok(MetaAction {
        lateral: value(line, lat, || "action.lateral".into())?,
        longitudinal: value(line, lon, || "action.longitudinal".into())?,
    })
}

fn parse_objects(line: &KeyedLine<'_>) -> Result<Vec<CriticalObject>, ParseError> {
    if line.body == "none" {
        return Ok(Vec::new());
    }
    let count = line.body.bytes().filter(|b| *b == b';').count() + 1;
    if count > MAX_CRITICAL_OBJECTS {
        return Err(line.error("critical_objects", ParseErrorKind::TooManyObjects(count)));
    }
    let mut objects = Vec::with_capacity(count);
    for (i, item) in line.body.split(';').enumerate() {
        let scope = Scope::Object(i);
        let item = item.trim();
        let syntax = |why| line.error(scope.name(), ParseErrorKind::ObjectSyntax(why));
        if item.is_empty() {
            return Err(line.error(scope.name(), ParseErrorKind::EmptyItem));
        }
        if item == "none" {
            return Err(syntax("`none` cannot be combined with objects"));
        }
        let Some((class, rest)) = item.split_once('(') else {
            return Err(syntax("no `(` after the class"));
        };
        let Some((inner, after)) = rest.rsplit_once(')') else {
            return Err(syntax("no closing `)`"));
        };
        if !after.trim().is_empty() {
            return Err(syntax("text after `)`"));
        }
        if inner.contains(['(', ')']) {
            return Err(syntax("nested parentheses"));
        }
        let class = value(line, class.trim(), || scope.field("class"))?;
        let [r, d, m, c] = pairs(line, inner.trim(), ',', OBJECT_KEYS, scope)?;
        objects.push(CriticalObject {
            class,
            region: value(line, r, || scope.field("region"))?,
            distance: value(line, d, || scope.field("distance"))?,
            motion: value(line, m, || scope.field("motion"))?,
            certainty: value(line, c, || scope.field("certainty"))?,
        });
    }
    Ok(objects)
}

fn parse_intention(line: &KeyedLine<'_>) -> Result<Intention, ParseError> {
    let mut verbs = [Verb::KeepLane; 3];
    let mut count = 0;
    for word in line.body.split(',') {
        let word = word.trim();
        if word.is_empty() {
            return Err(line.error("intention", ParseErrorKind::EmptyItem));
        }
        let verb = value::<Verb>(line, word, || "intention".into())?;
        if count == verbs.len() {
            // Only the count matters past three; keep counting for the message.
            count += 1;
            continue;
        }
        verbs[count] = verb;
        count += 1;
    }
    let result = if count > verbs.len() {
        Err(ScotValueError::TooManyVerbs(count))
    } else {
        Intention::new(verbs[..count].iter().copied())
    };
    result.map_err(|e| line.error("intention", e.into()))
}

fn parse_reasoning(line: &KeyedLine<'_>) -> Result<Reasoning, ParseError> {
    Reasoning::new(line.body).map_err(|e| line.error("reasoning", e.into()))
}
