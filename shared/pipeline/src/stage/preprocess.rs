//! Stage 1: image file -> pixel patches `[N, 1536]` + grid `(t, h, w)`, as Qwen3-VL's image
//! processor (bit-exact; `dualpath_qwen3vl::preprocess`). An image that is missing,
//! unreadable or over the pixel limit is `bad_input` for its frame, never a stage failure.

use dualpath_qwen3vl::preprocess::{preprocess_file, ImageProcessorConfig, Preprocessed};

use crate::config::PipelineConfig;
use crate::scene::FrameInput;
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

impl Stage for Preprocessor {
    type Input = FrameInput;
    type Output = Preprocessed;

    /// Preprocesses the frame's image; an image that cannot be used is `bad_input`.
    fn work(&mut self, frame: FrameInput, _: Cancelled) -> Result<Preprocessed, PipelineError> {
        preprocess_file(&frame.image, &self.cfg).map_err(|e| PipelineError::Input(e.to_string()))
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
        let frame = FrameInput {
            id: "huge".into(),
            image: path.clone(),
            ego: dualpath_qwen3vl::prompts::EgoState { speed_mps: 1.0, accel_mps2: 0.0, yaw_rate_rps: 0.0 },
            command: crate::scene::Command::Straight,
        };
        let e = p.work(frame, &mut || false).unwrap_err();
        assert!(matches!(e, PipelineError::Input(_)) && e.to_string().contains("5000"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
