//! Typed S-CoT values. A value of these types is always valid S-CoT v1: every
//! constructor checks the limits the text format has, so that writing a value and
//! parsing it back gives the same value.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::vocab::*;

/// A high-level meta-action: one of 12 (lateral, longitudinal) classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct MetaAction {
    /// Lateral part.
    pub lateral: Lateral,
    /// Longitudinal part.
    pub longitudinal: Longitudinal,
}

impl MetaAction {
    /// The minimal-risk action of the runtime's fallback chain: `straight, decelerate`.
    pub const MINIMAL_RISK: MetaAction = MetaAction::new(Lateral::Straight, Longitudinal::Decelerate);

    /// A meta-action from its two parts.
    pub const fn new(lateral: Lateral, longitudinal: Longitudinal) -> Self {
        MetaAction { lateral, longitudinal }
    }

    /// All 12 joint classes, lateral-major.
    pub fn all() -> impl Iterator<Item = MetaAction> {
        Lateral::ALL
            .iter()
            .flat_map(|&lat| Longitudinal::ALL.iter().map(move |&lon| MetaAction::new(lat, lon)))
    }
}

/// Writes the canonical fast output: `action: lateral=<l>; longitudinal=<l>`.
impl fmt::Display for MetaAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "action: lateral={}; longitudinal={}", self.lateral, self.longitudinal)
    }
}

/// The `environment` line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Environment {
    /// `weather=`
    pub weather: Weather,
    /// `lighting=`
    pub lighting: Lighting,
    /// `visibility=`
    pub visibility: Visibility,
    /// `signal=`: the signal that governs the ego lane.
    pub signal: Signal,
    /// `zone=`
    pub zone: Zone,
}

/// The `lanes` line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Lanes {
    /// `left=`
    pub left: SideLane,
    /// `current=`
    pub current: CurrentLane,
    /// `right=`
    pub right: SideLane,
    /// `route=`: the lane transition the route needs now.
    pub route: Route,
}

/// One item of the `critical_objects` line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CriticalObject {
    /// Object class.
    pub class: ObjectClass,
    /// `region=`
    pub region: Region,
    /// `distance=`
    pub distance: Distance,
    /// `motion=`
    pub motion: Motion,
    /// `certainty=`
    pub certainty: Certainty,
}

/// The most objects one `critical_objects` line may list.
pub const MAX_CRITICAL_OBJECTS: usize = 8;
/// The most characters (Unicode scalar values, not bytes) of a `reasoning` line.
pub const MAX_REASONING_CHARS: usize = 300;

/// Why a typed S-CoT value could not be built. The parser reports the same
/// reasons, so a value that is rejected here is rejected in text too.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ScotValueError {
    /// `intention` needs at least one verb.
    #[error("no intention verb")]
    NoVerb,
    /// `intention` holds at most two verbs.
    #[error("{0} intention verbs; at most 2 (one lateral, one longitudinal)")]
    TooManyVerbs(usize),
    /// The same verb appears twice.
    #[error("intention verb `{0}` appears twice")]
    DuplicateVerb(Verb),
    /// Two lateral or two longitudinal verbs.
    #[error("two {} intention verbs (`{first}`, `{second}`); at most one of each kind", first.kind().as_str())]
    SameKindVerbs {
        /// The first verb of that kind.
        first: Verb,
        /// The second verb of that kind.
        second: Verb,
    },
    /// An empty `reasoning`.
    #[error("reasoning is empty")]
    EmptyReasoning,
    /// More than [`MAX_REASONING_CHARS`] characters.
    #[error("reasoning has {0} characters; at most 300")]
    ReasoningTooLong(usize),
    /// A line break inside `reasoning`.
    #[error("reasoning contains a line break")]
    ReasoningLineBreak,
    /// Leading or trailing whitespace, which the text format cannot carry.
    #[error("reasoning starts or ends with whitespace")]
    ReasoningUntrimmed,
    /// More than [`MAX_CRITICAL_OBJECTS`] objects.
    #[error("{0} critical objects; at most 8")]
    TooManyObjects(usize),
}

/// The `intention` line: one or two verbs, at most one of each kind, in the order given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Intention {
    first: Verb,
    second: Option<Verb>,
}

impl Intention {
    /// Checks the verb rules of scot.md section 2.
    pub fn new(verbs: impl IntoIterator<Item = Verb>) -> Result<Self, ScotValueError> {
        let verbs: Vec<Verb> = verbs.into_iter().collect();
        match verbs.as_slice() {
            [] => Err(ScotValueError::NoVerb),
            [one] => Ok(Intention { first: *one, second: None }),
            [a, b] if a == b => Err(ScotValueError::DuplicateVerb(*a)),
            [a, b] if a.kind() == b.kind() => Err(ScotValueError::SameKindVerbs { first: *a, second: *b }),
            [a, b] => Ok(Intention { first: *a, second: Some(*b) }),
            more => Err(ScotValueError::TooManyVerbs(more.len())),
        }
    }

    /// The verbs, in the order written.
    pub fn verbs(&self) -> impl Iterator<Item = Verb> + '_ {
        std::iter::once(self.first).chain(self.second)
    }
}

impl fmt::Display for Intention {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.first.as_str())?;
        if let Some(second) = self.second {
            write!(f, ", {second}")?;
        }
        Ok(())
    }
}

impl Serialize for Intention {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.verbs())
    }
}

impl<'de> Deserialize<'de> for Intention {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let verbs = Vec::<Verb>::deserialize(d)?;
        Intention::new(verbs).map_err(serde::de::Error::custom)
    }
}

/// The `reasoning` line: free text, one line, 1 to 300 characters, trimmed.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Reasoning(String);

impl Reasoning {
    /// Checks the limits of the text format. Characters are counted as Unicode
    /// scalar values, not bytes.
    pub fn new(text: impl Into<String>) -> Result<Self, ScotValueError> {
        let text = text.into();
        if text.is_empty() {
            return Err(ScotValueError::EmptyReasoning);
        }
        if text.contains(['\n', '\r']) {
            return Err(ScotValueError::ReasoningLineBreak);
        }
        if text.trim() != text {
            return Err(ScotValueError::ReasoningUntrimmed);
        }
        let chars = text.chars().count();
        if chars > MAX_REASONING_CHARS {
            return Err(ScotValueError::ReasoningTooLong(chars));
        }
        Ok(Reasoning(text))
    }

    /// The text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for Reasoning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl Serialize for Reasoning {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.0)
    }
}

impl<'de> Deserialize<'de> for Reasoning {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Reasoning::new(String::deserialize(d)?).map_err(serde::de::Error::custom)
    }
}

/// A structured chain of thought: the six lines of a slow output.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Scot {
    /// `environment:`
    pub environment: Environment,
    /// `critical_objects:`; empty means `none`. At most [`MAX_CRITICAL_OBJECTS`].
    #[serde(deserialize_with = "at_most_eight_objects")]
    critical_objects: Vec<CriticalObject>,
    /// `lanes:`
    pub lanes: Lanes,
    /// `intention:`
    pub intention: Intention,
    /// `reasoning:`
    pub reasoning: Reasoning,
    /// `action:`
    pub action: MetaAction,
}

/// Keeps the object limit when an S-CoT is read from JSON.
fn at_most_eight_objects<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<CriticalObject>, D::Error> {
    let objects = Vec::<CriticalObject>::deserialize(d)?;
    if objects.len() > MAX_CRITICAL_OBJECTS {
        return Err(serde::de::Error::custom(ScotValueError::TooManyObjects(objects.len())));
    }
    Ok(objects)
}

impl Scot {
    /// Builds an S-CoT; fails only when more than [`MAX_CRITICAL_OBJECTS`] objects are given.
    pub fn new(
        environment: Environment,
        critical_objects: Vec<CriticalObject>,
        lanes: Lanes,
        intention: Intention,
        reasoning: Reasoning,
        action: MetaAction,
    ) -> Result<Self, ScotValueError> {
        if critical_objects.len() > MAX_CRITICAL_OBJECTS {
            return Err(ScotValueError::TooManyObjects(critical_objects.len()));
        }
        Ok(Scot { environment, critical_objects, lanes, intention, reasoning, action })
    }

    /// The critical objects, in the order written (empty for `none`).
    pub fn critical_objects(&self) -> &[CriticalObject] {
        &self.critical_objects
    }

    /// The same S-CoT with another final action (the data engine anchors on the
    /// action first, then writes the rest).
    pub fn with_action(mut self, action: MetaAction) -> Self {
        self.action = action;
        self
    }
}

/// Writes the canonical six-line form, `\n`-separated, without a trailing newline.
impl fmt::Display for Scot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let e = &self.environment;
        writeln!(
            f,
            "environment: weather={}; lighting={}; visibility={}; signal={}; zone={}",
            e.weather, e.lighting, e.visibility, e.signal, e.zone
        )?;
        f.write_str("critical_objects: ")?;
        if self.critical_objects.is_empty() {
            f.write_str("none")?;
        }
        for (i, o) in self.critical_objects.iter().enumerate() {
            if i > 0 {
                f.write_str("; ")?;
            }
            write!(
                f,
                "{}(region={}, distance={}, motion={}, certainty={})",
                o.class, o.region, o.distance, o.motion, o.certainty
            )?;
        }
        let l = &self.lanes;
        writeln!(f)?;
        writeln!(f, "lanes: left={}; current={}; right={}; route={}", l.left, l.current, l.right, l.route)?;
        writeln!(f, "intention: {}", self.intention)?;
        writeln!(f, "reasoning: {}", self.reasoning)?;
        write!(f, "{}", self.action)
    }
}

/// A parsed decoder output: the fast form (one action line) or the slow form (an S-CoT).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Output {
    /// `action: ...` alone.
    Fast(MetaAction),
    /// The six lines.
    Slow(Scot),
}

impl Output {
    /// The meta-action both forms carry.
    pub fn action(&self) -> MetaAction {
        match self {
            Output::Fast(a) => *a,
            Output::Slow(s) => s.action,
        }
    }

    /// The S-CoT, for a slow output.
    pub fn scot(&self) -> Option<&Scot> {
        match self {
            Output::Fast(_) => None,
            Output::Slow(s) => Some(s),
        }
    }
}

impl fmt::Display for Output {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Output::Fast(a) => a.fmt(f),
            Output::Slow(s) => s.fmt(f),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intention_rules() {
        use Verb::*;
        assert!(Intention::new([KeepLane]).is_ok());
        assert!(Intention::new([Follow, KeepLane]).is_ok());
        assert_eq!(Intention::new([]), Err(ScotValueError::NoVerb));
        assert_eq!(Intention::new([Stop, Stop]), Err(ScotValueError::DuplicateVerb(Stop)));
        assert_eq!(
            Intention::new([ChangeLeft, TurnLeft]),
            Err(ScotValueError::SameKindVerbs { first: ChangeLeft, second: TurnLeft })
        );
        assert_eq!(Intention::new([KeepLane, Stop, Yield]), Err(ScotValueError::TooManyVerbs(3)));
    }

    #[test]
    fn reasoning_counts_characters_not_bytes() {
        assert!(Reasoning::new("é".repeat(300)).is_ok());
        assert_eq!(Reasoning::new("é".repeat(301)), Err(ScotValueError::ReasoningTooLong(301)));
        assert_eq!(Reasoning::new(""), Err(ScotValueError::EmptyReasoning));
        assert_eq!(Reasoning::new(" x"), Err(ScotValueError::ReasoningUntrimmed));
        assert_eq!(Reasoning::new("a\nb"), Err(ScotValueError::ReasoningLineBreak));
    }

    #[test]
    fn twelve_joint_classes() {
        assert_eq!(MetaAction::all().count(), 12);
    }
}
