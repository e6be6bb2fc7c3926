//! Qwen3-VL's vision tower: patch embedding, interpolated learned positions, 2-D rotary
//! attention blocks, the merger and the DeepStack mergers.
//!
//! Follows `Qwen3VLVisionModel` of transformers 4.57: the Conv3d patch embedding is a
//! matmul over the flattened `(C, T, p, p)` patch rows; patches arrive in merge-block
//! order (each 4 consecutive rows form one visual token), which the position tables
//! follow too. Output: the merged embeddings and one map per DeepStack index, each
//! `[N / merge^2, out_hidden_size]`.

use candle_core::quantized::{GgmlDType, QMatMul, QTensor};
use candle_core::{DType, Device, Module, Tensor};

use crate::checkpoint::Weights;
use crate::config::VisionConfig;
use crate::ops::{attention, split_qkv, Heads, Visible};
use crate::Error;

/// A dense layer `x W^T + b` (weights as transformers stores them: `[out, in]`), or the same
/// layer with block-quantized weights ([`Linear::quantize`]).
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    kernel: Kernel,
    b: Option<Tensor>,
}

/// How a [`Linear`] holds its weight.
#[derive(Debug, Clone)]
enum Kernel {
    /// `W^T`, `[in, out]`, in the model's dtype.
    Dense(Tensor),
    /// ggml blocks of `W` (`[out, in]`), multiplied by candle's quantized kernels; the input
    /// is f32 there, whatever the model's dtype.
    Quantized(QMatMul),
}

impl Linear {
    pub(crate) fn load(w: &Weights, prefix: &str, out: usize, inp: usize, bias: bool) -> Result<Self, Error> {
        // Transposed once at load so every forward is a plain contiguous matmul.
        let w_t = w.get(&format!("{prefix}.weight"), &[out, inp])?.t()?.contiguous()?;
        let b = if bias { Some(w.get(&format!("{prefix}.bias"), &[out])?) } else { None };
        Ok(Self { kernel: Kernel::Dense(w_t), b })
    }

    pub(crate) fn from_weight(weight: &Tensor) -> Result<Self, Error> {
        Ok(Self { kernel: Kernel::Dense(weight.t()?.contiguous()?), b: None })
    }

    /// Layers that read the same input, fused into one (their outputs side by side, in
    /// order): one matmul instead of several, as q | k | v or gate | up.
    pub(crate) fn concat(parts: &[Linear]) -> Result<Self, Error> {
        let ws = parts.iter().map(Linear::dense).collect::<Result<Vec<_>, _>>()?;
        let w_t = Tensor::cat(&ws, 1)?;
        let b = match parts.iter().map(|l| l.b.as_ref()).collect::<Option<Vec<_>>>() {
            Some(bs) if !bs.is_empty() => Some(Tensor::cat(&bs, 0)?),
            _ if parts.iter().all(|l| l.b.is_none()) => None,
            _ => return Err(Error::Config("fused layers must all have a bias or none".into())),
        };
        Ok(Self { kernel: Kernel::Dense(w_t), b })
    }

    /// The weight as stored for the matmul, `[in, out]`; an error once quantized.
    pub(crate) fn dense(&self) -> Result<&Tensor, Error> {
        match &self.kernel {
            Kernel::Dense(w_t) => Ok(w_t),
            Kernel::Quantized(_) => Err(Error::Config("a quantized layer has no dense weight".into())),
        }
    }

    /// The same layer with its weight in ggml blocks of `dtype` (the bias stays dense). The
    /// input width must be a multiple of the block size (32 for Q8_0, 256 for Q4_K).
    pub(crate) fn quantize(&self, dtype: GgmlDType) -> Result<Self, Error> {
        let w = self.dense()?.t()?.to_dtype(DType::F32)?.contiguous()?;
        let (out, inp) = w.dims2()?;
        if inp % dtype.block_size() != 0 {
            return Err(Error::Config(format!(
                "{dtype:?} needs a layer input width that is a multiple of {}, this one is {out} x {inp}",
                dtype.block_size()
            )));
        }
        let q = QTensor::quantize(&w, dtype)?;
        Ok(Self { kernel: Kernel::Quantized(QMatMul::from_qtensor(q)?), b: self.b.clone() })
    }

    /// `residual + x W^T + b`, the add folded into the matmul.
    pub(crate) fn forward_add(&self, x: &Tensor, residual: &Tensor) -> candle_core::Result<Tensor> {
        match &self.kernel {
            Kernel::Dense(w_t) => crate::ops::linear(x, w_t, self.b.as_ref(), Some(residual)),
            Kernel::Quantized(_) => self.forward(x)? + residual,
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        match &self.kernel {
            // Leading dims are folded into rows: one 2-D GEMM, no broadcast copy of W.
            Kernel::Dense(w_t) => crate::ops::linear(x, w_t, self.b.as_ref(), None),
            Kernel::Quantized(q) => {
                let y = q.forward(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())?;
                match &self.b {
                    Some(b) => y.broadcast_add(b),
                    None => Ok(y),
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
struct LayerNorm {
    w: Tensor,
    b: Tensor,
}

impl LayerNorm {
    fn load(w: &Weights, prefix: &str, dim: usize) -> Result<Self, Error> {
        Ok(Self {
            w: w.get(&format!("{prefix}.weight"), &[dim])?,
            b: w.get(&format!("{prefix}.bias"), &[dim])?,
        })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // transformers' LayerNorm eps for the vision tower is 1e-6.
        crate::ops::layer_norm(x, &self.w, &self.b, 1e-6)
    }
}

#[derive(Debug, Clone, Copy)]
enum Act {
    GeluTanh,
    GeluErf,
    Silu,
}

impl Act {
    fn parse(name: &str) -> Result<Self, Error> {
        match name {
            "gelu_pytorch_tanh" => Ok(Self::GeluTanh),
            "gelu" => Ok(Self::GeluErf),
            "silu" => Ok(Self::Silu),
            other => Err(Error::Config(format!("vision_config.hidden_act `{other}` is not supported"))),
        }
    }
    fn apply(self, x: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Self::GeluTanh => crate::ops::gelu_tanh(x),
            Self::GeluErf => crate::ops::gelu_erf(x),
            Self::Silu => crate::ops::silu(x),
        }
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    norm2: LayerNorm,
    qkv: Linear,
    proj: Linear,
    fc1: Linear,
    fc2: Linear,
}

#[derive(Debug, Clone)]
struct Merger {
    norm: LayerNorm,
    postshuffle: bool,
    fc1: Linear,
    fc2: Linear,
}

impl Merger {
    fn load(w: &Weights, prefix: &str, cfg: &VisionConfig, postshuffle: bool) -> Result<Self, Error> {
        let m = cfg.hidden_size * cfg.spatial_merge_size * cfg.spatial_merge_size;
        Ok(Self {
            norm: LayerNorm::load(
                w,
                &format!("{prefix}.norm"),
                if postshuffle { m } else { cfg.hidden_size },
            )?,
            postshuffle,
            fc1: Linear::load(w, &format!("{prefix}.linear_fc1"), m, m, true)?,
            fc2: Linear::load(w, &format!("{prefix}.linear_fc2"), cfg.out_hidden_size, m, true)?,
        })
    }

    /// `x`: `[N, hidden]` in merge-block order -> `[N / merge^2, out_hidden]`.
    fn forward(&self, x: &Tensor, group: usize) -> candle_core::Result<Tensor> {
        let (n, h) = x.dims2()?;
        let x = if self.postshuffle {
            self.norm.forward(&x.reshape((n / group, h * group))?)?
        } else {
            self.norm.forward(x)?.reshape((n / group, h * group))?
        };
        // The merger's activation is nn.GELU() (erf), unlike the blocks' tanh GELU.
        self.fc2.forward(&crate::ops::gelu_erf(&self.fc1.forward(&x)?)?)
    }
}

/// Names of the M = 4 feature maps of a Qwen3-VL vision output, in level order: the final
/// visual embeddings, then the DeepStack levels in `deepstack_visual_indexes` order. Feature
/// files, the ONNX encoder's outputs, the Arbiter's `feature_names` and the pipeline's features
/// message all use these names.
pub const FEATURE_MAP_NAMES: [&str; 4] = ["embeds", "deepstack_0", "deepstack_1", "deepstack_2"];

/// Output of the vision tower for one or more images.
#[derive(Debug, Clone)]
pub struct VisionOutput {
    /// Merged visual embeddings, `[N, out_hidden_size]` (N = patches / merge^2).
    pub embeds: Tensor,
    /// One map per `deepstack_visual_indexes` entry, each `[N, out_hidden_size]`.
    pub deepstack: Vec<Tensor>,
}

impl VisionOutput {
    /// The embeddings followed by the DeepStack levels: the M feature maps the Arbiter reads.
    pub fn feature_maps(&self) -> Vec<&Tensor> {
        std::iter::once(&self.embeds).chain(self.deepstack.iter()).collect()
    }
}

/// The vision tower.
#[derive(Debug, Clone)]
pub struct VisionModel {
    cfg: VisionConfig,
    patch_w_t: Tensor,
    patch_b: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    merger: Merger,
    deepstack: Vec<Merger>,
    act: Act,
    device: Device,
    dtype: DType,
}

impl VisionModel {
    /// Loads `model.visual.*` from a checkpoint's weights.
    pub fn load(w: &Weights, cfg: &VisionConfig, device: &Device) -> Result<Self, Error> {
        let h = cfg.hidden_size;
        let pd = cfg.patch_dim();
        let p = "model.visual";
        let patch_w = w.get(
            &format!("{p}.patch_embed.proj.weight"),
            &[h, cfg.in_channels, cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size],
        )?;
        let patch_w_t = patch_w.reshape((h, pd))?.t()?.contiguous()?;
        let patch_b = w.get(&format!("{p}.patch_embed.proj.bias"), &[h])?;
        let pos_embed = w.get(&format!("{p}.pos_embed.weight"), &[cfg.num_position_embeddings, h])?;
        let mut blocks = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let b = format!("{p}.blocks.{i}");
            blocks.push(Block {
                norm1: LayerNorm::load(w, &format!("{b}.norm1"), h)?,
                norm2: LayerNorm::load(w, &format!("{b}.norm2"), h)?,
                qkv: Linear::load(w, &format!("{b}.attn.qkv"), 3 * h, h, true)?,
                proj: Linear::load(w, &format!("{b}.attn.proj"), h, h, true)?,
                fc1: Linear::load(w, &format!("{b}.mlp.linear_fc1"), cfg.intermediate_size, h, true)?,
                fc2: Linear::load(w, &format!("{b}.mlp.linear_fc2"), h, cfg.intermediate_size, true)?,
            });
        }
        let merger = Merger::load(w, &format!("{p}.merger"), cfg, false)?;
        let deepstack = (0..cfg.deepstack_visual_indexes.len())
            .map(|j| Merger::load(w, &format!("{p}.deepstack_merger_list.{j}"), cfg, true))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_w_t,
            patch_b,
            pos_embed,
            blocks,
            merger,
            deepstack,
            act: Act::parse(&cfg.hidden_act)?,
            device: device.clone(),
            dtype: w.dtype(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// Bilinear interpolation of the learned position table to each grid, rows in
    /// merge-block order (transformers' `fast_pos_embed_interpolate`, same f32 math).
    fn pos_embeds(&self, grids: &[[usize; 3]]) -> Result<Tensor, Error> {
        let side = (self.cfg.num_position_embeddings as f64).sqrt() as usize;
        let m = self.cfg.spatial_merge_size;
        let mut idx: [Vec<u32>; 4] = Default::default();
        let mut wts: [Vec<f32>; 4] = Default::default();
        for &[t, h, w] in grids {
            let hs = linspace_f32(0.0, (side - 1) as f32, h);
            let ws = linspace_f32(0.0, (side - 1) as f32, w);
            // Rows of the (h, w) grid, reordered to (t, h/m, w/m, m, m).
            for _ in 0..t {
                for bh in 0..h / m {
                    for bw in 0..w / m {
                        for mh in 0..m {
                            for mw in 0..m {
                                let (y, x) = (bh * m + mh, bw * m + mw);
                                let (fy, fx) = (hs[y] as i64 as usize, ws[x] as i64 as usize);
                                let cy = (fy + 1).min(side - 1);
                                let cx = (fx + 1).min(side - 1);
                                let dh = hs[y] - fy as f32;
                                let dw = ws[x] - fx as f32;
                                let cells = [(fy, fx), (fy, cx), (cy, fx), (cy, cx)];
                                let ww = [(1.0 - dh) * (1.0 - dw), (1.0 - dh) * dw, dh * (1.0 - dw), dh * dw];
                                for k in 0..4 {
                                    idx[k].push((cells[k].0 * side + cells[k].1) as u32);
                                    wts[k].push(ww[k]);
                                }
                            }
                        }
                    }
                }
            }
        }
        let n = idx[0].len();
        let mut acc: Option<Tensor> = None;
        for k in 0..4 {
            let ids = Tensor::from_slice(&idx[k], n, &self.device)?;
            let wk = Tensor::from_slice(&wts[k], (n, 1), &self.device)?.to_dtype(self.dtype)?;
            let term = self.pos_embed.index_select(&ids, 0)?.broadcast_mul(&wk)?;
            acc = Some(match acc {
                None => term,
                Some(a) => (a + term)?,
            });
        }
        acc.ok_or_else(|| Error::Input("empty grid".into()))
    }

    /// cos/sin of the 2-D rotary embedding, `[N, head_dim / 2]` each (`rot_pos_emb`; the
    /// duplicated half of `cat(freqs, freqs)` is implied by the rotary of `ops::split_qkv`).
    fn rotary(&self, grids: &[[usize; 3]]) -> Result<(Tensor, Tensor), Error> {
        let head_dim = self.cfg.hidden_size / self.cfg.num_heads;
        let dim = head_dim / 2;
        // inv_freq = 1 / 10000^(arange(0, dim, 2) / dim), in f32 as torch computes it.
        let inv: Vec<f32> = (0..dim).step_by(2).map(|i| 1.0 / 10000f32.powf(i as f32 / dim as f32)).collect();
        let m = self.cfg.spatial_merge_size;
        // A position's angles are its row's then its column's: a table per coordinate value
        // (as many as the longest side) holds every cos and sin the grids need.
        let side = grids.iter().map(|g| g[1].max(g[2])).max().unwrap_or(0);
        let angle = |p: usize| inv.iter().map(move |f| p as f32 * f);
        let cos_of: Vec<Vec<f32>> = (0..side).map(|p| angle(p).map(f32::cos).collect()).collect();
        let sin_of: Vec<Vec<f32>> = (0..side).map(|p| angle(p).map(f32::sin).collect()).collect();
        let mut cos = Vec::new();
        let mut sin = Vec::new();
        for &[t, h, w] in grids {
            for _ in 0..t {
                for bh in 0..h / m {
                    for bw in 0..w / m {
                        for mh in 0..m {
                            for mw in 0..m {
                                let (r, c) = (bh * m + mh, bw * m + mw);
                                cos.extend_from_slice(&cos_of[r]);
                                cos.extend_from_slice(&cos_of[c]);
                                sin.extend_from_slice(&sin_of[r]);
                                sin.extend_from_slice(&sin_of[c]);
                            }
                        }
                    }
                }
            }
        }
        let n = cos.len() / dim;
        let cos = Tensor::from_vec(cos, (n, dim), &self.device)?.to_dtype(self.dtype)?;
        let sin = Tensor::from_vec(sin, (n, dim), &self.device)?.to_dtype(self.dtype)?;
        Ok((cos, sin))
    }

    /// Runs the tower on `pixel_values` (`[patches, patch_dim]`) for the given grids.
    #[tracing::instrument(level = "debug", skip_all, fields(patches = pixel_values.dim(0).unwrap_or(0)))]
    pub fn forward(&self, pixel_values: &Tensor, grids: &[[usize; 3]]) -> Result<VisionOutput, Error> {
        let cfg = &self.cfg;
        let m = cfg.spatial_merge_size;
        let expected: usize = grids.iter().map(|g| g[0] * g[1] * g[2]).sum();
        let (n, pd) = pixel_values.dims2()?;
        if grids.is_empty() || n != expected || pd != cfg.patch_dim() {
            return Err(Error::Input(format!(
                "pixel_values is [{n}, {pd}], grids {grids:?} need [{expected}, {}]",
                cfg.patch_dim()
            )));
        }
        if let Some(g) = grids.iter().find(|g| g[1] % m != 0 || g[2] % m != 0 || g[0] == 0) {
            return Err(Error::Input(format!("grid {g:?} is not a multiple of the merge size {m}")));
        }
        // Pixels arrive on the host (shared memory or a file): one copy to the model's device.
        let x = pixel_values.to_device(&self.device)?.to_dtype(self.dtype)?;
        let mut x = x.matmul(&self.patch_w_t)?.broadcast_add(&self.patch_b)?;
        x = (x + self.pos_embeds(grids)?)?;
        let (cos, sin) = self.rotary(grids)?;
        // Attention is per frame (cu_seqlens: h*w tokens repeated t times).
        let mut frames = Vec::new();
        for &[t, h, w] in grids {
            frames.extend(std::iter::repeat_n(h * w, t));
        }
        let heads = cfg.num_heads;
        let hd = cfg.hidden_size / heads;
        let shape = Heads { heads, kv_heads: heads, head_dim: hd };
        let scale = (hd as f64).powf(-0.5);
        let mut deepstack = Vec::new();
        for (i, blk) in self.blocks.iter().enumerate() {
            let y = blk.norm1.forward(&x)?;
            // [N, 3 * hidden]: q | k | v, each head-major, as transformers' qkv layer.
            let qkv = blk.qkv.forward(&y)?;
            let (q, k, v) = split_qkv(&qkv, (heads, heads, hd), None, &cos, &sin)?;
            let o = attention(&q, &k, &v, shape, Visible::Blocks(&frames), scale)?;
            x = blk.proj.forward_add(&o, &x)?;
            let y = blk.norm2.forward(&x)?;
            x = blk.fc2.forward_add(&self.act.apply(&blk.fc1.forward(&y)?)?, &x)?;
            if let Some(j) = cfg.deepstack_visual_indexes.iter().position(|&d| d == i) {
                deepstack.push((j, self.deepstack[j].forward(&x, m * m)?));
            }
        }
        deepstack.sort_by_key(|(j, _)| *j);
        let embeds = self.merger.forward(&x, m * m)?;
        Ok(VisionOutput { embeds, deepstack: deepstack.into_iter().map(|(_, t)| t).collect() })
    }
}

/// torch's CPU `linspace` for f32: `start + i*step` for the first half, `end - (n-1-i)*step`
/// for the rest, in f32 (so the interpolation cells match transformers exactly).
fn linspace_f32(start: f32, end: f32, steps: usize) -> Vec<f32> {
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f32;
    let half = steps / 2;
    (0..steps)
        .map(|i| if i < half { start + step * i as f32 } else { end - step * (steps - i - 1) as f32 })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_hits_both_ends_exactly() {
        let v = linspace_f32(0.0, 47.0, 30);
        assert_eq!(v[0], 0.0);
        assert_eq!(v[29], 47.0);
        assert!(v.windows(2).all(|w| w[1] > w[0]));
        assert_eq!(linspace_f32(0.0, 7.0, 8), (0..8).map(|i| i as f32).collect::<Vec<_>>());
    }
}
