//! The Arbiter's `config.json`: shapes of the query Transformer, read with serde.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{ArbiterError, Result};

/// The default `feature_names`: Qwen3-VL's maps ([`dualpath_qwen3vl::FEATURE_MAP_NAMES`]).
fn default_feature_names() -> Vec<String> {
    dualpath_qwen3vl::FEATURE_MAP_NAMES.iter().map(|s| s.to_string()).collect()
}

/// Shapes and constants of one Arbiter network (the folder's `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArbiterConfig {
    /// K: number of learnable queries, the global complexity token `q_cls` included (>= 2).
    pub num_queries: usize,
    /// Number of Transformer blocks.
    pub depth: usize,
    /// Attention heads (cross- and self-attention alike); must divide `d_model`.
    pub num_heads: usize,
    /// Width of the queries and of every block.
    pub d_model: usize,
    /// M: number of feature maps read per frame.
    pub num_levels: usize,
    /// Width of each incoming feature map (Qwen3-VL's `out_hidden_size`).
    pub feature_dim: usize,
    /// Hidden width of each block's MLP as a multiple of `d_model`.
    pub mlp_ratio: f64,
    /// Hidden width of the classification head `MLP_head`.
    pub head_hidden_dim: usize,
    /// Epsilon of every LayerNorm.
    pub norm_eps: f64,
    /// Tensor names of the M maps in a features file, in level order.
    #[serde(default = "default_feature_names")]
    pub feature_names: Vec<String>,
}

impl ArbiterConfig {
    /// The `tiny` preset: reads the tiny Qwen3-VL preset's features (`out_hidden_size` 64).
    pub fn tiny() -> Self {
        Self {
            num_queries: 4,
            depth: 2,
            num_heads: 2,
            d_model: 32,
            num_levels: 4,
            feature_dim: 64,
            mlp_ratio: 4.0,
            head_hidden_dim: 32,
            norm_eps: 1e-6,
            feature_names: default_feature_names(),
        }
    }

    /// The `small` preset: the tiny Arbiter reading the small Qwen3-VL preset's features
    /// (`out_hidden_size` 128); only the input norm and projection are wider.
    pub fn small() -> Self {
        Self { feature_dim: 128, ..Self::tiny() }
    }

    /// The `mid` preset: the tiny Arbiter reading the mid Qwen3-VL benchmark preset's
    /// 512-wide features.
    pub fn mid() -> Self {
        Self { feature_dim: 512, ..Self::tiny() }
    }

    /// The `qwen3vl-4b` preset, the lightweight Arbiter for Qwen3-VL-4B: the M = 4 maps of
    /// width 2560 are normalised and projected down to d_model = 256 once, before any
    /// attention, so every block runs at width 256; K = 16 (q_cls + 15 local), 2 blocks,
    /// 8 heads of 32. 2.8 M parameters, 0.66 M of them the 2560 -> 256 projection.
    pub fn qwen3vl_4b() -> Self {
        Self {
            num_queries: 16,
            depth: 2,
            num_heads: 8,
            d_model: 256,
            num_levels: 4,
            feature_dim: 2560,
            mlp_ratio: 4.0,
            head_hidden_dim: 128,
            norm_eps: 1e-6,
            feature_names: default_feature_names(),
        }
    }

    /// The `qwen3vl-2b` preset: `qwen3vl-4b` reading Qwen3-VL-2B's 2048-wide maps.
    pub fn qwen3vl_2b() -> Self {
        Self { feature_dim: 2048, ..Self::qwen3vl_4b() }
    }

    /// The `qwen3vl-4b-wide` preset: the paper's literal shape, queries and blocks at
    /// d_model = 2560 (218 M parameters, seconds per frame on a CPU). Kept as the reference
    /// the lightweight `qwen3vl-4b` is measured against.
    pub fn qwen3vl_4b_wide() -> Self {
        Self {
            num_queries: 16,
            depth: 2,
            num_heads: 20,
            d_model: 2560,
            num_levels: 4,
            feature_dim: 2560,
            mlp_ratio: 4.0,
            head_hidden_dim: 640,
            norm_eps: 1e-6,
            feature_names: default_feature_names(),
        }
    }

    /// A preset by name: `tiny`, `small`, `mid`, `qwen3vl-2b` (alias `2b`), `qwen3vl-4b` (alias
    /// `4b`) or `qwen3vl-4b-wide`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "mid" => Ok(Self::mid()),
            "qwen3vl-2b" | "2b" => Ok(Self::qwen3vl_2b()),
            "qwen3vl-4b" | "4b" => Ok(Self::qwen3vl_4b()),
            "qwen3vl-4b-wide" => Ok(Self::qwen3vl_4b_wide()),
            other => Err(ArbiterError::UnknownPreset(other.to_string())),
        }
    }

    /// Hidden width of each block's MLP: `round(d_model * mlp_ratio)`.
    pub fn mlp_hidden_dim(&self) -> usize {
        (self.d_model as f64 * self.mlp_ratio).round() as usize
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.num_heads.max(1)
    }

    /// Checks the relations the network relies on; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ArbiterError::InvalidConfig(m));
        if self.num_queries < 2 {
            return bad(format!(
                "num_queries ({}) must be at least 2: q_cls plus at least one local query",
                self.num_queries
            ));
        }
        if self.depth == 0 {
            return bad("depth must be at least 1".into());
        }
        if self.d_model == 0 || self.num_heads == 0 || !self.d_model.is_multiple_of(self.num_heads) {
            return bad(format!(
                "d_model ({}) must be a positive multiple of num_heads ({})",
                self.d_model, self.num_heads
            ));
        }
        if self.num_levels == 0 {
            return bad("num_levels must be at least 1".into());
        }
        if self.feature_dim == 0 {
            return bad("feature_dim must be positive".into());
        }
        if !(self.mlp_ratio.is_finite() && self.mlp_hidden_dim() > 0) {
            return bad(format!("mlp_ratio ({}) must give a positive MLP width", self.mlp_ratio));
        }
        if self.head_hidden_dim == 0 {
            return bad("head_hidden_dim must be positive".into());
        }
        if !(self.norm_eps.is_finite() && self.norm_eps > 0.0) {
            return bad(format!("norm_eps ({}) must be positive", self.norm_eps));
        }
        if self.feature_names.len() != self.num_levels {
            return bad(format!(
                "feature_names has {} entries, num_levels is {}",
                self.feature_names.len(),
                self.num_levels
            ));
        }
        Ok(())
    }

    /// Reads and validates a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ArbiterError::io(path, e))?;
        let cfg: Self = serde_json::from_str(&text)
            .map_err(|cause| ArbiterError::ConfigParse { path: path.to_path_buf(), cause })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Writes the config as pretty JSON.
    pub fn to_file(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self)
            .map_err(|cause| ArbiterError::ConfigParse { path: path.to_path_buf(), cause })?;
        std::fs::write(path, text + "\n").map_err(|e| ArbiterError::io(path, e))
    }
}
