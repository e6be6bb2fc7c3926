//! The two-layer GELU MLP used inside each block and as the classification head.

use candle_core::{Module, Tensor};
use candle_nn::Linear;

use crate::error::Result;
use crate::weights::Params;

/// Builds a `[out, in]` linear layer with bias from `{prefix}.weight` / `{prefix}.bias`.
pub(crate) fn linear(p: &Params, dim_out: usize, dim_in: usize) -> Result<Linear> {
    Ok(Linear::new(p.get("weight", &[dim_out, dim_in])?, Some(p.get("bias", &[dim_out])?)))
}

/// `fc2(gelu(fc1(x)))` with the exact (erf) GELU, as PyTorch's `nn.GELU()`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// Builds from `{prefix}.fc1` (`[hidden, dim_in]`) and `{prefix}.fc2` (`[dim_out, hidden]`).
    pub(crate) fn load(p: &Params, dim_in: usize, hidden: usize, dim_out: usize) -> Result<Self> {
        Ok(Self { fc1: linear(&p.pp("fc1"), hidden, dim_in)?, fc2: linear(&p.pp("fc2"), dim_out, hidden)? })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu_erf()?)
    }
}
