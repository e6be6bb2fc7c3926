//! The models' tensor ops: a CPU f32 kernel for each, and candle's ops for every other
//! device and dtype (the CUDA build runs the same model code through the fallbacks).
//!
//! Why kernels of our own on CPU: candle 0.11 runs a matmul on rayon (gemm splits it and
//! joins several times per call) and an element-wise op on a second pool, its barrier
//! pool, whose workers spin 25,000 times after each op. With as many threads as cores the
//! two pools take the cores from each other, and rayon's workers fall asleep between two
//! matmuls and have to be woken: a 149 x 512 x 1536 matmul ran at 100 GFLOP/s between other
//! ops and at 150 back to back. Here every op of the vision tower and the decoder runs on
//! the barrier pool alone, whose spinning then keeps its workers warm for the next op:
//! - a matmul is split into column blocks, one single-threaded gemm call per thread, with the
//!   bias and the residual add folded into gemm's accumulate;
//! - attention is fused per head: scores, softmax and the product with V are one task that
//!   reads Q, K and V in the projection's own row layout (no head transposes, no mask tensor);
//! - the normalisations, rotary embedding and activations are row-parallel loops written
//!   so they vectorise (tanh, exp and erf as rational or polynomial forms rather than libm
//!   calls, which cost up to ~45 ns an element and keep a loop scalar).

use std::ops::Range;

use candle_core::{DType, Device, Storage, Tensor, D};

/// Below this many multiply-adds an op runs on the calling thread: a dispatch to the pool
/// costs a few microseconds, more than a decode step's element-wise work.
const PAR_MIN_WORK: usize = 1 << 15;

/// Threads of the pool including the caller (candle's thread count, `RAYON_NUM_THREADS`).
fn pool_threads() -> usize {
    candle_core::utils::barrier_pool().n_workers() + 1
}

/// Runs `f` over `0..items`, on the pool when the work is worth it. `f` gets disjoint ranges.
fn for_ranges(items: usize, work_per_item: usize, f: impl Fn(Range<usize>) + Sync) {
    if items == 0 {
        return;
    }
    if items == 1 || items.saturating_mul(work_per_item) < PAR_MIN_WORK || pool_threads() == 1 {
        f(0..items);
    } else {
        candle_core::utils::barrier_pool().execute_chunked(items, f);
    }
}

/// A pointer to an output buffer that tasks write disjoint parts of.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: every task writes only the elements of its own range (each use says which).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The pointer itself (a method, so closures capture the `Sync` wrapper, not the field).
    fn ptr(&self) -> *mut f32 {
        self.0
    }

    /// # Safety
    /// `start..start + len` is inside the buffer and no other task touches it meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn slice(&self, start: usize, len: usize) -> &mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add(start), len)
    }
}

/// Runs `f` over the f32 elements of `t` when it is a contiguous CPU f32 tensor.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Option<R> {
    if t.dtype() != DType::F32 || !matches!(t.device(), Device::Cpu) {
        return None;
    }
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = layout.contiguous_offsets()?;
    match &*storage {
        Storage::Cpu(cpu) => cpu.as_slice::<f32>().ok().map(|s| f(&s[start..end])),
        _ => None,
    }
}

/// Whether the CPU f32 kernels apply to all of `ts`.
fn cpu_f32(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu))
}

/// `dst[m x n] = (accumulate ? dst : 0) + beta * lhs[m x k] * rhs[k x n]` on this thread;
/// strides in elements, `dst` row-major with row stride `dst_rs`.
///
/// # Safety
/// Every pointer with its strides addresses valid memory for the given sizes, and nothing
/// else writes `dst`'s elements meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_on_this_thread(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    lhs: *const f32,
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: *const f32,
    (rhs_rs, rhs_cs): (usize, usize),
    beta: f32,
) {
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        accumulate,
        lhs,
        lhs_cs as isize,
        lhs_rs as isize,
        rhs,
        rhs_cs as isize,
        rhs_rs as isize,
        1.0,
        beta,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// `x W + b (+ residual)`: `x` `[.., in]`, `w_t` `[in, out]`, `b` `[out]`, `residual` of the
/// output's shape `[.., out]`.
pub(crate) fn linear(
    x: &Tensor,
    w_t: &Tensor,
    b: Option<&Tensor>,
    residual: Option<&Tensor>,
) -> candle_core::Result<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().ok_or_else(|| candle_core::Error::Msg("linear of a scalar".into()))?;
    let (w_in, out) = w_t.dims2()?;
    if w_in != inp {
        candle_core::bail!("linear: input is {dims:?}, the weight takes {w_in} features");
    }
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let mut out_dims = dims.clone();
    *out_dims.last_mut().expect("rank >= 1") = out;
    if let Some(r) = residual {
        if r.dims() != out_dims.as_slice() {
            candle_core::bail!("linear: residual is {:?}, the output {out_dims:?}", r.dims());
        }
    }
    let mut all = vec![x, w_t];
    all.extend(b);
    all.extend(residual);
    if !cpu_f32(&all) {
        let y = x.reshape((rows, inp))?.matmul(w_t)?;
        let y = match b {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let y = y.reshape(out_dims)?;
        return match residual {
            Some(r) => y + r,
            None => Ok(y),
        };
    }
    let x = x.contiguous()?;
    let w_t = w_t.contiguous()?;
    // The destination starts as residual + bias, which gemm accumulates onto.
    let mut dst = match residual {
        Some(r) => r.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
        None => vec![0f32; rows * out],
    };
    if let Some(b) = b {
        let b = b.to_vec1::<f32>()?;
        dst.chunks_mut(out).for_each(|row| row.iter_mut().zip(&b).for_each(|(d, b)| *d += b));
    }
    let accumulate = residual.is_some() || b.is_some();
    with_f32(&x, |xs| {
        with_f32(&w_t, |ws| {
            let threads = pool_threads();
            // One column block per thread (multiples of 16, gemm's widest register tile): each
            // packs all of x once, which is cheap next to its share of the product.
            let blocks = if rows * inp * out < PAR_MIN_WORK * 8 { 1 } else { threads.min(out.div_ceil(16)) };
            let width = out.div_ceil(blocks).div_ceil(16) * 16;
            let dst_ptr = OutPtr(dst.as_mut_ptr());
            let (xp, wp) = (xs.as_ptr() as usize, ws.as_ptr() as usize);
            for_ranges(blocks, rows * inp * width, |range| {
                for blk in range {
                    let c0 = blk * width;
                    if c0 >= out {
                        continue;
                    }
                    let w = width.min(out - c0);
                    // SAFETY: block `blk` writes only columns c0..c0 + w of every row.
                    unsafe {
                        gemm_on_this_thread(
                            (rows, w, inp),
                            dst_ptr.ptr().add(c0),
                            out,
                            accumulate,
                            xp as *const f32,
                            (inp, 1),
                            (wp as *const f32).add(c0),
                            (out, 1),
                            1.0,
                        )
                    }
                }
            });
        })
    })
    .flatten()
    .ok_or_else(|| candle_core::Error::Msg("linear: CPU f32 storage expected".into()))?;
    Tensor::from_vec(dst, out_dims, &Device::Cpu)
}

/// Applies `f(input row, output row)` to each row of the last dimension of `x`, a CPU f32
/// tensor (callers check [`cpu_f32`] and take candle's op otherwise), on the pool.
fn map_rows(
    x: &Tensor,
    out_cols: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> candle_core::Result<Tensor> {
    let x = x.contiguous()?;
    let cols = x.dim(D::Minus1)?;
    let rows = x.elem_count() / cols.max(1);
    let mut out_dims = x.dims().to_vec();
    *out_dims.last_mut().expect("rank >= 1") = out_cols;
    let mut dst = vec![0f32; rows * out_cols];
    let dst_ptr = OutPtr(dst.as_mut_ptr());
    with_f32(&x, |xs| {
        let xp = xs.as_ptr() as usize;
        for_ranges(rows, cols, |range| {
            for r in range {
                // SAFETY: row r of the input is read, row r of the output written, by this task only.
                let (src, out) = unsafe {
                    (
                        std::slice::from_raw_parts((xp as *const f32).add(r * cols), cols),
                        dst_ptr.slice(r * out_cols, out_cols),
                    )
                };
                f(src, out);
            }
        });
    })
    .ok_or_else(|| candle_core::Error::Msg("map_rows: CPU f32 storage expected".into()))?;
    Tensor::from_vec(dst, out_dims, &Device::Cpu)
}

/// transformers' `LayerNorm` over the last dimension.
pub(crate) fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> candle_core::Result<Tensor> {
    if !cpu_f32(&[x, w, b]) {
        return candle_nn::ops::layer_norm(x, w, b, eps);
    }
    let (w, b) = (w.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
    let cols = x.dim(D::Minus1)?;
    if w.len() != cols || b.len() != cols {
        candle_core::bail!("layer_norm: {cols} features, weight {} and bias {}", w.len(), b.len());
    }
    map_rows(x, cols, |src, out| {
        let n = src.len() as f32;
        let mean = sum(src) / n;
        let var = sum_of(src, |v| (v - mean) * (v - mean)) / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, s), w), b) in out.iter_mut().zip(src).zip(&w).zip(&b) {
            *o = (s - mean) * inv * w + b;
        }
    })
}

fn rms_norm_row(src: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
    let ms = sum_of(src, |v| v * v) / src.len() as f32;
    let inv = 1.0 / (ms + eps).sqrt();
    for ((o, s), w) in out.iter_mut().zip(src).zip(w) {
        *o = s * inv * w;
    }
}

/// Qwen's RMSNorm over the last dimension.
pub(crate) fn rms_norm(x: &Tensor, w: &Tensor, eps: f32) -> candle_core::Result<Tensor> {
    if !cpu_f32(&[x, w]) {
        return candle_nn::ops::rms_norm(x, w, eps);
    }
    let w = w.to_vec1::<f32>()?;
    let cols = x.dim(D::Minus1)?;
    if w.len() != cols {
        candle_core::bail!("rms_norm: {cols} features, weight {}", w.len());
    }
    map_rows(x, cols, |src, out| rms_norm_row(src, &w, eps, out))
}

/// Rotary embedding of one head in place, `rotate_half` form (HF's `apply_rotary_pos_emb`):
/// `cos`/`sin` hold the `hd / 2` distinct frequencies.
fn rope_head(x: &mut [f32], cos: &[f32], sin: &[f32]) {
    let half = x.len() / 2;
    let (a, b) = x.split_at_mut(half);
    for (((a, b), c), s) in a.iter_mut().zip(b.iter_mut()).zip(cos).zip(sin) {
        let (x1, x2) = (*a, *b);
        *a = x1 * c - x2 * s;
        *b = x2 * c + x1 * s;
    }
}

/// Per-head RMSNorm weights of q and k (Qwen3's `q_norm`/`k_norm`).
pub(crate) struct HeadNorms<'a> {
    pub q: &'a Tensor,
    pub k: &'a Tensor,
    pub eps: f32,
}

/// Splits a fused projection `[rows, (q_heads + 2 kv_heads) hd]` (q | k | v, each head-major)
/// into q `[rows, q_heads hd]`, k and v `[rows, kv_heads hd]`; q and k get each head's
/// RMSNorm (when given), then the rotary embedding at their row's `cos`/`sin` `[rows, hd / 2]`.
pub(crate) fn split_qkv(
    qkv: &Tensor,
    (q_heads, kv_heads, hd): (usize, usize, usize),
    norms: Option<HeadNorms<'_>>,
    cos: &Tensor,
    sin: &Tensor,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let (rows, width) = qkv.dims2()?;
    let (nq, nkv) = (q_heads * hd, kv_heads * hd);
    if width != nq + 2 * nkv {
        candle_core::bail!(
            "split_qkv: {width} columns, {q_heads} + 2 x {kv_heads} heads of {hd} need {}",
            nq + 2 * nkv
        );
    }
    let mut all = vec![qkv, cos, sin];
    if let Some(n) = &norms {
        all.extend([n.q, n.k]);
    }
    if !cpu_f32(&all) {
        return split_qkv_candle(qkv, (q_heads, kv_heads, hd), norms, cos, sin);
    }
    let qkv = qkv.contiguous()?;
    let (cos, sin) = (
        cos.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
        sin.contiguous()?.flatten_all()?.to_vec1::<f32>()?,
    );
    if cos.len() != rows * hd / 2 || sin.len() != rows * hd / 2 {
        candle_core::bail!(
            "split_qkv: cos/sin hold {} values, {rows} rows of {hd} need {}",
            cos.len(),
            rows * hd / 2
        );
    }
    let (qn, kn, eps) = match &norms {
        Some(n) => (Some(n.q.to_vec1::<f32>()?), Some(n.k.to_vec1::<f32>()?), n.eps),
        None => (None, None, 0.0),
    };
    let mut q = vec![0f32; rows * nq];
    let mut k = vec![0f32; rows * nkv];
    let mut v = vec![0f32; rows * nkv];
    let (qp, kp, vp) = (OutPtr(q.as_mut_ptr()), OutPtr(k.as_mut_ptr()), OutPtr(v.as_mut_ptr()));
    with_f32(&qkv, |src| {
        let sp = src.as_ptr() as usize;
        for_ranges(rows, width, |range| {
            for r in range {
                // SAFETY: row r of each output is written by this task only.
                let (row, qr, kr, vr) = unsafe {
                    (
                        std::slice::from_raw_parts((sp as *const f32).add(r * width), width),
                        qp.slice(r * nq, nq),
                        kp.slice(r * nkv, nkv),
                        vp.slice(r * nkv, nkv),
                    )
                };
                let (c, s) = (&cos[r * hd / 2..(r + 1) * hd / 2], &sin[r * hd / 2..(r + 1) * hd / 2]);
                for (dst, src, w) in
                    [(qr, &row[..nq], qn.as_deref()), (kr, &row[nq..nq + nkv], kn.as_deref())]
                {
                    for (d, s_) in dst.chunks_mut(hd).zip(src.chunks(hd)) {
                        match w {
                            Some(w) => rms_norm_row(s_, w, eps, d),
                            None => d.copy_from_slice(s_),
                        }
                        rope_head(d, c, s);
                    }
                }
                vr.copy_from_slice(&row[nq + nkv..]);
            }
        });
    })
    .ok_or_else(|| candle_core::Error::Msg("split_qkv: CPU f32 storage expected".into()))?;
    let dev = Device::Cpu;
    Ok((
        Tensor::from_vec(q, (rows, nq), &dev)?,
        Tensor::from_vec(k, (rows, nkv), &dev)?,
        Tensor::from_vec(v, (rows, nkv), &dev)?,
    ))
}

/// [`split_qkv`] in candle ops, for devices and dtypes without the CPU kernel.
fn split_qkv_candle(
    qkv: &Tensor,
    (q_heads, kv_heads, hd): (usize, usize, usize),
    norms: Option<HeadNorms<'_>>,
    cos: &Tensor,
    sin: &Tensor,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let rows = qkv.dim(0)?;
    let (nq, nkv) = (q_heads * hd, kv_heads * hd);
    let part = |off: usize, heads: usize, w: Option<&Tensor>, rotate: bool| -> candle_core::Result<Tensor> {
        let x = qkv.narrow(1, off, heads * hd)?.reshape((rows, heads, hd))?;
        let x = match (w, &norms) {
            (Some(w), Some(n)) => candle_nn::ops::rms_norm(&x, w, n.eps)?,
            _ => x,
        };
        let x = if rotate {
            let x = x.transpose(0, 1)?.contiguous()?.unsqueeze(0)?;
            candle_nn::rotary_emb::rope(&x, cos, sin)?.squeeze(0)?.transpose(0, 1)?
        } else {
            x
        };
        x.contiguous()?.reshape((rows, heads * hd))
    };
    let (qw, kw) = (norms.as_ref().map(|n| n.q), norms.as_ref().map(|n| n.k));
    Ok((part(0, q_heads, qw, true)?, part(nq, kv_heads, kw, true)?, part(nq + nkv, kv_heads, None, false)?))
}

/// Which keys each query row of [`attention`] sees.
pub(crate) enum Visible<'a> {
    /// Consecutive independent blocks of these lengths (the vision tower's frames): a row
    /// sees every row of its own block.
    Blocks(&'a [usize]),
    /// Causal after `past` cached rows: query row i (absolute `past + i`) sees keys
    /// `0..=past + i`.
    Causal { past: usize },
}

/// Head counts of [`attention`]: query head h reads kv head `h / (heads / kv_heads)` (GQA).
#[derive(Clone, Copy)]
pub(crate) struct Heads {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

/// Scaled dot-product attention `softmax(scale q k^T) v` per head, in the projections' row
/// layout: `q` `[q_rows, heads hd]`, `k` and `v` `[kv_rows, kv_heads hd]`; returns
/// `[q_rows, heads hd]`.
pub(crate) fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    shape: Heads,
    visible: Visible<'_>,
    scale: f64,
) -> candle_core::Result<Tensor> {
    let Heads { heads, kv_heads, head_dim: hd } = shape;
    let (q_rows, qw) = q.dims2()?;
    let (kv_rows, kw) = k.dims2()?;
    if qw != heads * hd
        || kw != kv_heads * hd
        || v.dims() != k.dims()
        || kv_heads == 0
        || heads % kv_heads != 0
    {
        candle_core::bail!(
            "attention: q {:?}, k {:?}, v {:?} for {heads} heads over {kv_heads} kv heads of {hd}",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    match visible {
        Visible::Blocks(lens) if lens.iter().sum::<usize>() != q_rows || q_rows != kv_rows => {
            candle_core::bail!("attention: blocks {lens:?} for {q_rows} query and {kv_rows} key rows")
        }
        Visible::Causal { past } if past + q_rows != kv_rows => {
            candle_core::bail!("attention: {past} cached + {q_rows} new rows, {kv_rows} key rows")
        }
        _ => {}
    }
    if !cpu_f32(&[q, k, v]) {
        return attention_candle(q, k, v, shape, &visible, scale);
    }
    let rep = heads / kv_heads;
    // Tasks: (head, first query row, end row, first key row, visible keys of the task's last row).
    const BLOCK_ROWS: usize = 64;
    let mut tasks: Vec<(usize, usize, usize, usize, usize)> = Vec::new();
    let mut push_rows = |h: usize, r0: usize, r1: usize, key0: usize, keys_at: &dyn Fn(usize) -> usize| {
        let mut r = r0;
        while r < r1 {
            let e = (r + BLOCK_ROWS).min(r1);
            tasks.push((h, r, e, key0, keys_at(e - 1)));
            r = e;
        }
    };
    for h in 0..heads {
        match &visible {
            Visible::Blocks(lens) => {
                let mut off = 0;
                for &len in lens.iter() {
                    push_rows(h, off, off + len, off, &|_| len);
                    off += len;
                }
            }
            Visible::Causal { past } => push_rows(h, 0, q_rows, 0, &|row| past + row + 1),
        }
    }
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    let (qs, ks) = (heads * hd, kv_heads * hd);
    let mut out = vec![0f32; q_rows * qs];
    let out_ptr = OutPtr(out.as_mut_ptr());
    let scale = scale as f32;
    let causal_past = match visible {
        Visible::Causal { past } => Some(past),
        Visible::Blocks(_) => None,
    };
    let work = tasks.iter().map(|t| (t.2 - t.1) * t.4 * hd * 2).max().unwrap_or(0);
    with_f32(&q, |qd| {
        with_f32(&k, |kd| {
            with_f32(&v, |vd| {
                let (qp, kp, vp) = (qd.as_ptr() as usize, kd.as_ptr() as usize, vd.as_ptr() as usize);
                let tasks = &tasks;
                for_ranges(tasks.len(), work, |range| {
                    for &(h, r0, r1, key0, keys) in &tasks[range] {
                        let g = h / rep;
                        let m = r1 - r0;
                        let mut scores = vec![0f32; m * keys];
                        // SAFETY: q rows r0..r1 of head h, k and v rows key0..key0 + keys of kv
                        // head g are in bounds; the task writes only rows r0..r1 of head h.
                        unsafe {
                            gemm_on_this_thread(
                                (m, keys, hd),
                                scores.as_mut_ptr(),
                                keys,
                                false,
                                (qp as *const f32).add(r0 * qs + h * hd),
                                (qs, 1),
                                (kp as *const f32).add(key0 * ks + g * hd),
                                (1, ks),
                                scale,
                            );
                        }
                        for (i, row) in scores.chunks_mut(keys).enumerate() {
                            let seen = match causal_past {
                                Some(past) => past + r0 + i + 1,
                                None => keys,
                            };
                            softmax_in_place(&mut row[..seen]);
                            row[seen..].fill(0.0);
                        }
                        unsafe {
                            gemm_on_this_thread(
                                (m, hd, keys),
                                out_ptr.ptr().add(r0 * qs + h * hd),
                                qs,
                                false,
                                scores.as_ptr(),
                                (keys, 1),
                                (vp as *const f32).add(key0 * ks + g * hd),
                                (ks, 1),
                                1.0,
                            );
                        }
                    }
                });
            })
        })
    })
    .flatten()
    .flatten()
    .ok_or_else(|| candle_core::Error::Msg("attention: CPU f32 storage expected".into()))?;
    Tensor::from_vec(out, (q_rows, qs), &Device::Cpu)
}

/// [`attention`] in candle ops, for devices and dtypes without the CPU kernel.
fn attention_candle(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    Heads { heads, kv_heads, head_dim: hd }: Heads,
    visible: &Visible<'_>,
    scale: f64,
) -> candle_core::Result<Tensor> {
    let (q_rows, kv_rows) = (q.dim(0)?, k.dim(0)?);
    let rep = heads / kv_heads;
    // [heads, rows, hd], kv heads repeated for their query heads.
    let split = |x: &Tensor, rows: usize, n: usize| x.reshape((rows, n, hd))?.transpose(0, 1)?.contiguous();
    let widen = |x: Tensor, rows: usize| -> candle_core::Result<Tensor> {
        if rep == 1 {
            Ok(x)
        } else {
            x.unsqueeze(1)?.expand((kv_heads, rep, rows, hd))?.reshape((heads, rows, hd))
        }
    };
    let (qh, kh, vh) = (
        split(q, q_rows, heads)?,
        widen(split(k, kv_rows, kv_heads)?, kv_rows)?,
        widen(split(v, kv_rows, kv_heads)?, kv_rows)?,
    );
    let attend = |q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<Tensor>| -> candle_core::Result<Tensor> {
        let att = (q.matmul(&k.t()?)? * scale)?;
        let att = match mask {
            Some(m) => att.broadcast_add(&m)?,
            None => att,
        };
        candle_nn::ops::softmax_last_dim(&att)?.matmul(v)
    };
    let o = match visible {
        Visible::Blocks(lens) => {
            let mut outs = Vec::with_capacity(lens.len());
            let mut off = 0;
            for &len in lens.iter() {
                let n = |x: &Tensor| x.narrow(1, off, len)?.contiguous();
                outs.push(attend(&n(&qh)?, &n(&kh)?, &n(&vh)?, None)?);
                off += len;
            }
            Tensor::cat(&outs, 1)?
        }
        Visible::Causal { past } => {
            let mask = (q_rows > 1)
                .then(|| {
                    let m: Vec<f32> = (0..q_rows)
                        .flat_map(|i| {
                            (0..kv_rows).map(move |j| if j > past + i { f32::NEG_INFINITY } else { 0.0 })
                        })
                        .collect();
                    Tensor::from_vec(m, (1, q_rows, kv_rows), q.device())?.to_dtype(q.dtype())
                })
                .transpose()?;
            attend(&qh, &kh, &vh, mask)?
        }
    };
    o.transpose(0, 1)?.reshape((q_rows, heads * hd))
}

/// `exp(x - max) / sum` over a row in place.
fn softmax_in_place(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    // Separate passes: a running f32 sum in the exp loop would keep it from vectorising.
    row.iter_mut().for_each(|x| *x = fast_exp(*x - max));
    let inv = 1.0 / sum(row);
    row.iter_mut().for_each(|x| *x *= inv);
}

/// A sum in 8 interleaved partial sums, which the compiler keeps in one vector register
/// (a single running sum is a chain of dependent adds).
fn sum(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = xs.chunks_exact(8);
    let tail = chunks.remainder().iter().sum::<f32>();
    for c in chunks {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// A sum of `f(x)` in the same interleaved form as [`sum`].
fn sum_of(xs: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    let chunks = xs.chunks_exact(8);
    let tail = chunks.remainder().iter().map(|&x| f(x)).sum::<f32>();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += f(x);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `exp` as Cephes' `expf`: range reduction to `n ln2 + r`, a degree-5 polynomial in r,
/// and `2^n` from the exponent bits; about 1 ulp, branch-free so it vectorises. Inputs below
/// -87.3 give ~1e-38 rather than 0, which a softmax cannot tell from 0.
#[allow(clippy::excessive_precision)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_375;
    const LN2_LO: f32 = -2.121_944_400_546_905_8e-4;
    // Adding 1.5 * 2^23 rounds to the nearest integer in the default rounding mode.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_150_0e-4f32;
    p = p * r + 1.398_199_950_7e-3;
    p = p * r + 8.333_451_907_3e-3;
    p = p * r + 4.166_579_589_4e-2;
    p = p * r + 1.666_666_545_9e-1;
    p = p * r + 5.000_000_120_1e-1;
    let y = p * r * r + r + 1.0;
    // n sits in the low mantissa bits of t; reading it there rather than by `n as i32` (a
    // saturating cast, done lane by lane) keeps the loop vectorised.
    let n_bits = t.to_bits().wrapping_sub(ROUND.to_bits());
    y * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// Applies `f` to every element of a CPU f32 tensor on the pool; `None` for other tensors.
fn map_elements(x: &Tensor, f: impl Fn(f32) -> f32 + Sync) -> candle_core::Result<Option<Tensor>> {
    if !cpu_f32(&[x]) {
        return Ok(None);
    }
    let x = x.contiguous()?;
    let n = x.elem_count();
    let mut dst = vec![0f32; n];
    let dst_ptr = OutPtr(dst.as_mut_ptr());
    const CHUNK: usize = 4096;
    with_f32(&x, |xs| {
        for_ranges(n.div_ceil(CHUNK), CHUNK, |range| {
            let (lo, hi) = (range.start * CHUNK, (range.end * CHUNK).min(n));
            // SAFETY: elements lo..hi are this task's alone.
            let out = unsafe { dst_ptr.slice(lo, hi - lo) };
            out.iter_mut().zip(&xs[lo..hi]).for_each(|(o, &v)| *o = f(v));
        });
    })
    .ok_or_else(|| candle_core::Error::Msg("map_elements: CPU f32 storage expected".into()))?;
    Ok(Some(Tensor::from_vec(dst, x.shape(), &Device::Cpu)?))
}

/// tanh as a [13/6] rational function (Eigen's `generic_fast_tanh_float`, a few ulp
/// from the exact value): libm's `tanhf` costs ~45 ns here, which dominated the
/// vision MLP; this form is branch-free and vectorizes.
#[allow(clippy::excessive_precision)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    const A1: f32 = 4.893_524_558_917_86e-3;
    const A3: f32 = 6.372_619_288_754_36e-4;
    const A5: f32 = 1.485_722_357_179_79e-5;
    const A7: f32 = 5.122_297_090_371_14e-8;
    const A9: f32 = -8.604_671_522_137_35e-11;
    const A11: f32 = 2.000_187_904_824_77e-13;
    const A13: f32 = -2.760_768_477_423_55e-16;
    const B0: f32 = 4.893_525_185_543_85e-3;
    const B2: f32 = 2.268_434_632_439_00e-3;
    const B4: f32 = 1.185_347_056_866_54e-4;
    const B6: f32 = 1.198_258_394_667_02e-6;
    let c = x.clamp(-7.905_311, 7.905_311);
    let x2 = c * c;
    let mut p = x2 * A13 + A11;
    p = x2 * p + A9;
    p = x2 * p + A7;
    p = x2 * p + A5;
    p = x2 * p + A3;
    p = x2 * p + A1;
    p *= c;
    let mut q = x2 * B6 + B4;
    q = x2 * q + B2;
    q = x2 * q + B0;
    // Tiny inputs: tanh(x) = x to f32 precision.
    if x.abs() < 4e-4 {
        x
    } else {
        p / q
    }
}

fn gelu_tanh_scalar(x: f32) -> f32 {
    const K: f32 = 0.797_884_6; // sqrt(2 / pi)
    0.5 * x * (1.0 + fast_tanh(K * (x + 0.044_715 * x * x * x)))
}

/// erf by Abramowitz and Stegun 7.1.26 (absolute error under 1.5e-7, below f32's
/// resolution of GELU's output): libm's `erff` is a branchy call per element.
#[allow(clippy::excessive_precision)]
fn fast_erf(x: f32) -> f32 {
    const P: f32 = 0.327_591_1;
    const A: [f32; 5] = [0.254_829_592, -0.284_496_736, 1.421_413_741, -1.453_152_027, 1.061_405_429];
    let a = x.abs();
    let t = 1.0 / (1.0 + P * a);
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let y = 1.0 - poly * fast_exp(-a * a);
    y.copysign(x)
}

fn gelu_erf_scalar(x: f32) -> f32 {
    0.5 * x * (1.0 + fast_erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

fn silu_scalar(x: f32) -> f32 {
    x / (1.0 + fast_exp(-x))
}

/// torch's `gelu(approximate="tanh")`: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))).
pub(crate) fn gelu_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    match map_elements(x, gelu_tanh_scalar)? {
        Some(t) => Ok(t),
        None => x.gelu(),
    }
}

/// torch's exact `gelu`: 0.5 x (1 + erf(x / sqrt 2)).
pub(crate) fn gelu_erf(x: &Tensor) -> candle_core::Result<Tensor> {
    match map_elements(x, gelu_erf_scalar)? {
        Some(t) => Ok(t),
        None => x.gelu_erf(),
    }
}

/// SiLU: x / (1 + exp(-x)).
pub(crate) fn silu(x: &Tensor) -> candle_core::Result<Tensor> {
    match map_elements(x, silu_scalar)? {
        Some(t) => Ok(t),
        None => x.silu(),
    }
}

/// SwiGLU over a fused gate | up projection `[.., 2 inter]`: `silu(gate) * up`, `[.., inter]`.
pub(crate) fn swiglu(gate_up: &Tensor) -> candle_core::Result<Tensor> {
    let width = gate_up.dim(D::Minus1)?;
    if width % 2 != 0 {
        candle_core::bail!("swiglu: {width} columns do not split into gate and up");
    }
    let inter = width / 2;
    if !cpu_f32(&[gate_up]) {
        let last = gate_up.rank() - 1;
        return gate_up.narrow(last, 0, inter)?.silu()? * gate_up.narrow(last, inter, inter)?;
    }
    map_rows(gate_up, inter, |src, out| {
        let (g, u) = src.split_at(inter);
        for ((o, g), u) in out.iter_mut().zip(g).zip(u) {
            *o = silu_scalar(*g) * u;
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    fn randn(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 4.0 - 2.0).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn fast_tanh_is_within_a_few_ulp() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let e = (fast_tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
        }
        assert!(worst < 1e-6, "max abs error {worst}");
        assert_eq!(fast_tanh(100.0), fast_tanh(7.905_311));
        assert!((fast_tanh(-100.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn fast_exp_is_within_a_few_ulp_over_the_softmax_range() {
        let mut worst = 0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let exact = (x as f64).exp();
            worst = worst.max((fast_exp(x) as f64 - exact).abs() / exact);
        }
        assert!(worst < 5e-7, "max relative error {worst}");
        assert!(fast_exp(f32::NEG_INFINITY) < 1e-37);
        assert!(fast_exp(-1000.0) >= 0.0);
    }

    /// The kernels against candle's ops (the fallbacks), on shapes that take the pool and
    /// shapes that run inline.
    #[test]
    fn cpu_kernels_match_candle_ops() {
        for (rows, inp, out) in [(1, 64, 96), (149, 512, 300), (7, 33, 17)] {
            let x = randn(&[rows, inp], 1);
            let w = randn(&[inp, out], 2);
            let b = randn(&[out], 3);
            let r = randn(&[rows, out], 4);
            let want = ((x.matmul(&w).unwrap().broadcast_add(&b).unwrap()) + &r).unwrap();
            let got = linear(&x, &w, Some(&b), Some(&r)).unwrap();
            assert!(max_diff(&got, &want) < 1e-3, "linear {rows}x{inp}x{out}");
            let plain = linear(&x, &w, None, None).unwrap();
            assert!(max_diff(&plain, &x.matmul(&w).unwrap()) < 1e-3);
        }
        let x = randn(&[300, 256], 5);
        let (w, b) = (randn(&[256], 6), randn(&[256], 7));
        assert!(
            max_diff(
                &layer_norm(&x, &w, &b, 1e-6).unwrap(),
                &candle_nn::ops::layer_norm(&x, &w, &b, 1e-6).unwrap()
            ) < 1e-4
        );
        assert!(
            max_diff(&rms_norm(&x, &w, 1e-6).unwrap(), &candle_nn::ops::rms_norm(&x, &w, 1e-6).unwrap())
                < 1e-4
        );
        let big = randn(&[300, 700], 8);
        assert!(max_diff(&gelu_tanh(&big).unwrap(), &big.gelu().unwrap()) < 1e-5);
        assert!(max_diff(&silu(&big).unwrap(), &big.silu().unwrap()) < 1e-5);
        assert!(max_diff(&gelu_erf(&big).unwrap(), &big.gelu_erf().unwrap()) < 1e-6);
        let gu = randn(&[300, 512], 9);
        let want = (gu.narrow(1, 0, 256).unwrap().silu().unwrap() * gu.narrow(1, 256, 256).unwrap()).unwrap();
        assert!(max_diff(&swiglu(&gu).unwrap(), &want) < 1e-5);
    }

    #[test]
    fn split_qkv_and_attention_match_the_candle_fallbacks() {
        let hd = 16;
        for (heads, kv_heads, rows, past) in [(4, 2, 37, 0), (4, 2, 1, 9), (2, 2, 70, 5)] {
            let qkv = randn(&[rows, (heads + 2 * kv_heads) * hd], 10);
            let cos = randn(&[rows, hd / 2], 11);
            let sin = randn(&[rows, hd / 2], 12);
            let (qn, kn) = (randn(&[hd], 13), randn(&[hd], 14));
            let norms = || Some(HeadNorms { q: &qn, k: &kn, eps: 1e-6 });
            let (q, k, v) = split_qkv(&qkv, (heads, kv_heads, hd), norms(), &cos, &sin).unwrap();
            let (q2, k2, v2) = split_qkv_candle(&qkv, (heads, kv_heads, hd), norms(), &cos, &sin).unwrap();
            for (a, b) in [(&q, &q2), (&k, &k2), (&v, &v2)] {
                assert!(max_diff(a, b) < 1e-4, "split_qkv {heads}/{kv_heads} x {rows}");
            }
            let shape = Heads { heads, kv_heads, head_dim: hd };
            // Keys: `past` cached rows before the new ones.
            let kc = Tensor::cat(&[randn(&[past, kv_heads * hd], 15), k.clone()], 0).unwrap();
            let vc = Tensor::cat(&[randn(&[past, kv_heads * hd], 16), v.clone()], 0).unwrap();
            let got = attention(&q, &kc, &vc, shape, Visible::Causal { past }, 0.25).unwrap();
            let want = attention_candle(&q, &kc, &vc, shape, &Visible::Causal { past }, 0.25).unwrap();
            assert!(max_diff(&got, &want) < 1e-4, "causal attention {heads}/{kv_heads} x {rows}+{past}");
            // The same through the public entry on f64 tensors, which take the fallback.
            let f64s = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
            let wide =
                attention(&f64s(&q), &f64s(&kc), &f64s(&vc), shape, Visible::Causal { past }, 0.25).unwrap();
            assert!(max_diff(&got, &wide.to_dtype(DType::F32).unwrap()) < 1e-4);
            if past == 0 && rows > 30 {
                let lens = [rows - 30, 30];
                let got = attention(&q, &k, &v, shape, Visible::Blocks(&lens), 0.25).unwrap();
                let want = attention_candle(&q, &k, &v, shape, &Visible::Blocks(&lens), 0.25).unwrap();
                assert!(max_diff(&got, &want) < 1e-4, "block attention");
            }
        }
    }

    #[test]
    fn bad_shapes_are_errors_that_name_them() {
        let x = randn(&[3, 8], 1);
        let e = linear(&x, &randn(&[9, 4], 2), None, None).unwrap_err().to_string();
        assert!(e.contains("takes 9 features"), "{e}");
        let e =
            split_qkv(&x, (1, 1, 4), None, &randn(&[3, 2], 3), &randn(&[3, 2], 4)).unwrap_err().to_string();
        assert!(e.contains("8 columns"), "{e}");
        let q = randn(&[3, 8], 5);
        let e = attention(
            &q,
            &q,
            &q,
            Heads { heads: 2, kv_heads: 2, head_dim: 4 },
            Visible::Causal { past: 1 },
            1.0,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("1 cached + 3 new rows"), "{e}");
    }
}
