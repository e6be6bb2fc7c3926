//! Safetensors files of the command-line contract: `pixel_values` + `image_grid_thw`
//! (preprocess), `embeds` + `deepstack_i` (encode), `logits` (forward).

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use crate::preprocess::Preprocessed;
use crate::vision::VisionOutput;
use crate::Error;

/// Writes named tensors (f32 or i64) to a safetensors file.
pub fn save(path: &Path, tensors: &[(&str, Tensor)]) -> Result<(), Error> {
    let map: HashMap<String, Tensor> = tensors.iter().map(|(n, t)| (n.to_string(), t.clone())).collect();
    candle_core::safetensors::save(&map, path).map_err(|e| Error::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("cannot write safetensors: {e}"),
    })
}

/// Writes a preprocessed image: `pixel_values` (f32 `[N, patch_dim]`) and
/// `image_grid_thw` (i64 `[1, 3]`).
pub fn save_pixels(path: &Path, p: &Preprocessed) -> Result<(), Error> {
    let dev = Device::Cpu;
    let grid: Vec<i64> = p.grid_thw.iter().map(|&g| g as i64).collect();
    save(
        path,
        &[("pixel_values", p.to_tensor(&dev)?), ("image_grid_thw", Tensor::from_vec(grid, (1, 3), &dev)?)],
    )
}

/// Reads a file written by [`save_pixels`] (or by Hugging Face's processor with the same
/// names): `pixel_values` as f32 on `device` and the grids.
pub fn load_pixels(path: &Path, device: &Device) -> Result<(Tensor, Vec<[usize; 3]>), Error> {
    let bad = |reason: String| Error::Checkpoint { path: path.to_path_buf(), reason };
    if !path.is_file() {
        return Err(bad("file is missing".into()));
    }
    let m = candle_core::safetensors::load(path, device).map_err(|e| bad(e.to_string()))?;
    let pv = m
        .get("pixel_values")
        .ok_or_else(|| bad("tensor `pixel_values` is missing".into()))?
        .to_dtype(DType::F32)?;
    let g = m.get("image_grid_thw").ok_or_else(|| bad("tensor `image_grid_thw` is missing".into()))?;
    let (rows, cols) =
        g.dims2().map_err(|_| bad(format!("`image_grid_thw` is {:?}, expected [n, 3]", g.dims())))?;
    if cols != 3 || rows == 0 {
        return Err(bad(format!("`image_grid_thw` is {:?}, expected [n, 3]", g.dims())));
    }
    let g: Vec<Vec<i64>> = g.to_dtype(DType::I64)?.to_vec2()?;
    let mut grids = Vec::new();
    for r in g {
        if r.iter().any(|&v| v <= 0) {
            return Err(bad(format!("`image_grid_thw` row {r:?} is not positive")));
        }
        grids.push([r[0] as usize, r[1] as usize, r[2] as usize]);
    }
    Ok((pv, grids))
}

/// Writes an encoder output: its maps under [`crate::FEATURE_MAP_NAMES`] (f32 `[N, out_hidden]`).
pub fn save_features(path: &Path, out: &VisionOutput) -> Result<(), Error> {
    // A tower with more DeepStack levels than Qwen3-VL's three names the extra ones alike.
    let names: Vec<String> = (0..=out.deepstack.len())
        .map(|i| {
            crate::FEATURE_MAP_NAMES.get(i).map_or_else(|| format!("deepstack_{}", i - 1), |n| n.to_string())
        })
        .collect();
    let mut list = Vec::with_capacity(names.len());
    for (n, t) in names.iter().zip(out.feature_maps()) {
        list.push((n.as_str(), t.to_dtype(DType::F32)?));
    }
    save(path, &list)
}
