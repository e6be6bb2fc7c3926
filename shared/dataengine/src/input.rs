//! Reading a dataset folder: `scenes.jsonl`, `priors.jsonl` (+ the mask PNGs it
//! names) and, for the audit and the splits, `world.jsonl`.
//!
//! The folder is *indexed*, not loaded: [`Dataset::open`] checks every line
//! once and keeps only each frame's id and the byte range of its line in each
//! file; [`Dataset::read`] reads one frame when a worker needs it. Memory so
//! stays a few hundred bytes a frame whatever the folder holds.
//!
//! A malformed line is reported with its file and line number and skipped; a
//! frame whose mask cannot be read is reported and skipped; the run goes on.

use std::collections::{HashMap, HashSet};
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use dualpath_world::dataset::{Priors, SceneLine, WorldLine};
use dualpath_world::render::SemanticClass;

/// What went wrong reading the input, and where.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A line is not the expected JSON record.
    #[error("{path}:{line}: {message}")]
    BadLine {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Why.
        message: String,
    },
    /// A mask image could not be decoded or has the wrong size.
    #[error("{path}: {message}")]
    BadImage {
        /// The image.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// Records of a JSON-lines file: (1-based line number, value, the line's text).
pub type Lines<T> = Vec<(usize, T, String)>;

/// Reads a JSON-lines file, returning the records and the errors of bad lines.
pub fn read_jsonl<T: serde::de::DeserializeOwned>(
    path: &Path,
) -> Result<(Lines<T>, Vec<InputError>), InputError> {
    let file = File::open(path).map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
    let mut out = Vec::new();
    let mut errors = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|source| InputError::Io { path: path.to_path_buf(), source })?;
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<T>(&line) {
            Ok(v) => out.push((i + 1, v, line)),
            Err(e) => errors.push(InputError::BadLine {
                path: path.to_path_buf(),
                line: i + 1,
                message: e.to_string(),
            }),
        }
    }
    Ok((out, errors))
}

/// One frame with everything the engine reads.
#[derive(Debug, Clone)]
pub struct Sample {
    /// The replay line, as parsed.
    pub scene: SceneLine,
    /// The replay line's original text (copied verbatim into the splits).
    pub scene_text: String,
    /// The perception priors.
    pub priors: Priors,
    /// The ground truth, when the folder has one (synthetic data).
    pub world: Option<WorldLine>,
}

/// Where one line is in its file (without its line break).
#[derive(Debug, Clone, Copy)]
struct Span {
    offset: u64,
    len: u32,
    /// 1-based line number, for messages.
    line: u32,
}

/// One frame of the index.
#[derive(Debug)]
struct Entry {
    id: Box<str>,
    scene: Span,
    priors: Span,
    world: Option<Span>,
}

/// An open JSON-lines file read by byte range.
#[derive(Debug)]
struct LineFile {
    path: PathBuf,
    file: File,
}

impl LineFile {
    fn open(path: PathBuf) -> Result<Self, InputError> {
        let file = File::open(&path).map_err(|source| InputError::Io { path: path.clone(), source })?;
        Ok(LineFile { path, file })
    }

    fn read(&self, span: Span) -> Result<String, InputError> {
        let mut buf = vec![0u8; span.len as usize];
        read_exact_at(&self.file, &mut buf, span.offset)
            .map_err(|source| InputError::Io { path: self.path.clone(), source })?;
        String::from_utf8(buf).map_err(|_| self.bad(span, "not UTF-8".into()))
    }

    fn parse<T: serde::de::DeserializeOwned>(&self, span: Span) -> Result<(T, String), InputError> {
        let text = self.read(span)?;
        // The line was checked when the folder was indexed; it fails here only
        // if the file changed under the run.
        let value = serde_json::from_str(&text)
            .map_err(|e| self.bad(span, format!("{e} (changed since indexed?)")))?;
        Ok((value, text))
    }

    fn bad(&self, span: Span, message: String) -> InputError {
        InputError::BadLine { path: self.path.clone(), line: span.line as usize, message }
    }
}

#[cfg(unix)]
fn read_exact_at(file: &File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(windows)]
fn read_exact_at(file: &File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt;
    while !buf.is_empty() {
        match file.seek_read(buf, offset)? {
            0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            n => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}

/// The good lines of a file as (id, span) in file order, and the errors of the bad ones.
type Indexed = (Vec<(String, Span)>, Vec<InputError>);

/// Checks every line of a JSON-lines file as a `T` and returns (id, span) of
/// the good ones in file order, plus the errors of the bad ones.
fn index_lines<T: serde::de::DeserializeOwned>(
    path: &Path,
    id_of: fn(T) -> String,
) -> Result<Indexed, InputError> {
    let io = |source| InputError::Io { path: path.to_path_buf(), source };
    let mut reader = BufReader::new(File::open(path).map_err(io)?);
    let (mut out, mut errors) = (Vec::new(), Vec::new());
    let (mut offset, mut number, mut buf) = (0u64, 0u32, Vec::new());
    loop {
        buf.clear();
        let n = reader.read_until(b'\n', &mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        number += 1;
        let mut body = &buf[..];
        if let Some(b) = body.strip_suffix(b"\n") {
            body = b.strip_suffix(b"\r").unwrap_or(b);
        }
        let span = Span { offset, len: body.len() as u32, line: number };
        offset += n as u64;
        if body.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        let bad = |message: String| InputError::BadLine {
            path: path.to_path_buf(),
            line: number as usize,
            message,
        };
        match serde_json::from_slice::<T>(body) {
            Ok(v) => out.push((id_of(v), span)),
            Err(e) => errors.push(bad(e.to_string())),
        }
    }
    Ok((out, errors))
}

/// Spans by id; a repeated id is reported and its first line kept.
fn by_id(path: &Path, lines: Vec<(String, Span)>, errors: &mut Vec<InputError>) -> HashMap<String, Span> {
    let mut map = HashMap::with_capacity(lines.len());
    for (id, span) in lines {
        if map.contains_key(&id) {
            errors.push(InputError::BadLine {
                path: path.to_path_buf(),
                line: span.line as usize,
                message: format!("duplicate id `{id}` (the first line is used)"),
            });
            continue;
        }
        map.insert(id, span);
    }
    map
}

/// A dataset folder, indexed: the frames in `scenes.jsonl` order that have priors.
#[derive(Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    entries: Vec<Entry>,
    scenes: LineFile,
    priors: LineFile,
    world: Option<LineFile>,
}

impl Dataset {
    /// Indexes a folder, returning it and every problem found (the bad items
    /// are left out). Only a missing or unreadable `scenes.jsonl` or
    /// `priors.jsonl` is fatal; without `world.jsonl` the frames have no
    /// ground truth.
    pub fn open(dir: &Path) -> Result<(Dataset, Vec<InputError>), InputError> {
        let scenes_path = dir.join("scenes.jsonl");
        let priors_path = dir.join("priors.jsonl");
        let world_path = dir.join("world.jsonl");
        let (scene_lines, mut errors) = index_lines(&scenes_path, |s: SceneLine| s.id)?;
        let (priors_lines, e) = index_lines(&priors_path, |p: Priors| p.id)?;
        errors.extend(e);
        let mut priors = by_id(&priors_path, priors_lines, &mut errors);
        let mut world = HashMap::new();
        let world_file = if world_path.exists() {
            let (w, e) = index_lines(&world_path, |w: WorldLine| w.id)?;
            errors.extend(e);
            world = by_id(&world_path, w, &mut errors);
            Some(LineFile::open(world_path)?)
        } else {
            None
        };
        let mut entries = Vec::with_capacity(scene_lines.len());
        let mut seen = HashSet::with_capacity(scene_lines.len());
        for (id, span) in scene_lines {
            let line = span.line as usize;
            if !seen.insert(id.clone()) {
                errors.push(InputError::BadLine {
                    path: scenes_path.clone(),
                    line,
                    message: format!("duplicate id `{id}`"),
                });
                continue;
            }
            let Some(p) = priors.remove(&id) else {
                errors.push(InputError::BadLine {
                    path: scenes_path.clone(),
                    line,
                    message: format!("no priors for `{id}`"),
                });
                continue;
            };
            let w = world.remove(&id);
            entries.push(Entry { id: id.into_boxed_str(), scene: span, priors: p, world: w });
        }
        let data = Dataset {
            dir: dir.to_path_buf(),
            entries,
            scenes: LineFile::open(scenes_path)?,
            priors: LineFile::open(priors_path)?,
            world: world_file,
        };
        Ok((data, errors))
    }

    /// Frames with priors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether there is no frame.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The id of frame `i` (in `scenes.jsonl` order).
    pub fn id(&self, i: usize) -> &str {
        &self.entries[i].id
    }

    /// Whether the folder has a `world.jsonl`.
    pub fn has_world(&self) -> bool {
        self.world.is_some()
    }

    /// Whether frame `i` has a ground-truth line.
    pub fn has_truth(&self, i: usize) -> bool {
        self.entries[i].world.is_some()
    }

    /// Reads frame `i` from the files.
    pub fn read(&self, i: usize) -> Result<Sample, InputError> {
        let e = &self.entries[i];
        let (scene, scene_text) = self.scenes.parse::<SceneLine>(e.scene)?;
        let (priors, _) = self.priors.parse::<Priors>(e.priors)?;
        let world = match (&self.world, e.world) {
            (Some(file), Some(span)) => Some(file.parse::<WorldLine>(span)?.0),
            _ => None,
        };
        Ok(Sample { scene, scene_text, priors, world })
    }
}

/// Decodes the map at `path` (`what` names it in messages) and checks it is `width x height`.
fn open_map(path: &Path, what: &str, width: u32, height: u32) -> Result<image::DynamicImage, InputError> {
    let img = image::open(path).map_err(|e| bad_image(path, e.to_string()))?;
    if (img.width(), img.height()) != (width, height) {
        return Err(bad_image(
            path,
            format!("{what} is {}x{}, priors say {width}x{height}", img.width(), img.height()),
        ));
    }
    Ok(img)
}

fn bad_image(path: &Path, message: String) -> InputError {
    InputError::BadImage { path: path.to_path_buf(), message }
}

/// Reads an instance mask (16-bit grey PNG) and checks its size.
pub fn read_mask(path: &Path, width: u32, height: u32) -> Result<Vec<u16>, InputError> {
    match open_map(path, "mask", width, height)? {
        image::DynamicImage::ImageLuma16(buf) => Ok(buf.into_raw()),
        // An 8-bit mask holds ids up to 255 directly; never rescale ids.
        other => Ok(other.to_luma8().into_raw().into_iter().map(u16::from).collect()),
    }
}

/// Reads a depth map (16-bit grey PNG, depth along the optical axis in
/// centimetres, 65535 = sky) of the expected size, in metres (infinite for sky).
pub fn read_depth(path: &Path, width: u32, height: u32) -> Result<Vec<f32>, InputError> {
    let image::DynamicImage::ImageLuma16(buf) = open_map(path, "depth map", width, height)? else {
        return Err(bad_image(path, "depth map is not a 16-bit grey image (centimetres)".into()));
    };
    Ok(buf
        .into_raw()
        .into_iter()
        .map(|cm| if cm == u16::MAX { f32::INFINITY } else { f32::from(cm) / 100.0 })
        .collect())
}

/// Reads a semantic class map (8-bit grey PNG, one [`SemanticClass`] value a pixel) of the
/// expected size.
pub fn read_class_map(path: &Path, width: u32, height: u32) -> Result<Vec<SemanticClass>, InputError> {
    let image::DynamicImage::ImageLuma8(buf) = open_map(path, "class map", width, height)? else {
        return Err(bad_image(path, "class map is not an 8-bit grey image".into()));
    };
    let last = SemanticClass::ALL.len() - 1;
    buf.into_raw()
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            SemanticClass::from_u8(v).ok_or_else(|| {
                let (x, y) = (i % width as usize, i / width as usize);
                bad_image(path, format!("pixel ({x}, {y}) holds {v}, not a class (0 to {last})"))
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_class_map_reads_its_classes_and_refuses_an_unknown_value() {
        let path = temp_png("classes");
        image::GrayImage::from_raw(3, 1, vec![0, 1, 8]).unwrap().save(&path).unwrap();
        let c = read_class_map(&path, 3, 1).unwrap();
        assert_eq!(c, vec![SemanticClass::Other, SemanticClass::Road, SemanticClass::StopSign]);
        image::GrayImage::from_raw(3, 1, vec![0, 9, 1]).unwrap().save(&path).unwrap();
        let e = read_class_map(&path, 3, 1).unwrap_err().to_string();
        assert!(e.contains("pixel (1, 0) holds 9, not a class (0 to 8)"), "{e}");
        std::fs::remove_file(&path).ok();
    }

    fn temp_png(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("dualpath-input-{}-{name}.png", std::process::id()))
    }

    #[test]
    fn a_depth_map_reads_in_metres_with_sky_infinite() {
        let path = temp_png("depth");
        let img =
            image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(3, 1, vec![1250, 65535, 1]).unwrap();
        img.save(&path).unwrap();
        let d = read_depth(&path, 3, 1).unwrap();
        assert_eq!(d[0], 12.5);
        assert!(d[1].is_infinite());
        assert_eq!(d[2], 0.01);
        let e = read_depth(&path, 4, 1).unwrap_err().to_string();
        assert!(e.contains("depth map is 3x1, priors say 4x1"), "{e}");
        std::fs::remove_file(&path).ok();
    }

    #[test]
    fn an_8_bit_depth_map_is_refused() {
        let path = temp_png("depth8");
        image::GrayImage::from_raw(2, 1, vec![3, 4]).unwrap().save(&path).unwrap();
        let e = read_depth(&path, 2, 1).unwrap_err().to_string();
        assert!(e.contains("not a 16-bit grey image"), "{e}");
        std::fs::remove_file(&path).ok();
    }
}
