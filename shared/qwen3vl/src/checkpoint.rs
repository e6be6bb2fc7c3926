//! Hugging Face Qwen3-VL checkpoint folders: loading as is, and writing random ones.
//!
//! A folder holds `config.json`, `model.safetensors` or `model.safetensors.index.json`
//! with its shards, and optionally `tokenizer.json`. Tensor names are transformers'
//! (`model.visual.*`, `model.language_model.*`, `lm_head.weight` unless tied). Every
//! missing file or tensor, and every tensor of the wrong shape, is an error naming it.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};

use crate::config::{Preset, Qwen3VLConfig};
use crate::tokenizer::{project_tokenizer_json, Tokenizer, SPECIAL_TOKENS};
use crate::Error;

/// A checkpoint's tensors by name, with shape-checked lookups.
pub struct Weights {
    source: Source,
    origin: PathBuf,
    dtype: DType,
}

/// Where the tensors are.
enum Source {
    /// Built in memory.
    Loaded(HashMap<String, Tensor>),
    /// The checkpoint's safetensors files, memory-mapped: a lookup reads only its tensor, so
    /// a stage holds the part of the checkpoint it uses (the encoder the vision tower, a
    /// decoder the text model), never the whole file twice while loading.
    Mapped(candle_core::safetensors::MmapedSafetensors, Device),
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kind = match &self.source {
            Source::Loaded(t) => format!("{} tensors in memory", t.len()),
            Source::Mapped(..) => "memory-mapped safetensors".to_string(),
        };
        f.debug_struct("Weights").field("origin", &self.origin).field("source", &kind).finish()
    }
}

impl Weights {
    /// Wraps tensors; lookups convert them to `dtype`. `origin` names them in errors.
    pub fn new(tensors: HashMap<String, Tensor>, origin: PathBuf, dtype: DType) -> Self {
        Self { source: Source::Loaded(tensors), origin, dtype }
    }

    /// The tensor `name`, checked to have `shape`, in the compute dtype.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor, Error> {
        let missing =
            || Error::Checkpoint { path: self.origin.clone(), reason: format!("tensor `{name}` is missing") };
        let dims: Vec<usize> = match &self.source {
            Source::Loaded(t) => t.get(name).ok_or_else(missing)?.dims().to_vec(),
            Source::Mapped(files, _) => files.get(name).map_err(|_| missing())?.shape().to_vec(),
        };
        if dims != shape {
            return Err(Error::Checkpoint {
                path: self.origin.clone(),
                reason: format!("tensor `{name}` has shape {dims:?}, config implies {shape:?}"),
            });
        }
        let t = match &self.source {
            Source::Loaded(t) => t[name].clone(),
            Source::Mapped(files, device) => files.load(name, device).map_err(|e| Error::Checkpoint {
                path: self.origin.clone(),
                reason: format!("cannot read tensor `{name}`: {e}"),
            })?,
        };
        Ok(t.to_dtype(self.dtype)?)
    }

    /// Whether the checkpoint has `name`.
    pub fn contains(&self, name: &str) -> bool {
        match &self.source {
            Source::Loaded(t) => t.contains_key(name),
            Source::Mapped(files, _) => files.get(name).is_ok(),
        }
    }

    /// Compute dtype of lookups.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
}

/// A loaded checkpoint folder.
#[derive(Debug)]
pub struct Checkpoint {
    /// The folder.
    pub dir: PathBuf,
    /// Its `config.json`.
    pub config: Qwen3VLConfig,
    /// All its tensors.
    pub weights: Weights,
}

impl Checkpoint {
    /// Loads `dir` as is (tensors placed on `device`, looked up as `dtype`).
    #[tracing::instrument(level = "info", skip(device), fields(dir = %dir.display()))]
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Self, Error> {
        let cfg_path = dir.join("config.json");
        if !cfg_path.is_file() {
            return Err(Error::Checkpoint {
                path: dir.to_path_buf(),
                reason: "config.json is missing".into(),
            });
        }
        let config = Qwen3VLConfig::from_file(&cfg_path)?;
        let files = weight_files(dir)?;
        for file in &files {
            std::fs::File::open(file).map_err(|e| Error::io(file, e))?;
        }
        // SAFETY: the files are mapped read-only for as long as the checkpoint lives (a
        // stage drops it once its model is built); dualpath never writes a checkpoint it
        // has open, and one changed underneath by another program is outside what a loaded
        // model can survive anyway.
        let mapped = unsafe { candle_core::safetensors::MmapedSafetensors::multi(&files) }.map_err(|e| {
            Error::Checkpoint { path: dir.to_path_buf(), reason: format!("cannot read safetensors: {e}") }
        })?;
        let weights =
            Weights { source: Source::Mapped(mapped, device.clone()), origin: dir.to_path_buf(), dtype };
        Ok(Self { dir: dir.to_path_buf(), config, weights })
    }

    /// The folder's `tokenizer.json`, checked to have the special tokens the planner
    /// writes and reads (`<|im_start|>`, `<|im_end|>`) and the vision tokens at the ids
    /// `config.json` gives them, so a mismatched tokenizer fails here, at start, rather
    /// than as wrong image positions on every frame.
    pub fn tokenizer(&self) -> Result<Tokenizer, Error> {
        let path = self.dir.join("tokenizer.json");
        let tok = Tokenizer::from_file(&path)?;
        self.check_special_tokens(&tok, path)?;
        Ok(tok)
    }

    /// [`tokenizer`](Self::tokenizer) and the file's JSON, from one read and one parse of
    /// the file (a constrained decoder builds its token table from the JSON; Qwen's file is
    /// 11 MB).
    pub fn tokenizer_and_json(&self) -> Result<(Tokenizer, serde_json::Value), Error> {
        let path = self.dir.join("tokenizer.json");
        if !path.is_file() {
            return Err(Error::Checkpoint { path, reason: "tokenizer.json is missing".into() });
        }
        let text = std::fs::read_to_string(&path)
            .map_err(|e| Error::Checkpoint { path: path.clone(), reason: format!("cannot read: {e}") })?;
        let json: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::Tokenizer(format!("{}: {e}", path.display())))?;
        let tok = Tokenizer::from_json_value(&json)
            .map_err(|e| Error::Tokenizer(format!("{}: {e}", path.display())))?;
        self.check_special_tokens(&tok, path)?;
        Ok((tok, json))
    }

    fn check_special_tokens(&self, tok: &Tokenizer, path: PathBuf) -> Result<(), Error> {
        let c = &self.config;
        let expected = [
            ("<|image_pad|>", Some(("image_token_id", c.image_token_id))),
            ("<|vision_start|>", Some(("vision_start_token_id", c.vision_start_token_id))),
            ("<|vision_end|>", Some(("vision_end_token_id", c.vision_end_token_id))),
            ("<|im_start|>", None),
            ("<|im_end|>", None),
        ];
        for (token, in_config) in expected {
            let reason = match (tok.token_id(token), in_config) {
                (None, _) => format!("has no special token `{token}`"),
                (Some(id), Some((key, want))) if id != want => {
                    format!("gives `{token}` id {id}, but config.json's {key} is {want}")
                }
                _ => continue,
            };
            return Err(Error::Checkpoint { path, reason });
        }
        Ok(())
    }
}

#[derive(serde::Deserialize)]
struct ShardIndex {
    weight_map: BTreeMap<String, String>,
}

/// The safetensors files of a folder: the single file, or every shard the index names
/// (each checked to exist).
fn weight_files(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    let index = dir.join("model.safetensors.index.json");
    if !index.is_file() {
        return Err(Error::Checkpoint {
            path: dir.to_path_buf(),
            reason: "neither model.safetensors nor model.safetensors.index.json is present".into(),
        });
    }
    let text = std::fs::read_to_string(&index).map_err(|e| Error::io(&index, e))?;
    let idx: ShardIndex = serde_json::from_str(&text)
        .map_err(|e| Error::Checkpoint { path: index.clone(), reason: format!("bad index: {e}") })?;
    let mut shards: Vec<String> = idx.weight_map.values().cloned().collect();
    shards.sort();
    shards.dedup();
    let mut out = Vec::new();
    for s in shards {
        let p = dir.join(&s);
        if !p.is_file() {
            return Err(Error::Checkpoint {
                path: p,
                reason: "shard named by model.safetensors.index.json is missing".into(),
            });
        }
        out.push(p);
    }
    Ok(out)
}

/// Every tensor name and shape of a Qwen3-VL checkpoint for `cfg`, in transformers'
/// naming (`lm_head.weight` only when not tied).
pub fn tensor_shapes(cfg: &Qwen3VLConfig) -> Vec<(String, Vec<usize>)> {
    let v = &cfg.vision_config;
    let t = &cfg.text_config;
    let mut out: Vec<(String, Vec<usize>)> = Vec::new();
    let mut add = |n: String, s: Vec<usize>| out.push((n, s));
    let h = v.hidden_size;
    add(
        "model.visual.patch_embed.proj.weight".into(),
        vec![h, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size],
    );
    add("model.visual.patch_embed.proj.bias".into(), vec![h]);
    add("model.visual.pos_embed.weight".into(), vec![v.num_position_embeddings, h]);
    for i in 0..v.depth {
        let p = format!("model.visual.blocks.{i}");
        for n in ["norm1", "norm2"] {
            add(format!("{p}.{n}.weight"), vec![h]);
            add(format!("{p}.{n}.bias"), vec![h]);
        }
        add(format!("{p}.attn.qkv.weight"), vec![3 * h, h]);
        add(format!("{p}.attn.qkv.bias"), vec![3 * h]);
        add(format!("{p}.attn.proj.weight"), vec![h, h]);
        add(format!("{p}.attn.proj.bias"), vec![h]);
        add(format!("{p}.mlp.linear_fc1.weight"), vec![v.intermediate_size, h]);
        add(format!("{p}.mlp.linear_fc1.bias"), vec![v.intermediate_size]);
        add(format!("{p}.mlp.linear_fc2.weight"), vec![h, v.intermediate_size]);
        add(format!("{p}.mlp.linear_fc2.bias"), vec![h]);
    }
    let m = h * v.spatial_merge_size * v.spatial_merge_size;
    let merger = |p: String, norm: usize, add: &mut dyn FnMut(String, Vec<usize>)| {
        add(format!("{p}.norm.weight"), vec![norm]);
        add(format!("{p}.norm.bias"), vec![norm]);
        add(format!("{p}.linear_fc1.weight"), vec![m, m]);
        add(format!("{p}.linear_fc1.bias"), vec![m]);
        add(format!("{p}.linear_fc2.weight"), vec![v.out_hidden_size, m]);
        add(format!("{p}.linear_fc2.bias"), vec![v.out_hidden_size]);
    };
    merger("model.visual.merger".into(), h, &mut add);
    for j in 0..v.deepstack_visual_indexes.len() {
        merger(format!("model.visual.deepstack_merger_list.{j}"), m, &mut add);
    }
    let (d, hd) = (t.hidden_size, t.head_dim);
    add("model.language_model.embed_tokens.weight".into(), vec![t.vocab_size, d]);
    for i in 0..t.num_hidden_layers {
        let p = format!("model.language_model.layers.{i}");
        add(format!("{p}.self_attn.q_proj.weight"), vec![t.num_attention_heads * hd, d]);
        add(format!("{p}.self_attn.k_proj.weight"), vec![t.num_key_value_heads * hd, d]);
        add(format!("{p}.self_attn.v_proj.weight"), vec![t.num_key_value_heads * hd, d]);
        add(format!("{p}.self_attn.o_proj.weight"), vec![d, t.num_attention_heads * hd]);
        if t.attention_bias {
            add(format!("{p}.self_attn.q_proj.bias"), vec![t.num_attention_heads * hd]);
            add(format!("{p}.self_attn.k_proj.bias"), vec![t.num_key_value_heads * hd]);
            add(format!("{p}.self_attn.v_proj.bias"), vec![t.num_key_value_heads * hd]);
            add(format!("{p}.self_attn.o_proj.bias"), vec![d]);
        }
        add(format!("{p}.self_attn.q_norm.weight"), vec![hd]);
        add(format!("{p}.self_attn.k_norm.weight"), vec![hd]);
        add(format!("{p}.mlp.gate_proj.weight"), vec![t.intermediate_size, d]);
        add(format!("{p}.mlp.up_proj.weight"), vec![t.intermediate_size, d]);
        add(format!("{p}.mlp.down_proj.weight"), vec![d, t.intermediate_size]);
        add(format!("{p}.input_layernorm.weight"), vec![d]);
        add(format!("{p}.post_attention_layernorm.weight"), vec![d]);
    }
    add("model.language_model.norm.weight".into(), vec![d]);
    if !cfg.tied() {
        add("lm_head.weight".into(), vec![t.vocab_size, d]);
    }
    out
}

/// Standard normal samples (Box-Muller; `rand` alone has no normal distribution).
fn normals(rng: &mut impl Rng, n: usize, std: f32, mean: f32) -> Vec<f32> {
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
        let u2: f32 = rng.random::<f32>();
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f32::consts::TAU * u2;
        out.push(mean + std * r * a.cos());
        if out.len() < n {
            out.push(mean + std * r * a.sin());
        }
    }
    out
}

/// Random tensors for `cfg`. Linear weights have std 1/sqrt(fan_in) so activations stay
/// O(1) through the tiny model (fixtures then test real signal, not near-zero noise);
/// norm weights are 1 + noise and biases small noise, so none is a no-op.
pub fn random_tensors(cfg: &Qwen3VLConfig, seed: u64) -> Result<Vec<(String, Tensor)>, Error> {
    let mut out = Vec::new();
    for_each_random_tensor(cfg, seed, |name, shape, data| {
        out.push((name, Tensor::from_vec(data, shape, &Device::Cpu)?));
        Ok(())
    })?;
    Ok(out)
}

/// Draws the random tensors one at a time (same draws as [`random_tensors`]), so a
/// large preset never holds two copies of its weights.
fn for_each_random_tensor(
    cfg: &Qwen3VLConfig,
    seed: u64,
    mut f: impl FnMut(String, Vec<usize>, Vec<f32>) -> Result<(), Error>,
) -> Result<(), Error> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    for (name, shape) in tensor_shapes(cfg) {
        let n: usize = shape.iter().product();
        let is_norm = name.contains("norm");
        let data = if name.ends_with(".bias") && !is_norm {
            normals(&mut rng, n, 0.02, 0.0)
        } else if is_norm {
            normals(&mut rng, n, 0.1, if name.ends_with(".bias") { 0.0 } else { 1.0 })
        } else if name.contains("embed_tokens") || name.contains("pos_embed") || name == "lm_head.weight" {
            normals(&mut rng, n, 0.5, 0.0)
        } else {
            let fan_in: usize = shape[1..].iter().product();
            normals(&mut rng, n, 1.0 / (fan_in as f32).sqrt(), 0.0)
        };
        f(name, shape, data)?;
    }
    Ok(())
}

/// f32 -> bf16 bits, round to nearest even (as torch's `.to(torch.bfloat16)`).
fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return 0x7fc0;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    ((b + round) >> 16) as u16
}

/// The configuration `init` writes for a preset: the tiny, small, small-wide and mid presets
/// use the project tokenizer (vocabulary rounded up to a multiple of 64, special-token ids
/// from it); 2B/4B keep Qwen's real vocabulary and ids.
pub fn preset_config(preset: Preset) -> Qwen3VLConfig {
    if !preset.uses_project_tokenizer() {
        return Qwen3VLConfig::preset(preset, None);
    }
    let tok = Tokenizer::project();
    let vocab = tok.vocab_size().div_ceil(64) * 64;
    let mut cfg = Qwen3VLConfig::preset(preset, Some(vocab));
    let id = |s: &str| tok.token_id(s).expect("project tokenizer has its special tokens");
    cfg.image_token_id = id("<|image_pad|>");
    cfg.video_token_id = id("<|video_pad|>");
    cfg.vision_start_token_id = id("<|vision_start|>");
    cfg.vision_end_token_id = id("<|vision_end|>");
    let t = &mut cfg.text_config.extra;
    t.insert("bos_token_id".into(), serde_json::json!(id("<|endoftext|>")));
    t.insert("eos_token_id".into(), serde_json::json!(id("<|im_end|>")));
    cfg
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), Error> {
    let text = serde_json::to_string_pretty(value).expect("JSON values serialize");
    std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
}

/// Writes a random checkpoint of `preset` into `out`: `config.json`,
/// `model.safetensors`, `generation_config.json`, `preprocessor_config.json`, and for
/// tiny/small/mid the project `tokenizer.json`, `tokenizer_config.json` and the chat template twice:
/// inside `tokenizer_config.json` (what transformers 4.x reads) and as `chat_template.jinja`
/// (what 5.x reads; without it `transformers serve` 5.x refuses every chat request).
#[tracing::instrument(level = "info", skip(out), fields(out = %out.display()))]
pub fn init_checkpoint(preset: Preset, out: &Path, seed: u64) -> Result<Qwen3VLConfig, Error> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let cfg = preset_config(preset);
    cfg.validate().map_err(Error::Config)?;
    let mut config_json = serde_json::to_value(&cfg).expect("config serializes");
    config_json["transformers_version"] = serde_json::json!("4.57.1");
    config_json["dtype"] = serde_json::json!("float32");
    write_json(&out.join("config.json"), &config_json)?;

    // The real-shape presets are written in bf16, as Qwen's own checkpoints (half the
    // disk and memory); tiny and mid in f32 so fixtures are exact.
    let bf16 = matches!(preset, Preset::Qwen2B | Preset::Qwen4B);
    let mut data: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::new();
    for_each_random_tensor(&cfg, seed, |name, shape, v| {
        let bytes = if bf16 {
            v.iter().flat_map(|x| bf16_bits(*x).to_le_bytes()).collect()
        } else {
            v.iter().flat_map(|x| x.to_le_bytes()).collect()
        };
        data.push((name, bytes, shape));
        Ok(())
    })?;
    let st = out.join("model.safetensors");
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "pt".to_string());
    let dtype = if bf16 { safetensors::Dtype::BF16 } else { safetensors::Dtype::F32 };
    write_safetensors(&data, dtype, &st, meta)?;
    if bf16 {
        config_json["dtype"] = serde_json::json!("bfloat16");
        write_json(&out.join("config.json"), &config_json)?;
    }

    write_json(
        &out.join("preprocessor_config.json"),
        &serde_json::json!({
            "image_processor_type": "Qwen2VLImageProcessor",
            "processor_class": "Qwen3VLProcessor",
            "do_resize": true, "do_rescale": true, "do_normalize": true, "do_convert_rgb": true,
            "resample": 3, "rescale_factor": 1.0 / 255.0,
            "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
            "patch_size": cfg.vision_config.patch_size,
            "temporal_patch_size": cfg.vision_config.temporal_patch_size,
            "merge_size": cfg.vision_config.spatial_merge_size,
            "size": {"shortest_edge": 65536, "longest_edge": 16777216}
        }),
    )?;
    let eos = cfg.text_config.extra.get("eos_token_id").cloned().unwrap_or(serde_json::json!(151645));
    write_json(
        &out.join("generation_config.json"),
        &serde_json::json!({"eos_token_id": eos, "do_sample": false, "transformers_version": "4.57.1"}),
    )?;
    if preset.uses_project_tokenizer() {
        write_json(&out.join("tokenizer.json"), &project_tokenizer_json())?;
        write_json(
            &out.join("tokenizer_config.json"),
            &serde_json::json!({
                "tokenizer_class": "PreTrainedTokenizerFast",
                "eos_token": "<|im_end|>",
                "pad_token": "<|endoftext|>",
                "additional_special_tokens": SPECIAL_TOKENS,
                "model_max_length": 262144,
                "chat_template": crate::prompts::CHAT_TEMPLATE
            }),
        )?;
        let template = out.join("chat_template.jinja");
        std::fs::write(&template, crate::prompts::CHAT_TEMPLATE).map_err(|e| Error::io(&template, e))?;
    }
    Ok(cfg)
}

/// Writes tensors as safetensors with metadata (transformers expects `format: pt`).
#[cfg(test)]
fn save_safetensors(
    map: &HashMap<String, Tensor>,
    path: &Path,
    meta: HashMap<String, String>,
) -> Result<(), Error> {
    let mut names: Vec<&String> = map.keys().collect();
    names.sort();
    let mut data: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::new();
    for n in names {
        let t = &map[n];
        let v: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        data.push((n.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect(), t.dims().to_vec()));
    }
    write_safetensors(&data, safetensors::Dtype::F32, path, meta)
}

fn write_safetensors(
    data: &[(String, Vec<u8>, Vec<usize>)],
    dtype: safetensors::Dtype,
    path: &Path,
    meta: HashMap<String, String>,
) -> Result<(), Error> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = data
        .iter()
        .map(|(n, b, s)| {
            (n.clone(), safetensors::tensor::TensorView::new(dtype, s.clone(), b).expect("sizes match"))
        })
        .collect();
    safetensors::serialize_to_file(views, Some(meta), path).map_err(|e| Error::Checkpoint {
        path: path.to_path_buf(),
        reason: format!("cannot write safetensors: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("qwen3vl-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn the_shipped_planner_carries_its_chat_template_for_transformers_4_and_5() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/tiny-planner");
        let tc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("tokenizer_config.json")).unwrap())
                .unwrap();
        let jinja = std::fs::read_to_string(dir.join("chat_template.jinja")).unwrap();
        assert_eq!(tc["chat_template"].as_str(), Some(jinja.as_str()));
        assert_eq!(jinja, crate::prompts::CHAT_TEMPLATE);
    }

    #[test]
    fn a_tokenizer_without_the_image_pad_token_or_with_another_id_fails_at_load() {
        let dir = tmpdir("tok");
        init_checkpoint(Preset::Tiny, &dir, 1).unwrap();
        let path = dir.join("tokenizer.json");
        let original = std::fs::read_to_string(&path).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&original).unwrap();
        let added = json["added_tokens"].as_array_mut().unwrap();
        added.retain(|t| t["content"] != "<|image_pad|>");
        // The project tokenizer also keeps its special tokens as vocabulary pieces.
        for piece in json["model"]["vocab"].as_array_mut().unwrap() {
            if piece[0] == "<|image_pad|>" {
                piece[0] = "<|not_the_image_pad|>".into();
            }
        }
        std::fs::write(&path, json.to_string()).unwrap();
        let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
        let err = ck.tokenizer().unwrap_err().to_string();
        assert!(err.contains("tokenizer.json") && err.contains("no special token `<|image_pad|>`"), "{err}");
        // The one-read form (tokenizer and JSON) checks the same.
        assert_eq!(ck.tokenizer_and_json().unwrap_err().to_string(), err);

        // Present, but config.json points the image token elsewhere.
        std::fs::write(&path, &original).unwrap();
        let mut ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
        let (tok, json) = ck.tokenizer_and_json().unwrap();
        let text = "<|im_start|>user\nlanes: left=blocked<|im_end|>";
        assert_eq!(tok.encode(text).unwrap(), ck.tokenizer().unwrap().encode(text).unwrap());
        assert_eq!(json, serde_json::from_str::<serde_json::Value>(&original).unwrap());
        ck.config.image_token_id += 1;
        let err = ck.tokenizer().unwrap_err().to_string();
        assert!(err.contains("config.json's image_token_id"), "{err}");
        assert!(ck.tokenizer_and_json().unwrap_err().to_string().contains("config.json's image_token_id"));
        std::fs::remove_dir_all(&dir).unwrap();
        let err = ck.tokenizer_and_json().unwrap_err().to_string();
        assert!(err.contains("tokenizer.json is missing"), "{err}");
    }

    #[test]
    fn init_then_load_round_trips_and_names_missing_pieces() {
        let dir = tmpdir("rt");
        let cfg = init_checkpoint(Preset::Tiny, &dir, 7).unwrap();
        let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
        assert_eq!(ck.config, {
            let mut c = cfg.clone();
            c.extra = ck.config.extra.clone();
            c
        });
        for (name, shape) in tensor_shapes(&cfg) {
            ck.weights.get(&name, &shape).unwrap();
        }
        assert!(!ck.weights.contains("lm_head.weight"), "tied preset writes no lm_head");
        let tok = ck.tokenizer().unwrap();
        assert_eq!(tok.require("<|image_pad|>").unwrap(), cfg.image_token_id);
        // The chat template for both transformers 4.x (tokenizer_config.json) and 5.x (.jinja).
        let tc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("tokenizer_config.json")).unwrap())
                .unwrap();
        let jinja = std::fs::read_to_string(dir.join("chat_template.jinja")).unwrap();
        assert_eq!(tc["chat_template"].as_str(), Some(jinja.as_str()));
        assert!(tok.vocab_size() <= cfg.text_config.vocab_size);

        let err = ck.weights.get("model.visual.nope", &[1]).unwrap_err();
        assert!(err.to_string().contains("model.visual.nope"));
        let err = ck.weights.get("model.language_model.norm.weight", &[3]).unwrap_err();
        assert!(err.to_string().contains("shape"), "{err}");

        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        let err = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap_err();
        assert!(err.to_string().contains("model.safetensors"), "{err}");
        std::fs::write(
            dir.join("model.safetensors.index.json"),
            r#"{"metadata": {}, "weight_map": {"a": "model-00001-of-00002.safetensors"}}"#,
        )
        .unwrap();
        let err = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap_err();
        assert!(err.to_string().contains("model-00001-of-00002"), "{err}");
        std::fs::remove_file(dir.join("config.json")).unwrap();
        let err = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap_err();
        assert!(err.to_string().contains("config.json"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bf16_checkpoints_load_as_f32() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        assert_eq!(bf16_bits(-2.0), 0xc000);
        // 1 + 2^-8 is halfway between two bf16 values: ties to even (1.0).
        assert_eq!(bf16_bits(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(bf16_bits(1.0 + 3.0 / 256.0), 0x3f82);
        let dir = tmpdir("bf16");
        std::fs::create_dir_all(&dir).unwrap();
        let vals = [1.0f32, -2.0, 0.5, 3.0];
        let bytes = vals.iter().flat_map(|x| bf16_bits(*x).to_le_bytes()).collect();
        let file = dir.join("w.safetensors");
        write_safetensors(
            &[("w".into(), bytes, vec![2, 2])],
            safetensors::Dtype::BF16,
            &file,
            HashMap::new(),
        )
        .unwrap();
        let t = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
        let w = Weights::new(t, file.clone(), DType::F32);
        let got: Vec<f32> = w.get("w", &[2, 2]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(got, vals);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn sharded_folders_load() {
        let dir = tmpdir("shard");
        let cfg = init_checkpoint(Preset::Tiny, &dir, 1).unwrap();
        let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
        // Split the single file into two shards plus an index.
        let names: Vec<(String, Vec<usize>)> = tensor_shapes(&cfg);
        let (a, b) = names.split_at(names.len() / 2);
        let mut weight_map = BTreeMap::new();
        for (part, file) in [(a, "model-00001-of-00002.safetensors"), (b, "model-00002-of-00002.safetensors")]
        {
            let mut m = HashMap::new();
            for (n, s) in part {
                m.insert(n.clone(), ck.weights.get(n, s).unwrap());
                weight_map.insert(n.clone(), file.to_string());
            }
            save_safetensors(&m, &dir.join(file), HashMap::new()).unwrap();
        }
        std::fs::remove_file(dir.join("model.safetensors")).unwrap();
        write_json(
            &dir.join("model.safetensors.index.json"),
            &serde_json::json!({"metadata": {}, "weight_map": weight_map}),
        )
        .unwrap();
        let ck2 = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
        for (n, s) in &names {
            let x: Vec<f32> = ck2.weights.get(n, s).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = ck.weights.get(n, s).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            assert_eq!(x, y, "{n}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
