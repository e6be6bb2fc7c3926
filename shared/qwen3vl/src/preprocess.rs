//! Image preprocessing, exactly as Qwen3-VL's image processor.
//!
//! Mirrors transformers' slow `Qwen2VLImageProcessor` with Qwen3-VL's
//! `preprocessor_config.json` (patch 16, merge 2, temporal patch 2, mean = std = 0.5):
//! decode, convert to RGB (alpha dropped, as PIL's `convert("RGB")`), smart resize to
//! multiples of 32, PIL's 8-bit bicubic resampling (reproduced in fixed point, so the
//! resized pixels are bit-identical to PIL's), rescale 1/255, normalise, repeat the
//! frame to the temporal patch, flatten patches in the processor's element order.

use std::path::Path;

use serde::Deserialize;

use crate::Error;

/// Settings of the image processor.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessorConfig {
    /// Lower bound of resized pixels (`size.shortest_edge`, which is a pixel count).
    pub min_pixels: usize,
    /// Upper bound of resized pixels (`size.longest_edge`, a pixel count).
    pub max_pixels: usize,
    /// Spatial patch side.
    pub patch_size: usize,
    /// Patches merged per side by the vision merger.
    pub merge_size: usize,
    /// Frames per temporal patch; a still image is repeated to fill it.
    pub temporal_patch_size: usize,
    /// Per-channel mean after rescaling.
    pub image_mean: [f32; 3],
    /// Per-channel standard deviation after rescaling.
    pub image_std: [f32; 3],
    /// Largest `width * height` a file header may declare before it is decoded
    /// (decompression-bomb guard; not part of Hugging Face's processor).
    pub max_input_pixels: u64,
    /// Largest image file read, bytes (not part of Hugging Face's processor).
    pub max_input_bytes: u64,
}

/// The most pixels a resize target (`min_pixels`, `max_pixels`) may have: 64 Mpx, four times
/// Qwen3-VL's default budget. Beyond it one frame's patches alone would take gigabytes.
pub const RESIZE_PIXEL_CEILING: usize = 1 << 26;
/// The most pixels `max_input_pixels` may allow: 256 Mpx (768 MB decoded as RGB8).
pub const INPUT_PIXEL_CEILING: u64 = 1 << 28;
/// The most bytes `max_input_bytes` may allow: 1 GiB.
pub const INPUT_BYTES_CEILING: u64 = 1 << 30;

impl Default for ImageProcessorConfig {
    /// Qwen3-VL's `preprocessor_config.json`, with a 64-megapixel and 64 MiB input limit.
    fn default() -> Self {
        Self {
            min_pixels: 65536,
            max_pixels: 16_777_216,
            patch_size: 16,
            merge_size: 2,
            temporal_patch_size: 2,
            image_mean: [0.5; 3],
            image_std: [0.5; 3],
            max_input_pixels: 64 * 1024 * 1024,
            max_input_bytes: 64 * 1024 * 1024,
        }
    }
}

/// Largest `preprocessor_config.json` read.
const CONFIG_FILE_MAX_BYTES: u64 = 1 << 20;

#[derive(Deserialize)]
struct SizeJson {
    shortest_edge: Option<usize>,
    longest_edge: Option<usize>,
}

#[derive(Deserialize)]
struct PreprocessorJson {
    size: Option<SizeJson>,
    min_pixels: Option<usize>,
    max_pixels: Option<usize>,
    patch_size: Option<usize>,
    merge_size: Option<usize>,
    temporal_patch_size: Option<usize>,
    image_mean: Option<[f32; 3]>,
    image_std: Option<[f32; 3]>,
}

impl ImageProcessorConfig {
    /// The image processor of a checkpoint folder: its `preprocessor_config.json`, or
    /// Qwen3-VL's defaults when the folder has none.
    pub fn of_checkpoint(dir: &Path) -> Result<Self, Error> {
        let file = dir.join("preprocessor_config.json");
        if file.is_file() {
            Self::from_file(&file)
        } else {
            Ok(Self::default())
        }
    }

    /// Reads a Hugging Face `preprocessor_config.json`; absent keys keep Qwen3-VL's defaults.
    pub fn from_file(path: &Path) -> Result<Self, Error> {
        let text =
            crate::file::read_regular_text(path, CONFIG_FILE_MAX_BYTES).map_err(|e| Error::io(path, e))?;
        let j: PreprocessorJson =
            serde_json::from_str(&text).map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        let mut c = Self::default();
        if let Some(s) = j.size {
            c.min_pixels = s.shortest_edge.unwrap_or(c.min_pixels);
            c.max_pixels = s.longest_edge.unwrap_or(c.max_pixels);
        }
        c.min_pixels = j.min_pixels.unwrap_or(c.min_pixels);
        c.max_pixels = j.max_pixels.unwrap_or(c.max_pixels);
        c.patch_size = j.patch_size.unwrap_or(c.patch_size);
        c.merge_size = j.merge_size.unwrap_or(c.merge_size);
        c.temporal_patch_size = j.temporal_patch_size.unwrap_or(c.temporal_patch_size);
        c.image_mean = j.image_mean.unwrap_or(c.image_mean);
        c.image_std = j.image_std.unwrap_or(c.image_std);
        c.validate().map_err(|e| Error::Config(format!("{}: {e}", path.display())))?;
        Ok(c)
    }

    /// Checks the settings; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        if self.patch_size == 0 || self.merge_size == 0 || self.temporal_patch_size == 0 {
            return Err("patch_size, merge_size and temporal_patch_size must be positive".into());
        }
        if self.min_pixels > self.max_pixels {
            return Err(format!(
                "min_pixels ({}) is larger than max_pixels ({})",
                self.min_pixels, self.max_pixels
            ));
        }
        if self.max_pixels > RESIZE_PIXEL_CEILING {
            return Err(format!(
                "max_pixels ({}) is over the ceiling of {RESIZE_PIXEL_CEILING}",
                self.max_pixels
            ));
        }
        if self.max_input_pixels == 0 || self.max_input_pixels > INPUT_PIXEL_CEILING {
            return Err(format!(
                "max_input_pixels ({}) is outside 1..={INPUT_PIXEL_CEILING}",
                self.max_input_pixels
            ));
        }
        if self.max_input_bytes == 0 || self.max_input_bytes > INPUT_BYTES_CEILING {
            return Err(format!(
                "max_input_bytes ({}) is outside 1..={INPUT_BYTES_CEILING}",
                self.max_input_bytes
            ));
        }
        let f = self.factor();
        if self.patch_size > 1024 || self.merge_size > 64 || self.temporal_patch_size > 64 {
            return Err(
                "patch_size (at most 1024), merge_size or temporal_patch_size (at most 64) is too large"
                    .into(),
            );
        }
        if self.max_pixels < f * f {
            return Err(format!("max_pixels ({}) is below one merged patch ({f} x {f})", self.max_pixels));
        }
        if self.image_std.iter().any(|&s| s == 0.0 || !s.is_finite()) {
            return Err("image_std must be finite and non-zero".into());
        }
        Ok(())
    }

    /// Side multiple of the resized image: patch x merge (32 for Qwen3-VL).
    pub fn factor(&self) -> usize {
        self.patch_size * self.merge_size
    }

    /// Values per flattened patch: 3 x temporal x patch x patch.
    pub fn patch_dim(&self) -> usize {
        3 * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

/// The processor's output for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocessed {
    /// Row-major `[grid_t * grid_h * grid_w, patch_dim]`.
    pub pixel_values: Vec<f32>,
    /// Values per row (1536 for Qwen3-VL).
    pub patch_dim: usize,
    /// `(t, h, w)` in patches.
    pub grid_thw: [usize; 3],
}

impl Preprocessed {
    /// Number of patch rows.
    pub fn num_patches(&self) -> usize {
        self.grid_thw.iter().product()
    }

    /// `pixel_values` as a `[N, patch_dim]` f32 tensor.
    pub fn to_tensor(&self, device: &candle_core::Device) -> candle_core::Result<candle_core::Tensor> {
        candle_core::Tensor::from_slice(&self.pixel_values, (self.num_patches(), self.patch_dim), device)
    }
}

/// Hugging Face's `smart_resize`: `(height, width)` rounded to multiples of `factor`
/// and rescaled into `[min_pixels, max_pixels]`, keeping the aspect ratio.
/// Python's `round` rounds half to even, hence `round_ties_even`.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: usize,
    max_pixels: usize,
) -> Result<(usize, usize), String> {
    if height == 0 || width == 0 {
        return Err("image has a zero side".into());
    }
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    let ratio = h.max(w) / h.min(w);
    if ratio > 200.0 {
        return Err(format!("absolute aspect ratio must be smaller than 200, got {ratio}"));
    }
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as usize, w_bar as usize))
}

/// Fixed-point bits of PIL's 8-bit resampler (`PRECISION_BITS` in Resample.c).
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's bicubic kernel (a = -0.5).
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output sample: first input index, tap count, and fixed-point taps (`precompute_coeffs`
/// followed by `normalize_coeffs_8bpc`).
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    taps: Vec<i32>,
}

fn precompute_coeffs(in_size: usize, out_size: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut taps = vec![0i32; out_size * ksize];
    let mut k = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's `(int)` truncates toward zero; negatives clamp to 0 either way.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax - xmin;
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(n) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        for x in 0..n {
            let v = if ww != 0.0 { k[x] / ww } else { k[x] };
            let fixed = v * (1u32 << PRECISION_BITS) as f64;
            taps[xx * ksize + x] = if v < 0.0 { (-0.5 + fixed) as i32 } else { (0.5 + fixed) as i32 };
        }
        bounds.push((xmin, n));
    }
    Coeffs { ksize, bounds, taps }
}

/// Rounding offset of a fixed-point sum. PIL sums in 32 bits, as here: 255 times the
/// positive taps of a normalised bicubic kernel stays below 2^31 at these precision bits.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// 8-bit pixels as they lie in someone else's buffer (a decoded image, a camera frame in
/// shared memory): `height` rows of `stride` bytes, `bytes_per_pixel` bytes a pixel, red,
/// green and blue at `rgb_offsets` within a pixel. The processor reads them in place.
#[derive(Debug, Clone, Copy)]
pub struct PixelView<'a> {
    /// The bytes; at least `stride * (height - 1) + width * bytes_per_pixel`.
    pub data: &'a [u8],
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Bytes from one row to the next.
    pub stride: usize,
    /// Bytes a pixel (3 or 4).
    pub bytes_per_pixel: usize,
    /// Offsets of red, green and blue within a pixel.
    pub rgb_offsets: [usize; 3],
}

impl<'a> PixelView<'a> {
    /// Packed RGB8 (`width * height * 3` bytes).
    pub fn rgb8(data: &'a [u8], width: usize, height: usize) -> PixelView<'a> {
        PixelView { data, width, height, stride: width * 3, bytes_per_pixel: 3, rgb_offsets: [0, 1, 2] }
    }

    /// Checks that the buffer holds every pixel the view describes.
    pub fn check(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err(format!("image of {} x {} pixels", self.width, self.height));
        }
        if self.bytes_per_pixel < 3 || self.rgb_offsets.iter().any(|&o| o >= self.bytes_per_pixel) {
            return Err(format!(
                "{} bytes a pixel with channels at {:?}",
                self.bytes_per_pixel, self.rgb_offsets
            ));
        }
        let row = self.width * self.bytes_per_pixel;
        let need = self.stride.checked_mul(self.height - 1).and_then(|n| n.checked_add(row));
        if self.stride < row || need.is_none_or(|n| self.data.len() < n) {
            return Err(format!(
                "buffer has {} bytes, expected {} rows of stride {} for {} x {} at {} bytes a pixel",
                self.data.len(),
                self.height,
                self.stride,
                self.width,
                self.height,
                self.bytes_per_pixel
            ));
        }
        Ok(())
    }

    /// Row `y` as packed RGB8: the view's own bytes where its pixels are packed RGB, else
    /// a copy in `scratch`.
    fn rgb8_row<'s>(&'s self, y: usize, scratch: &'s mut Vec<u8>) -> &'s [u8] {
        let start = y * self.stride;
        if self.bytes_per_pixel == 3 && self.rgb_offsets == [0, 1, 2] {
            return &self.data[start..start + self.width * 3];
        }
        scratch.clear();
        let line = &self.data[start..start + self.width * self.bytes_per_pixel];
        for p in line.chunks_exact(self.bytes_per_pixel) {
            scratch.extend(self.rgb_offsets.iter().map(|&o| p[o]));
        }
        scratch
    }

    /// Packed RGB8 copy of the view.
    fn to_rgb8(self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.width * self.height * 3);
        let mut scratch = Vec::new();
        for y in 0..self.height {
            out.extend_from_slice(self.rgb8_row(y, &mut scratch));
        }
        out
    }
}

/// PIL's `Image.resize(..., BICUBIC)` on an 8-bit RGB buffer (`ImagingResampleInner`):
/// a horizontal pass over the needed rows, then a vertical pass, each rounding to u8.
pub fn resize_bicubic_rgb8(src: &[u8], width: usize, height: usize, out_w: usize, out_h: usize) -> Vec<u8> {
    resize_bicubic(&PixelView::rgb8(src, width, height), out_w, out_h)
}

/// [`resize_bicubic_rgb8`] reading the source in place through a [`PixelView`]; the output
/// is packed RGB8.
pub fn resize_bicubic(src: &PixelView, out_w: usize, out_h: usize) -> Vec<u8> {
    let (width, height) = (src.width, src.height);
    if out_w == width && out_h == height {
        return src.to_rgb8();
    }
    let horiz = precompute_coeffs(width, out_w);
    let vert = precompute_coeffs(height, out_h);
    let need_h = out_w != width;
    let need_v = out_h != height;

    // Horizontal pass, only over the rows the vertical pass reads.
    let (tmp, row0) = if need_h {
        let first = vert.bounds[0].0;
        let last = vert.bounds[out_h - 1].0 + vert.bounds[out_h - 1].1;
        let rows = if need_v { first..last } else { 0..height };
        let mut out = vec![0u8; rows.len() * out_w * 3];
        let mut packed = Vec::new();
        for (line_out, y) in out.chunks_exact_mut(out_w * 3).zip(rows.clone()) {
            resample_row(src.rgb8_row(y, &mut packed), &horiz, line_out);
        }
        (out, rows.start)
    } else {
        (src.to_rgb8(), 0)
    };
    if !need_v {
        return tmp;
    }
    // Vertical pass: a whole output row at a time, tap by tap over contiguous input rows.
    let line = out_w * 3;
    let mut out = vec![0u8; line * out_h];
    let mut acc = vec![0i32; line];
    for (yy, line_out) in out.chunks_exact_mut(line).enumerate() {
        let (ymin, n) = vert.bounds[yy];
        acc.fill(HALF);
        for (j, &ky) in vert.taps[yy * vert.ksize..][..n].iter().enumerate() {
            let row = &tmp[(ymin - row0 + j) * line..][..line];
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v as i32 * ky;
            }
        }
        for (o, &a) in line_out.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    out
}

/// One row of the horizontal pass: packed RGB8 `line` resampled by `coeffs` into `out`
/// (`3 * out_w` bytes).
fn resample_row(line: &[u8], coeffs: &Coeffs, out: &mut [u8]) {
    for (xx, o) in out.chunks_exact_mut(3).enumerate() {
        let (xmin, n) = coeffs.bounds[xx];
        let taps = &coeffs.taps[xx * coeffs.ksize..][..n];
        let (mut r, mut g, mut b) = (HALF, HALF, HALF);
        for (p, &k) in line[xmin * 3..][..n * 3].chunks_exact(3).zip(taps) {
            r += p[0] as i32 * k;
            g += p[1] as i32 * k;
            b += p[2] as i32 * k;
        }
        o[0] = clip8(r);
        o[1] = clip8(g);
        o[2] = clip8(b);
    }
}

/// Runs the processor on an already decoded RGB8 image (`width * height * 3` bytes).
pub fn preprocess_rgb8(
    rgb: &[u8],
    width: usize,
    height: usize,
    cfg: &ImageProcessorConfig,
) -> Result<Preprocessed, String> {
    if rgb.len() != width * height * 3 {
        return Err(format!("buffer has {} bytes, expected {width} x {height} x 3", rgb.len()));
    }
    preprocess_pixels(&PixelView::rgb8(rgb, width, height), cfg)
}

/// Runs the processor on pixels read in place ([`PixelView`]: any stride, RGB, BGR or RGBA
/// order); bit-exact with [`preprocess_rgb8`] on the same image.
pub fn preprocess_pixels(src: &PixelView, cfg: &ImageProcessorConfig) -> Result<Preprocessed, String> {
    let grid = output_grid(src.width, src.height, cfg)?;
    let dim = cfg.patch_dim();
    let mut values = vec![0f32; grid[1] * grid[2] * dim];
    preprocess_pixels_into(src, cfg, &mut values)?;
    Ok(Preprocessed { pixel_values: values, patch_dim: dim, grid_thw: grid })
}

/// The grid `(1, h, w)` in patches that an image of `width x height` pixels is resized to;
/// its patches are `h * w` rows of `cfg.patch_dim()` values.
pub fn output_grid(width: usize, height: usize, cfg: &ImageProcessorConfig) -> Result<[usize; 3], String> {
    cfg.validate()?;
    let (rh, rw) = smart_resize(height, width, cfg.factor(), cfg.min_pixels, cfg.max_pixels)?;
    Ok([1, rh / cfg.patch_size, rw / cfg.patch_size])
}

/// Where the pixels of an image land among the vision tower's output tokens: the
/// processor's resize ([`smart_resize`]) followed by patches of `patch_size` merged
/// `merge_size` x `merge_size` into one token. Tokens are numbered row-major over the
/// merged grid, which is the order of the merger's output rows (the patch order of
/// [`preprocess_pixels_into`] keeps each merged block together, block after block).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenGrid {
    /// Input image width, px.
    pub width: usize,
    /// Input image height, px.
    pub height: usize,
    /// Width after the resize, px.
    pub resized_width: usize,
    /// Height after the resize, px.
    pub resized_height: usize,
    /// Spatial patch side, px of the resized image.
    pub patch_size: usize,
    /// Patches merged per side into one token.
    pub merge_size: usize,
}

impl TokenGrid {
    /// The grid of an image of `width x height` pixels under `cfg`.
    pub fn new(width: usize, height: usize, cfg: &ImageProcessorConfig) -> Result<Self, String> {
        let [_, gh, gw] = output_grid(width, height, cfg)?;
        Ok(TokenGrid {
            width,
            height,
            resized_width: gw * cfg.patch_size,
            resized_height: gh * cfg.patch_size,
            patch_size: cfg.patch_size,
            merge_size: cfg.merge_size,
        })
    }

    /// The patch grid `(t, h, w)`, as `image_grid_thw`.
    pub fn grid_thw(&self) -> [usize; 3] {
        [1, self.resized_height / self.patch_size, self.resized_width / self.patch_size]
    }

    /// Token rows.
    pub fn rows(&self) -> usize {
        self.resized_height / self.cell()
    }

    /// Token columns.
    pub fn cols(&self) -> usize {
        self.resized_width / self.cell()
    }

    /// Tokens of the image.
    pub fn len(&self) -> usize {
        self.rows() * self.cols()
    }

    /// Whether the grid has no token (never, for a grid [`TokenGrid::new`] made).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Side of one token in resized pixels.
    fn cell(&self) -> usize {
        self.patch_size * self.merge_size
    }

    /// The token whose cell holds the centre of input pixel `(x, y)`: the resize scales
    /// the whole image, so the centre `x + 0.5` lands at `(x + 0.5) * resized / input`.
    pub fn token_of(&self, x: usize, y: usize) -> usize {
        let along = |p: usize, input: usize, resized: usize, cells: usize| {
            (((2 * p + 1) * resized) / (2 * input) / self.cell()).min(cells - 1)
        };
        along(y, self.height, self.resized_height, self.rows()) * self.cols()
            + along(x, self.width, self.resized_width, self.cols())
    }

    /// [`TokenGrid::token_of`] of every input pixel, row-major.
    pub fn pixel_tokens(&self) -> Vec<u32> {
        let mut out = Vec::with_capacity(self.width * self.height);
        for y in 0..self.height {
            for x in 0..self.width {
                out.push(self.token_of(x, y) as u32);
            }
        }
        out
    }
}

/// [`preprocess_pixels`] writing the patches into `out` (exactly `h * w * patch_dim` values of
/// [`output_grid`]), e.g. a loaned shared-memory sample; returns the grid.
pub fn preprocess_pixels_into(
    src: &PixelView,
    cfg: &ImageProcessorConfig,
    out: &mut [f32],
) -> Result<[usize; 3], String> {
    cfg.validate()?;
    src.check()?;
    let pixels = src.width as u64 * src.height as u64;
    if pixels > cfg.max_input_pixels {
        return Err(format!(
            "{} x {} = {pixels} pixels is over the input limit of {}",
            src.width, src.height, cfg.max_input_pixels
        ));
    }
    let grid = output_grid(src.width, src.height, cfg)?;
    let (p, m, t) = (cfg.patch_size, cfg.merge_size, cfg.temporal_patch_size);
    let (gh, gw) = (grid[1], grid[2]);
    let (rh, rw) = (gh * p, gw * p);
    let dim = cfg.patch_dim();
    if out.len() != gh * gw * dim {
        return Err(format!(
            "output holds {} values, the {gh} x {gw} patches need {}",
            out.len(),
            gh * gw * dim
        ));
    }
    let resized = resize_bicubic(src, rw, rh);
    // numpy: `astype(float64) * (1/255)` then float32, then `(x - mean) / std` in float32.
    let mut lut = [[0f32; 256]; 3];
    for (c, row) in lut.iter_mut().enumerate() {
        for (v, o) in row.iter_mut().enumerate() {
            let x = (v as f64 * (1.0 / 255.0)) as f32;
            *o = (x - cfg.image_mean[c]) / cfg.image_std[c];
        }
    }
    // Row order (gh/m, gw/m, m, m); within a row (C, T, p, p): the processor's
    // transpose(0, 3, 6, 4, 7, 2, 1, 5, 8) with grid_t = 1.
    let mut row = 0;
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for mh in 0..m {
                for mw in 0..m {
                    let y0 = (bh * m + mh) * p;
                    let x0 = (bw * m + mw) * p;
                    let base = row * dim;
                    for c in 0..3 {
                        for ti in 0..t {
                            for py in 0..p {
                                for px in 0..p {
                                    let v = resized[((y0 + py) * rw + x0 + px) * 3 + c];
                                    out[base + ((c * t + ti) * p + py) * p + px] = lut[c][v as usize];
                                }
                            }
                        }
                    }
                    row += 1;
                }
            }
        }
    }
    Ok(grid)
}

/// Decodes a PNG or JPEG file and runs the processor. Only a regular file of at most
/// `cfg.max_input_bytes` is read, and the header's declared size is checked against
/// `cfg.max_input_pixels` before any pixel is decoded.
#[tracing::instrument(level = "debug", skip(cfg), fields(path = %path.display()))]
pub fn preprocess_file(path: &Path, cfg: &ImageProcessorConfig) -> Result<Preprocessed, Error> {
    let bytes = crate::file::read_regular(path, cfg.max_input_bytes).map_err(|e| Error::io(path, e))?;
    preprocess_bytes(&bytes, path, cfg)
}

/// As [`preprocess_file`], on the file's bytes (`path` names it in errors).
pub fn preprocess_bytes(
    bytes: &[u8],
    path: &Path,
    cfg: &ImageProcessorConfig,
) -> Result<Preprocessed, Error> {
    let img = decode_rgb8(bytes, path, cfg.max_input_pixels)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    preprocess_rgb8(img.as_raw(), w, h, cfg)
        .map_err(|reason| Error::Image { path: path.to_path_buf(), reason })
}

/// Decodes PNG/JPEG bytes to RGB8 (alpha dropped), refusing zero-sized images and
/// headers that declare more than `max_pixels`.
pub fn decode_rgb8(bytes: &[u8], path: &Path, max_pixels: u64) -> Result<image::RgbImage, Error> {
    let unreadable = |reason: String| Error::Unreadable { path: path.to_path_buf(), reason };
    let format = image::guess_format(bytes).map_err(|e| unreadable(e.to_string()))?;
    if !matches!(format, image::ImageFormat::Png | image::ImageFormat::Jpeg) {
        return Err(unreadable(format!("{format:?} is not PNG or JPEG")));
    }
    // The png crate refuses a zero side as a generic format error; read IHDR first so
    // the error says what is wrong.
    if format == image::ImageFormat::Png && bytes.len() >= 24 && &bytes[12..16] == b"IHDR" {
        let w = u32::from_be_bytes([bytes[16], bytes[17], bytes[18], bytes[19]]);
        let h = u32::from_be_bytes([bytes[20], bytes[21], bytes[22], bytes[23]]);
        if w == 0 || h == 0 {
            return Err(Error::ZeroSized { path: path.to_path_buf() });
        }
    }
    let cursor = std::io::Cursor::new(bytes);
    let decoder: Box<dyn ImageDecoderDyn> = match format {
        image::ImageFormat::Png => {
            Box::new(image::codecs::png::PngDecoder::new(cursor).map_err(|e| unreadable(e.to_string()))?)
        }
        _ => Box::new(image::codecs::jpeg::JpegDecoder::new(cursor).map_err(|e| unreadable(e.to_string()))?),
    };
    let (w, h) = decoder.dims();
    if w == 0 || h == 0 {
        return Err(Error::ZeroSized { path: path.to_path_buf() });
    }
    let declared = w as u64 * h as u64;
    if declared > max_pixels {
        return Err(Error::OverPixelLimit {
            path: path.to_path_buf(),
            width: w,
            height: h,
            limit: max_pixels,
        });
    }
    let img = decoder.into_image().map_err(unreadable)?;
    Ok(img.to_rgb8())
}

/// Object-safe view of the two concrete decoders (the `image` trait consumes `self: Box`).
trait ImageDecoderDyn {
    fn dims(&self) -> (u32, u32);
    fn into_image(self: Box<Self>) -> Result<image::DynamicImage, String>;
}

impl<T: image::ImageDecoder> ImageDecoderDyn for T {
    fn dims(&self) -> (u32, u32) {
        self.dimensions()
    }
    fn into_image(self: Box<Self>) -> Result<image::DynamicImage, String> {
        image::DynamicImage::from_decoder(*self).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pixel_lands_on_the_token_the_resize_and_merge_put_it_in_and_a_budget_change_moves_it() {
        let budget = |max_pixels| ImageProcessorConfig {
            min_pixels: 16384,
            max_pixels,
            ..ImageProcessorConfig::default()
        };
        // The shipped budget: 640x320 -> 352x160, patches 22x10, tokens 11x5.
        let g = TokenGrid::new(640, 320, &budget(65536)).unwrap();
        assert_eq!((g.resized_width, g.resized_height, g.cols(), g.rows(), g.len()), (352, 160, 11, 5, 55));
        assert_eq!(g.grid_thw(), [1, 10, 22]);
        // (320.5 * 352 / 640, 100.5 * 160 / 320) = (176.3, 50.3): token column 5, row 1.
        assert_eq!(g.token_of(320, 100), 11 + 5);
        assert_eq!((g.token_of(0, 0), g.token_of(639, 319)), (0, 54));
        // Four times the pixels: no resize, 32 px cells, tokens 20x10; (320, 100) is column 10, row 3.
        let big = TokenGrid::new(640, 320, &budget(262_144)).unwrap();
        assert_eq!((big.cols(), big.rows()), (20, 10));
        assert_eq!(big.token_of(320, 100), 3 * 20 + 10);
        // The map covers every pixel with a token of the grid, each token at least once.
        let map = g.pixel_tokens();
        assert_eq!(map.len(), 640 * 320);
        let mut seen = vec![0u32; g.len()];
        for &t in &map {
            seen[t as usize] += 1;
        }
        assert!(seen.iter().all(|&n| n > 0), "{seen:?}");
        assert_eq!(map[100 * 640 + 320], 16);
    }

    #[test]
    fn pixels_read_in_place_in_any_order_and_stride_give_the_packed_rgb_result() {
        let (w, h) = (37usize, 23usize);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
        let cfg =
            ImageProcessorConfig { min_pixels: 1024, max_pixels: 4096, ..ImageProcessorConfig::default() };
        let want = preprocess_rgb8(&rgb, w, h, &cfg).unwrap();
        // BGRA rows padded to a stride of 200 bytes.
        let stride = 200;
        let mut bgra = vec![9u8; stride * h];
        for y in 0..h {
            for x in 0..w {
                let p = &rgb[(y * w + x) * 3..][..3];
                bgra[y * stride + x * 4..][..4].copy_from_slice(&[p[2], p[1], p[0], 255]);
            }
        }
        let view = PixelView {
            data: &bgra,
            width: w,
            height: h,
            stride,
            bytes_per_pixel: 4,
            rgb_offsets: [2, 1, 0],
        };
        let got = preprocess_pixels(&view, &cfg).unwrap();
        assert_eq!(got.grid_thw, want.grid_thw);
        assert_eq!(got.pixel_values, want.pixel_values);
        // The resize alone, down and up each way: the view's rows are copied to packed RGB,
        // packed rows are read in place, and both must sum the same.
        for (ow, oh) in [(16, 9), (80, 50), (37, 11), (12, 23)] {
            assert_eq!(resize_bicubic(&view, ow, oh), resize_bicubic_rgb8(&rgb, w, h, ow, oh), "{ow} x {oh}");
        }
        // A buffer one byte short of the last row is refused, naming the layout.
        let short = PixelView { data: &bgra[..stride * (h - 1) + w * 4 - 1], ..view };
        assert!(preprocess_pixels(&short, &cfg).unwrap_err().contains("stride 200"));
    }

    #[test]
    fn smart_resize_matches_hugging_face_cases() {
        // Values computed with transformers' smart_resize(factor=32).
        assert_eq!(smart_resize(480, 640, 32, 65536, 16777216).unwrap(), (480, 640));
        assert_eq!(smart_resize(100, 100, 32, 65536, 16777216).unwrap(), (256, 256));
        // 48 / 32 = 1.5 rounds to even (2), 80 / 32 = 2.5 rounds to even (2).
        assert_eq!(smart_resize(48, 80, 32, 1024, 16777216).unwrap(), (64, 64));
        assert_eq!(smart_resize(1000, 1000, 32, 1024, 65536).unwrap(), (256, 256));
        assert!(smart_resize(10, 2100, 32, 1024, 65536).is_err());
    }

    #[test]
    fn resize_to_same_size_is_identity_and_constant_stays_constant() {
        let src: Vec<u8> = (0..5 * 7 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_bicubic_rgb8(&src, 5, 7, 5, 7), src);
        let flat = vec![77u8; 9 * 4 * 3];
        let out = resize_bicubic_rgb8(&flat, 9, 4, 32, 13);
        assert!(out.iter().all(|&v| v == 77));
    }

    #[test]
    fn patch_layout_follows_the_processor_transpose() {
        // A 64x64 image whose pixel encodes its coordinates: row r of the output must
        // hold patch (bh*2+mh, bw*2+mw), channel-major, both temporal copies equal.
        let (w, h) = (64usize, 64usize);
        let mut rgb = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                rgb[(y * w + x) * 3] = y as u8;
                rgb[(y * w + x) * 3 + 1] = x as u8;
                rgb[(y * w + x) * 3 + 2] = 200;
            }
        }
        let cfg = ImageProcessorConfig { min_pixels: 1024, ..Default::default() };
        let out = preprocess_rgb8(&rgb, w, h, &cfg).unwrap();
        assert_eq!(out.grid_thw, [1, 4, 4]);
        let unnorm = |v: f32| ((v * 0.5 + 0.5) * 255.0).round() as usize;
        // Row 3 = block (0,0), (mh, mw) = (1, 1): pixel rows 16.., cols 16..
        let r = &out.pixel_values[3 * 1536..4 * 1536];
        assert_eq!(unnorm(r[0]), 16); // c=0 (y), t=0, py=0, px=0
        assert_eq!(unnorm(r[256 * 2 + 5]), 16 + 5); // c=1 (x), t=0, py=0, px=5
        assert_eq!(unnorm(r[256 + 17]), 17); // c=0, t=1, py=1, px=1
        assert_eq!(unnorm(r[5 * 256]), 200); // c=2, t=1
                                             // Row 4 = block (0, 1), (0, 0): cols 32..
        let r = &out.pixel_values[4 * 1536..5 * 1536];
        assert_eq!(unnorm(r[2 * 256]), 32);
    }

    #[test]
    fn rejects_garbage_zero_and_oversized_headers() {
        let p = Path::new("x.png");
        let cfg = ImageProcessorConfig::default();
        assert!(matches!(preprocess_bytes(b"not an image", p, &cfg), Err(Error::Unreadable { .. })));
        // A valid PNG of 2000 x 2000 against a 1-megapixel limit: refused from the header.
        let mut png = Vec::new();
        image::RgbImage::new(2000, 2000)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let small = ImageProcessorConfig { max_input_pixels: 1_000_000, ..Default::default() };
        let err = preprocess_bytes(&png, p, &small).unwrap_err();
        assert!(matches!(err, Error::OverPixelLimit { width: 2000, .. }), "{err}");
        assert!(err.to_string().contains("x.png"));
        // Truncated PNG: unreadable, named.
        let err = preprocess_bytes(&png[..png.len() / 2], p, &cfg).unwrap_err();
        assert!(err.to_string().contains("x.png"), "{err}");
    }
}
