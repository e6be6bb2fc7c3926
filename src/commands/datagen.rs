//! `dualpath datagen`: generates a synthetic dataset folder (docs/world.md).
//!
//! Scenes are generated, rolled out and rendered on worker threads; the main
//! thread writes them in scene order. Each worker owns one bounded channel of
//! depth 1, so at most `2 x jobs` clips are in memory whatever `--frames` is.
//!
//! The settings are written to `datagen.json` first; `--resume` reopens a folder
//! whose settings match and goes on after its last whole scene (a scene's frame
//! depends only on the base seed and the scene index), so an interrupted or a
//! longer run ends with the files one run would have written.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::mpsc;
use std::time::Instant;

use anyhow::Context;
use dualpath_world::dataset::{generate_clip, DatasetWriter, GenConfig};
use dualpath_world::{Camera, Preset};

/// Arguments of `dualpath datagen`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  dualpath datagen --frames 300 --seed 5 --out data/\n  dualpath datagen --frames 2000 --seed 1 --preset night --width 1600 --height 900 --out night/"
)]
pub struct Args {
    /// Number of frames to generate.
    #[arg(long, default_value_t = 300)]
    pub frames: u64,
    /// Base seed; scene i gets a seed derived from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output folder (created; existing jsonl files are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Scene preset: `balanced` (half `mixed`, half the six long-tail presets
    /// in turn), `mixed`, `night`, `low_visibility`, `construction`,
    /// `intersection`, `dense_urban` or `traffic_sign`.
    #[arg(long, default_value = "balanced")]
    pub preset: String,
    /// Image width in pixels.
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 320)]
    pub height: u32,
    /// Horizontal field of view in degrees (sets the focal length).
    #[arg(long, default_value_t = 90.0)]
    pub hfov_deg: f64,
    /// Camera mounting height in metres.
    #[arg(long, default_value_t = 1.5)]
    pub mount_height: f64,
    /// Frames per scene (a clip with 1.5 s between frames).
    #[arg(long, default_value_t = 3)]
    pub frames_per_scene: usize,
    /// Worker threads (0 = one per CPU).
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Hide the progress bar.
    #[arg(long)]
    pub no_progress: bool,
    /// Do not write the depth maps (`detections[].depth_m` in the priors stays).
    #[arg(long)]
    pub no_depth: bool,
    /// Go on in a folder an earlier run of the same settings (`datagen.json`) wrote,
    /// after its last whole scene, up to `--frames` (which may be more than before).
    #[arg(long)]
    pub resume: bool,
}

/// The settings that decide a folder's frames, as `datagen.json` records them.
#[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct Settings {
    seed: u64,
    preset: String,
    width: u32,
    height: u32,
    hfov_deg: f64,
    mount_height: f64,
    frames_per_scene: usize,
    depth: bool,
}

const SETTINGS_FILE: &str = "datagen.json";

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        args.width >= 16 && args.height >= 16,
        "--width and --height must be at least 16 (got {}x{})",
        args.width,
        args.height
    );
    anyhow::ensure!(
        args.hfov_deg > 10.0 && args.hfov_deg < 170.0,
        "--hfov-deg must be in (10, 170), got {}",
        args.hfov_deg
    );
    anyhow::ensure!(args.frames_per_scene >= 1, "--frames-per-scene must be at least 1");
    anyhow::ensure!(
        args.mount_height > 0.3 && args.mount_height < 5.0,
        "--mount-height must be in (0.3, 5) m, got {}",
        args.mount_height
    );
    let preset = match args.preset.as_str() {
        "balanced" => None,
        other => Some(other.parse::<Preset>().map_err(anyhow::Error::msg)?),
    };
    let mut camera = Camera::with_size(args.width, args.height);
    camera.fx = args.width as f64 / 2.0 / (args.hfov_deg.to_radians() / 2.0).tan();
    camera.fy = camera.fx;
    camera.mount_height = args.mount_height;
    let cfg = GenConfig {
        seed: args.seed,
        preset,
        camera,
        frames_per_scene: args.frames_per_scene,
        write_depth: !args.no_depth,
        ..GenConfig::default()
    };
    let jobs =
        if args.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { args.jobs };
    let fps = args.frames_per_scene as u64;
    let scenes = args.frames.div_ceil(fps);

    let settings = Settings {
        seed: args.seed,
        preset: args.preset.clone(),
        width: args.width,
        height: args.height,
        hfov_deg: args.hfov_deg,
        mount_height: args.mount_height,
        frames_per_scene: args.frames_per_scene,
        depth: !args.no_depth,
    };
    let settings_path = args.out.join(SETTINGS_FILE);
    let (mut writer, kept) = if args.resume {
        let text = std::fs::read_to_string(&settings_path)
            .with_context(|| format!("--resume: cannot read {}", settings_path.display()))?;
        let earlier: Settings = serde_json::from_str(&text).with_context(|| {
            format!("--resume: {} is not a datagen settings file", settings_path.display())
        })?;
        anyhow::ensure!(
            earlier == settings,
            "--resume: {} was written with other settings ({text}); rerun with those, or into another folder",
            settings_path.display()
        );
        DatasetWriter::resume(&args.out, fps)
            .with_context(|| format!("cannot resume {}", args.out.display()))?
    } else {
        let writer = DatasetWriter::create(&args.out)
            .with_context(|| format!("cannot create {}", args.out.display()))?;
        let text = serde_json::to_string_pretty(&settings).expect("plain data serialises");
        std::fs::write(&settings_path, text + "\n")
            .with_context(|| format!("cannot write {}", settings_path.display()))?;
        (writer, 0)
    };
    anyhow::ensure!(
        kept <= args.frames,
        "--resume: {} already holds {kept} frames, more than --frames {}",
        args.out.display(),
        args.frames
    );
    let first_scene = kept / fps;
    let bar = super::progress_bar(args.frames, "frames", args.no_progress);
    bar.set_position(kept.min(args.frames));
    let started = Instant::now();
    std::thread::scope(|scope| -> anyhow::Result<()> {
        let mut receivers = Vec::with_capacity(jobs);
        for worker in 0..jobs as u64 {
            let (tx, rx) = mpsc::sync_channel(1);
            receivers.push(rx);
            let cfg = &cfg;
            scope.spawn(move || {
                let mut index = first_scene + worker;
                while index < scenes {
                    let frames = fps.min(args.frames - index * fps) as usize;
                    let clip = generate_clip(cfg, index, index * fps, frames);
                    if tx.send(clip).is_err() {
                        return; // the writer stopped on an error
                    }
                    index += jobs as u64;
                }
            });
        }
        for index in first_scene..scenes {
            let clip = receivers[((index - first_scene) % jobs as u64) as usize]
                .recv()
                .context("a generator thread stopped")?;
            for frame in &clip {
                writer.write(frame)?;
                bar.inc(1);
            }
        }
        Ok(())
    })?;
    writer.finish()?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    let made = args.frames.saturating_sub(kept);
    eprintln!(
        "datagen: {} frames ({} scenes; {} kept from an earlier run, {} made) at {}x{} in {:.1} s \
         ({:.1} frames/s, {} threads) -> {}",
        args.frames,
        scenes,
        kept.min(args.frames),
        made,
        args.width,
        args.height,
        secs,
        made as f64 / secs.max(1e-9),
        jobs,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
