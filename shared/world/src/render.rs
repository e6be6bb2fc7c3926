//! The front camera and a software rasteriser.
//!
//! The camera is a pinhole at 1.5 m above the road looking along the ego's
//! heading (x forward, y left, z up). The scene is triangulated (ground, road,
//! markings, sidewalks, intersection, crosswalk, signals, agents as boxes),
//! clipped at the near plane, and rasterised with a z-buffer (perspective-
//! correct depth, back faces culled). Per pixel it keeps the colour, the depth
//! along the optical axis and the instance id, which become the PNG, the depth
//! map and the instance mask. Lighting (day, dusk, night with headlights and
//! emissive lamps), fog fading with depth, and rain/snow streaks are applied in
//! a post-pass.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use dualpath_scot::ObjectClass;

use crate::road::{LANE_WIDTH, SIDEWALK_WIDTH};
use crate::scene::{Agent, LightState, Lighting, Scene, TrafficControl, Weather};

/// Instance id of the traffic light housing in the masks.
pub const TRAFFIC_LIGHT_ID: u16 = 0xFF00;
/// Instance id of the stop sign face in the masks.
pub const STOP_SIGN_ID: u16 = 0xFF01;

/// The semantic class of a pixel: what the renderer drew there. The per-token
/// targets ([`crate::dense`]) take the class of a token from these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
#[repr(u8)]
pub enum SemanticClass {
    /// Anything else: sky, grass, sidewalk, poles, animals, debris.
    #[default]
    Other = 0,
    /// The carriageway and the intersection's asphalt.
    Road = 1,
    /// Painted lines: edges, lane dashes, centre and stop lines, crosswalk stripes.
    LaneMarking = 2,
    /// Cars, trucks, buses and motorcycles.
    Vehicle = 3,
    /// Pedestrians.
    Pedestrian = 4,
    /// Cyclists.
    Cyclist = 5,
    /// Cones and barriers.
    ConeBarrier = 6,
    /// The traffic light's housing and lamps.
    TrafficLight = 7,
    /// The stop sign's face.
    StopSign = 8,
}

impl SemanticClass {
    /// Every class, in the order of its `u8` value.
    pub const ALL: [SemanticClass; 9] = [
        SemanticClass::Other,
        SemanticClass::Road,
        SemanticClass::LaneMarking,
        SemanticClass::Vehicle,
        SemanticClass::Pedestrian,
        SemanticClass::Cyclist,
        SemanticClass::ConeBarrier,
        SemanticClass::TrafficLight,
        SemanticClass::StopSign,
    ];

    /// The class's name in the class maps' documentation and the targets' index.
    pub const fn as_str(self) -> &'static str {
        match self {
            SemanticClass::Other => "other",
            SemanticClass::Road => "road",
            SemanticClass::LaneMarking => "lane_marking",
            SemanticClass::Vehicle => "vehicle",
            SemanticClass::Pedestrian => "pedestrian",
            SemanticClass::Cyclist => "cyclist",
            SemanticClass::ConeBarrier => "cone_barrier",
            SemanticClass::TrafficLight => "traffic_light",
            SemanticClass::StopSign => "stop_sign",
        }
    }

    /// The class of an agent of a given object class.
    pub const fn of_object(class: ObjectClass) -> SemanticClass {
        match class {
            ObjectClass::Vehicle | ObjectClass::Truck | ObjectClass::Bus | ObjectClass::Motorcycle => {
                SemanticClass::Vehicle
            }
            ObjectClass::Pedestrian => SemanticClass::Pedestrian,
            ObjectClass::Cyclist => SemanticClass::Cyclist,
            ObjectClass::Cone | ObjectClass::Barrier => SemanticClass::ConeBarrier,
            ObjectClass::Animal | ObjectClass::Obstacle => SemanticClass::Other,
        }
    }

    /// The class of a stored `u8` value, `None` past the last class.
    pub fn from_u8(v: u8) -> Option<SemanticClass> {
        SemanticClass::ALL.get(v as usize).copied()
    }
}

/// The lamp a traffic light shows (the one the renderer lights), `None` without a light.
pub fn shown_light(scene: &Scene) -> Option<LightState> {
    match scene.control {
        Some(control @ TrafficControl::Light { .. }) => {
            Some(control.light_at(scene.time).unwrap_or(LightState::Green))
        }
        _ => None,
    }
}

/// Pinhole intrinsics and mounting.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length along u, px.
    pub fx: f64,
    /// Focal length along v, px.
    pub fy: f64,
    /// Principal point u, px.
    pub cx: f64,
    /// Principal point v, px.
    pub cy: f64,
    /// Mounting height above the road, m.
    pub mount_height: f64,
}

impl Camera {
    /// A camera of `width` x `height` with a 90 degree horizontal field of view,
    /// square pixels, the principal point at the centre, mounted at 1.5 m.
    pub fn with_size(width: u32, height: u32) -> Self {
        let fx = width as f64 / 2.0;
        Camera {
            width,
            height,
            fx,
            fy: fx,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            mount_height: 1.5,
        }
    }

    /// Projects a camera-frame point (x forward, y left, z up, metres relative
    /// to the lens) to `(u, v, depth)`; `None` behind the near plane.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        if p[0] < NEAR {
            return None;
        }
        Some((self.cx - self.fx * p[1] / p[0], self.cy - self.fy * p[2] / p[0], p[0]))
    }

    /// The camera-frame point at image position `(u, v)` and `depth` along the optical
    /// axis: the inverse of [`Camera::project`].
    pub fn unproject(&self, u: f64, v: f64, depth: f64) -> [f64; 3] {
        [depth, -(u - self.cx) / self.fx * depth, -(v - self.cy) / self.fy * depth]
    }
}

impl Default for Camera {
    fn default() -> Self {
        Camera::with_size(640, 320)
    }
}

/// Near clipping distance, m.
const NEAR: f64 = 0.3;

/// The camera's pose in the world: position of the lens and yaw.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    x: f64,
    y: f64,
    z: f64,
    yaw: f64,
}

impl Pose {
    /// The ego camera pose of a scene.
    pub fn of_ego(scene: &Scene, camera: &Camera) -> Self {
        let (x, y) = scene.road.to_world(scene.ego.s, scene.ego.y);
        Pose { x, y, z: camera.mount_height, yaw: scene.road.heading(scene.ego.s) + scene.ego.heading }
    }

    /// World point to camera frame.
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let (dx, dy) = (p[0] - self.x, p[1] - self.y);
        let (s, c) = self.yaw.sin_cos();
        [dx * c + dy * s, -dx * s + dy * c, p[2] - self.z]
    }

    /// Camera-frame vector to world frame (rotation only).
    pub fn dir_to_world(&self, d: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw.sin_cos();
        [d[0] * c - d[1] * s, d[0] * s + d[1] * c, d[2]]
    }

    /// World point of the lens.
    pub fn origin(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

/// A rendered frame with its ground truth.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Depth along the optical axis, m; `f32::INFINITY` for sky.
    pub depth: Vec<f32>,
    /// Instance id per pixel (0 = background: road, ground, sky, poles).
    pub instance: Vec<u16>,
    /// Semantic class per pixel.
    pub class: Vec<SemanticClass>,
    /// Per instance, the pixels it would cover if nothing occluded it.
    pub silhouette_px: HashMap<u16, u32>,
}

/// What a triangle of the background (instance 0) is; the class of an instance's
/// triangles comes from the instance.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Surface {
    Other,
    Road,
    Marking,
}

struct Tri {
    v: [[f64; 3]; 3],
    colour: [f32; 3],
    id: u16,
    emissive: bool,
    decal: bool,
    surface: Surface,
}

struct Raster<'a> {
    cam: &'a Camera,
    colour: Vec<[f32; 3]>,
    emissive: Vec<bool>,
    depth: Vec<f32>,
    id: Vec<u16>,
    surface: Vec<Surface>,
    silhouette: HashMap<u16, u32>,
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn normalise(a: [f64; 3]) -> [f64; 3] {
    let n = dot(a, a).sqrt().max(1e-12);
    [a[0] / n, a[1] / n, a[2] / n]
}

impl Raster<'_> {
    /// Clips a camera-frame triangle at the near plane and rasterises it.
    fn draw(&mut self, tri: &Tri) {
        let mut poly: Vec<[f64; 3]> = Vec::with_capacity(4);
        for i in 0..3 {
            let (a, b) = (tri.v[i], tri.v[(i + 1) % 3]);
            let (ina, inb) = (a[0] >= NEAR, b[0] >= NEAR);
            if ina {
                poly.push(a);
            }
            if ina != inb {
                let t = (NEAR - a[0]) / (b[0] - a[0]);
                poly.push([NEAR, a[1] + t * (b[1] - a[1]), a[2] + t * (b[2] - a[2])]);
            }
        }
        if poly.len() < 3 {
            return;
        }
        let proj: Vec<(f64, f64, f64)> = poly.iter().filter_map(|p| self.cam.project(*p)).collect();
        for k in 1..proj.len() - 1 {
            self.fill(proj[0], proj[k], proj[k + 1], tri);
        }
    }

    fn fill(&mut self, a: (f64, f64, f64), b: (f64, f64, f64), c: (f64, f64, f64), tri: &Tri) {
        let (w, h) = (self.cam.width as i64, self.cam.height as i64);
        let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
        if area.abs() < 1e-12 {
            return;
        }
        let x0 = (a.0.min(b.0).min(c.0).floor() as i64).max(0);
        let x1 = (a.0.max(b.0).max(c.0).ceil() as i64).min(w - 1);
        let y0 = (a.1.min(b.1).min(c.1).floor() as i64).max(0);
        let y1 = (a.1.max(b.1).max(c.1).ceil() as i64).min(h - 1);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let (ia, ib, ic) = (1.0 / a.2, 1.0 / b.2, 1.0 / c.2);
        for py in y0..=y1 {
            let fy = py as f64 + 0.5;
            for px in x0..=x1 {
                let fx = px as f64 + 0.5;
                let w0 = ((b.0 - fx) * (c.1 - fy) - (b.1 - fy) * (c.0 - fx)) / area;
                let w1 = ((c.0 - fx) * (a.1 - fy) - (c.1 - fy) * (a.0 - fx)) / area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let depth = (1.0 / (w0 * ia + w1 * ib + w2 * ic)) as f32;
                let i = (py * w + px) as usize;
                if tri.id != 0 && !tri.decal {
                    *self.silhouette.entry(tri.id).or_insert(0) += 1;
                }
                let bias = if tri.decal { 0.05 } else { 0.0 };
                if depth - bias < self.depth[i] {
                    self.depth[i] = depth;
                    self.colour[i] = tri.colour;
                    self.emissive[i] = tri.emissive;
                    self.id[i] = tri.id;
                    self.surface[i] = tri.surface;
                }
            }
        }
    }
}

/// Collects world-space triangles with flat shading and back-face culling.
struct Mesh<'a> {
    pose: &'a Pose,
    sun: [f64; 3],
    tris: Vec<Tri>,
}

impl Mesh<'_> {
    /// A planar quad `a b c d` (counter-clockwise seen from the front).
    fn quad(
        &mut self,
        q: [[f64; 3]; 4],
        colour: [f32; 3],
        id: u16,
        emissive: bool,
        decal: bool,
        surface: Surface,
    ) {
        let n = normalise(cross(sub(q[1], q[0]), sub(q[2], q[0])));
        // Cull faces turned away from the lens.
        if dot(n, sub(q[0], self.pose.origin())) >= 0.0 {
            return;
        }
        let lambert = if emissive { 1.0 } else { 0.55 + 0.5 * dot(n, self.sun).max(0.0) } as f32;
        let colour = [colour[0] * lambert, colour[1] * lambert, colour[2] * lambert];
        let c: Vec<[f64; 3]> = q.iter().map(|p| self.pose.to_camera(*p)).collect();
        for (i, j, k) in [(0, 1, 2), (0, 2, 3)] {
            self.tris.push(Tri { v: [c[i], c[j], c[k]], colour, id, emissive, decal, surface });
        }
    }

    /// A horizontal strip on the road surface between lateral offsets `y0 < y1`
    /// from `s0` to `s1`, at height `z`, split along `s` to follow curves; a
    /// marking is drawn as a decal over the surface below it.
    #[allow(clippy::too_many_arguments)]
    fn strip(
        &mut self,
        scene: &Scene,
        s0: f64,
        s1: f64,
        y0: f64,
        y1: f64,
        z: f64,
        colour: [f32; 3],
        surface: Surface,
    ) {
        let decal = surface == Surface::Marking;
        let step = if scene.road.curvature.abs() > 1e-9 { 4.0 } else { 40.0 };
        let mut s = s0;
        while s < s1 - 1e-9 {
            let e = (s + step).min(s1);
            let p = |s: f64, y: f64| {
                let (x, yy) = scene.road.to_world(s, y);
                [x, yy, z]
            };
            self.quad([p(s, y0), p(e, y0), p(e, y1), p(s, y1)], colour, 0, false, decal, surface);
            s = e;
        }
    }

    /// An oriented box resting on the ground, `heading` in world radians.
    #[allow(clippy::too_many_arguments)]
    fn cuboid(
        &mut self,
        centre: (f64, f64),
        z0: f64,
        heading: f64,
        dims: (f64, f64, f64),
        colour: [f32; 3],
        id: u16,
        emissive: bool,
    ) {
        let (l, w, h) = dims;
        let (s, c) = heading.sin_cos();
        let corner = |a: f64, b: f64, z: f64| [centre.0 + a * c - b * s, centre.1 + a * s + b * c, z];
        let (hl, hw, z1) = (l / 2.0, w / 2.0, z0 + h);
        let b = [corner(-hl, -hw, z0), corner(hl, -hw, z0), corner(hl, hw, z0), corner(-hl, hw, z0)];
        let t = [corner(-hl, -hw, z1), corner(hl, -hw, z1), corner(hl, hw, z1), corner(-hl, hw, z1)];
        for face in [
            [t[0], t[1], t[2], t[3]],
            [b[0], b[1], t[1], t[0]],
            [b[1], b[2], t[2], t[1]],
            [b[2], b[3], t[3], t[2]],
            [b[3], b[0], t[0], t[3]],
        ] {
            self.quad(face, colour, id, emissive, false, Surface::Other);
        }
    }

    /// A small rectangle on the face of a box (a lamp), pushed out by 2 cm.
    #[allow(clippy::too_many_arguments)]
    fn lamp(
        &mut self,
        centre: (f64, f64),
        heading: f64,
        along: f64,
        across: f64,
        z: f64,
        size: (f64, f64),
        colour: [f32; 3],
        id: u16,
        emissive: bool,
    ) {
        let (s, c) = heading.sin_cos();
        let at = |b: f64, zz: f64| [centre.0 + along * c - b * s, centre.1 + along * s + b * c, zz];
        let (hw, hh) = (size.0 / 2.0, size.1 / 2.0);
        let q = if along < 0.0 {
            [
                at(across + hw, z - hh),
                at(across - hw, z - hh),
                at(across - hw, z + hh),
                at(across + hw, z + hh),
            ]
        } else {
            [
                at(across - hw, z - hh),
                at(across + hw, z - hh),
                at(across + hw, z + hh),
                at(across - hw, z + hh),
            ]
        };
        self.quad(q, colour, id, emissive, true, Surface::Other);
    }
}

fn agent_mesh(m: &mut Mesh, scene: &Scene, a: &Agent, night: bool) {
    let (x, y) = scene.road.to_world(a.s, a.y);
    let heading = scene.road.heading(a.s) + a.heading;
    let dims = (a.length, a.width, a.height);
    match a.class {
        ObjectClass::Vehicle => {
            let body = a.height * 0.55;
            m.cuboid((x, y), 0.25, heading, (a.length, a.width, body), a.colour, a.id, false);
            let (s, c) = heading.sin_cos();
            let off = -0.1 * a.length;
            m.cuboid(
                (x + off * c, y + off * s),
                0.25 + body,
                heading,
                (a.length * 0.55, a.width * 0.9, a.height - body - 0.25),
                [0.14, 0.17, 0.21],
                a.id,
                false,
            );
            m.cuboid(
                (x, y),
                0.0,
                heading,
                (a.length * 0.9, a.width * 0.95, 0.25),
                [0.05, 0.05, 0.05],
                a.id,
                false,
            );
            vehicle_lights(m, (x, y), heading, a, 0.25 + body * 0.6, night);
        }
        ObjectClass::Truck | ObjectClass::Bus => {
            m.cuboid((x, y), 0.3, heading, (a.length, a.width, a.height - 0.3), a.colour, a.id, false);
            m.cuboid(
                (x, y),
                0.0,
                heading,
                (a.length * 0.9, a.width * 0.95, 0.3),
                [0.05, 0.05, 0.05],
                a.id,
                false,
            );
            let band = if a.class == ObjectClass::Bus { a.height * 0.7 } else { a.height * 0.8 };
            m.lamp(
                (x, y),
                heading,
                a.length / 2.0 + 0.02,
                0.0,
                band,
                (a.width * 0.85, 0.6),
                [0.14, 0.17, 0.21],
                a.id,
                false,
            );
            vehicle_lights(m, (x, y), heading, a, 0.8, night);
        }
        ObjectClass::Motorcycle | ObjectClass::Cyclist => {
            m.cuboid((x, y), 0.0, heading, (a.length, a.width * 0.4, 0.9), [0.1, 0.1, 0.1], a.id, false);
            m.cuboid((x, y), 0.9, heading, (0.5, a.width, a.height - 0.9), a.colour, a.id, false);
            if a.class == ObjectClass::Motorcycle {
                vehicle_lights(m, (x, y), heading, a, 0.8, night);
            }
        }
        ObjectClass::Pedestrian => {
            m.cuboid((x, y), 0.0, heading, (0.3, 0.45, 0.85), [0.15, 0.15, 0.2], a.id, false);
            m.cuboid((x, y), 0.85, heading, (a.length * 0.7, a.width, a.height - 1.1), a.colour, a.id, false);
            m.cuboid((x, y), a.height - 0.25, heading, (0.22, 0.22, 0.25), [0.85, 0.65, 0.5], a.id, false);
        }
        ObjectClass::Cone => {
            m.cuboid((x, y), 0.0, heading, (0.4, 0.4, 0.05), a.colour, a.id, false);
            m.cuboid((x, y), 0.05, heading, (0.28, 0.28, 0.3), a.colour, a.id, false);
            m.cuboid((x, y), 0.35, heading, (0.2, 0.2, 0.15), [0.95, 0.95, 0.95], a.id, false);
            m.cuboid((x, y), 0.5, heading, (0.12, 0.12, a.height - 0.5), a.colour, a.id, false);
        }
        ObjectClass::Barrier => {
            m.cuboid(
                (x, y),
                0.0,
                heading,
                (a.length, a.width, a.height * 0.5),
                [0.95, 0.95, 0.95],
                a.id,
                false,
            );
            m.cuboid(
                (x, y),
                a.height * 0.5,
                heading,
                (a.length, a.width, a.height * 0.5),
                a.colour,
                a.id,
                false,
            );
            if night {
                m.lamp(
                    (x, y),
                    heading,
                    -a.length / 2.0 - 0.02,
                    0.0,
                    a.height * 0.9,
                    (0.25, 0.2),
                    [1.0, 0.7, 0.1],
                    a.id,
                    true,
                );
            }
        }
        ObjectClass::Animal => {
            m.cuboid((x, y), 0.55, heading, (a.length, a.width, a.height - 0.55), a.colour, a.id, false);
            m.cuboid(
                (x, y),
                0.0,
                heading,
                (a.length * 0.8, a.width * 0.6, 0.55),
                [0.3, 0.2, 0.1],
                a.id,
                false,
            );
            let (s, c) = heading.sin_cos();
            let f = a.length / 2.0;
            m.cuboid(
                (x + f * c, y + f * s),
                a.height - 0.1,
                heading,
                (0.35, 0.3, 0.35),
                a.colour,
                a.id,
                false,
            );
        }
        ObjectClass::Obstacle => m.cuboid((x, y), 0.0, heading, dims, a.colour, a.id, false),
    }
}

fn vehicle_lights(m: &mut Mesh, centre: (f64, f64), heading: f64, a: &Agent, z: f64, night: bool) {
    let across = a.width * 0.35;
    let rear = -a.length / 2.0 - 0.02;
    let front = a.length / 2.0 + 0.02;
    let tail = if night { [1.0, 0.1, 0.1] } else { [0.6, 0.05, 0.05] };
    let head = if night { [1.0, 1.0, 0.9] } else { [0.85, 0.85, 0.8] };
    let size = (0.3_f64.min(a.width * 0.3), 0.15);
    for sign in [-1.0, 1.0] {
        m.lamp(centre, heading, rear, sign * across, z, size, tail, a.id, night);
        m.lamp(centre, heading, front, sign * across, z, size, head, a.id, night);
    }
}

fn scene_mesh<'a>(scene: &Scene, pose: &'a Pose) -> Mesh<'a> {
    let night = scene.conditions.lighting == Lighting::Night;
    let mut m = Mesh { pose, sun: normalise([-0.4, 0.5, 0.8]), tris: Vec::new() };
    let road = &scene.road;
    let snow = scene.conditions.weather == Weather::Snow;
    let wet = matches!(scene.conditions.weather, Weather::Rain | Weather::Snow);
    let grass = if snow { [0.85, 0.87, 0.9] } else { [0.26, 0.42, 0.18] };
    let asphalt = if wet { [0.2, 0.2, 0.22] } else { [0.32, 0.32, 0.34] };
    let (s0, s1) = (scene.ego.s - 10.0, scene.ego.s + 160.0);

    // Ground plane around the camera.
    let o = pose.origin();
    let g = 400.0;
    m.quad(
        [
            [o[0] - g, o[1] - g, 0.0],
            [o[0] + g, o[1] - g, 0.0],
            [o[0] + g, o[1] + g, 0.0],
            [o[0] - g, o[1] + g, 0.0],
        ],
        grass,
        0,
        false,
        false,
        Surface::Other,
    );

    // Carriageway, sidewalks (cut at the intersection), edge and lane lines.
    let (re, le) = (road.right_edge(), road.left_edge());
    let gaps: Vec<(f64, f64)> = road.intersection.iter().map(|i| (i.near_edge_s(), i.far_edge_s())).collect();
    let spans = |from: f64, to: f64| -> Vec<(f64, f64)> {
        let mut out = vec![];
        let mut a = from;
        for &(g0, g1) in &gaps {
            if g0 > a {
                out.push((a, g0.min(to)));
            }
            a = a.max(g1);
        }
        if a < to {
            out.push((a, to));
        }
        out
    };
    m.strip(scene, s0, s1, re, le, 0.01, asphalt, Surface::Road);
    let walk = if snow { [0.9, 0.9, 0.92] } else { [0.62, 0.62, 0.6] };
    for (a, b) in spans(s0, s1) {
        m.strip(scene, a, b, re - SIDEWALK_WIDTH, re, 0.12, walk, Surface::Other);
        m.strip(scene, a, b, le, le + SIDEWALK_WIDTH, 0.12, walk, Surface::Other);
        m.strip(scene, a, b, re + 0.1, re + 0.25, 0.02, [0.9, 0.9, 0.9], Surface::Marking);
        m.strip(scene, a, b, le - 0.25, le - 0.1, 0.02, [0.9, 0.9, 0.9], Surface::Marking);
        if road.oncoming_lane {
            let c = road.centre_line();
            m.strip(scene, a, b, c - 0.25, c - 0.1, 0.02, [0.95, 0.8, 0.1], Surface::Marking);
            m.strip(scene, a, b, c + 0.1, c + 0.25, 0.02, [0.95, 0.8, 0.1], Surface::Marking);
        }
        for lane in 1..road.lanes {
            let y = road.lane_centre(lane) - LANE_WIDTH / 2.0;
            // 3 m dashes every 9 m, phase fixed in road coordinates so they move with the ego.
            let mut d = (a / 9.0).floor() * 9.0;
            while d < b {
                let (d0, d1) = (d.max(a), (d + 3.0).min(b));
                if d1 > d0 {
                    m.strip(scene, d0, d1, y - 0.075, y + 0.075, 0.02, [0.92, 0.92, 0.92], Surface::Marking);
                }
                d += 9.0;
            }
        }
    }
    if let Some(i) = road.intersection {
        m.strip(scene, i.near_edge_s(), i.far_edge_s(), -80.0, 80.0, 0.015, asphalt, Surface::Road);
        let mid = i.near_edge_s() + i.width / 2.0;
        let yellow = [0.95, 0.8, 0.1];
        m.strip(scene, mid - 0.08, mid + 0.08, -80.0, re - SIDEWALK_WIDTH, 0.025, yellow, Surface::Marking);
        m.strip(scene, mid - 0.08, mid + 0.08, le + SIDEWALK_WIDTH, 80.0, 0.025, yellow, Surface::Marking);
    }
    if let Some(line) = scene.stop_line_s {
        m.strip(scene, line - 0.4, line, re, road.centre_line(), 0.025, [0.95, 0.95, 0.95], Surface::Marking);
    }
    if let Some(cw) = road.crosswalk_s {
        let mut y = re + 0.3;
        while y + 0.5 < le {
            m.strip(scene, cw, cw + 3.0, y, y + 0.5, 0.025, [0.95, 0.95, 0.95], Surface::Marking);
            y += 1.0;
        }
    }

    // Signals.
    if let (Some(control), Some(line)) = (scene.control, scene.stop_line_s) {
        let heading = road.heading(line);
        match control {
            TrafficControl::Light { .. } => {
                let state = shown_light(scene).unwrap_or(LightState::Green);
                let pole = road.to_world(line + 0.5, re - 0.8);
                m.cuboid(pole, 0.0, heading, (0.2, 0.2, 5.6), [0.25, 0.25, 0.25], 0, false);
                let arm_y = (re + road.centre_line()) / 2.0;
                let arm0 = road.to_world(line + 0.5, (re - 0.8 + arm_y) / 2.0);
                m.cuboid(arm0, 5.4, heading, (0.15, arm_y - re + 0.8, 0.15), [0.25, 0.25, 0.25], 0, false);
                let at = road.to_world(line + 0.5, arm_y);
                m.cuboid(at, 4.1, heading, (0.4, 0.55, 1.4), [0.08, 0.08, 0.08], TRAFFIC_LIGHT_ID, false);
                for (k, (lamp, on_colour)) in [
                    (LightState::Red, [1.0, 0.1, 0.05]),
                    (LightState::Yellow, [1.0, 0.8, 0.05]),
                    (LightState::Green, [0.1, 1.0, 0.3]),
                ]
                .into_iter()
                .enumerate()
                {
                    let on = lamp == state;
                    let colour = if on { on_colour } else { [0.12, 0.12, 0.12] };
                    m.lamp(
                        at,
                        heading,
                        -0.22,
                        0.0,
                        5.25 - 0.42 * k as f64,
                        (0.34, 0.34),
                        colour,
                        TRAFFIC_LIGHT_ID,
                        on,
                    );
                }
            }
            TrafficControl::StopSign => {
                let at = road.to_world(line - 0.5, re - 0.7);
                m.cuboid(at, 0.0, heading, (0.08, 0.08, 2.1), [0.6, 0.6, 0.6], 0, false);
                // Octagon facing the ego, as a fan of quads around the centre.
                let (cx, cy, cz, r) = (at.0 - 0.06 * heading.cos(), at.1 - 0.06 * heading.sin(), 2.45, 0.42);
                let (sn, cs) = heading.sin_cos();
                let p = |ang: f64, rr: f64| {
                    [cx - rr * ang.cos() * sn, cy + rr * ang.cos() * cs, cz + rr * ang.sin()]
                };
                for k in 0..8 {
                    let (a0, a1) = (
                        (k as f64 + 0.5) * std::f64::consts::FRAC_PI_4,
                        (k as f64 + 1.5) * std::f64::consts::FRAC_PI_4,
                    );
                    m.quad(
                        [p(0.0, 0.0), p(a1, r), p((a0 + a1) / 2.0, r * 0.98), p(a0, r)],
                        [0.85, 0.05, 0.05],
                        STOP_SIGN_ID,
                        false,
                        false,
                        Surface::Other,
                    );
                }
            }
        }
    }

    for a in &scene.agents {
        agent_mesh(&mut m, scene, a, night);
    }
    m
}

fn sky_colour(lighting: Lighting, t: f32) -> [f32; 3] {
    let (top, bottom) = match lighting {
        Lighting::Day => ([0.35, 0.55, 0.85], [0.75, 0.85, 0.95]),
        Lighting::Dusk => ([0.25, 0.2, 0.45], [0.95, 0.55, 0.3]),
        Lighting::Night => ([0.01, 0.01, 0.04], [0.05, 0.05, 0.1]),
    };
    [top[0] + (bottom[0] - top[0]) * t, top[1] + (bottom[1] - top[1]) * t, top[2] + (bottom[2] - top[2]) * t]
}

/// Renders the scene from the ego's front camera.
pub fn render(scene: &Scene, camera: &Camera) -> Frame {
    let pose = Pose::of_ego(scene, camera);
    let mesh = scene_mesh(scene, &pose);
    let n = (camera.width * camera.height) as usize;
    let mut r = Raster {
        cam: camera,
        colour: vec![[0.0; 3]; n],
        emissive: vec![false; n],
        depth: vec![f32::INFINITY; n],
        id: vec![0; n],
        surface: vec![Surface::Other; n],
        silhouette: HashMap::new(),
    };
    for tri in &mesh.tris {
        r.draw(tri);
    }

    let c = &scene.conditions;
    let (w, h) = (camera.width as usize, camera.height as usize);
    let fog_colour: [f32; 3] = match c.lighting {
        Lighting::Day => [0.74, 0.76, 0.79],
        Lighting::Dusk => [0.58, 0.5, 0.52],
        Lighting::Night => [0.06, 0.06, 0.08],
    };
    let tint: [f32; 3] = match c.lighting {
        Lighting::Day => [1.0, 1.0, 1.0],
        Lighting::Dusk => [0.75, 0.6, 0.5],
        Lighting::Night => [0.05, 0.05, 0.07],
    };
    let weather_dim = if c.weather == Weather::Clear { 1.0 } else { 0.82 };
    let mut rgb = vec![0u8; n * 3];
    for py in 0..h {
        for px in 0..w {
            let i = py * w + px;
            let d = r.depth[i];
            let mut col = if d.is_finite() {
                let base = r.colour[i];
                if r.emissive[i] {
                    base
                } else {
                    let mut light = [tint[0] * weather_dim, tint[1] * weather_dim, tint[2] * weather_dim];
                    if c.lighting == Lighting::Night {
                        // Low-beam headlights: a cone below the horizon fading with depth.
                        let du = (px as f64 - camera.cx) / camera.width as f64;
                        let below = (py as f64 - camera.cy) / camera.height as f64;
                        let beam =
                            (1.5 * (-(d as f64) / 25.0).exp()
                                * (-(du * du) / 0.08).exp()
                                * if below > -0.05 { 1.0 } else { 0.3 }) as f32;
                        light = [light[0] + beam, light[1] + beam, light[2] + beam * 0.9];
                    }
                    [base[0] * light[0], base[1] * light[1], base[2] * light[2]]
                }
            } else {
                let sky = sky_colour(c.lighting, (py as f32 / camera.cy as f32).min(1.0));
                [sky[0] * weather_dim, sky[1] * weather_dim, sky[2] * weather_dim]
            };
            if c.visibility_m < 1e8 {
                let f = if d.is_finite() { (-(d as f64) / c.visibility_m).exp() as f32 } else { 0.0 };
                let f = if r.emissive[i] { f.sqrt() } else { f };
                col = [
                    col[0] * f + fog_colour[0] * (1.0 - f),
                    col[1] * f + fog_colour[1] * (1.0 - f),
                    col[2] * f + fog_colour[2] * (1.0 - f),
                ];
            }
            for k in 0..3 {
                // Linear to sRGB-ish gamma so dark scenes keep some detail.
                rgb[i * 3 + k] = (col[k].clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8;
            }
        }
    }
    precipitation(&mut rgb, scene, camera);
    let agent_class: HashMap<u16, SemanticClass> =
        scene.agents.iter().map(|a| (a.id, SemanticClass::of_object(a.class))).collect();
    let class =
        r.id.iter()
            .zip(&r.surface)
            .map(|(&id, &surface)| match id {
                0 => match surface {
                    Surface::Road => SemanticClass::Road,
                    Surface::Marking => SemanticClass::LaneMarking,
                    Surface::Other => SemanticClass::Other,
                },
                TRAFFIC_LIGHT_ID => SemanticClass::TrafficLight,
                STOP_SIGN_ID => SemanticClass::StopSign,
                agent => agent_class.get(&agent).copied().unwrap_or_default(),
            })
            .collect();
    Frame {
        width: camera.width,
        height: camera.height,
        rgb,
        depth: r.depth,
        instance: r.id,
        class,
        silhouette_px: r.silhouette,
    }
}

/// Rain streaks or snow flakes, blended over the image.
fn precipitation(rgb: &mut [u8], scene: &Scene, camera: &Camera) {
    let (w, h) = (camera.width as i64, camera.height as i64);
    let seed = scene.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (scene.time * 10.0).round() as u64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = h as f64 / 320.0;
    let mut blend = |x: i64, y: i64, c: [f32; 3], alpha: f32| {
        if x >= 0 && y >= 0 && x < w && y < h {
            let i = ((y * w + x) * 3) as usize;
            for k in 0..3 {
                let v = rgb[i + k] as f32 / 255.0;
                rgb[i + k] = ((v * (1.0 - alpha) + c[k] * alpha) * 255.0).round() as u8;
            }
        }
    };
    match scene.conditions.weather {
        Weather::Rain => {
            for _ in 0..(w * h / 350) {
                let (x, y) = (rng.random_range(0..w), rng.random_range(0..h));
                let len = (rng.random_range(6.0..14.0) * scale) as i64;
                for k in 0..len {
                    blend(x + k / 4, y + k, [0.8, 0.82, 0.88], 0.35);
                }
            }
        }
        Weather::Snow => {
            for _ in 0..(w * h / 300) {
                let (x, y) = (rng.random_range(0..w), rng.random_range(0..h));
                let r = if rng.random::<f64>() < 0.3 { (1.5 * scale) as i64 } else { 0 };
                for dy in -r..=r {
                    for dx in -r..=r {
                        blend(x + dx, y + dy, [0.97, 0.97, 1.0], 0.8);
                    }
                }
            }
        }
        _ => {}
    }
}

/// Unit direction (world frame) of the ray through pixel `(u, v)`: used by tests
/// and by back-projection.
pub fn pixel_ray(camera: &Camera, pose: &Pose, u: f64, v: f64) -> [f64; 3] {
    let d = [1.0, -(u - camera.cx) / camera.fx, -(v - camera.cy) / camera.fy];
    normalise(pose.dir_to_world(d))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{generate, Preset};
    use crate::sim::tests_support::single_lane_scene;

    #[test]
    fn ground_depth_matches_the_pinhole_model() {
        let scene = single_lane_scene();
        let cam = Camera::default();
        let f = render(&scene, &cam);
        // Row v below the horizon sees the road at depth h * fy / (v - cy).
        let v = 260usize;
        let expected = cam.mount_height * cam.fy / (v as f64 + 0.5 - cam.cy);
        let d = f.depth[v * cam.width as usize + 320] as f64;
        assert!((d - expected).abs() / expected < 0.03, "depth {d} vs {expected}");
        // Sky above the horizon.
        assert!(f.depth[10 * cam.width as usize + 320].is_infinite());
    }

    #[test]
    fn the_class_map_says_what_was_drawn() {
        let scene = single_lane_scene();
        let cam = Camera::default();
        let f = render(&scene, &cam);
        let at = |u: usize, v: usize| f.class[v * cam.width as usize + u];
        assert_eq!(at(320, 260), SemanticClass::Road, "the lane just ahead");
        assert_eq!(at(320, 10), SemanticClass::Other, "the sky");
        // Every pixel of the car (instance 1) is a vehicle, and only those.
        for (i, &c) in f.class.iter().enumerate() {
            assert_eq!(f.instance[i] == 1, c == SemanticClass::Vehicle, "pixel {i}");
        }
        // The edge lines are markings: some pixels of the lower rows are.
        let w = cam.width as usize;
        let markings = (200..320).flat_map(|v| (0..w).map(move |u| v * w + u));
        assert!(markings.filter(|&i| f.class[i] == SemanticClass::LaneMarking).count() > 50);
        for c in SemanticClass::ALL {
            assert_eq!(SemanticClass::from_u8(c as u8), Some(c));
        }
        assert_eq!(SemanticClass::from_u8(SemanticClass::ALL.len() as u8), None);
    }

    #[test]
    fn nearer_object_occludes_farther_one() {
        let mut scene = single_lane_scene();
        let mut near = scene.agents[0];
        near.s = 12.0;
        near.id = 2;
        scene.agents.push(near);
        let f = render(&scene, &Camera::default());
        let count = |id| f.instance.iter().filter(|&&i| i == id).count();
        assert!(count(2) > 0);
        assert!(count(1) < f.silhouette_px[&1] as usize, "the far car is partly hidden");
        // Where the near car is drawn, depth is its distance, not the far one's.
        let i = f.instance.iter().position(|&i| i == 2).unwrap();
        assert!(f.depth[i] < 14.0);
    }

    #[test]
    fn night_is_darker_than_day_and_fog_greys_far_pixels() {
        let mut scene = generate(11, Preset::Mixed);
        scene.conditions.weather = Weather::Clear;
        scene.conditions.visibility_m = 1e9;
        scene.conditions.lighting = Lighting::Day;
        let cam = Camera::with_size(160, 80);
        let mean = |f: &Frame| f.rgb.iter().map(|&v| v as f64).sum::<f64>() / f.rgb.len() as f64;
        let day = render(&scene, &cam);
        scene.conditions.lighting = Lighting::Night;
        let night = render(&scene, &cam);
        assert!(mean(&night) < mean(&day) * 0.6);
        scene.conditions.lighting = Lighting::Day;
        scene.conditions.weather = Weather::Fog;
        scene.conditions.visibility_m = 15.0;
        let fog = render(&scene, &cam);
        let spread = |f: &Frame| {
            let m = mean(f);
            f.rgb.iter().map(|&v| (v as f64 - m).abs()).sum::<f64>() / f.rgb.len() as f64
        };
        assert!(spread(&fog) < spread(&day));
    }
}
