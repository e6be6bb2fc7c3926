//! `dualpath model init --preset tiny|small|small-wide|mid|2b|4b --out DIR [--seed N]`: writes a
//! random Qwen3-VL checkpoint in Hugging Face's format and tensor naming.
//!
//! `dualpath model parity --model DIR --device cuda --dtype f32,bf16`: the same image and
//! prompt through the checkpoint on the CPU in f32 (the reference) and on a device in each
//! dtype; prints one row per dtype (the vision maps' and the logits' error, whether the next
//! token agrees) and exits 1 when one is over its tolerance.
//!
//! `dualpath model latency --model DIR --arbiter DIR --device cuda --dtype bf16 --frames 50`:
//! the fast and slow paths' per-frame latency, stage by stage (vision tower, Arbiter, prefill,
//! decode of a fixed answer length), with the bytes each frame moves between host and device.
//! It needs no tokenizer: the prompt is token ids around the image's placeholders.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use dualpath_qwen3vl::candle_core::{Device, Tensor};
use dualpath_qwen3vl::preprocess::{output_grid, preprocess_rgb8, ImageProcessorConfig};
use dualpath_qwen3vl::{
    init_checkpoint, Checkpoint, DeviceSpec, Precision, Preset, Qwen3VLConfig, TextModel, TextWeights,
    VisionModel, VisionOutput,
};

/// Arguments of `dualpath model`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to do.
    #[command(subcommand)]
    pub action: Action,
}

/// `dualpath model` actions.
#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Write a random checkpoint (config.json, model.safetensors, tokenizer.json, ...).
    #[command(after_help = "Example:\n  dualpath model init --preset tiny --out ckpt/")]
    Init {
        /// tiny (tests), small (the shipped planner: tiny's depths, text 128 and vision 96
        /// wide), small-wide (small with a vision tower 192 wide), mid (benchmarks), 2b or 4b
        /// (real shapes; large).
        #[arg(long)]
        preset: String,
        /// Output folder (created).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// The checkpoint on a device in each dtype against the CPU in f32.
    #[command(after_help = "Example:\n  dualpath model parity --model ckpt/ --device cuda --dtype f32,bf16")]
    Parity {
        /// Hugging Face Qwen3-VL folder.
        #[arg(long)]
        model: PathBuf,
        /// The device to check: cpu, cuda or cuda:N.
        #[arg(long, default_value = "cpu")]
        device: DeviceSpec,
        /// The dtypes to check there, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "f32,bf16")]
        dtype: Vec<Precision>,
    },
    /// Per-frame latency of the fast and slow paths on a device, stage by stage.
    #[command(
        after_help = "Example:\n  dualpath model latency --model ckpt-4b/ --arbiter arbiter-4b/ --device cuda --dtype bf16"
    )]
    Latency(LatencyArgs),
}

/// Arguments of `dualpath model latency`.
#[derive(Debug, clap::Args)]
pub struct LatencyArgs {
    /// Hugging Face Qwen3-VL folder.
    #[arg(long)]
    pub model: PathBuf,
    /// Arbiter folder reading this checkpoint's maps (`dualpath arbiter init` makes one).
    #[arg(long)]
    pub arbiter: PathBuf,
    #[command(flatten)]
    #[allow(missing_docs)]
    pub compute: super::ComputeArgs,
    /// The text decoder's linear layers: dense, q8_0 or q4k.
    #[arg(long, default_value = "dense")]
    pub text_weights: TextWeights,
    /// Frames per path.
    #[arg(long, default_value_t = 50)]
    pub frames: usize,
    /// Frames run first and not counted (kernel compilation, allocator warm-up).
    #[arg(long, default_value_t = 3)]
    pub warmup: usize,
    /// Pixel budget of the image (`[preprocess] max_pixels`).
    #[arg(long, default_value_t = 65536)]
    pub max_pixels: usize,
    /// Tokens of a fast answer (one action line and `<|im_end|>`: 11 on average in Qwen3's
    /// tokenizer over the shipped pair's answers on examples/replay and the test split).
    #[arg(long, default_value_t = 11)]
    pub fast_tokens: usize,
    /// Tokens of a slow answer (a six-line S-CoT and `<|im_end|>`: 110 on average, as above).
    #[arg(long, default_value_t = 110)]
    pub slow_tokens: usize,
    /// Text tokens of the prompt around the image (the fast prompt's is about 90).
    #[arg(long, default_value_t = 90)]
    pub prompt_tokens: usize,
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    match args.action {
        Action::Init { preset, out, seed } => {
            let p: Preset = preset.parse()?;
            let cfg = init_checkpoint(p, &out, seed)?;
            eprintln!(
                "model init: {preset} ({} text layers x {}, vision {} x {}) -> {}",
                cfg.text_config.num_hidden_layers,
                cfg.text_config.hidden_size,
                cfg.vision_config.depth,
                cfg.vision_config.hidden_size,
                out.display()
            );
        }
        Action::Parity { model, device, dtype } => return parity(&model, device, &dtype),
        Action::Latency(args) => latency(&args)?,
    }
    Ok(ExitCode::SUCCESS)
}

/// What one run of the checkpoint produced: the four vision maps and the last logits.
struct Outputs {
    maps: Vec<Tensor>,
    logits: Tensor,
}

/// Largest error a dtype may show, relative to the reference's largest magnitude: f32 on
/// another device differs only in summation order; bf16 keeps 8 bits of mantissa, f16 11.
fn tolerance(precision: Precision) -> f32 {
    match precision {
        Precision::F32 => 1e-3,
        Precision::Bf16 => 0.08,
        Precision::F16 => 0.02,
    }
}

fn parity(model: &Path, device: DeviceSpec, dtypes: &[Precision]) -> anyhow::Result<ExitCode> {
    let reference = run_once(model, &Device::Cpu, Precision::F32)?;
    let opened = device.open()?;
    println!("model parity: {} against cpu f32", model.display());
    println!(
        "  {:<8} {:<6} {:>12} {:>12} {:>10} {:>10}  result",
        "device", "dtype", "vision err", "logits err", "next tok", "tolerance"
    );
    let mut failed = false;
    for &precision in dtypes {
        let out = run_once(model, &opened, precision)?;
        let vision = out
            .maps
            .iter()
            .zip(&reference.maps)
            .map(|(a, b)| relative_error(a, b))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let vision = vision.into_iter().fold(0f32, f32::max);
        let logits = relative_error(&out.logits, &reference.logits)?;
        let same_token = argmax(&out.logits)? == argmax(&reference.logits)?;
        let bound = tolerance(precision);
        let pass = vision <= bound && logits <= bound;
        failed |= !pass;
        println!(
            "  {:<8} {:<6} {:>12.2e} {:>12.2e} {:>10} {:>10.0e}  {}",
            device.to_string(),
            precision.to_string(),
            vision,
            logits,
            if same_token { "same" } else { "differs" },
            bound,
            if pass { "pass" } else { "FAIL" }
        );
    }
    Ok(if failed { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

/// A fixed 96 x 64 image (smooth gradients and a bright block) through the vision tower, and
/// a prompt of text around its image tokens through one prefill.
fn run_once(model: &Path, device: &Device, precision: Precision) -> anyhow::Result<Outputs> {
    let ck = Checkpoint::load(model, device, precision.dtype())?;
    let cfg = ImageProcessorConfig::of_checkpoint(model)?;
    let (w, h) = (96usize, 64usize);
    let rgb: Vec<u8> = (0..w * h * 3)
        .map(|i| {
            let (px, c) = (i / 3, i % 3);
            let (x, y) = (px % w, px / w);
            let block = (40..56).contains(&x) && (20..36).contains(&y);
            if block {
                250
            } else {
                ((x * 2 + y * 3 + c * 40) % 256) as u8
            }
        })
        .collect();
    let p = preprocess_rgb8(&rgb, w, h, &cfg).map_err(anyhow::Error::msg)?;
    let grids = [p.grid_thw];
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, device)?;
    let vis = vision.forward(&p.to_tensor(&Device::Cpu)?, &grids)?;
    let merge = ck.config.vision_config.spatial_merge_size;
    let ids = prompt_around_image(&ck.config, p.num_patches() / (merge * merge), 32);
    let mut text = TextModel::load(&ck.weights, &ck.config, device, ids.len())?;
    let logits = text.prefill_last(&ids, Some((&vis, &grids))).context("prefill")?;
    let host = |t: &Tensor| -> anyhow::Result<Tensor> {
        Ok(t.to_device(&Device::Cpu)?.to_dtype(dualpath_qwen3vl::candle_core::DType::F32)?)
    };
    Ok(Outputs {
        maps: vis.feature_maps().into_iter().map(host).collect::<anyhow::Result<_>>()?,
        logits: host(&logits)?,
    })
}

/// A prompt of token ids without a tokenizer: `text_tokens` fixed ids from the vocabulary,
/// half before the image and half after, around `vision_start` and `image_tokens`
/// placeholders, as a rendered prompt lays them out.
fn prompt_around_image(cfg: &Qwen3VLConfig, image_tokens: usize, text_tokens: usize) -> Vec<u32> {
    let vocab = cfg.text_config.vocab_size;
    let before = text_tokens / 2;
    let mut ids: Vec<u32> = (0..before).map(|i| ((7 + i * 13) % vocab) as u32).collect();
    ids.push(cfg.vision_start_token_id);
    ids.extend(std::iter::repeat_n(cfg.image_token_id, image_tokens));
    ids.extend((0..text_tokens - before).map(|i| ((11 + i * 17) % vocab) as u32));
    ids
}

/// max |a - b| over max |b|.
fn relative_error(a: &Tensor, b: &Tensor) -> anyhow::Result<f32> {
    let diff: f32 = (a - b)?.abs()?.max_all()?.to_scalar()?;
    let scale: f32 = b.abs()?.max_all()?.to_scalar()?;
    Ok(diff / scale.max(1e-12))
}

fn argmax(t: &Tensor) -> anyhow::Result<u32> {
    Ok(t.flatten_all()?.argmax(0)?.to_scalar::<u32>()?)
}

/// Milliseconds of each stage of one frame.
#[derive(Debug, Default, Clone, Copy)]
struct FrameTimes {
    vision: f64,
    arbiter: f64,
    prefill: f64,
    decode: f64,
}

impl FrameTimes {
    fn total(&self) -> f64 {
        self.vision + self.arbiter + self.prefill + self.decode
    }
}

fn latency(args: &LatencyArgs) -> anyhow::Result<()> {
    use std::time::Instant;
    let device = args.compute.open()?;
    let precision = args.compute.dtype;
    let ck = Checkpoint::load(&args.model, &device, precision.dtype())?;
    let vision = VisionModel::load(&ck.weights, &ck.config.vision_config, &device)?;
    let arbiter = dualpath_arbiter::Arbiter::load(&args.arbiter, &device)
        .with_context(|| format!("the Arbiter in {}", args.arbiter.display()))?;
    let mut cfg = ImageProcessorConfig::of_checkpoint(&args.model)?;
    cfg.max_pixels = args.max_pixels;
    cfg.min_pixels = cfg.min_pixels.min(args.max_pixels);
    let merge = ck.config.vision_config.spatial_merge_size;
    let (w, h) = (640usize, 360usize);
    let [_, grid_h, grid_w] = output_grid(w, h, &cfg).map_err(anyhow::Error::msg)?;
    let patches = grid_h * grid_w;
    let image_tokens = patches / (merge * merge);
    let ids = prompt_around_image(&ck.config, image_tokens, args.prompt_tokens);
    let longest = args.fast_tokens.max(args.slow_tokens);
    let mut fast = TextModel::load(&ck.weights, &ck.config, &device, ids.len() + longest + 1)?;
    fast.quantize(args.text_weights)?;
    let mut slow = fast.fork(ids.len() + longest + 1)?;
    let sync = |d: &Device| -> anyhow::Result<()> { Ok(d.synchronize()?) };
    let mut runs: [Vec<FrameTimes>; 2] = [Vec::new(), Vec::new()];
    for frame in 0..args.warmup + args.frames {
        // A new image each frame (a shifted gradient), so nothing is reused across frames.
        let rgb: Vec<u8> =
            (0..w * h * 3).map(|i| ((i / 3 % w + i / 3 / w + frame * 7 + i % 3 * 50) % 256) as u8).collect();
        let p = preprocess_rgb8(&rgb, w, h, &cfg).map_err(anyhow::Error::msg)?;
        let grids = [p.grid_thw];
        let pixels = p.to_tensor(&Device::Cpu)?;
        for (path, (text, tokens)) in
            [(&mut fast, args.fast_tokens), (&mut slow, args.slow_tokens)].into_iter().enumerate()
        {
            let mut t = FrameTimes::default();
            let start = Instant::now();
            let vis = vision.forward(&pixels, &grids)?;
            // The maps leave the encoder for the bus as f32 on the host.
            let maps: Vec<Tensor> = vis
                .feature_maps()
                .into_iter()
                .map(|m| m.to_dtype(dualpath_qwen3vl::candle_core::DType::F32)?.to_device(&Device::Cpu))
                .collect::<Result<_, _>>()?;
            t.vision = start.elapsed().as_secs_f64() * 1e3;
            let start = Instant::now();
            // The Arbiter and the decoders read the maps from the bus, as the stages do.
            let host = VisionOutput { embeds: maps[0].clone(), deepstack: maps[1..].to_vec() };
            let frame_maps = dualpath_arbiter::FeatureMaps::new(maps)
                .map_err(|e| anyhow::anyhow!("Arbiter input: {e}"))?;
            let _p = arbiter.score(&frame_maps)?;
            t.arbiter = start.elapsed().as_secs_f64() * 1e3;
            let start = Instant::now();
            text.reset();
            let mut logits = text.prefill_last(&ids, Some((&host, &grids)))?;
            sync(&device)?;
            t.prefill = start.elapsed().as_secs_f64() * 1e3;
            let start = Instant::now();
            for _ in 0..tokens {
                // As the decoders sample: the whole row to the host, the choice made there.
                let row: Vec<f32> = logits.to_vec1()?;
                let next =
                    row.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |(i, _)| i as u32);
                logits = text.decode_step(next)?;
            }
            let _: Vec<f32> = logits.to_vec1()?;
            t.decode = start.elapsed().as_secs_f64() * 1e3;
            if frame >= args.warmup {
                runs[path].push(t);
            }
        }
    }
    let d = ck.config.vision_config.out_hidden_size;
    let vocab = ck.config.text_config.vocab_size;
    println!(
        "model latency: {} on {} in {} (text weights {}), {} frames a path after {} warm-up, {} image tokens, \
         prompt {} tokens, answers {} / {} tokens",
        args.model.display(),
        args.compute.device,
        precision,
        args.text_weights,
        args.frames,
        args.warmup,
        image_tokens,
        ids.len(),
        args.fast_tokens,
        args.slow_tokens
    );
    println!(
        "  {:<6} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>11} {:>9}",
        "path", "p50 ms", "p95 ms", "mean ms", "vision", "arbiter", "prefill", "ms/token", "arbiter %"
    );
    for (name, times, tokens) in [("fast", &runs[0], args.fast_tokens), ("slow", &runs[1], args.slow_tokens)]
    {
        let mut totals: Vec<f64> = times.iter().map(FrameTimes::total).collect();
        totals.sort_by(f64::total_cmp);
        let n = totals.len().max(1) as f64;
        let mean = |f: fn(&FrameTimes) -> f64| times.iter().map(f).sum::<f64>() / n;
        let pct = |q: f64| {
            totals.get(((totals.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(f64::NAN)
        };
        let total = totals.iter().sum::<f64>() / n;
        println!(
            "  {:<6} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.3} {:>9.2} {:>11.3} {:>8.2}%",
            name,
            pct(0.5),
            pct(0.95),
            total,
            mean(|t| t.vision),
            mean(|t| t.arbiter),
            mean(|t| t.prefill),
            mean(|t| t.decode) / tokens.max(1) as f64,
            100.0 * mean(|t| t.arbiter) / total
        );
    }
    // By shape: what each hop moves between host memory and the device for one frame.
    if args.compute.device.is_cuda() {
        let kib = |b: usize| b as f64 / 1024.0;
        let pixels = patches * cfg.patch_dim() * 4;
        let maps = 4 * image_tokens * d * 4;
        println!(
            "  host<->device per frame: encoder in {:.1} KiB, out {:.1} KiB; arbiter in {:.1} KiB; each decoder in {:.1} KiB, \
             out {:.1} KiB a token ({} f32 logits)",
            kib(pixels),
            kib(maps),
            kib(maps),
            kib(maps),
            kib(vocab * 4),
            vocab
        );
    }
    Ok(())
}
