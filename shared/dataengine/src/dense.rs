//! Dense per-visual-token targets: what each token of the planner's vision tower
//! sees, from the renderer's maps and the world's truth.
//!
//! The perception stage of training (docs/training.md) supervises every token of the
//! vision tower, on the merger's output and on each DeepStack level, with these
//! targets. They are training targets, never part of an annotation: like the
//! per-frame perception facts they come from `world.jsonl`, which the engine's
//! annotation does not read.
//!
//! Per token, over the input pixels whose centres land in it ([`TokenMap`], made by
//! the planner's own preprocessor geometry):
//! - `class`: the class of its object, the agent, light or stop sign that covers
//!   the most of its pixels if that is at least one in [`OBJECT_SHARE_INVERSE`],
//!   else the most frequent [`SemanticClass`] of its pixels;
//! - `light`: the lit lamp of the traffic light when any of its pixels shows the
//!   light's housing, else `none`;
//! - `depth`: the bin of the median depth of its object's pixels, or of all its
//!   pixels without one ([`DEPTH_EDGES_M`], `sky` above the last bin);
//! - `ego_path`: whether most of its pixels lie in the ego path: road-level points
//!   (under [`EGO_PATH_HEIGHT_M`]) within the expert plan's corridor up to
//!   [`ego_path_reach`] ahead, or an object the truth places in `ego_path`;
//! - `motion`: the motion class of its object when that is an agent, else `none`.
//!
//! The format on disk (safetensors shards and an `index.json`) is in
//! docs/dense-targets.md.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use dualpath_scot::{Motion, Region};
use dualpath_world::dataset::WorldLine;
use dualpath_world::facts::{motion_class, path_y_at, FactThresholds, CURRENT_LANE_RANGE_M};
use dualpath_world::render::{shown_light, Camera, Pose, SemanticClass, STOP_SIGN_ID, TRAFFIC_LIGHT_ID};
use dualpath_world::scene::LightState;
use serde::{Deserialize, Serialize};

/// The `format` of a targets index.
pub const FORMAT: &str = "dualpath-dense-targets";
/// The version of the format this code writes and reads.
pub const VERSION: u32 = 1;

/// Upper edges of the depth bins, m; a finite depth at or past the last is `80m+`.
pub const DEPTH_EDGES_M: [f32; 5] = [5.0, 10.0, 20.0, 40.0, 80.0];
/// The depth bins' names, nearest first, `sky` (no surface) last.
pub const DEPTH_NAMES: [&str; 7] = ["0-5m", "5-10m", "10-20m", "20-40m", "40-80m", "80m+", "sky"];
/// The light field's names: `none` on tokens without the light, then the lit lamp.
pub const LIGHT_NAMES: [&str; 4] = ["none", "red", "yellow", "green"];
/// The ego-path field's names.
pub const EGO_PATH_NAMES: [&str; 2] = ["no", "yes"];
/// Points higher than this above the road are never in the ego path (the light's
/// housing hangs over the lane), m.
pub const EGO_PATH_HEIGHT_M: f64 = 2.5;

/// An object (an agent, the light, the stop sign) that covers at least one pixel in
/// this many of a token is the token's object: small far objects are what the
/// planner must learn to see, so they win over the road around them.
pub const OBJECT_SHARE_INVERSE: u32 = 8;

/// The fields of a token, in the order they are stored.
pub const FIELDS: [&str; 5] = ["class", "light", "depth", "ego_path", "motion"];

/// Every field's value names, index = stored value.
pub fn field_names() -> BTreeMap<&'static str, Vec<&'static str>> {
    let mut motion = vec!["none"];
    motion.extend_from_slice(Motion::NAMES);
    BTreeMap::from([
        ("class", SemanticClass::ALL.iter().map(|c| c.as_str()).collect()),
        ("light", LIGHT_NAMES.to_vec()),
        ("depth", DEPTH_NAMES.to_vec()),
        ("ego_path", EGO_PATH_NAMES.to_vec()),
        ("motion", motion),
    ])
}

/// How far ahead the ego path reaches: the current lane's range, or the plan's 4 s
/// extent when it goes further, m.
pub fn ego_path_reach(world: &WorldLine) -> f64 {
    let ego_s = world.scene.ego.s;
    world.rollout.poses.last().map_or(0.0, |p| p.s - ego_s).max(CURRENT_LANE_RANGE_M)
}

/// Which token each input pixel lands in (row-major over the image).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenMap {
    width: u32,
    height: u32,
    tokens: usize,
    of_pixel: Vec<u32>,
}

impl TokenMap {
    /// A map of a `width x height` image onto `tokens` tokens; `of_pixel` holds one
    /// token index per pixel (for the planner, the preprocessor's
    /// `TokenGrid::pixel_tokens`).
    pub fn new(width: u32, height: u32, tokens: usize, of_pixel: Vec<u32>) -> Result<Self, String> {
        let n = width as usize * height as usize;
        if of_pixel.len() != n {
            return Err(format!("{} pixel entries for a {width}x{height} image", of_pixel.len()));
        }
        if let Some(bad) = of_pixel.iter().position(|&t| t as usize >= tokens) {
            return Err(format!("pixel {bad} maps to token {} of {tokens}", of_pixel[bad]));
        }
        Ok(TokenMap { width, height, tokens, of_pixel })
    }

    /// Tokens of the image.
    pub fn tokens(&self) -> usize {
        self.tokens
    }
}

/// The per-pixel maps of one frame the targets are made from.
#[derive(Debug, Clone, Copy)]
pub struct FrameMaps<'a> {
    /// Instance id per pixel (`masks/`).
    pub instance: &'a [u16],
    /// Depth along the optical axis per pixel, m, infinite for sky (`depth/`).
    pub depth: &'a [f32],
    /// Semantic class per pixel (`classes/`).
    pub class: &'a [SemanticClass],
}

/// One frame's targets, one value per token and field ([`field_names`] names them).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TokenTargets {
    /// Most frequent semantic class.
    pub class: Vec<u8>,
    /// Lit lamp where the light's housing is seen.
    pub light: Vec<u8>,
    /// Median depth bin.
    pub depth: Vec<u8>,
    /// Most pixels in the ego path.
    pub ego_path: Vec<u8>,
    /// Motion class of the dominant agent, plus one; 0 without one.
    pub motion: Vec<u8>,
}

impl TokenTargets {
    /// The fields in [`FIELDS`] order.
    pub fn fields(&self) -> [&[u8]; 5] {
        [&self.class, &self.light, &self.depth, &self.ego_path, &self.motion]
    }
}

fn depth_bin(d: f32) -> usize {
    if !d.is_finite() {
        return DEPTH_NAMES.len() - 1;
    }
    DEPTH_EDGES_M.iter().position(|&edge| d < edge).unwrap_or(DEPTH_EDGES_M.len())
}

/// The targets of one frame. `camera` is the frame's camera (its priors line); the maps
/// must be of its size, which `map` must be made for.
pub fn token_targets(
    maps: FrameMaps,
    world: &WorldLine,
    camera: &Camera,
    map: &TokenMap,
    th: &FactThresholds,
) -> Result<TokenTargets, String> {
    let n = map.width as usize * map.height as usize;
    if (camera.width, camera.height) != (map.width, map.height) {
        return Err(format!(
            "the camera is {}x{}, the token map is for {}x{}",
            camera.width, camera.height, map.width, map.height
        ));
    }
    for (name, len) in
        [("instance", maps.instance.len()), ("depth", maps.depth.len()), ("class", maps.class.len())]
    {
        if len != n {
            return Err(format!("the {name} map has {len} pixels, the image {n}"));
        }
    }
    let scene = &world.scene;
    let ego = &scene.ego;
    let pose = Pose::of_ego(scene, camera);
    let origin = pose.origin();
    let poses = &world.rollout.poses;
    let reach = ego_path_reach(world);
    let half = th.corridor_half_width_m;
    let agents: HashMap<u16, &dualpath_world::scene::Agent> =
        scene.agents.iter().map(|a| (a.id, a)).collect();
    let on_path: HashMap<u16, bool> =
        world.truth.objects.iter().map(|o| (o.instance, o.region == Region::EgoPath)).collect();
    let lit = match shown_light(scene) {
        None => 0,
        Some(LightState::Red) => 1,
        Some(LightState::Yellow) => 2,
        Some(LightState::Green) => 3,
    };

    let t = map.tokens;
    let classes = SemanticClass::ALL.len();
    let mut class_count = vec![0u32; t * classes];
    let mut path = vec![0u32; t];
    let mut light = vec![false; t];
    // Per token and instance: pixels and their depth bins (a token's own are their sums).
    let mut instance_count: Vec<HashMap<u16, (u32, [u32; DEPTH_NAMES.len()])>> = vec![HashMap::new(); t];
    let w = map.width as usize;
    for i in 0..n {
        let token = map.of_pixel[i] as usize;
        let (id, d) = (maps.instance[i], maps.depth[i]);
        class_count[token * classes + maps.class[i] as usize] += 1;
        let seen = instance_count[token].entry(id).or_insert((0, [0; DEPTH_NAMES.len()]));
        seen.0 += 1;
        seen.1[depth_bin(d)] += 1;
        light[token] |= id == TRAFFIC_LIGHT_ID;
        let in_path = if agents.contains_key(&id) {
            on_path.get(&id).copied().unwrap_or(false)
        } else if d.is_finite() {
            // Back-project the pixel centre.
            let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
            let dir = pose.dir_to_world(camera.unproject(u, v, d as f64));
            let (x, y, z) = (origin[0] + dir[0], origin[1] + dir[1], origin[2] + dir[2]);
            let (s, lateral) = scene.road.to_road(x, y);
            let ahead = s - ego.s;
            z < EGO_PATH_HEIGHT_M
                && ahead > 0.0
                && ahead <= reach
                && (lateral - path_y_at(poses, s)).abs() < half
        } else {
            false
        };
        path[token] += u32::from(in_path);
    }

    let argmax = |counts: &[u32]| {
        let mut best = 0;
        for (j, &c) in counts.iter().enumerate() {
            if c > counts[best] {
                best = j;
            }
        }
        best as u8
    };
    let mut out = TokenTargets::default();
    for k in 0..t {
        let (pixels, all_bins) =
            instance_count[k].values().fold((0, [0; DEPTH_NAMES.len()]), |(n, mut bins), seen| {
                for (b, c) in bins.iter_mut().zip(seen.1) {
                    *b += c;
                }
                (n + seen.0, bins)
            });
        // The object that covers the most of the token, when it covers enough of it.
        let dominant = instance_count[k]
            .iter()
            .filter(|(&id, _)| id != 0)
            .max_by(|a, b| a.1 .0.cmp(&b.1 .0).then(b.0.cmp(a.0)))
            .filter(|(_, seen)| seen.0 * OBJECT_SHARE_INVERSE >= pixels)
            .map(|(&id, seen)| (id, seen));
        let object_class = dominant.and_then(|(id, _)| match id {
            TRAFFIC_LIGHT_ID => Some(SemanticClass::TrafficLight),
            STOP_SIGN_ID => Some(SemanticClass::StopSign),
            id => agents.get(&id).map(|a| SemanticClass::of_object(a.class)),
        });
        out.class.push(
            object_class.map_or_else(|| argmax(&class_count[k * classes..(k + 1) * classes]), |c| c as u8),
        );
        out.light.push(if light[k] { lit } else { 0 });
        // The depth of its object where it has one, else of all its pixels.
        let (bins, counted) = match dominant {
            Some((_, (count, bins))) => (bins, *count),
            None => (&all_bins, pixels),
        };
        let mut below = 0;
        let median = bins
            .iter()
            .position(|&c| {
                below += c;
                2 * below >= counted.max(1)
            })
            .unwrap_or(DEPTH_NAMES.len() - 1);
        out.depth.push(median as u8);
        out.ego_path.push(u8::from(2 * path[k] > pixels));
        let motion = dominant.and_then(|(id, _)| agents.get(&id)).map_or(0, |a| {
            motion_class(th, a.speed, a.heading, a.lateral_speed, a.y - ego.y).index() as u8 + 1
        });
        out.motion.push(motion);
    }
    Ok(out)
}

/// The geometry a targets folder was made for, as its `index.json` states it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Geometry {
    /// Input image size.
    pub image: Size,
    /// Size after the preprocessor's resize.
    pub resized: Size,
    /// Patch side, resized pixels.
    pub patch_size: usize,
    /// Patches merged per side into a token.
    pub merge_size: usize,
    /// The patch grid `(t, h, w)`, as `image_grid_thw`.
    pub grid_thw: [usize; 3],
    /// The token grid.
    pub tokens: TokenCount,
    /// The processor's lower pixel bound.
    pub min_pixels: usize,
    /// The processor's upper pixel bound.
    pub max_pixels: usize,
}

/// A width and a height, px.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Size {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
}

/// The token grid's rows, columns and count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TokenCount {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Rows x columns.
    pub count: usize,
}

/// One shard as the index lists it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name within the folder.
    pub file: String,
    /// Frames it holds.
    pub frames: usize,
}

/// A targets folder's `index.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Index {
    /// Always [`FORMAT`].
    pub format: String,
    /// The format version, [`VERSION`].
    pub version: u32,
    /// The geometry the targets were made for.
    #[serde(flatten)]
    pub geometry: Geometry,
    /// Every field's value names, index = stored value.
    pub fields: BTreeMap<String, Vec<String>>,
    /// Frames in all shards.
    pub frames: usize,
    /// The shards, in frame order.
    pub shards: Vec<ShardEntry>,
}

/// Errors of reading or writing a shard, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a targets shard of this format.
    #[error("{path}: {reason}")]
    Format {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// One shard's frames: ids and targets, row `i` of every field is frame `ids[i]`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Shard {
    /// Frame ids, in row order.
    pub ids: Vec<String>,
    /// Tokens per frame.
    pub tokens: usize,
    /// Per field ([`FIELDS`] order), `ids.len() x tokens` values, row-major.
    pub fields: [Vec<u8>; 5],
}

impl Shard {
    /// An empty shard of frames with `tokens` tokens.
    pub fn new(tokens: usize) -> Self {
        Shard { tokens, ..Shard::default() }
    }

    /// Appends one frame.
    pub fn push(&mut self, id: &str, targets: &TokenTargets) {
        self.ids.push(id.to_string());
        for (field, values) in self.fields.iter_mut().zip(targets.fields()) {
            field.extend_from_slice(values);
        }
    }

    /// Writes the shard as safetensors: one `u8` tensor `[frames, tokens]` per field,
    /// the ids as the `ids` metadata (a JSON array). The file appears whole or not at
    /// all (written beside it, then renamed).
    pub fn write(&self, path: &Path) -> Result<(), ShardError> {
        use safetensors::tensor::{Dtype, TensorView};
        let io = |source| ShardError::Io { path: path.to_path_buf(), source };
        let shape = vec![self.ids.len(), self.tokens];
        let views: Vec<(&str, TensorView)> = FIELDS
            .iter()
            .zip(&self.fields)
            .map(|(name, data)| {
                TensorView::new(Dtype::U8, shape.clone(), data)
                    .map(|v| (*name, v))
                    .map_err(|e| ShardError::Format { path: path.to_path_buf(), reason: e.to_string() })
            })
            .collect::<Result<_, _>>()?;
        let metadata = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("version".to_string(), VERSION.to_string()),
            ("ids".to_string(), serde_json::to_string(&self.ids).expect("strings serialise")),
        ]);
        let bytes = safetensors::tensor::serialize(views, Some(metadata))
            .map_err(|e| ShardError::Format { path: path.to_path_buf(), reason: e.to_string() })?;
        let partial = path.with_extension("safetensors.partial");
        std::fs::write(&partial, bytes).map_err(io)?;
        std::fs::rename(&partial, path).map_err(io)
    }

    /// Reads a shard [`Shard::write`] wrote, checking its format, version and shapes.
    pub fn read(path: &Path) -> Result<Self, ShardError> {
        let bad = |reason: String| ShardError::Format { path: path.to_path_buf(), reason };
        let bytes =
            std::fs::read(path).map_err(|source| ShardError::Io { path: path.to_path_buf(), source })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some(FORMAT) {
            return Err(bad(format!("metadata format is {:?}, expected {FORMAT:?}", meta.get("format"))));
        }
        if meta.get("version").map(String::as_str) != Some(VERSION.to_string().as_str()) {
            return Err(bad(format!("metadata version is {:?}, this reads {VERSION}", meta.get("version"))));
        }
        let ids: Vec<String> = serde_json::from_str(meta.get("ids").map_or("", String::as_str))
            .map_err(|e| bad(format!("metadata ids: {e}")))?;
        let tensors = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let mut shard = Shard { ids, ..Shard::default() };
        for (k, name) in FIELDS.iter().enumerate() {
            let view = tensors.tensor(name).map_err(|e| bad(format!("tensor {name}: {e}")))?;
            let shape = view.shape();
            if view.dtype() != safetensors::Dtype::U8 || shape.len() != 2 || shape[0] != shard.ids.len() {
                return Err(bad(format!(
                    "tensor {name} is {:?} {shape:?}, expected U8 [{}, tokens]",
                    view.dtype(),
                    shard.ids.len()
                )));
            }
            if k > 0 && shape[1] != shard.tokens {
                return Err(bad(format!(
                    "tensor {name} has {} tokens, class has {}",
                    shape[1], shard.tokens
                )));
            }
            shard.tokens = shape[1];
            shard.fields[k] = view.data().to_vec();
        }
        Ok(shard)
    }

    /// Frame `i`'s values of field `k` ([`FIELDS`] order).
    pub fn row(&self, k: usize, i: usize) -> &[u8] {
        &self.fields[k][i * self.tokens..(i + 1) * self.tokens]
    }
}

/// How [`write_folder`] shards and parallelises.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FolderOptions {
    /// Frames per shard.
    pub shard_frames: usize,
    /// Worker threads.
    pub jobs: usize,
}

/// What [`write_folder`] did.
#[derive(Debug, Default)]
pub struct FolderReport {
    /// Frames whose targets were computed in this run.
    pub computed: usize,
    /// Frames of shards an earlier run had completed, kept as they were.
    pub kept: usize,
    /// Frames left out, each with why (its maps could not be read, it has no truth,
    /// or its camera is not the geometry's).
    pub skipped: Vec<String>,
    /// Shards in the folder.
    pub shards: usize,
    /// Computed frames by (whether a traffic control, the light's housing or the stop
    /// sign, shows on any pixel, the truth's `signal` fact): the signal is stated by its
    /// rule (the control at the next stop line within reach, red and stop sign only
    /// while the plan halts), not by what is seen, and this says how often the two part.
    pub control_in_view: BTreeMap<(bool, String), usize>,
}

/// Errors that stop [`write_folder`], naming the file.
#[derive(Debug, thiserror::Error)]
pub enum FolderError {
    /// A shard could not be read or written.
    #[error(transparent)]
    Shard(#[from] ShardError),
    /// The index could not be read or written, or is for other targets.
    #[error("{path}: {reason}")]
    Index {
        /// The index file.
        path: std::path::PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The index file of a targets folder.
pub fn index_path(out: &Path) -> std::path::PathBuf {
    out.join("index.json")
}

/// Reads a targets folder's index, checking its format and version.
pub fn read_index(out: &Path) -> Result<Index, FolderError> {
    let path = index_path(out);
    let bad = |reason: String| FolderError::Index { path: path.clone(), reason };
    let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
    let index: Index = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
    if index.format != FORMAT || index.version != VERSION {
        return Err(bad(format!(
            "format {:?} version {}, this reads {FORMAT:?} version {VERSION}",
            index.format, index.version
        )));
    }
    Ok(index)
}

fn write_index(out: &Path, index: &Index) -> Result<(), FolderError> {
    let path = index_path(out);
    let bad = |e: std::io::Error| FolderError::Index { path: path.clone(), reason: e.to_string() };
    let partial = out.join("index.json.partial");
    let text = serde_json::to_string_pretty(index).expect("plain data serialises");
    std::fs::write(&partial, text + "\n").map_err(bad)?;
    std::fs::rename(&partial, &path).map_err(bad)
}

/// One frame's targets and what the folder's report counts of it.
struct Computed {
    targets: TokenTargets,
    control_in_view: bool,
    signal: String,
}

fn frame_targets(
    data: &Path,
    sample: &crate::input::Sample,
    map: &TokenMap,
    th: &FactThresholds,
) -> Result<Computed, String> {
    let p = &sample.priors;
    let Some(world) = &sample.world else { return Err(format!("frame {}: no world.jsonl line", p.id)) };
    if (p.camera.width, p.camera.height) != (map.width, map.height) {
        return Err(format!(
            "frame {}: the camera is {}x{}, the targets are for {}x{}",
            p.id, p.camera.width, p.camera.height, map.width, map.height
        ));
    }
    let (w, h) = (p.camera.width, p.camera.height);
    let instance = crate::input::read_mask(&data.join(&p.mask), w, h).map_err(|e| e.to_string())?;
    let depth_rel =
        p.depth.as_ref().ok_or_else(|| format!("frame {}: no depth map (made with --no-depth)", p.id))?;
    let depth = crate::input::read_depth(&data.join(depth_rel), w, h).map_err(|e| e.to_string())?;
    let class_path = data.join(dualpath_world::dataset::class_map_path(&p.id));
    let class = crate::input::read_class_map(&class_path, w, h).map_err(|e| e.to_string())?;
    let maps = FrameMaps { instance: &instance, depth: &depth, class: &class };
    let targets =
        token_targets(maps, world, &p.camera, map, th).map_err(|e| format!("frame {}: {e}", p.id))?;
    let in_view = class.iter().any(|&c| matches!(c, SemanticClass::TrafficLight | SemanticClass::StopSign));
    Ok(Computed {
        targets,
        control_in_view: in_view,
        signal: world.truth.environment.signal.as_str().to_string(),
    })
}

/// Writes the targets of every frame of a dataset folder into `out` (created): shards
/// of `opts.shard_frames` frames in dataset order and `index.json`, rewritten after
/// each shard so an interrupted run leaves a readable folder. Rerun on the same folder
/// it keeps every shard whose frames are already those of its place and computes the
/// rest. `progress` is called with the frames of each finished shard.
pub fn write_folder(
    dataset: &crate::input::Dataset,
    data: &Path,
    out: &Path,
    geometry: &Geometry,
    map: &TokenMap,
    opts: FolderOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<FolderReport, FolderError> {
    let th = FactThresholds::default();
    let shard_frames = opts.shard_frames.max(1);
    let jobs = opts.jobs.max(1);
    std::fs::create_dir_all(out)
        .map_err(|e| FolderError::Index { path: out.to_path_buf(), reason: e.to_string() })?;
    if index_path(out).exists() {
        let earlier = read_index(out)?;
        if earlier.geometry != *geometry {
            return Err(FolderError::Index {
                path: index_path(out),
                reason: format!(
                    "made for another geometry ({} tokens at max_pixels {}), not {} at {}; \
                     write these targets to another folder",
                    earlier.geometry.tokens.count,
                    earlier.geometry.max_pixels,
                    geometry.tokens.count,
                    geometry.max_pixels
                ),
            });
        }
    }
    let mut report = FolderReport::default();
    let mut index = Index {
        format: FORMAT.into(),
        version: VERSION,
        geometry: geometry.clone(),
        fields: field_names()
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.into_iter().map(str::to_string).collect()))
            .collect(),
        frames: 0,
        shards: Vec::new(),
    };
    let n = dataset.len();
    for (k, first) in (0..n).step_by(shard_frames).enumerate() {
        let range = first..(first + shard_frames).min(n);
        let file = format!("shard-{k:05}.safetensors");
        let path = out.join(&file);
        let wanted: Vec<&str> = range.clone().map(|i| dataset.id(i)).collect();
        let kept = Shard::read(&path).ok().filter(|s| s.tokens == map.tokens && s.ids == wanted);
        let frames = if let Some(shard) = kept {
            report.kept += shard.ids.len();
            shard.ids.len()
        } else {
            let results: Vec<(usize, Result<Computed, String>)> = std::thread::scope(|scope| {
                let workers: Vec<_> = (0..jobs)
                    .map(|j| {
                        let range = range.clone();
                        let th = &th;
                        scope.spawn(move || {
                            range
                                .skip(j)
                                .step_by(jobs)
                                .map(|i| {
                                    let r = dataset
                                        .read(i)
                                        .map_err(|e| e.to_string())
                                        .and_then(|sample| frame_targets(data, &sample, map, th));
                                    (i, r)
                                })
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                let mut all: Vec<_> =
                    workers.into_iter().flat_map(|w| w.join().expect("a targets worker panicked")).collect();
                all.sort_by_key(|(i, _)| *i);
                all
            });
            let mut shard = Shard::new(map.tokens);
            for (i, r) in results {
                match r {
                    Ok(c) => {
                        *report.control_in_view.entry((c.control_in_view, c.signal)).or_insert(0) += 1;
                        shard.push(dataset.id(i), &c.targets);
                    }
                    Err(e) => report.skipped.push(e),
                }
            }
            shard.write(&path)?;
            report.computed += shard.ids.len();
            shard.ids.len()
        };
        index.frames += frames;
        index.shards.push(ShardEntry { file, frames });
        write_index(out, &index)?;
        progress(range.len());
    }
    report.shards = index.shards.len();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dualpath_scot::ObjectClass;
    use dualpath_world::render::render;

    /// A straight one-lane road, the ego at 8 m/s, a red light at a stop line 30 m
    /// ahead and a standing car 15 m ahead in the lane.
    fn light_scene() -> WorldLine {
        use dualpath_world::scene::{Agent, Behaviour, Lighting, TrafficControl, Weather};
        let mut scene = dualpath_world::generate(3, dualpath_world::Preset::Mixed);
        scene.road.lanes = 1;
        scene.road.oncoming_lane = false;
        scene.road.curvature = 0.0;
        scene.road.intersection = None;
        scene.road.crosswalk_s = None;
        scene.construction = None;
        scene.conditions.weather = Weather::Clear;
        scene.conditions.lighting = Lighting::Day;
        scene.conditions.visibility_m = 1e9;
        scene.time = 0.0;
        scene.ego.s = 0.0;
        scene.ego.y = scene.road.lane_centre(0);
        (scene.ego.heading, scene.ego.speed, scene.ego.accel, scene.ego.yaw_rate) = (0.0, 8.0, 0.0, 0.0);
        scene.stop_line_s = Some(30.0);
        scene.control = Some(TrafficControl::Light { state: LightState::Red, changes_at: 100.0 });
        scene.agents = vec![Agent {
            id: 1,
            class: ObjectClass::Vehicle,
            s: 15.0,
            y: scene.road.lane_centre(0),
            heading: 0.0,
            speed: 0.0,
            lateral_speed: 0.0,
            length: 4.5,
            width: 1.85,
            height: 1.5,
            colour: [0.6, 0.1, 0.1],
            behaviour: Behaviour::Static,
        }];
        let cfg = dualpath_world::dataset::GenConfig::default();
        let state = dualpath_world::ExpertState::default();
        let (rollout, _, _) = dualpath_world::rollout(&scene, &state, &cfg.expert, &cfg.actions);
        let truth = dualpath_world::facts::truth(&scene, &rollout, &cfg.facts, &|_| Some(1.0));
        WorldLine { id: "f000000".into(), seed: 3, clip_frame: 0, scene, rollout, truth }
    }

    /// Square cells of `cell` pixels over a `w x h` image.
    fn cells(w: u32, h: u32, cell: u32) -> TokenMap {
        let cols = w.div_ceil(cell);
        let of = (0..h).flat_map(|y| (0..w).map(move |x| (y / cell) * cols + x / cell)).collect();
        TokenMap::new(w, h, (cols * h.div_ceil(cell)) as usize, of).unwrap()
    }

    fn targets_of(world: &WorldLine, cam: &Camera, map: &TokenMap) -> TokenTargets {
        let f = render(&world.scene, cam);
        let maps = FrameMaps { instance: &f.instance, depth: &f.depth, class: &f.class };
        token_targets(maps, world, cam, map, &FactThresholds::default()).unwrap()
    }

    #[test]
    fn the_light_the_car_and_the_road_land_on_the_tokens_that_hold_them() {
        let world = light_scene();
        let cam = Camera::default();
        let map = cells(cam.width, cam.height, 32);
        let t = targets_of(&world, &cam, &map);
        let cols = 20;
        let token_at = |p: [f64; 3]| {
            let pose = Pose::of_ego(&world.scene, &cam);
            let (u, v, _) = cam.project(pose.to_camera(p)).unwrap();
            (v as usize / 32) * cols + u as usize / 32
        };
        let road = &world.scene.road;
        // The housing hangs over the lane at 4.1 to 5.5 m, 0.5 m past the stop line.
        let arm_y = (road.right_edge() + road.centre_line()) / 2.0;
        let (hx, hy) = road.to_world(30.5, arm_y);
        let housing = token_at([hx, hy, 4.8]);
        assert_eq!(LIGHT_NAMES[t.light[housing] as usize], "red", "token {housing}");
        assert!(t.light.iter().all(|&l| l == 0 || l == 1), "only the red lamp is lit");
        assert!(t.light.iter().filter(|&&l| l != 0).count() <= 4, "a far light covers a few tokens");
        assert_eq!(t.ego_path[housing], 0, "the housing is above the path");
        // The standing car 15 m ahead: its rear centre at 0.8 m height.
        let (cx, cy) = road.to_world(15.0 - 2.25, road.lane_centre(0));
        let car = token_at([cx, cy, 0.8]);
        assert_eq!(SemanticClass::ALL[t.class[car] as usize], SemanticClass::Vehicle);
        assert_eq!(field_names()["motion"][t.motion[car] as usize], "static");
        assert_eq!(t.ego_path[car], 1, "the truth puts the car in the ego path");
        assert_eq!(DEPTH_NAMES[t.depth[car] as usize], "10-20m");
        // The road 6 m ahead in the ego lane: road, in the path, 5-10 m away.
        let (rx, ry) = road.to_world(6.5, road.lane_centre(0));
        let near = token_at([rx, ry, 0.0]);
        assert_eq!(SemanticClass::ALL[t.class[near] as usize], SemanticClass::Road);
        assert_eq!((t.ego_path[near], DEPTH_NAMES[t.depth[near] as usize]), (1, "5-10m"));
        assert_eq!(t.motion[near], 0);
        // The top row is sky: no class but other, sky depth, never in the path.
        assert!((0..cols).all(|k| t.depth[k] as usize == DEPTH_NAMES.len() - 1 && t.ego_path[k] == 0));
    }

    #[test]
    fn a_green_light_and_a_coarser_grid_move_the_targets_with_the_light() {
        let mut world = light_scene();
        world.scene.control = Some(dualpath_world::scene::TrafficControl::Light {
            state: LightState::Green,
            changes_at: 100.0,
        });
        let cam = Camera::default();
        let fine = targets_of(&world, &cam, &cells(cam.width, cam.height, 32));
        let coarse = targets_of(&world, &cam, &cells(cam.width, cam.height, 64));
        let lit = |t: &TokenTargets| t.light.iter().position(|&l| l != 0).unwrap();
        assert_eq!(LIGHT_NAMES[fine.light[lit(&fine)] as usize], "green");
        let (f, c) = (lit(&fine), lit(&coarse));
        assert_eq!((f / 20 / 2, f % 20 / 2), (c / 10, c % 10), "the 64 px cell holding the 32 px one");
    }

    #[test]
    fn maps_of_another_size_are_refused_naming_the_map() {
        let world = light_scene();
        let cam = Camera::default();
        let map = cells(cam.width, cam.height, 32);
        let f = render(&world.scene, &cam);
        let short = &f.depth[1..];
        let maps = FrameMaps { instance: &f.instance, depth: short, class: &f.class };
        let e = token_targets(maps, &world, &cam, &map, &FactThresholds::default()).unwrap_err();
        assert!(e.contains("the depth map has 204799 pixels, the image 204800"), "{e}");
        assert!(TokenMap::new(4, 1, 2, vec![0, 1, 2, 0])
            .unwrap_err()
            .contains("pixel 2 maps to token 2 of 2"));
    }

    #[test]
    fn a_shard_reads_back_what_was_written_and_a_foreign_file_is_refused() {
        let dir = std::env::temp_dir().join(format!("dualpath-dense-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut shard = Shard::new(3);
        let t = |v: u8| TokenTargets {
            class: vec![v, 1, 2],
            light: vec![0, v, 0],
            depth: vec![6, 5, v],
            ego_path: vec![1, 0, 0],
            motion: vec![0, 0, v],
        };
        shard.push("f000001", &t(3));
        shard.push("f000002", &t(4));
        let path = dir.join("shard-00000.safetensors");
        shard.write(&path).unwrap();
        let back = Shard::read(&path).unwrap();
        assert_eq!(back, shard);
        assert_eq!(back.row(2, 1), &[6, 5, 4]);
        std::fs::write(&path, b"not a shard").unwrap();
        let e = Shard::read(&path).unwrap_err().to_string();
        assert!(e.contains("shard-00000.safetensors"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
