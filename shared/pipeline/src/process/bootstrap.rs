//! What a stage process does before it loads anything: its arguments, the run key, dying
//! with its supervisor, and the compute environment its thread pools read.

use std::path::PathBuf;

use dualpath_tensorbus::RunKey;

use crate::config::PipelineConfig;
use crate::fault::FaultSpec;
use crate::PipelineError;

/// A stage process's arguments: `--config FILE --instance ID (--key-fd FD | --key-file FILE)
/// [--live] [--fault SPEC]...` (parsed by `command_line`).
#[derive(Debug, Clone)]
pub struct StageArgs {
    /// The run config.
    pub config: PathBuf,
    /// The run to join.
    pub run: RunHandle,
    /// Faults (in addition to the config's).
    pub faults: Vec<FaultSpec>,
    /// The instance serves camera frames (`dualpath serve`): the preprocess stage reads the
    /// `frames` service too (`--live`).
    pub live: bool,
}

/// What a stage needs to join its run: the instance id (`--instance`) and where the run key
/// is: the inherited descriptor the supervisor wrote it to (`--key-fd`), or, for a stage a
/// service manager starts, the key file every process of the deployment shares
/// (`--key-file`). A stage does not start without one.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunHandle {
    /// The pipeline instance.
    pub instance: String,
    /// The key's descriptor.
    pub key_fd: Option<i32>,
    /// The key file.
    pub key_file: Option<PathBuf>,
}

impl RunHandle {
    /// Whether the key is a file every process of the deployment shares (a stage a service
    /// manager starts), which outlives supervisor runs: the stage then follows the runs
    /// announced (`process::session`). A key on a descriptor is the run's own.
    pub fn shares_key_file(&self) -> bool {
        self.key_fd.is_none() && self.key_file.is_some()
    }
}

/// The variable through which the supervisor gives the stages it starts its pid.
pub const SUPERVISOR_PID_ENV: &str = "DUALPATH_SUPERVISOR_PID";

/// Dies with the supervisor rather than linger as an orphan holding shared memory
/// (`PR_SET_PDEATHSIG`). That flag only covers a parent that dies after it is set: a
/// supervisor killed between starting this process and this call has already left it to
/// init, which `$DUALPATH_SUPERVISOR_PID` shows. (A stage a service manager starts has no
/// such variable.)
pub(crate) fn die_with_supervisor() -> Result<(), PipelineError> {
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of this process; getppid has no
    // preconditions.
    let parent = unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
        libc::getppid()
    };
    match std::env::var(SUPERVISOR_PID_ENV).ok().and_then(|p| p.parse::<i32>().ok()) {
        Some(supervisor) if supervisor != parent => Err(PipelineError::Startup(format!(
            "the supervisor (pid {supervisor}) exited before this stage started"
        ))),
        _ => Ok(()),
    }
}

/// Gives this process its config's compute settings ([`ComputeConfig::stage_env`]) before
/// any model work: rayon and candle read them when their pools start. The supervisor passes
/// the same values to the stages it starts; a stage a service manager starts gets them only
/// here, so `compute.threads` holds over a thread count in the unit's environment.
///
/// [`ComputeConfig::stage_env`]: crate::config::ComputeConfig::stage_env
pub(crate) fn apply_compute(config: &PipelineConfig) {
    use crate::config::ComputeConfig;
    let inherited = std::env::var(ComputeConfig::SPIN_ENV).ok();
    for (var, value) in config.compute.stage_env(inherited.as_deref()) {
        // Still one thread: nothing else reads the environment yet.
        std::env::set_var(var, &value);
        tracing::debug!(var, value, "compute setting");
    }
}

/// The run key, from the descriptor the supervisor wrote it to or the deployment's key file;
/// read once per process (the descriptor is consumed).
pub(crate) fn read_run_key(run: &RunHandle) -> Result<RunKey, PipelineError> {
    Ok(match (&run.key_fd, &run.key_file) {
        (Some(fd), _) => RunKey::read_from_fd(*fd)?,
        (None, Some(file)) => RunKey::read_from_file(file)?,
        (None, None) => {
            return Err(PipelineError::Config(
                "no run key: the supervisor passes it with --key-fd; a stage a service manager starts reads --key-file".into(),
            ))
        }
    })
}
