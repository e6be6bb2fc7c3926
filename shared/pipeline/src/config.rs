//! The run configuration (`configs/default.toml`): models, preprocessing budget, gates,
//! supervision policy and fault injection. Every key is documented in `docs/pipeline.md`;
//! unknown keys are errors, so a typo never silently falls back to a default.

use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::fault::FaultSpec;
use crate::PipelineError;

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

/// `[compute]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ComputeConfig {
    /// candle CPU threads per process (`RAYON_NUM_THREADS` of every stage process, and of the
    /// monolithic process); 0 leaves the library default (every core). Small models run faster
    /// on one thread per process (docs/PERFORMANCE.md).
    pub threads: usize,
    /// How many times candle's pool workers spin for the next op before they sleep
    /// (`CANDLE_BARRIER_POOL_SPIN_LIMIT`; it matters only above 1 thread). Unset, the stages
    /// the supervisor starts get 0 unless its own environment sets the variable: they share
    /// the cores, and with 2 threads on 2 cores candle's 25,000 spins more than doubled the
    /// replay's p95 latency (docs/PERFORMANCE.md). The monolithic process keeps candle's
    /// default then: nothing else runs beside it.
    pub spin_limit: Option<u32>,
}

impl ComputeConfig {
    /// The environment variable that carries [`ComputeConfig::threads`] to candle and rayon.
    pub const ENV: &'static str = "RAYON_NUM_THREADS";
    /// The environment variable that carries [`ComputeConfig::spin_limit`] to candle.
    pub const SPIN_ENV: &'static str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";

    /// The spin limit a stage process is given: the configured one; else nothing when
    /// `inherited` (the supervisor's own `CANDLE_BARRIER_POOL_SPIN_LIMIT`) is set, so the
    /// stage inherits it; else 0.
    pub fn stage_spin_limit(&self, inherited: Option<&str>) -> Option<u32> {
        match (self.spin_limit, inherited) {
            (Some(v), _) => Some(v),
            (None, Some(_)) => None,
            (None, None) => Some(0),
        }
    }

    /// The variables a stage process runs with, over those of the environment it starts
    /// from (`inherited_spin` is that environment's spin limit): the thread count unless it
    /// is 0, and the [`stage_spin_limit`](Self::stage_spin_limit). The supervisor gives them to
    /// the stages it starts, and a stage applies them itself, so one started by a service
    /// manager runs the same.
    pub fn stage_env(&self, inherited_spin: Option<&str>) -> Vec<(&'static str, String)> {
        let threads = (self.threads > 0).then(|| (Self::ENV, self.threads.to_string()));
        let spin = self.stage_spin_limit(inherited_spin).map(|v| (Self::SPIN_ENV, v.to_string()));
        threads.into_iter().chain(spin).collect()
    }
}

/// `[supervisor]`: the restart and health policy (OTP's intensity/period, AUTOSAR PHM's alive
/// supervision by heartbeats).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    /// How often a stage heartbeats, milliseconds.
    pub heartbeat_interval_ms: u64,
    /// A stage silent this long is hung: killed and restarted. Must exceed the interval.
    pub heartbeat_timeout_ms: u64,
    /// Time a starting stage has to load its model and report ready.
    pub startup_timeout_ms: u64,
    /// Restarts allowed per stage within `restart_period_s` (OTP intensity); one more and the
    /// stage stays down.
    pub restart_intensity: u32,
    /// The sliding window of the restart bound, seconds (OTP period).
    pub restart_period_s: u64,
    /// Delay before the first restart; doubled per restart in the window.
    pub backoff_initial_ms: u64,
    /// Upper bound of the backoff.
    pub backoff_max_ms: u64,
    /// Time a stage has to exit after SIGTERM before it is killed.
    pub stop_grace_ms: u64,
    /// Folder of the stage binaries (`dualpath-<stage>`); default: the running executable's.
    pub bin_dir: Option<PathBuf>,
    /// Write each stage's stderr to `<out>/logs/<stage>.<n>.log` (else inherit the terminal).
    pub stage_logs: bool,
    /// Who starts the stage processes: `spawn` (the supervisor, and it restarts them) or
    /// `external` (a service manager, one unit per stage: the supervisor waits for their
    /// heartbeats, counts a silent one as lost and waits for it to come back).
    pub stages: StageLaunch,
    /// The run key every process reads when the stages are `external` (32 bytes, mode 600).
    pub key_file: Option<PathBuf>,
}

/// Who starts the stage processes (`supervisor.stages`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageLaunch {
    /// The supervisor starts, reaps and restarts them.
    #[default]
    Spawn,
    /// A service manager does (deploy/units/); the supervisor only watches.
    External,
}

impl SupervisorConfig {
    /// Bus options of every process of a run (they must agree: iceoryx2 refuses an event
    /// service opened with another deadline).
    pub fn bus_options(&self) -> dualpath_tensorbus::BusOptions {
        dualpath_tensorbus::BusOptions {
            heartbeat_deadline: Duration::from_millis(self.heartbeat_timeout_ms),
            ..dualpath_tensorbus::BusOptions::default()
        }
    }
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        SupervisorConfig {
            heartbeat_interval_ms: 100,
            heartbeat_timeout_ms: 1500,
            startup_timeout_ms: 120_000,
            restart_intensity: 3,
            restart_period_s: 60,
            backoff_initial_ms: 100,
            backoff_max_ms: 2000,
            stop_grace_ms: 3000,
            bin_dir: None,
            stage_logs: true,
            stages: StageLaunch::Spawn,
            key_file: None,
        }
    }
}

/// What `dualpath serve` does with a frame that arrives while the pipeline is busy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StalePolicy {
    /// One frame waits; a newer one replaces it and the replaced one is answered
    /// `dropped_stale` (a vehicle wants the freshest view).
    #[default]
    Latest,
    /// Up to `serve.queue_depth` frames wait in arrival order; past that the oldest waiting
    /// one is answered `dropped_stale`.
    Queue,
}

/// `[serve]`: live serving.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    /// The instance name clients join (`dualpath/<instance>/frames`); `--instance` overrides.
    pub instance: String,
    /// Frames waiting while the pipeline is busy.
    pub stale: StalePolicy,
    /// Waiting frames under `stale = "queue"`.
    pub queue_depth: usize,
    /// How often `summary.json` is rewritten while serving, seconds.
    pub summary_every_s: u64,
    /// Put the full emitted text (the S-CoT of a slow frame) in each published decision;
    /// without it the record's `output` is left out (`decisions.jsonl` always has it).
    pub decision_text: bool,
    /// Largest frame a client may send, bytes (it sizes the client's shared memory).
    pub max_frame_bytes: usize,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            instance: "vehicle".into(),
            stale: StalePolicy::Latest,
            queue_depth: 4,
            summary_every_s: 10,
            decision_text: false,
            max_frame_bytes: 1920 * 1080 * 4,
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
        if let Some(n) = d.max_context_tokens {
            let most = d.fast_max_new_tokens.max(d.slow_max_new_tokens);
            ensure(
                n > most && n <= 1 << 20,
                format!("decoder.max_context_tokens = {n} must exceed the answer budget ({most}) and be at most {}", 1 << 20),
            )?;
        }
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
    fn a_config_that_is_not_a_regular_file_is_refused() {
        let e = PipelineConfig::from_file(Path::new("/dev/zero")).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
    }
}
