//! The world state of one scene and its procedural generation from a seed.
//!
//! A scene is fully determined by `(seed, preset)`: [`generate`] draws the road,
//! the conditions, the traffic control and every agent with a ChaCha8 generator,
//! so the same seed gives the same scene on every machine.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dualpath_scot::ObjectClass;

use crate::road::{Intersection, Road, LANE_WIDTH, SIDEWALK_WIDTH};

/// Weather as rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weather {
    /// No precipitation, no fog.
    Clear,
    /// Rain streaks, darker light, wet (darker) road.
    Rain,
    /// Snow flakes, whitened ground.
    Snow,
    /// Fog fading colour with depth.
    Fog,
}

/// Time of day as rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Lighting {
    /// Full daylight.
    Day,
    /// Low warm light.
    Dusk,
    /// Dark: headlights, tail lights and lamps only.
    Night,
}

/// Weather, light and the visibility range they give.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Conditions {
    /// Weather.
    pub weather: Weather,
    /// Time of day.
    pub lighting: Lighting,
    /// Meteorological visibility in metres: the depth at which fog has faded a
    /// surface to 1/e of its contrast (`f64::INFINITY` is written as 1e9).
    pub visibility_m: f64,
}

/// State of a traffic light.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LightState {
    /// Go.
    Green,
    /// Stop if it can be done comfortably.
    Yellow,
    /// Stop.
    Red,
}

/// The control governing the ego lane at the stop line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum TrafficControl {
    /// A traffic light; `changes_at` (seconds from the scene start) is when it
    /// moves to the next state (green -> yellow -> red, red -> green), yellow lasting 3 s.
    Light {
        /// State at the scene start.
        state: LightState,
        /// When the state first changes, seconds from the scene start.
        changes_at: f64,
    },
    /// A stop sign: stop at the line, then go.
    StopSign,
}

impl TrafficControl {
    /// The light state at time `t` (None for a stop sign).
    pub fn light_at(&self, t: f64) -> Option<LightState> {
        match *self {
            TrafficControl::StopSign => None,
            TrafficControl::Light { state, changes_at } => {
                if t < changes_at {
                    return Some(state);
                }
                Some(match state {
                    LightState::Green if t < changes_at + 3.0 => LightState::Yellow,
                    LightState::Green => LightState::Red,
                    LightState::Yellow => LightState::Red,
                    LightState::Red => LightState::Green,
                })
            }
        }
    }
}

/// What an agent does over the scene.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Behaviour {
    /// Never moves (cones, barriers, debris, parked vehicles, standing pedestrians).
    Static,
    /// Drives along its lane with IDM at `desired_speed`; brakes at `brake_decel`
    /// from `brake_at` seconds on when given.
    Lane {
        /// IDM desired speed, m/s.
        desired_speed: f64,
        /// Start of a hard braking event, seconds from the scene start.
        brake_at: Option<f64>,
    },
    /// Drives against the ego direction in the oncoming lane at constant speed.
    Oncoming,
    /// Crosses the road laterally (positive `lateral_speed` moves left) from `start_at` on.
    Crossing {
        /// When it starts crossing, seconds from the scene start.
        start_at: f64,
        /// Lateral speed, m/s (left positive).
        lateral_speed: f64,
    },
    /// Changes from its lane into `target_y` over 2.5 s, starting at `start_at`.
    CutIn {
        /// When the lane change starts, seconds from the scene start.
        start_at: f64,
        /// Lateral position it moves to.
        target_y: f64,
        /// Longitudinal speed, m/s.
        desired_speed: f64,
    },
    /// Walks along the sidewalk at constant speed (signed along `s`).
    Walking,
}

/// One object of the world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Agent {
    /// Identifier, unique within the scene, >= 1; the instance id in the masks.
    pub id: u16,
    /// Class, in the S-CoT vocabulary.
    pub class: ObjectClass,
    /// Arc length of the box centre along the road, m.
    pub s: f64,
    /// Lateral position of the box centre, m (left positive).
    pub y: f64,
    /// Heading relative to the road direction at `s`, radians (pi = oncoming).
    pub heading: f64,
    /// Speed along the heading, m/s.
    pub speed: f64,
    /// Lateral velocity in road coordinates, m/s (crossing, cutting in).
    pub lateral_speed: f64,
    /// Box length (along the heading), m.
    pub length: f64,
    /// Box width, m.
    pub width: f64,
    /// Box height, m.
    pub height: f64,
    /// Body colour, linear RGB in [0, 1].
    pub colour: [f32; 3],
    /// Behaviour.
    pub behaviour: Behaviour,
}

impl Agent {
    /// Whether the class moves by itself.
    pub fn is_dynamic_class(&self) -> bool {
        !matches!(self.class, ObjectClass::Cone | ObjectClass::Barrier | ObjectClass::Obstacle)
    }
}

/// The ego vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ego {
    /// Arc length along the road, m.
    pub s: f64,
    /// Lateral position, m.
    pub y: f64,
    /// Heading relative to the road, radians.
    pub heading: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Longitudinal acceleration, m/s^2.
    pub accel: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate: f64,
}

/// Ego length and width, m (a mid-size car).
pub const EGO_LENGTH: f64 = 4.6;
/// Ego width, m.
pub const EGO_WIDTH: f64 = 1.9;

/// The navigation command, as NAVSIM's driving command.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NavCommand {
    /// Follow the road.
    Straight,
    /// Turn or move left.
    Left,
    /// Turn or move right.
    Right,
    /// No command.
    Unknown,
}

impl NavCommand {
    /// The spelling of `scenes.jsonl`.
    pub fn as_str(self) -> &'static str {
        match self {
            NavCommand::Straight => "straight",
            NavCommand::Left => "left",
            NavCommand::Right => "right",
            NavCommand::Unknown => "unknown",
        }
    }
}

/// A closed stretch of one lane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Construction {
    /// The closed same-direction lane.
    pub lane: usize,
    /// Start of the closure along `s`.
    pub start_s: f64,
    /// End of the closure along `s`.
    pub end_s: f64,
}

/// The six long-tail subsets of the paper, plus the unbiased mix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The everyday distribution (most scenes simple).
    Mixed,
    /// Night driving.
    Night,
    /// Rain, snow or fog with reduced or poor visibility.
    LowVisibility,
    /// A lane closed by cones and barriers.
    Construction,
    /// Signalised or stop-controlled intersections with crossing traffic and turns.
    Intersection,
    /// Dense urban traffic: many nearby vehicles and pedestrians, cut-ins.
    DenseUrban,
    /// Traffic-sign reasoning: stop signs and lights that govern the ego lane.
    TrafficSign,
}

impl Preset {
    /// Every preset, in documentation order.
    pub const ALL: [Preset; 7] = [
        Preset::Mixed,
        Preset::Night,
        Preset::LowVisibility,
        Preset::Construction,
        Preset::Intersection,
        Preset::DenseUrban,
        Preset::TrafficSign,
    ];

    /// The command-line spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Preset::Mixed => "mixed",
            Preset::Night => "night",
            Preset::LowVisibility => "low_visibility",
            Preset::Construction => "construction",
            Preset::Intersection => "intersection",
            Preset::DenseUrban => "dense_urban",
            Preset::TrafficSign => "traffic_sign",
        }
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Preset::ALL.into_iter().find(|p| p.as_str() == s).ok_or_else(|| {
            let names: Vec<_> = Preset::ALL.iter().map(|p| p.as_str()).collect();
            format!("unknown preset `{s}`; expected one of: {}", names.join(", "))
        })
    }
}

/// The full state of one scene at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// The seed it was generated from.
    pub seed: u64,
    /// The preset it was drawn from.
    pub preset: Preset,
    /// Seconds since the scene start.
    pub time: f64,
    /// Road geometry.
    pub road: Road,
    /// Weather and light.
    pub conditions: Conditions,
    /// Control of the ego lane at the intersection's stop line (or a lone stop line).
    pub control: Option<TrafficControl>,
    /// `s` of the stop line the control applies to.
    pub stop_line_s: Option<f64>,
    /// A lane closure, if any (its cones and barriers are agents).
    pub construction: Option<Construction>,
    /// The navigation command.
    pub command: NavCommand,
    /// The ego.
    pub ego: Ego,
    /// Every other object.
    pub agents: Vec<Agent>,
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, items: &[(T, f64)]) -> T {
    let total: f64 = items.iter().map(|(_, w)| w).sum();
    let mut x = rng.random::<f64>() * total;
    for &(item, w) in items {
        if x < w {
            return item;
        }
        x -= w;
    }
    items[items.len() - 1].0
}

/// Box size (length, width, height) of a class, m, before random jitter.
pub fn class_size(class: ObjectClass) -> (f64, f64, f64) {
    match class {
        ObjectClass::Vehicle => (4.5, 1.85, 1.5),
        ObjectClass::Truck => (8.0, 2.5, 3.2),
        ObjectClass::Bus => (12.0, 2.55, 3.1),
        ObjectClass::Motorcycle => (2.1, 0.8, 1.4),
        ObjectClass::Cyclist => (1.8, 0.6, 1.7),
        ObjectClass::Pedestrian => (0.5, 0.6, 1.75),
        ObjectClass::Animal => (1.4, 0.5, 1.1),
        ObjectClass::Obstacle => (1.0, 1.2, 0.7),
        ObjectClass::Cone => (0.4, 0.4, 0.75),
        ObjectClass::Barrier => (0.4, 2.0, 1.0),
    }
}

fn class_colour(rng: &mut ChaCha8Rng, class: ObjectClass) -> [f32; 3] {
    const CAR: [[f32; 3]; 8] = [
        [0.75, 0.75, 0.78],
        [0.12, 0.12, 0.14],
        [0.62, 0.08, 0.08],
        [0.10, 0.22, 0.55],
        [0.9, 0.9, 0.9],
        [0.35, 0.38, 0.40],
        [0.15, 0.35, 0.18],
        [0.85, 0.65, 0.1],
    ];
    match class {
        ObjectClass::Vehicle | ObjectClass::Motorcycle => CAR[rng.random_range(0..CAR.len())],
        ObjectClass::Truck => [[0.85, 0.85, 0.82], [0.2, 0.3, 0.6], [0.6, 0.2, 0.1]][rng.random_range(0..3)],
        ObjectClass::Bus => [[0.95, 0.75, 0.1], [0.8, 0.15, 0.12], [0.2, 0.45, 0.7]][rng.random_range(0..3)],
        ObjectClass::Cyclist => [0.1, 0.6, 0.3],
        ObjectClass::Pedestrian => {
            [[0.2, 0.25, 0.6], [0.6, 0.1, 0.3], [0.9, 0.85, 0.2], [0.3, 0.3, 0.3]][rng.random_range(0..4)]
        }
        ObjectClass::Animal => [0.45, 0.3, 0.15],
        ObjectClass::Obstacle => [0.45, 0.35, 0.25],
        ObjectClass::Cone => [1.0, 0.45, 0.0],
        ObjectClass::Barrier => [0.9, 0.1, 0.1],
    }
}

/// Draws agents into a scene with a running id.
struct Builder<'a> {
    rng: &'a mut ChaCha8Rng,
    agents: Vec<Agent>,
}

impl Builder<'_> {
    #[allow(clippy::too_many_arguments)]
    fn add(&mut self, class: ObjectClass, s: f64, y: f64, heading: f64, speed: f64, behaviour: Behaviour) {
        let (l, w, h) = class_size(class);
        let jitter = 1.0 + (self.rng.random::<f64>() - 0.5) * 0.16;
        let colour = class_colour(self.rng, class);
        let id = self.agents.len() as u16 + 1;
        self.agents.push(Agent {
            id,
            class,
            s,
            y,
            heading,
            speed,
            lateral_speed: 0.0,
            length: l * jitter,
            width: w * jitter.min(1.05),
            height: h * jitter,
            colour,
            behaviour,
        });
    }

    /// Whether a box at (s, y) with half length `hl` would overlap an existing agent.
    fn free(&self, s: f64, y: f64, hl: f64) -> bool {
        self.agents.iter().all(|a| (a.s - s).abs() > hl + a.length / 2.0 + 1.5 || (a.y - y).abs() > 1.8)
    }
}

/// Generates the scene of `seed` under `preset`, at time 0.
pub fn generate(seed: u64, preset: Preset) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_d0a1_9a7b_0001);
    let rng = &mut rng;
    // The everyday mix is drawn as driving logs are: mostly clear daytime cruising
    // or following on open road. The long-tail presets keep the wider draws for
    // what they do not force, so their scenes stay hard.
    let everyday = preset == Preset::Mixed;

    // Conditions.
    let lighting = match preset {
        Preset::Night => Lighting::Night,
        Preset::Mixed => pick(rng, &[(Lighting::Day, 0.84), (Lighting::Dusk, 0.1), (Lighting::Night, 0.06)]),
        _ => pick(rng, &[(Lighting::Day, 0.7), (Lighting::Dusk, 0.15), (Lighting::Night, 0.15)]),
    };
    let weather = match preset {
        Preset::LowVisibility => {
            pick(rng, &[(Weather::Rain, 0.35), (Weather::Snow, 0.3), (Weather::Fog, 0.35)])
        }
        Preset::Mixed => pick(
            rng,
            &[(Weather::Clear, 0.9), (Weather::Rain, 0.06), (Weather::Snow, 0.02), (Weather::Fog, 0.02)],
        ),
        _ => pick(
            rng,
            &[(Weather::Clear, 0.78), (Weather::Rain, 0.1), (Weather::Snow, 0.05), (Weather::Fog, 0.07)],
        ),
    };
    let visibility_m = match weather {
        Weather::Clear => 1e9,
        Weather::Rain => rng.random_range(90.0..250.0),
        Weather::Snow => rng.random_range(60.0..180.0),
        Weather::Fog => rng.random_range(18.0..70.0),
    };
    let conditions = Conditions { weather, lighting, visibility_m };

    // Road.
    let lanes = match preset {
        Preset::DenseUrban => rng.random_range(2..=4),
        Preset::Construction => rng.random_range(2..=3),
        _ => pick(rng, &[(1usize, 0.25), (2, 0.35), (3, 0.25), (4, 0.15)]),
    };
    let ego_start_lane = rng.random_range(0..lanes);
    let oncoming_lane = rng.random::<f64>() < if lanes <= 2 { 0.7 } else { 0.35 };
    let wants_intersection = match preset {
        Preset::Intersection | Preset::TrafficSign => true,
        Preset::Construction => false,
        Preset::Mixed => rng.random::<f64>() < 0.12,
        _ => rng.random::<f64>() < 0.22,
    };
    let intersection = wants_intersection
        .then(|| Intersection { stop_line_s: rng.random_range(14.0..60.0), width: 2.0 * LANE_WIDTH });
    let curvature = if intersection.is_none() && rng.random::<f64>() < 0.35 {
        let k = rng.random_range(0.003..0.011);
        if rng.random::<bool>() {
            k
        } else {
            -k
        }
    } else {
        0.0
    };
    let crosswalk_s = match intersection {
        Some(i) => (rng.random::<f64>() < 0.7).then_some(i.stop_line_s + 1.0),
        None => (curvature == 0.0 && rng.random::<f64>() < if everyday { 0.06 } else { 0.12 })
            .then(|| rng.random_range(20.0..60.0)),
    };
    let speed_limit =
        if preset == Preset::DenseUrban { 11.1 } else { pick(rng, &[(11.1, 0.4), (13.9, 0.4), (19.4, 0.2)]) };
    let mut road =
        Road { lanes, ego_start_lane, oncoming_lane, curvature, intersection, crosswalk_s, speed_limit };

    // Traffic control.
    let (control, stop_line_s) = match intersection {
        Some(i) => {
            let stop_sign_share = if preset == Preset::TrafficSign { 0.5 } else { 0.3 };
            let control = if rng.random::<f64>() < stop_sign_share {
                TrafficControl::StopSign
            } else {
                let state = pick(
                    rng,
                    &[(LightState::Green, 0.45), (LightState::Yellow, 0.15), (LightState::Red, 0.4)],
                );
                TrafficControl::Light { state, changes_at: rng.random_range(0.5..8.0) }
            };
            (Some(control), Some(i.stop_line_s))
        }
        None if preset == Preset::TrafficSign => {
            // A lone stop sign guards a pedestrian crossing just past its stop
            // line: the crossing is the zone the ego brakes for (scot.md 2a has
            // no other fact a braking approach to it could be stated with).
            let line = rng.random_range(15.0..50.0);
            road.crosswalk_s = Some(line + 1.0);
            (Some(TrafficControl::StopSign), Some(line))
        }
        None => (None, None),
    };

    // Command: turns are only asked for at intersections; lane changes elsewhere.
    let command = if intersection.is_some() {
        pick(
            rng,
            &[
                (NavCommand::Straight, 0.45),
                (NavCommand::Left, 0.25),
                (NavCommand::Right, 0.25),
                (NavCommand::Unknown, 0.05),
            ],
        )
    } else if lanes > 1 && everyday {
        pick(
            rng,
            &[
                (NavCommand::Straight, 0.9),
                (NavCommand::Left, 0.04),
                (NavCommand::Right, 0.04),
                (NavCommand::Unknown, 0.02),
            ],
        )
    } else if lanes > 1 {
        pick(
            rng,
            &[
                (NavCommand::Straight, 0.78),
                (NavCommand::Left, 0.08),
                (NavCommand::Right, 0.08),
                (NavCommand::Unknown, 0.06),
            ],
        )
    } else {
        let unknown = if everyday { 0.04 } else { 0.08 };
        pick(rng, &[(NavCommand::Straight, 1.0 - unknown), (NavCommand::Unknown, unknown)])
    };

    // The ego starts at or below the speed the expert would choose here (the
    // limit, capped by 3 s of sight as `sim::desired_speed` does), so its first
    // plan never brakes for a reason the facts cannot state.
    let cruise = speed_limit.min((visibility_m / 3.0).max(5.0));
    let ego_speed = (cruise * rng.random_range(0.35..1.0)).max(0.0);
    let ego_speed = if rng.random::<f64>() < 0.06 { 0.0 } else { ego_speed };
    let ego = Ego {
        s: 0.0,
        y: 0.0,
        heading: 0.0,
        speed: ego_speed,
        accel: rng.random_range(-0.6..0.6),
        yaw_rate: curvature * ego_speed,
    };

    let mut b = Builder { rng, agents: Vec::new() };

    // Construction: a lane closure marked by cones, a barrier at its start.
    let roadworks_p = if everyday { 0.03 } else { 0.08 };
    let construction = if preset == Preset::Construction || (lanes > 1 && b.rng.random::<f64>() < roadworks_p)
    {
        let lane = if lanes > 1 && b.rng.random::<f64>() < 0.5 {
            ego_start_lane
        } else {
            b.rng.random_range(0..lanes)
        };
        let start_s = b.rng.random_range(12.0..45.0);
        let end_s = start_s + b.rng.random_range(25.0..50.0);
        let yc = road.lane_centre(lane);
        b.add(ObjectClass::Barrier, start_s, yc, 0.0, 0.0, Behaviour::Static);
        let mut s = start_s + 4.0;
        while s < end_s {
            b.add(ObjectClass::Cone, s, yc + LANE_WIDTH * 0.35, 0.0, 0.0, Behaviour::Static);
            b.add(ObjectClass::Cone, s, yc - LANE_WIDTH * 0.35, 0.0, 0.0, Behaviour::Static);
            s += 6.0;
        }
        Some(Construction { lane, start_s, end_s })
    } else {
        None
    };

    // Traffic in the same-direction lanes, ahead and behind.
    let density = match preset {
        Preset::DenseUrban => 2.4,
        Preset::Intersection => 1.0,
        _ => pick(b.rng, &[(0.0, 0.3), (0.5, 0.35), (1.0, 0.25), (2.0, 0.1)]),
    };
    for lane in 0..lanes {
        let count = (density * b.rng.random_range(0.0f64..2.0)).round() as usize;
        for _ in 0..count {
            let s = b.rng.random_range(-25.0..90.0);
            let yc = road.lane_centre(lane) + b.rng.random_range(-0.3..0.3);
            // Keep the ego's own box free, and nothing right behind it in its lane.
            // Everyday leaders keep at least a 1.5 s gap, as settled following does.
            let clear_ahead = if everyday { (1.5 * ego_speed).max(7.0) } else { 7.0 };
            if lane == ego_start_lane && s < clear_ahead {
                continue;
            }
            if let Some(c) = construction {
                if c.lane == lane && s > c.start_s - 6.0 && s < c.end_s + 4.0 {
                    continue;
                }
            }
            if !b.free(s, yc, 6.0) {
                continue;
            }
            let class = pick(
                b.rng,
                &[
                    (ObjectClass::Vehicle, 0.72),
                    (ObjectClass::Truck, 0.1),
                    (ObjectClass::Bus, 0.06),
                    (ObjectClass::Motorcycle, 0.07),
                    (ObjectClass::Cyclist, 0.05),
                ],
            );
            // Everyday traffic flows near the limit, so a slow leader to overtake is rare.
            let desired = speed_limit * b.rng.random_range(if everyday { 0.85 } else { 0.5 }..1.05);
            let stopped = stop_line_s.is_some_and(|l| s > l - 30.0 && s < l) && b.rng.random::<f64>() < 0.4;
            let speed = if stopped {
                0.0
            } else {
                desired * b.rng.random_range(if everyday { 0.85 } else { 0.7 }..1.0)
            };
            let brake_at = (b.rng.random::<f64>() < if everyday { 0.02 } else { 0.12 })
                .then(|| b.rng.random_range(0.0..2.5));
            b.add(
                class,
                s,
                yc,
                0.0,
                speed,
                Behaviour::Lane { desired_speed: if stopped { 0.0 } else { desired }, brake_at },
            );
        }
    }

    // A cut-in from an adjacent lane into the ego lane.
    let cut_in_p = match preset {
        Preset::DenseUrban => 0.45,
        Preset::Mixed => 0.03,
        _ => 0.08,
    };
    if lanes > 1 && b.rng.random::<f64>() < cut_in_p {
        let side: i64 = if ego_start_lane == 0 {
            1
        } else if ego_start_lane == lanes - 1 {
            -1
        } else if b.rng.random::<bool>() {
            1
        } else {
            -1
        };
        let lane = (ego_start_lane as i64 + side) as usize;
        let s = b.rng.random_range(8.0..30.0);
        let y = road.lane_centre(lane);
        if b.free(s, y, 4.0) {
            let v = ego_speed * b.rng.random_range(0.6..1.0);
            let start_at = b.rng.random_range(0.0..1.5);
            b.add(
                ObjectClass::Vehicle,
                s,
                y,
                0.0,
                v,
                Behaviour::CutIn { start_at, target_y: 0.0, desired_speed: v },
            );
        }
    }

    // Oncoming traffic.
    if oncoming_lane {
        let count = b.rng.random_range(0..3);
        for _ in 0..count {
            let s = b.rng.random_range(10.0..100.0);
            let y = road.oncoming_centre();
            if b.free(s, y, 5.0) {
                let class = pick(
                    b.rng,
                    &[(ObjectClass::Vehicle, 0.8), (ObjectClass::Truck, 0.1), (ObjectClass::Bus, 0.1)],
                );
                let v = speed_limit * b.rng.random_range(0.6..1.0);
                b.add(class, s, y, std::f64::consts::PI, v, Behaviour::Oncoming);
            }
        }
    }

    // Crossing traffic on the cross road (perpendicular, with the light against them when ego has green).
    if let Some(i) = intersection {
        let cross_green = matches!(control, Some(TrafficControl::Light { state: LightState::Red, .. }))
            || control == Some(TrafficControl::StopSign);
        if cross_green || b.rng.random::<f64>() < 0.2 {
            let count = b.rng.random_range(1..=2);
            for k in 0..count {
                let from_right = (k % 2 == 0) ^ b.rng.random::<bool>();
                let s = i.near_edge_s() + if from_right { LANE_WIDTH * 0.5 } else { LANE_WIDTH * 1.5 };
                let y = if from_right {
                    road.right_edge() - b.rng.random_range(4.0..25.0)
                } else {
                    road.left_edge() + b.rng.random_range(4.0..25.0)
                };
                let v = b.rng.random_range(5.0..11.0);
                let lat = if from_right { v } else { -v };
                let heading =
                    if from_right { std::f64::consts::FRAC_PI_2 } else { -std::f64::consts::FRAC_PI_2 };
                b.add(
                    ObjectClass::Vehicle,
                    s,
                    y,
                    heading,
                    0.0,
                    Behaviour::Crossing { start_at: 0.0, lateral_speed: lat },
                );
            }
        }
    }

    // Pedestrians: on sidewalks, and crossing at the crosswalk or mid-block.
    let ped_count = match preset {
        Preset::DenseUrban => b.rng.random_range(3..8),
        _ => pick(b.rng, &[(0usize, 0.45), (1, 0.25), (2, 0.2), (4, 0.1)]),
    };
    for _ in 0..ped_count {
        let s = b.rng.random_range(6.0..70.0);
        let right = b.rng.random::<bool>();
        let y = if right {
            road.right_edge() - SIDEWALK_WIDTH * 0.5
        } else {
            road.left_edge() + SIDEWALK_WIDTH * 0.5
        };
        let walking = b.rng.random::<f64>() < 0.6;
        let v: f64 = if walking {
            b.rng.random_range(0.8..1.6) * if b.rng.random::<bool>() { 1.0 } else { -1.0 }
        } else {
            0.0
        };
        b.add(
            ObjectClass::Pedestrian,
            s,
            y,
            if v < 0.0 { std::f64::consts::PI } else { 0.0 },
            v.abs(),
            if walking { Behaviour::Walking } else { Behaviour::Static },
        );
    }
    let crossing_p = match (preset, crosswalk_s) {
        (Preset::DenseUrban, _) => 0.6,
        (_, Some(_)) => 0.5,
        (Preset::Mixed, None) => 0.04,
        _ => 0.1,
    };
    if b.rng.random::<f64>() < crossing_p {
        let s = crosswalk_s.unwrap_or_else(|| b.rng.random_range(12.0..45.0));
        let from_right = b.rng.random::<bool>();
        let class = pick(
            b.rng,
            &[(ObjectClass::Pedestrian, 0.8), (ObjectClass::Cyclist, 0.15), (ObjectClass::Animal, 0.05)],
        );
        let y0 = if from_right { road.right_edge() - 1.0 } else { road.left_edge() + 1.0 };
        // Some are already on the carriageway.
        let y = y0
            + if from_right { 1.0 } else { -1.0 }
                * b.rng.random_range(0.0..(road.left_edge() - road.right_edge()) * 0.6);
        let v = match class {
            ObjectClass::Cyclist => 3.5,
            _ => b.rng.random_range(1.0..1.6),
        };
        let heading = if from_right { std::f64::consts::FRAC_PI_2 } else { -std::f64::consts::FRAC_PI_2 };
        let start_at = b.rng.random_range(0.0..2.0);
        b.add(
            class,
            s,
            y,
            heading,
            0.0,
            Behaviour::Crossing { start_at, lateral_speed: if from_right { v } else { -v } },
        );
    }

    // Debris or an animal on the road, rarely; a stalled vehicle more often in low visibility.
    let obstacle_p = match preset {
        Preset::LowVisibility => 0.2,
        Preset::Mixed => 0.025,
        _ => 0.06,
    };
    if b.rng.random::<f64>() < obstacle_p {
        let lane = b.rng.random_range(0..lanes);
        let s = b.rng.random_range(15.0..60.0);
        let y = road.lane_centre(lane);
        if b.free(s, y, 2.0) {
            let class = pick(
                b.rng,
                &[(ObjectClass::Obstacle, 0.5), (ObjectClass::Vehicle, 0.3), (ObjectClass::Animal, 0.2)],
            );
            b.add(class, s, y, 0.0, 0.0, Behaviour::Static);
        }
    }
    // Parked cars along the right kerb in towns.
    if speed_limit < 12.0 && b.rng.random::<f64>() < 0.3 {
        for _ in 0..b.rng.random_range(1..4) {
            let s = b.rng.random_range(8.0..70.0);
            let y = road.right_edge() - 1.1;
            if b.free(s, y, 3.0) {
                b.add(ObjectClass::Vehicle, s, y, 0.0, 0.0, Behaviour::Static);
            }
        }
    }

    let agents = b.agents;
    Scene {
        seed,
        preset,
        time: 0.0,
        road,
        conditions,
        control,
        stop_line_s,
        construction,
        command,
        ego,
        agents,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_scene_other_seed_other_scene() {
        let a = generate(7, Preset::Mixed);
        assert_eq!(a, generate(7, Preset::Mixed));
        assert_ne!(a, generate(8, Preset::Mixed));
    }

    #[test]
    fn presets_shape_their_scenes() {
        for seed in 0..30 {
            assert_eq!(generate(seed, Preset::Night).conditions.lighting, Lighting::Night);
            assert_ne!(generate(seed, Preset::LowVisibility).conditions.weather, Weather::Clear);
            assert!(generate(seed, Preset::Construction).construction.is_some());
            assert!(generate(seed, Preset::Intersection).road.intersection.is_some());
            assert!(generate(seed, Preset::TrafficSign).control.is_some());
        }
        let dense: usize = (0..30).map(|s| generate(s, Preset::DenseUrban).agents.len()).sum();
        let mixed: usize = (0..30).map(|s| generate(s, Preset::Mixed).agents.len()).sum();
        assert!(dense > mixed, "dense {dense} vs mixed {mixed}");
    }

    #[test]
    fn mixed_is_mostly_clear_daytime_open_road() {
        // Dense urban forces none of these, so it shows the wider long-tail draws.
        let share = |preset: Preset, hit: &dyn Fn(&Scene) -> bool| {
            (0..600).filter(|&s| hit(&generate(s, preset))).count() as f64 / 600.0
        };
        let night = |s: &Scene| s.conditions.lighting == Lighting::Night;
        let not_clear = |s: &Scene| s.conditions.weather != Weather::Clear;
        let junction = |s: &Scene| s.road.intersection.is_some();
        for (name, hit) in
            [("night", &night as &dyn Fn(&Scene) -> bool), ("weather", &not_clear), ("junction", &junction)]
        {
            let (mixed, wide) = (share(Preset::Mixed, hit), share(Preset::DenseUrban, hit));
            assert!(mixed < 0.2 && mixed < 0.75 * wide, "{name}: mixed {mixed} vs long-tail {wide}");
        }
    }

    #[test]
    fn agent_ids_are_unique_and_start_at_one() {
        let s = generate(3, Preset::DenseUrban);
        for (i, a) in s.agents.iter().enumerate() {
            assert_eq!(a.id as usize, i + 1);
        }
    }

    #[test]
    fn light_cycle() {
        let c = TrafficControl::Light { state: LightState::Green, changes_at: 1.0 };
        assert_eq!(c.light_at(0.5), Some(LightState::Green));
        assert_eq!(c.light_at(2.0), Some(LightState::Yellow));
        assert_eq!(c.light_at(4.5), Some(LightState::Red));
    }
}
