//! Qwen3-VL's text decoder: Qwen3 layers (q/k RMSNorm, GQA), DeepStack injection,
//! interleaved MRoPE with Qwen3-VL's 3-D rope index, causal prefill, a preallocated KV
//! cache, and greedy / seeded temperature + top-p generation.
//!
//! Follows `Qwen3VLTextModel` and `Qwen3VLModel.get_rope_index` of transformers 4.57.
//! The model holds one sequence at a time (batch 1): the planner decodes one frame per
//! call and resets the cache between frames. The cache is allocated once, at load, for
//! the most tokens a sequence may hold; a step writes its keys and values in place, so
//! decoding allocates nothing per token for the cache and never copies it to grow.

use std::time::{Duration, Instant};

use candle_core::{DType, Device, Module, Tensor};
use rand::{Rng, SeedableRng};

use crate::checkpoint::Weights;
use crate::config::Qwen3VLConfig;
use crate::device::TextWeights;
use crate::ops::{attention, split_qkv, swiglu, HeadNorms, Heads, Visible};
use crate::vision::{Linear, VisionOutput};
use crate::Error;

#[derive(Debug, Clone)]
struct RmsNorm {
    w: Tensor,
    eps: f32,
}

impl RmsNorm {
    fn load(w: &Weights, name: &str, dim: usize, eps: f64) -> Result<Self, Error> {
        Ok(Self { w: w.get(name, &[dim])?, eps: eps as f32 })
    }
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::ops::rms_norm(x, &self.w, self.eps)
    }
}

#[derive(Debug, Clone)]
struct Layer {
    /// q_proj | k_proj | v_proj, fused at load: one matmul.
    qkv: Linear,
    o: Linear,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    /// gate_proj | up_proj, fused at load.
    gate_up: Linear,
    down: Linear,
    ln1: RmsNorm,
    ln2: RmsNorm,
}

/// 3-D MRoPE positions of a prompt (Qwen3-VL's `get_rope_index`) and the delta that
/// continues them for generated tokens (`position = cache_len + delta`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RopeIndex {
    /// `[3][seq]`: temporal, height, width positions.
    pub positions: [Vec<i64>; 3],
    /// `max position + 1 - seq_len`.
    pub delta: i64,
}

/// Qwen3-VL's rope index for one sequence. `grids` are the images' `(t, h, w)` in patch
/// units, in prompt order. As transformers does, the images given 3-D positions are
/// those announced by a `<|vision_start|>` directly followed by `image_token_id`; each
/// takes the `t * h * w / merge^2` tokens from the next image token on, and every other
/// token (image tokens without a `<|vision_start|>` included) gets text positions.
pub fn rope_index(
    ids: &[u32],
    grids: &[[usize; 3]],
    image_token_id: u32,
    vision_start_token_id: u32,
    merge: usize,
) -> Result<RopeIndex, Error> {
    let total: usize = grids.iter().map(|g| g[0] * g[1] * g[2] / (merge * merge)).sum();
    let n_img = ids.iter().filter(|&&t| t == image_token_id).count();
    if n_img != total {
        return Err(Error::Input(format!(
            "{n_img} image tokens in the prompt, the image grids {grids:?} need {total}"
        )));
    }
    let announced =
        ids.windows(2).filter(|w| w[0] == vision_start_token_id && w[1] == image_token_id).count();
    if announced > grids.len() {
        return Err(Error::Input(format!(
            "{announced} images announced by <|vision_start|>, {} grids given",
            grids.len()
        )));
    }
    let mut pos: [Vec<i64>; 3] = Default::default();
    let mut st = 0usize;
    let mut next = 0i64;
    for g in &grids[..announced] {
        let ed = st
            + ids[st..]
                .iter()
                .position(|&t| t == image_token_id)
                .ok_or_else(|| Error::Input("fewer image-token runs than images".into()))?;
        let (t, h, w) = (g[0], g[1] / merge, g[2] / merge);
        for (k, _) in (st..ed).enumerate() {
            for p in pos.iter_mut() {
                p.push(next + k as i64);
            }
        }
        let base = next + (ed - st) as i64;
        for ti in 0..t {
            for hi in 0..h {
                for wi in 0..w {
                    pos[0].push(base + ti as i64);
                    pos[1].push(base + hi as i64);
                    pos[2].push(base + wi as i64);
                }
            }
        }
        if ed + t * h * w > ids.len() {
            return Err(Error::Input(format!(
                "image {g:?} needs {} tokens from position {ed}, the prompt ends first",
                t * h * w
            )));
        }
        st = ed + t * h * w;
        next = pos.iter().map(|p| *p.last().unwrap_or(&-1)).max().unwrap_or(-1) + 1;
    }
    for k in 0..ids.len() - st {
        for p in pos.iter_mut() {
            p.push(next + k as i64);
        }
    }
    let max = pos.iter().flat_map(|p| p.iter()).copied().max().unwrap_or(-1);
    Ok(RopeIndex { delta: max + 1 - ids.len() as i64, positions: pos })
}

/// Sampling settings of [`TextModel::generate`].
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    /// Most tokens to generate.
    pub max_new_tokens: usize,
    /// 0 = greedy; otherwise logits are divided by it before sampling.
    pub temperature: f64,
    /// Nucleus mass kept when sampling (1.0 keeps everything).
    pub top_p: f64,
    /// Seed of the sampler (same seed, same inputs: same tokens).
    pub seed: u64,
    /// Generation ends after any of these (e.g. `<|im_end|>`); it is included in the output.
    pub stop_tokens: Vec<u32>,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self { max_new_tokens: 64, temperature: 0.0, top_p: 1.0, seed: 0, stop_tokens: Vec::new() }
    }
}

/// The result of one [`TextModel::generate`] call.
#[derive(Debug, Clone, PartialEq)]
pub struct Generation {
    /// Generated ids (the stop token included when one ended the call).
    pub tokens: Vec<u32>,
    /// Whether a stop token ended it (rather than `max_new_tokens`).
    pub stopped: bool,
    /// Prompt length.
    pub prompt_tokens: usize,
    /// Time from the call to the first generated token (prefill + first sample).
    pub ttft: Duration,
    /// Whole call.
    pub total: Duration,
}

impl Generation {
    /// Prefill throughput in prompt tokens per second.
    pub fn prefill_tokens_per_s(&self) -> f64 {
        self.prompt_tokens as f64 / self.ttft.as_secs_f64().max(1e-9)
    }
    /// Decode throughput: tokens after the first, per second after the first.
    pub fn decode_tokens_per_s(&self) -> f64 {
        let n = self.tokens.len().saturating_sub(1);
        let t = (self.total - self.ttft).as_secs_f64();
        if n == 0 || t <= 0.0 {
            0.0
        } else {
            n as f64 / t
        }
    }
}

/// Keys and values of every layer, `[capacity, kv_heads * head_dim]` each (a row per
/// position, as the projection writes it), written in place; rows `0..len` hold the
/// sequence so far.
#[derive(Debug)]
struct KvCache {
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    capacity: usize,
    len: usize,
}

impl KvCache {
    fn new(
        layers: usize,
        kv_heads: usize,
        capacity: usize,
        head_dim: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, Error> {
        let zeros = || Tensor::zeros((capacity, kv_heads * head_dim), dtype, device);
        let k = (0..layers).map(|_| zeros()).collect::<candle_core::Result<Vec<_>>>()?;
        let v = (0..layers).map(|_| zeros()).collect::<candle_core::Result<Vec<_>>>()?;
        Ok(KvCache { k, v, capacity, len: 0 })
    }

    /// Writes layer `layer`'s keys and values `[seq, kv_heads * head_dim]` at rows
    /// `len..len + seq` (one contiguous copy each) and returns views of rows `0..len + seq`
    /// (no copy).
    fn append(&self, layer: usize, k: &Tensor, v: &Tensor) -> Result<(Tensor, Tensor), Error> {
        let end = self.len + k.dim(0)?;
        self.k[layer].slice_set(k, 0, self.len)?;
        self.v[layer].slice_set(v, 0, self.len)?;
        Ok((self.k[layer].narrow(0, 0, end)?, self.v[layer].narrow(0, 0, end)?))
    }
}

/// The decoder with its KV cache. Not `Clone`: the cache is written in place, so two
/// handles must never share it; [`TextModel::fork`] shares the weights with a cache of
/// its own.
#[derive(Debug)]
pub struct TextModel {
    cfg: Qwen3VLConfig,
    /// `[vocab, d]`; `None` when the embeddings are tied to the LM head, whose transposed
    /// copy (`[d, vocab]`, laid out for the matmul) then serves the lookups too, so the
    /// table is held once (1.2 GB at the 2B shape).
    embed: Option<Tensor>,
    layers: Vec<Layer>,
    norm: RmsNorm,
    lm_head: Linear,
    inv_freq: Vec<f32>,
    cache: KvCache,
    rope_delta: i64,
    device: Device,
    dtype: DType,
}

impl TextModel {
    /// Loads `model.language_model.*` and `lm_head` (the embeddings when tied), with a KV
    /// cache for `max_tokens` tokens (prompt and generated together), allocated now.
    pub fn load(w: &Weights, cfg: &Qwen3VLConfig, device: &Device, max_tokens: usize) -> Result<Self, Error> {
        if max_tokens == 0 {
            return Err(Error::Config("the KV cache must hold at least one token".into()));
        }
        let t = &cfg.text_config;
        let (d, hd) = (t.hidden_size, t.head_dim);
        let p = "model.language_model";
        let embed = w.get(&format!("{p}.embed_tokens.weight"), &[t.vocab_size, d])?;
        let mut layers = Vec::with_capacity(t.num_hidden_layers);
        for i in 0..t.num_hidden_layers {
            let l = format!("{p}.layers.{i}");
            let (nq, nkv) = (t.num_attention_heads * hd, t.num_key_value_heads * hd);
            let b = t.attention_bias;
            layers.push(Layer {
                qkv: Linear::concat(&[
                    Linear::load(w, &format!("{l}.self_attn.q_proj"), nq, d, b)?,
                    Linear::load(w, &format!("{l}.self_attn.k_proj"), nkv, d, b)?,
                    Linear::load(w, &format!("{l}.self_attn.v_proj"), nkv, d, b)?,
                ])?,
                o: Linear::load(w, &format!("{l}.self_attn.o_proj"), d, nq, b)?,
                q_norm: RmsNorm::load(w, &format!("{l}.self_attn.q_norm.weight"), hd, t.rms_norm_eps)?,
                k_norm: RmsNorm::load(w, &format!("{l}.self_attn.k_norm.weight"), hd, t.rms_norm_eps)?,
                gate_up: Linear::concat(&[
                    Linear::load(w, &format!("{l}.mlp.gate_proj"), t.intermediate_size, d, false)?,
                    Linear::load(w, &format!("{l}.mlp.up_proj"), t.intermediate_size, d, false)?,
                ])?,
                down: Linear::load(w, &format!("{l}.mlp.down_proj"), d, t.intermediate_size, false)?,
                ln1: RmsNorm::load(w, &format!("{l}.input_layernorm.weight"), d, t.rms_norm_eps)?,
                ln2: RmsNorm::load(w, &format!("{l}.post_attention_layernorm.weight"), d, t.rms_norm_eps)?,
            });
        }
        let norm = RmsNorm::load(w, &format!("{p}.norm.weight"), d, t.rms_norm_eps)?;
        let (embed, lm_head) = if cfg.tied() {
            (None, Linear::from_weight(&embed)?)
        } else {
            (Some(embed), Linear::load(w, "lm_head", t.vocab_size, d, false)?)
        };
        // Default RoPE init: 1 / theta^(arange(0, hd, 2) / hd), in f32.
        let inv_freq =
            (0..hd).step_by(2).map(|i| 1.0 / (t.rope_theta() as f32).powf(i as f32 / hd as f32)).collect();
        Ok(Self {
            cfg: cfg.clone(),
            embed,
            layers,
            norm,
            lm_head,
            inv_freq,
            cache: KvCache::new(
                t.num_hidden_layers,
                t.num_key_value_heads,
                max_tokens,
                hd,
                w.dtype(),
                device,
            )?,
            rope_delta: 0,
            device: device.clone(),
            dtype: w.dtype(),
        })
    }

    /// Another decoder over the same weights (not copied: candle tensors share their
    /// storage) with its own, empty KV cache for `max_tokens` tokens. Two forks decode
    /// independent sequences, on separate threads if wanted.
    pub fn fork(&self, max_tokens: usize) -> Result<Self, Error> {
        if max_tokens == 0 {
            return Err(Error::Config("the KV cache must hold at least one token".into()));
        }
        let t = &self.cfg.text_config;
        Ok(Self {
            cfg: self.cfg.clone(),
            embed: self.embed.clone(),
            layers: self.layers.clone(),
            norm: self.norm.clone(),
            lm_head: self.lm_head.clone(),
            inv_freq: self.inv_freq.clone(),
            cache: KvCache::new(
                t.num_hidden_layers,
                t.num_key_value_heads,
                max_tokens,
                t.head_dim,
                self.dtype,
                &self.device,
            )?,
            rope_delta: 0,
            device: self.device.clone(),
            dtype: self.dtype,
        })
    }

    /// Holds the decoder's linear layers (attention, MLP, LM head) in `weights`' block format;
    /// the embedding table stays dense (a lookup reads a few rows), so a tied LM head gets its
    /// own copy of it first. Forks made afterwards share the quantized layers.
    pub fn quantize(&mut self, weights: TextWeights) -> Result<(), Error> {
        let Some(dtype) = weights.ggml() else { return Ok(()) };
        let named = |what: String| {
            move |e: Error| Error::Config(format!("text_weights = \"{weights}\": {what}: {e}"))
        };
        if self.embed.is_none() {
            self.embed = Some(self.lm_head.dense()?.t()?.contiguous()?);
        }
        for (i, layer) in self.layers.iter_mut().enumerate() {
            let q = |l: &Linear, name: &str| l.quantize(dtype).map_err(named(format!("layer {i} {name}")));
            layer.qkv = q(&layer.qkv, "q|k|v")?;
            layer.o = q(&layer.o, "o_proj")?;
            layer.gate_up = q(&layer.gate_up, "gate|up")?;
            layer.down = q(&layer.down, "down_proj")?;
        }
        self.lm_head = self.lm_head.quantize(dtype).map_err(named("lm_head".into()))?;
        Ok(())
    }

    /// The embeddings of `ids`, `[n, d]`.
    fn embed(&self, ids: &Tensor) -> Result<Tensor, Error> {
        Ok(match &self.embed {
            Some(table) => table.index_select(ids, 0)?,
            None => self.lm_head.dense()?.index_select(ids, 1)?.t()?.contiguous()?,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Qwen3VLConfig {
        &self.cfg
    }

    /// Empties the KV cache (its memory is kept), ready for a new sequence.
    pub fn reset(&mut self) {
        self.cache.len = 0;
        self.rope_delta = 0;
    }

    /// Drops the cached tokens after the first `len`, so decoding goes on from there: a
    /// second answer to the same prompt reuses its prefill. `len` must be at least 1 and at
    /// most [`cache_len`](Self::cache_len); the rope offset of the prefill is kept.
    pub fn truncate(&mut self, len: usize) -> Result<(), Error> {
        if len == 0 || len > self.cache.len {
            return Err(Error::Input(format!(
                "can't truncate the KV cache to {len} tokens: it holds {}",
                self.cache.len
            )));
        }
        self.cache.len = len;
        Ok(())
    }

    /// Tokens in the KV cache.
    pub fn cache_len(&self) -> usize {
        self.cache.len
    }

    /// The most tokens the KV cache holds (prompt and generated together).
    pub fn cache_capacity(&self) -> usize {
        self.cache.capacity
    }

    /// cos/sin `[seq, hd / 2]` for 3-D positions with interleaved MRoPE: frequency j
    /// takes the H axis when j % 3 == 1 and j < 3*section[1], W when j % 3 == 2 and
    /// j < 3*section[2], else T (`apply_interleaved_mrope`).
    fn mrope(&self, pos: &[Vec<i64>; 3]) -> Result<(Tensor, Tensor), Error> {
        let sec = self.cfg.text_config.mrope_section();
        let hd = self.cfg.text_config.head_dim;
        let seq = pos[0].len();
        let axis: Vec<usize> = (0..hd / 2)
            .map(|j| {
                if j % 3 == 1 && j < 3 * sec[1] {
                    1
                } else if j % 3 == 2 && j < 3 * sec[2] {
                    2
                } else {
                    0
                }
            })
            .collect();
        let mut cos = Vec::with_capacity(seq * hd / 2);
        let mut sin = Vec::with_capacity(seq * hd / 2);
        for ((&t, &h), &w) in pos[0].iter().zip(&pos[1]).zip(&pos[2]) {
            let p = [t, h, w];
            let f: Vec<f32> = (0..hd / 2).map(|j| p[axis[j]] as f32 * self.inv_freq[j]).collect();
            cos.extend(f.iter().map(|v| v.cos()));
            sin.extend(f.iter().map(|v| v.sin()));
        }
        // [seq, hd / 2]: the second half of `cat(freqs, freqs)` is implied by `rope`.
        let cos = Tensor::from_vec(cos, (seq, hd / 2), &self.device)?.to_dtype(self.dtype)?;
        let sin = Tensor::from_vec(sin, (seq, hd / 2), &self.device)?.to_dtype(self.dtype)?;
        Ok((cos, sin))
    }

    /// Runs `embeds` (`[seq, d]`) at positions `pos` through the layers, appending to the
    /// cache; DeepStack level i is added at rows `visual_rows` after layer i. Returns the
    /// final-normed hidden states `[seq, d]`.
    fn run(
        &mut self,
        embeds: Tensor,
        pos: &[Vec<i64>; 3],
        visual_rows: Option<(&Tensor, &[Tensor])>,
    ) -> Result<Tensor, Error> {
        let t = &self.cfg.text_config;
        let seq = embeds.dim(0)?;
        let (nh, nkv, hd) = (t.num_attention_heads, t.num_key_value_heads, t.head_dim);
        let past = self.cache.len;
        if past + seq > self.cache.capacity {
            return Err(Error::Input(format!(
                "{} tokens do not fit the KV cache of {} tokens ({past} already in it)",
                seq, self.cache.capacity
            )));
        }
        let (cos, sin) = self.mrope(pos)?;
        let shape = Heads { heads: nh, kv_heads: nkv, head_dim: hd };
        let scale = (hd as f64).powf(-0.5);
        let mut x = embeds;
        for (li, layer) in self.layers.iter().enumerate() {
            let h = layer.ln1.forward(&x)?;
            let qkv = layer.qkv.forward(&h)?;
            let norms = HeadNorms { q: &layer.q_norm.w, k: &layer.k_norm.w, eps: layer.q_norm.eps };
            let (q, k, v) = split_qkv(&qkv, (nh, nkv, hd), Some(norms), &cos, &sin)?;
            let (k, v) = self.cache.append(li, &k, &v)?;
            // Causal over the new tokens; every cached token is visible.
            let o = attention(&q, &k, &v, shape, Visible::Causal { past }, scale)?;
            x = layer.o.forward_add(&o, &x)?;
            let h = layer.ln2.forward(&x)?;
            x = layer.down.forward_add(&swiglu(&layer.gate_up.forward(&h)?)?, &x)?;
            if let Some((rows, levels)) = visual_rows {
                if let Some(level) = levels.get(li) {
                    x = x.index_add(rows, &level.to_device(&self.device)?.to_dtype(self.dtype)?, 0)?;
                }
            }
        }
        self.cache.len += seq;
        Ok(self.norm.forward(&x)?)
    }

    /// Causal prefill of a prompt after [`reset`](Self::reset): image-token rows take the
    /// visual embeddings (in order), DeepStack levels are injected, positions follow the
    /// rope index. Returns logits for every position, `[seq, vocab]` (f32).
    #[tracing::instrument(level = "debug", skip_all, fields(seq = ids.len()))]
    pub fn prefill(
        &mut self,
        ids: &[u32],
        vision: Option<(&VisionOutput, &[[usize; 3]])>,
    ) -> Result<Tensor, Error> {
        let h = self.prefill_hidden(ids, vision)?;
        Ok(self.lm_head.forward(&h)?.to_dtype(DType::F32)?)
    }

    /// As [`prefill`](Self::prefill), returning only the last position's logits `[vocab]`.
    pub fn prefill_last(
        &mut self,
        ids: &[u32],
        vision: Option<(&VisionOutput, &[[usize; 3]])>,
    ) -> Result<Tensor, Error> {
        let h = self.prefill_hidden(ids, vision)?;
        let last = h.narrow(0, h.dim(0)? - 1, 1)?;
        Ok(self.lm_head.forward(&last)?.squeeze(0)?.to_dtype(DType::F32)?)
    }

    fn prefill_hidden(
        &mut self,
        ids: &[u32],
        vision: Option<(&VisionOutput, &[[usize; 3]])>,
    ) -> Result<Tensor, Error> {
        self.reset();
        if ids.is_empty() {
            return Err(Error::Input("empty prompt".into()));
        }
        let vocab = self.cfg.text_config.vocab_size;
        if let Some(&bad) = ids.iter().find(|&&t| t as usize >= vocab) {
            return Err(Error::Input(format!("token id {bad} is outside the vocabulary ({vocab})")));
        }
        let image_tok = self.cfg.image_token_id;
        let merge = self.cfg.vision_config.spatial_merge_size;
        let ids_t = Tensor::from_slice(ids, ids.len(), &self.device)?;
        let mut embeds = self.embed(&ids_t)?;
        let grids: &[[usize; 3]] = vision.map(|(_, g)| g).unwrap_or(&[]);
        let ri = rope_index(ids, grids, image_tok, self.cfg.vision_start_token_id, merge)?;
        let rows: Vec<u32> =
            ids.iter().enumerate().filter(|(_, &t)| t == image_tok).map(|(i, _)| i as u32).collect();
        let rows_t;
        let visual = match vision {
            Some((v, _)) if !rows.is_empty() => {
                if v.embeds.dim(0)? != rows.len() {
                    return Err(Error::Input(format!(
                        "{} image tokens but {} visual embeddings",
                        rows.len(),
                        v.embeds.dim(0)?
                    )));
                }
                rows_t = Tensor::from_slice(&rows, rows.len(), &self.device)?;
                // masked_scatter: zero the placeholder rows, then add the embeddings.
                let keep: Vec<f32> = ids.iter().map(|&t| if t == image_tok { 0.0 } else { 1.0 }).collect();
                let keep = Tensor::from_vec(keep, (ids.len(), 1), &self.device)?.to_dtype(self.dtype)?;
                embeds = embeds.broadcast_mul(&keep)?.index_add(
                    &rows_t,
                    &v.embeds.to_device(&self.device)?.to_dtype(self.dtype)?,
                    0,
                )?;
                Some((&rows_t, v.deepstack.as_slice()))
            }
            _ => None,
        };
        let h = self.run(embeds, &ri.positions, visual)?;
        self.rope_delta = ri.delta;
        Ok(h)
    }

    /// One decode step for `token` after a prefill: logits `[vocab]` (f32).
    pub fn decode_step(&mut self, token: u32) -> Result<Tensor, Error> {
        if self.cache.len == 0 {
            return Err(Error::Input("decode_step before prefill".into()));
        }
        let vocab = self.cfg.text_config.vocab_size;
        if token as usize >= vocab {
            return Err(Error::Input(format!("token id {token} is outside the vocabulary ({vocab})")));
        }
        let p = self.cache.len as i64 + self.rope_delta;
        let pos = [vec![p], vec![p], vec![p]];
        let ids = Tensor::from_slice(&[token], 1, &self.device)?;
        let e = self.embed(&ids)?;
        let h = self.run(e, &pos, None)?;
        Ok(self.lm_head.forward(&h)?.squeeze(0)?.to_dtype(DType::F32)?)
    }

    /// Prefill + decode until a stop token or `max_new_tokens`, timing the first token.
    #[tracing::instrument(level = "info", skip_all, fields(prompt = ids.len()))]
    pub fn generate(
        &mut self,
        ids: &[u32],
        vision: Option<(&VisionOutput, &[[usize; 3]])>,
        opts: &GenerateOptions,
    ) -> Result<Generation, Error> {
        let start = Instant::now();
        let mut rng = rand::rngs::StdRng::seed_from_u64(opts.seed);
        let mut logits = self.prefill_last(ids, vision)?;
        let mut tokens = Vec::new();
        let mut ttft = Duration::ZERO;
        let mut stopped = false;
        while tokens.len() < opts.max_new_tokens {
            let tok = sample(&logits, opts, &mut rng)?;
            if tokens.is_empty() {
                ttft = start.elapsed();
            }
            tokens.push(tok);
            if opts.stop_tokens.contains(&tok) {
                stopped = true;
                break;
            }
            if tokens.len() == opts.max_new_tokens {
                break;
            }
            logits = self.decode_step(tok)?;
        }
        let total = start.elapsed();
        let g = Generation { tokens, stopped, prompt_tokens: ids.len(), ttft, total };
        tracing::info!(
            ttft_ms = g.ttft.as_secs_f64() * 1e3,
            decode_tps = g.decode_tokens_per_s(),
            n = g.tokens.len(),
            "generated"
        );
        Ok(g)
    }
}

/// Greedy (temperature 0) or temperature + top-p sampling from `[vocab]` logits.
pub fn sample(logits: &Tensor, opts: &GenerateOptions, rng: &mut impl Rng) -> Result<u32, Error> {
    let v: Vec<f32> = logits.to_dtype(DType::F32)?.to_vec1()?;
    sample_values(&v, opts, rng)
}

/// [`sample`] over logits already read out (a constrained decoder masks them first:
/// `-inf` entries are never drawn, and at least one entry must be finite).
pub fn sample_values(v: &[f32], opts: &GenerateOptions, rng: &mut impl Rng) -> Result<u32, Error> {
    if v.is_empty() || v.iter().any(|x| x.is_nan()) || v.iter().all(|x| *x == f32::NEG_INFINITY) {
        return Err(Error::Input("logits are empty, NaN or all -inf".into()));
    }
    let argmax = || {
        // First maximum, as torch.argmax.
        let mut best = 0;
        for (i, &x) in v.iter().enumerate() {
            if x > v[best] {
                best = i;
            }
        }
        best as u32
    };
    if opts.temperature <= 0.0 {
        return Ok(argmax());
    }
    let t = opts.temperature as f32;
    let max = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let mut p: Vec<(usize, f64)> =
        v.iter().enumerate().map(|(i, &x)| (i, (((x - max) / t) as f64).exp())).collect();
    let z: f64 = p.iter().map(|x| x.1).sum();
    p.iter_mut().for_each(|x| x.1 /= z);
    // Masked (-inf) entries have no mass and are never drawn, whatever the rounding.
    p.retain(|x| x.1 > 0.0);
    p.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    // Keep the smallest prefix whose mass reaches top_p (at least one token).
    let mut kept = 0;
    let mut mass = 0.0;
    for x in &p {
        kept += 1;
        mass += x.1;
        if mass >= opts.top_p {
            break;
        }
    }
    let p = &p[..kept];
    let mut u = rng.random::<f64>() * mass;
    for x in p {
        u -= x.1;
        if u <= 0.0 {
            return Ok(x.0 as u32);
        }
    }
    Ok(p[kept - 1].0 as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rope_index_matches_qwen3_vl_layout() {
        // text(2) <vs> 4 image tokens (grid 1x4x4, merge 2 -> 2x2) <ve> text(1)
        let (img, vs, ve) = (9u32, 8u32, 7u32);
        let ids = [1, 2, vs, img, img, img, img, ve, 3];
        let ri = rope_index(&ids, &[[1, 4, 4]], img, vs, 2).unwrap();
        assert_eq!(ri.positions[0], vec![0, 1, 2, 3, 3, 3, 3, 5, 6]);
        assert_eq!(ri.positions[1], vec![0, 1, 2, 3, 3, 4, 4, 5, 6]);
        assert_eq!(ri.positions[2], vec![0, 1, 2, 3, 4, 3, 4, 5, 6]);
        assert_eq!(ri.delta, 7 - 9);
        assert!(rope_index(&ids, &[[1, 4, 8]], img, vs, 2).is_err());
        let plain = rope_index(&[1, 2, 3], &[], img, vs, 2).unwrap();
        assert_eq!(plain.positions[1], vec![0, 1, 2]);
        assert_eq!(plain.delta, 0);
        // Image tokens not announced by <|vision_start|>: text positions (as transformers).
        let bare = [1, 2, ve, img, img, img, img, ve, 3];
        let ri = rope_index(&bare, &[[1, 4, 4]], img, vs, 2).unwrap();
        assert_eq!(ri.positions[1], (0..9).collect::<Vec<i64>>());
    }

    #[test]
    fn sampling_is_greedy_at_zero_and_seeded_otherwise() {
        let logits = Tensor::new(&[0.1f32, 2.0, 1.9, -1.0], &Device::Cpu).unwrap();
        let greedy = GenerateOptions::default();
        let mut rng = rand::rngs::StdRng::seed_from_u64(0);
        assert_eq!(sample(&logits, &greedy, &mut rng).unwrap(), 1);
        let hot = GenerateOptions { temperature: 1.0, top_p: 0.9, seed: 3, ..Default::default() };
        let draw = |seed| {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
            (0..64).map(|_| sample(&logits, &hot, &mut rng).unwrap()).collect::<Vec<_>>()
        };
        assert_eq!(draw(5), draw(5));
        let d = draw(5);
        // top_p 0.9 keeps tokens 1, 2 and 0 (mass of 1 and 2 alone is ~0.84); never 3.
        assert!(d.iter().all(|&t| t != 3));
        assert!(d.contains(&1) && d.contains(&2));
        let narrow = GenerateOptions { top_p: 0.1, ..hot };
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        assert!((0..32).all(|_| sample(&logits, &narrow, &mut rng).unwrap() == 1));
    }
}
