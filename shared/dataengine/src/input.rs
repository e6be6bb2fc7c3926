//! Reading a dataset folder: `scenes.jsonl`, `priors.jsonl` (+ the mask PNGs it
//! names) and, for the audit and the splits, `world.jsonl`.
//!
//! A malformed line is reported with its file and line number and skipped; a
//! frame whose mask cannot be read is reported and skipped; the run goes on.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use dualpath_world::dataset::{Priors, SceneLine, WorldLine};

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

/// A dataset folder, indexed.
#[derive(Debug)]
pub struct Dataset {
    /// The folder.
    pub dir: PathBuf,
    /// The frames in `scenes.jsonl` order that have priors.
    pub samples: Vec<Sample>,
    /// Every problem found while reading (the bad items were skipped).
    pub errors: Vec<InputError>,
}

/// Loads a folder. Only a missing `scenes.jsonl` or `priors.jsonl` is fatal.
pub fn load(dir: &Path) -> Result<Dataset, InputError> {
    let (scenes, mut errors) = read_jsonl::<SceneLine>(&dir.join("scenes.jsonl"))?;
    let (priors, e) = read_jsonl::<Priors>(&dir.join("priors.jsonl"))?;
    errors.extend(e);
    let world_path = dir.join("world.jsonl");
    let mut world: HashMap<String, WorldLine> = HashMap::new();
    if world_path.exists() {
        let (w, e) = read_jsonl::<WorldLine>(&world_path)?;
        errors.extend(e);
        world = w.into_iter().map(|(_, w, _)| (w.id.clone(), w)).collect();
    }
    let mut priors: HashMap<String, Priors> = priors.into_iter().map(|(_, p, _)| (p.id.clone(), p)).collect();
    let mut samples = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for (line, scene, text) in scenes {
        if !seen.insert(scene.id.clone()) {
            errors.push(InputError::BadLine {
                path: dir.join("scenes.jsonl"),
                line,
                message: format!("duplicate id `{}`", scene.id),
            });
            continue;
        }
        let Some(p) = priors.remove(&scene.id) else {
            errors.push(InputError::BadLine {
                path: dir.join("scenes.jsonl"),
                line,
                message: format!("no priors for `{}`", scene.id),
            });
            continue;
        };
        let w = world.remove(&scene.id);
        samples.push(Sample { scene, scene_text: text, priors: p, world: w });
    }
    Ok(Dataset { dir: dir.to_path_buf(), samples, errors })
}

/// Reads an instance mask (16-bit grey PNG) and checks its size.
pub fn read_mask(path: &Path, width: u32, height: u32) -> Result<Vec<u16>, InputError> {
    let bad = |message: String| InputError::BadImage { path: path.to_path_buf(), message };
    let img = image::open(path).map_err(|e| bad(e.to_string()))?;
    if (img.width(), img.height()) != (width, height) {
        return Err(bad(format!("mask is {}x{}, priors say {width}x{height}", img.width(), img.height())));
    }
    match img {
        image::DynamicImage::ImageLuma16(buf) => Ok(buf.into_raw()),
        // An 8-bit mask holds ids up to 255 directly; never rescale ids.
        other => Ok(other.to_luma8().into_raw().into_iter().map(u16::from).collect()),
    }
}
