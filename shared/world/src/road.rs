//! Road geometry: a straight or constant-curvature road of 1 to 4 same-direction
//! lanes, an optional oncoming lane on the left, sidewalks, and an optional
//! perpendicular intersection (straight roads only).
//!
//! Everything on the road is placed in *road coordinates* `(s, y)`: `s` is the
//! arc length along the centre line of the ego's starting lane, `y` the signed
//! lateral offset from it (left positive). [`Road::to_world`] maps them to the
//! flat world frame (x forward at s = 0, y left, z up) exactly, on an arc.

use serde::{Deserialize, Serialize};

/// Lane width in metres (a typical urban lane).
pub const LANE_WIDTH: f64 = 3.5;
/// Sidewalk width in metres, on both sides of the carriageway.
pub const SIDEWALK_WIDTH: f64 = 2.5;

/// A perpendicular crossing road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intersection {
    /// `s` of the ego-side stop line (the crossing road's near edge is 2 m past it).
    pub stop_line_s: f64,
    /// Width of the crossing road in metres (it has one lane each way).
    pub width: f64,
}

impl Intersection {
    /// `s` of the near edge of the crossing road.
    pub fn near_edge_s(&self) -> f64 {
        self.stop_line_s + 2.0
    }
    /// `s` of the far edge of the crossing road.
    pub fn far_edge_s(&self) -> f64 {
        self.near_edge_s() + self.width
    }
}

/// The road the ego drives on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Road {
    /// Same-direction lanes, 1 to 4; lane 0 is the rightmost.
    pub lanes: usize,
    /// The lane the ego starts in (index into `lanes`); `y = 0` is its centre.
    pub ego_start_lane: usize,
    /// Whether one oncoming lane lies left of the leftmost same-direction lane.
    pub oncoming_lane: bool,
    /// Curvature in 1/m (positive bends left); 0 for a straight road.
    pub curvature: f64,
    /// A crossing road ahead, if any.
    pub intersection: Option<Intersection>,
    /// `s` of a zebra crossing, if any (at an intersection it lies at the stop line).
    pub crosswalk_s: Option<f64>,
    /// Speed limit in m/s.
    pub speed_limit: f64,
}

impl Road {
    /// Centre `y` of same-direction lane `lane`.
    pub fn lane_centre(&self, lane: usize) -> f64 {
        (lane as f64 - self.ego_start_lane as f64) * LANE_WIDTH
    }

    /// Centre `y` of the oncoming lane (only meaningful when `oncoming_lane`).
    pub fn oncoming_centre(&self) -> f64 {
        self.lane_centre(self.lanes)
    }

    /// `y` of the right edge of the carriageway.
    pub fn right_edge(&self) -> f64 {
        self.lane_centre(0) - LANE_WIDTH / 2.0
    }

    /// `y` of the left edge of the carriageway (including the oncoming lane).
    pub fn left_edge(&self) -> f64 {
        let lanes = self.lanes + usize::from(self.oncoming_lane);
        self.lane_centre(lanes - 1) + LANE_WIDTH / 2.0
    }

    /// `y` of the line between the same-direction lanes and the oncoming lane.
    pub fn centre_line(&self) -> f64 {
        self.lane_centre(self.lanes - 1) + LANE_WIDTH / 2.0
    }

    /// The same-direction lane that contains `y`, if any.
    pub fn lane_at(&self, y: f64) -> Option<usize> {
        let rel = (y - self.right_edge()) / LANE_WIDTH;
        if rel < 0.0 || rel >= self.lanes as f64 {
            None
        } else {
            Some(rel as usize)
        }
    }

    /// Whether `y` lies in the oncoming lane.
    pub fn in_oncoming(&self, y: f64) -> bool {
        self.oncoming_lane && y >= self.centre_line() && y < self.left_edge()
    }

    /// World position `(x, y)` of road coordinates `(s, y)`: exact on the arc.
    pub fn to_world(&self, s: f64, y: f64) -> (f64, f64) {
        let k = self.curvature;
        if k.abs() < 1e-9 {
            return (s, y);
        }
        let th = k * s;
        let (cx, cy) = (th.sin() / k, (1.0 - th.cos()) / k);
        (cx - y * th.sin(), cy + y * th.cos())
    }

    /// Heading of the road centre line at `s`, radians from the world x axis.
    pub fn heading(&self, s: f64) -> f64 {
        self.curvature * s
    }

    /// Road coordinates of a world point (the inverse of [`Road::to_world`]).
    pub fn to_road(&self, x: f64, y: f64) -> (f64, f64) {
        let k = self.curvature;
        if k.abs() < 1e-9 {
            return (x, y);
        }
        let r = 1.0 / k;
        // Centre of the arc is (0, r); the angle swept from the start gives s.
        let (dx, dy) = (x, y - r);
        let th = if k > 0.0 { dx.atan2(-dy) } else { (-dx).atan2(dy) };
        let dist = (dx * dx + dy * dy).sqrt();
        let lateral = if k > 0.0 { r - dist } else { dist + r };
        (th / k, lateral)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn road(k: f64) -> Road {
        Road {
            lanes: 3,
            ego_start_lane: 1,
            oncoming_lane: true,
            curvature: k,
            intersection: None,
            crosswalk_s: None,
            speed_limit: 13.9,
        }
    }

    #[test]
    fn road_world_round_trip_on_curves() {
        for k in [0.0, 0.01, -0.008] {
            let r = road(k);
            for (s, y) in [(0.0, 0.0), (35.0, 3.5), (80.0, -4.0)] {
                let (wx, wy) = r.to_world(s, y);
                let (s2, y2) = r.to_road(wx, wy);
                assert!((s - s2).abs() < 1e-6 && (y - y2).abs() < 1e-6, "k={k} {s},{y} -> {s2},{y2}");
            }
        }
    }

    #[test]
    fn lanes_are_indexed_from_the_right() {
        let r = road(0.0);
        assert_eq!(r.lane_at(0.0), Some(1));
        assert_eq!(r.lane_at(-3.0), Some(0));
        assert_eq!(r.lane_at(3.6), Some(2));
        assert_eq!(r.lane_at(7.2), None);
        assert!(r.in_oncoming(7.2));
        assert!((r.left_edge() - 8.75).abs() < 1e-9);
    }
}
