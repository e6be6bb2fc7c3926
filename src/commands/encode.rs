//! `dualpath encode --model DIR (--image PATH | --pixels FILE) --out FILE`: runs a
//! Qwen3-VL checkpoint's vision tower and writes `embeds`, `deepstack_0..2`
//! (f32 `[N, out_hidden_size]`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig};
use dualpath_qwen3vl::{compute_dtype, default_device, Checkpoint, VisionModel};

/// Arguments of `dualpath encode`.
#[derive(Debug, clap::Args)]
#[command(
    group(clap::ArgGroup::new("input").required(true).args(["image", "pixels"])),
    after_help = "Example:\n  dualpath encode --model ckpt/ --image frame.png --out features.safetensors"
)]
pub struct Args {
    /// Hugging Face Qwen3-VL folder (config.json + safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// Image to preprocess (the folder's preprocessor_config.json applies when present).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Safetensors file with `pixel_values` and `image_grid_thw` (from `dualpath preprocess`).
    #[arg(long)]
    pub pixels: Option<PathBuf>,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let device = default_device();
    let ck = Checkpoint::load(&args.model, &device, compute_dtype(&device))?;
    let (pixels, grids) = match (&args.image, &args.pixels) {
        (Some(img), _) => {
            let pp = args.model.join("preprocessor_config.json");
            let cfg = if pp.is_file() {
                ImageProcessorConfig::from_file(&pp)?
            } else {
                ImageProcessorConfig::default()
            };
            let p = preprocess_file(img, &cfg)?;
            (p.to_tensor(&device)?, vec![p.grid_thw])
        }
        (None, Some(px)) => dualpath_qwen3vl::io::load_pixels(px, &device)?,
        (None, None) => unreachable!("clap requires one input"),
    };
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
    let start = Instant::now();
    let out = vision.forward(&pixels, &grids)?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    dualpath_qwen3vl::io::save_features(&args.out, &out)?;
    eprintln!(
        "encode: {} visual tokens x {} in {ms:.1} ms -> {}",
        out.embeds.dim(0)?,
        out.embeds.dim(1)?,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
