//! Stage 2: pixel patches -> the M = 4 feature maps (final visual embeddings + the three
//! DeepStack levels), each `[N, d_model]`, by the planner's Qwen3-VL vision tower.

use candle_core::Device;
use dualpath_qwen3vl::{Checkpoint, VisionModel};

use crate::config::PipelineConfig;
use crate::stage::{Cancelled, Features, Pixels, Stage};
use crate::PipelineError;

/// The encoder stage.
#[derive(Debug)]
pub struct Encoder {
    vision: VisionModel,
    device: Device,
}

impl Encoder {
    /// Loads the planner's vision tower (f32 on CPU).
    pub fn load(config: &PipelineConfig) -> Result<Encoder, PipelineError> {
        let device = Device::Cpu;
        let dir = config.planner_dir();
        let ck = Checkpoint::load(&dir, &device, candle_core::DType::F32)?;
        let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
        Ok(Encoder { vision, device })
    }

    /// Width of each feature map.
    pub fn feature_dim(&self) -> usize {
        self.vision.config().out_hidden_size
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

impl Stage for Encoder {
    type Input = Pixels;
    type Output = Features;

    /// Encodes the `[N, patch_dim]` pixel patches of one image.
    fn work(&mut self, px: Pixels, _: Cancelled) -> Result<Features, PipelineError> {
        let vision = self.vision.forward(&px.values, &[px.grid])?;
        if vision.deepstack.len() != 3 {
            return Err(PipelineError::Stage(format!(
                "vision tower returned {} DeepStack levels, the pipeline carries 3",
                vision.deepstack.len()
            )));
        }
        Ok(Features { vision, grid: px.grid })
    }

    /// The maps with the embeddings turned to NaN.
    fn poisoned(&self, out: &Features) -> Result<Option<Features>, PipelineError> {
        let mut vision = out.vision.clone();
        vision.embeds = vision.embeds.affine(f64::NAN, 0.0)?;
        Ok(Some(Features { vision, grid: out.grid }))
    }
}
