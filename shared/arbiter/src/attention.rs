//! Multi-head attention of a set of queries over a set of keys/values, with an optional
//! additive key mask (for padded batches).

use candle_core::{Module, Tensor, D};
use candle_nn::Linear;

use crate::error::Result;
use crate::mlp::linear;
use crate::weights::Params;

/// Scaled dot-product attention with `q/k/v/o` projections, all `[d_model, d_model]`.
#[derive(Debug, Clone)]
pub struct MultiHeadAttention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    num_heads: usize,
    head_dim: usize,
}

impl MultiHeadAttention {
    /// Builds from `{prefix}.{q,k,v,o}_proj`.
    pub(crate) fn load(p: &Params, d_model: usize, num_heads: usize) -> Result<Self> {
        Ok(Self {
            q_proj: linear(&p.pp("q_proj"), d_model, d_model)?,
            k_proj: linear(&p.pp("k_proj"), d_model, d_model)?,
            v_proj: linear(&p.pp("v_proj"), d_model, d_model)?,
            o_proj: linear(&p.pp("o_proj"), d_model, d_model)?,
            num_heads,
            head_dim: d_model / num_heads,
        })
    }

    /// `[B, L, D]` -> `[B, heads, L, head_dim]`.
    fn split_heads(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, l, _) = x.dims3()?;
        x.reshape((b, l, self.num_heads, self.head_dim))?.transpose(1, 2)?.contiguous()
    }

    /// `queries` `[B, Q, D]` attend over `keys_values` `[B, L, D]`; `mask`, when given, is
    /// added to the scores and broadcasts from `[B, 1, 1, L]` (0 keeps a key, -inf drops it).
    /// Returns `[B, Q, D]`.
    pub fn forward(
        &self,
        queries: &Tensor,
        keys_values: &Tensor,
        mask: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (b, q_len, d) = queries.dims3()?;
        let q = self.split_heads(&self.q_proj.forward(queries)?)?;
        let k = self.split_heads(&self.k_proj.forward(keys_values)?)?;
        let v = self.split_heads(&self.v_proj.forward(keys_values)?)?;
        let scale = 1.0 / (self.head_dim as f64).sqrt();
        let mut scores = (q.matmul(&k.t()?)? * scale)?;
        if let Some(mask) = mask {
            scores = scores.broadcast_add(mask)?;
        }
        // The composed softmax (max, exp, sum, div) keeps the graph differentiable.
        let probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
        let out = probs.matmul(&v)?.transpose(1, 2)?.reshape((b, q_len, d))?;
        self.o_proj.forward(&out)
    }
}
