//! `dualpath targets`: the dense per-visual-token training targets of a dataset
//! folder (docs/dense-targets.md), on the token grid the planner's own
//! preprocessor makes at the chosen pixel budget.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;
use dualpath_dataengine::dense::{write_folder, FolderOptions, Geometry, Size, TokenCount, TokenMap};
use dualpath_dataengine::input::Dataset;
use dualpath_qwen3vl::preprocess::TokenGrid;
use dualpath_qwen3vl::ImageProcessorConfig;

/// Arguments of `dualpath targets`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  dualpath targets --data data/ --model models/small-planner\n  dualpath targets --data data/ --model models/small-planner --max-pixels 147456 --out data/targets/px147456"
)]
pub struct Args {
    /// Dataset folder written by `dualpath datagen` (world.jsonl, priors.jsonl, masks/,
    /// depth/, classes/).
    #[arg(long)]
    pub data: PathBuf,
    /// The planner whose preprocessor_config.json gives the resize (its pixel bounds,
    /// patch and merge sizes).
    #[arg(long)]
    pub model: PathBuf,
    /// Overrides the preprocessor's max_pixels (the pixel budget).
    #[arg(long)]
    pub max_pixels: Option<usize>,
    /// Overrides the preprocessor's min_pixels.
    #[arg(long)]
    pub min_pixels: Option<usize>,
    /// Output folder (default `<data>/targets/px<max_pixels>`); a rerun keeps its
    /// finished shards.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Frames per shard.
    #[arg(long, default_value_t = 1024)]
    pub shard_frames: usize,
    /// Worker threads (0 = one per CPU).
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    /// Hide the progress bar.
    #[arg(long)]
    pub no_progress: bool,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(args.shard_frames >= 1, "--shard-frames must be at least 1");
    let config_path = args.model.join("preprocessor_config.json");
    let mut cfg = ImageProcessorConfig::from_file(&config_path)?;
    cfg.max_pixels = args.max_pixels.unwrap_or(cfg.max_pixels);
    cfg.min_pixels = args.min_pixels.unwrap_or(cfg.min_pixels);
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: with the overrides: {e}", config_path.display()))?;

    let (dataset, bad_lines) =
        Dataset::open(&args.data).with_context(|| format!("cannot read {}", args.data.display()))?;
    for e in &bad_lines {
        tracing::warn!("skipped: {e}");
    }
    anyhow::ensure!(
        dataset.has_world(),
        "{} has no world.jsonl: the targets come from the world's truth",
        args.data.display()
    );
    anyhow::ensure!(!dataset.is_empty(), "{} has no frames", args.data.display());
    let first = dataset.read(0)?;
    let (width, height) = (first.priors.camera.width as usize, first.priors.camera.height as usize);
    let grid = TokenGrid::new(width, height, &cfg)
        .map_err(|e| anyhow::anyhow!("{width}x{height} frames under {}: {e}", config_path.display()))?;
    let geometry = Geometry {
        image: Size { width, height },
        resized: Size { width: grid.resized_width, height: grid.resized_height },
        patch_size: grid.patch_size,
        merge_size: grid.merge_size,
        grid_thw: grid.grid_thw(),
        tokens: TokenCount { rows: grid.rows(), cols: grid.cols(), count: grid.len() },
        min_pixels: cfg.min_pixels,
        max_pixels: cfg.max_pixels,
    };
    let map = TokenMap::new(width as u32, height as u32, grid.len(), grid.pixel_tokens())
        .map_err(anyhow::Error::msg)?;
    let out = args.out.unwrap_or_else(|| args.data.join("targets").join(format!("px{}", cfg.max_pixels)));
    let jobs =
        if args.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { args.jobs };

    let bar = super::progress_bar(dataset.len() as u64, "frames", args.no_progress);
    let started = Instant::now();
    let report = write_folder(
        &dataset,
        &args.data,
        &out,
        &geometry,
        &map,
        FolderOptions { shard_frames: args.shard_frames, jobs },
        &|n| bar.inc(n as u64),
    )?;
    bar.finish_and_clear();
    for why in &report.skipped {
        eprintln!("targets: skipped {why}");
    }
    if !report.control_in_view.is_empty() {
        let cells: Vec<String> = report
            .control_in_view
            .iter()
            .map(|((in_view, signal), n)| {
                format!("{} {signal} {n}", if *in_view { "seen" } else { "unseen" })
            })
            .collect();
        eprintln!("targets: computed frames by control in view and signal fact: {}", cells.join(", "));
    }
    eprintln!(
        "targets: {} frames computed, {} kept from an earlier run, {} skipped, {} shards; {} tokens a frame \
         ({}x{} -> {}x{}) in {:.1} s -> {}",
        report.computed,
        report.kept,
        report.skipped.len() + bad_lines.len(),
        report.shards,
        grid.len(),
        width,
        height,
        grid.resized_width,
        grid.resized_height,
        started.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(if report.skipped.is_empty() && bad_lines.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
