//! The ONNX vision encoder: runs an exported Qwen3-VL vision tower with onnxruntime and
//! returns the same [`VisionOutput`] as the candle encoder.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use dualpath_qwen3vl::VisionOutput;
use ort::environment::Environment;
use ort::session::Session;
use ort::value::TensorElementType;

use crate::config::OnnxEncoderConfig;
use crate::error::{OnnxEncoderError, Result};

/// Width of one flattened patch row: channels 3 x temporal patch 2 x 16 x 16.
pub const PATCH_DIM: usize = 3 * 2 * 16 * 16;
/// Patches per visual token (spatial merge 2 x 2).
pub const MERGE_UNIT: usize = 4;
/// Input names of the contract.
pub const INPUTS: [&str; 2] = ["pixel_values", "image_grid_thw"];
/// Output names of the contract, in feature-map order (Qwen3-VL's feature-map names).
pub const OUTPUTS: [&str; 4] = dualpath_qwen3vl::FEATURE_MAP_NAMES;

/// An onnxruntime session over a vision tower that honours the contract.
#[derive(Debug)]
pub struct OnnxEncoder {
    session: Session,
    _env: Environment,
    model_path: PathBuf,
    out_hidden: Option<usize>,
    device: Device,
}

fn rt_err(path: &Path) -> impl Fn(ort::Error) -> OnnxEncoderError + '_ {
    move |e| OnnxEncoderError::Runtime { path: path.to_path_buf(), reason: e.to_string() }
}

impl OnnxEncoder {
    /// Loads the runtime library (once per process: onnxruntime keeps the first one loaded)
    /// and the model, and checks the model's inputs and outputs against the contract.
    /// Outputs are returned on `device`.
    pub fn load(config: &OnnxEncoderConfig, device: &Device) -> Result<Self> {
        let dylib = config.resolve_dylib()?;
        let model_path = config.model_path.clone();
        if !model_path.is_file() {
            return Err(OnnxEncoderError::ModelNotFound(model_path));
        }
        let env = environment(&dylib)?;
        let mut builder = Session::builder(&env).map_err(rt_err(&model_path))?;
        if let Some(n) = config.intra_threads {
            builder = builder.with_intra_threads(n).map_err(|e| rt_err(&model_path)(e.into()))?;
        }
        let session = builder.commit_from_file(&model_path).map_err(rt_err(&model_path))?;
        let out_hidden = check_contract(&session, &model_path)?;
        tracing::info!(model = %model_path.display(), dylib = %dylib.display(), ?out_hidden, "loaded ONNX encoder");
        Ok(Self { session, _env: env, model_path, out_hidden, device: device.clone() })
    }

    /// The model's `out_hidden_size` when the graph declares it statically (or since
    /// [`expect_out_hidden_size`](Self::expect_out_hidden_size)).
    pub fn out_hidden_size(&self) -> Option<usize> {
        self.out_hidden
    }

    /// Holds every output of [`encode`](Self::encode) to `width`, as if the graph declared it:
    /// the caller knows the width its consumers read, which a graph with a dynamic width
    /// does not say. A graph that declares another width is refused.
    pub fn expect_out_hidden_size(&mut self, width: usize) -> Result<()> {
        match self.out_hidden {
            Some(declared) if declared != width => Err(OnnxEncoderError::Contract {
                path: self.model_path.clone(),
                reason: format!("its outputs are declared {declared} wide, {width} expected"),
            }),
            _ => {
                self.out_hidden = Some(width);
                Ok(())
            }
        }
    }

    /// The `.onnx` file.
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    /// Encodes one image: `pixel_values` `[t*h*w, 1536]` in the processor's merge-block
    /// order and its patch grid `[t, h, w]`. Returns `[N, out_hidden]` maps, N = t*h*w / 4.
    pub fn encode(&mut self, pixel_values: &Tensor, grid: [usize; 3]) -> Result<VisionOutput> {
        let (patches, width) = pixel_values.dims2().map_err(|_| {
            OnnxEncoderError::BadInput(format!(
                "pixel_values has shape {:?}, expected [num_patches, {PATCH_DIM}]",
                pixel_values.dims()
            ))
        })?;
        if width != PATCH_DIM {
            return Err(OnnxEncoderError::BadInput(format!(
                "pixel_values rows are {width} wide, expected {PATCH_DIM} (3 x 2 x 16 x 16)"
            )));
        }
        let [t, h, w] = grid;
        if t == 0 || h == 0 || w == 0 || h % 2 != 0 || w % 2 != 0 {
            return Err(OnnxEncoderError::BadInput(format!(
                "grid {grid:?} must be positive with even h and w (spatial merge 2)"
            )));
        }
        if t * h * w != patches {
            return Err(OnnxEncoderError::BadInput(format!(
                "grid {grid:?} implies {} patches, pixel_values has {patches}",
                t * h * w
            )));
        }
        let start = Instant::now();
        let pixels: Vec<f32> = pixel_values.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let pv = ort::value::Tensor::from_array(([patches, PATCH_DIM], pixels))
            .map_err(rt_err(&self.model_path))?;
        let thw = ort::value::Tensor::from_array(([1usize, 3], vec![t as i64, h as i64, w as i64]))
            .map_err(rt_err(&self.model_path))?;
        let outputs = self
            .session
            .run(ort::inputs!["pixel_values" => pv, "image_grid_thw" => thw])
            .map_err(rt_err(&self.model_path))?;
        let tokens = patches / MERGE_UNIT;
        let mut maps = Vec::with_capacity(OUTPUTS.len());
        for name in OUTPUTS {
            let value = outputs.get(name).ok_or_else(|| OnnxEncoderError::Contract {
                path: self.model_path.clone(),
                reason: format!("no output `{name}` after running"),
            })?;
            let (shape, data) = value.try_extract_tensor::<f32>().map_err(rt_err(&self.model_path))?;
            let dims: Vec<i64> = shape.iter().copied().collect();
            let ok = dims.len() == 2
                && dims[0] == tokens as i64
                && dims[1] > 0
                && self.out_hidden.is_none_or(|d| dims[1] == d as i64)
                && maps.first().is_none_or(|m: &Tensor| m.dims()[1] as i64 == dims[1]);
            if !ok {
                return Err(OnnxEncoderError::Contract {
                    path: self.model_path.clone(),
                    reason: format!("output `{name}` has shape {dims:?}, expected [{tokens}, out_hidden] (one width for all four)"),
                });
            }
            maps.push(Tensor::from_slice(data, (tokens, dims[1] as usize), &self.device)?);
        }
        drop(outputs);
        let deepstack = maps.split_off(1);
        tracing::debug!(patches, elapsed_ms = start.elapsed().as_secs_f64() * 1e3, "onnx encode");
        Ok(VisionOutput { embeds: maps.remove(0), deepstack })
    }
}

/// The process's onnxruntime environment (onnxruntime allows one per process, and `ort`
/// loads the library once): created on first use from `dylib`, shared afterwards.
fn environment(dylib: &Path) -> Result<Environment> {
    static RUNTIME: Mutex<Option<(PathBuf, Environment)>> = Mutex::new(None);
    let mut runtime = RUNTIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((loaded, env)) = runtime.as_ref() {
        if loaded != dylib {
            tracing::warn!(
                requested = %dylib.display(),
                loaded = %loaded.display(),
                "onnxruntime is already loaded in this process; using the library loaded first"
            );
        }
        return Ok(env.clone());
    }
    let load_err = |reason: String| OnnxEncoderError::RuntimeLoad { path: dylib.to_path_buf(), reason };
    let env = ort::init_from(dylib)
        .map_err(|e| load_err(e.to_string()))?
        .with_name("dualpath-encoder-onnx")
        .build()
        .map_err(|e| load_err(e.to_string()))?;
    *runtime = Some((dylib.to_path_buf(), env.clone()));
    Ok(env)
}

/// Checks names and element types; returns the static output width when declared.
fn check_contract(session: &Session, path: &Path) -> Result<Option<usize>> {
    let bad = |reason: String| OnnxEncoderError::Contract { path: path.to_path_buf(), reason };
    let want_in = [(INPUTS[0], TensorElementType::Float32), (INPUTS[1], TensorElementType::Int64)];
    for (name, ty) in want_in {
        let outlet = session
            .inputs()
            .iter()
            .find(|o| o.name() == name)
            .ok_or_else(|| bad(format!("no input `{name}` (inputs: {:?})", names(session.inputs()))))?;
        if outlet.dtype().tensor_type() != Some(ty) {
            return Err(bad(format!("input `{name}` is {:?}, expected a {ty:?} tensor", outlet.dtype())));
        }
    }
    if session.inputs().len() != INPUTS.len() {
        return Err(bad(format!("inputs are {:?}, expected exactly {INPUTS:?}", names(session.inputs()))));
    }
    let pv_shape =
        session.inputs().iter().find(|o| o.name() == INPUTS[0]).and_then(|o| o.dtype().tensor_shape());
    if let Some(s) = pv_shape {
        if s.len() != 2 || (s[1] >= 0 && s[1] != PATCH_DIM as i64) {
            return Err(bad(format!(
                "input `pixel_values` is declared {:?}, expected [num_patches, {PATCH_DIM}]",
                &s[..]
            )));
        }
    }
    let mut width = None;
    for name in OUTPUTS {
        let outlet =
            session.outputs().iter().find(|o| o.name() == name).ok_or_else(|| {
                bad(format!("no output `{name}` (outputs: {:?})", names(session.outputs())))
            })?;
        if outlet.dtype().tensor_type() != Some(TensorElementType::Float32) {
            return Err(bad(format!("output `{name}` is {:?}, expected a Float32 tensor", outlet.dtype())));
        }
        if let Some(s) = outlet.dtype().tensor_shape() {
            if s.len() != 2 {
                return Err(bad(format!("output `{name}` is declared with rank {}, expected 2", s.len())));
            }
            if s[1] >= 0 {
                let d = s[1] as usize;
                if *width.get_or_insert(d) != d {
                    return Err(bad(format!("output `{name}` is {d} wide, others {}", width.unwrap_or(d))));
                }
            }
        }
    }
    Ok(width)
}

fn names(outlets: &[ort::value::Outlet]) -> Vec<String> {
    outlets.iter().map(|o| o.name().to_string()).collect()
}
