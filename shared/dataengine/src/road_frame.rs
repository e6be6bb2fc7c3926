//! The critical-path filter's geometry: detections placed on the road from the
//! map prior and the logged future trajectory.
//!
//! Each detection is back-projected to the ground with the priors' pinhole
//! camera (bearing from its box, range from its mask depth), then expressed in
//! the road frame of the ego lane's centre line from the map: arc length `s`
//! from the ego and lateral offset (left positive). The logged trajectory is
//! expressed in the same frame, so "inside the ego corridor" is the world's own
//! rule (`dualpath_world::facts`): the object's offset within its half width +
//! the corridor half width of the planned path at its arc length. Working on
//! the ground rather than in the image keeps curves, lane changes and turns
//! exact where an image-space strip confuses a tall object beside the path with
//! one on it.

use std::collections::HashMap;

use dualpath_scot::ObjectClass;
use dualpath_world::dataset::{Detection, FuturePose, MapPrior};
use dualpath_world::sim::Pose;
use dualpath_world::Camera;

/// A polyline on the ground with arc length, extended straight at both ends.
#[derive(Debug, Clone, PartialEq)]
pub struct RoadFrame {
    points: Vec<[f64; 2]>,
    arc: Vec<f64>,
    /// The ego (the ego-frame origin) projected once: every placement is relative to it.
    ego: RoadPoint,
}

/// A point in a [`RoadFrame`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadPoint {
    /// Arc length along the line, m (negative before its first point).
    pub s: f64,
    /// Signed distance from the line, m (left positive).
    pub offset: f64,
    /// Direction of the line there, rad (ego frame).
    pub direction: f64,
}

impl RoadFrame {
    /// The frame of a centre line given in ego coordinates `[x forward, y left]`;
    /// `None` with fewer than two distinct points.
    pub fn new(line: &[[f64; 2]]) -> Option<Self> {
        let mut points: Vec<[f64; 2]> = Vec::with_capacity(line.len());
        for p in line {
            if points.last().is_none_or(|q: &[f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]) > 1e-6) {
                points.push(*p);
            }
        }
        if points.len() < 2 {
            return None;
        }
        let mut arc = vec![0.0];
        for w in points.windows(2) {
            let last = arc[arc.len() - 1];
            arc.push(last + (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]));
        }
        let mut frame = RoadFrame { points, arc, ego: RoadPoint { s: 0.0, offset: 0.0, direction: 0.0 } };
        frame.ego = frame.project([0.0, 0.0]);
        Some(frame)
    }

    /// Where the ego (the ego-frame origin) lies in this frame.
    pub fn ego(&self) -> RoadPoint {
        self.ego
    }

    /// Projects a ground point onto the line (the nearest segment; the first and
    /// last segments are extended without bound).
    pub fn project(&self, p: [f64; 2]) -> RoadPoint {
        let n = self.points.len();
        let mut best: Option<(f64, RoadPoint)> = None;
        for i in 0..n - 1 {
            let (a, b) = (self.points[i], self.points[i + 1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            let t = ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (len * len);
            let t = match (i == 0, i == n - 2) {
                (true, true) => t,
                (true, false) => t.min(1.0),
                (false, true) => t.max(0.0),
                (false, false) => t.clamp(0.0, 1.0),
            };
            let (fx, fy) = (a[0] + t * dx, a[1] + t * dy);
            let dist = (p[0] - fx).hypot(p[1] - fy);
            let offset = ((p[1] - a[1]) * dx - (p[0] - a[0]) * dy) / len;
            let point = RoadPoint { s: self.arc[i] + t * len, offset, direction: self.tangent(i, t) };
            if best.is_none_or(|(d, _)| dist < d - 1e-9) {
                best = Some((dist, point));
            }
        }
        best.expect("a frame has a segment").1
    }

    /// The line's direction at fraction `t` of segment `i`. A chord of a sampled
    /// curve has the tangent's direction at its middle, not at its ends (on a
    /// 5 m sampling of a 130 m radius curve the first chord is 0.02 rad off at
    /// the ego, 1 m of lateral drift over 60 m), so the direction is interpolated
    /// linearly between the chords' middles (exact on a circular arc).
    fn direction_of(&self, i: usize) -> f64 {
        let (a, b) = (self.points[i], self.points[i + 1]);
        (b[1] - a[1]).atan2(b[0] - a[0])
    }

    fn tangent(&self, i: usize, t: f64) -> f64 {
        let segments = self.points.len() - 1;
        let here = self.direction_of(i);
        // The neighbouring chord on the side of `t`, and how far its middle is, in segments.
        let (other, gap) = if t < 0.5 {
            if i == 0 {
                if segments == 1 {
                    return here;
                }
                (self.direction_of(1), 1.0)
            } else {
                (self.direction_of(i - 1), -1.0)
            }
        } else if i + 1 < segments {
            (self.direction_of(i + 1), 1.0)
        } else if segments == 1 {
            return here;
        } else {
            (self.direction_of(i - 1), -1.0)
        };
        let turn = (other - here).sin().atan2((other - here).cos());
        // The turn per segment is `turn / gap`; `t - 0.5` segments from this chord's
        // middle (held within half a segment beyond the line's ends).
        here + turn / gap * (t.clamp(-0.5, 1.5) - 0.5)
    }
}

/// The logged future trajectory in a road frame, as the world's poses (`s`
/// from the ego, `y` = offset, heading relative to the line), so the world's
/// [`dualpath_world::facts::path_y_at`] applies unchanged.
pub fn path_in(frame: &RoadFrame, future: &[FuturePose]) -> Vec<Pose> {
    let origin = frame.ego().s;
    future
        .iter()
        .map(|p| {
            let r = frame.project([p.x, p.y]);
            Pose { t: p.t, s: r.s - origin, y: r.offset, heading: p.heading - r.direction, speed: p.speed }
        })
        .collect()
}

/// Class-typical footprint (length, width), m: what a detector's class prior
/// gives for the part of an object the camera does not see.
pub fn class_footprint(class: ObjectClass) -> (f64, f64) {
    let (length, width, _) = dualpath_world::scene::class_size(class);
    (length, width)
}

/// Where a detection stands in the road frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// Arc length of its nearest face from the ego, m.
    pub face_s: f64,
    /// Arc length of its centre from the ego, m.
    pub centre_s: f64,
    /// Lateral offset of its centre from the ego lane's centre line, m.
    pub offset: f64,
    /// Bearing of its centre from the optical axis, rad (left positive).
    pub bearing: f64,
    /// Its footprint (length, width), m.
    pub footprint: (f64, f64),
}

/// The lowest visible row of an instance mask and its column span: where an
/// object meets the ground nearest the camera (its near face's bottom edge).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GroundContact {
    /// Image row, px.
    pub row: u32,
    /// First column of the span, px.
    pub u0: u32,
    /// Last column of the span (inclusive), px.
    pub u1: u32,
}

/// Rows of a mask, counted up from an instance's lowest, that still belong to
/// the bottom edge of its near face (a horizontal edge need not fill its
/// lowest pixel row).
const CONTACT_ROWS: u32 = 1;

/// The [`GroundContact`] of every instance in a mask (`width` px wide, row-major):
/// its lowest row, and the column span of its pixels in the lowest
/// [`CONTACT_ROWS`] rows.
///
/// One pass from the bottom row up over a table indexed by instance id (ids are
/// 16-bit), so the cost is one array access per pixel: this runs on every frame.
pub fn ground_contacts(mask: &[u16], width: u32) -> HashMap<u16, GroundContact> {
    let mut table: Vec<Option<GroundContact>> = vec![None; usize::from(u16::MAX) + 1];
    let width = width.max(1) as usize;
    for (row, pixels) in mask.chunks(width).enumerate().rev() {
        let row = row as u32;
        for (u, &id) in pixels.iter().enumerate() {
            if id == 0 {
                continue;
            }
            let u = u as u32;
            match &mut table[usize::from(id)] {
                slot @ None => *slot = Some(GroundContact { row, u0: u, u1: u }),
                Some(c) if row + CONTACT_ROWS > c.row => {
                    c.u0 = c.u0.min(u);
                    c.u1 = c.u1.max(u);
                }
                Some(_) => {}
            }
        }
    }
    table.into_iter().enumerate().filter_map(|(id, c)| c.map(|c| (id as u16, c))).collect()
}

/// How much farther than the mask depth a ground-contact range may lie and
/// still be trusted (the mask depth is a median over faces behind the near one).
const GROUND_RANGE_SLACK: f64 = 1.0;

/// Beyond this range one pixel row spans metres of ground (at 80 m, about 13 m
/// at 640 x 320), so the mask depth gives the range instead, m.
const GROUND_RANGE_MAX_M: f64 = 30.0;

/// Places a detection on the road.
///
/// Range: the ground-plane range of its lowest visible row (the bottom edge of
/// its near face; exact for an unoccluded object on a flat road) within
/// `GROUND_RANGE_MAX_M`, or its mask depth when that is nearer (the bottom is
/// hidden, or the row is above the horizon) or the object is farther. Lateral position: the middle of that bottom edge, which spans the
/// near face; without a contact, the box's outer edge at the mask depth, half
/// a class width inside it. The centre lies half the footprint behind the face
/// (turned by the track's heading).
pub fn place(
    cam: &Camera,
    frame: &RoadFrame,
    d: &Detection,
    class: ObjectClass,
    contact: Option<&GroundContact>,
) -> Placed {
    let (length, width) = class_footprint(class);
    // A crossing object shows its side: its footprint lies across the road.
    let heading = d.track.map_or(0.0, |t| t.heading_rad);
    let (along, across) = (
        (length * heading.cos()).abs() + (width * heading.sin()).abs(),
        (length * heading.sin()).abs() + (width * heading.cos()).abs(),
    );
    let lateral_at = |u: f64, range: f64| -(u - cam.cx) * range / cam.fx;
    let ground = contact.and_then(|c| {
        let below = c.row as f64 + 1.0 - cam.cy;
        (below > 0.5).then(|| (cam.mount_height * cam.fy / below, c))
    });
    // Without a contact: the box's outer edge (the one away from the optical
    // axis) is the outer corner of the near face; the rest of a box seen
    // off-axis is its side, farther away.
    let from_outer_edge = |range: f64, mid: f64| {
        let (left_edge, right_edge) =
            (lateral_at(d.bbox[0] as f64, range), lateral_at(d.bbox[2] as f64, range));
        if right_edge > 0.0 {
            left_edge - across / 2.0
        } else if left_edge < 0.0 {
            right_edge + across / 2.0
        } else {
            mid
        }
    };
    let (range, lateral) = match ground {
        // The bottom is hidden (the contact lies beyond the mask's depth) or
        // above the horizon: fall back to the mask depth.
        Some((range, c)) if range <= d.depth_m * GROUND_RANGE_SLACK && range < GROUND_RANGE_MAX_M => {
            let (left, right) = (lateral_at(c.u0 as f64, range), lateral_at(c.u1 as f64 + 1.0, range));
            // A span wider than the near face holds the bottom of a side face too
            // (far away the side's bottom edge falls into the same rows); that
            // side faces the optical axis, so the outer edge bounds the near face.
            let lateral = if left - right <= width {
                (left + right) / 2.0
            } else if right > 0.0 {
                left - width / 2.0
            } else if left < 0.0 {
                right + width / 2.0
            } else {
                (left + right) / 2.0
            };
            (range, lateral)
        }
        _ => {
            let range = d.depth_m;
            let mid = (lateral_at(d.bbox[0] as f64, range) + lateral_at(d.bbox[2] as f64, range)) / 2.0;
            (range, from_outer_edge(range, mid))
        }
    };
    tracing::trace!(instance = d.instance, range, lateral, ?contact, "back-projected");
    let origin = frame.ego().s;
    let face = frame.project([range, lateral]);
    let centre = frame.project([range + along / 2.0, lateral]);
    Placed {
        face_s: face.s - origin,
        centre_s: centre.s - origin,
        offset: centre.offset,
        bearing: lateral.atan2(range + along / 2.0),
        footprint: (length, width),
    }
}

/// One pixel of an instance's visible surface on the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Ego-frame position of the pixel's centre `[x forward, y left]`, m.
    pub at: [f64; 2],
    /// Half the pixel's width on the ground at that depth, m (its surface
    /// reaches this much to either side of `at` across the view).
    pub half_px: f64,
    /// Whether the surface may go on beyond this pixel unseen: its left or right
    /// neighbour is the image border or a nearer instance.
    pub limited: bool,
}

/// How much nearer a neighbouring instance must be to hide part of this one, m.
const OCCLUDER_MARGIN_M: f32 = 0.3;

/// The visible surface of every instance as ground points in the ego frame,
/// from the instance mask and the depth map (depth along the optical axis, m):
/// each pixel's centre back-projected at its depth, and whether the surface is
/// cut off beside it (image border, nearer instance). Pixels without a finite
/// depth are skipped.
pub fn surface_points(mask: &[u16], depth: &[f32], cam: &Camera) -> HashMap<u16, Vec<SurfacePoint>> {
    let mut out: HashMap<u16, Vec<SurfacePoint>> = HashMap::new();
    let width = cam.width.max(1) as usize;
    let hidden_beside = |i: usize, j: Option<usize>| match j {
        None => true,
        Some(j) => mask[j] != 0 && mask[j] != mask[i] && depth[j] < depth[i] - OCCLUDER_MARGIN_M,
    };
    for (i, (&id, &z)) in mask.iter().zip(depth).enumerate() {
        if id == 0 || !z.is_finite() || z <= 0.0 {
            continue;
        }
        let col = i % width;
        let left = (col > 0).then(|| i - 1);
        let right = (col + 1 < width && i + 1 < mask.len()).then_some(i + 1);
        let limited = hidden_beside(i, left) || hidden_beside(i, right);
        let (u, x) = (col as f64 + 0.5, f64::from(z));
        out.entry(id).or_default().push(SurfacePoint {
            at: [x, -(u - cam.cx) * x / cam.fx],
            half_px: 0.5 * x / cam.fx,
            limited,
        });
    }
    out
}

/// Half the extent along the road of a footprint turned by `heading` from the
/// road's direction, m (the world's own rule: [`dualpath_world::facts::half_extent_along`]).
fn half_along(length: f64, width: f64, heading: f64) -> f64 {
    dualpath_world::facts::half_extent_along(length, width, heading)
}

/// Points within this of an axis extreme belong to the face that makes it, m.
const FACE_TOLERANCE_M: f64 = 0.15;

/// A surface point's coordinate on one axis: the value at the pixel's centre,
/// how far the pixel reaches either side of it on that axis, and whether the
/// surface is cut off beside it.
#[derive(Debug, Clone, Copy)]
struct AxisCoord {
    value: f64,
    reach: f64,
    limited: bool,
}

/// The extremes of the pixels' extents on one axis.
fn extremes(coords: &[AxisCoord]) -> (f64, f64) {
    coords.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), c| {
        (lo.min(c.value - c.reach), hi.max(c.value + c.reach))
    })
}

/// Whether the face at `edge` is seen somewhere not cut off (`limited = false`),
/// or cut off somewhere (`limited = true`).
fn face_has(coords: &[AxisCoord], edge: f64, limited: bool) -> bool {
    coords.iter().any(|c| {
        c.limited == limited
            && ((c.value - c.reach - edge).abs() <= FACE_TOLERANCE_M
                || (c.value + c.reach - edge).abs() <= FACE_TOLERANCE_M)
    })
}

/// The centre of a footprint of `extent` on one of its axes from the surface
/// points' coordinates on that axis: the extreme nearer the camera (at 0) is a
/// face of the footprint unless every point of it is cut off (then the far
/// extreme is, when it is not cut off too), or `near_cut` says it is out of view.
fn axis_centre(coords: &[AxisCoord], extent: f64, near_cut: bool) -> f64 {
    let (lo, hi) = extremes(coords);
    let sum: f64 = coords.iter().map(|c| c.value).sum();
    let open = |edge: f64| face_has(coords, edge, false);
    let from_lo = lo + extent / 2.0;
    let from_hi = hi - extent / 2.0;
    let near_is_lo = sum / coords.len() as f64 >= 0.0;
    let (near, far, near_edge, far_edge) =
        if near_is_lo { (from_lo, from_hi, lo, hi) } else { (from_hi, from_lo, hi, lo) };
    if near_cut || (!open(near_edge) && open(far_edge)) {
        far
    } else {
        near
    }
}

/// The extent of the surface on one axis when neither of its extremes is cut off.
fn seen_extent(coords: &[AxisCoord]) -> Option<f64> {
    let (lo, hi) = extremes(coords);
    let whole = |edge: f64| face_has(coords, edge, false) && !face_has(coords, edge, true);
    (whole(lo) && whole(hi)).then_some(hi - lo)
}

/// Places a detection on the road from its visible surface points
/// ([`surface_points`]): the class footprint, turned by the track's heading,
/// is laid against the surface's faces.
///
/// In the footprint's own axes (along its heading, across it) the camera sees
/// the faces turned towards it, so on each axis the visible extreme nearer the
/// camera is a face of the footprint (the near face, the near side) and the
/// centre lies half the class length (width) beyond it. Where that extreme is
/// cut off (by the image border or a nearer object) the far extreme is used
/// instead, when it is seen whole. `None` without points.
pub fn place_on_surface(
    cam_width: u32,
    frame: &RoadFrame,
    d: &Detection,
    class: ObjectClass,
    points: &[SurfacePoint],
) -> Option<Placed> {
    if points.is_empty() {
        return None;
    }
    let (length, width) = class_footprint(class);
    let heading = d.track.map_or(0.0, |t| t.heading_rad);
    let (c, s) = (heading.cos(), heading.sin());
    // A pixel spans `half_px` either side across the view (the ego frame's y).
    let along: Vec<AxisCoord> = points
        .iter()
        .map(|p| AxisCoord {
            value: p.at[0] * c + p.at[1] * s,
            reach: p.half_px * s.abs(),
            limited: p.limited,
        })
        .collect();
    let across: Vec<AxisCoord> = points
        .iter()
        .map(|p| AxisCoord {
            value: -p.at[0] * s + p.at[1] * c,
            reach: p.half_px * c.abs(),
            limited: p.limited,
        })
        .collect();
    // An object cut by the image's side border lies partly beside the camera:
    // its nearer end is out of view, so on the axis closer to the optical axis
    // the far end is the face that is seen.
    let at_border = d.bbox[0] == 0 || d.bbox[2] >= cam_width;
    let along_is_forward = c.abs() >= s.abs();
    // An extent is measured where the surface shows it whole (both ends seen,
    // neither cut off) on an axis that lies across the line of sight, so the
    // image's columns sample it: a class prior is off by a few decimetres, which
    // decides an object at the corridor's edge. Along the line of sight a face
    // is foreshortened to a few columns and its far end falls between them.
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |(x, y), p| (x + p.at[0] / n, y + p.at[1] / n));
    let sight = my.atan2(mx);
    let across_sight = |axis: f64| (axis - sight).sin().abs() > (axis - sight).cos().abs();
    let measured = |coords: &[AxisCoord], axis: f64, prior: f64| {
        seen_extent(coords)
            .filter(|e| (0.7 * prior..=1.3 * prior).contains(e) && !at_border && across_sight(axis))
            .unwrap_or(prior)
    };
    let length = measured(&along, heading, length);
    let width = measured(&across, heading + std::f64::consts::FRAC_PI_2, width);
    let (a_centre, b_centre) = (
        axis_centre(&along, length, at_border && along_is_forward),
        axis_centre(&across, width, at_border && !along_is_forward),
    );
    let centre = [a_centre * c - b_centre * s, a_centre * s + b_centre * c];
    let origin = frame.ego().s;
    let at = frame.project(centre);
    let face_s = at.s - half_along(length, width, heading - at.direction);
    tracing::trace!(
        instance = d.instance,
        x = centre[0],
        y = centre[1],
        points = points.len(),
        "surface-placed"
    );
    Some(Placed {
        face_s: face_s - origin,
        centre_s: at.s - origin,
        offset: at.offset,
        bearing: centre[1].atan2(centre[0]),
        footprint: (length, width),
    })
}

/// The lanes of the map as offsets of their centres from the ego lane's centre
/// line: `(index, offset, width)`, index -1 for the oncoming lane.
pub fn lane_offsets(frame: &RoadFrame, map: &MapPrior) -> Vec<(i32, f64, f64)> {
    map.lanes
        .iter()
        .filter_map(|l| l.centre.first().map(|p| (l.index, frame.project(*p).offset, l.width_m)))
        .collect()
}

/// The lane (map index) whose strip holds `offset`, if any.
pub fn lane_at(lanes: &[(i32, f64, f64)], offset: f64) -> Option<i32> {
    lanes.iter().find(|(_, o, w)| (offset - o).abs() < w / 2.0).map(|(i, _, _)| *i)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{FRAC_PI_2, PI};

    use super::*;

    #[test]
    fn projection_of_a_straight_line() {
        let f = RoadFrame::new(&[[0.0, 1.0], [5.0, 1.0], [10.0, 1.0]]).unwrap();
        let r = f.project([7.0, 3.0]);
        assert!((r.s - 7.0).abs() < 1e-9 && (r.offset - 2.0).abs() < 1e-9);
        // Beyond either end the line goes on straight.
        let r = f.project([30.0, 0.0]);
        assert!((r.s - 30.0).abs() < 1e-9 && (r.offset + 1.0).abs() < 1e-9);
        assert!((f.project([-4.0, 1.0]).s + 4.0).abs() < 1e-9);
    }

    #[test]
    fn projection_follows_a_curve() {
        // A left curve of radius 50 m sampled every 5 m of arc.
        let line: Vec<[f64; 2]> = (0..=16)
            .map(|k| {
                let th = 5.0 * k as f64 / 50.0;
                [50.0 * th.sin(), 50.0 * (1.0 - th.cos())]
            })
            .collect();
        let f = RoadFrame::new(&line).unwrap();
        let th: f64 = 40.0 / 50.0;
        // A point 2 m left of the centre line 40 m along it.
        let p = [(50.0 - 2.0) * th.sin(), 50.0 - (50.0 - 2.0) * th.cos()];
        let r = f.project(p);
        // Chords of a 5 m sampling cut the arc a little short.
        assert!((r.s - 40.0).abs() < 0.2, "{}", r.s);
        assert!((r.offset - 2.0).abs() < 0.05, "{}", r.offset);
        // The direction is the tangent's, not the chord's: 0 at the start, s / R along.
        assert!(f.project([0.0, 0.0]).direction.abs() < 1e-3, "{}", f.project([0.0, 0.0]).direction);
        assert!((r.direction - th).abs() < 5e-3, "{}", r.direction);
    }

    #[test]
    fn ground_contact_is_the_lowest_row_and_its_span() {
        // 4 x 3 mask: instance 7 in rows 0-2, widest at the bottom; 9 in row 0 only.
        let mask = vec![7, 7, 9, 9, 0, 7, 7, 0, 7, 7, 7, 0];
        let c = ground_contacts(&mask, 4);
        assert_eq!(c[&7], GroundContact { row: 2, u0: 0, u1: 2 });
        assert_eq!(c[&9], GroundContact { row: 0, u0: 2, u1: 3 });
        assert!(!c.contains_key(&0));
    }

    fn car(heading: f64, bbox: [u32; 4]) -> Detection {
        Detection {
            instance: 5,
            label: "vehicle".into(),
            score: 1.0,
            bbox,
            pixels: 100,
            depth_m: 20.0,
            visible_fraction: 1.0,
            state: None,
            track: Some(dualpath_world::dataset::Track {
                speed_mps: 5.0,
                heading_rad: heading,
                lateral_speed_mps: 0.0,
            }),
        }
    }

    fn seen(at: [f64; 2]) -> SurfacePoint {
        SurfacePoint { at, half_px: 0.0, limited: false }
    }

    #[test]
    fn surface_points_back_project_and_mark_where_the_surface_is_cut() {
        // 4 x 1 image, 90 degree view: instance 5 at 10 m in columns 1-2, a nearer
        // instance 7 (4 m) in column 3, the image's right border beyond it.
        let cam = Camera { width: 4, height: 1, fx: 2.0, fy: 2.0, cx: 2.0, cy: 0.5, mount_height: 1.5 };
        let pts = surface_points(&[0, 5, 5, 7], &[f32::INFINITY, 10.0, 10.0, 4.0], &cam);
        let five = &pts[&5];
        assert_eq!(five.len(), 2);
        assert!((five[0].at[0] - 10.0).abs() < 1e-9 && (five[0].at[1] - 2.5).abs() < 1e-9);
        assert!((five[1].at[1] + 2.5).abs() < 1e-9);
        // Column 1 borders the sky, column 2 the nearer instance that hides what lies beyond.
        assert!(!five[0].limited && five[1].limited);
        // Instance 7 touches the border.
        assert!(pts[&7][0].limited);
        assert!(!pts.contains_key(&0));
    }

    #[test]
    fn a_car_is_placed_against_its_faces_nearest_the_camera() {
        let frame = RoadFrame::new(&[[0.0, 0.0], [100.0, 0.0]]).unwrap();
        let (length, width) = class_footprint(ObjectClass::Vehicle);
        // A car ahead on the right, seen from behind: its rear face at 20 m and the
        // first 60 % of its left side; its centre is 3.5 m right of the lane centre.
        let (rear, left) = (20.0, -3.5 + width / 2.0);
        let mut pts: Vec<SurfacePoint> =
            (0..=10).map(|k| seen([rear, left - width * k as f64 / 10.0])).collect();
        pts.extend((1..=6).map(|k| seen([rear + 0.1 * length * k as f64, left])));
        let at = place_on_surface(640, &frame, &car(0.0, [400, 150, 440, 180]), ObjectClass::Vehicle, &pts)
            .unwrap();
        assert!((at.face_s - rear).abs() < 1e-6, "{at:?}");
        assert!((at.centre_s - (rear + length / 2.0)).abs() < 1e-6, "{at:?}");
        assert!((at.offset + 3.5).abs() < 1e-6, "{at:?}");
        // A crossing car shows its side: its near face is half its width before its centre.
        let side: Vec<SurfacePoint> =
            (0..=10).map(|k| seen([rear, -length / 2.0 + length * k as f64 / 10.0])).collect();
        let at =
            place_on_surface(640, &frame, &car(FRAC_PI_2, [250, 150, 390, 180]), ObjectClass::Vehicle, &side)
                .unwrap();
        assert!(
            (at.face_s - rear).abs() < 1e-6 && (at.centre_s - (rear + width / 2.0)).abs() < 1e-6,
            "{at:?}"
        );
        assert!(at.offset.abs() < 1e-6, "{at:?}");
    }

    #[test]
    fn a_width_seen_whole_is_measured() {
        let frame = RoadFrame::new(&[[0.0, 0.0], [100.0, 0.0]]).unwrap();
        let (_, prior) = class_footprint(ObjectClass::Vehicle);
        // A car 20 cm narrower than the class prior, straight ahead, its rear face
        // seen whole: its centre is in the middle of that face, not a prior's half
        // width from its right edge.
        let width = prior - 0.2;
        let rear: Vec<SurfacePoint> =
            (0..=10).map(|k| seen([20.0, 1.0 - width / 2.0 + width * k as f64 / 10.0])).collect();
        let at = place_on_surface(640, &frame, &car(0.0, [300, 150, 340, 180]), ObjectClass::Vehicle, &rear)
            .unwrap();
        assert!((at.offset - 1.0).abs() < 1e-6 && (at.footprint.1 - width).abs() < 1e-6, "{at:?}");
        // Cut off on one side, the prior stands in.
        let mut cut = rear.clone();
        cut[0].limited = true;
        let at = place_on_surface(640, &frame, &car(0.0, [300, 150, 340, 180]), ObjectClass::Vehicle, &cut)
            .unwrap();
        assert_eq!(at.footprint.1, prior);
    }

    #[test]
    fn an_object_cut_by_the_image_border_is_placed_by_its_far_end() {
        let frame = RoadFrame::new(&[[0.0, 0.0], [100.0, 0.0]]).unwrap();
        let (length, width) = class_footprint(ObjectClass::Vehicle);
        // An oncoming car passing on the left, its centre 1 m ahead: only the part of
        // its right side beyond the 45 degree edge of the view is seen, up to its rear.
        let (centre, inner) = (1.0, 3.5 - width / 2.0);
        let far_end = centre + length / 2.0;
        let pts: Vec<SurfacePoint> = (0..=10)
            .map(|k| {
                let x = inner + (far_end - inner) * k as f64 / 10.0;
                SurfacePoint { at: [x, inner], half_px: 0.0, limited: k == 0 }
            })
            .collect();
        let at =
            place_on_surface(640, &frame, &car(PI, [0, 100, 60, 320]), ObjectClass::Vehicle, &pts).unwrap();
        assert!((at.centre_s - centre).abs() < 1e-6, "{at:?}");
        // Its near face is behind the camera: the filter leaves it out as the truth does.
        assert!(at.face_s < 0.5, "{at:?}");
    }

    #[test]
    fn lanes_by_offset() {
        let lanes = vec![(0, 0.0, 3.5), (1, 3.5, 3.5), (-1, 7.0, 3.5)];
        assert_eq!(lane_at(&lanes, 1.0), Some(0));
        assert_eq!(lane_at(&lanes, 2.0), Some(1));
        assert_eq!(lane_at(&lanes, 8.0), Some(-1));
        assert_eq!(lane_at(&lanes, -2.0), None);
    }
}
