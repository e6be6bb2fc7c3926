//! `dualpath encode --model DIR (--image PATH | --pixels FILE) --out FILE`: runs a
//! Qwen3-VL checkpoint's vision tower and writes `embeds`, `deepstack_0..2`
//! (f32 `[N, out_hidden_size]`). With `--onnx FILE` the same contract runs through
//! the ONNX Runtime backend (docs/onnx-encoder.md) instead of candle.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use dualpath_encoder_onnx::{OnnxEncoder, OnnxEncoderConfig};
use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig};
use dualpath_qwen3vl::{Checkpoint, VisionModel};

/// Arguments of `dualpath encode`.
#[derive(Debug, clap::Args)]
#[command(
    group(clap::ArgGroup::new("input").required(true).args(["image", "pixels"])),
    after_help = "Examples:\n  dualpath encode --model ckpt/ --image frame.png --out features.safetensors\n  \
        ORT_DYLIB_PATH=$(scripts/ort-dylib.sh) dualpath encode --onnx vision.onnx --pixels px.safetensors --out f.safetensors"
)]
pub struct Args {
    /// Hugging Face Qwen3-VL folder (config.json + safetensors); with `--onnx`, only its
    /// preprocessor_config.json is read (for `--image`), and it may be left out.
    #[arg(long, required_unless_present = "onnx")]
    pub model: Option<PathBuf>,
    /// Run this ONNX export of the vision tower (docs/onnx-encoder.md) through ONNX
    /// Runtime instead of the candle tower; the library comes from `ORT_DYLIB_PATH`.
    #[arg(long, value_name = "FILE")]
    pub onnx: Option<PathBuf>,
    /// Image to preprocess (the folder's preprocessor_config.json applies when present).
    #[arg(long)]
    pub image: Option<PathBuf>,
    /// Safetensors file with `pixel_values` and `image_grid_thw` (from `dualpath preprocess`).
    #[arg(long)]
    pub pixels: Option<PathBuf>,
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
    let (pixels, grids) = match (&args.image, &args.pixels) {
        (Some(img), _) => {
            let cfg = match &args.model {
                Some(model) => ImageProcessorConfig::of_checkpoint(model)?,
                None => ImageProcessorConfig::default(),
            };
            let p = preprocess_file(img, &cfg)?;
            (p.to_tensor(&device)?, vec![p.grid_thw])
        }
        (None, Some(px)) => dualpath_qwen3vl::io::load_pixels(px, &device)?,
        (None, None) => unreachable!("clap requires one input"),
    };
    let start = Instant::now();
    let out = match (&args.onnx, &args.model) {
        (Some(onnx), _) => {
            let [grid] = grids.as_slice() else {
                anyhow::bail!("the ONNX encoder contract takes one image; {} grids given", grids.len());
            };
            let mut encoder = OnnxEncoder::load(&OnnxEncoderConfig::new(onnx), &device)?;
            encoder.encode(&pixels, *grid)?
        }
        (None, Some(model)) => {
            let ck = Checkpoint::load(model, &device, args.compute.dtype.dtype())?;
            let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
            vision.forward(&pixels, &grids)?
        }
        (None, None) => unreachable!("clap requires --model or --onnx"),
    };
    let ms = start.elapsed().as_secs_f64() * 1e3;
    dualpath_qwen3vl::io::save_features(&args.out, &out)?;
    eprintln!(
        "encode: {} visual tokens x {} in {ms:.1} ms (load included) -> {}",
        out.embeds.dim(0)?,
        out.embeds.dim(1)?,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
