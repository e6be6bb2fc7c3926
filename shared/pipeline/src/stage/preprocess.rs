//! Stage 1: an image file or a camera frame -> pixel patches `[N, 1536]` + grid `(t, h, w)`,
//! as Qwen3-VL's image processor (bit-exact; `dualpath_qwen3vl::preprocess`). An image that is
//! missing, unreadable or over the pixel limit is `bad_input` for its frame, never a stage
//! failure. A camera frame's pixels are read in place, in shared memory.

use std::path::PathBuf;

use dualpath_qwen3vl::preprocess::{
    preprocess_file, preprocess_pixels, preprocess_pixels_into, ImageProcessorConfig, PixelView, Preprocessed,
};
use dualpath_tensorbus::{CameraSample, DetachedTensorSample};

use crate::config::PipelineConfig;
use crate::stage::{Cancelled, Stage};
use crate::PipelineError;

/// How many input pixels an image may declare per pixel of the budget (`max_pixels`) when
/// `preprocess.max_input_pixels` is not set: 256, so the tiny budget (65,536 px) takes up to
/// 16.7 Mpx (a 4K camera frame is 8.3 Mpx) and Qwen3-VL's (16.7 Mpx) the 64 Mpx default.
pub const INPUT_PER_BUDGET_PIXEL: u64 = 256;

/// The preprocess stage.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    cfg: ImageProcessorConfig,
}

impl Preprocessor {
    /// The processor settings in use.
    pub fn image_config(&self) -> &ImageProcessorConfig {
        &self.cfg
    }

    /// The planner's `preprocessor_config.json` (Qwen3-VL's defaults when absent) with the
    /// run config's `[preprocess]` overrides.
    pub fn load(config: &PipelineConfig) -> Result<Preprocessor, PipelineError> {
        let mut cfg = ImageProcessorConfig::of_checkpoint(&config.planner_dir())?;
        let p = &config.preprocess;
        cfg.min_pixels = p.min_pixels.unwrap_or(cfg.min_pixels);
        cfg.max_pixels = p.max_pixels.unwrap_or(cfg.max_pixels);
        // Unless set, the input limit follows the pixel budget: decoding an image costs time
        // and memory by its size, and one far beyond what is kept of it (an 8000² PNG: about
        // 1 s and 700 MB, near the heartbeat timeout) buys nothing.
        cfg.max_input_pixels = p
            .max_input_pixels
            .unwrap_or_else(|| cfg.max_input_pixels.min(INPUT_PER_BUDGET_PIXEL * cfg.max_pixels as u64));
        cfg.max_input_bytes = p.max_input_bytes.unwrap_or(cfg.max_input_bytes);
        cfg.validate().map_err(|e| PipelineError::Config(format!("[preprocess]: {e}")))?;
        Ok(Preprocessor { cfg })
    }
}

/// The image the preprocess stage reads for a frame.
#[derive(Debug)]
pub enum ImageInput {
    /// An image file (replay).
    File(PathBuf),
    /// A camera frame, read in place in shared memory, and (in the stage process) the loaned
    /// `pixels` sample its patches are written into: no copy on either side.
    Camera {
        /// The client's sample.
        frame: CameraSample,
        /// The output sample, sized for the frame.
        into: Option<DetachedTensorSample>,
    },
}

/// What the preprocess stage produces: patches in its own memory, or already written into
/// the loaned shared-memory sample (a camera frame in the stage process).
#[derive(Debug)]
pub enum Patches {
    /// In this process's memory (replay, monolithic, tools).
    Owned(Preprocessed),
    /// In the loaned `pixels` sample, ready to send.
    Loaned(DetachedTensorSample),
}

impl Patches {
    /// The patches as a value, for callers that compute in this process.
    pub fn owned(self) -> Result<Preprocessed, PipelineError> {
        match self {
            Patches::Owned(p) => Ok(p),
            Patches::Loaned(_) => {
                Err(PipelineError::Stage("the patches were written into shared memory".into()))
            }
        }
    }
}

impl ImageInput {
    /// The image file of a replay frame; a camera frame has none (its sample is the preprocess
    /// stage's ports' to find), which is bad input for a file reader.
    pub fn file_of(frame: &crate::scene::FrameInput) -> Result<ImageInput, PipelineError> {
        match frame.image.file() {
            Some(p) => Ok(ImageInput::File(p.to_path_buf())),
            None => Err(PipelineError::BadInput(format!(
                "frame `{}` is a camera frame, not an image file",
                frame.id
            ))),
        }
    }
}

impl Stage for Preprocessor {
    type Input = ImageInput;
    type Output = Patches;

    /// Preprocesses the frame's image; an image that cannot be used is `bad_input`.
    fn work(&mut self, image: ImageInput, _: Cancelled) -> Result<Patches, PipelineError> {
        match image {
            ImageInput::File(path) => preprocess_file(&path, &self.cfg)
                .map(Patches::Owned)
                .map_err(|e| PipelineError::BadInput(e.to_string())),
            ImageInput::Camera { frame, into } => {
                let h = *frame.header();
                let pixels = frame.pixels().map_err(PipelineError::BadInput)?;
                let format =
                    h.format().ok_or_else(|| PipelineError::BadInput("unknown pixel format".into()))?;
                let view = PixelView {
                    data: pixels,
                    width: h.width as usize,
                    height: h.height as usize,
                    stride: h.stride as usize,
                    bytes_per_pixel: format.bytes_per_pixel(),
                    rgb_offsets: format.rgb_offsets(),
                };
                let bad = |e: String| PipelineError::BadInput(format!("camera frame {}: {e}", h.frame_id));
                match into {
                    Some(mut sample) => {
                        let grid = preprocess_pixels_into(&view, &self.cfg, sample.tensor_mut::<f32>(0)?)
                            .map_err(bad)?;
                        sample.tensor_mut::<i64>(1)?.copy_from_slice(&grid.map(|g| g as i64));
                        Ok(Patches::Loaned(sample))
                    }
                    None => preprocess_pixels(&view, &self.cfg).map(Patches::Owned).map_err(bad),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(extra: &str) -> PipelineConfig {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let text = format!(
            "[models]\nplanner = \"models/tiny-planner\"\narbiter = \"models/tiny-arbiter\"\n[preprocess]\nmax_pixels = 65536\n{extra}"
        );
        PipelineConfig::from_toml(&text, &root).unwrap()
    }

    #[test]
    fn the_input_limit_follows_the_pixel_budget_unless_set() {
        let p = Preprocessor::load(&config("")).unwrap();
        assert_eq!(p.cfg.max_input_pixels, 256 * 65536);
        let p = Preprocessor::load(&config("max_input_pixels = 100000000\n")).unwrap();
        assert_eq!(p.cfg.max_input_pixels, 100_000_000);
    }

    #[test]
    fn an_image_far_over_the_budget_is_bad_input_before_it_is_decoded() {
        let dir = std::env::temp_dir().join(format!("dualpath-budget-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("huge.png");
        // 5000 x 4000 = 20 Mpx, over 256 x 65536; black, so the file is small.
        image::RgbImage::new(5000, 4000).save(&path).unwrap();
        let mut p = Preprocessor::load(&config("")).unwrap();
        let e = p.work(ImageInput::File(path.clone()), &mut || false).unwrap_err();
        assert!(matches!(e, PipelineError::BadInput(_)) && e.to_string().contains("5000"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
