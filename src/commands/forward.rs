//! `dualpath forward --model DIR [--pixels FILE] --input-ids 1,2,3 --out FILE`: one
//! causal prefill over the ids (image placeholders included, 3-D positions from
//! Qwen3-VL's rope index), writing `logits` (f32 `[seq, vocab]`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_qwen3vl::{Checkpoint, TextModel, VisionModel};

/// Arguments of `dualpath forward`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Example:\n  dualpath forward --model ckpt/ --pixels pixels.safetensors \\\n    --input-ids 1,2,3 --out logits.safetensors"
)]
pub struct Args {
    /// Hugging Face Qwen3-VL folder.
    #[arg(long)]
    pub model: PathBuf,
    /// `pixel_values` + `image_grid_thw` for the prompt's image placeholders (omit for text only).
    #[arg(long)]
    pub pixels: Option<PathBuf>,
    /// Comma-separated token ids, image-pad tokens included.
    #[arg(long, value_delimiter = ',', required = true)]
    pub input_ids: Vec<u32>,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub compute: super::ComputeArgs,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let device = args.compute.open()?;
    let ck = Checkpoint::load(&args.model, &device, args.compute.dtype.dtype())?;
    let vision_out = match &args.pixels {
        Some(px) => {
            let (pixels, grids) = dualpath_qwen3vl::io::load_pixels(px, &device)?;
            let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
            Some((vision.forward(&pixels, &grids)?, grids))
        }
        None => None,
    };
    // One prefill, no generated token: the cache holds exactly the prompt.
    let mut text = TextModel::load(&ck.weights, &ck.config, &device, args.input_ids.len().max(1))?;
    let logits = text
        .prefill(&args.input_ids, vision_out.as_ref().map(|(v, g)| (v, g.as_slice())))
        .context("prefill")?;
    dualpath_qwen3vl::io::save(&args.out, &[("logits", logits.clone())])?;
    eprintln!("forward: logits {:?} -> {}", logits.dims(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
