//! `dualpath features dump --model DIR --scenes DIR --out DIR [--config FILE] [--shard-size N]`:
//! runs the planner's vision tower over every frame of a scenes folder and writes the M = 4
//! feature maps per frame to safetensors shards with an index (`dualpath_arbiter::dataset`),
//! together with the fast decoder's answer on each frame (the input of the Arbiter's offline
//! risk cost C_r). Preprocessing, the encoder and the fast decoder are the pipeline's own
//! stages (`dualpath_pipeline::stage`), so the features and answers are what `dualpath run`
//! computes. A rerun with the same arguments skips the finished shards.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use dualpath_arbiter::dataset::{write_shard, FeatureIndex, ShardFrame, SkippedFrame};
use dualpath_pipeline::scene::{read_scenes, Frame, ImagePaths, SceneLine};
use dualpath_pipeline::stage::decoder::Decoder;
use dualpath_pipeline::stage::encoder::Encoder;
use dualpath_pipeline::stage::preprocess::{ImageInput, Patches, Preprocessor};
use dualpath_pipeline::stage::{DecodeInput, Pixels, Stage};
use dualpath_pipeline::PipelineConfig;

/// Arguments of `dualpath features`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub action: Action,
}

/// `dualpath features` actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Dump the feature maps (and the fast decoder's answer) of every frame, resumably.
    #[command(
        after_help = "Example:\n  dualpath features dump --model models/tiny-planner --scenes data/train --out feats/train"
    )]
    Dump {
        /// Planner folder (Qwen3-VL checkpoint): its vision tower and fast decoder run.
        #[arg(long)]
        model: PathBuf,
        /// Folder with `scenes.jsonl` (and the images it names).
        #[arg(long)]
        scenes: PathBuf,
        /// Output folder (created): `index.json` and `shard-NNNNN.safetensors`.
        #[arg(long)]
        out: PathBuf,
        /// Run configuration for preprocessing and the fast decoder's limits and prompt
        /// (its `[models]` planner is replaced by `--model`).
        #[arg(long, default_value = "configs/default.toml")]
        config: PathBuf,
        /// Frames of the scenes file per shard.
        #[arg(long, default_value_t = 256)]
        shard_size: usize,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    match args.action {
        Action::Dump { model, scenes, out, config, shard_size, quiet } => {
            dump(model, scenes, out, config, shard_size, quiet)
        }
    }
}

fn dump(
    model: PathBuf,
    scenes: PathBuf,
    out: PathBuf,
    config: PathBuf,
    shard_size: usize,
    quiet: bool,
) -> anyhow::Result<ExitCode> {
    if shard_size == 0 {
        bail!("--shard-size must be at least 1");
    }
    let mut cfg = PipelineConfig::from_file(&config)?;
    cfg.models.planner =
        std::path::absolute(&model).with_context(|| format!("cannot resolve {}", model.display()))?;
    // An offline tool on the user's own dataset: images may be anywhere (training sets refer
    // to shared image folders by absolute path).
    let lines = read_scenes(&scenes, ImagePaths::Anywhere)?;
    let mut frames: Vec<Frame> = Vec::new();
    for line in lines {
        match line {
            SceneLine::Frame(f) => frames.push(f),
            SceneLine::Skipped(s) => {
                eprintln!(
                    "features dump: {}/scenes.jsonl line {} skipped: {}",
                    scenes.display(),
                    s.line,
                    s.error
                )
            }
        }
    }
    if frames.is_empty() {
        bail!("{}/scenes.jsonl has no frames", scenes.display());
    }
    let load = Instant::now();
    let mut pre = Preprocessor::load(&cfg)?;
    let mut encoder = Encoder::load(&cfg)?;
    let mut fast = Decoder::load(&cfg, dualpath_scot::DecodePath::Fast)?;
    let names: Vec<String> = dualpath_qwen3vl::FEATURE_MAP_NAMES.iter().map(|s| s.to_string()).collect();
    let fresh = FeatureIndex::new(&model, &scenes, names, encoder.feature_dim(), shard_size, frames.len());
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut index = match FeatureIndex::load(&out)? {
        None => fresh,
        Some(old) => {
            // Paths compare as the folders they name, so a symlinked or relative spelling of
            // the same folder resumes.
            let same_dir = |a: &str, b: &str| {
                a == b
                    || matches!((std::fs::canonicalize(a), std::fs::canonicalize(b)), (Ok(x), Ok(y)) if x == y)
            };
            let same = same_dir(&old.planner, &fresh.planner)
                && same_dir(&old.scenes, &fresh.scenes)
                && old.feature_names == fresh.feature_names
                && old.feature_dim == fresh.feature_dim
                && old.shard_size == fresh.shard_size
                && old.total_frames == fresh.total_frames;
            if !same {
                bail!(
                    "{} holds a dump of another run (planner {}, scenes {}, {} frames, shard size {}, width {}): use a fresh --out",
                    out.display(),
                    old.planner,
                    old.scenes,
                    old.total_frames,
                    old.shard_size,
                    old.feature_dim
                );
            }
            old
        }
    };
    eprintln!(
        "features dump: {} frames in {} shards of {shard_size}; models loaded in {:.1} s",
        frames.len(),
        index.expected_shards(),
        load.elapsed().as_secs_f64()
    );

    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(frames.len() as u64)
    };
    let start = Instant::now();
    let (mut done, mut resumed, mut skipped_total) = (0usize, 0usize, 0usize);
    for (k, chunk) in frames.chunks(shard_size).enumerate() {
        if let Some(entry) = index.shards.iter().find(|s| s.shard == k) {
            let mut have: Vec<&str> = entry
                .frames
                .iter()
                .map(|f| f.id.as_str())
                .chain(entry.skipped.iter().map(|s| s.id.as_str()))
                .collect();
            let mut want: Vec<&str> = chunk.iter().map(|f| f.id.as_str()).collect();
            have.sort_unstable();
            want.sort_unstable();
            if have != want {
                bail!(
                    "{}: shard {k} holds other frames than the scenes file has now: use a fresh --out",
                    out.display()
                );
            }
            resumed += 1;
            bar.inc(chunk.len() as u64);
            continue;
        }
        let mut shard_frames = Vec::with_capacity(chunk.len());
        let mut skipped = Vec::new();
        for frame in chunk {
            let input = match &frame.input {
                Ok(input) => input,
                Err(reason) => {
                    skipped.push(SkippedFrame {
                        id: frame.id.clone(),
                        line: frame.line,
                        reason: reason.clone(),
                    });
                    bar.inc(1);
                    continue;
                }
            };
            let never = &mut || false;
            let pixels = match ImageInput::file_of(input)
                .and_then(|image| pre.work(image, never))
                .and_then(Patches::owned)
            {
                Ok(p) => p,
                Err(reason) => {
                    let reason = reason.to_string();
                    skipped.push(SkippedFrame { id: frame.id.clone(), line: frame.line, reason });
                    bar.inc(1);
                    continue;
                }
            };
            let what = || format!("frame `{}` (line {})", frame.id, frame.line);
            let values = pixels.to_tensor(encoder.device()).with_context(what)?;
            let features =
                encoder.work(Pixels { values, grid: pixels.grid_thw }, never).with_context(what)?;
            let maps = features.vision.feature_maps().into_iter().cloned().collect();
            let answer =
                fast.work(DecodeInput { frame: input.clone(), features }, never).with_context(what)?;
            shard_frames.push(ShardFrame { id: frame.id.clone(), maps, fast_output: answer.text });
            bar.inc(1);
        }
        skipped_total += skipped.len();
        for s in &skipped {
            bar.println(format!("features dump: frame `{}` (line {}) skipped: {}", s.id, s.line, s.reason));
        }
        done += shard_frames.len();
        write_shard(&out, &mut index, k, &shard_frames, skipped)?;
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    eprintln!(
        "features dump: {done} frames encoded and fast-decoded in {secs:.1} s ({:.1} ms/frame), {resumed} shards resumed, {skipped_total} frames skipped -> {}",
        if done > 0 { secs * 1e3 / done as f64 } else { 0.0 },
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}
