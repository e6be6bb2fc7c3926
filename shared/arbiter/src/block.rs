//! One Arbiter block: local queries cross-attend over the multilevel features, then all
//! queries self-attend, then an MLP; every sub-layer is a pre-norm residual.
//!
//! ```text
//! local = x[:, 1:]
//! local = local + CrossAttn(LN_q(local), LN_kv(memory), mask)   (q_cls does not read features)
//! x     = [x[:, :1], local]
//! x     = x + SelfAttn(LN_s(x))                                 (evidence flows into q_cls)
//! x     = x + MLP(LN_m(x))
//! ```
//!
//! This follows the paper's text: "the local queries perform cross-attention over the
//! concatenated multilevel features ..., while self-attention exchanges evidence among all
//! queries and aggregates it into q_cls". Pre-norm (as ViT / Perceiver) keeps a randomly
//! initialised stack well-conditioned for the later training run.

use candle_core::{Module, Tensor};

use crate::attention::MultiHeadAttention;
use crate::config::ArbiterConfig;
use crate::error::Result;
use crate::layer_norm::LayerNorm;
use crate::mlp::Mlp;
use crate::weights::Params;

/// A pre-norm cross-attention / self-attention / MLP block.
#[derive(Debug, Clone)]
pub struct ArbiterBlock {
    cross_norm_q: LayerNorm,
    cross_norm_kv: LayerNorm,
    cross_attn: MultiHeadAttention,
    self_norm: LayerNorm,
    self_attn: MultiHeadAttention,
    mlp_norm: LayerNorm,
    mlp: Mlp,
}

impl ArbiterBlock {
    /// Builds block tensors under `p` (`blocks.{i}`).
    pub(crate) fn load(p: &Params, cfg: &ArbiterConfig) -> Result<Self> {
        let d = cfg.d_model;
        let eps = cfg.norm_eps;
        Ok(Self {
            cross_norm_q: LayerNorm::load(&p.pp("cross_norm_q"), d, eps)?,
            cross_norm_kv: LayerNorm::load(&p.pp("cross_norm_kv"), d, eps)?,
            cross_attn: MultiHeadAttention::load(&p.pp("cross_attn"), d, cfg.num_heads)?,
            self_norm: LayerNorm::load(&p.pp("self_norm"), d, eps)?,
            self_attn: MultiHeadAttention::load(&p.pp("self_attn"), d, cfg.num_heads)?,
            mlp_norm: LayerNorm::load(&p.pp("mlp_norm"), d, eps)?,
            mlp: Mlp::load(&p.pp("mlp"), d, cfg.mlp_hidden_dim(), d)?,
        })
    }

    /// `x` `[B, K, D]` (row 0 = q_cls), `memory` `[B, L, D]`, `mask` `[B, 1, 1, L]` or none.
    pub fn forward(&self, x: &Tensor, memory: &Tensor, mask: Option<&Tensor>) -> candle_core::Result<Tensor> {
        let k = x.dim(1)?;
        let cls = x.narrow(1, 0, 1)?;
        let local = x.narrow(1, 1, k - 1)?;
        let kv = self.cross_norm_kv.forward(memory)?;
        let local = (&local + self.cross_attn.forward(&self.cross_norm_q.forward(&local)?, &kv, mask)?)?;
        let x = Tensor::cat(&[&cls, &local], 1)?;
        let h = self.self_norm.forward(&x)?;
        let x = (&x + self.self_attn.forward(&h, &h, None)?)?;
        let h = self.mlp_norm.forward(&x)?;
        &x + self.mlp.forward(&h)?
    }
}
