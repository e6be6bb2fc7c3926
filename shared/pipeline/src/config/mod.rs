//! The run configuration (`configs/default.toml`): models, preprocessing budget, gates,
//! supervision policy and fault injection. Every key is documented in `docs/pipeline.md`;
//! unknown keys are errors, so a typo never silently falls back to a default.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::fault::FaultSpec;
use crate::PipelineError;

mod compute;
mod serve;
mod supervisor;

pub use compute::ComputeConfig;
pub use serve::{ServeConfig, StalePolicy};
pub use supervisor::{StageLaunch, SupervisorConfig};

/// Largest config file read.
const CONFIG_MAX_BYTES: u64 = 1 << 20;
const MINUTE_MS: u64 = 60_000;
const HOUR_MS: u64 = 60 * MINUTE_MS;

/// The whole run configuration.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    /// Checkpoint folders.
    pub models: ModelsConfig,
    /// Image preprocessing (pixel budget).
    #[serde(default)]
    pub preprocess: PreprocessConfig,
    /// Which backend runs the vision tower.
    #[serde(default)]
    pub encoder: EncoderConfig,
    /// Decoding limits and prompt templates.
    #[serde(default)]
    pub decoder: DecoderConfig,
    /// Routing, validation and deadline gates.
    #[serde(default)]
    pub gates: GateConfig,
    /// CPU threads of the models.
    #[serde(default)]
    pub compute: ComputeConfig,
    /// Process supervision.
    #[serde(default)]
    pub supervisor: SupervisorConfig,
    /// Live serving (`dualpath serve`).
    #[serde(default)]
    pub serve: ServeConfig,
    /// Per-process CPU placement and scheduling, by stage name (`[stages.encoder]`, ...;
    /// `supervisor` included).
    #[serde(default)]
    pub stages: std::collections::BTreeMap<String, StagePlacement>,
    /// Fault injection (off when empty).
    #[serde(default)]
    pub faults: Vec<FaultSpec>,
    /// The folder relative paths are resolved against (the config file's folder).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

/// `[models]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelsConfig {
    /// Hugging Face Qwen3-VL folder (config.json, safetensors, tokenizer.json,
    /// preprocessor_config.json) used by the encoder and both decoders.
    pub planner: PathBuf,
    /// Arbiter folder (config.json + model.safetensors).
    pub arbiter: PathBuf,
}

/// `[preprocess]`: overrides of the planner's `preprocessor_config.json`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessConfig {
    /// Lower bound of resized pixels.
    pub min_pixels: Option<usize>,
    /// Upper bound of resized pixels (the pixel budget).
    pub max_pixels: Option<usize>,
    /// Largest `width * height` an image header may declare (larger: `bad_input`).
    pub max_input_pixels: Option<u64>,
    /// Largest image file, bytes (larger, or not a regular file: `bad_input`).
    pub max_input_bytes: Option<u64>,
}

/// `[encoder]`: which backend runs the planner's vision tower.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// candle on the checkpoint's own weights, or onnxruntime on an export of them.
    pub backend: EncoderBackend,
    /// The exported vision tower (`.onnx`, docs/onnx-encoder.md); required with
    /// `backend = "onnx"`, refused without it.
    pub onnx_model: Option<PathBuf>,
    /// libonnxruntime.so.*; absent: `ORT_DYLIB_PATH`. Only with `backend = "onnx"`.
    pub ort_dylib: Option<PathBuf>,
}

/// `[encoder] backend`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderBackend {
    /// The candle vision tower of `models.planner`: no runtime library, no exported file.
    #[default]
    Candle,
    /// `encoder.onnx_model` through onnxruntime (MLAS on CPU), loaded at run time: 8 to 15 %
    /// faster than candle at 1024 patches, about even at the shipped 256 (docs/PERFORMANCE.md).
    Onnx,
}

impl EncoderBackend {
    /// The config's spelling.
    pub fn name(self) -> &'static str {
        match self {
            EncoderBackend::Candle => "candle",
            EncoderBackend::Onnx => "onnx",
        }
    }
}

/// `[decoder]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DecoderConfig {
    /// Token budget of the fast answer (one action line).
    pub fast_max_new_tokens: usize,
    /// Token budget of the slow answer (six-line S-CoT).
    pub slow_max_new_tokens: usize,
    /// Fast prompt template (built-in `configs/prompts/fast.txt` when absent).
    pub fast_prompt: Option<PathBuf>,
    /// Slow prompt template (built-in `configs/prompts/slow.txt` when absent).
    pub slow_prompt: Option<PathBuf>,
    /// What the decoders may sample (docs/decoding.md).
    pub constrain: Constrain,
    /// S-CoTs the slow decoder writes per frame, the first greedy, the others sampled; the
    /// frame gets the one whose action most of them end with (docs/decoding.md). 1: greedy.
    pub slow_samples: usize,
    /// Temperature of the slow samples after the first.
    pub slow_temperature: f64,
    /// Nucleus mass of the slow samples after the first.
    pub slow_top_p: f64,
    /// One process per decoder, or one process holding the weights once for both.
    pub layout: DecoderLayout,
    /// Most tokens of a decoder's KV cache, prompt and answer together; allocated once at
    /// start. Absent: the longest prompt the preprocess pixel budget allows plus the
    /// answer's token budget.
    pub max_context_tokens: Option<usize>,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        DecoderConfig {
            fast_max_new_tokens: 24,
            slow_max_new_tokens: 256,
            fast_prompt: None,
            slow_prompt: None,
            constrain: Constrain::GrammarRules,
            slow_samples: 1,
            slow_temperature: 0.7,
            slow_top_p: 0.95,
            layout: DecoderLayout::Separate,
            max_context_tokens: None,
        }
    }
}

/// `[decoder] layout`: how the two decoders are placed in processes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DecoderLayout {
    /// `dualpath-fast-decoder` and `dualpath-slow-decoder`, each with its own copy of the
    /// text model: a fault in one leaves the other serving.
    Separate,
    /// `dualpath-decoder`: one process holding the text model once, serving the fast and
    /// slow roles on two threads, each with its own KV cache. Half the weight memory; a
    /// crash or hang of either role restarts both.
    Shared,
}

/// `[decoder] constrain`: which tokens the decoders may sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Constrain {
    /// Any token: the model alone keeps the format.
    #[serde(rename = "none")]
    None,
    /// Only tokens that keep the answer inside the S-CoT grammar (the fast answer inside
    /// the action line), so every answer parses.
    #[serde(rename = "grammar")]
    Grammar,
    /// The grammar, and once a slow answer's fact lines are written, only an intention
    /// and an action that pass all nine rules for those facts.
    #[serde(rename = "grammar+rules")]
    GrammarRules,
}

/// What the validation gate emits when a model answer cannot be used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FallbackPolicy {
    /// The contract's chain: the fast answer if consistent with the scene facts the slow answer
    /// stated, else the closest action that breaks no rule, else the minimal-risk action.
    Chain,
    /// Skip the fast answer: closest compliant action, else minimal risk.
    ClosestCompliant,
    /// Always the minimal-risk action `straight, decelerate`.
    MinimalRisk,
}

/// `[gates]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateConfig {
    /// Routing threshold: P_complex >= tau goes slow.
    pub tau: f64,
    /// Per-frame budget from dispatch to decision, milliseconds.
    pub deadline_ms: u64,
    /// Run the fast decoder on every frame, so its answer is ready as a fallback.
    pub speculative_fast: bool,
    /// Fallback policy of the validation and deadline gates.
    pub fallback: FallbackPolicy,
    /// Frames dispatched and not yet decided, at most (1: one frame at a time).
    pub frames_in_flight: usize,
}

impl Default for GateConfig {
    fn default() -> Self {
        GateConfig {
            tau: 0.70,
            deadline_ms: 5000,
            speculative_fast: true,
            fallback: FallbackPolicy::Chain,
            frames_in_flight: 1,
        }
    }
}

/// `[stages.<name>]`: where a process runs and how it is scheduled, applied by the process
/// itself at start (before its model is loaded). A setting the OS refuses fails the start
/// with the reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StagePlacement {
    /// CPUs the process may run on (`sched_setaffinity`); empty: all.
    #[serde(default)]
    pub cpus: Vec<usize>,
    /// Scheduling policy and priority: `other`, `batch`, `idle`, `fifo:<1-99>` or
    /// `rr:<1-99>` (`sched_setscheduler`; real-time needs CAP_SYS_NICE or RLIMIT_RTPRIO).
    pub sched: Option<String>,
}

impl PipelineConfig {
    /// Reads and checks a config file; relative paths in it are taken from its folder.
    pub fn from_file(path: &Path) -> Result<PipelineConfig, PipelineError> {
        let text = dualpath_qwen3vl::file::read_regular_text(path, CONFIG_MAX_BYTES)
            .map_err(|e| PipelineError::Config(format!("cannot read {}: {e}", path.display())))?;
        let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_toml(&text, &base).map_err(|e| match e {
            PipelineError::Config(m) => PipelineError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Parses config text; relative paths are taken from `base_dir`.
    pub fn from_toml(text: &str, base_dir: &Path) -> Result<PipelineConfig, PipelineError> {
        let mut cfg: PipelineConfig =
            toml::from_str(text).map_err(|e| PipelineError::Config(e.to_string()))?;
        cfg.base_dir = base_dir.to_path_buf();
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks value ranges; the message names the key.
    pub fn validate(&self) -> Result<(), PipelineError> {
        let ensure = |ok: bool, m: String| if ok { Ok(()) } else { Err(PipelineError::Config(m)) };
        let (g, d, s, p) = (&self.gates, &self.decoder, &self.supervisor, &self.preprocess);
        ensure(
            g.tau.is_finite() && (0.0..=1.0).contains(&g.tau),
            format!("gates.tau = {} is outside [0, 1]", g.tau),
        )?;
        let within = |key: &str, v: u64, lo: u64, hi: u64| {
            ensure((lo..=hi).contains(&v), format!("{key} = {v} is outside {lo}..={hi}"))
        };
        within("gates.deadline_ms", g.deadline_ms, 1, HOUR_MS)?;
        ensure(
            (1..=8).contains(&g.frames_in_flight),
            format!("gates.frames_in_flight = {} is outside 1..=8", g.frames_in_flight),
        )?;
        ensure(
            d.fast_max_new_tokens > 0 && d.slow_max_new_tokens > 0,
            "decoder.fast_max_new_tokens and decoder.slow_max_new_tokens must be positive".into(),
        )?;
        within("decoder.slow_samples", d.slow_samples as u64, 1, 32)?;
        ensure(
            d.slow_temperature.is_finite() && d.slow_temperature > 0.0 && d.slow_temperature <= 4.0,
            format!("decoder.slow_temperature = {} is outside (0, 4]", d.slow_temperature),
        )?;
        ensure(
            d.slow_top_p.is_finite() && d.slow_top_p > 0.0 && d.slow_top_p <= 1.0,
            format!("decoder.slow_top_p = {} is outside (0, 1]", d.slow_top_p),
        )?;
        if let Some(n) = d.max_context_tokens {
            let most = d.fast_max_new_tokens.max(d.slow_max_new_tokens);
            ensure(
                n > most && n <= 1 << 20,
                format!("decoder.max_context_tokens = {n} must exceed the answer budget ({most}) and be at most {}", 1 << 20),
            )?;
        }
        // More threads than CPUs only queue behind each other; a huge count starves every
        // stage past its deadline. 0 leaves candle's default (every CPU).
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        ensure(
            self.compute.threads <= cpus,
            format!(
                "compute.threads = {} is more than this machine's {cpus} CPUs (0: all of them)",
                self.compute.threads
            ),
        )?;
        within("supervisor.heartbeat_interval_ms", s.heartbeat_interval_ms, 1, MINUTE_MS)?;
        within("supervisor.heartbeat_timeout_ms", s.heartbeat_timeout_ms, 1, 10 * MINUTE_MS)?;
        within("supervisor.startup_timeout_ms", s.startup_timeout_ms, 1, HOUR_MS)?;
        within("supervisor.stop_grace_ms", s.stop_grace_ms, 0, 10 * MINUTE_MS)?;
        within("supervisor.backoff_initial_ms", s.backoff_initial_ms, 0, MINUTE_MS)?;
        within("supervisor.backoff_max_ms", s.backoff_max_ms, 0, 10 * MINUTE_MS)?;
        within("supervisor.restart_period_s", s.restart_period_s, 1, 24 * 3600)?;
        within("supervisor.restart_intensity", s.restart_intensity.into(), 0, 1000)?;
        ensure(
            s.heartbeat_timeout_ms > s.heartbeat_interval_ms,
            format!(
                "supervisor.heartbeat_timeout_ms ({}) must exceed supervisor.heartbeat_interval_ms ({})",
                s.heartbeat_timeout_ms, s.heartbeat_interval_ms
            ),
        )?;
        ensure(
            s.backoff_max_ms >= s.backoff_initial_ms,
            "supervisor.backoff_max_ms must be >= supervisor.backoff_initial_ms".into(),
        )?;
        use dualpath_qwen3vl::preprocess::{INPUT_BYTES_CEILING, INPUT_PIXEL_CEILING, RESIZE_PIXEL_CEILING};
        for (key, v) in [("preprocess.min_pixels", p.min_pixels), ("preprocess.max_pixels", p.max_pixels)] {
            if let Some(v) = v {
                within(key, v as u64, 1, RESIZE_PIXEL_CEILING as u64)?;
            }
        }
        if let Some(v) = p.max_input_pixels {
            within("preprocess.max_input_pixels", v, 1, INPUT_PIXEL_CEILING)?;
        }
        if let Some(v) = p.max_input_bytes {
            within("preprocess.max_input_bytes", v, 1, INPUT_BYTES_CEILING)?;
        }
        if let (Some(lo), Some(hi)) = (p.min_pixels, p.max_pixels) {
            ensure(
                lo <= hi,
                format!("preprocess.min_pixels ({lo}) is larger than preprocess.max_pixels ({hi})"),
            )?;
        }
        let e = &self.encoder;
        match e.backend {
            EncoderBackend::Onnx => ensure(
                e.onnx_model.is_some(),
                "encoder.backend = \"onnx\" needs encoder.onnx_model (the exported vision tower, docs/onnx-encoder.md)".into(),
            )?,
            EncoderBackend::Candle => ensure(
                e.onnx_model.is_none() && e.ort_dylib.is_none(),
                "encoder.onnx_model and encoder.ort_dylib are read only with encoder.backend = \"onnx\"; the backend is \"candle\"".into(),
            )?,
        }
        ensure(
            s.stages == StageLaunch::Spawn || s.key_file.is_some(),
            "supervisor.stages = \"external\" needs supervisor.key_file (the key the stage units read)"
                .into(),
        )?;
        let v = &self.serve;
        dualpath_tensorbus::InstanceId::new(&v.instance)
            .map_err(|e| PipelineError::Config(format!("serve.instance: {e}")))?;
        within("serve.queue_depth", v.queue_depth as u64, 1, dualpath_tensorbus::FRAME_BUFFER as u64 - 2)?;
        within("serve.summary_every_s", v.summary_every_s, 1, 24 * 3600)?;
        within("serve.max_frame_bytes", v.max_frame_bytes as u64, 1, 1 << 30)?;
        for (name, placement) in &self.stages {
            if dualpath_tensorbus::StageId::from_name(name).is_none() {
                return Err(PipelineError::Config(format!(
                    "[stages.{name}]: no such stage (preprocess, encoder, arbiter, fast-decoder, slow-decoder, supervisor)"
                )));
            }
            crate::placement::checked(name, placement)?;
        }
        for (i, f) in self.faults.iter().enumerate() {
            f.validate().map_err(|m| PipelineError::Config(format!("faults[{i}]: {m}")))?;
        }
        Ok(())
    }

    /// A path of the config, resolved against [`PipelineConfig::base_dir`].
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base_dir.join(p)
        }
    }

    /// The planner folder, resolved.
    pub fn planner_dir(&self) -> PathBuf {
        self.resolve(&self.models.planner)
    }

    /// The Arbiter folder, resolved.
    pub fn arbiter_dir(&self) -> PathBuf {
        self.resolve(&self.models.arbiter)
    }

    /// The ONNX vision tower, resolved, when `encoder.backend = "onnx"`.
    pub fn onnx_model(&self) -> Option<PathBuf> {
        match self.encoder.backend {
            EncoderBackend::Onnx => self.encoder.onnx_model.as_deref().map(|p| self.resolve(p)),
            EncoderBackend::Candle => None,
        }
    }

    /// Checks that the two model folders fit each other, from their `config.json` files alone
    /// (no weights are read): the Arbiter must read maps as wide as the planner's vision
    /// tower writes. Both run modes call it before any stage loads, so a tiny Arbiter beside
    /// a wider planner fails the run at startup instead of every frame. An ONNX encoder's
    /// file must exist; its graph is checked against the planner when the stage loads it.
    pub fn check_models(&self) -> Result<(), PipelineError> {
        if let Some(onnx) = self.onnx_model() {
            if !onnx.is_file() {
                return Err(PipelineError::Config(format!(
                    "encoder.onnx_model: {} is not a file (export one with scripts/export_vision_onnx.py)",
                    onnx.display()
                )));
            }
        }
        let (planner, arbiter) =
            (self.planner_dir().join("config.json"), self.arbiter_dir().join("config.json"));
        let writes = dualpath_qwen3vl::Qwen3VLConfig::from_file(&planner)?.vision_config.out_hidden_size;
        let reads = dualpath_arbiter::ArbiterConfig::from_file(&arbiter)
            .map_err(|e| PipelineError::Model(format!("cannot read the Arbiter's config: {e}")))?
            .feature_dim;
        if reads != writes {
            return Err(PipelineError::Config(format!(
                "the Arbiter ({}) reads maps of width {reads} but the planner's vision tower ({}) writes {writes}",
                arbiter.display(),
                planner.display()
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = "[models]\nplanner = \"p\"\narbiter = \"a\"\n";

    #[test]
    fn compute_threads_are_bounded_by_the_cpus() {
        let cpus = std::thread::available_parallelism().unwrap().get();
        let c =
            |n: usize| PipelineConfig::from_toml(&format!("{MIN}[compute]\nthreads = {n}\n"), Path::new("."));
        assert!(c(cpus).is_ok());
        let e = c(100_000).unwrap_err().to_string();
        assert!(e.contains("compute.threads = 100000 is more than this machine's"), "{e}");
    }

    #[test]
    fn defaults_and_relative_paths() {
        let c = PipelineConfig::from_toml(MIN, Path::new("/etc/dp")).unwrap();
        assert_eq!(c.gates.tau, 0.70);
        assert!(c.gates.speculative_fast);
        assert_eq!(c.planner_dir(), PathBuf::from("/etc/dp/p"));
        assert!(c.faults.is_empty());
    }

    #[test]
    fn the_stages_spin_limit_is_the_configured_one_else_the_inherited_one_else_zero() {
        let c = PipelineConfig::from_toml(MIN, Path::new(".")).unwrap();
        assert_eq!(c.compute.spin_limit, None);
        assert_eq!(c.compute.stage_spin_limit(None), Some(0));
        assert_eq!(c.compute.stage_spin_limit(Some("9000")), None, "the supervisor's own value is inherited");
        let c = PipelineConfig::from_toml(
            &format!("{MIN}[compute]\nthreads = 2\nspin_limit = 500\n"),
            Path::new("."),
        )
        .unwrap();
        assert_eq!(c.compute.stage_spin_limit(None), Some(500));
        assert_eq!(c.compute.stage_spin_limit(Some("9000")), Some(500));
        let env = |c: &PipelineConfig, inherited| c.compute.stage_env(inherited);
        let (threads, spin) = (ComputeConfig::ENV, ComputeConfig::SPIN_ENV);
        assert_eq!(env(&c, Some("9000")), [(threads, "2".to_string()), (spin, "500".to_string())]);
        let c = PipelineConfig::from_toml(MIN, Path::new(".")).unwrap();
        assert_eq!(env(&c, None), [(spin, "0".to_string())], "threads = 0 leaves candle's default");
        assert_eq!(env(&c, Some("9000")), [], "nothing over what is inherited");
        let e = PipelineConfig::from_toml(&format!("{MIN}[compute]\nspin_limit = -1\n"), Path::new("."))
            .unwrap_err();
        assert!(e.to_string().contains("spin_limit"), "{e}");
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = PipelineConfig::from_toml(&format!("{MIN}[gates]\ntau = 1.5\n"), Path::new(".")).unwrap_err();
        assert!(e.to_string().contains("gates.tau"), "{e}");
        let e = PipelineConfig::from_toml(&format!("{MIN}[gates]\ntua = 0.5\n"), Path::new(".")).unwrap_err();
        assert!(e.to_string().contains("tua"), "{e}");
        let e = PipelineConfig::from_toml(
            &format!("{MIN}[supervisor]\nheartbeat_interval_ms = 500\nheartbeat_timeout_ms = 400\n"),
            Path::new("."),
        )
        .unwrap_err();
        assert!(e.to_string().contains("heartbeat_timeout_ms"), "{e}");
        let e = PipelineConfig::from_toml(
            &format!("{MIN}[[faults]]\nstage = \"arbiter\"\nkind = \"garbage\"\nframe = 1\n"),
            Path::new("."),
        )
        .unwrap_err();
        assert!(e.to_string().contains("faults[0]"), "{e}");
    }

    #[test]
    fn durations_and_pixel_budgets_are_bounded() {
        for (section, key, value) in [
            ("supervisor", "backoff_initial_ms", "18446744073709551615"),
            ("supervisor", "backoff_max_ms", "18446744073709551615"),
            ("supervisor", "startup_timeout_ms", "18446744073709551615"),
            ("supervisor", "restart_period_s", "18446744073709551615"),
            ("gates", "deadline_ms", "18446744073709551615"),
            ("preprocess", "min_pixels", "4000000000"),
            ("preprocess", "max_pixels", "4000000000"),
            ("preprocess", "max_input_pixels", "4000000000000"),
            ("preprocess", "max_input_bytes", "0"),
        ] {
            let text = format!("{MIN}[{section}]\n{key} = {value}\n");
            let e = PipelineConfig::from_toml(&text, Path::new(".")).unwrap_err();
            assert!(e.to_string().contains(&format!("{section}.{key}")), "{key}: {e}");
        }
    }

    #[test]
    fn the_onnx_encoder_needs_its_file_and_the_candle_one_refuses_onnx_keys() {
        let c = PipelineConfig::from_toml(MIN, Path::new("/etc/dp")).unwrap();
        assert_eq!((c.encoder.backend, c.onnx_model()), (EncoderBackend::Candle, None));
        for b in [EncoderBackend::Candle, EncoderBackend::Onnx] {
            let text = format!("{MIN}[encoder]\nbackend = \"{}\"\nonnx_model = \"v.onnx\"\n", b.name());
            let parsed = toml::from_str::<PipelineConfig>(&text).unwrap().encoder.backend;
            assert_eq!(parsed, b, "the summary's name is the config's spelling");
        }
        let onnx = format!("{MIN}[encoder]\nbackend = \"onnx\"\nonnx_model = \"v.onnx\"\n");
        let c = PipelineConfig::from_toml(&onnx, Path::new("/etc/dp")).unwrap();
        assert_eq!(c.onnx_model(), Some(PathBuf::from("/etc/dp/v.onnx")));
        let e = c.check_models().unwrap_err().to_string();
        assert!(e.contains("encoder.onnx_model: /etc/dp/v.onnx is not a file"), "{e}");
        for (body, key) in [
            ("backend = \"onnx\"\n", "needs encoder.onnx_model"),
            ("onnx_model = \"v.onnx\"\n", "backend is \"candle\""),
            ("ort_dylib = \"libonnxruntime.so\"\n", "backend is \"candle\""),
            ("backend = \"tensorrt\"\n", "unknown variant `tensorrt`"),
        ] {
            let e = PipelineConfig::from_toml(&format!("{MIN}[encoder]\n{body}"), Path::new("."));
            let e = e.unwrap_err().to_string();
            assert!(e.contains(key), "{body}: {e}");
        }
    }

    #[test]
    fn slow_samples_and_their_sampling_are_bounded() {
        let c = PipelineConfig::from_toml(MIN, Path::new(".")).unwrap();
        assert_eq!(c.decoder.slow_samples, 1, "greedy unless asked");
        for (body, key) in [
            ("slow_samples = 0", "decoder.slow_samples = 0 is outside 1..=32"),
            ("slow_samples = 33", "decoder.slow_samples = 33 is outside 1..=32"),
            ("slow_temperature = 0.0", "decoder.slow_temperature = 0 is outside (0, 4]"),
            ("slow_temperature = nan", "decoder.slow_temperature = NaN"),
            ("slow_top_p = 1.5", "decoder.slow_top_p = 1.5 is outside (0, 1]"),
        ] {
            let e = PipelineConfig::from_toml(&format!("{MIN}[decoder]\n{body}\n"), Path::new("."));
            let e = e.unwrap_err().to_string();
            assert!(e.contains(key), "{body}: {e}");
        }
        let ok = "[decoder]\nslow_samples = 8\nslow_temperature = 0.7\nslow_top_p = 1.0\n";
        assert_eq!(
            PipelineConfig::from_toml(&format!("{MIN}{ok}"), Path::new(".")).unwrap().decoder.slow_samples,
            8
        );
    }

    #[test]
    fn a_config_that_is_not_a_regular_file_is_refused() {
        let e = PipelineConfig::from_file(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
    }
}
