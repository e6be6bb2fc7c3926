//! `dualpath preprocess --image PATH [--min-pixels N] [--max-pixels N] --out FILE`:
//! Qwen3-VL's image processor, writing `pixel_values` (f32 `[N, 1536]`) and
//! `image_grid_thw` (i64 `[1, 3]`) to a safetensors file.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig};

/// Arguments of `dualpath preprocess`.
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  dualpath preprocess --image frame.png --out pixels.safetensors")]
pub struct Args {
    /// PNG or JPEG image.
    #[arg(long)]
    pub image: PathBuf,
    /// Lower bound of resized pixels (Qwen3-VL's default 65536).
    #[arg(long, default_value_t = 65536)]
    pub min_pixels: usize,
    /// Upper bound of resized pixels (Qwen3-VL's default 16777216).
    #[arg(long, default_value_t = 16_777_216)]
    pub max_pixels: usize,
    /// Largest width x height a file may declare before decoding.
    #[arg(long, default_value_t = 64 * 1024 * 1024)]
    pub max_input_pixels: u64,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let cfg = ImageProcessorConfig {
        min_pixels: args.min_pixels,
        max_pixels: args.max_pixels,
        max_input_pixels: args.max_input_pixels,
        ..Default::default()
    };
    cfg.validate().map_err(anyhow::Error::msg).context("bad pixel bounds")?;
    let p = preprocess_file(&args.image, &cfg)?;
    dualpath_qwen3vl::io::save_pixels(&args.out, &p)?;
    eprintln!(
        "preprocess: {} -> {} ({} patches, grid {:?})",
        args.image.display(),
        args.out.display(),
        p.num_patches(),
        p.grid_thw
    );
    Ok(ExitCode::SUCCESS)
}
