//! Qwen3-VL `config.json`, deserialized as transformers 4.57 writes it, and as 5.x writes
//! it: 5.x puts the MRoPE settings and `rope_theta` together in `rope_parameters` where 4.57
//! had `rope_scaling` and a top-level `rope_theta`; both are read into the same fields.
//!
//! Field names and defaults follow `configuration_qwen3_vl.py`; unknown keys
//! (`architectures`, `dtype`, `transformers_version`, ...) are kept in `extra` so a
//! config read and written back keeps them. Presets give the project's random-init
//! shapes and the real 2B/4B shapes.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::Error;

/// `rope_scaling` of the text model: multimodal RoPE sections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RopeScaling {
    /// Frequency pairs given to the temporal, height and width axes (sum = head_dim / 2).
    #[serde(default = "default_mrope_section")]
    pub mrope_section: Vec<usize>,
    /// Whether the T/H/W frequencies are interleaved (Qwen3-VL) rather than chunked (Qwen2-VL).
    #[serde(default = "default_true")]
    pub mrope_interleaved: bool,
    /// RoPE variant; only `default` is supported.
    #[serde(default = "default_rope_type")]
    pub rope_type: String,
    /// Keys this crate does not interpret.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_mrope_section() -> Vec<usize> {
    vec![24, 20, 20]
}
fn default_true() -> bool {
    true
}
fn default_rope_type() -> String {
    "default".into()
}

/// `text_config`: the Qwen3 decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    /// Vocabulary size (rows of `embed_tokens` and `lm_head`).
    #[serde(default = "d_vocab")]
    pub vocab_size: usize,
    /// Residual width.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// MLP width.
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    /// Decoder layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Query heads.
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// Key/value heads (GQA).
    #[serde(default = "d_heads")]
    pub num_key_value_heads: usize,
    /// Per-head width.
    #[serde(default = "d_head_dim")]
    pub head_dim: usize,
    /// MLP activation (`silu`).
    #[serde(default = "d_silu")]
    pub hidden_act: String,
    /// Longest sequence the model was trained for.
    #[serde(default = "d_maxpos")]
    pub max_position_embeddings: usize,
    /// RMSNorm epsilon.
    #[serde(default = "d_eps")]
    pub rms_norm_eps: f64,
    /// RoPE base (4.57's top-level key; 5.x keeps it in `rope_parameters`): read it with
    /// [`TextConfig::rope_theta`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    /// MRoPE settings (4.57's `rope_scaling`, 5.x's `rope_parameters`); absent means
    /// Qwen3-VL's defaults.
    #[serde(default, alias = "rope_parameters")]
    pub rope_scaling: Option<RopeScaling>,
    /// Bias on q/k/v/o projections.
    #[serde(default)]
    pub attention_bias: bool,
    /// The text model's own tie flag: transformers ties `lm_head` to it
    /// (`get_text_config(decoder=True).tie_word_embeddings`).
    #[serde(default)]
    pub tie_word_embeddings: Option<bool>,
    /// Keys this crate does not interpret.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn d_vocab() -> usize {
    151936
}
fn d_hidden() -> usize {
    4096
}
fn d_inter() -> usize {
    22016
}
fn d_layers() -> usize {
    32
}
fn d_heads() -> usize {
    32
}
fn d_head_dim() -> usize {
    128
}
fn d_silu() -> String {
    "silu".into()
}
fn d_maxpos() -> usize {
    128000
}
fn d_eps() -> f64 {
    1e-6
}
fn d_theta() -> f64 {
    5_000_000.0
}

impl TextConfig {
    /// The RoPE base: the top-level `rope_theta` (4.57), else the one inside
    /// `rope_parameters` (5.x), else Qwen3-VL's 5,000,000.
    pub fn rope_theta(&self) -> f64 {
        self.rope_theta
            .or_else(|| self.rope_scaling.as_ref()?.extra.get("rope_theta")?.as_f64())
            .unwrap_or_else(d_theta)
    }

    /// The MRoPE section, Qwen3-VL's default when `rope_scaling` is absent.
    pub fn mrope_section(&self) -> Vec<usize> {
        self.rope_scaling.as_ref().map(|r| r.mrope_section.clone()).unwrap_or_else(default_mrope_section)
    }
}

/// `vision_config`: the ViT with DeepStack mergers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    /// Transformer blocks.
    #[serde(default = "d_vdepth")]
    pub depth: usize,
    /// ViT width.
    #[serde(default = "d_vhidden")]
    pub hidden_size: usize,
    /// MLP activation (`gelu_pytorch_tanh`).
    #[serde(default = "d_gelu_tanh")]
    pub hidden_act: String,
    /// MLP width.
    #[serde(default = "d_vinter")]
    pub intermediate_size: usize,
    /// Attention heads.
    #[serde(default = "d_vheads")]
    pub num_heads: usize,
    /// Image channels.
    #[serde(default = "d_three")]
    pub in_channels: usize,
    /// Spatial patch side in pixels.
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    /// Patches merged per side into one visual token.
    #[serde(default = "d_two")]
    pub spatial_merge_size: usize,
    /// Frames per temporal patch.
    #[serde(default = "d_two")]
    pub temporal_patch_size: usize,
    /// Width of the merged visual tokens (= the text model's hidden size).
    #[serde(default = "d_vout")]
    pub out_hidden_size: usize,
    /// Learned position table size (a square grid).
    #[serde(default = "d_npos")]
    pub num_position_embeddings: usize,
    /// Blocks whose output feeds a DeepStack merger, in order.
    #[serde(default = "d_deepstack")]
    pub deepstack_visual_indexes: Vec<usize>,
    /// Keys this crate does not interpret.
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn d_vdepth() -> usize {
    27
}
fn d_vhidden() -> usize {
    1152
}
fn d_gelu_tanh() -> String {
    "gelu_pytorch_tanh".into()
}
fn d_vinter() -> usize {
    4304
}
fn d_vheads() -> usize {
    16
}
fn d_three() -> usize {
    3
}
fn d_patch() -> usize {
    16
}
fn d_two() -> usize {
    2
}
fn d_vout() -> usize {
    3584
}
fn d_npos() -> usize {
    2304
}
fn d_deepstack() -> Vec<usize> {
    vec![8, 16, 24]
}

impl VisionConfig {
    /// Values per flattened patch: channels x temporal x patch x patch (1536 for Qwen3-VL).
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

/// Largest `config.json` read (Qwen's are about 2 KB).
pub const CONFIG_MAX_BYTES: u64 = 1 << 20;
/// Largest vocabulary accepted (Qwen3's is 151,936).
pub const MAX_VOCAB: usize = 1 << 22;
/// Largest residual width of either tower (Qwen3-VL-235B's text width is 4,096).
pub const MAX_WIDTH: usize = 1 << 15;
/// Most layers of either tower.
pub const MAX_LAYERS: usize = 512;
/// Most attention heads.
pub const MAX_HEADS: usize = 1024;
/// Widest attention head.
pub const MAX_HEAD_DIM: usize = 1024;
/// Most positions (text) or position embeddings (vision).
pub const MAX_POSITIONS: usize = 1 << 24;

/// Top-level `config.json` of a Qwen3-VL checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Qwen3VLConfig {
    /// The decoder.
    pub text_config: TextConfig,
    /// The vision tower.
    pub vision_config: VisionConfig,
    /// `<|image_pad|>`.
    #[serde(default = "d_image_tok")]
    pub image_token_id: u32,
    /// `<|video_pad|>`.
    #[serde(default = "d_video_tok")]
    pub video_token_id: u32,
    /// `<|vision_start|>`.
    #[serde(default = "d_vstart_tok")]
    pub vision_start_token_id: u32,
    /// `<|vision_end|>`.
    #[serde(default = "d_vend_tok")]
    pub vision_end_token_id: u32,
    /// Top-level tie flag (used when `text_config` has none).
    #[serde(default)]
    pub tie_word_embeddings: bool,
    /// Keys this crate does not interpret (`architectures`, `model_type`, ...).
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn d_image_tok() -> u32 {
    151655
}
fn d_video_tok() -> u32 {
    151656
}
fn d_vstart_tok() -> u32 {
    151652
}
fn d_vend_tok() -> u32 {
    151653
}

/// Named shapes for random checkpoints and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// A few layers, small widths, the project tokenizer's vocabulary: tests and fixtures.
    Tiny,
    /// Tiny's depth, text width 128 and vision width 96, the project tokenizer's vocabulary:
    /// trainable on a 2-core CPU.
    Small,
    /// Small's language model with a vision tower twice as wide (192, 4 heads): the next tower
    /// size, trained by the same commands (at equal steps it read less than small's).
    SmallWide,
    /// 8 text layers of width 512: CPU benchmarks.
    Mid,
    /// Qwen3-VL-2B shapes (benchmarks only; never written by tests).
    Qwen2B,
    /// Qwen3-VL-4B shapes (benchmarks only; never written by tests).
    Qwen4B,
}

impl Preset {
    /// Whether `init` fits the preset to the project tokenizer (its vocabulary, special-token
    /// ids and tokenizer files); the real-shape presets keep Qwen's.
    pub fn uses_project_tokenizer(self) -> bool {
        matches!(self, Preset::Tiny | Preset::Small | Preset::SmallWide | Preset::Mid)
    }
}

impl std::str::FromStr for Preset {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "tiny" => Ok(Self::Tiny),
            "small" => Ok(Self::Small),
            "small-wide" => Ok(Self::SmallWide),
            "mid" => Ok(Self::Mid),
            "2b" => Ok(Self::Qwen2B),
            "4b" => Ok(Self::Qwen4B),
            other => Err(Error::Config(format!(
                "unknown preset `{other}` (expected tiny, small, small-wide, mid, 2b or 4b)"
            ))),
        }
    }
}

/// Arguments of one preset.
struct Shape {
    vocab: usize,
    hidden: usize,
    inter: usize,
    layers: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
    mrope: [usize; 3],
    v_depth: usize,
    v_hidden: usize,
    v_inter: usize,
    v_heads: usize,
    v_npos: usize,
    deepstack: [usize; 3],
    tie: bool,
}

/// The `small` preset's shape, which `small-wide` varies.
const SMALL: Shape = Shape {
    vocab: 512,
    hidden: 128,
    inter: 384,
    layers: 4,
    heads: 4,
    kv_heads: 2,
    head_dim: 32,
    mrope: [8, 4, 4],
    v_depth: 4,
    v_hidden: 96,
    v_inter: 192,
    v_heads: 2,
    v_npos: 64,
    deepstack: [0, 1, 2],
    tie: true,
};

impl Qwen3VLConfig {
    /// The shapes of a preset with Qwen's special-token ids. `vocab_size` overrides the
    /// preset's vocabulary; `checkpoint::preset_config` fits tiny/small/mid to the project
    /// tokenizer (vocabulary and token ids).
    pub fn preset(preset: Preset, vocab_size: Option<usize>) -> Self {
        let s = match preset {
            Preset::Tiny => Shape {
                vocab: 512,
                hidden: 64,
                inter: 128,
                layers: 4,
                heads: 4,
                kv_heads: 2,
                head_dim: 16,
                // Sums to head_dim / 2 = 8, and exercises all three axes.
                mrope: [4, 2, 2],
                v_depth: 4,
                v_hidden: 32,
                v_inter: 64,
                v_heads: 2,
                v_npos: 64,
                deepstack: [0, 1, 2],
                tie: true,
            },
            Preset::Small => SMALL,
            // Small with every vision width doubled; the text side is small's by construction.
            Preset::SmallWide => Shape { v_hidden: 192, v_inter: 384, v_heads: 4, ..SMALL },
            Preset::Mid => Shape {
                vocab: 512,
                hidden: 512,
                inter: 1536,
                layers: 8,
                heads: 8,
                kv_heads: 4,
                head_dim: 64,
                mrope: [12, 10, 10],
                v_depth: 8,
                v_hidden: 256,
                v_inter: 1024,
                v_heads: 4,
                v_npos: 2304,
                deepstack: [1, 3, 5],
                tie: true,
            },
            Preset::Qwen2B => Shape {
                vocab: 151936,
                hidden: 2048,
                inter: 6144,
                layers: 28,
                heads: 16,
                kv_heads: 8,
                head_dim: 128,
                mrope: [24, 20, 20],
                v_depth: 24,
                v_hidden: 1024,
                v_inter: 4096,
                v_heads: 16,
                v_npos: 2304,
                deepstack: [5, 11, 17],
                tie: true,
            },
            Preset::Qwen4B => Shape {
                vocab: 151936,
                hidden: 2560,
                inter: 9728,
                layers: 36,
                heads: 32,
                kv_heads: 8,
                head_dim: 128,
                mrope: [24, 20, 20],
                v_depth: 24,
                v_hidden: 1024,
                v_inter: 4096,
                v_heads: 16,
                v_npos: 2304,
                deepstack: [5, 11, 17],
                tie: true,
            },
        };
        let vocab = vocab_size.unwrap_or(s.vocab);
        let mut extra = BTreeMap::new();
        extra.insert("architectures".into(), serde_json::json!(["Qwen3VLForConditionalGeneration"]));
        extra.insert("model_type".into(), serde_json::json!("qwen3_vl"));
        let mut text_extra = BTreeMap::new();
        text_extra.insert("model_type".into(), serde_json::json!("qwen3_vl_text"));
        text_extra.insert("attention_dropout".into(), serde_json::json!(0.0));
        text_extra.insert("initializer_range".into(), serde_json::json!(0.02));
        text_extra.insert("use_cache".into(), serde_json::json!(true));
        let mut vis_extra = BTreeMap::new();
        vis_extra.insert("model_type".into(), serde_json::json!("qwen3_vl"));
        vis_extra.insert("initializer_range".into(), serde_json::json!(0.02));
        Self {
            text_config: TextConfig {
                vocab_size: vocab,
                hidden_size: s.hidden,
                intermediate_size: s.inter,
                num_hidden_layers: s.layers,
                num_attention_heads: s.heads,
                num_key_value_heads: s.kv_heads,
                head_dim: s.head_dim,
                hidden_act: "silu".into(),
                max_position_embeddings: 262144,
                rms_norm_eps: 1e-6,
                rope_theta: Some(5_000_000.0),
                rope_scaling: Some(RopeScaling {
                    mrope_section: s.mrope.to_vec(),
                    mrope_interleaved: true,
                    rope_type: "default".into(),
                    extra: BTreeMap::new(),
                }),
                attention_bias: false,
                tie_word_embeddings: Some(s.tie),
                extra: text_extra,
            },
            vision_config: VisionConfig {
                depth: s.v_depth,
                hidden_size: s.v_hidden,
                hidden_act: "gelu_pytorch_tanh".into(),
                intermediate_size: s.v_inter,
                num_heads: s.v_heads,
                in_channels: 3,
                patch_size: 16,
                spatial_merge_size: 2,
                temporal_patch_size: 2,
                out_hidden_size: s.hidden,
                num_position_embeddings: s.v_npos,
                deepstack_visual_indexes: s.deepstack.to_vec(),
                extra: vis_extra,
            },
            image_token_id: d_image_tok(),
            video_token_id: d_video_tok(),
            vision_start_token_id: d_vstart_tok(),
            vision_end_token_id: d_vend_tok(),
            tie_word_embeddings: s.tie,
            extra,
        }
    }

    /// Reads and validates a `config.json` (a regular file of at most 1 MiB: a FIFO or a
    /// device is refused before it is read).
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        let text = crate::file::read_regular_text(path, CONFIG_MAX_BYTES).map_err(|e| Error::io(path, e))?;
        let cfg: Self =
            serde_json::from_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        cfg.validate().map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        Ok(cfg)
    }

    /// Whether `lm_head` is the embedding matrix (transformers reads the text config's flag).
    pub fn tied(&self) -> bool {
        self.text_config.tie_word_embeddings.unwrap_or(self.tie_word_embeddings)
    }

    /// Checks every size against its bound, then the shape relations the model code relies
    /// on; the message names the field. The bounds come first, so a hostile size is refused
    /// before anything is allocated for it (a `vocab_size` of 4e9 aborted on a 96 GB
    /// allocation).
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.text_config;
        let v = &self.vision_config;
        for (name, value, most) in [
            ("text_config.vocab_size", t.vocab_size, MAX_VOCAB),
            ("text_config.hidden_size", t.hidden_size, MAX_WIDTH),
            ("text_config.intermediate_size", t.intermediate_size, 4 * MAX_WIDTH),
            ("text_config.num_hidden_layers", t.num_hidden_layers, MAX_LAYERS),
            ("text_config.num_attention_heads", t.num_attention_heads, MAX_HEADS),
            ("text_config.num_key_value_heads", t.num_key_value_heads, MAX_HEADS),
            ("text_config.head_dim", t.head_dim, MAX_HEAD_DIM),
            ("text_config.max_position_embeddings", t.max_position_embeddings, MAX_POSITIONS),
            ("vision_config.depth", v.depth, MAX_LAYERS),
            ("vision_config.hidden_size", v.hidden_size, MAX_WIDTH),
            ("vision_config.intermediate_size", v.intermediate_size, 4 * MAX_WIDTH),
            ("vision_config.num_heads", v.num_heads, MAX_HEADS),
            ("vision_config.in_channels", v.in_channels, 4),
            ("vision_config.patch_size", v.patch_size, 64),
            ("vision_config.spatial_merge_size", v.spatial_merge_size, 8),
            ("vision_config.temporal_patch_size", v.temporal_patch_size, 8),
            ("vision_config.out_hidden_size", v.out_hidden_size, MAX_WIDTH),
            ("vision_config.num_position_embeddings", v.num_position_embeddings, MAX_POSITIONS),
        ] {
            if value == 0 || value > most {
                return Err(format!("{name} = {value} is outside 1..={most}"));
            }
        }
        if t.num_attention_heads == 0
            || t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            return Err(format!(
                "text_config.num_attention_heads ({}) must be a multiple of num_key_value_heads ({})",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        if !t.head_dim.is_multiple_of(2) {
            return Err(format!("text_config.head_dim ({}) must be even", t.head_dim));
        }
        let sec = t.mrope_section();
        if sec.len() != 3 || sec.iter().sum::<usize>() != t.head_dim / 2 {
            return Err(format!(
                "text_config.rope_scaling.mrope_section {sec:?} must have 3 entries summing to head_dim / 2 = {}",
                t.head_dim / 2
            ));
        }
        if !(t.rope_theta().is_finite() && t.rope_theta() > 1.0) {
            return Err(format!(
                "text_config.rope_theta ({}) must be a finite number above 1",
                t.rope_theta()
            ));
        }
        if let Some(rp) = v.extra.get("rope_parameters") {
            // 5.x states the vision tower's RoPE, which this crate fixes at base 10,000.
            let theta = rp.get("rope_theta").and_then(serde_json::Value::as_f64).unwrap_or(10_000.0);
            if theta != 10_000.0 {
                return Err(format!(
                    "vision_config.rope_parameters.rope_theta ({theta}) is not supported (only 10000)"
                ));
            }
        }
        if let Some(rs) = &t.rope_scaling {
            if rs.rope_type != "default" {
                return Err(format!(
                    "text_config.rope_scaling.rope_type `{}` is not supported (only `default`)",
                    rs.rope_type
                ));
            }
            if !rs.mrope_interleaved {
                return Err("text_config.rope_scaling.mrope_interleaved = false (Qwen2-VL chunked MRoPE) is not supported".into());
            }
        }
        if t.hidden_act != "silu" {
            return Err(format!("text_config.hidden_act `{}` is not supported (only `silu`)", t.hidden_act));
        }
        if v.num_heads == 0 || !v.hidden_size.is_multiple_of(v.num_heads) {
            return Err(format!(
                "vision_config.hidden_size ({}) must be a multiple of num_heads ({})",
                v.hidden_size, v.num_heads
            ));
        }
        if !(v.hidden_size / v.num_heads).is_multiple_of(4) {
            return Err(format!(
                "vision head width {} must be a multiple of 4 (2-D rotary)",
                v.hidden_size / v.num_heads
            ));
        }
        let side = (v.num_position_embeddings as f64).sqrt() as usize;
        if side * side != v.num_position_embeddings || side < 2 {
            return Err(format!(
                "vision_config.num_position_embeddings ({}) must be a square of at least 4",
                v.num_position_embeddings
            ));
        }
        if let Some(&bad) = v.deepstack_visual_indexes.iter().find(|&&i| i >= v.depth) {
            return Err(format!(
                "vision_config.deepstack_visual_indexes contains {bad}, beyond depth {}",
                v.depth
            ));
        }
        if v.deepstack_visual_indexes.len() > t.num_hidden_layers {
            return Err(format!(
                "{} DeepStack levels but only {} decoder layers to inject them after",
                v.deepstack_visual_indexes.len(),
                t.num_hidden_layers
            ));
        }
        if v.out_hidden_size != t.hidden_size {
            return Err(format!(
                "vision_config.out_hidden_size ({}) must equal text_config.hidden_size ({})",
                v.out_hidden_size, t.hidden_size
            ));
        }
        if !matches!(v.hidden_act.as_str(), "gelu_pytorch_tanh" | "gelu" | "silu") {
            return Err(format!("vision_config.hidden_act `{}` is not supported", v.hidden_act));
        }
        for (name, id) in
            [("image_token_id", self.image_token_id), ("vision_start_token_id", self.vision_start_token_id)]
        {
            if id as usize >= t.vocab_size {
                return Err(format!("{name} ({id}) is outside the vocabulary ({})", t.vocab_size));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 4B config.json as transformers 4.57 writes it (Qwen/Qwen3-VL-4B-Instruct).
    const HF_4B: &str = r#"{
      "architectures": ["Qwen3VLForConditionalGeneration"],
      "image_token_id": 151655,
      "model_type": "qwen3_vl",
      "text_config": {
        "attention_bias": false, "attention_dropout": 0.0, "bos_token_id": 151643,
        "dtype": "bfloat16", "eos_token_id": 151645, "head_dim": 128, "hidden_act": "silu",
        "hidden_size": 2560, "initializer_range": 0.02, "intermediate_size": 9728,
        "max_position_embeddings": 262144, "model_type": "qwen3_vl_text",
        "num_attention_heads": 32, "num_hidden_layers": 36, "num_key_value_heads": 8,
        "rms_norm_eps": 1e-06,
        "rope_scaling": {"mrope_interleaved": true, "mrope_section": [24, 20, 20], "rope_type": "default"},
        "rope_theta": 5000000, "tie_word_embeddings": true, "use_cache": true, "vocab_size": 151936
      },
      "tie_word_embeddings": true,
      "transformers_version": "4.57.0.dev0",
      "video_token_id": 151656,
      "vision_config": {
        "deepstack_visual_indexes": [5, 11, 17], "depth": 24, "hidden_act": "gelu_pytorch_tanh",
        "hidden_size": 1024, "in_channels": 3, "initializer_range": 0.02,
        "intermediate_size": 4096, "model_type": "qwen3_vl", "num_heads": 16,
        "num_position_embeddings": 2304, "out_hidden_size": 2560, "patch_size": 16,
        "spatial_merge_size": 2, "temporal_patch_size": 2
      },
      "vision_end_token_id": 151653,
      "vision_start_token_id": 151652
    }"#;

    #[test]
    fn hostile_sizes_are_refused_before_anything_is_allocated() {
        for (field, key, value) in [
            ("text_config.vocab_size", "\"vocab_size\": 151936", "\"vocab_size\": 4000000000"),
            (
                "text_config.num_hidden_layers",
                "\"num_hidden_layers\": 36",
                "\"num_hidden_layers\": 1000000000",
            ),
            ("vision_config.depth", "\"depth\": 24", "\"depth\": 0"),
        ] {
            assert!(HF_4B.contains(key), "{key}");
            let text = HF_4B.replacen(key, value, 1);
            let cfg: Qwen3VLConfig = serde_json::from_str(&text).unwrap();
            let e = cfg.validate().unwrap_err();
            assert!(e.starts_with(&format!("{field} = ")) && e.contains("is outside 1..="), "{e}");
        }
        let cfg: Qwen3VLConfig = serde_json::from_str(HF_4B).unwrap();
        assert_eq!(cfg.validate(), Ok(()));
    }
    #[test]
    fn parses_the_real_4b_config_and_matches_the_preset_shapes() {
        let cfg: Qwen3VLConfig = serde_json::from_str(HF_4B).unwrap();
        cfg.validate().unwrap();
        let preset = Qwen3VLConfig::preset(Preset::Qwen4B, None);
        assert_eq!(cfg.text_config.hidden_size, preset.text_config.hidden_size);
        assert_eq!(cfg.text_config.num_hidden_layers, preset.text_config.num_hidden_layers);
        assert_eq!(cfg.text_config.mrope_section(), vec![24, 20, 20]);
        assert_eq!(cfg.vision_config, {
            let mut v = preset.vision_config.clone();
            v.extra = cfg.vision_config.extra.clone();
            v
        });
        assert!(cfg.tied());
        assert_eq!(cfg.vision_config.patch_dim(), 1536);
        // Unknown keys survive a round trip.
        let back: serde_json::Value = serde_json::to_value(&cfg).unwrap();
        assert_eq!(back["transformers_version"], "4.57.0.dev0");
        assert_eq!(back["text_config"]["bos_token_id"], 151643);
    }

    #[test]
    fn every_preset_validates() {
        for p in [Preset::Tiny, Preset::Small, Preset::SmallWide, Preset::Mid, Preset::Qwen2B, Preset::Qwen4B]
        {
            crate::checkpoint::preset_config(p).validate().unwrap();
        }
    }

    #[test]
    fn small_wide_differs_from_small_only_in_the_tower() {
        // So a language model trained on small's tower can be moved onto small-wide's
        // (train_planner.py sft --text-from): same text shape, vocabulary and token ids.
        let small = crate::checkpoint::preset_config(Preset::Small);
        let wide = crate::checkpoint::preset_config(Preset::SmallWide);
        assert_eq!(small.text_config, wide.text_config);
        assert_eq!(
            (small.image_token_id, small.vision_start_token_id, small.vision_end_token_id),
            (wide.image_token_id, wide.vision_start_token_id, wide.vision_end_token_id)
        );
        assert_eq!(wide.vision_config.hidden_size, 2 * small.vision_config.hidden_size);
        assert_eq!(wide.vision_config.out_hidden_size, small.vision_config.out_hidden_size);
        assert_eq!(wide.vision_config.depth, small.vision_config.depth);
    }

    #[test]
    fn validation_names_the_bad_field() {
        let mut cfg = crate::checkpoint::preset_config(Preset::Tiny);
        cfg.vision_config.deepstack_visual_indexes = vec![0, 1, 9];
        assert!(cfg.validate().unwrap_err().contains("deepstack_visual_indexes"));
        let mut cfg = crate::checkpoint::preset_config(Preset::Tiny);
        cfg.text_config.rope_scaling.as_mut().unwrap().mrope_section = vec![4, 4, 4];
        assert!(cfg.validate().unwrap_err().contains("mrope_section"));
    }
}
