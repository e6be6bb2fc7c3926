//! Stage 3: the M feature maps -> P_complex, by the Arbiter (`dualpath_arbiter`), before any
//! text is decoded.

use candle_core::Tensor;
use dualpath_arbiter::{Arbiter, FeatureMaps};

use crate::config::PipelineConfig;
use crate::stage::{Cancelled, Features, Stage};
use crate::PipelineError;

/// The arbiter stage.
#[derive(Debug)]
pub struct ArbiterStage {
    net: Arbiter,
}

impl ArbiterStage {
    /// Loads the Arbiter folder of the config onto `[compute] arbiter_device` (f32).
    pub fn load(config: &PipelineConfig) -> Result<ArbiterStage, PipelineError> {
        let dir = config.arbiter_dir();
        let device = config.compute.arbiter_device().open()?;
        let net = Arbiter::load(&dir, &device).map_err(|e| {
            PipelineError::Model(format!("cannot load the Arbiter from {}: {e}", dir.display()))
        })?;
        Ok(ArbiterStage { net })
    }
}

impl Stage for ArbiterStage {
    type Input = Features;
    type Output = f32;

    /// P_complex of one frame's maps (embeddings, then the DeepStack levels). Non-finite maps
    /// or a non-finite score are errors: a NaN must never be routed.
    fn work(&mut self, f: Features, _: Cancelled) -> Result<f32, PipelineError> {
        f.check_finite()?;
        let maps: Vec<Tensor> = f.vision.feature_maps().into_iter().cloned().collect();
        let frame =
            FeatureMaps::new(maps).map_err(|e| PipelineError::Model(format!("Arbiter input: {e}")))?;
        let p = self.net.score(&frame).map_err(|e| PipelineError::Model(format!("Arbiter: {e}")))?;
        if !(0.0..=1.0).contains(&p) {
            return Err(PipelineError::Stage(format!("Arbiter returned P_complex {p}, outside [0, 1]")));
        }
        Ok(p)
    }
}
