//! One frame's M feature maps, as the encoder writes them.

use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::error::{ArbiterError, Result};

/// The M feature maps of one frame, each `[N_l, feature_dim]` (the N_l may differ).
#[derive(Debug, Clone)]
pub struct FeatureMaps {
    levels: Vec<Tensor>,
}

impl FeatureMaps {
    /// Checks that every map is a non-empty `[N, width]` matrix of one common width.
    pub fn new(levels: Vec<Tensor>) -> Result<Self> {
        if levels.is_empty() {
            return Err(ArbiterError::BadInput("no feature maps given".into()));
        }
        let mut width = None;
        for (i, t) in levels.iter().enumerate() {
            let (n, w) = t.dims2().map_err(|_| {
                ArbiterError::BadInput(format!(
                    "feature map {i} has shape {:?}, expected [N, width]",
                    t.dims()
                ))
            })?;
            if n == 0 {
                return Err(ArbiterError::BadInput(format!("feature map {i} has no tokens")));
            }
            if *width.get_or_insert(w) != w {
                return Err(ArbiterError::BadInput(format!(
                    "feature map {i} has width {w}, map 0 has {}",
                    width.unwrap_or(w)
                )));
            }
        }
        Ok(Self { levels })
    }

    /// Reads the maps named `names` (in that order) from a safetensors file, as f32.
    pub fn from_safetensors(path: &Path, names: &[String], device: &Device) -> Result<Self> {
        if !path.is_file() {
            return Err(ArbiterError::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "features file not found"),
            ));
        }
        let mut all = candle_core::safetensors::load(path, device)?;
        let mut levels = Vec::with_capacity(names.len());
        for name in names {
            let t = all.remove(name).ok_or_else(|| ArbiterError::MissingFeature {
                path: path.to_path_buf(),
                name: name.clone(),
            })?;
            levels.push(t.to_dtype(DType::F32)?);
        }
        Self::new(levels)
    }

    /// The maps in level order.
    pub fn levels(&self) -> &[Tensor] {
        &self.levels
    }

    /// Width shared by all maps.
    pub fn width(&self) -> usize {
        self.levels[0].dims()[1]
    }

    /// Tokens per map.
    pub fn tokens_per_level(&self) -> Vec<usize> {
        self.levels.iter().map(|t| t.dims()[0]).collect()
    }

    /// Total tokens over all maps (the length of the concatenated memory).
    pub fn total_tokens(&self) -> usize {
        self.tokens_per_level().iter().sum()
    }
}
