//! Stage 2: pixel patches -> the M = 4 feature maps (final visual embeddings + the three
//! DeepStack levels), each `[N, d_model]`, by the planner's Qwen3-VL vision tower: candle on
//! the checkpoint's weights, or onnxruntime on an export of them (`[encoder] backend`).

use candle_core::Device;
use dualpath_encoder_onnx::{OnnxEncoder, OnnxEncoderConfig, OnnxEncoderError};
use dualpath_qwen3vl::{Checkpoint, Precision, Qwen3VLConfig, VisionModel, VisionOutput};

use crate::config::{EncoderBackend, PipelineConfig};
use crate::stage::{Cancelled, Features, Pixels, Stage};
use crate::PipelineError;

/// The encoder stage.
#[derive(Debug)]
pub struct Encoder {
    tower: Tower,
    feature_dim: usize,
    device: Device,
}

/// The backend that runs the vision tower.
#[derive(Debug)]
enum Tower {
    Candle(VisionModel),
    Onnx(OnnxEncoder),
}

impl Encoder {
    /// Loads the planner's vision tower on `[compute] encoder_device` in `[compute] dtype`
    /// with the configured backend (ONNX Runtime: the CPU, f32). An ONNX
    /// export must write maps as wide as the planner's config says, which is what the Arbiter
    /// and the decoders read.
    pub fn load(config: &PipelineConfig) -> Result<Encoder, PipelineError> {
        let dir = config.planner_dir();
        match (config.encoder.backend, config.onnx_model()) {
            (EncoderBackend::Onnx, Some(model_path)) => {
                let device = Device::Cpu;
                let compute = &config.compute;
                if compute.encoder_device().is_cuda() || compute.dtype != Precision::F32 {
                    return Err(PipelineError::Config(format!(
                        "encoder.backend = \"onnx\" runs f32 on the CPU; [compute] gives the encoder {} in {}: \
                         use encoder.backend = \"candle\" for another device or dtype",
                        compute.encoder_device(),
                        compute.dtype
                    )));
                }
                let feature_dim =
                    Qwen3VLConfig::from_file(&dir.join("config.json"))?.vision_config.out_hidden_size;
                let threads = config.compute.threads;
                let onnx_config = OnnxEncoderConfig {
                    model_path,
                    dylib_path: config.encoder.ort_dylib.as_deref().map(|p| config.resolve(p)),
                    intra_threads: (threads > 0).then_some(threads),
                };
                let mut onnx = OnnxEncoder::load(&onnx_config, &device).map_err(onnx_load_error)?;
                // Every output is held to the planner's width from here on, by the backend's
                // own output check.
                let declared = onnx.out_hidden_size();
                onnx.expect_out_hidden_size(feature_dim).map_err(|_| {
                    PipelineError::Config(format!(
                        "encoder.onnx_model {} writes maps {} wide, but the planner ({}) reads {feature_dim}: \
                         it is an export of another checkpoint",
                        onnx.model_path().display(),
                        declared.unwrap_or_default(),
                        dir.display()
                    ))
                })?;
                Ok(Encoder { tower: Tower::Onnx(onnx), feature_dim, device })
            }
            (EncoderBackend::Onnx, None) => {
                Err(PipelineError::Config("encoder.backend = \"onnx\" needs encoder.onnx_model".into()))
            }
            (EncoderBackend::Candle, _) => {
                let device = config.compute.encoder_device().open()?;
                let ck = Checkpoint::load(&dir, &device, config.compute.dtype.dtype())?;
                let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
                let feature_dim = vision.config().out_hidden_size;
                Ok(Encoder { tower: Tower::Candle(vision), feature_dim, device })
            }
        }
    }

    /// Width of each feature map.
    pub fn feature_dim(&self) -> usize {
        self.feature_dim
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    fn forward(&mut self, px: &Pixels) -> Result<VisionOutput, PipelineError> {
        match &mut self.tower {
            Tower::Candle(vision) => Ok(vision.forward(&px.values, &[px.grid])?),
            Tower::Onnx(onnx) => {
                onnx.encode(&px.values, px.grid).map_err(|e| PipelineError::Stage(e.to_string()))
            }
        }
    }
}

/// A load error of the ONNX backend, naming the pipeline's keys where a key would fix it.
fn onnx_load_error(e: OnnxEncoderError) -> PipelineError {
    match e {
        OnnxEncoderError::RuntimeNotConfigured => PipelineError::Config(
            "encoder.backend = \"onnx\" needs onnxruntime: set encoder.ort_dylib or ORT_DYLIB_PATH to \
             libonnxruntime.so.* (scripts/ort-dylib.sh prints the onnxruntime wheel's)"
                .into(),
        ),
        OnnxEncoderError::RuntimeNotFound { path, origin } => {
            let origin =
                if origin == dualpath_encoder_onnx::ORT_DYLIB_ENV { origin } else { "encoder.ort_dylib" };
            PipelineError::Config(format!(
                "onnxruntime library {} (from {origin}) does not exist",
                path.display()
            ))
        }
        other => PipelineError::Model(format!("the ONNX encoder: {other}")),
    }
}

impl Stage for Encoder {
    type Input = Pixels;
    type Output = Features;

    /// Encodes the `[N, patch_dim]` pixel patches of one image.
    fn work(&mut self, px: Pixels, _: Cancelled) -> Result<Features, PipelineError> {
        let vision = self.forward(&px)?;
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
