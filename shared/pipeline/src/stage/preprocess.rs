//! Stage 1: image file -> pixel patches `[N, 1536]` + grid `(t, h, w)`, as Qwen3-VL's image
//! processor (bit-exact; `dualpath_qwen3vl::preprocess`). An image that is missing,
//! unreadable or over the pixel limit is `bad_input` for its frame, never a stage failure.

use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig, Preprocessed};

use crate::config::PipelineConfig;
use crate::scene::FrameInput;
use crate::stage::{Cancelled, Stage};
use crate::PipelineError;

/// The preprocess stage.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    cfg: ImageProcessorConfig,
}

impl Preprocessor {
    /// The planner's `preprocessor_config.json` (Qwen3-VL's defaults when absent) with the
    /// run config's `[preprocess]` overrides.
    pub fn load(config: &PipelineConfig) -> Result<Preprocessor, PipelineError> {
        let file = config.planner_dir().join("preprocessor_config.json");
        let mut cfg = if file.is_file() {
            ImageProcessorConfig::from_file(&file)?
        } else {
            ImageProcessorConfig::default()
        };
        let p = &config.preprocess;
        cfg.min_pixels = p.min_pixels.unwrap_or(cfg.min_pixels);
        cfg.max_pixels = p.max_pixels.unwrap_or(cfg.max_pixels);
        cfg.max_input_pixels = p.max_input_pixels.unwrap_or(cfg.max_input_pixels);
        cfg.max_input_bytes = p.max_input_bytes.unwrap_or(cfg.max_input_bytes);
        cfg.validate().map_err(|e| PipelineError::Config(format!("[preprocess]: {e}")))?;
        Ok(Preprocessor { cfg })
    }
}

impl Stage for Preprocessor {
    type Input = FrameInput;
    type Output = Preprocessed;

    /// Preprocesses the frame's image; an image that cannot be used is `bad_input`.
    fn work(&mut self, frame: FrameInput, _: Cancelled) -> Result<Preprocessed, PipelineError> {
        preprocess_file(&frame.image, &self.cfg).map_err(|e| PipelineError::Input(e.to_string()))
    }
}
