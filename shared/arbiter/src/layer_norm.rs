//! LayerNorm written with primitive tensor ops, so gradients flow through it (candle-nn's
//! fused `layer_norm` kernel has no backward pass, and the Arbiter is trained later).

use candle_core::{Module, Tensor, D};

use crate::error::Result;
use crate::weights::Params;

/// `(x - mean) / sqrt(var + eps) * weight + bias` over the last dimension.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Builds the norm from `{prefix}.weight` and `{prefix}.bias`, both `[dim]`.
    pub(crate) fn load(p: &Params, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self { weight: p.get("weight", &[dim])?, bias: p.get("bias", &[dim])?, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centered = x.broadcast_sub(&mean)?;
        let var = centered.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centered.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}
