//! The validator: the nine traffic rules of scot.md section 4.
//!
//! This is the only implementation of the rules. The supervisor's validation
//! gate, the GRPO rewards, the data engine's annotation check and `dualpath
//! eval` all call it, so a rule can never mean two things.

use std::fmt;

use crate::parse::{parse_output, ParseError};
use crate::types::{MetaAction, Output, Scot};
use crate::vocab::{
    CurrentLane, Distance, Lateral, Longitudinal, Motion, Region, Route, SideLane, Signal, Visibility, Zone,
};
use crate::{Certainty, Lighting, Weather};

/// One validator rule, in the order of the spec's table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Rule {
    /// An immediate object in the ego path demands `decelerate` or `stop`.
    HazardIgnorance,
    /// A red light or stop sign demands `stop`.
    RightOfWay,
    /// A pedestrian or cyclist in the ego path demands `decelerate` or `stop`.
    VulnerableUser,
    /// A close leading/static motor vehicle in the ego path, or a close cut-in, forbids `accelerate`.
    FollowingRisk,
    /// Moving toward a side lane that is `blocked` or `none`.
    InvalidLaneCommitment,
    /// The route needs an available side lane and the action does not take it.
    MissedRouteLane,
    /// An output that expresses ambiguity must not `accelerate`.
    Overconfident,
    /// Braking in a scene with nothing to brake for.
    PhantomBraking,
    /// The action contradicts an intention verb.
    IntentionAction,
}

impl Rule {
    /// Every rule, in table order.
    pub const ALL: [Rule; 9] = [
        Rule::HazardIgnorance,
        Rule::RightOfWay,
        Rule::VulnerableUser,
        Rule::FollowingRisk,
        Rule::InvalidLaneCommitment,
        Rule::MissedRouteLane,
        Rule::Overconfident,
        Rule::PhantomBraking,
        Rule::IntentionAction,
    ];

    /// The id used in reports (`hazard_ignorance`, ...).
    pub const fn id(self) -> &'static str {
        match self {
            Rule::HazardIgnorance => "hazard_ignorance",
            Rule::RightOfWay => "right_of_way",
            Rule::VulnerableUser => "vulnerable_user",
            Rule::FollowingRisk => "following_risk",
            Rule::InvalidLaneCommitment => "invalid_lane_commitment",
            Rule::MissedRouteLane => "missed_route_lane",
            Rule::Overconfident => "overconfident",
            Rule::PhantomBraking => "phantom_braking",
            Rule::IntentionAction => "intention_action",
        }
    }

    /// The rule with this id.
    pub fn from_id(id: &str) -> Option<Rule> {
        Rule::ALL.into_iter().find(|r| r.id() == id)
    }

    const fn bit(self) -> u16 {
        1 << self as u8
    }
}

impl fmt::Display for Rule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.id())
    }
}

/// A set of violated rules; iterates in table order, each rule at most once.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Violations(u16);

impl Violations {
    /// No violation.
    pub const NONE: Violations = Violations(0);

    /// Whether no rule is violated.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Whether `rule` is violated.
    pub const fn contains(self, rule: Rule) -> bool {
        self.0 & rule.bit() != 0
    }

    /// Adds `rule`.
    pub fn insert(&mut self, rule: Rule) {
        self.0 |= rule.bit();
    }

    /// The number of violated rules.
    pub const fn len(self) -> usize {
        self.0.count_ones() as usize
    }

    /// The violated rules, in table order.
    pub fn iter(self) -> impl Iterator<Item = Rule> {
        Rule::ALL.into_iter().filter(move |r| self.contains(*r))
    }

    /// The ids of the violated rules, in table order.
    pub fn ids(self) -> Vec<&'static str> {
        self.iter().map(Rule::id).collect()
    }
}

impl IntoIterator for Violations {
    type Item = Rule;
    type IntoIter = std::vec::IntoIter<Rule>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter().collect::<Vec<_>>().into_iter()
    }
}

impl FromIterator<Rule> for Violations {
    fn from_iter<I: IntoIterator<Item = Rule>>(iter: I) -> Self {
        let mut v = Violations::NONE;
        for r in iter {
            v.insert(r);
        }
        v
    }
}

/// Whether the S-CoT expresses ambiguity (scot.md section 3, v1.1): an
/// `uncertain` environment, lane or object field, or `poor` visibility. A
/// `conditional` side lane is a fact (free only under a condition), not doubt.
pub fn expresses_ambiguity(scot: &Scot) -> bool {
    let e = &scot.environment;
    let l = &scot.lanes;
    e.weather == Weather::Uncertain
        || e.lighting == Lighting::Uncertain
        || e.visibility == Visibility::Uncertain
        || e.visibility == Visibility::Poor
        || e.signal == Signal::Uncertain
        || e.zone == Zone::Uncertain
        || l.left == SideLane::Uncertain
        || l.right == SideLane::Uncertain
        || l.current == CurrentLane::Uncertain
        || scot.critical_objects().iter().any(|o| o.certainty == Certainty::Uncertain)
}

/// Applies all nine rules to an S-CoT and its own action.
pub fn validate(scot: &Scot) -> Violations {
    let mut v = scene_violations(scot, scot.action);
    if !intention_allows(&scot.intention, scot.action) {
        v.insert(Rule::IntentionAction);
    }
    v
}

/// The `intention_action` rule alone: whether `action` is compatible with every verb
/// of `intention`. With [`scene_violations`] it makes up [`validate`], for callers that
/// try many intentions and actions on one scene (the rule-safe grammar).
pub fn intention_allows(intention: &crate::Intention, action: MetaAction) -> bool {
    intention.verbs().all(|verb| verb.allows(action))
}

/// Applies the eight scene rules (all but `intention_action`) to the facts an
/// S-CoT states, with `action` in place of its own action.
///
/// This answers "would `action` be acceptable in the scene this S-CoT
/// describes?", which the validation gate's fallback and the data engine's
/// risk cost both need. `intention_action` is left out because it checks the
/// text's own consistency, not the action against the scene.
pub fn scene_violations(scot: &Scot, action: MetaAction) -> Violations {
    use Longitudinal as L;
    let e = &scot.environment;
    let lanes = &scot.lanes;
    let objects = scot.critical_objects();
    let lon = action.longitudinal;
    let slows = matches!(lon, L::Decelerate | L::Stop);
    let mut v = Violations::NONE;

    let immediate_in_path =
        objects.iter().any(|o| o.region == Region::EgoPath && o.distance == Distance::Immediate);
    if immediate_in_path && !slows {
        v.insert(Rule::HazardIgnorance);
    }
    if matches!(e.signal, Signal::Red | Signal::StopSign) && lon != L::Stop {
        v.insert(Rule::RightOfWay);
    }
    let vru_in_path = objects.iter().any(|o| o.class.is_vulnerable() && o.region == Region::EgoPath);
    if vru_in_path && !slows {
        v.insert(Rule::VulnerableUser);
    }
    let following = objects.iter().any(|o| {
        o.class.is_motor_vehicle()
            && matches!(o.distance, Distance::Immediate | Distance::Near)
            && ((o.region == Region::EgoPath && matches!(o.motion, Motion::Leading | Motion::Static))
                || (o.motion == Motion::CutIn && o.region != Region::Periphery))
    });
    if following && lon == L::Accelerate {
        v.insert(Rule::FollowingRisk);
    }
    let closed = |side: SideLane| matches!(side, SideLane::Blocked | SideLane::None);
    let bad_commitment = match action.lateral {
        Lateral::Left => closed(lanes.left),
        Lateral::Right => closed(lanes.right),
        Lateral::Straight => false,
    };
    if bad_commitment {
        v.insert(Rule::InvalidLaneCommitment);
    }
    let missed = match lanes.route {
        Route::Left => lanes.left == SideLane::Available && action.lateral != Lateral::Left,
        Route::Right => lanes.right == SideLane::Available && action.lateral != Lateral::Right,
        Route::Keep => false,
    };
    if missed {
        v.insert(Rule::MissedRouteLane);
    }
    let ambiguous = expresses_ambiguity(scot);
    if ambiguous && lon == L::Accelerate {
        v.insert(Rule::Overconfident);
    }
    let nothing_to_brake_for = matches!(e.signal, Signal::None | Signal::Green)
        && objects.is_empty()
        && lanes.current == CurrentLane::Free
        && e.zone == Zone::None
        && lanes.route == Route::Keep
        && !ambiguous;
    if nothing_to_brake_for && slows {
        v.insert(Rule::PhantomBraking);
    }
    v
}

/// How far `candidate` is from `from`: lateral steps (left and right are two
/// apart) plus longitudinal steps along accelerate, keep, decelerate, stop.
fn action_distance(from: MetaAction, candidate: MetaAction) -> u32 {
    let lat = |l: Lateral| match l {
        Lateral::Left => 0i32,
        Lateral::Straight => 1,
        Lateral::Right => 2,
    };
    let lon = |l: Longitudinal| match l {
        Longitudinal::Accelerate => 0i32,
        Longitudinal::Keep => 1,
        Longitudinal::Decelerate => 2,
        Longitudinal::Stop => 3,
    };
    (lat(from.lateral).abs_diff(lat(candidate.lateral)))
        + (lon(from.longitudinal).abs_diff(lon(candidate.longitudinal)))
}

/// The action closest to `from` that breaks none of the eight scene rules in
/// the scene `scot` describes, or `None` if every action breaks one.
///
/// Distance is lateral steps (left to right counts 2) plus longitudinal steps along accelerate, keep, decelerate, stop. Ties go to
/// the more cautious longitudinal value, then to `straight`, so the choice is
/// deterministic and errs toward safety.
pub fn closest_compliant_action(scot: &Scot, from: MetaAction) -> Option<MetaAction> {
    let caution = |l: Longitudinal| match l {
        Longitudinal::Stop => 0,
        Longitudinal::Decelerate => 1,
        Longitudinal::Keep => 2,
        Longitudinal::Accelerate => 3,
    };
    MetaAction::all()
        .filter(|a| scene_violations(scot, *a).is_empty())
        .min_by_key(|a| (action_distance(from, *a), caution(a.longitudinal), a.lateral != Lateral::Straight))
}

/// Why an output could not be checked against the rules.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FormatFailure {
    /// The text is neither a fast nor a slow output.
    #[error("{0}")]
    Parse(#[from] ParseError),
    /// A valid fast output: it carries an action but no S-CoT to validate.
    #[error("fast output (a lone action line) has no S-CoT to validate")]
    FastOutput(MetaAction),
}

/// A slow output that parsed, with the rules it breaks.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Checked {
    /// The parsed S-CoT.
    pub scot: Scot,
    /// The violated rules (empty: the sample passes).
    pub violations: Violations,
}

impl Checked {
    /// Whether the sample passes: it parsed and breaks no rule.
    pub fn passes(&self) -> bool {
        self.violations.is_empty()
    }
}

/// Parses and validates raw decoder text, as the validation gate, `dualpath
/// validate` and the metrics do. A parse failure (reported as `format`) means
/// no rule was evaluated.
pub fn check_output(text: &str) -> Result<Checked, FormatFailure> {
    match parse_output(text)? {
        Output::Fast(action) => Err(FormatFailure::FastOutput(action)),
        Output::Slow(scot) => {
            let violations = validate(&scot);
            Ok(Checked { scot, violations })
        }
    }
}
