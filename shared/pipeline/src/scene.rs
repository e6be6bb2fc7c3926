//! Replay input: `scenes.jsonl` (one frame a line, `docs/pipeline.md` "Input and
//! output") read into [`SceneLine`]s, and the frame line that travels to the stages.
//!
//! A line that is not UTF-8, not JSON, has no string `id` or repeats an earlier `id` is
//! reported with its line number and skipped (no decision); a UTF-8 byte-order mark before the
//! first line is ignored. A frame whose ego state or command is unusable, or whose image path
//! leaves the scenes folder ([`ImagePaths`]), is kept and decided `bad_input`. The image itself
//! is checked by the preprocess stage.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use dualpath_qwen3vl::prompts::EgoState;
use serde::{Deserialize, Serialize};

/// Physical bounds of the ego state; a value outside is `bad_input`.
pub const SPEED_BOUNDS_MPS: (f64, f64) = (0.0, 70.0);
/// Longitudinal acceleration bounds, m/s² (a car brakes at about -10 and does not exceed it).
pub const ACCEL_BOUNDS_MPS2: (f64, f64) = (-20.0, 20.0);
/// Yaw-rate bounds, rad/s.
pub const YAW_RATE_BOUNDS_RPS: (f64, f64) = (-3.0, 3.0);

/// The navigation command (NAVSIM's driving command).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    /// Go straight.
    Straight,
    /// Turn or change left.
    Left,
    /// Turn or change right.
    Right,
    /// No command.
    Unknown,
}

impl Command {
    /// The spelling in scenes files and prompts.
    pub fn name(self) -> &'static str {
        match self {
            Command::Straight => "straight",
            Command::Left => "left",
            Command::Right => "right",
            Command::Unknown => "unknown",
        }
    }

    fn parse(s: &str) -> Option<Command> {
        [Command::Straight, Command::Left, Command::Right, Command::Unknown]
            .into_iter()
            .find(|c| c.name() == s)
    }

    /// The command of a camera frame header's code (the transport's [`DriveCommand`]).
    ///
    /// [`DriveCommand`]: dualpath_tensorbus::DriveCommand
    pub fn from_code(code: u32) -> Option<Command> {
        dualpath_tensorbus::DriveCommand::from_code(code).and_then(|c| Command::parse(c.name()))
    }
}

/// Where a frame's image is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageRef {
    /// An image file of a replay folder (absolute, or as given when the folder was relative).
    File(PathBuf),
    /// A camera frame on the instance's `frames` service, held in shared memory by the
    /// preprocess stage and found by the client's ids.
    Camera {
        /// The client's source id.
        source_id: u64,
        /// The client's frame id.
        frame_id: u64,
    },
}

impl ImageRef {
    /// The file, for a replay frame.
    pub fn file(&self) -> Option<&Path> {
        match self {
            ImageRef::File(p) => Some(p),
            ImageRef::Camera { .. } => None,
        }
    }
}

/// A usable frame: what the stages read. Serialized, it is the one-line JSON the supervisor
/// sends to the stages ([`FrameInput::to_task_line`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameInput {
    /// Scene id.
    pub id: String,
    /// Where the image is.
    pub image: ImageRef,
    /// Ego state.
    #[serde(flatten)]
    pub ego: EgoState,
    /// Navigation command.
    pub command: Command,
}

/// One frame of the replay: its pipeline frame id (0-based input order), scene id, line, and
/// either the usable input or why it is `bad_input`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Pipeline frame id: the 0-based position among the file's frames.
    pub frame_id: u64,
    /// Scene id.
    pub id: String,
    /// 1-based line in `scenes.jsonl`.
    pub line: usize,
    /// The input, or the `bad_input` reason.
    pub input: Result<FrameInput, String>,
}

/// A line of `scenes.jsonl`.
#[derive(Debug, Clone, PartialEq)]
pub enum SceneLine {
    /// A frame (usable or `bad_input`).
    Frame(Frame),
    /// A line reported and skipped: no decision.
    Skipped(SkippedScene),
}

/// A skipped scenes line.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct SkippedScene {
    /// 1-based line.
    pub line: usize,
    /// Why.
    pub error: String,
}

/// Largest `scenes.jsonl` read (about a million frames).
pub const SCENES_MAX_BYTES: u64 = 256 << 20;

/// Where the `image` of a scenes line may point.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum ImagePaths {
    /// Inside the scenes folder (the default): a relative path that does not climb out of it
    /// with `..`. Symlinks inside the folder are followed: whoever wrote the folder placed them
    /// (a replay folder commonly links a shared image folder), while the paths a scenes file
    /// names are the input to distrust.
    #[default]
    Confined,
    /// Any path the process can read (`dualpath run --images-anywhere`, and the offline
    /// tools, which read a user's own datasets).
    Anywhere,
}

/// Reads `<dir>/scenes.jsonl` (a regular file of at most [`SCENES_MAX_BYTES`]). Only a
/// missing, unreadable or oversized file is an error; bad lines are [`SceneLine::Skipped`]
/// and bad frames carry their reason.
pub fn read_scenes(dir: &Path, images: ImagePaths) -> Result<Vec<SceneLine>, crate::PipelineError> {
    let path = dir.join("scenes.jsonl");
    let bytes = dualpath_qwen3vl::file::read_regular(&path, SCENES_MAX_BYTES)
        .map_err(|e| crate::PipelineError::Run(format!("cannot read {}: {e}", path.display())))?;
    Ok(parse_scenes(&bytes, dir, images))
}

/// Parses scenes bytes; image paths are resolved against `dir` and checked by `images`.
pub fn parse_scenes(bytes: &[u8], dir: &Path, images: ImagePaths) -> Vec<SceneLine> {
    let mut out = Vec::new();
    let mut seen = HashSet::new();
    let mut next_id = 0u64;
    let folder = Folder::new(dir, images);
    let bytes = bytes.strip_prefix("\u{feff}".as_bytes()).unwrap_or(bytes);
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = i + 1;
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let raw = match std::str::from_utf8(raw) {
            Ok(r) => r,
            Err(e) => {
                let error = format!("not UTF-8 (invalid byte at column {})", e.valid_up_to() + 1);
                out.push(SceneLine::Skipped(SkippedScene { line, error }));
                continue;
            }
        };
        if raw.trim().is_empty() {
            continue;
        }
        let value: serde_json::Value = match serde_json::from_str(raw) {
            Ok(v) => v,
            Err(e) => {
                out.push(SceneLine::Skipped(SkippedScene { line, error: format!("invalid JSON: {e}") }));
                continue;
            }
        };
        let Some(id) = value.get("id").and_then(|v| v.as_str()).filter(|s| !s.is_empty()) else {
            out.push(SceneLine::Skipped(SkippedScene { line, error: "no string `id`".into() }));
            continue;
        };
        if !seen.insert(id.to_string()) {
            out.push(SceneLine::Skipped(SkippedScene { line, error: format!("repeated id `{id}`") }));
            continue;
        }
        let input = frame_input(&value, id, &folder);
        out.push(SceneLine::Frame(Frame { frame_id: next_id, id: id.to_string(), line, input }));
        next_id += 1;
    }
    out
}

/// The scenes folder as image paths are resolved and confined against it.
struct Folder<'d> {
    dir: &'d Path,
    /// The folder with its links resolved (`None` when it cannot be: then every image is
    /// refused, as nothing can be shown to lie inside it).
    real: Option<PathBuf>,
    images: ImagePaths,
}

impl<'d> Folder<'d> {
    fn new(dir: &'d Path, images: ImagePaths) -> Folder<'d> {
        Folder { dir, real: std::fs::canonicalize(dir).ok(), images }
    }

    /// Whether `path` (inside the folder by its components) stays inside once its links are
    /// resolved: the longest part of it that exists is resolved, so a link out of the folder
    /// is refused whether or not what lies behind it exists.
    fn resolves_inside(&self, path: &Path) -> bool {
        let Some(real) = &self.real else { return false };
        let mut existing = path;
        loop {
            if let Ok(resolved) = std::fs::canonicalize(existing) {
                return resolved.starts_with(real);
            }
            match existing.parent() {
                Some(parent) => existing = parent,
                None => return false,
            }
        }
    }

    /// The image path of a line, resolved, or why it is refused.
    fn image(&self, image: &str) -> Result<PathBuf, String> {
        if self.images == ImagePaths::Anywhere {
            return Ok(self.dir.join(image));
        }
        let outside =
            || format!("`image` = `{image}` is outside the scenes folder (--images-anywhere allows it)");
        let mut depth = 0i64;
        for c in Path::new(image).components() {
            match c {
                std::path::Component::Normal(_) => depth += 1,
                std::path::Component::CurDir => {}
                std::path::Component::ParentDir => depth -= 1,
                std::path::Component::RootDir | std::path::Component::Prefix(_) => return Err(outside()),
            }
            if depth < 0 {
                return Err(outside());
            }
        }
        let path = self.dir.join(image);
        // One message whatever the reason, so a refusal says nothing of what lies outside.
        if !self.resolves_inside(&path) {
            return Err(outside());
        }
        Ok(path)
    }
}

fn frame_input(v: &serde_json::Value, id: &str, folder: &Folder) -> Result<FrameInput, String> {
    let image = v.get("image").and_then(|i| i.as_str()).ok_or("no string `image`")?;
    if image.is_empty() {
        return Err("empty `image`".into());
    }
    let image = folder.image(image)?;
    let ego = v.get("ego").ok_or("no `ego`")?;
    let num = |key: &str| -> Result<f64, String> {
        let x = ego.get(key).ok_or_else(|| format!("no `ego.{key}`"))?;
        x.as_f64().ok_or_else(|| format!("`ego.{key}` is not a number"))
    };
    let ego = ego_state(num("speed_mps")?, num("accel_mps2")?, num("yaw_rate_rps")?)?;
    let command = v.get("command").and_then(|c| c.as_str()).ok_or("no string `command`")?;
    let command = Command::parse(command)
        .ok_or_else(|| format!("`command` = `{command}` is not one of straight, left, right, unknown"))?;
    Ok(FrameInput { id: id.to_string(), image: ImageRef::File(image), ego, command })
}

/// The ego state, when every value is finite and within its physical bounds (a replay line
/// and a camera frame header are held to the same bounds).
pub fn ego_state(speed_mps: f64, accel_mps2: f64, yaw_rate_rps: f64) -> Result<EgoState, String> {
    for (key, x, (lo, hi)) in [
        ("speed_mps", speed_mps, SPEED_BOUNDS_MPS),
        ("accel_mps2", accel_mps2, ACCEL_BOUNDS_MPS2),
        ("yaw_rate_rps", yaw_rate_rps, YAW_RATE_BOUNDS_RPS),
    ] {
        if !x.is_finite() || x < lo || x > hi {
            return Err(format!("`ego.{key}` = {x} is outside [{lo}, {hi}]"));
        }
    }
    Ok(EgoState { speed_mps, accel_mps2, yaw_rate_rps })
}

impl FrameInput {
    /// The frame as the one-line JSON the supervisor sends to the stages
    /// ([`dualpath_tensorbus::FrameTask::line`]): validated values, resolved image path.
    pub fn to_task_line(&self) -> String {
        serde_json::to_string(self).expect("task line serializes")
    }

    /// Reads [`FrameInput::to_task_line`]'s output.
    pub fn from_task_line(line: &str) -> Result<FrameInput, String> {
        serde_json::from_str(line).map_err(|e| format!("bad frame line: {e}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_are_frames_bad_inputs_or_skipped() {
        let text = r#"{"id":"a","image":"i/a.png","ego":{"speed_mps":8.2,"accel_mps2":-0.3,"yaw_rate_rps":0.01},"command":"left"}
not json

{"image":"x.png"}
{"id":"b","image":"i/b.png","ego":{"speed_mps":80,"accel_mps2":0,"yaw_rate_rps":0},"command":"left"}
{"id":"c","image":"i/c.png","ego":{"speed_mps":1,"accel_mps2":0,"yaw_rate_rps":0},"command":"north"}
{"id":"a","image":"i/a.png"}
{"id":"d","image":"i/d.png","ego":{"speed_mps":1,"accel_mps2":0},"command":"right"}
"#;
        let lines = parse_scenes(text.as_bytes(), Path::new("/r"), ImagePaths::Anywhere);
        let frames: Vec<_> = lines
            .iter()
            .filter_map(|l| match l {
                SceneLine::Frame(f) => Some(f),
                _ => None,
            })
            .collect();
        let skipped: Vec<_> = lines
            .iter()
            .filter_map(|l| match l {
                SceneLine::Skipped(s) => Some((s.line, s.error.as_str())),
                _ => None,
            })
            .collect();
        assert_eq!(frames.iter().map(|f| f.frame_id).collect::<Vec<_>>(), vec![0, 1, 2, 3]);
        let a = frames[0].input.as_ref().unwrap();
        assert_eq!(a.image, ImageRef::File(PathBuf::from("/r/i/a.png")));
        assert_eq!(a.command, Command::Left);
        assert!(frames[1].input.as_ref().unwrap_err().contains("ego.speed_mps"));
        assert!(frames[2].input.as_ref().unwrap_err().contains("north"));
        assert!(frames[3].input.as_ref().unwrap_err().contains("ego.yaw_rate_rps"));
        assert_eq!(skipped.len(), 3);
        assert_eq!(skipped[0].0, 2);
        assert!(skipped[1].1.contains("id"));
        assert_eq!(skipped[2], (7, "repeated id `a`"));
        let back = FrameInput::from_task_line(&a.to_task_line()).unwrap();
        assert_eq!(&back, a);
    }

    const EGO: &str = r#""ego":{"speed_mps":1,"accel_mps2":0,"yaw_rate_rps":0},"command":"left""#;

    fn frames(lines: &[SceneLine]) -> Vec<(&str, Result<&FrameInput, &str>)> {
        lines
            .iter()
            .filter_map(|l| match l {
                SceneLine::Frame(f) => Some((f.id.as_str(), f.input.as_ref().map_err(String::as_str))),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn a_bad_utf8_line_is_skipped_alone_and_a_bom_is_ignored() {
        let mut text = "\u{feff}".as_bytes().to_vec();
        text.extend(format!("{{\"id\":\"a\",\"image\":\"a.png\",{EGO}}}\r\n").as_bytes());
        text.extend(b"{\"id\":\"b\xff\"}\n");
        text.extend(format!("{{\"id\":\"c\",\"image\":\"c.png\",{EGO}}}\n").as_bytes());
        let lines = parse_scenes(&text, Path::new("/r"), ImagePaths::Anywhere);
        let ids: Vec<_> = frames(&lines).into_iter().map(|(id, _)| id).collect();
        assert_eq!(ids, ["a", "c"]);
        assert!(matches!(&lines[1], SceneLine::Skipped(s) if s.line == 2 && s.error.contains("UTF-8")));
    }

    #[test]
    fn images_are_confined_to_the_scenes_folder() {
        let dir = std::env::temp_dir().join(format!("dualpath-confine-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("img")).unwrap();
        let text: String = [
            "img/ok.png",
            "./img/../img/ok.png",
            "../../etc/passwd",
            "/proc/self/environ",
            "img/../../x.png",
        ]
        .iter()
        .enumerate()
        .map(|(i, image)| format!("{{\"id\":\"f{i}\",\"image\":\"{image}\",{EGO}}}\n"))
        .collect();
        let lines = parse_scenes(text.as_bytes(), &dir, ImagePaths::Confined);
        let verdicts: Vec<bool> = frames(&lines).iter().map(|(_, input)| input.is_ok()).collect();
        assert_eq!(verdicts, [true, true, false, false, false]);
        let (_, refused) = &frames(&lines)[2];
        assert!(refused.unwrap_err().contains("outside the scenes folder"), "{refused:?}");
        let lines = parse_scenes(text.as_bytes(), &dir, ImagePaths::Anywhere);
        assert!(frames(&lines).iter().all(|(_, input)| input.is_ok()));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_link_out_of_the_scenes_folder_is_refused_with_the_same_message_whatever_is_behind_it() {
        let dir = std::env::temp_dir().join(format!("dualpath-links-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("img/sub")).unwrap();
        std::os::unix::fs::symlink("/", dir.join("img/rootlink")).unwrap();
        std::os::unix::fs::symlink("sub", dir.join("img/inner")).unwrap();
        let text: String = [
            "img/rootlink/etc/passwd",
            "img/rootlink/no/such/file.png",
            "img/inner/ok.png",
            "img/missing.png",
        ]
        .iter()
        .enumerate()
        .map(|(i, image)| format!("{{\"id\":\"f{i}\",\"image\":\"{image}\",{EGO}}}\n"))
        .collect();
        let lines = parse_scenes(text.as_bytes(), &dir, ImagePaths::Confined);
        let got: Vec<Result<(), String>> = frames(&lines)
            .iter()
            .map(|(_, input)| input.as_ref().map(drop).map_err(|e| e.to_string()))
            .collect();
        for (i, image) in ["img/rootlink/etc/passwd", "img/rootlink/no/such/file.png"].iter().enumerate() {
            let want =
                format!("`image` = `{image}` is outside the scenes folder (--images-anywhere allows it)");
            assert_eq!(got[i], Err(want));
        }
        // A link that stays inside, and a file not there yet, are the stage's to read.
        assert!(got[2].is_ok() && got[3].is_ok(), "{got:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
