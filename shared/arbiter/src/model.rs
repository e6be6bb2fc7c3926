//! The Arbiter network: K learnable queries read M projected feature maps through a stack
//! of blocks; `P_complex = sigmoid(MLP_head(LN(q_cls)))`.
//!
//! ```text
//! memory = concat_l( input_proj(input_norm(F_l)) + level_embed[l] )    [L = sum N_l, D]
//! x      = queries                                                     [K, D]
//! x      = block_i(x, memory)   for i in 0..depth                      (see block.rs)
//! P      = sigmoid(head(final_norm(x[0])))
//! ```
//!
//! One input norm and projection is shared by all levels (all maps live in the language
//! model's embedding space); the learned level embedding tells the levels apart. Tokens
//! carry no position embedding, so the score is invariant to the order of tokens within a
//! map. Frames of different N are batched by zero padding the memory and masking the
//! padded keys with -inf, which gives the same result as scoring each frame alone.

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarMap};

use crate::block::ArbiterBlock;
use crate::config::ArbiterConfig;
use crate::error::{ArbiterError, Result};
use crate::features::FeatureMaps;
use crate::layer_norm::LayerNorm;
use crate::mlp::{linear, Mlp};
use crate::weights::{load_varmap, random_varmap, save_varmap, Params};

/// File names inside an Arbiter folder.
pub const CONFIG_FILE: &str = "config.json";
/// Weights file inside an Arbiter folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// The scene-complexity Arbiter.
#[derive(Clone)]
pub struct Arbiter {
    config: ArbiterConfig,
    device: Device,
    varmap: VarMap,
    queries: Tensor,
    level_embed: Tensor,
    input_norm: LayerNorm,
    input_proj: Linear,
    blocks: Vec<ArbiterBlock>,
    final_norm: LayerNorm,
    head: Mlp,
}

impl std::fmt::Debug for Arbiter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Arbiter")
            .field("config", &self.config)
            .field("device", &self.device)
            .finish_non_exhaustive()
    }
}

impl Arbiter {
    /// Builds the network over the variables of `varmap` (names as in [`crate::weights`]).
    /// The modules share the variables' storage, so an optimiser over
    /// [`Arbiter::trainable_vars`] trains this very instance.
    pub fn from_varmap(config: ArbiterConfig, varmap: VarMap, device: &Device) -> Result<Self> {
        config.validate()?;
        let data = varmap.data().lock().expect("VarMap lock");
        let model = {
            let p = Params::new(&data);
            let d = config.d_model;
            let blocks = (0..config.depth)
                .map(|i| ArbiterBlock::load(&p.pp("blocks").pp(i), &config))
                .collect::<Result<Vec<_>>>()?;
            Self {
                queries: p.get("queries", &[config.num_queries, d])?,
                level_embed: p.get("level_embed", &[config.num_levels, d])?,
                input_norm: LayerNorm::load(&p.pp("input_norm"), config.feature_dim, config.norm_eps)?,
                input_proj: linear(&p.pp("input_proj"), d, config.feature_dim)?,
                blocks,
                final_norm: LayerNorm::load(&p.pp("final_norm"), d, config.norm_eps)?,
                head: Mlp::load(&p.pp("head"), d, config.head_hidden_dim, 1)?,
                config: config.clone(),
                device: device.clone(),
                varmap: varmap.clone(),
            }
        };
        drop(data);
        Ok(model)
    }

    /// A randomly initialised Arbiter; the same seed gives the same weights.
    pub fn init(config: ArbiterConfig, seed: u64, device: &Device) -> Result<Self> {
        config.validate()?;
        let varmap = random_varmap(&config, seed, device)?;
        Self::from_varmap(config, varmap, device)
    }

    /// Loads `dir/config.json` and `dir/model.safetensors`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let config = ArbiterConfig::from_file(&dir.join(CONFIG_FILE))?;
        let varmap = load_varmap(&config, &dir.join(WEIGHTS_FILE), device)?;
        tracing::debug!(dir = %dir.display(), "loaded Arbiter");
        Self::from_varmap(config, varmap, device)
    }

    /// Writes `dir/config.json` and `dir/model.safetensors` (creating `dir`).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| ArbiterError::io(dir, e))?;
        self.config.to_file(&dir.join(CONFIG_FILE))?;
        save_varmap(&self.varmap, &dir.join(WEIGHTS_FILE))
    }

    /// The config.
    pub fn config(&self) -> &ArbiterConfig {
        &self.config
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The variables holding the weights (by name), for an optimiser or a checkpoint.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// All trainable variables.
    pub fn trainable_vars(&self) -> Vec<Var> {
        self.varmap.all_vars()
    }

    /// Number of scalar parameters.
    pub fn num_parameters(&self) -> usize {
        self.trainable_vars().iter().map(|v| v.elem_count()).sum()
    }

    fn check_frame(&self, i: usize, f: &FeatureMaps) -> Result<()> {
        if f.levels().len() != self.config.num_levels {
            return Err(ArbiterError::BadInput(format!(
                "frame {i} has {} feature maps, the Arbiter reads {}",
                f.levels().len(),
                self.config.num_levels
            )));
        }
        if f.width() != self.config.feature_dim {
            return Err(ArbiterError::BadInput(format!(
                "frame {i} has feature width {}, the Arbiter's feature_dim is {}",
                f.width(),
                self.config.feature_dim
            )));
        }
        Ok(())
    }

    /// The complexity logit of every frame, `[B]` (before the sigmoid; what a BCE-with-logits
    /// loss takes). Frames may have different token counts.
    pub fn forward_logits(&self, frames: &[FeatureMaps]) -> Result<Tensor> {
        if frames.is_empty() {
            return Err(ArbiterError::BadInput("empty batch".into()));
        }
        let start = Instant::now();
        let cfg = &self.config;
        let d = cfg.d_model;
        let mut parts = Vec::with_capacity(frames.len() * cfg.num_levels);
        let mut level_ids: Vec<u32> = Vec::new();
        let mut lens = Vec::with_capacity(frames.len());
        for (i, f) in frames.iter().enumerate() {
            self.check_frame(i, f)?;
            for (l, t) in f.levels().iter().enumerate() {
                parts.push(t.to_device(&self.device)?.to_dtype(DType::F32)?);
                level_ids.extend(std::iter::repeat_n(l as u32, t.dims()[0]));
            }
            lens.push(f.total_tokens());
        }
        let tokens = Tensor::cat(&parts, 0)?;
        let total = level_ids.len();
        let level_ids = Tensor::from_vec(level_ids, total, &self.device)?;
        let memory = self
            .input_proj
            .forward(&self.input_norm.forward(&tokens)?)?
            .add(&self.level_embed.index_select(&level_ids, 0)?)?;

        let b = frames.len();
        let max_len = *lens.iter().max().unwrap_or(&0);
        let (memory, mask) = if lens.iter().all(|&n| n == max_len) {
            (memory.reshape((b, max_len, d))?, None)
        } else {
            let mut rows = Vec::with_capacity(b);
            let mut mask = Vec::with_capacity(b * max_len);
            let mut offset = 0;
            for &n in &lens {
                let mut frame = memory.narrow(0, offset, n)?;
                if n < max_len {
                    let pad = Tensor::zeros((max_len - n, d), DType::F32, &self.device)?;
                    frame = Tensor::cat(&[&frame, &pad], 0)?;
                }
                rows.push(frame);
                mask.extend((0..max_len).map(|j| if j < n { 0f32 } else { f32::NEG_INFINITY }));
                offset += n;
            }
            let mask = Tensor::from_vec(mask, (b, 1, 1, max_len), &self.device)?;
            (Tensor::stack(&rows, 0)?, Some(mask))
        };

        let mut x = self.queries.unsqueeze(0)?.broadcast_as((b, cfg.num_queries, d))?.contiguous()?;
        for block in &self.blocks {
            x = block.forward(&x, &memory, mask.as_ref())?;
        }
        let cls = x.narrow(1, 0, 1)?.squeeze(1)?;
        let logits = self.head.forward(&self.final_norm.forward(&cls)?)?.squeeze(1)?;
        tracing::debug!(
            frames = b,
            max_tokens = max_len,
            elapsed_ms = start.elapsed().as_secs_f64() * 1e3,
            "arbiter forward"
        );
        Ok(logits)
    }

    /// P_complex of every frame, `[B]`, each in [0, 1].
    pub fn forward(&self, frames: &[FeatureMaps]) -> Result<Tensor> {
        Ok(candle_nn::ops::sigmoid(&self.forward_logits(frames)?)?)
    }

    /// P_complex of every frame as numbers.
    pub fn score_batch(&self, frames: &[FeatureMaps]) -> Result<Vec<f32>> {
        Ok(self.forward(frames)?.to_vec1::<f32>()?)
    }

    /// P_complex of one frame.
    pub fn score(&self, frame: &FeatureMaps) -> Result<f32> {
        Ok(self.score_batch(std::slice::from_ref(frame))?[0])
    }
}
