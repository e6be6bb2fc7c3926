//! `[compute]`: the thread pools of every process of a run.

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
