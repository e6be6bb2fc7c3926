//! `[compute]`: where each model stage runs, in what precision, and the thread pools of
//! every process of a run.

use dualpath_qwen3vl::{DeviceSpec, Precision, TextWeights};
use serde::Deserialize;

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
    /// Where the model stages run: `"cpu"` (the default), `"cuda"` or `"cuda:N"`. Preprocessing
    /// is always on the CPU. A CUDA device needs a CUDA build (scripts/build-cuda.sh); each
    /// stage opens its device at start-up and fails there, naming what is missing.
    pub device: DeviceSpec,
    /// The encoder's device, over `device`.
    pub encoder_device: Option<DeviceSpec>,
    /// The Arbiter's device, over `device`.
    pub arbiter_device: Option<DeviceSpec>,
    /// The fast and slow decoders' device, over `device` (one for both: with
    /// `[decoder] layout = "shared"` they are one process).
    pub decoder_device: Option<DeviceSpec>,
    /// The precision of the planner's vision tower and text decoder: `"f32"` (the default),
    /// `"bf16"` or `"f16"`. The Arbiter runs f32 on the maps it reads, whatever this is.
    pub dtype: Precision,
    /// The text decoder's linear layers: `"dense"` (the default), or block-quantized
    /// `"q8_0"` / `"q4k"`, which read 3.8x / 7.1x fewer bytes per token than f32.
    pub text_weights: TextWeights,
}

impl ComputeConfig {
    /// The encoder's device.
    pub fn encoder_device(&self) -> DeviceSpec {
        self.encoder_device.unwrap_or(self.device)
    }

    /// The Arbiter's device.
    pub fn arbiter_device(&self) -> DeviceSpec {
        self.arbiter_device.unwrap_or(self.device)
    }

    /// The decoders' device.
    pub fn decoder_device(&self) -> DeviceSpec {
        self.decoder_device.unwrap_or(self.device)
    }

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
