//! Scene dynamics and the expert driver: IDM longitudinal control, MOBIL lane
//! changes, stops for red (and late-enough yellow) lights, stop signs and
//! pedestrians crossing the ego path, turns at intersections on command.
//!
//! [`rollout`] plays a scene 4 s forward at 0.1 s steps and samples the ego
//! every 0.5 s; [`reference_action`] turns the sampled trajectory into the
//! reference meta-action by the thresholds of [`ActionThresholds`].

use serde::{Deserialize, Serialize};

use dualpath_scot::{Lateral, Longitudinal, MetaAction, ObjectClass};

use crate::road::LANE_WIDTH;
use crate::scene::{Agent, Behaviour, LightState, NavCommand, Scene, TrafficControl, EGO_LENGTH, EGO_WIDTH};

/// Integration step, s.
pub const DT: f64 = 0.1;
/// Planning horizon, s.
pub const HORIZON: f64 = 4.0;
/// Trajectory sampling interval, s.
pub const SAMPLE_DT: f64 = 0.5;

/// IDM parameters (Treiber et al. 2000), urban values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Idm {
    /// Safe time headway T, s.
    pub time_headway: f64,
    /// Minimum gap s0, m.
    pub min_gap: f64,
    /// Maximum acceleration a, m/s^2.
    pub max_accel: f64,
    /// Comfortable deceleration b, m/s^2.
    pub comfort_decel: f64,
    /// Acceleration exponent delta.
    pub delta: f64,
}

impl Default for Idm {
    fn default() -> Self {
        Idm { time_headway: 1.5, min_gap: 2.0, max_accel: 1.5, comfort_decel: 2.0, delta: 4.0 }
    }
}

impl Idm {
    /// IDM acceleration at speed `v` towards `desired`, with an optional leader
    /// `(gap_m, leader_speed)`. Clamped to [-9, max_accel] (tyre limit).
    pub fn accel(&self, v: f64, desired: f64, leader: Option<(f64, f64)>) -> f64 {
        let free = if desired <= 0.01 {
            -self.comfort_decel * 2.0 * v.signum()
        } else {
            1.0 - (v / desired).powf(self.delta)
        };
        let free = if desired <= 0.01 { free / self.max_accel } else { free };
        let interaction = match leader {
            None => 0.0,
            Some((gap, vl)) => {
                let s_star = self.min_gap
                    + (v * self.time_headway
                        + v * (v - vl) / (2.0 * (self.max_accel * self.comfort_decel).sqrt()))
                    .max(0.0);
                (s_star / gap.max(0.1)).powi(2)
            }
        };
        (self.max_accel * (free - interaction)).clamp(-9.0, self.max_accel)
    }
}

/// MOBIL lane-change parameters (Kesting et al. 2007).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mobil {
    /// Politeness p.
    pub politeness: f64,
    /// Switching threshold, m/s^2.
    pub threshold: f64,
    /// Most braking imposed on the new follower, m/s^2 (safety criterion).
    pub safe_decel: f64,
    /// Incentive added towards the side the route needs, m/s^2.
    pub route_bias: f64,
    /// Duration of a lane change, s.
    pub duration: f64,
}

impl Default for Mobil {
    fn default() -> Self {
        Mobil { politeness: 0.3, threshold: 0.2, safe_decel: 4.0, route_bias: 1.0, duration: 3.0 }
    }
}

/// The expert driver's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct ExpertConfig {
    /// Longitudinal model.
    pub idm: Idm,
    /// Lane-change model.
    pub mobil: Mobil,
}

/// Turning radii and speed at intersections.
const TURN_RADIUS_LEFT: f64 = 14.0;
const TURN_RADIUS_RIGHT: f64 = 9.0;
const TURN_SPEED: f64 = 6.0;
/// Deceleration above which a yellow light is run rather than stopped for, m/s^2.
const YELLOW_STOP_DECEL: f64 = 3.0;
/// Sight distance below which the expert holds its speed, m.
const POOR_SIGHT_M: f64 = 50.0;
/// The most it accelerates then, m/s^2 (0.8 m/s over 4 s: still `keep`).
const POOR_SIGHT_MAX_ACCEL: f64 = 0.2;
/// Smallest gap to the new leader that a lane change accepts, m (the facts
/// call a side lane with an object within 12 m `blocked`).
const MOBIL_MIN_LEAD_GAP: f64 = 12.0;
/// A crosser that leaves the ego's corridor this long before the ego arrives
/// there is not braked for, s.
const CROSSER_CLEAR_S: f64 = 1.0;
/// How long the ego must stand still at a stop sign, s.
const STOP_SIGN_DWELL: f64 = 1.0;

/// Limits a rule-keeping expert puts on its own plan.
///
/// IDM and MOBIL alone do not know the traffic rules of scot.md section 4: IDM
/// closes on a standing cyclist until the last moment and speeds up behind a
/// faster leader 20 m ahead. The generator plans a frame, states the truth's
/// facts for that plan, and when the facts and the plan break a rule it plans
/// again under the limit that rule asks for ([`PlanLimits::tighten`]); the ego
/// then drives that plan until the next frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PlanLimits {
    /// Most acceleration the plan may use, m/s^2.
    pub max_accel: Option<f64>,
    /// No lane change is started, and one under way is given up.
    pub hold_lane: bool,
    /// A lane change to this side (+1 left, -1 right) is taken when it is safe,
    /// whatever MOBIL's incentive says.
    pub change_to: Option<i8>,
    /// The zone of the next stop line is beyond the horizon's reach where the
    /// plan starts ([`crate::facts::stop_zone_beyond_reach`]): the plan neither
    /// brakes for its control nor slows for a turn there yet.
    #[serde(default)]
    pub stop_zone_beyond_reach: bool,
}

/// Acceleration cap that keeps a plan out of `accelerate` (0.8 m/s over 4 s: `keep`).
pub const NO_ACCEL_CAP: f64 = 0.2;
/// Acceleration cap that makes a plan slow down (-2 m/s over 4 s: `decelerate`, or `stop`).
pub const SLOW_DOWN_CAP: f64 = -0.5;

impl PlanLimits {
    /// The limits with the demand of one broken rule (by its scot.md id) added.
    /// `route_side` is the side the route needs (+1 left, -1 right), if any.
    /// Returns `None` for a rule that no limit of the plan can satisfy.
    pub fn tighten(mut self, rule: &str, route_side: Option<i8>) -> Option<Self> {
        let cap = |c: f64, current: Option<f64>| Some(current.map_or(c, |m: f64| m.min(c)));
        match rule {
            "hazard_ignorance" | "vulnerable_user" => self.max_accel = cap(SLOW_DOWN_CAP, self.max_accel),
            "following_risk" | "overconfident" => self.max_accel = cap(NO_ACCEL_CAP, self.max_accel),
            "invalid_lane_commitment" => {
                self.hold_lane = true;
                self.change_to = None;
            }
            "missed_route_lane" if !self.hold_lane => self.change_to = route_side,
            _ => return None,
        }
        Some(self)
    }
}

/// Expert state carried between steps.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ExpertState {
    /// Lateral target of a lane change in progress.
    pub lane_change_to: Option<f64>,
    /// Seconds stood still at the stop sign.
    pub stop_dwell: f64,
    /// Whether the stop sign has been honoured.
    pub stop_done: bool,
    /// Time of the last MOBIL decision.
    pub last_decision: f64,
    /// Limits on the current plan (none by default).
    #[serde(default)]
    pub limits: PlanLimits,
}

/// One sampled ego pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Seconds from the frame.
    pub t: f64,
    /// Arc length, m.
    pub s: f64,
    /// Lateral position, m.
    pub y: f64,
    /// Heading relative to the road, rad.
    pub heading: f64,
    /// Speed, m/s.
    pub speed: f64,
}

/// Thresholds that turn a future trajectory into a meta-action, in the manner
/// of Senna's and AutoVLA's labellers (see docs/world.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActionThresholds {
    /// `stop` when the speed at the horizon is below this (and not above the start speed), m/s.
    pub stop_speed: f64,
    /// `accelerate` / `decelerate` when the speed change over the horizon exceeds this, m/s.
    pub speed_change: f64,
    /// `left` / `right` when the road-relative lateral displacement exceeds this, m.
    pub lateral_offset: f64,
    /// `left` / `right` when the heading relative to the road at the horizon exceeds this, rad.
    pub heading_change: f64,
}

impl Default for ActionThresholds {
    fn default() -> Self {
        ActionThresholds { stop_speed: 1.5, speed_change: 1.0, lateral_offset: 1.2, heading_change: 0.35 }
    }
}

/// The meta-action of a sampled trajectory (`poses[0]` is the frame).
pub fn reference_action(poses: &[Pose], th: &ActionThresholds) -> MetaAction {
    let (first, last) = (poses[0], poses[poses.len() - 1]);
    // IDM approaches a standstill asymptotically: an expert that is stopping
    // still creeps at about 1 m/s at 4 s, so `stop` is "slow and not speeding up".
    let longitudinal = if last.speed < th.stop_speed && last.speed <= first.speed + 0.1 {
        Longitudinal::Stop
    } else if last.speed - first.speed > th.speed_change {
        Longitudinal::Accelerate
    } else if last.speed - first.speed < -th.speed_change {
        Longitudinal::Decelerate
    } else {
        Longitudinal::Keep
    };
    let dy = last.y - first.y;
    // The final heading relative to the road, not its change: a lane change
    // that is under way at t = 0 starts with a heading that straightens out,
    // which is no turn.
    let dh = last.heading;
    let lateral = if dy > th.lateral_offset || dh > th.heading_change {
        Lateral::Left
    } else if dy < -th.lateral_offset || dh < -th.heading_change {
        Lateral::Right
    } else {
        Lateral::Straight
    };
    MetaAction::new(lateral, longitudinal)
}

/// The expert's 4 s future and the meta-action it gives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    /// Ego poses at 0, 0.5, ..., 4.0 s.
    pub poses: Vec<Pose>,
    /// The reference meta-action.
    pub action: MetaAction,
}

/// Lateral half-width of the ego's swept corridor for leader search, m.
fn corridor_half(a: &Agent) -> f64 {
    a.width / 2.0 + EGO_WIDTH / 2.0 + 0.3
}

/// Gap from the ego's front bumper to the rear of `a` along `s`.
fn gap_to(ego_s: f64, a: &Agent) -> f64 {
    a.s - a.length / 2.0 - (ego_s + EGO_LENGTH / 2.0)
}

/// The nearest obstacle to the ego on lateral position `y`: (gap, speed along s).
fn ego_leader(scene: &Scene, y: f64, state: &ExpertState) -> Option<(f64, f64)> {
    let ego = &scene.ego;
    let mut best: Option<(f64, f64)> = None;
    let mut consider = |gap: f64, v: f64| {
        if gap > -EGO_LENGTH && best.is_none_or(|(g, _)| gap < g) {
            best = Some((gap.max(0.05), v));
        }
    };
    for a in &scene.agents {
        if a.s + a.length / 2.0 < ego.s {
            continue;
        }
        let gap = gap_to(ego.s, a);
        if gap > 120.0 {
            continue;
        }
        let along = a.speed * a.heading.cos();
        let t_arrive = gap.max(0.0) / ego.speed.max(1.0);
        // A crosser that will have left the corridor before the ego gets there
        // is no obstacle (cross traffic passing far ahead is not braked for).
        if matches!(a.behaviour, Behaviour::Crossing { .. }) && a.lateral_speed.abs() > 0.2 {
            let half_across = (a.length * a.heading.sin().abs() + a.width * a.heading.cos().abs()) / 2.0
                + EGO_WIDTH / 2.0
                + 0.3;
            let t_exit = (half_across - (a.y - y) * a.lateral_speed.signum()) / a.lateral_speed.abs();
            if t_exit < t_arrive - CROSSER_CLEAR_S {
                continue;
            }
        }
        if (a.y - y).abs() < corridor_half(a) {
            consider(gap, along.max(0.0));
            continue;
        }
        // Crossing or cutting in: constant lateral velocity, does it reach the
        // corridor before the ego has passed it?
        if a.lateral_speed.abs() > 0.2 {
            let toward = (y - a.y).signum() == a.lateral_speed.signum();
            let t_enter = ((a.y - y).abs() - corridor_half(a)) / a.lateral_speed.abs();
            if toward && t_enter < (t_arrive + 1.5).min(4.0) {
                let v = if matches!(a.behaviour, Behaviour::CutIn { .. }) { along.max(0.0) } else { 0.0 };
                consider(gap, v);
            }
        }
    }
    // Stop line as a standing virtual leader.
    if let (Some(control), Some(line)) = (scene.control, scene.stop_line_s) {
        let gap = line - (ego.s + EGO_LENGTH / 2.0);
        if gap > -0.5 {
            let stop = match control {
                TrafficControl::StopSign => !state.stop_done,
                TrafficControl::Light { .. } => match control.light_at(scene.time) {
                    Some(LightState::Red) => true,
                    Some(LightState::Yellow) => {
                        ego.speed * ego.speed / (2.0 * gap.max(0.1)) < YELLOW_STOP_DECEL
                    }
                    _ => false,
                },
            };
            if stop && !state.limits.stop_zone_beyond_reach {
                consider(gap.max(0.05), 0.0);
            }
        }
    }
    best
}

/// The leader and follower of a would-be ego position `y` among the agents driving along the road.
fn neighbours(scene: &Scene, y: f64) -> (Option<&Agent>, Option<&Agent>) {
    let s = scene.ego.s;
    let mut lead: Option<&Agent> = None;
    let mut follow: Option<&Agent> = None;
    for a in &scene.agents {
        if (a.y - y).abs() >= corridor_half(a) || a.heading.cos() < 0.5 {
            continue;
        }
        if a.s >= s {
            if lead.is_none_or(|l| a.s < l.s) {
                lead = Some(a);
            }
        } else if follow.is_none_or(|f| a.s > f.s) {
            follow = Some(a);
        }
    }
    (lead, follow)
}

fn desired_speed(scene: &Scene, state: &ExpertState) -> f64 {
    let mut v = scene.road.speed_limit;
    // Keep about 3 s of sight distance in fog, rain or snow (never below 5 m/s).
    let sight = scene.conditions.visibility_m;
    if sight < 1e8 {
        v = v.min((sight / 3.0).max(5.0));
    }
    if let Some(i) = scene.road.intersection {
        let turning = matches!(scene.command, NavCommand::Left | NavCommand::Right);
        if turning && scene.ego.s > i.stop_line_s - 30.0 && !state.limits.stop_zone_beyond_reach {
            v = v.min(TURN_SPEED);
        }
    }
    v
}

/// MOBIL: the lateral target the expert commits to now, if any.
fn mobil_decision(scene: &Scene, cfg: &ExpertConfig, state: &ExpertState) -> Option<f64> {
    let road = &scene.road;
    let ego = &scene.ego;
    if let Some(i) = road.intersection {
        if ego.s > i.stop_line_s - 25.0 {
            return None;
        }
    }
    if state.limits.hold_lane {
        return None;
    }
    let lane = road.lane_at(ego.y)?;
    let idm = &cfg.idm;
    let v0 = desired_speed(scene, state);
    let a_old = idm.accel(ego.speed, v0, ego_leader(scene, ego.y, state));
    let route_side = match scene.command {
        NavCommand::Left => 1i64,
        NavCommand::Right => -1,
        _ => 0,
    };
    let mut best: Option<(f64, f64)> = None;
    for side in [-1i64, 1] {
        let target = lane as i64 + side;
        if target < 0 || target >= road.lanes as i64 {
            continue;
        }
        let ty = road.lane_centre(target as usize);
        let (lead, follow) = neighbours(scene, ty);
        // Safety: the new follower must not brake harder than safe_decel, and no overlap.
        if let Some(f) = follow {
            let gap = ego.s - EGO_LENGTH / 2.0 - (f.s + f.length / 2.0);
            if gap < idm.min_gap {
                continue;
            }
            let a_f = idm.accel(f.speed, f.speed.max(1.0), Some((gap, ego.speed)));
            if a_f < -cfg.mobil.safe_decel {
                continue;
            }
        }
        if let Some(l) = lead {
            if gap_to(ego.s, l) < MOBIL_MIN_LEAD_GAP {
                continue;
            }
        }
        if scene
            .construction
            .is_some_and(|k| k.lane == target as usize && k.start_s - ego.s < 40.0 && k.end_s > ego.s)
        {
            continue;
        }
        let a_new = idm.accel(ego.speed, v0, ego_leader(scene, ty, state));
        let mut incentive = a_new - a_old;
        if let Some(f) = follow {
            let gap = ego.s - EGO_LENGTH / 2.0 - (f.s + f.length / 2.0);
            let disadvantage = idm.accel(f.speed, f.speed.max(1.0), Some((gap, ego.speed)))
                - idm.accel(f.speed, f.speed.max(1.0), None);
            incentive += cfg.mobil.politeness * disadvantage;
        }
        if side == route_side {
            incentive += cfg.mobil.route_bias;
        } else if route_side != 0 {
            incentive -= cfg.mobil.route_bias;
        }
        // A plan limited to a lane change takes the safe change to that side.
        if state.limits.change_to.is_some_and(|c| i64::from(c) == side) {
            return Some(ty);
        }
        if incentive > cfg.mobil.threshold && best.is_none_or(|(b, _)| incentive > b) {
            best = Some((incentive, ty));
        }
    }
    best.map(|(_, ty)| ty)
}

/// Advances every agent by `dt` (the ego is moved by [`step`]).
fn step_agents(scene: &mut Scene, idm: &Idm, dt: f64) {
    let t = scene.time;
    let snapshot = scene.agents.clone();
    let ego = scene.ego;
    for a in scene.agents.iter_mut() {
        match a.behaviour {
            Behaviour::Static => {}
            Behaviour::Walking => a.s += a.speed * a.heading.cos() * dt,
            Behaviour::Oncoming => a.s -= a.speed * dt,
            Behaviour::Crossing { start_at, lateral_speed } => {
                a.lateral_speed = if t >= start_at { lateral_speed } else { 0.0 };
                a.y += a.lateral_speed * dt;
            }
            Behaviour::Lane { desired_speed, .. } | Behaviour::CutIn { desired_speed, .. } => {
                let braking = matches!(a.behaviour, Behaviour::Lane { brake_at: Some(b), .. } if t >= b);
                let mut leader: Option<(f64, f64)> = None;
                for o in &snapshot {
                    if o.id == a.id || (o.y - a.y).abs() > 1.8 || o.s <= a.s || o.heading.cos() < 0.0 {
                        continue;
                    }
                    let gap = o.s - o.length / 2.0 - (a.s + a.length / 2.0);
                    if leader.is_none_or(|(g, _)| gap < g) {
                        leader = Some((gap, o.speed));
                    }
                }
                if (ego.y - a.y).abs() < 1.8 && ego.s > a.s {
                    let gap = ego.s - EGO_LENGTH / 2.0 - (a.s + a.length / 2.0);
                    if leader.is_none_or(|(g, _)| gap < g) {
                        leader = Some((gap, ego.speed));
                    }
                }
                // Agents obey the same light and stop sign as the ego's lane.
                if let (Some(c), Some(line)) = (scene.control, scene.stop_line_s) {
                    let gap = line - (a.s + a.length / 2.0);
                    let stop = match c.light_at(t) {
                        Some(LightState::Red) => true,
                        Some(LightState::Yellow) => {
                            a.speed * a.speed / (2.0 * gap.max(0.1)) < YELLOW_STOP_DECEL
                        }
                        Some(LightState::Green) => false,
                        None => a.speed > 0.5,
                    };
                    if stop && gap > 0.0 && leader.is_none_or(|(g, _)| gap < g) {
                        leader = Some((gap, 0.0));
                    }
                }
                let acc = if braking { -4.0 } else { idm.accel(a.speed, desired_speed, leader) };
                a.speed = (a.speed + acc * dt).max(0.0);
                a.s += a.speed * dt;
                if let Behaviour::CutIn { start_at, target_y, .. } = a.behaviour {
                    a.lateral_speed = if t >= start_at && (a.y - target_y).abs() > 0.05 {
                        (target_y - a.y).signum() * LANE_WIDTH / 2.5
                    } else {
                        0.0
                    };
                    let dy = a.lateral_speed * dt;
                    a.y = if (target_y - a.y).abs() < dy.abs() { target_y } else { a.y + dy };
                    a.heading = (a.lateral_speed / a.speed.max(1.0)).atan();
                }
            }
        }
    }
}

/// Advances the scene (agents and expert ego) by `dt`.
pub fn step(scene: &mut Scene, state: &mut ExpertState, cfg: &ExpertConfig, dt: f64) {
    // A plan held to its lane gives up a change under way: back to the lane it is in.
    if state.limits.hold_lane {
        state.lane_change_to = None;
    }
    // Decide lane changes on a 0.5 s cadence, never mid-change.
    if state.lane_change_to.is_none() && scene.time - state.last_decision >= SAMPLE_DT - 1e-9 {
        state.last_decision = scene.time;
        state.lane_change_to = mobil_decision(scene, cfg, state);
    }
    let target_y = state.lane_change_to.unwrap_or_else(|| {
        scene.road.lane_at(scene.ego.y).map_or(scene.ego.y, |l| scene.road.lane_centre(l))
    });
    let leader = ego_leader(scene, scene.ego.y, state).or_else(|| {
        // During a lane change the target lane's leader matters too.
        state.lane_change_to.and_then(|ty| ego_leader(scene, ty, state))
    });
    let v0 = desired_speed(scene, state);
    let mut acc = cfg.idm.accel(scene.ego.speed, v0, leader);
    // Below 50 m of sight (the facts' `poor` visibility) the expert does not speed up.
    if scene.conditions.visibility_m < POOR_SIGHT_M {
        acc = acc.min(POOR_SIGHT_MAX_ACCEL);
    }
    if let Some(cap) = state.limits.max_accel {
        acc = acc.min(cap);
    }
    let road = scene.road.clone();
    let ego = &mut scene.ego;
    ego.accel = acc;
    ego.speed = (ego.speed + acc * dt).max(0.0);

    // Turning at the intersection on command.
    let turn = road.intersection.and_then(|i| match scene.command {
        NavCommand::Left if ego.s > i.near_edge_s() - 1.0 => Some((TURN_RADIUS_LEFT, 1.0)),
        NavCommand::Right if ego.s > i.near_edge_s() - 1.0 => Some((TURN_RADIUS_RIGHT, -1.0)),
        _ => None,
    });
    let old_heading = ego.heading;
    if let Some((radius, sign)) = turn {
        let limit = std::f64::consts::FRAC_PI_2;
        ego.heading = (ego.heading + sign * ego.speed * dt / radius).clamp(-limit, limit);
        ego.s += ego.speed * ego.heading.cos() * dt;
        ego.y += ego.speed * ego.heading.sin() * dt;
    } else {
        let lat_speed = LANE_WIDTH / cfg.mobil.duration;
        let dy = (target_y - ego.y).clamp(-lat_speed * dt, lat_speed * dt);
        let dy = if ego.speed < 0.1 { 0.0 } else { dy };
        ego.y += dy;
        ego.heading = (dy / dt / ego.speed.max(1.0)).atan();
        ego.s += ego.speed * dt;
        if state.lane_change_to.is_some_and(|ty| (ty - ego.y).abs() < 0.05) {
            state.lane_change_to = None;
        }
    }
    ego.yaw_rate = (ego.heading - old_heading) / dt + road.curvature * ego.speed;

    // Stop-sign bookkeeping.
    if scene.control == Some(TrafficControl::StopSign) && !state.stop_done {
        if let Some(line) = scene.stop_line_s {
            let gap = line - (ego.s + EGO_LENGTH / 2.0);
            if ego.speed < 0.2 && gap < 6.0 {
                state.stop_dwell += dt;
                if state.stop_dwell >= STOP_SIGN_DWELL {
                    state.stop_done = true;
                }
            }
        }
    }
    step_agents(scene, &cfg.idm, dt);
    scene.time += dt;
}

/// Plays the scene 4 s forward with the expert and samples the ego every 0.5 s.
/// Returns the rollout and the scene at the horizon.
pub fn rollout(
    scene: &Scene,
    state: &ExpertState,
    cfg: &ExpertConfig,
    th: &ActionThresholds,
) -> (Rollout, Scene, ExpertState) {
    let mut sim = scene.clone();
    let mut st = *state;
    let pose = |sc: &Scene, t: f64| Pose {
        t,
        s: sc.ego.s,
        y: sc.ego.y,
        heading: sc.ego.heading,
        speed: sc.ego.speed,
    };
    let mut poses = vec![pose(&sim, 0.0)];
    let steps_per_sample = (SAMPLE_DT / DT).round() as usize;
    let samples = (HORIZON / SAMPLE_DT).round() as usize;
    for k in 1..=samples {
        for _ in 0..steps_per_sample {
            step(&mut sim, &mut st, cfg, DT);
        }
        poses.push(pose(&sim, k as f64 * SAMPLE_DT));
    }
    let action = reference_action(&poses, th);
    (Rollout { poses, action }, sim, st)
}

/// The scene as a planner that only sees the current object list would model
/// it: every agent keeps its current velocity (no braking events, no crossing
/// or cut-in that has not started), and the light keeps its current state.
/// The IDM+MOBIL baseline plans on this.
pub fn constant_velocity_view(scene: &Scene) -> Scene {
    let mut view = scene.clone();
    if let Some(TrafficControl::Light { .. }) = view.control {
        let state = scene.control.and_then(|c| c.light_at(scene.time)).unwrap_or(LightState::Green);
        view.control = Some(TrafficControl::Light { state, changes_at: f64::INFINITY });
    }
    for a in view.agents.iter_mut() {
        a.behaviour = match a.behaviour {
            Behaviour::Static => Behaviour::Static,
            _ if a.class == ObjectClass::Obstacle => Behaviour::Static,
            Behaviour::Crossing { .. } if a.lateral_speed.abs() > 0.05 => {
                Behaviour::Crossing { start_at: 0.0, lateral_speed: a.lateral_speed }
            }
            Behaviour::Crossing { .. } => Behaviour::Static,
            Behaviour::Oncoming => Behaviour::Oncoming,
            Behaviour::Walking => Behaviour::Walking,
            Behaviour::CutIn { .. } | Behaviour::Lane { .. } => {
                Behaviour::Lane { desired_speed: a.speed, brake_at: None }
            }
        };
    }
    view
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use crate::road::Road;
    use crate::scene::{Conditions, Ego, Lighting, Preset, Weather};

    /// A straight empty road of `lanes` lanes, ego in lane 0 at `speed`.
    pub(crate) fn empty_scene(lanes: usize, speed: f64) -> Scene {
        Scene {
            seed: 0,
            preset: Preset::Mixed,
            time: 0.0,
            road: Road {
                lanes,
                ego_start_lane: 0,
                oncoming_lane: false,
                curvature: 0.0,
                intersection: None,
                crosswalk_s: None,
                speed_limit: 13.9,
            },
            conditions: Conditions { weather: Weather::Clear, lighting: Lighting::Day, visibility_m: 1e9 },
            control: None,
            stop_line_s: None,
            construction: None,
            command: NavCommand::Straight,
            ego: Ego { s: 0.0, y: 0.0, heading: 0.0, speed, accel: 0.0, yaw_rate: 0.0 },
            agents: vec![],
        }
    }

    /// A static obstacle box.
    pub(crate) fn obstacle(id: u16, s: f64, y: f64) -> Agent {
        Agent {
            id,
            class: ObjectClass::Obstacle,
            s,
            y,
            heading: 0.0,
            speed: 0.0,
            lateral_speed: 0.0,
            length: 1.0,
            width: 1.2,
            height: 0.7,
            colour: [0.5; 3],
            behaviour: Behaviour::Static,
        }
    }

    /// One lane, ego at 10 m/s, a grey car 25 m ahead in the lane (id 1).
    pub(crate) fn single_lane_scene() -> Scene {
        let mut s = empty_scene(1, 10.0);
        let mut car = obstacle(1, 25.0, 0.0);
        car.class = ObjectClass::Vehicle;
        (car.length, car.width, car.height) = (4.5, 1.85, 1.5);
        car.speed = 10.0;
        car.behaviour = Behaviour::Lane { desired_speed: 10.0, brake_at: None };
        s.agents.push(car);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::*;
    use super::*;

    fn act(scene: &Scene) -> MetaAction {
        rollout(scene, &ExpertState::default(), &ExpertConfig::default(), &ActionThresholds::default())
            .0
            .action
    }

    #[test]
    fn idm_free_road_accelerates_and_closing_gap_brakes() {
        let idm = Idm::default();
        assert!(idm.accel(5.0, 13.9, None) > 1.0);
        assert!(idm.accel(13.9, 13.9, None).abs() < 1e-9);
        assert!(idm.accel(10.0, 13.9, Some((8.0, 0.0))) < -3.0);
    }

    #[test]
    fn cruising_keeps_and_slow_start_accelerates() {
        assert_eq!(act(&empty_scene(1, 13.9)), MetaAction::new(Lateral::Straight, Longitudinal::Keep));
        assert_eq!(act(&empty_scene(1, 4.0)), MetaAction::new(Lateral::Straight, Longitudinal::Accelerate));
    }

    #[test]
    fn blocked_single_lane_stops_and_free_side_lane_is_taken() {
        let mut one = empty_scene(1, 8.0);
        one.agents.push(obstacle(1, 22.0, 0.0));
        assert_eq!(act(&one).longitudinal, Longitudinal::Stop);
        let mut two = empty_scene(2, 8.0);
        two.agents.push(obstacle(1, 30.0, 0.0));
        assert_eq!(act(&two).lateral, Lateral::Left);
    }

    #[test]
    fn red_light_stops_and_stop_sign_stops() {
        let mut s = empty_scene(1, 8.0);
        s.control = Some(TrafficControl::Light { state: LightState::Red, changes_at: 100.0 });
        s.stop_line_s = Some(20.0);
        assert_eq!(act(&s).longitudinal, Longitudinal::Stop);
        s.control = Some(TrafficControl::Light { state: LightState::Green, changes_at: 100.0 });
        assert_ne!(act(&s).longitudinal, Longitudinal::Stop);
        s.control = Some(TrafficControl::StopSign);
        assert_eq!(act(&s).longitudinal, Longitudinal::Stop);
    }

    #[test]
    fn crossing_pedestrian_makes_the_expert_yield() {
        let mut s = empty_scene(1, 10.0);
        let mut p = obstacle(1, 18.0, -4.0);
        p.class = ObjectClass::Pedestrian;
        p.behaviour = Behaviour::Crossing { start_at: 0.0, lateral_speed: 1.4 };
        p.lateral_speed = 1.4;
        s.agents.push(p);
        let a = act(&s);
        assert!(matches!(a.longitudinal, Longitudinal::Stop | Longitudinal::Decelerate), "{a}");
    }

    #[test]
    fn a_stop_zone_beyond_reach_is_not_braked_for_yet() {
        let mut s = empty_scene(1, 10.0);
        s.road.intersection = Some(crate::road::Intersection { stop_line_s: 70.0, width: 7.0 });
        s.control = Some(TrafficControl::Light { state: LightState::Red, changes_at: 100.0 });
        s.stop_line_s = Some(70.0);
        // IDM alone starts braking for the red 70 m ahead ...
        assert!(matches!(act(&s).longitudinal, Longitudinal::Decelerate | Longitudinal::Stop));
        // ... a plan that starts before the zone is within reach does not yet.
        let state = ExpertState {
            limits: PlanLimits { stop_zone_beyond_reach: true, ..PlanLimits::default() },
            ..ExpertState::default()
        };
        let a = rollout(&s, &state, &ExpertConfig::default(), &ActionThresholds::default()).0.action;
        assert!(matches!(a.longitudinal, Longitudinal::Keep | Longitudinal::Accelerate), "{a}");
    }

    #[test]
    fn cross_traffic_gone_before_the_ego_arrives_is_not_braked_for() {
        let mut s = empty_scene(1, 10.0);
        let mut car = obstacle(1, 35.0, -12.0);
        car.class = ObjectClass::Vehicle;
        (car.length, car.width, car.height) = (4.5, 1.85, 1.5);
        car.heading = std::f64::consts::FRAC_PI_2;
        car.behaviour = Behaviour::Crossing { start_at: 0.0, lateral_speed: 10.0 };
        car.lateral_speed = 10.0;
        s.agents.push(car);
        // It clears the corridor in about 1.6 s; the ego needs over 3 s to get there.
        let a = act(&s);
        assert!(matches!(a.longitudinal, Longitudinal::Keep | Longitudinal::Accelerate), "{a}");
        // A slow crosser still in the corridor when the ego arrives is yielded to.
        s.agents[0].behaviour = Behaviour::Crossing { start_at: 0.0, lateral_speed: 1.5 };
        s.agents[0].lateral_speed = 1.5;
        s.agents[0].y = -4.0;
        let a = act(&s);
        assert!(matches!(a.longitudinal, Longitudinal::Decelerate | Longitudinal::Stop), "{a}");
    }

    #[test]
    fn route_command_changes_lane() {
        let mut s = empty_scene(2, 10.0);
        s.command = NavCommand::Left;
        assert_eq!(act(&s).lateral, Lateral::Left);
    }

    #[test]
    fn thresholds_classify_a_trajectory() {
        let th = ActionThresholds::default();
        let p = |t: f64, y: f64, v: f64| Pose { t, s: 0.0, y, heading: 0.0, speed: v };
        assert_eq!(
            reference_action(&[p(0.0, 0.0, 10.0), p(4.0, -2.0, 7.0)], &th),
            MetaAction::new(Lateral::Right, Longitudinal::Decelerate)
        );
        assert_eq!(
            reference_action(&[p(0.0, 0.0, 10.0), p(4.0, 0.5, 10.5)], &th),
            MetaAction::new(Lateral::Straight, Longitudinal::Keep)
        );
        assert_eq!(
            reference_action(&[p(0.0, 0.0, 3.0), p(4.0, 0.0, 0.2)], &th).longitudinal,
            Longitudinal::Stop
        );
    }
}

#[cfg(test)]
mod plan_limit_tests {
    use super::*;

    #[test]
    fn each_rule_asks_for_its_limit() {
        let none = PlanLimits::default();
        assert_eq!(none.tighten("vulnerable_user", None).unwrap().max_accel, Some(SLOW_DOWN_CAP));
        assert_eq!(none.tighten("following_risk", None).unwrap().max_accel, Some(NO_ACCEL_CAP));
        // The tighter cap wins, whichever comes first.
        let both = none.tighten("vulnerable_user", None).unwrap().tighten("overconfident", None).unwrap();
        assert_eq!(both.max_accel, Some(SLOW_DOWN_CAP));
        assert_eq!(none.tighten("missed_route_lane", Some(1)).unwrap().change_to, Some(1));
        let held = none.tighten("invalid_lane_commitment", None).unwrap();
        assert!(held.hold_lane);
        // A held lane is not given up for the route.
        assert_eq!(held.tighten("missed_route_lane", Some(-1)), None);
        assert_eq!(none.tighten("phantom_braking", None), None);
        assert_eq!(none.tighten("right_of_way", None), None);
    }
}
