//! The supervisor: starts the stage processes, watches them, restarts them, applies the
//! gates and writes exactly one decision per frame, in input order.
//!
//! Supervision follows OTP's one_for_one strategy with AUTOSAR PHM's alive supervision:
//!
//! * A stage is **dead** when `waitpid` reaps it (crash, abort, exit) and **hung** when its
//!   heartbeats stop for `heartbeat_timeout_ms` after it was ready; a hung stage is
//!   SIGKILLed and reaped. Either way the frames it held lose it (the ledger decides them
//!   `stage_down:<stage>`), dead iceoryx2 nodes are cleaned, and a restart is scheduled after
//!   a backoff (`backoff_initial_ms`, doubling, at most `backoff_max_ms`).
//! * At most `restart_intensity` restarts per stage within `restart_period_s`; past the bound
//!   the stage stays down and every frame that needs it is decided `stage_down:<stage>`.
//! * While a stage is starting or restarting no new frame is dispatched (frames in flight
//!   are decided as the ledger says); the run never stops because a stage failed.
//!
//! The parts, a file each: [`procs`] is the process table and the restart policy (pure,
//! unit-tested); `children` starts, reaps, kills and restarts the stage processes (which
//! process serves which stage: `Process`); `event_loop` waits, reads every message into the
//! ledger, dispatches and decides; `ports` are the supervisor's topics; `summary` what a run
//! adds to its summary. This file is the entry points ([`run`] for a replay, [`run_live`]
//! for camera frames) and what they set up. [`crate::run::RunRecorder`] is the setup and
//! summary shared with the monolithic runner.
//!
//! Waiting is on the iceoryx2 events of every answer, report and heartbeat topic, bounded by
//! the next frame deadline, the next heartbeat deadline, the next restart and a 25 ms child
//! reaping tick.

mod children;
mod event_loop;
mod ports;
pub mod procs;
mod summary;

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::process::Child;
use std::time::Duration;

use dualpath_tensorbus::{purge_instance, Bus, BusOptions, InstanceId, RunKey, RunSession, StageId};

use crate::camera::CameraFeed;
use crate::config::{DecoderLayout, PipelineConfig, StageLaunch};
use crate::decision::Decision;
use crate::fault::FaultSpec;
use crate::notify::Notifier;
use crate::report::RunSummary;
use crate::run::{RunOptions, RunRecorder};
use crate::scene::{read_scenes, Frame};
use crate::signal;
use crate::PipelineError;
use children::Process;
use ports::Ports;
use procs::{ProcessTable, RestartPolicy};
use summary::Copied;

/// How often children are reaped when nothing else wakes the supervisor.
const REAP_TICK: Duration = Duration::from_millis(25);

/// The binary of the shared decoder process (`[decoder] layout = "shared"`), which serves
/// both decoder roles: `dualpath-decoder`.
pub const SHARED_DECODER: &str = "decoder";

/// The folder of the stage binaries: `supervisor.bin_dir`, else the running executable's.
pub fn bin_dir(config: &PipelineConfig) -> Result<PathBuf, PipelineError> {
    if let Some(d) = &config.supervisor.bin_dir {
        return Ok(config.resolve(d));
    }
    let exe = std::env::current_exe()
        .map_err(|error| PipelineError::Os { what: "cannot locate the running executable".into(), error })?;
    Ok(exe.parent().map(Path::to_path_buf).unwrap_or_default())
}

/// Where a run's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Source {
    /// A replay folder's `scenes.jsonl`.
    Replay,
    /// Camera frames from clients (`dualpath serve`); the preprocess stage reads them too.
    Camera,
}

/// The supervisor of one run.
struct Supervisor<'a, 's> {
    config: &'a PipelineConfig,
    config_path: PathBuf,
    instance: InstanceId,
    bin_dir: PathBuf,
    logs: Option<PathBuf>,
    table: ProcessTable,
    /// The processes this supervisor started, by the process (one for both decoder roles
    /// under the shared layout).
    children: BTreeMap<Process, Child>,
    recorder: RunRecorder<'s>,
    copied: BTreeMap<StageId, Copied>,
    /// The run's key: every message of the instance is signed with it, and each stage gets it
    /// on an inherited pipe.
    key: RunKey,
    source: Source,
    /// Who starts the stages: this supervisor, or a service manager (then the supervisor
    /// neither spawns, kills nor stops them, and leaves their files alone).
    launch: StageLaunch,
    /// Whether both decoder roles share one process.
    layout: DecoderLayout,
    /// systemd's notification socket, when started by a `Type=notify` unit.
    notify: Notifier,
    /// The output folder.
    out: PathBuf,
    /// The stage past its restart bound that ends a serving run (`serve.exit_on_stage_down`).
    given_up_on: Option<StageId>,
}

/// A run's frames, as the event loop takes them.
enum Feed<'s> {
    /// A replay folder's frames, in order.
    Replay(VecDeque<&'s Frame>),
    /// Camera frames from clients, until a stop signal.
    Camera(Box<CameraFeed>),
}

impl Feed<'_> {
    /// Completes a decision being emitted: a camera frame's is stamped and published.
    fn publish(&mut self, d: &mut Decision) {
        if let Feed::Camera(camera) = self {
            camera.publish(d);
        }
    }

    /// Whether a frame waits to be dispatched.
    fn has_waiting(&self) -> bool {
        match self {
            Feed::Replay(queue) => !queue.is_empty(),
            Feed::Camera(camera) => camera.waiting() > 0,
        }
    }

    /// Numbered camera frames never read (`None` for a replay).
    fn lost_before_read(&self) -> Option<u64> {
        match self {
            Feed::Camera(camera) => Some(camera.lost_before_read),
            Feed::Replay(_) => None,
        }
    }

    /// Camera frames received so far (`None` for a replay).
    fn received(&self) -> Option<u64> {
        match self {
            Feed::Camera(camera) => Some(camera.received),
            Feed::Replay(_) => None,
        }
    }
}

/// Runs the replay through the stage processes. `config_path` is handed to the stages;
/// `on_decision` sees each decision as it is written, with the frame total.
pub fn run(
    config: &PipelineConfig,
    config_path: &Path,
    opts: &RunOptions,
    on_decision: &mut dyn FnMut(&Decision, usize),
) -> Result<RunSummary, PipelineError> {
    signal::install_stop_handlers()?;
    let scenes = read_scenes(&opts.scenes, opts.images)?;
    let bin_dir = preflight(config)?;
    let recorder = RunRecorder::new("pipeline", "supervisor", config, opts, &scenes)?;
    let plan = RunPlan {
        config,
        config_path,
        bin_dir,
        out: &opts.out,
        instance: InstanceId::unique("run"),
        recorder,
        source: Source::Replay,
    };
    run_instance(plan, on_decision, &mut |_| {})
}

/// What a serving run (`dualpath serve`) was asked to do.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Output folder: `decisions.jsonl`, `summary.json` (rewritten as it goes), `serve.json`
    /// (the connection file), `logs/`.
    pub out: PathBuf,
    /// The instance to serve (`serve.instance` of the config unless given).
    pub instance: Option<String>,
    /// Faults added to the config's; a fault's frame is the pipeline frame id, frames counted
    /// from 0 in the order they are admitted.
    pub faults: Vec<FaultSpec>,
}

/// What a serving supervisor tells its caller as it starts.
#[derive(Debug, Clone)]
pub struct Ready {
    /// The instance served.
    pub instance: String,
    /// `dualpath/<instance>/frames`.
    pub frames: String,
    /// `dualpath/<instance>/decisions`.
    pub decisions: String,
    /// The connection file written for clients.
    pub connection_file: PathBuf,
}

/// Serves camera frames from the instance's `frames` service through the stage processes
/// until SIGTERM or SIGINT: the same supervisor, gates, deadline, faults and profile as
/// [`run`], fed by clients instead of a folder. `on_ready` is called once every stage is up
/// and the services exist; `on_decision` sees each decision.
pub fn run_live(
    config: &PipelineConfig,
    config_path: &Path,
    opts: &ServeOptions,
    on_ready: &mut dyn FnMut(&Ready),
    on_decision: &mut dyn FnMut(&Decision, usize),
) -> Result<RunSummary, PipelineError> {
    signal::install_stop_handlers()?;
    // The preprocess stage holds every frame the supervisor may still dispatch: those in
    // flight and those waiting.
    let waiting = match config.serve.stale {
        crate::config::StalePolicy::Latest => 1,
        crate::config::StalePolicy::Queue => config.serve.queue_depth,
    };
    let held = dualpath_tensorbus::FRAME_BUFFER - 1;
    if config.gates.frames_in_flight + waiting > held {
        return Err(PipelineError::Config(format!(
            "gates.frames_in_flight ({}) + waiting frames ({waiting}, serve.stale/queue_depth) is over the {held} frames the preprocess stage holds",
            config.gates.frames_in_flight
        )));
    }
    let bin_dir = preflight(config)?;
    let name = opts.instance.clone().unwrap_or_else(|| config.serve.instance.clone());
    let instance = InstanceId::new(&name)?;
    let options = config.supervisor.bus_options();
    // A fixed instance name outlives a crashed server: refuse one that is still served, and
    // clear what a dead one left (all of it, unless stages started by a service manager are
    // up: their nodes are the instance's too).
    let alive = alive_nodes(&instance, &options)?;
    if let Some(sup) = alive.iter().find(|n| n.starts_with("dualpath-supervisor ")) {
        return Err(PipelineError::Run(format!(
            "instance `{instance}` is already served ({sup}); stop it first or serve another --instance"
        )));
    }
    if alive.is_empty() {
        purge_instance(&instance, &options)?;
    }
    let recorder = RunRecorder::serving(config, &opts.out, &opts.faults)?;
    let plan =
        RunPlan { config, config_path, bin_dir, out: &opts.out, instance, recorder, source: Source::Camera };
    run_instance(plan, on_decision, on_ready)
}

/// The alive nodes of an instance but this process's, as `<name> pid <pid>`; dead ones are
/// cleaned.
fn alive_nodes(instance: &InstanceId, options: &BusOptions) -> Result<Vec<String>, PipelineError> {
    let probe = Bus::open(
        instance,
        StageId::Supervisor,
        BusOptions { node_name: Some("dualpath-probe".into()), ..options.clone() },
    )?;
    let me = std::process::id() as i32;
    let alive: Vec<String> = probe
        .list_nodes()?
        .into_iter()
        .filter(|n| n.alive && n.pid != Some(me))
        .map(|n| format!("{} pid {}", n.name.unwrap_or_default(), n.pid.unwrap_or(0)))
        .collect();
    probe.cleanup_dead_nodes();
    Ok(alive)
}

/// What must hold before any output is written: the supervisor's own placement applies, the
/// models load and the stage binaries exist (unless a service manager starts the stages).
/// Returns the binaries' folder.
fn preflight(config: &PipelineConfig) -> Result<PathBuf, PipelineError> {
    crate::placement::apply_for(config, StageId::Supervisor.name())?;
    config.check_models()?;
    let bin_dir = bin_dir(config)?;
    if config.supervisor.stages == StageLaunch::Spawn {
        let processes: BTreeSet<Process> =
            StageId::WORKERS.into_iter().map(|s| Process::of(s, config.decoder.layout)).collect();
        if let Some(bin) = processes.into_iter().map(|p| p.binary(&bin_dir)).find(|b| !b.is_file()) {
            return Err(PipelineError::Run(format!(
                "stage binary {} is missing: build the stages with `cargo build --release` (or set supervisor.bin_dir)",
                bin.display()
            )));
        }
    }
    Ok(bin_dir)
}

/// One run of an instance, as [`run`] and [`run_live`] set it up.
struct RunPlan<'a, 's> {
    config: &'a PipelineConfig,
    /// Handed to the stages.
    config_path: &'a Path,
    bin_dir: PathBuf,
    out: &'a Path,
    instance: InstanceId,
    recorder: RunRecorder<'s>,
    source: Source,
}

/// One run of the instance: start the stages, serve the input, stop, clean up, summarise.
fn run_instance(
    plan: RunPlan<'_, '_>,
    on_decision: &mut dyn FnMut(&Decision, usize),
    on_ready: &mut dyn FnMut(&Ready),
) -> Result<RunSummary, PipelineError> {
    let RunPlan { config, config_path, bin_dir, out, instance, recorder, source } = plan;
    let logs = config.supervisor.stage_logs.then(|| out.join("logs"));
    if let Some(l) = &logs {
        std::fs::create_dir_all(l).map_err(PipelineError::os("cannot create", l))?;
    }
    let launch = config.supervisor.stages;
    let key = match (&config.supervisor.key_file, launch) {
        (Some(file), StageLaunch::External) => RunKey::read_from_file(&config.resolve(file))?,
        _ => RunKey::generate()?,
    };
    // A key file outlives this run: bind every message to the run (dualpath_tensorbus::session).
    let session = match launch {
        StageLaunch::External => Some(RunSession::begin()?),
        StageLaunch::Spawn => None,
    };
    let options = BusOptions { key: Some(key.clone()), session, ..config.supervisor.bus_options() };
    let mut sup = Supervisor {
        config,
        config_path: std::path::absolute(config_path).unwrap_or_else(|_| config_path.to_path_buf()),
        instance: instance.clone(),
        bin_dir,
        logs,
        table: ProcessTable::new(&StageId::WORKERS, RestartPolicy::from_config(&config.supervisor)),
        children: BTreeMap::new(),
        recorder,
        copied: BTreeMap::new(),
        key,
        source,
        launch,
        layout: config.decoder.layout,
        given_up_on: None,
        notify: Notifier::from_env(),
        out: out.to_path_buf(),
    };
    let (result, rejected) = {
        let bus = Bus::open(&instance, StageId::Supervisor, options.clone())?;
        let mut ports = Ports::open(&bus, Duration::from_millis(config.supervisor.heartbeat_interval_ms))?;
        let outcome = (|| {
            let feed = match source {
                Source::Camera => Feed::Camera(Box::new(CameraFeed::open(
                    bus.node(),
                    &instance,
                    &config.serve,
                    config.gates.deadline_ms,
                )?)),
                Source::Replay => Feed::Replay(sup.recorder.frames.iter().copied().collect()),
            };
            sup.event_loop(&mut ports, feed, on_decision, on_ready)
        })();
        sup.notify.send("STOPPING=1");
        sup.shutdown(&bus, &ports);
        let rejected = ports.rejected();
        // Ports before their node.
        drop(ports);
        (outcome, rejected)
    };
    // Every node of the instance is gone: remove whatever file is left (external stages
    // live on, and their files with them).
    if launch == StageLaunch::Spawn {
        if let Err(e) = purge_instance(&instance, &options) {
            tracing::warn!(error = %e, "could not purge the instance's files");
        }
    }
    let served = result?;
    sup.recorder.write_trace()?;
    Ok(sup.summary(&served, rejected))
}

fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}
