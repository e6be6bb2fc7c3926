//! `[supervisor]`: supervision and health policy, where the stage binaries are and who
//! starts them.

use std::path::PathBuf;
use std::time::Duration;

use serde::Deserialize;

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
