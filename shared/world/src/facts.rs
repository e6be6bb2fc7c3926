//! Scene facts in the S-CoT vocabulary: the discretisation rules (distance
//! bins, motion classes, certainty, the critical-object selection) shared by
//! the world's ground truth and the data engine's estimate, and the ground
//! truth itself, computed from the 3-D world state and the expert's future.
//!
//! Sharing the rules means an audit mismatch is a perception or filtering
//! error, never two different definitions of `near`.

use serde::{Deserialize, Serialize};

use dualpath_scot::{
    Certainty, CriticalObject, CurrentLane, Distance, Environment, Intention, Lanes, Lateral, Longitudinal,
    MetaAction, Motion, ObjectClass, Reasoning, Region, Route, Scot, SideLane, Signal, Verb, Violations,
    Visibility, Zone,
};
use dualpath_scot::{Lighting as ScotLighting, Weather as ScotWeather};

use crate::road::{Road, LANE_WIDTH};
use crate::scene::{Ego, LightState, Lighting, NavCommand, Scene, TrafficControl, Weather, EGO_WIDTH};
use crate::sim::{Pose, Rollout};

/// Thresholds of the discretisation (docs/world.md lists and justifies them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FactThresholds {
    /// `immediate` below max(this, `immediate_headway_s` x ego speed), m.
    pub immediate_m: f64,
    /// Time headway that also counts as `immediate`, s.
    pub immediate_headway_s: f64,
    /// `near` below max(this, `near_headway_s` x ego speed), m; `far` beyond.
    pub near_m: f64,
    /// Time headway that also counts as `near` (the 4 s horizon), s.
    pub near_headway_s: f64,
    /// On-path objects farther than this are not critical, m (the horizon's
    /// reach at the highest speed limit: 19.4 m/s x 4 s).
    pub max_range_m: f64,
    /// Side-lane objects are critical only within this range, m.
    pub side_range_m: f64,
    /// Peripheral VRUs and animals are critical only within this range, m.
    pub periphery_range_m: f64,
    /// Below this speed an object is `static`, m/s.
    pub static_speed: f64,
    /// Above this lateral speed towards the ego lane a vehicle is `cut_in`, m/s.
    pub cut_in_lateral: f64,
    /// `uncertain` when less than this share of the object is visible.
    pub min_visible_fraction: f64,
    /// Visibility `good` at or above this meteorological range, m.
    pub good_visibility_m: f64,
    /// Visibility `poor` below this range, m (`reduced` in between).
    pub poor_visibility_m: f64,
    /// Zones (construction) are reported within this range ahead, m.
    pub control_range_m: f64,
    /// Signals count within at least this range, m (see [`signal_range`]).
    pub signal_min_m: f64,
    /// ... or within this many seconds at the ego speed.
    pub signal_headway_s: f64,
    /// Half width of the ego corridor around the future path, m.
    pub corridor_half_width_m: f64,
}

impl Default for FactThresholds {
    fn default() -> Self {
        FactThresholds {
            immediate_m: 8.0,
            immediate_headway_s: 1.5,
            near_m: 30.0,
            near_headway_s: 4.0,
            max_range_m: 80.0,
            side_range_m: 30.0,
            periphery_range_m: 20.0,
            static_speed: 0.3,
            cut_in_lateral: 0.4,
            min_visible_fraction: 0.35,
            good_visibility_m: 150.0,
            poor_visibility_m: 50.0,
            control_range_m: 60.0,
            signal_min_m: 20.0,
            signal_headway_s: 4.0,
            corridor_half_width_m: EGO_WIDTH / 2.0 + 0.3,
        }
    }
}

/// One object as the facts see it, before selection.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObjectFact {
    /// Instance id (agent id).
    pub instance: u16,
    /// Class.
    pub class: ObjectClass,
    /// Region relative to the ego path.
    pub region: Region,
    /// Distance from the camera to the object's nearest face, m.
    pub distance_m: f64,
    /// Motion class.
    pub motion: Motion,
    /// Certainty.
    pub certainty: Certainty,
}

/// Distance bin of a range at an ego speed.
pub fn distance_bin(th: &FactThresholds, distance_m: f64, ego_speed: f64) -> Distance {
    if distance_m < th.immediate_m.max(th.immediate_headway_s * ego_speed) {
        Distance::Immediate
    } else if distance_m < th.near_m.max(th.near_headway_s * ego_speed) {
        Distance::Near
    } else {
        Distance::Far
    }
}

/// Motion class of an object from its speed, heading relative to the ego
/// direction (rad), lateral speed (left positive) and lateral offset from the
/// ego (left positive).
pub fn motion_class(
    th: &FactThresholds,
    speed: f64,
    heading: f64,
    lateral_speed: f64,
    lateral_offset: f64,
) -> Motion {
    let toward_ego = lateral_speed * lateral_offset < 0.0;
    if speed < th.static_speed && lateral_speed.abs() < th.static_speed {
        Motion::Static
    } else if heading.cos().abs() < 0.5 || (lateral_speed.abs() > 0.5 && speed < th.static_speed) {
        Motion::Crossing
    } else if heading.cos() < -0.5 {
        Motion::Oncoming
    } else if toward_ego && lateral_speed.abs() > th.cut_in_lateral && lateral_offset.abs() > 0.8 {
        Motion::CutIn
    } else {
        Motion::Leading
    }
}

/// Certainty of an object from its visible share, distance and the visibility class.
pub fn certainty(
    th: &FactThresholds,
    visible_fraction: f64,
    distance_m: f64,
    visibility: Visibility,
    night: bool,
) -> Certainty {
    let limit = match visibility {
        Visibility::Poor => 20.0,
        Visibility::Reduced => 45.0,
        _ if night => 50.0,
        _ => f64::INFINITY,
    };
    if visible_fraction < th.min_visible_fraction || distance_m > limit {
        Certainty::Uncertain
    } else {
        Certainty::Certain
    }
}

/// How far ahead a light or stop sign counts as the signal governing the ego
/// lane: the reach of the 4 s horizon (max(`signal_min_m`, `signal_headway_s`
/// x speed)).
pub fn signal_range(th: &FactThresholds, ego_speed: f64) -> f64 {
    th.signal_min_m.max(th.signal_headway_s * ego_speed)
}

/// The intersection zone counts from at least this far before its near edge, m.
pub const INTERSECTION_ZONE_M: f64 = 50.0;
/// A crosswalk zone counts from at least this far before it, m.
pub const CROSSWALK_ZONE_M: f64 = 40.0;

/// How far ahead a zone is entered within the horizon (scot.md section 2a: the
/// special area the ego is in or enters within the horizon): the horizon's
/// reach at the ego speed (`near_headway_s` x speed), at least `min_m`.
pub fn zone_reach(th: &FactThresholds, min_m: f64, ego_speed: f64) -> f64 {
    min_m.max(th.near_headway_s * ego_speed)
}

/// Whether the zone the next stop line guards (the intersection's near edge,
/// else a crosswalk past the line, else the stop line itself) lies beyond the
/// horizon's reach ([`zone_reach`], [`signal_range`] for a bare stop line);
/// `false` without a stop line ahead.
///
/// Until it is within reach neither the control nor the zone is a fact of the
/// frame (scot.md 2a: `red` and `stop_sign` are stated only while the plan
/// halts, and a braking approach before that is explained by the zone it
/// enters), so the expert's plan neither brakes for the control nor slows for
/// the turn yet ([`crate::sim::PlanLimits::stop_zone_beyond_reach`]): a plan that
/// did would decelerate with no fact to state why.
pub fn stop_zone_beyond_reach(scene: &Scene, th: &FactThresholds) -> bool {
    let Some(line) = scene.stop_line_s else { return false };
    let (ego_s, v) = (scene.ego.s, scene.ego.speed);
    if let Some(i) = scene.road.intersection {
        return i.near_edge_s() - ego_s >= zone_reach(th, INTERSECTION_ZONE_M, v);
    }
    match scene.road.crosswalk_s.filter(|c| *c >= line) {
        Some(c) => c - ego_s >= zone_reach(th, CROSSWALK_ZONE_M, v),
        None => line - ego_s >= signal_range(th, v),
    }
}

/// The `signal` fact (scot.md section 2a) from the control at the ego lane's
/// next stop line (`control`, its state now), the distance to that line and
/// whether the plan halts within the horizon.
///
/// A control is stated once its stop line is within [`signal_range`]; `red`
/// and `stop_sign` only while the plan halts for them (a red the ego will not
/// reach before it turns green, or a stop sign already honoured, is `none`),
/// so `right_of_way` holds for a truthful expert by the field's meaning.
pub fn signal_fact(
    th: &FactThresholds,
    control: Signal,
    line_ahead_m: f64,
    ego_speed: f64,
    halts: bool,
) -> Signal {
    if !(line_ahead_m > -1.0 && line_ahead_m < signal_range(th, ego_speed)) {
        return Signal::None;
    }
    match control {
        Signal::Red | Signal::StopSign if !halts => Signal::None,
        other => other,
    }
}

/// Visibility class from a meteorological range.
pub fn visibility_class(
    th: &FactThresholds,
    range_m: f64,
    lighting: Lighting,
    weather: Weather,
) -> Visibility {
    let night_wet = lighting == Lighting::Night && weather != Weather::Clear;
    if range_m < th.poor_visibility_m {
        Visibility::Poor
    } else if range_m < th.good_visibility_m || night_wet {
        Visibility::Reduced
    } else {
        Visibility::Good
    }
}

/// Chooses the critical objects: every on-path object within range, side-lane
/// objects that are near, peripheral VRUs and animals that are close; at most
/// one cone (the nearest) since a row of cones is one fact; ordered by region
/// (ego path, lanes, periphery) then distance; at most 8.
pub fn select_critical(
    th: &FactThresholds,
    ego_speed: f64,
    mut objects: Vec<ObjectFact>,
) -> Vec<CriticalObject> {
    objects.retain(|o| {
        o.distance_m <= th.max_range_m
            && match o.region {
                Region::EgoPath => true,
                Region::LeftLane | Region::RightLane => {
                    o.distance_m <= th.side_range_m && o.class != ObjectClass::Cone
                }
                Region::Periphery => {
                    (o.class.is_vulnerable()
                        || o.class == ObjectClass::Animal
                        || o.motion == Motion::Crossing)
                        && o.distance_m <= th.periphery_range_m
                }
            }
    });
    let rank = |r: Region| match r {
        Region::EgoPath => 0,
        Region::LeftLane | Region::RightLane => 1,
        Region::Periphery => 2,
    };
    objects.sort_by(|a, b| {
        rank(a.region)
            .cmp(&rank(b.region))
            .then(a.distance_m.total_cmp(&b.distance_m))
            .then(a.instance.cmp(&b.instance))
    });
    let mut out = Vec::new();
    let mut cone_seen = false;
    for o in objects {
        if o.class == ObjectClass::Cone {
            if cone_seen {
                continue;
            }
            cone_seen = true;
        }
        out.push(CriticalObject {
            class: o.class,
            region: o.region,
            distance: distance_bin(th, o.distance_m, ego_speed),
            motion: o.motion,
            certainty: o.certainty,
        });
        if out.len() == dualpath_scot::MAX_CRITICAL_OBJECTS {
            break;
        }
    }
    out
}

/// An agent in a side lane this far behind the ego centre (plus half its
/// length) up to `SIDE_BLOCKED_AHEAD_M` ahead blocks that lane, m.
pub const SIDE_BLOCKED_BEHIND_M: f64 = 8.0;
/// See [`SIDE_BLOCKED_BEHIND_M`], m.
pub const SIDE_BLOCKED_AHEAD_M: f64 = 12.0;
/// An agent in a side lane this far behind up to `SIDE_CONDITIONAL_AHEAD_M`
/// ahead (plus half its length) makes that lane `conditional`, m.
pub const SIDE_CONDITIONAL_BEHIND_M: f64 = 15.0;
/// See [`SIDE_CONDITIONAL_BEHIND_M`], m.
pub const SIDE_CONDITIONAL_AHEAD_M: f64 = 20.0;
/// A lane closure blocks a side lane when it starts within this range, m.
pub const SIDE_CLOSURE_M: f64 = 30.0;
/// Objects within this range ahead occupy or block the current lane, m.
pub const CURRENT_LANE_RANGE_M: f64 = 40.0;

/// What one same-direction agent in a side lane, its centre `rel` m ahead of
/// the ego centre (negative behind), makes of that lane: `blocked` alongside,
/// `conditional` close enough to matter for a lane change now, else `available`.
pub fn side_occupancy(rel: f64, half_length: f64) -> SideLane {
    if rel > -SIDE_BLOCKED_BEHIND_M - half_length && rel < SIDE_BLOCKED_AHEAD_M + half_length {
        SideLane::Blocked
    } else if rel > -SIDE_CONDITIONAL_BEHIND_M && rel < SIDE_CONDITIONAL_AHEAD_M + half_length {
        SideLane::Conditional
    } else {
        SideLane::Available
    }
}

/// Whether an object in the ego lane makes it `blocked` rather than `occupied`:
/// it stands still and is not a vehicle queueing at a light or stop sign
/// (a stopped car with no signal ahead is parked or stalled).
pub fn blocks_lane(class: ObjectClass, motion: Motion, signal: Signal) -> bool {
    if motion != Motion::Static {
        return false;
    }
    let queueing = matches!(signal, Signal::Red | Signal::Yellow | Signal::StopSign);
    !(class.is_motor_vehicle() && queueing)
}

/// How long before the horizon's end the plan must reach a turn for the turn
/// to be the route's move within the horizon, s (a turn begun later has not
/// yet turned the ego by the 20 degrees that make it `left` / `right`).
pub const TURN_LEAD_S: f64 = 1.0;

/// Distance along the road the plan covers by `HORIZON - TURN_LEAD_S`, m:
/// a turn whose near edge lies within it is due.
pub fn turn_reach(poses: &[Pose]) -> f64 {
    let t_due = crate::sim::HORIZON - TURN_LEAD_S;
    let s0 = poses.first().map_or(0.0, |p| p.s);
    let mut reach = 0.0;
    for w in poses.windows(2) {
        if w[1].t >= t_due && w[1].t > w[0].t {
            let f = ((t_due - w[0].t) / (w[1].t - w[0].t)).clamp(0.0, 1.0);
            return w[0].s + f * (w[1].s - w[0].s) - s0;
        }
        reach = w[1].s - s0;
    }
    reach
}

/// The route field (scot.md section 2a: the lateral move the route needs
/// within the horizon).
///
/// Near an intersection (`intersection_ahead_m` < 50 m, not yet crossed) the
/// route needs the command's side only when the turn is *due*: the plan
/// reaches the intersection's near edge `TURN_LEAD_S` before the horizon ends
/// (`turn_reach_m`), or the plan's own lateral move (`plan_lateral`) already is
/// the turn, and no red light or stop sign demands a stop first; elsewhere it
/// needs the side when a lane is there (a lane change).
pub fn route_of(
    command: NavCommand,
    has_left: bool,
    has_right: bool,
    intersection_ahead_m: Option<f64>,
    turn_reach_m: f64,
    plan_lateral: Lateral,
    signal: Signal,
) -> Route {
    let near_intersection = intersection_ahead_m.is_some_and(|d| d < 50.0);
    // A red light or stop sign holds the turn back: it is not due while a stop is.
    let stop_first = matches!(signal, Signal::Red | Signal::StopSign);
    let turning = matches!(
        (command, plan_lateral),
        (NavCommand::Left, Lateral::Left) | (NavCommand::Right, Lateral::Right)
    );
    let turn_due = !stop_first && (turning || intersection_ahead_m.is_some_and(|d| d <= turn_reach_m));
    match command {
        NavCommand::Left if (near_intersection && turn_due) || (!near_intersection && has_left) => {
            Route::Left
        }
        NavCommand::Right if (near_intersection && turn_due) || (!near_intersection && has_right) => {
            Route::Right
        }
        _ => Route::Keep,
    }
}

/// A due turn makes the road it turns into the space on that side (scot.md
/// section 2a): that side reads `available` whatever the adjacent lane holds
/// (`invalid_lane_commitment` forbids moving towards a `none` or `blocked` side,
/// and the turn enters the cross road, not the adjacent lane).
pub fn turn_side(
    side: SideLane,
    route: Route,
    this_side: Route,
    intersection_ahead_m: Option<f64>,
) -> SideLane {
    if route == this_side && intersection_ahead_m.is_some_and(|d| d < 50.0) {
        SideLane::Available
    } else {
        side
    }
}

/// Half the extent along the road of a footprint (`length` x `width`) turned by
/// `heading` from the road's direction, m: how far its nearest face lies before
/// its centre (a crossing car shows its side, half its width before the centre).
pub fn half_extent_along(length: f64, width: f64, heading: f64) -> f64 {
    (length * heading.cos().abs() + width * heading.sin().abs()) / 2.0
}

/// The ego's lane for the facts: the one its centre lies in; exactly on a lane
/// boundary (half-way through a lane change) the one it is leaving, so the lane
/// it moves into is the side it enters (scot.md 2a `left` / `right`).
pub fn ego_lane(road: &Road, ego: &Ego) -> Option<usize> {
    let leaving = road.lane_at(ego.y - 1e-6 * ego.heading.signum());
    road.lane_at(ego.y).map(|l| leaving.unwrap_or(l))
}

/// The S-CoT spelling of a world weather.
pub fn scot_weather(w: Weather) -> ScotWeather {
    match w {
        Weather::Clear => ScotWeather::Clear,
        Weather::Rain => ScotWeather::Rain,
        Weather::Snow => ScotWeather::Snow,
        Weather::Fog => ScotWeather::Fog,
    }
}

/// The S-CoT spelling of a world lighting.
pub fn scot_lighting(l: Lighting) -> ScotLighting {
    match l {
        Lighting::Day => ScotLighting::Day,
        Lighting::Dusk => ScotLighting::Dusk,
        Lighting::Night => ScotLighting::Night,
    }
}

/// The world's ground truth for one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// The environment line.
    pub environment: Environment,
    /// The lanes line.
    pub lanes: Lanes,
    /// Every candidate object with its true facts (before selection).
    pub objects: Vec<ObjectFact>,
    /// The selected critical objects.
    pub critical_objects: Vec<CriticalObject>,
}

impl Truth {
    /// The truth as an S-CoT with `action` (intention and reasoning are
    /// placeholders: only the facts and the action are meant).
    pub fn scot(&self, action: MetaAction) -> Scot {
        Scot::new(
            self.environment,
            self.critical_objects.clone(),
            self.lanes,
            Intention::new([Verb::KeepLane]).expect("one verb is a valid intention"),
            Reasoning::new("ground truth").expect("a short reasoning is valid"),
            action,
        )
        .expect("select_critical keeps at most eight objects")
    }

    /// The scene rules (scot.md section 4, all but `intention_action`) that
    /// `action` breaks in the scene these facts describe.
    pub fn violations(&self, action: MetaAction) -> Violations {
        dualpath_scot::scene_violations(&self.scot(action), action)
    }
}

/// Lateral position of the expert path at arc length `s` (linear between poses;
/// beyond the last pose the path continues along its final heading).
pub fn path_y_at(poses: &[Pose], s: f64) -> f64 {
    for w in poses.windows(2) {
        if s <= w[1].s && w[1].s > w[0].s {
            let t = ((s - w[0].s) / (w[1].s - w[0].s)).clamp(0.0, 1.0);
            return w[0].y + t * (w[1].y - w[0].y);
        }
    }
    let last = poses[poses.len() - 1];
    if s <= poses[0].s {
        return poses[0].y;
    }
    last.y + (s - last.s) * last.heading.tan().clamp(-3.0, 3.0)
}

/// Ground-truth facts of the scene's current frame given the expert's plan.
pub fn truth(
    scene: &Scene,
    plan: &Rollout,
    th: &FactThresholds,
    visible_fraction: &dyn Fn(u16) -> Option<f64>,
) -> Truth {
    let poses = &plan.poses;
    let road = &scene.road;
    let ego = &scene.ego;
    let c = &scene.conditions;
    let visibility = visibility_class(th, c.visibility_m, c.lighting, c.weather);
    let ahead = |s: f64| s - ego.s;
    let halts = plan.action.longitudinal == Longitudinal::Stop;
    let signal = match (scene.control, scene.stop_line_s) {
        (Some(ctrl), Some(line)) => {
            let state = match ctrl {
                TrafficControl::StopSign => Signal::StopSign,
                TrafficControl::Light { .. } => match ctrl.light_at(scene.time) {
                    Some(LightState::Green) | None => Signal::Green,
                    Some(LightState::Yellow) => Signal::Yellow,
                    Some(LightState::Red) => Signal::Red,
                },
            };
            signal_fact(th, state, ahead(line), ego.speed, halts)
        }
        _ => Signal::None,
    };
    let zone = if scene
        .construction
        .is_some_and(|k| ahead(k.start_s) < th.control_range_m && ahead(k.end_s) > 0.0)
    {
        Zone::Construction
    } else if road.intersection.is_some_and(|i| {
        ahead(i.near_edge_s()) < zone_reach(th, INTERSECTION_ZONE_M, ego.speed) && ahead(i.far_edge_s()) > 0.0
    }) {
        Zone::Intersection
    } else if road
        .crosswalk_s
        .is_some_and(|s| ahead(s) < zone_reach(th, CROSSWALK_ZONE_M, ego.speed) && ahead(s) > -3.0)
    {
        Zone::Crosswalk
    } else {
        Zone::None
    };
    let environment = Environment {
        weather: scot_weather(c.weather),
        lighting: scot_lighting(c.lighting),
        visibility,
        signal,
        zone,
    };

    // Lanes.
    let ego_lane = ego_lane(road, ego);
    let side = |offset: i64| -> SideLane {
        let Some(lane) = ego_lane else { return SideLane::None };
        let target = lane as i64 + offset;
        if target < 0 || target >= road.lanes as i64 {
            return SideLane::None;
        }
        let target = target as usize;
        let closed = scene
            .construction
            .is_some_and(|k| k.lane == target && ahead(k.start_s) < SIDE_CLOSURE_M && ahead(k.end_s) > -5.0);
        let mut state = SideLane::Available;
        for a in &scene.agents {
            if road.lane_at(a.y) != Some(target) || a.heading.cos() < 0.0 {
                continue;
            }
            match side_occupancy(ahead(a.s), a.length / 2.0) {
                SideLane::Blocked => return SideLane::Blocked,
                SideLane::Conditional => state = SideLane::Conditional,
                _ => {}
            }
        }
        if closed {
            SideLane::Blocked
        } else {
            state
        }
    };
    let mut current = CurrentLane::Free;
    if let Some(lane) = ego_lane {
        let yc = road.lane_centre(lane);
        for a in &scene.agents {
            let rel = ahead(a.s) - half_extent_along(a.length, a.width, a.heading);
            if !(0.0..=CURRENT_LANE_RANGE_M).contains(&rel)
                || (a.y - yc).abs() > LANE_WIDTH / 2.0 + a.width / 2.0 - 0.3
            {
                continue;
            }
            let motion = motion_class(th, a.speed, a.heading, a.lateral_speed, a.y - ego.y);
            if blocks_lane(a.class, motion, signal) {
                current = CurrentLane::Blocked;
                break;
            }
            current = CurrentLane::Occupied;
        }
        if scene
            .construction
            .is_some_and(|k| k.lane == lane && ahead(k.start_s) < 40.0 && ahead(k.end_s) > 0.0)
        {
            current = CurrentLane::Blocked;
        }
    }
    let has = |o: i64| ego_lane.is_some_and(|l| l as i64 + o >= 0 && ((l as i64 + o) as usize) < road.lanes);
    let intersection_ahead_m =
        road.intersection.filter(|i| ahead(i.far_edge_s()) > 0.0).map(|i| ahead(i.near_edge_s()));
    let route = route_of(
        scene.command,
        has(1),
        has(-1),
        intersection_ahead_m,
        turn_reach(poses),
        plan.action.lateral,
        signal,
    );
    let lanes = Lanes {
        left: turn_side(side(1), route, Route::Left, intersection_ahead_m),
        current,
        right: turn_side(side(-1), route, Route::Right, intersection_ahead_m),
        route,
    };

    // Objects: region from the expert's future path.
    let mut objects = Vec::new();
    for a in &scene.agents {
        let rel = ahead(a.s) - half_extent_along(a.length, a.width, a.heading);
        if rel <= 0.5 {
            continue;
        }
        // Outside the 90 degree field of view: not a fact of the image.
        let bearing = (a.y - ego.y).atan2(ahead(a.s)) - ego.heading;
        if bearing.abs() > std::f64::consts::FRAC_PI_4 + 0.05 {
            continue;
        }
        let Some(visible) = visible_fraction(a.id) else { continue };
        let path_y = path_y_at(poses, a.s);
        let half = a.width / 2.0 + th.corridor_half_width_m;
        let region = if (a.y - path_y).abs() < half {
            Region::EgoPath
        } else {
            match (road.lane_at(a.y), ego_lane) {
                (Some(l), Some(e)) if l == e + 1 => Region::LeftLane,
                (Some(l), Some(e)) if l + 1 == e => Region::RightLane,
                (None, Some(e)) if road.in_oncoming(a.y) && e + 1 == road.lanes => Region::LeftLane,
                _ => Region::Periphery,
            }
        };
        let motion = motion_class(th, a.speed, a.heading, a.lateral_speed, a.y - ego.y);
        let certainty = certainty(th, visible, rel, visibility, c.lighting == Lighting::Night);
        objects.push(ObjectFact {
            instance: a.id,
            class: a.class,
            region,
            distance_m: rel,
            motion,
            certainty,
        });
    }
    let critical_objects = select_critical(th, ego.speed, objects.clone());
    Truth { environment, lanes, objects, critical_objects }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_bins_scale_with_speed() {
        let th = FactThresholds::default();
        // immediate: closer than 8 m or reached within 1.5 s; near: 30 m or within 4 s.
        assert_eq!(distance_bin(&th, 7.0, 5.0), Distance::Immediate);
        assert_eq!(distance_bin(&th, 9.0, 5.0), Distance::Near);
        assert_eq!(distance_bin(&th, 15.0, 5.0), Distance::Near);
        assert_eq!(distance_bin(&th, 15.0, 20.0), Distance::Immediate);
        assert_eq!(distance_bin(&th, 45.0, 5.0), Distance::Far);
        assert_eq!(distance_bin(&th, 45.0, 15.0), Distance::Near);
    }

    #[test]
    fn motion_classes() {
        let th = FactThresholds::default();
        assert_eq!(motion_class(&th, 0.0, 0.0, 0.0, 3.0), Motion::Static);
        assert_eq!(motion_class(&th, 8.0, 0.0, 0.0, 0.0), Motion::Leading);
        assert_eq!(motion_class(&th, 8.0, std::f64::consts::PI, 0.0, 7.0), Motion::Oncoming);
        assert_eq!(motion_class(&th, 0.0, 1.57, 1.4, -4.0), Motion::Crossing);
        assert_eq!(motion_class(&th, 8.0, 0.1, -1.3, 3.2), Motion::CutIn);
    }

    #[test]
    fn selection_orders_by_region_and_keeps_one_cone() {
        let th = FactThresholds::default();
        let f = |instance, class, region, d| ObjectFact {
            instance,
            class,
            region,
            distance_m: d,
            motion: Motion::Static,
            certainty: Certainty::Certain,
        };
        let out = select_critical(
            &th,
            5.0,
            vec![
                f(1, ObjectClass::Cone, Region::EgoPath, 20.0),
                f(2, ObjectClass::Cone, Region::EgoPath, 26.0),
                f(3, ObjectClass::Vehicle, Region::LeftLane, 12.0),
                f(4, ObjectClass::Vehicle, Region::Periphery, 5.0),
                f(5, ObjectClass::Pedestrian, Region::Periphery, 8.0),
                f(6, ObjectClass::Barrier, Region::EgoPath, 15.0),
            ],
        );
        let classes: Vec<_> = out.iter().map(|o| o.class).collect();
        assert_eq!(
            classes,
            vec![ObjectClass::Barrier, ObjectClass::Cone, ObjectClass::Vehicle, ObjectClass::Pedestrian]
        );
    }

    #[test]
    fn a_turned_footprint_shows_its_side() {
        assert!((half_extent_along(4.5, 1.8, 0.0) - 2.25).abs() < 1e-9);
        assert!((half_extent_along(4.5, 1.8, std::f64::consts::PI) - 2.25).abs() < 1e-9);
        assert!((half_extent_along(4.5, 1.8, std::f64::consts::FRAC_PI_2) - 0.9).abs() < 1e-9);
    }

    #[test]
    fn zones_count_from_the_horizons_reach() {
        let th = FactThresholds::default();
        assert_eq!(zone_reach(&th, INTERSECTION_ZONE_M, 8.0), 50.0);
        assert!((zone_reach(&th, INTERSECTION_ZONE_M, 19.4) - 77.6).abs() < 1e-9);
        assert!((zone_reach(&th, CROSSWALK_ZONE_M, 12.0) - 48.0).abs() < 1e-9);
    }

    #[test]
    fn a_stop_zone_is_beyond_reach_until_the_horizon_covers_it() {
        let th = FactThresholds::default();
        let mut s = crate::sim::tests_support::empty_scene(1, 10.0);
        assert!(!stop_zone_beyond_reach(&s, &th), "no stop line, nothing to wait for");
        // An intersection whose near edge is 62 m ahead: beyond 50 m at 10 m/s, within 4 s at 19 m/s.
        s.road.intersection = Some(crate::road::Intersection { stop_line_s: 60.0, width: 7.0 });
        s.stop_line_s = Some(60.0);
        s.control = Some(TrafficControl::StopSign);
        assert!(stop_zone_beyond_reach(&s, &th));
        s.ego.speed = 19.0;
        assert!(!stop_zone_beyond_reach(&s, &th));
        // A lone stop sign guards the crossing just past its line.
        s.road.intersection = None;
        s.ego.speed = 8.0;
        s.stop_line_s = Some(45.0);
        s.road.crosswalk_s = Some(46.0);
        assert!(stop_zone_beyond_reach(&s, &th));
        s.ego.s = 10.0;
        assert!(!stop_zone_beyond_reach(&s, &th));
    }

    #[test]
    fn half_way_through_a_lane_change_the_ego_is_in_the_lane_it_leaves() {
        let mut s = crate::sim::tests_support::empty_scene(2, 10.0);
        let boundary = (s.road.lane_centre(0) + s.road.lane_centre(1)) / 2.0;
        s.ego.y = boundary;
        s.ego.heading = 0.1;
        assert_eq!(ego_lane(&s.road, &s.ego), Some(0));
        s.ego.heading = -0.1;
        assert_eq!(ego_lane(&s.road, &s.ego), Some(1));
        s.ego.y = s.road.lane_centre(1) - 0.5;
        s.ego.heading = 0.1;
        assert_eq!(ego_lane(&s.road, &s.ego), Some(1));
    }

    #[test]
    fn truth_of_a_blocked_lane() {
        let mut s = crate::sim::tests_support::empty_scene(1, 8.0);
        s.agents.push(crate::sim::tests_support::obstacle(1, 20.0, 0.0));
        let poses = vec![
            Pose { t: 0.0, s: 0.0, y: 0.0, heading: 0.0, speed: 8.0 },
            Pose { t: 4.0, s: 15.0, y: 0.0, heading: 0.0, speed: 0.0 },
        ];
        let action = crate::sim::reference_action(&poses, &crate::sim::ActionThresholds::default());
        let t = truth(&s, &Rollout { poses, action }, &FactThresholds::default(), &|_| Some(1.0));
        assert_eq!(t.lanes.current, CurrentLane::Blocked);
        assert_eq!(t.lanes.left, SideLane::None);
        assert_eq!(t.critical_objects.len(), 1);
        assert_eq!(t.critical_objects[0].region, Region::EgoPath);
        assert_eq!(t.critical_objects[0].distance, Distance::Near);
    }
}
