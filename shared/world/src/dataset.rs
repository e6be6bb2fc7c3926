//! Turning scenes into a dataset folder: the replay files of pipeline.md
//! (`scenes.jsonl`, `images/`), the perception priors (`priors.jsonl`,
//! `masks/`, `depth/`), the ground truth (`world.jsonl`) and the renderer's
//! semantic class maps (`classes/`, from which the per-token targets are made).
//!
//! The priors are written in the form a detector + segmenter + depth model
//! pipeline (Grounding DINO, SAM, Depth Anything) can be converted to; docs/world.md
//! specifies every field. The ground truth is for the audit and the baseline only.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::facts::{
    ego_lane, stop_zone_beyond_reach, truth, FactThresholds, Truth, SIDE_CONDITIONAL_BEHIND_M,
};
use crate::render::{render, Camera, Frame, Pose as CameraPose, STOP_SIGN_ID, TRAFFIC_LIGHT_ID};
use crate::road::LANE_WIDTH;
use crate::scene::{generate, LightState, NavCommand, Preset, Scene};
use crate::sim::{rollout, step, ActionThresholds, ExpertConfig, ExpertState, PlanLimits, Rollout, DT};

/// Errors of writing a dataset, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or folder could not be created or written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// An image could not be encoded.
    #[error("cannot encode {path}: {source}")]
    Image {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: image::ImageError,
    },
}

/// One `scenes.jsonl` line (pipeline.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneLine {
    /// Frame id.
    pub id: String,
    /// Image path relative to the folder.
    pub image: String,
    /// Ego state.
    pub ego: EgoLine,
    /// `straight`, `left`, `right` or `unknown`.
    pub command: String,
}

/// The ego state of a `scenes.jsonl` line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoLine {
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Longitudinal acceleration, m/s^2.
    pub accel_mps2: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rps: f64,
}

/// The track state of a detection (what a tracker or the dataset's agent
/// annotations give; a single image cannot).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Track {
    /// Speed along its heading, m/s.
    pub speed_mps: f64,
    /// Heading relative to the ego heading, rad (pi = oncoming).
    pub heading_rad: f64,
    /// Lateral speed relative to the road, m/s, left positive.
    pub lateral_speed_mps: f64,
}

/// One detected instance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Instance id: the pixel value in the mask.
    pub instance: u16,
    /// Label: an S-CoT object class, or `traffic_light` / `stop_sign`.
    pub label: String,
    /// Detector confidence in [0, 1].
    pub score: f64,
    /// Box `[x0, y0, x1, y1]` in pixels, inclusive-exclusive.
    #[serde(rename = "box")]
    pub bbox: [u32; 4],
    /// Visible pixels in the mask.
    pub pixels: u32,
    /// Median depth over the mask, m.
    pub depth_m: f64,
    /// Visible pixels / unoccluded silhouette pixels.
    pub visible_fraction: f64,
    /// Light state for a traffic light (`red`, `yellow`, `green`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    /// Track state, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track: Option<Track>,
}

/// One lane of the map prior: its centre line in the ego frame at the frame time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLane {
    /// Index of a same-direction lane (0 = rightmost), or -1 for the oncoming lane.
    pub index: i32,
    /// Lane width, m.
    pub width_m: f64,
    /// Centre line `[x forward, y left]` in metres, every 5 m from the ego on.
    pub centre: Vec<[f64; 2]>,
}

/// Map prior of a frame (what an HD map gives NAVSIM's labellers).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapPrior {
    /// The lanes.
    pub lanes: Vec<MapLane>,
    /// The same-direction lane the ego is in, if it is in one.
    pub ego_lane: Option<usize>,
    /// Distance ahead to the near edge of an intersection, m.
    pub intersection_ahead_m: Option<f64>,
    /// Distance ahead to the far edge of that intersection, m.
    pub intersection_end_m: Option<f64>,
    /// Distance ahead to a crosswalk, m.
    pub crosswalk_ahead_m: Option<f64>,
    /// Distance ahead to the stop line governing the ego lane, m.
    pub stop_line_ahead_m: Option<f64>,
}

/// Image-level tags (what an image tagger, e.g. a CLIP zero-shot classifier, gives).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tags {
    /// `clear`, `rain`, `snow`, `fog`.
    pub weather: String,
    /// `day`, `dusk`, `night`.
    pub lighting: String,
    /// Estimated meteorological visibility, m.
    pub visibility_m: f64,
}

/// One future ego pose in the frame's ego coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FuturePose {
    /// Seconds ahead.
    pub t: f64,
    /// Forward, m.
    pub x: f64,
    /// Left, m.
    pub y: f64,
    /// Heading relative to the current heading, rad.
    pub heading: f64,
    /// Speed, m/s.
    pub speed: f64,
}

/// One `priors.jsonl` line: every perception prior of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Priors {
    /// Frame id.
    pub id: String,
    /// Image path (relative to the folder).
    pub image: String,
    /// Instance mask path: 16-bit grey PNG, pixel = instance id, 0 = none.
    pub mask: String,
    /// Depth path: 16-bit grey PNG, pixel = depth along the optical axis in
    /// centimetres, 65535 = sky or beyond 655 m. Absent when the depth maps were
    /// not written (`datagen --no-depth`); `detections[].depth_m` is always there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    /// Camera intrinsics and mounting.
    pub camera: Camera,
    /// Detections.
    pub detections: Vec<Detection>,
    /// Map prior.
    pub map: MapPrior,
    /// Image tags.
    pub tags: Tags,
    /// The logged future ego trajectory, 0 to 4 s at 0.5 s.
    pub ego_future: Vec<FuturePose>,
}

/// One `world.jsonl` line: the ground truth of one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldLine {
    /// Frame id.
    pub id: String,
    /// Scene seed (the split key).
    pub seed: u64,
    /// Index of the frame within its scene's clip.
    pub clip_frame: usize,
    /// The full world state.
    pub scene: Scene,
    /// The expert's 4 s future and reference meta-action.
    pub rollout: Rollout,
    /// Ground-truth facts.
    pub truth: Truth,
}

/// Generation settings.
#[derive(Debug, Clone, PartialEq)]
pub struct GenConfig {
    /// Base seed; scene `i` gets seed `scene_seed(base, i)`.
    pub seed: u64,
    /// The preset, or `None` for the balanced mix (half mixed, half the six long-tail presets in turn).
    pub preset: Option<Preset>,
    /// Camera.
    pub camera: Camera,
    /// Frames per scene (a clip, 1.5 s apart).
    pub frames_per_scene: usize,
    /// Expert.
    pub expert: ExpertConfig,
    /// Meta-action thresholds.
    pub actions: ActionThresholds,
    /// Fact thresholds.
    pub facts: FactThresholds,
    /// Smallest instance (pixels, at 640 x 320; scaled with the image area) that is detected.
    pub min_pixels: u32,
    /// Whether to write the depth maps.
    pub write_depth: bool,
}

impl Default for GenConfig {
    fn default() -> Self {
        GenConfig {
            seed: 0,
            preset: None,
            camera: Camera::default(),
            frames_per_scene: 3,
            expert: ExpertConfig::default(),
            actions: ActionThresholds::default(),
            facts: FactThresholds::default(),
            min_pixels: 12,
            write_depth: true,
        }
    }
}

/// Seconds between the frames of one clip.
pub const CLIP_STRIDE_S: f64 = 1.5;

/// The seed of scene `index` under a base seed (SplitMix64, so neighbouring
/// indices give unrelated scenes).
pub fn scene_seed(base: u64, index: u64) -> u64 {
    let mut z = base.wrapping_add(index.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The preset of scene `index` under the config.
pub fn preset_of(cfg: &GenConfig, index: u64) -> Preset {
    cfg.preset.unwrap_or_else(|| {
        if index.is_multiple_of(2) {
            Preset::Mixed
        } else {
            Preset::ALL[1 + ((index / 2) % 6) as usize]
        }
    })
}

/// A generated frame, ready to write.
pub struct GeneratedFrame {
    /// The replay line.
    pub scene_line: SceneLine,
    /// The priors line.
    pub priors: Priors,
    /// The ground truth line.
    pub world: WorldLine,
    /// The rendered buffers.
    pub frame: Frame,
}

/// Frame id of global frame index `n`.
pub fn frame_id(n: u64) -> String {
    format!("f{n:06}")
}

fn detections(frame: &Frame, scene: &Scene, cfg: &GenConfig) -> Vec<Detection> {
    let w = frame.width as usize;
    let mut per: std::collections::BTreeMap<u16, (Vec<f32>, [u32; 4])> = Default::default();
    for (i, &id) in frame.instance.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let (x, y) = ((i % w) as u32, (i / w) as u32);
        let e = per.entry(id).or_insert_with(|| (Vec::new(), [x, y, x + 1, y + 1]));
        e.0.push(frame.depth[i]);
        e.1 = [e.1[0].min(x), e.1[1].min(y), e.1[2].max(x + 1), e.1[3].max(y + 1)];
    }
    let area_scale = (frame.width * frame.height) as f64 / (640.0 * 320.0);
    let min_px = ((cfg.min_pixels as f64 * area_scale).round() as usize).max(1);
    let ego_heading = scene.road.heading(scene.ego.s) + scene.ego.heading;
    let mut out = Vec::new();
    for (id, (mut depths, bbox)) in per {
        if depths.len() < min_px {
            continue;
        }
        let n = depths.len();
        let mid = n / 2;
        depths.select_nth_unstable_by(mid, f32::total_cmp);
        let depth_m = depths[mid] as f64;
        let silhouette = frame.silhouette_px.get(&id).copied().unwrap_or(n as u32).max(n as u32);
        let (label, state, track) = match id {
            TRAFFIC_LIGHT_ID => {
                let st = scene.control.and_then(|c| c.light_at(scene.time)).map(|s| match s {
                    LightState::Red => "red",
                    LightState::Yellow => "yellow",
                    LightState::Green => "green",
                });
                ("traffic_light".to_string(), st.map(str::to_string), None)
            }
            STOP_SIGN_ID => ("stop_sign".to_string(), None, None),
            _ => {
                let Some(a) = scene.agents.iter().find(|a| a.id == id) else { continue };
                let heading = scene.road.heading(a.s) + a.heading - ego_heading;
                let heading = heading.sin().atan2(heading.cos());
                (
                    a.class.as_str().to_string(),
                    None,
                    Some(Track {
                        speed_mps: a.speed,
                        heading_rad: heading,
                        lateral_speed_mps: a.lateral_speed,
                    }),
                )
            }
        };
        out.push(Detection {
            instance: id,
            label,
            score: 1.0,
            bbox,
            pixels: n as u32,
            depth_m,
            visible_fraction: n as f64 / silhouette as f64,
            state,
            track,
        });
    }
    out
}

fn map_prior(scene: &Scene, pose: &CameraPose) -> MapPrior {
    let road = &scene.road;
    let ego = &scene.ego;
    let mut lanes = Vec::new();
    let mut lane_ys: Vec<(i32, f64)> = (0..road.lanes).map(|l| (l as i32, road.lane_centre(l))).collect();
    if road.oncoming_lane {
        lane_ys.push((-1, road.oncoming_centre()));
    }
    for (index, yc) in lane_ys {
        // Every 5 m to 120 m: as far as the expert looks for a leader.
        let centre = (0..=24)
            .map(|k| {
                let (x, y) = road.to_world(ego.s + 5.0 * k as f64, yc);
                let c = pose.to_camera([x, y, 0.0]);
                [c[0], c[1]]
            })
            .collect();
        lanes.push(MapLane { index, width_m: LANE_WIDTH, centre });
    }
    let ahead = |s: f64| s - ego.s;
    MapPrior {
        lanes,
        ego_lane: ego_lane(road, ego),
        intersection_ahead_m: road.intersection.map(|i| ahead(i.near_edge_s())).filter(|d| *d > -30.0),
        intersection_end_m: road.intersection.map(|i| ahead(i.far_edge_s())).filter(|d| *d > -30.0),
        crosswalk_ahead_m: road.crosswalk_s.map(ahead).filter(|d| *d > -3.0),
        stop_line_ahead_m: scene.stop_line_s.map(ahead).filter(|d| *d > -1.0),
    }
}

/// Bearing beyond which the front camera does not see an agent's centre (the
/// truth's field-of-view test), rad.
const CAMERA_HALF_FOV: f64 = std::f64::consts::FRAC_PI_4 + 0.05;

/// Removes, at a frame's time, every agent in an adjacent same-direction lane
/// that the front camera cannot see but the side-lane facts would count:
/// beside or just behind the ego (within the `conditional` bound). The planner and the data engine see only the
/// front camera, so such an agent would decide `left` / `right` (and the
/// expert's lane change) from outside every input.
fn clear_blind_zones(scene: &mut Scene) {
    let road = &scene.road;
    let ego = scene.ego;
    let Some(ego_lane) = ego_lane(road, &ego) else { return };
    scene.agents.retain(|a| {
        let adjacent = road.lane_at(a.y).is_some_and(|l| l + 1 == ego_lane || l == ego_lane + 1);
        if !adjacent || a.heading.cos() < 0.0 {
            return true;
        }
        let rel = a.s - ego.s;
        let bearing = (a.y - ego.y).atan2(rel) - ego.heading;
        let unseen = rel <= 0.5 + a.length / 2.0 || bearing.abs() > CAMERA_HALF_FOV;
        !(unseen && rel > -SIDE_CONDITIONAL_BEHIND_M - a.length / 2.0)
    });
}

/// Re-plans under a tightened limit at most this many times per frame.
const MAX_REPLANS: usize = 3;

/// The expert's plan for the frame and the truth's facts for it.
///
/// The expert plans, the truth states the facts of that plan (regions follow
/// the planned path, `signal` whether it halts), and while the facts and the
/// plan break a scene rule the expert plans again under the limit the rule asks
/// for ([`PlanLimits::tighten`]). The limits stay in `state` for the steps to
/// the next frame, so the ego drives the plan that was logged.
fn plan_frame(
    scene: &Scene,
    state: &mut ExpertState,
    cfg: &GenConfig,
    visible: &dyn Fn(u16) -> Option<f64>,
) -> (Rollout, Truth) {
    // A stop zone beyond the horizon's reach is not yet a fact: the plan does not prepare for it.
    state.limits = PlanLimits {
        stop_zone_beyond_reach: stop_zone_beyond_reach(scene, &cfg.facts),
        ..PlanLimits::default()
    };
    let route_side = match scene.command {
        NavCommand::Left => Some(1),
        NavCommand::Right => Some(-1),
        _ => None,
    };
    let (mut roll, _, _) = rollout(scene, state, &cfg.expert, &cfg.actions);
    let mut facts = truth(scene, &roll, &cfg.facts, visible);
    for _ in 0..MAX_REPLANS {
        let broken = facts.violations(roll.action);
        if broken.is_empty() {
            break;
        }
        // Rules no limit can satisfy (`phantom_braking`, `right_of_way`) are left to the facts.
        let limits = broken
            .ids()
            .into_iter()
            .fold(state.limits, |limits, rule| limits.tighten(rule, route_side).unwrap_or(limits));
        if limits == state.limits {
            break;
        }
        state.limits = limits;
        (roll, _, _) = rollout(scene, state, &cfg.expert, &cfg.actions);
        facts = truth(scene, &roll, &cfg.facts, visible);
    }
    (roll, facts)
}

/// Generates the frames of scene `index`; `first_frame` is the global index of its first frame.
pub fn generate_clip(cfg: &GenConfig, index: u64, first_frame: u64, frames: usize) -> Vec<GeneratedFrame> {
    let seed = scene_seed(cfg.seed, index);
    let mut scene = generate(seed, preset_of(cfg, index));
    let mut state = ExpertState::default();
    let mut out = Vec::with_capacity(frames);
    for k in 0..frames {
        let id = frame_id(first_frame + k as u64);
        clear_blind_zones(&mut scene);
        let frame = render(&scene, &cfg.camera);
        let dets = detections(&frame, &scene, cfg);
        let visible = |aid: u16| dets.iter().find(|d| d.instance == aid).map(|d| d.visible_fraction);
        let (roll, truth) = plan_frame(&scene, &mut state, cfg, &visible);
        let pose = CameraPose::of_ego(&scene, &cfg.camera);
        let ego_future = roll
            .poses
            .iter()
            .map(|p| {
                let (x, y) = scene.road.to_world(p.s, p.y);
                let c = pose.to_camera([x, y, 0.0]);
                let heading = scene.road.heading(p.s) + p.heading
                    - (scene.road.heading(scene.ego.s) + scene.ego.heading);
                FuturePose { t: p.t, x: c[0], y: c[1], heading, speed: p.speed }
            })
            .collect();
        let c = &scene.conditions;
        let priors = Priors {
            id: id.clone(),
            image: format!("images/{id}.png"),
            mask: format!("masks/{id}.png"),
            depth: cfg.write_depth.then(|| format!("depth/{id}.png")),
            camera: cfg.camera,
            detections: dets,
            map: map_prior(&scene, &pose),
            tags: Tags {
                weather: serde_json::to_value(c.weather)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                lighting: serde_json::to_value(c.lighting)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                visibility_m: c.visibility_m.min(1e9),
            },
            ego_future,
        };
        let scene_line = SceneLine {
            id: id.clone(),
            image: priors.image.clone(),
            ego: EgoLine {
                speed_mps: scene.ego.speed,
                accel_mps2: scene.ego.accel,
                yaw_rate_rps: scene.ego.yaw_rate,
            },
            command: scene.command.as_str().to_string(),
        };
        let world = WorldLine { id, seed, clip_frame: k, scene: scene.clone(), rollout: roll, truth };
        out.push(GeneratedFrame { scene_line, priors, world, frame });
        let steps = (CLIP_STRIDE_S / DT).round() as usize;
        for _ in 0..steps {
            step(&mut scene, &mut state, &cfg.expert, DT);
        }
    }
    out
}

/// Writes a PNG with the strongest compression (the shipped set must stay small).
/// 16-bit samples are passed in native byte order (the encoder swaps them).
fn save_png(
    path: &Path,
    bytes: &[u8],
    width: u32,
    height: u32,
    colour: image::ExtendedColorType,
) -> Result<(), DatasetError> {
    use image::ImageEncoder as _;
    let file = File::create(path).map_err(io(path))?;
    let encoder = image::codecs::png::PngEncoder::new_with_quality(
        BufWriter::new(file),
        image::codecs::png::CompressionType::Best,
        image::codecs::png::FilterType::Adaptive,
    );
    encoder
        .write_image(bytes, width, height, colour)
        .map_err(|source| DatasetError::Image { path: path.to_path_buf(), source })
}

/// Streams generated frames into a folder.
pub struct DatasetWriter {
    dir: PathBuf,
    scenes: BufWriter<File>,
    priors: BufWriter<File>,
    world: BufWriter<File>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_path_buf(), source }
}

impl DatasetWriter {
    /// Creates the folder layout (truncating existing jsonl files).
    pub fn create(dir: &Path) -> Result<Self, DatasetError> {
        for sub in ["images", "masks", "depth", "classes"] {
            let p = dir.join(sub);
            fs::create_dir_all(&p).map_err(io(&p))?;
        }
        let open = |name: &str| -> Result<BufWriter<File>, DatasetError> {
            let p = dir.join(name);
            File::create(&p).map(BufWriter::new).map_err(io(&p))
        };
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            scenes: open("scenes.jsonl")?,
            priors: open("priors.jsonl")?,
            world: open("world.jsonl")?,
        })
    }

    /// Reopens a folder an earlier, interrupted run of the same settings wrote, to go on
    /// after its last whole group of `group` frames (a clip: frames of one scene come
    /// from one rollout, so a scene is written whole or again). Each jsonl file is cut
    /// after the line of that frame (a line cut mid-write goes with it) and appended to;
    /// the frames' PNGs past it are overwritten when those frames are written again.
    /// Returns the writer and the frames kept.
    pub fn resume(dir: &Path, group: u64) -> Result<(Self, u64), DatasetError> {
        let names = ["scenes.jsonl", "priors.jsonl", "world.jsonl"];
        let mut ends: Vec<Vec<u64>> = Vec::with_capacity(names.len());
        for name in names {
            let p = dir.join(name);
            let bytes = fs::read(&p).map_err(io(&p))?;
            ends.push(
                bytes.iter().enumerate().filter(|(_, &b)| b == b'\n').map(|(i, _)| i as u64 + 1).collect(),
            );
        }
        let whole = ends.iter().map(Vec::len).min().unwrap_or(0) as u64;
        let keep = whole - whole % group.max(1);
        let open = |name: &str, lines: &[u64]| -> Result<BufWriter<File>, DatasetError> {
            let p = dir.join(name);
            let file = fs::OpenOptions::new().write(true).open(&p).map_err(io(&p))?;
            let len = if keep == 0 { 0 } else { lines[keep as usize - 1] };
            file.set_len(len).map_err(io(&p))?;
            drop(file);
            fs::OpenOptions::new().append(true).open(&p).map(BufWriter::new).map_err(io(&p))
        };
        for sub in ["images", "masks", "depth", "classes"] {
            let p = dir.join(sub);
            fs::create_dir_all(&p).map_err(io(&p))?;
        }
        let writer = DatasetWriter {
            dir: dir.to_path_buf(),
            scenes: open(names[0], &ends[0])?,
            priors: open(names[1], &ends[1])?,
            world: open(names[2], &ends[2])?,
        };
        Ok((writer, keep))
    }

    /// Writes one frame: four PNGs (three without depth) and three jsonl lines.
    pub fn write(&mut self, g: &GeneratedFrame) -> Result<(), DatasetError> {
        let f = &g.frame;
        let img = self.dir.join(&g.priors.image);
        save_png(&img, &f.rgb, f.width, f.height, image::ExtendedColorType::Rgb8)?;
        let mask = self.dir.join(&g.priors.mask);
        let bytes: Vec<u8> = f.instance.iter().flat_map(|v| v.to_ne_bytes()).collect();
        save_png(&mask, &bytes, f.width, f.height, image::ExtendedColorType::L16)?;
        if let Some(depth) = &g.priors.depth {
            let depth = self.dir.join(depth);
            let bytes: Vec<u8> =
                f.depth.iter().map(|&d| depth_code(d)).flat_map(|v| v.to_ne_bytes()).collect();
            save_png(&depth, &bytes, f.width, f.height, image::ExtendedColorType::L16)?;
        }
        let classes = self.dir.join(class_map_path(&g.priors.id));
        let bytes: Vec<u8> = f.class.iter().map(|&c| c as u8).collect();
        save_png(&classes, &bytes, f.width, f.height, image::ExtendedColorType::L8)?;
        let line = |w: &mut BufWriter<File>, name: &str, v: &dyn erased::Json| -> Result<(), DatasetError> {
            let p = self.dir.join(name);
            w.write_all(v.json().as_bytes()).and_then(|_| w.write_all(b"\n")).map_err(io(&p))
        };
        line(&mut self.scenes, "scenes.jsonl", &g.scene_line)?;
        line(&mut self.priors, "priors.jsonl", &g.priors)?;
        line(&mut self.world, "world.jsonl", &g.world)?;
        Ok(())
    }

    /// Flushes the jsonl files.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        for (w, name) in [
            (&mut self.scenes, "scenes.jsonl"),
            (&mut self.priors, "priors.jsonl"),
            (&mut self.world, "world.jsonl"),
        ] {
            let p = self.dir.join(name);
            w.flush().map_err(io(&p))?;
        }
        Ok(())
    }
}

/// A depth as stored in `depth/`: centimetres, [`SKY_DEPTH_CODE`] for sky.
fn depth_code(d: f32) -> u16 {
    if d.is_finite() {
        (d * 100.0).round().min(65534.0) as u16
    } else {
        SKY_DEPTH_CODE
    }
}

/// The stored depth of a pixel that sees no surface.
pub const SKY_DEPTH_CODE: u16 = u16::MAX;

/// The semantic class map of frame `id`, relative to the dataset folder.
pub fn class_map_path(id: &str) -> String {
    format!("classes/{id}.png")
}

mod erased {
    /// A value that serialises to one JSON line.
    pub trait Json {
        fn json(&self) -> String;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> String {
            serde_json::to_string(self).expect("plain data serialises")
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_slows_for_a_standing_cyclist_its_facts_state() {
        // IDM alone keeps closing on a standing cyclist 22 m ahead at 3 m/s; the
        // facts put it on the path, so `vulnerable_user` demands slowing down.
        let mut scene = crate::sim::tests_support::empty_scene(1, 3.0);
        let mut cyclist = crate::sim::tests_support::obstacle(1, 22.0, 0.0);
        cyclist.class = dualpath_scot::ObjectClass::Cyclist;
        scene.agents.push(cyclist);
        let cfg = GenConfig::default();
        let (plain, _, _) = rollout(&scene, &ExpertState::default(), &cfg.expert, &cfg.actions);
        let plain_facts = truth(&scene, &plain, &cfg.facts, &|_| Some(1.0));
        assert!(!plain_facts.violations(plain.action).is_empty(), "the plain IDM plan breaks a rule");
        let mut state = ExpertState::default();
        let (plan, facts) = plan_frame(&scene, &mut state, &cfg, &|_| Some(1.0));
        assert!(facts.violations(plan.action).is_empty(), "{:?}", facts.violations(plan.action).ids());
        assert!(matches!(
            plan.action.longitudinal,
            dualpath_scot::Longitudinal::Decelerate | dualpath_scot::Longitudinal::Stop
        ));
        assert!(state.limits.max_accel.is_some(), "the limit stays for the steps to the next frame");
    }

    #[test]
    fn blind_zone_agents_are_cleared_and_visible_ones_kept() {
        let mut scene = crate::sim::tests_support::empty_scene(2, 10.0);
        let left = scene.road.lane_centre(1);
        let car = |id, s| {
            let mut a = crate::sim::tests_support::obstacle(id, s, left);
            a.class = dualpath_scot::ObjectClass::Vehicle;
            a.length = 4.5;
            a
        };
        scene.agents = vec![car(1, -5.0), car(2, 2.0), car(3, 25.0), car(4, -40.0)];
        clear_blind_zones(&mut scene);
        let ids: Vec<u16> = scene.agents.iter().map(|a| a.id).collect();
        assert_eq!(ids, vec![3, 4], "beside and just behind go; ahead in view and far behind stay");
    }

    #[test]
    fn clip_frames_are_consistent_and_deterministic() {
        let cfg = GenConfig { camera: Camera::with_size(160, 80), ..GenConfig::default() };
        let a = generate_clip(&cfg, 4, 0, 2);
        let b = generate_clip(&cfg, 4, 0, 2);
        assert_eq!(a.len(), 2);
        assert_eq!(a[0].priors, b[0].priors);
        assert_eq!(a[0].frame.rgb, b[0].frame.rgb);
        assert_eq!(a[1].world.seed, a[0].world.seed);
        assert!((a[1].world.scene.time - 1.5).abs() < 1e-6);
        assert_eq!(a[0].priors.ego_future.len(), 9);
        // Every detection's mask pixels are in its box.
        let f = &a[0].frame;
        for d in &a[0].priors.detections {
            let n = f.instance.iter().enumerate().filter(|(i, &id)| {
                let (x, y) = ((i % 160) as u32, (i / 160) as u32);
                id == d.instance && x >= d.bbox[0] && x < d.bbox[2] && y >= d.bbox[1] && y < d.bbox[3]
            });
            assert_eq!(n.count() as u32, d.pixels);
        }
    }

    #[test]
    fn a_resumed_folder_goes_on_after_its_last_whole_clip_and_ends_as_one_run_would() {
        let base = std::env::temp_dir().join(format!("dualpath-world-resume-{}", std::process::id()));
        let (once, twice) = (base.join("once"), base.join("twice"));
        let cfg = GenConfig { camera: Camera::with_size(64, 32), ..GenConfig::default() };
        let clips: Vec<Vec<GeneratedFrame>> = (0..3).map(|i| generate_clip(&cfg, i, i * 3, 3)).collect();
        let mut w = DatasetWriter::create(&once).unwrap();
        clips.iter().flatten().try_for_each(|g| w.write(g)).unwrap();
        w.finish().unwrap();
        // An interrupted run: four whole frames, then half of the fifth's scenes line.
        let mut w = DatasetWriter::create(&twice).unwrap();
        clips.iter().flatten().take(4).try_for_each(|g| w.write(g)).unwrap();
        w.finish().unwrap();
        let mut f = fs::OpenOptions::new().append(true).open(twice.join("scenes.jsonl")).unwrap();
        f.write_all(b"{\"id\":\"f0000").unwrap();
        let (mut w, kept) = DatasetWriter::resume(&twice, 3).unwrap();
        assert_eq!(kept, 3, "the second clip was not whole");
        clips.iter().flatten().skip(kept as usize).try_for_each(|g| w.write(g)).unwrap();
        w.finish().unwrap();
        for name in ["scenes.jsonl", "priors.jsonl", "world.jsonl"] {
            assert_eq!(fs::read(once.join(name)).unwrap(), fs::read(twice.join(name)).unwrap(), "{name}");
        }
        fs::remove_dir_all(&base).ok();
    }

    #[test]
    fn writer_writes_the_replay_layout() {
        let dir = std::env::temp_dir().join(format!("dualpath-world-test-{}", std::process::id()));
        let cfg = GenConfig { camera: Camera::with_size(64, 32), ..GenConfig::default() };
        let mut w = DatasetWriter::create(&dir).unwrap();
        for g in generate_clip(&cfg, 0, 0, 2) {
            w.write(&g).unwrap();
        }
        w.finish().unwrap();
        let scenes = fs::read_to_string(dir.join("scenes.jsonl")).unwrap();
        assert_eq!(scenes.lines().count(), 2);
        let first: SceneLine = serde_json::from_str(scenes.lines().next().unwrap()).unwrap();
        assert_eq!(first.id, "f000000");
        let img = image::open(dir.join(&first.image)).unwrap();
        assert_eq!((img.width(), img.height()), (64, 32));
        let mask = image::open(dir.join("masks/f000000.png")).unwrap();
        assert!(matches!(mask, image::DynamicImage::ImageLuma16(_)));
        fs::remove_dir_all(&dir).unwrap();
    }
}
