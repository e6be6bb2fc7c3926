//! The engine's scene facts, from perception priors only (detections, masks,
//! depth, tags, map, the logged future trajectory), and the complexity label
//! from the paper's three risk dimensions.
//!
//! The discretisation rules are `dualpath_world::facts`, shared with the world's
//! ground truth, so the audit measures perception and filtering, not wording.

use serde::{Deserialize, Serialize};

use dualpath_scot::{
    CriticalObject, CurrentLane, Environment, Lanes, Lateral, Lighting, Longitudinal, MetaAction, Motion,
    ObjectClass, Region, Route, SideLane, Signal, Weather, Zone,
};
use dualpath_world::dataset::Priors;
use dualpath_world::facts::{
    certainty, motion_class, route_of, select_critical, turn_side, visibility_class, FactThresholds,
    ObjectFact,
};
use dualpath_world::scene::{Lighting as WorldLighting, NavCommand, Weather as WorldWeather};

use crate::corridor::{corridor_mask, lane_masks, overlap_shares};

/// Settings of the filter and of the complexity labeller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EngineConfig {
    /// Discretisation thresholds (shared with the world's ground truth).
    pub facts: FactThresholds,
    /// An object is on the ego path when at least this share of its mask lies in the corridor.
    pub corridor_share: f64,
    /// An object is in a lane when at least this share of its mask lies in the lane strip.
    pub lane_share: f64,
    /// Density risk: at least this many dynamic agents within `near_m`.
    pub density_agents: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            facts: FactThresholds::default(),
            corridor_share: 0.2,
            lane_share: 0.3,
            density_agents: 3,
        }
    }
}

/// Which of the three risk dimensions a scene has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Risk {
    /// Lights, night, adverse weather or visibility, construction, intersection.
    pub environment: bool,
    /// Several nearby dynamic agents.
    pub density: bool,
    /// An on-path object or a lane conflict that needs a non-cruising action.
    pub strategic: bool,
}

impl Risk {
    /// Complex when any dimension is present.
    pub fn complex(&self) -> bool {
        self.environment || self.density || self.strategic
    }
}

/// Everything the engine knows about one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EngineFacts {
    /// The environment line.
    pub environment: Environment,
    /// The lanes line.
    pub lanes: Lanes,
    /// Every detected object with its filtered facts.
    pub objects: Vec<ObjectFact>,
    /// The selected critical objects, nearest on-path first.
    pub critical_objects: Vec<CriticalObject>,
    /// Ego speed, m/s.
    pub ego_speed: f64,
    /// Navigation command.
    pub command: NavCommand,
    /// The meta-action of the logged future trajectory.
    pub reference: MetaAction,
    /// Risk dimensions.
    pub risk: Risk,
}

fn parse_command(s: &str) -> NavCommand {
    match s {
        "straight" => NavCommand::Straight,
        "left" => NavCommand::Left,
        "right" => NavCommand::Right,
        _ => NavCommand::Unknown,
    }
}

/// Derives the facts of a frame from its priors and instance mask.
pub fn engine_facts(
    cfg: &EngineConfig,
    priors: &Priors,
    mask: &[u16],
    ego_speed: f64,
    command: &str,
    reference: MetaAction,
) -> EngineFacts {
    let th = &cfg.facts;
    let cam = &priors.camera;
    let corridor = corridor_mask(cam, &priors.ego_future, th.corridor_half_width_m, th.max_range_m);
    let on_path = overlap_shares(mask, &corridor);
    let lanes_m = lane_masks(cam, &priors.map);
    let share = |m: &Option<crate::corridor::RegionMask>| {
        m.as_ref().map(|m| overlap_shares(mask, m)).unwrap_or_default()
    };
    let (in_current, in_left, in_right) =
        (share(&lanes_m.current), share(&lanes_m.left), share(&lanes_m.right));

    let weather = match priors.tags.weather.as_str() {
        "rain" => WorldWeather::Rain,
        "snow" => WorldWeather::Snow,
        "fog" => WorldWeather::Fog,
        _ => WorldWeather::Clear,
    };
    let lighting = match priors.tags.lighting.as_str() {
        "night" => WorldLighting::Night,
        "dusk" => WorldLighting::Dusk,
        _ => WorldLighting::Day,
    };
    let visibility = visibility_class(th, priors.tags.visibility_m, lighting, weather);
    let night = lighting == WorldLighting::Night;

    // Signals from the detector (the sign or light must be seen to count).
    let signal_range = dualpath_world::facts::signal_range(th, ego_speed);
    let mut signal = Signal::None;
    for d in &priors.detections {
        if d.depth_m > signal_range {
            continue;
        }
        match (d.label.as_str(), d.state.as_deref()) {
            ("traffic_light", Some("red")) => signal = Signal::Red,
            ("traffic_light", Some("yellow")) => signal = Signal::Yellow,
            ("traffic_light", _) => signal = Signal::Green,
            ("stop_sign", _) => signal = Signal::StopSign,
            _ => {}
        }
    }

    // Objects.
    let mut objects = Vec::new();
    let mut works = 0usize;
    for d in &priors.detections {
        let Ok(class) = d.label.parse::<ObjectClass>() else { continue };
        let p = |m: &std::collections::HashMap<u16, f64>| m.get(&d.instance).copied().unwrap_or(0.0);
        let region = if p(&on_path) >= cfg.corridor_share {
            Region::EgoPath
        } else if p(&in_left) >= cfg.lane_share && p(&in_left) >= p(&in_right) {
            Region::LeftLane
        } else if p(&in_right) >= cfg.lane_share {
            Region::RightLane
        } else {
            Region::Periphery
        };
        // Lateral offset of the box centre from the optical axis at its depth.
        let u = (d.bbox[0] + d.bbox[2]) as f64 / 2.0;
        let lateral = -(u - cam.cx) * d.depth_m / cam.fx;
        let motion = match d.track {
            Some(t) => motion_class(th, t.speed_mps, t.heading_rad, t.lateral_speed_mps, lateral),
            None => Motion::Static,
        };
        let certainty = certainty(th, d.visible_fraction, d.depth_m, visibility, night);
        if matches!(class, ObjectClass::Cone | ObjectClass::Barrier) && d.depth_m < th.control_range_m {
            works += 1;
        }
        objects.push(ObjectFact {
            instance: d.instance,
            class,
            region,
            distance_m: d.depth_m,
            motion,
            certainty,
        });
    }

    let map = &priors.map;
    let zone = if works > 0 {
        Zone::Construction
    } else if map.intersection_ahead_m.is_some_and(|d| d < 50.0)
        && map.intersection_end_m.is_some_and(|d| d > 0.0)
    {
        Zone::Intersection
    } else if map.crosswalk_ahead_m.is_some_and(|d| d < 40.0 && d > -3.0) {
        Zone::Crosswalk
    } else {
        Zone::None
    };
    let environment = Environment {
        weather: dualpath_world::facts::scot_weather(weather),
        lighting: dualpath_world::facts::scot_lighting(lighting),
        visibility,
        signal,
        zone,
    };

    // Lane availability from what is seen in each lane strip.
    let side_state = |shares: &std::collections::HashMap<u16, f64>, exists: bool| -> SideLane {
        if !exists {
            return SideLane::None;
        }
        let mut state = SideLane::Available;
        for o in &objects {
            if shares.get(&o.instance).copied().unwrap_or(0.0) < cfg.lane_share || o.region == Region::EgoPath
            {
                continue;
            }
            if o.motion == Motion::Oncoming {
                continue;
            }
            let works = matches!(o.class, ObjectClass::Cone | ObjectClass::Barrier);
            if o.distance_m < 12.0 || (works && o.distance_m < 30.0) {
                return SideLane::Blocked;
            }
            if o.distance_m < 20.0 {
                state = SideLane::Conditional;
            }
        }
        state
    };
    let lane_count = map.lanes.iter().filter(|l| l.index >= 0).count();
    let ego_lane = map.ego_lane;
    let has_left = ego_lane.is_some_and(|l| l + 1 < lane_count);
    let has_right = ego_lane.is_some_and(|l| l > 0);
    let mut current = CurrentLane::Free;
    for o in &objects {
        if in_current.get(&o.instance).copied().unwrap_or(0.0) < cfg.lane_share
            || o.distance_m > 40.0
            || o.motion == Motion::Oncoming
        {
            continue;
        }
        if dualpath_world::facts::blocks_lane(o.class, o.motion, signal) {
            current = CurrentLane::Blocked;
            break;
        }
        current = CurrentLane::Occupied;
    }
    let intersection_ahead_m =
        map.intersection_ahead_m.filter(|_| map.intersection_end_m.is_some_and(|d| d > 0.0));
    let command = parse_command(command);
    let route = route_of(command, has_left, has_right, intersection_ahead_m, ego_speed, signal);
    let lanes = Lanes {
        left: turn_side(
            side_state(&in_left, has_left && lanes_m.left_is_same_direction),
            route,
            Route::Left,
            intersection_ahead_m,
        ),
        current,
        right: turn_side(side_state(&in_right, has_right), route, Route::Right, intersection_ahead_m),
        route,
    };
    let critical_objects = select_critical(th, ego_speed, objects.clone());
    let risk = risk_of(cfg, &environment, &lanes, &objects, &critical_objects, reference);
    EngineFacts { environment, lanes, objects, critical_objects, ego_speed, command, reference, risk }
}

/// The three risk dimensions of the paper's complexity labels.
pub fn risk_of(
    cfg: &EngineConfig,
    env: &Environment,
    lanes: &Lanes,
    objects: &[ObjectFact],
    critical: &[CriticalObject],
    reference: MetaAction,
) -> Risk {
    let environment = env.signal != Signal::None
        || env.lighting == Lighting::Night
        || env.weather != Weather::Clear
        || env.visibility != dualpath_scot::Visibility::Good
        || matches!(env.zone, Zone::Construction | Zone::Intersection);
    let dynamic = |o: &ObjectFact| {
        (o.class.is_motor_vehicle() || o.class.is_vulnerable() || o.class == ObjectClass::Animal)
            && (o.motion != Motion::Static || o.class.is_vulnerable())
    };
    let density = objects
        .iter()
        .filter(|o| dynamic(o) && o.distance_m < cfg.facts.near_m && o.motion != Motion::Oncoming)
        .count()
        >= cfg.density_agents;
    let cruising = reference.lateral == Lateral::Straight
        && matches!(reference.longitudinal, Longitudinal::Keep | Longitudinal::Accelerate);
    let on_path = critical.iter().any(|o| o.region == Region::EgoPath);
    let stable_following = critical
        .iter()
        .filter(|o| o.region == Region::EgoPath)
        .all(|o| o.class.is_motor_vehicle() && o.motion == Motion::Leading);
    let conflict = lanes.current == CurrentLane::Blocked
        || lanes.route != Route::Keep
        || critical.iter().any(|o| o.motion == Motion::CutIn || o.motion == Motion::Crossing);
    // Following a leader while cruising is the one on-path case that stays simple.
    let strategic = !cruising || conflict || (on_path && !stable_following);
    Risk { environment, density, strategic }
}
