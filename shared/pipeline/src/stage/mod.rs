//! The work of each stage, in pipeline order, independent of how frames arrive: every stage
//! implements [`Stage`], and the stage processes (`crate::process`) and the monolithic runner
//! (`crate::monolithic`) call the same `work`, so both modes compute the same thing.
//!
//! 1. [`preprocess`]: image file or camera frame -> pixel patches + grid (Qwen3-VL's
//!    processor).
//! 2. [`encoder`]: pixel patches -> the M = 4 feature maps (Qwen3-VL vision tower).
//! 3. [`arbiter`]: feature maps -> P_complex.
//! 4. [`decoder`]: feature maps + prompt -> answer text (fast: one action line; slow: S-CoT).

pub mod arbiter;
pub mod decoder;
pub mod encoder;
pub mod preprocess;

use candle_core::Tensor;
use dualpath_qwen3vl::VisionOutput;

use crate::scene::FrameInput;
use crate::PipelineError;

/// Polled where a stage's work can stop early (between decode tokens): `true` means the frame
/// was cancelled.
pub type Cancelled<'a> = &'a mut dyn FnMut() -> bool;

/// One stage's work on one frame: its input (joined from the stage's input topics in the
/// pipeline), a computation with no I/O, and its output.
pub trait Stage {
    /// What the work reads.
    type Input;
    /// What it produces.
    type Output;

    /// Works on one frame. `cancelled` is polled where the work can stop early (between
    /// decode tokens). [`PipelineError::BadInput`] means the frame's input is unusable
    /// (`bad_input`), any other error that the stage failed on this frame.
    fn work(&mut self, input: Self::Input, cancelled: Cancelled) -> Result<Self::Output, PipelineError>;

    /// What a `garbage` fault puts in place of the output (decoders only).
    fn garbage(&self) -> Option<Self::Output> {
        None
    }

    /// What a `nan` fault makes of the output: the same with non-finite values (the encoder
    /// only).
    fn poisoned(&self, _output: &Self::Output) -> Result<Option<Self::Output>, PipelineError> {
        Ok(None)
    }
}

/// Pixel patches `[N, patch_dim]` of one image and its grid `(t, h, w)`.
#[derive(Debug, Clone)]
pub struct Pixels {
    /// The patches.
    pub values: Tensor,
    /// The grid in patches.
    pub grid: [usize; 3],
}

/// The M feature maps of one frame and its grid.
#[derive(Debug, Clone)]
pub struct Features {
    /// Embeddings and DeepStack levels.
    pub vision: VisionOutput,
    /// The grid in patches.
    pub grid: [usize; 3],
}

impl Features {
    /// Refuses maps with a non-finite value: a NaN must never be routed or decoded.
    pub fn check_finite(&self) -> Result<(), PipelineError> {
        for (i, m) in self.vision.feature_maps().into_iter().enumerate() {
            let s = m.sum_all()?.to_dtype(candle_core::DType::F32)?.to_scalar::<f32>()?;
            if !s.is_finite() {
                return Err(PipelineError::Stage(format!("feature map {i} has non-finite values")));
            }
        }
        Ok(())
    }
}

/// What a decoder reads: the frame (ego state and command, for the prompt) and its maps.
#[derive(Debug, Clone)]
pub struct DecodeInput {
    /// The frame.
    pub frame: FrameInput,
    /// Its feature maps.
    pub features: Features,
}

/// Copies a tensor's f32 values into `dst` (one copy: the tensor's own storage to `dst`),
/// returning the bytes copied. `dst` must hold exactly the tensor's element count.
pub fn copy_tensor_into(t: &Tensor, dst: &mut [f32]) -> Result<usize, PipelineError> {
    let t = t.to_dtype(candle_core::DType::F32)?.contiguous()?;
    if t.elem_count() != dst.len() {
        return Err(PipelineError::Stage(format!(
            "tensor of {} values into a buffer of {}",
            t.elem_count(),
            dst.len()
        )));
    }
    let (storage, layout) = t.storage_and_layout();
    let candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)) = &*storage else {
        // Every stage runs on the CPU.
        return Err(PipelineError::Stage("tensor is not an f32 tensor in CPU memory".into()));
    };
    let start = layout.start_offset();
    dst.copy_from_slice(&v[start..start + dst.len()]);
    Ok(std::mem::size_of_val(dst))
}
