//! The critical-path filter: the future ego trajectory projected into the image
//! as a perspective-scaled ground corridor, the map's lanes projected the same
//! way, and each instance mask's share of pixels inside each of them.
//!
//! The corridor is the ground strip `±half_width` around the logged path,
//! continued along its final heading to `range_m` ahead (an expert that stops
//! for an obstacle stops *short* of it, so the path alone would miss the very
//! object it stops for). Projection is the pinhole model of the priors' camera
//! with the road plane at `-mount_height`; near-plane clipping keeps quads that
//! pass beside the camera correct.

use std::collections::HashMap;

use dualpath_world::dataset::{FuturePose, MapPrior};
use dualpath_world::Camera;

/// A binary image mask.
#[derive(Debug, Clone, PartialEq)]
pub struct RegionMask {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// One flag per pixel, row-major.
    pub inside: Vec<bool>,
}

const NEAR: f64 = 0.5;

impl RegionMask {
    fn new(width: u32, height: u32) -> Self {
        RegionMask { width, height, inside: vec![false; (width * height) as usize] }
    }

    /// Pixels inside.
    pub fn area(&self) -> usize {
        self.inside.iter().filter(|&&b| b).count()
    }

    /// Fills a ground quad given in ego coordinates `[x forward, y left]`.
    fn ground_quad(&mut self, cam: &Camera, quad: [[f64; 2]; 4]) {
        // Clip at the near plane in the ground plane (x >= NEAR), then project.
        let mut poly: Vec<[f64; 2]> = Vec::with_capacity(6);
        for i in 0..4 {
            let (a, b) = (quad[i], quad[(i + 1) % 4]);
            if a[0] >= NEAR {
                poly.push(a);
            }
            if (a[0] >= NEAR) != (b[0] >= NEAR) {
                let t = (NEAR - a[0]) / (b[0] - a[0]);
                poly.push([NEAR, a[1] + t * (b[1] - a[1])]);
            }
        }
        if poly.len() < 3 {
            return;
        }
        let pts: Vec<(f64, f64)> = poly
            .iter()
            .map(|p| (cam.cx - cam.fx * p[1] / p[0], cam.cy + cam.fy * cam.mount_height / p[0]))
            .collect();
        self.fill_convex(&pts);
    }

    /// Fills a convex polygon (pixel centres inside, either winding).
    fn fill_convex(&mut self, pts: &[(f64, f64)]) {
        let (w, h) = (self.width as i64, self.height as i64);
        let y0 = (pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min).floor() as i64).max(0);
        let y1 = (pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max).ceil() as i64).min(h - 1);
        let x0 = (pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min).floor() as i64).max(0);
        let x1 = (pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max).ceil() as i64).min(w - 1);
        if y0 > y1 || x0 > x1 {
            return;
        }
        let n = pts.len();
        let signed: f64 = (0..n).map(|i| pts[i].0 * pts[(i + 1) % n].1 - pts[(i + 1) % n].0 * pts[i].1).sum();
        let sign = signed.signum();
        for py in y0..=y1 {
            let fy = py as f64 + 0.5;
            for px in x0..=x1 {
                let fx = px as f64 + 0.5;
                let inside = (0..n).all(|i| {
                    let (a, b) = (pts[i], pts[(i + 1) % n]);
                    sign * ((b.0 - a.0) * (fy - a.1) - (b.1 - a.1) * (fx - a.0)) >= 0.0
                });
                if inside {
                    self.inside[(py * w + px) as usize] = true;
                }
            }
        }
    }

    /// Fills the strip `±half_width` around a polyline on the ground.
    fn strip(&mut self, cam: &Camera, line: &[[f64; 2]], half_width: f64) {
        for seg in line.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = (dx * dx + dy * dy).sqrt();
            if len < 1e-6 {
                continue;
            }
            let (nx, ny) = (-dy / len * half_width, dx / len * half_width);
            self.ground_quad(
                cam,
                [
                    [a[0] + nx, a[1] + ny],
                    [b[0] + nx, b[1] + ny],
                    [b[0] - nx, b[1] - ny],
                    [a[0] - nx, a[1] - ny],
                ],
            );
        }
    }
}

/// The ego path as a polyline, resampled every 2 m and extended along the
/// final heading to `range_m` ahead.
pub fn path_polyline(future: &[FuturePose], range_m: f64) -> Vec<[f64; 2]> {
    let mut line: Vec<[f64; 2]> = vec![[0.0, 0.0]];
    for p in future {
        let last = line[line.len() - 1];
        if ((p.x - last[0]).powi(2) + (p.y - last[1]).powi(2)).sqrt() > 0.05 {
            line.push([p.x, p.y]);
        }
    }
    let last = line[line.len() - 1];
    let heading = future.last().map_or(0.0, |p| p.heading);
    let mut x = last;
    while x[0] < range_m && (x[0] - last[0]).hypot(x[1] - last[1]) < range_m + 1.0 {
        x = [x[0] + 2.0 * heading.cos(), x[1] + 2.0 * heading.sin()];
        line.push(x);
    }
    line
}

/// The ego corridor in the image.
pub fn corridor_mask(cam: &Camera, future: &[FuturePose], half_width: f64, range_m: f64) -> RegionMask {
    let mut m = RegionMask::new(cam.width, cam.height);
    m.strip(cam, &path_polyline(future, range_m), half_width);
    m
}

/// Lanes relevant to the ego, as image masks.
#[derive(Debug, Clone)]
pub struct LaneMasks {
    /// The lane the ego is in.
    pub current: Option<RegionMask>,
    /// The lane to its left (same-direction, or the oncoming lane).
    pub left: Option<RegionMask>,
    /// The lane to its right.
    pub right: Option<RegionMask>,
    /// Whether the left lane is one the ego may change into (same direction).
    pub left_is_same_direction: bool,
}

/// Projects the ego lane and its neighbours from the map prior.
pub fn lane_masks(cam: &Camera, map: &MapPrior) -> LaneMasks {
    let find = |index: i32| map.lanes.iter().find(|l| l.index == index);
    let mask_of = |index: i32| {
        find(index).map(|lane| {
            let mut m = RegionMask::new(cam.width, cam.height);
            m.strip(cam, &lane.centre, lane.width_m / 2.0);
            m
        })
    };
    let Some(ego) = map.ego_lane else {
        return LaneMasks { current: None, left: None, right: None, left_is_same_direction: false };
    };
    let ego = ego as i32;
    let left_same = find(ego + 1).is_some();
    let left = if left_same { mask_of(ego + 1) } else { mask_of(-1) };
    LaneMasks {
        current: mask_of(ego),
        left,
        right: if ego > 0 { mask_of(ego - 1) } else { None },
        left_is_same_direction: left_same,
    }
}

/// Per instance, the share of its mask pixels inside `region`.
pub fn overlap_shares(instance: &[u16], region: &RegionMask) -> HashMap<u16, f64> {
    let mut total: HashMap<u16, (u32, u32)> = HashMap::new();
    for (i, &id) in instance.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let e = total.entry(id).or_insert((0, 0));
        e.0 += 1;
        if region.inside[i] {
            e.1 += 1;
        }
    }
    total.into_iter().map(|(id, (n, k))| (id, k as f64 / n as f64)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn straight(speed: f64) -> Vec<FuturePose> {
        (0..=8)
            .map(|k| FuturePose { t: k as f64 * 0.5, x: speed * k as f64 * 0.5, y: 0.0, heading: 0.0, speed })
            .collect()
    }

    #[test]
    fn corridor_narrows_with_depth_and_covers_the_centre_bottom() {
        let cam = Camera::default();
        let m = corridor_mask(&cam, &straight(8.0), 1.25, 60.0);
        let row_width = |v: u32| (0..cam.width).filter(|&u| m.inside[(v * cam.width + u) as usize]).count();
        // At row v the ground is at depth h*fy/(v-cy); the strip is 2*1.25*fx/depth wide.
        let v = 250;
        let depth = cam.mount_height * cam.fy / (v as f64 + 0.5 - cam.cy);
        let expected = 2.5 * cam.fx / depth;
        assert!((row_width(v) as f64 - expected).abs() <= 3.0, "{} vs {expected}", row_width(v));
        assert!(row_width(170) < row_width(250));
        assert_eq!(row_width(150), 0, "nothing above the horizon");
    }

    #[test]
    fn overlap_share_counts_pixels() {
        let cam = Camera::with_size(4, 2);
        let mut region = RegionMask::new(cam.width, cam.height);
        region.inside[0] = true;
        region.inside[1] = true;
        let inst = vec![7, 7, 7, 7, 0, 3, 0, 0];
        let s = overlap_shares(&inst, &region);
        assert!((s[&7] - 0.5).abs() < 1e-12);
        assert_eq!(s[&3], 0.0);
    }

    #[test]
    fn path_is_extended_to_the_range() {
        let line = path_polyline(&straight(0.0), 30.0);
        assert!(line.last().unwrap()[0] >= 30.0);
    }
}
