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
    certainty, motion_class, path_y_at, route_of, select_critical, side_occupancy, signal_fact, turn_reach,
    turn_side, visibility_class, zone_reach, FactThresholds, ObjectFact, CROSSWALK_ZONE_M,
    CURRENT_LANE_RANGE_M, INTERSECTION_ZONE_M, SIDE_CLOSURE_M,
};
use dualpath_world::road::LANE_WIDTH;
use dualpath_world::scene::{Lighting as WorldLighting, NavCommand, Weather as WorldWeather};

use crate::road_frame::{
    ground_contacts, lane_at, lane_offsets, path_in, place, place_on_surface, surface_points, RoadFrame,
};

/// Settings of the filter and of the complexity labeller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EngineConfig {
    /// Discretisation thresholds (shared with the world's ground truth).
    pub facts: FactThresholds,
    /// Density risk: at least this many dynamic agents within `near_m`.
    pub density_agents: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig { facts: FactThresholds::default(), density_agents: 3 }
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

/// Derives the facts of a frame from its perception priors (detections, the
/// instance mask, the depth map when there is one, map, tags, the logged future
/// trajectory), the ego speed and the command.
pub fn engine_facts(
    cfg: &EngineConfig,
    priors: &Priors,
    mask: &[u16],
    depth: Option<&[f32]>,
    ego_speed: f64,
    command: &str,
    reference: MetaAction,
) -> EngineFacts {
    let th = &cfg.facts;
    let cam = &priors.camera;
    let map = &priors.map;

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

    // The signal: the nearest detected light or stop sign (it must be seen to
    // count), at the map's stop line when the map has one, stated by the
    // field's meaning (red and stop_sign only while the logged plan halts).
    let control = priors
        .detections
        .iter()
        .filter_map(|d| {
            let state = match (d.label.as_str(), d.state.as_deref()) {
                ("traffic_light", Some("red")) => Signal::Red,
                ("traffic_light", Some("yellow")) => Signal::Yellow,
                ("traffic_light", _) => Signal::Green,
                ("stop_sign", _) => Signal::StopSign,
                _ => return None,
            };
            Some((d.depth_m, state))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0));
    let halts = reference.longitudinal == Longitudinal::Stop;
    let signal = control.map_or(Signal::None, |(depth, state)| {
        let line = map.stop_line_ahead_m.unwrap_or(depth);
        signal_fact(th, state, line, ego_speed, halts)
    });

    // The road frame of the ego lane and the logged path in it. Without a map
    // lane the ego's own heading line stands in for the road.
    let ego_centre = map
        .ego_lane
        .and_then(|e| map.lanes.iter().find(|l| l.index == e as i32))
        .and_then(|l| RoadFrame::new(&l.centre));
    let frame = ego_centre.unwrap_or_else(|| {
        RoadFrame::new(&[[0.0, 0.0], [1.0, 0.0]]).expect("two distinct points make a frame")
    });
    let ego_offset = frame.ego().offset;
    let path = path_in(&frame, &priors.ego_future);
    let lanes_at = lane_offsets(&frame, map);
    let ego_lane = map.ego_lane.map(|e| e as i32);

    // Objects, placed on the road.
    // With a depth map every mask pixel is a point of the object's surface;
    // without one the mask's ground contact and the median depth place it.
    let surfaces = depth.map(|z| surface_points(mask, z, cam));
    let contacts = ground_contacts(mask, cam.width);
    let cam_half_fov = (cam.width as f64 / 2.0 / cam.fx).atan();
    let mut objects = Vec::new();
    let mut placed = Vec::new();
    let mut works = 0usize;
    for d in &priors.detections {
        let Ok(class) = d.label.parse::<ObjectClass>() else { continue };
        let on_surface = surfaces
            .as_ref()
            .and_then(|m| m.get(&d.instance))
            .and_then(|pts| place_on_surface(cam.width, &frame, d, class, pts));
        let at = on_surface.unwrap_or_else(|| place(cam, &frame, d, class, contacts.get(&d.instance)));
        // The world's facts know nothing behind the ego or outside the camera's
        // field of view (its centre beyond the image edge).
        if at.face_s <= 0.5 || at.bearing.abs() > cam_half_fov + 0.05 {
            continue;
        }
        let half = at.footprint.1 / 2.0 + th.corridor_half_width_m;
        let lane = lane_at(&lanes_at, at.offset);
        let region = if !path.is_empty() && (at.offset - path_y_at(&path, at.centre_s)).abs() < half {
            Region::EgoPath
        } else {
            match (lane, ego_lane) {
                (Some(l), Some(e)) if l >= 0 && l == e + 1 => Region::LeftLane,
                (Some(l), Some(e)) if l >= 0 && l + 1 == e => Region::RightLane,
                // The oncoming lane counts as the left lane when it is adjacent.
                (Some(-1), Some(e)) if lanes_at.iter().all(|(i, _, _)| *i <= e) => Region::LeftLane,
                _ => Region::Periphery,
            }
        };
        let motion = match d.track {
            Some(t) => {
                motion_class(th, t.speed_mps, t.heading_rad, t.lateral_speed_mps, at.offset - ego_offset)
            }
            None => Motion::Static,
        };
        let certainty = certainty(th, d.visible_fraction, at.face_s, visibility, night);
        if matches!(class, ObjectClass::Cone | ObjectClass::Barrier) && at.face_s < th.control_range_m {
            works += 1;
        }
        tracing::debug!(
            instance = d.instance,
            %class,
            face_s = at.face_s,
            centre_s = at.centre_s,
            offset = at.offset,
            path_offset = path_y_at(&path, at.centre_s),
            lane = ?lane,
            %region,
            "placed"
        );
        objects.push(ObjectFact {
            instance: d.instance,
            class,
            region,
            distance_m: at.face_s,
            motion,
            certainty,
        });
        placed.push((at, lane));
    }

    let zone = if works > 0 {
        Zone::Construction
    } else if map.intersection_ahead_m.is_some_and(|d| d < zone_reach(th, INTERSECTION_ZONE_M, ego_speed))
        && map.intersection_end_m.is_some_and(|d| d > 0.0)
    {
        Zone::Intersection
    } else if map
        .crosswalk_ahead_m
        .is_some_and(|d| d < zone_reach(th, CROSSWALK_ZONE_M, ego_speed) && d > -3.0)
    {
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

    // Lane availability from what is seen in each lane, by the world's bounds.
    let side_state = |target: Option<i32>| -> SideLane {
        let Some(target) = target.filter(|t| *t >= 0 && lanes_at.iter().any(|(i, _, _)| i == t)) else {
            return SideLane::None;
        };
        let mut state = SideLane::Available;
        for (o, (at, lane)) in objects.iter().zip(&placed) {
            if *lane != Some(target) || o.motion == Motion::Oncoming {
                continue;
            }
            if matches!(o.class, ObjectClass::Cone | ObjectClass::Barrier) {
                if at.face_s < SIDE_CLOSURE_M {
                    return SideLane::Blocked;
                }
                continue;
            }
            match side_occupancy(at.centre_s, at.footprint.0 / 2.0) {
                SideLane::Blocked => return SideLane::Blocked,
                SideLane::Conditional => state = SideLane::Conditional,
                _ => {}
            }
        }
        state
    };
    let mut current = CurrentLane::Free;
    for (o, (at, _)) in objects.iter().zip(&placed) {
        let inside = (at.offset).abs() <= LANE_WIDTH / 2.0 + at.footprint.1 / 2.0 - 0.3;
        if !inside || !(0.0..=CURRENT_LANE_RANGE_M).contains(&at.face_s) {
            continue;
        }
        if dualpath_world::facts::blocks_lane(o.class, o.motion, signal) {
            current = CurrentLane::Blocked;
            break;
        }
        current = CurrentLane::Occupied;
    }
    let lane_count = map.lanes.iter().filter(|l| l.index >= 0).count();
    let has_left = map.ego_lane.is_some_and(|l| l + 1 < lane_count);
    let has_right = map.ego_lane.is_some_and(|l| l > 0);
    let intersection_ahead_m =
        map.intersection_ahead_m.filter(|_| map.intersection_end_m.is_some_and(|d| d > 0.0));
    let command = parse_command(command);
    let route = route_of(
        command,
        has_left,
        has_right,
        intersection_ahead_m,
        turn_reach(&path),
        reference.lateral,
        signal,
    );
    let lanes = Lanes {
        left: turn_side(side_state(ego_lane.map(|e| e + 1)), route, Route::Left, intersection_ahead_m),
        current,
        right: turn_side(side_state(ego_lane.map(|e| e - 1)), route, Route::Right, intersection_ahead_m),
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
