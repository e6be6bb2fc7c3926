//! The supervisor: starts the five stage processes, watches them, restarts them, applies the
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
//! The parts: [`procs`] is the process table and the restart policy (pure, unit-tested);
//! this module spawns and reaps the processes and runs the event loop, translating messages
//! into ledger events; [`crate::run::Replay`] is the setup and summary shared with the
//! monolithic runner.
//!
//! Waiting is on the iceoryx2 events of every answer, report and heartbeat topic, bounded by
//! the next frame deadline, the next heartbeat deadline, the next restart and a 25 ms child
//! reaping tick.

pub mod procs;

use std::collections::{BTreeMap, VecDeque};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    monotonic_ns, purge_instance, wait_any, Bus, BusOptions, ControlKind, ControlMessage, DecoderAnswer,
    FrameTask, HealthEvent, HealthMonitor, InstanceId, MessagePublisher, MessageSubscriber, PComplex,
    ReportStatus, RunKey, StageId, StageReport, StageState, Topic,
};

use crate::camera::CameraFeed;
use crate::config::{PipelineConfig, StageLaunch};
use crate::decision::Decision;
use crate::fault::FaultSpec;
use crate::ledger::{Answer, FrameLedger};
use crate::notify::Notifier;
use crate::report::{RunSummary, TransportSummary};
use crate::run::{RunOptions, RunRecorder};
use crate::scene::{read_scenes, Frame, FrameInput};
use crate::signal;
use crate::PipelineError;
use procs::{Beat, Health, Lost, ProcessTable, RestartPolicy};

/// How often children are reaped when nothing else wakes the supervisor.
const REAP_TICK: Duration = Duration::from_millis(25);

/// The binary of a stage: `dualpath-<stage>`.
pub fn stage_binary(bin_dir: &Path, stage: StageId) -> PathBuf {
    bin_dir.join(format!("dualpath-{}", stage.name()))
}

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

/// The supervisor of one run.
struct Supervisor<'a, 's> {
    config: &'a PipelineConfig,
    config_path: PathBuf,
    instance: InstanceId,
    bin_dir: PathBuf,
    logs: Option<PathBuf>,
    table: ProcessTable,
    children: BTreeMap<StageId, Child>,
    recorder: RunRecorder<'s>,
    copied: BTreeMap<StageId, Copied>,
    /// The run's key: every message of the instance is signed with it, and each stage gets it
    /// on an inherited pipe.
    key: RunKey,
    /// The run serves camera frames (the preprocess stage reads them too).
    live: bool,
    /// A service manager starts the stages: the supervisor neither spawns, kills nor stops
    /// them, and leaves their files alone.
    external: bool,
    /// systemd's notification socket, when started by a `Type=notify` unit.
    notify: Notifier,
    /// The output folder.
    out: PathBuf,
    /// One process serves both decoder roles (`[decoder] layout = "shared"`); it is kept in
    /// `children` under the fast decoder.
    shared_decoder: bool,
}

/// The topic a decoder answers on.
fn answer_topic(path: DecodePath) -> Topic {
    StageId::decoder(path).wiring().outputs[0]
}

/// The ports the supervisor owns (dropped before its bus).
struct Ports {
    frames: MessagePublisher<FrameTask>,
    routes: MessagePublisher<ControlMessage>,
    control: MessagePublisher<ControlMessage>,
    p_complex: MessageSubscriber<PComplex>,
    fast: MessageSubscriber<DecoderAnswer>,
    slow: MessageSubscriber<DecoderAnswer>,
    reports: Vec<MessageSubscriber<StageReport>>,
    health: HealthMonitor,
}

impl Ports {
    fn open(bus: &Bus) -> Result<Ports, PipelineError> {
        Ok(Ports {
            frames: MessagePublisher::new(bus, Topic::Tasks)?,
            routes: MessagePublisher::new(bus, Topic::Route)?,
            control: MessagePublisher::new(bus, Topic::Control)?,
            p_complex: MessageSubscriber::new(bus, Topic::PComplex)?,
            fast: MessageSubscriber::new(bus, answer_topic(DecodePath::Fast))?,
            slow: MessageSubscriber::new(bus, answer_topic(DecodePath::Slow))?,
            reports: StageId::WORKERS
                .iter()
                .map(|s| MessageSubscriber::new(bus, Topic::Report(*s)))
                .collect::<Result<_, _>>()?,
            health: HealthMonitor::new(bus, &StageId::WORKERS)?,
        })
    }

    /// What the event loop sleeps on: every answer, report and heartbeat topic.
    fn listeners(&self) -> Vec<&dualpath_tensorbus::Listener> {
        let mut l = vec![self.p_complex.listener(), self.fast.listener(), self.slow.listener()];
        l.extend(self.reports.iter().map(|r| r.listener()));
        l.extend(self.health.listeners().map(|(_, l)| l));
        l
    }

    /// Messages rejected by the supervisor's readers (bad header or fields).
    fn rejected(&self) -> u64 {
        self.p_complex.rejected()
            + self.fast.rejected()
            + self.slow.rejected()
            + self.reports.iter().map(|r| r.rejected()).sum::<u64>()
    }
}

/// Where the frames of a run come from.
enum Input<'s> {
    /// A replay folder's frames, in order.
    Replay(VecDeque<&'s Frame>),
    /// Camera frames from clients, until a stop signal.
    Live(Box<CameraFeed>),
}

impl Input<'_> {
    /// Completes a decision being emitted: a live frame's is stamped and published.
    fn publish(&mut self, d: &mut Decision) {
        if let Input::Live(live) = self {
            live.publish(d);
        }
    }

    /// Live frames received so far (`None` for a replay).
    fn received(&self) -> Option<u64> {
        match self {
            Input::Live(live) => Some(live.received),
            Input::Replay(_) => None,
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
    let instance = InstanceId::unique("run");
    run_instance(config, config_path, bin_dir, &opts.out, instance, recorder, false, on_decision, &mut |_| {})
}

/// What `dualpath serve` was asked to do.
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
pub fn serve(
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
        return Err(PipelineError::Input(format!(
            "instance `{instance}` is already served ({sup}); stop it first or serve another --instance"
        )));
    }
    if alive.is_empty() {
        purge_instance(&instance, &options)?;
    }
    let recorder = RunRecorder::open("serve", "supervisor", config, &opts.out, false, &opts.faults, &[])?;
    run_instance(config, config_path, bin_dir, &opts.out, instance, recorder, true, on_decision, on_ready)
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
    let external = config.supervisor.stages == StageLaunch::External;
    let shared = config.decoder.layout == crate::config::DecoderLayout::Shared;
    // The binaries the supervisor will start: `dualpath-decoder` for both decoders when shared.
    let mut binaries = StageId::WORKERS.into_iter().filter_map(|s| match s {
        StageId::FastDecoder if shared => Some(bin_dir.join(format!("dualpath-{SHARED_DECODER}"))),
        StageId::SlowDecoder if shared => None,
        s => Some(stage_binary(&bin_dir, s)),
    });
    if let Some(bin) = binaries.find(|b| !external && !b.is_file()) {
        return Err(PipelineError::Input(format!(
            "stage binary {} is missing: build the stages with `cargo build --release` (or set supervisor.bin_dir)",
            bin.display()
        )));
    }
    Ok(bin_dir)
}

/// One run of the instance: start the stages, serve the input, stop, clean up, summarise.
#[allow(clippy::too_many_arguments)]
fn run_instance(
    config: &PipelineConfig,
    config_path: &Path,
    bin_dir: PathBuf,
    out: &Path,
    instance: InstanceId,
    recorder: RunRecorder<'_>,
    live: bool,
    on_decision: &mut dyn FnMut(&Decision, usize),
    on_ready: &mut dyn FnMut(&Ready),
) -> Result<RunSummary, PipelineError> {
    let logs = config.supervisor.stage_logs.then(|| out.join("logs"));
    if let Some(l) = &logs {
        std::fs::create_dir_all(l).map_err(PipelineError::os("cannot create", l))?;
    }
    let external = config.supervisor.stages == StageLaunch::External;
    let key = match (&config.supervisor.key_file, external) {
        (Some(file), true) => RunKey::read_from_file(&config.resolve(file))?,
        _ => RunKey::generate()?,
    };
    let options = BusOptions { key: Some(key.clone()), ..config.supervisor.bus_options() };
    let mut sup = Supervisor {
        config,
        config_path: std::path::absolute(config_path).unwrap_or_else(|_| config_path.to_path_buf()),
        instance: instance.clone(),
        bin_dir,
        logs,
        table: ProcessTable::new(&StageId::WORKERS, RestartPolicy::from_config(&config.supervisor)),
        children: BTreeMap::new(),
        shared_decoder: config.decoder.layout == crate::config::DecoderLayout::Shared,
        recorder,
        copied: BTreeMap::new(),
        key,
        live,
        external,
        notify: Notifier::from_env(),
        out: out.to_path_buf(),
    };
    let (result, rejected) = {
        let bus = Bus::open(&instance, StageId::Supervisor, options.clone())?;
        let mut ports = Ports::open(&bus)?;
        let outcome = (|| {
            let input = if live {
                let l = CameraFeed::open(bus.node(), &instance, &config.serve, config.gates.deadline_ms)?;
                Input::Live(Box::new(l))
            } else {
                Input::Replay(sup.recorder.frames.iter().copied().collect())
            };
            sup.serve(&mut ports, input, on_decision, on_ready)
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
    if !external {
        if let Err(e) = purge_instance(&instance, &options) {
            tracing::warn!(error = %e, "could not purge the instance's files");
        }
    }
    let served = result?;
    sup.recorder.write_trace()?;
    Ok(sup.summary(&served, rejected))
}

/// What the event loop reports at its end (or so far).
struct Served {
    /// Wall time of the frames, seconds.
    wall_s: f64,
    /// Messages for frames already decided, dropped.
    late_messages: u64,
    /// Live frames received (a serving run; a replay counts its scenes' frames).
    received: Option<u64>,
}

impl Served {
    /// The figures of a loop that started at `started`, as they are now.
    fn now(started: Instant, ledger: &FrameLedger, input: &Input) -> Served {
        Served {
            wall_s: started.elapsed().as_secs_f64(),
            late_messages: ledger.counts().late_messages,
            received: input.received(),
        }
    }
}

/// Bytes a stage copied, over the frames it reported.
#[derive(Debug, Default)]
struct Copied {
    bytes: u64,
    frames: u64,
}

fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}

impl Supervisor<'_, '_> {
    /// The run's summary so far: the replay's, with the supervisor's restarts and transport
    /// figures.
    fn summary(&self, served: &Served, rejected: u64) -> RunSummary {
        let table = &self.table;
        RunSummary {
            instance: Some(self.instance.to_string()),
            recovery_ms: table
                .rows()
                .iter()
                .filter(|r| !r.recoveries.is_empty())
                .map(|r| {
                    (r.stage.name().to_string(), r.recoveries.iter().map(|d| d.as_secs_f64() * 1e3).collect())
                })
                .collect(),
            restarts: table.rows().iter().map(|r| (r.stage.name().to_string(), r.total_restarts)).collect(),
            stages_down: table.down().iter().map(|s| s.name().to_string()).collect(),
            transport: Some(TransportSummary {
                bytes_copied_per_frame: self
                    .copied
                    .iter()
                    .map(|(s, c)| (s.name().to_string(), c.bytes as f64 / c.frames.max(1) as f64))
                    .collect(),
                rejected_messages: rejected,
            }),
            frames: served.received.map_or(self.recorder.frames.len(), |n| n as usize),
            ..self.recorder.summary(served.late_messages, served.wall_s)
        }
    }

    /// Rewrites `<out>/summary.json` (atomically: a reader never sees half a file).
    fn write_summary(&self, summary: &RunSummary) {
        let path = self.out.join("summary.json");
        let tmp = self.out.join(".summary.json.tmp");
        let text = serde_json::to_string_pretty(summary).expect("summary serializes");
        if let Err(e) = std::fs::write(&tmp, text).and_then(|()| std::fs::rename(&tmp, &path)) {
            tracing::warn!(error = %e, path = %path.display(), "cannot write the rolling summary");
        }
    }

    /// The stage whose `children` entry is `stage`'s process: the fast decoder for both
    /// decoder roles under the shared layout, else the stage itself.
    fn host(&self, stage: StageId) -> StageId {
        match stage {
            StageId::SlowDecoder if self.shared_decoder => StageId::FastDecoder,
            other => other,
        }
    }

    /// The roles `stage`'s process serves: both decoders under the shared layout.
    fn roles(&self, stage: StageId) -> Vec<StageId> {
        match stage {
            StageId::FastDecoder | StageId::SlowDecoder if self.shared_decoder => {
                vec![StageId::FastDecoder, StageId::SlowDecoder]
            }
            other => vec![other],
        }
    }

    /// The process name of `stage`: its own, or `decoder` for a shared decoder role.
    fn process_name(&self, stage: StageId) -> &'static str {
        if self.roles(stage).len() > 1 {
            SHARED_DECODER
        } else {
            stage.name()
        }
    }

    fn log_path(&self, stage: StageId, incarnation: u32) -> Option<PathBuf> {
        let name = self.process_name(stage);
        self.logs.as_ref().map(|d| d.join(format!("{name}.{incarnation}.log")))
    }

    fn spawn(&mut self, stage: StageId) -> Result<(), PipelineError> {
        if self.external {
            // Its unit starts (and restarts) it; what is awaited is its `Ready` beat.
            tracing::info!(stage = %stage, "waiting for the stage (started by its service manager)");
            self.table.started(stage, Instant::now());
            return Ok(());
        }
        let host = self.host(stage);
        if host != stage && self.children.contains_key(&host) {
            // The shared decoder process started for the other role serves this one too.
            self.table.started(stage, Instant::now());
            return Ok(());
        }
        let roles = self.roles(stage);
        let bin = self.bin_dir.join(format!("dualpath-{}", self.process_name(stage)));
        let incarnation = self.table.row(stage).incarnation;
        let mut cmd = Command::new(&bin);
        cmd.arg("--config").arg(&self.config_path).arg("--instance").arg(self.instance.as_str());
        for f in self.recorder.faults.iter().filter(|f| roles.contains(&f.stage)) {
            cmd.arg("--fault").arg(f.to_string());
        }
        if self.live {
            cmd.arg("--live");
        }
        cmd.env(crate::process::SUPERVISOR_PID_ENV, std::process::id().to_string());
        let inherited = std::env::var(crate::config::ComputeConfig::SPIN_ENV).ok();
        cmd.envs(self.config.compute.stage_env(inherited.as_deref()));
        cmd.stdin(Stdio::null()).stdout(Stdio::null());
        // systemd's socket is the supervisor's: its children are watched through heartbeats.
        for var in ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"] {
            cmd.env_remove(var);
        }
        // Own process group: a terminal's Ctrl-C reaches the supervisor alone, which then stops
        // the stages in order.
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        if let Some(path) = self.log_path(stage, incarnation) {
            let file = dualpath_qwen3vl::file::create_output(&path)
                .map_err(PipelineError::os("cannot create", &path))?;
            cmd.stderr(file);
        }
        // The key on a pipe the child inherits (never its argv or environment); the parent's
        // copy of the read end is closed once the child has it.
        let key_pipe = self.key.send_to_child()?;
        cmd.arg("--key-fd").arg(key_pipe.as_raw_fd().to_string());
        let child = cmd.spawn().map_err(PipelineError::os("cannot start", &bin));
        drop(key_pipe);
        let child = child?;
        let pid = child.id();
        let name = self.process_name(stage);
        tracing::info!(stage = %stage, process = name, pid, incarnation, "stage started");
        self.recorder.profiler.name_process(pid, &format!("{name} #{incarnation}"));
        self.children.insert(host, child);
        self.table.started(stage, Instant::now());
        Ok(())
    }

    /// Where to find a stage's log, for error messages.
    fn log_hint(&self, stage: StageId, incarnation: u32) -> String {
        match self.log_path(stage, incarnation) {
            Some(path) => {
                let tail = std::fs::read_to_string(&path)
                    .ok()
                    .and_then(|t| t.lines().rev().find(|l| !l.trim().is_empty()).map(str::to_string))
                    .unwrap_or_default();
                format!("; see {} ({tail})", path.display())
            }
            None => String::new(),
        }
    }

    /// Starts every stage and waits until all are ready. A stage that exits or does not get
    /// ready in `startup_timeout_ms` fails the run (a config or model problem).
    fn start_all(&mut self, ports: &mut Ports) -> Result<(), PipelineError> {
        for stage in StageId::WORKERS {
            self.spawn(stage)?;
            ports.health.reset(stage);
        }
        let timeout = Duration::from_millis(self.config.supervisor.startup_timeout_ms);
        let started = Instant::now();
        loop {
            for ev in ports.health.poll()? {
                if let HealthEvent::Beat(hb) = ev {
                    self.on_beat(hb.stage(), hb.state());
                }
            }
            if let Some((stage, status)) = self.exited().first() {
                let hint = self.log_hint(*stage, self.table.row(*stage).incarnation.saturating_sub(1));
                return Err(PipelineError::Stage(format!(
                    "stage {stage} exited during startup ({status}){hint}"
                )));
            }
            if self.table.all_up() {
                return Ok(());
            }
            if signal::stop_requested() {
                return Err(PipelineError::Stage("stopped by a signal during startup".into()));
            }
            if started.elapsed() > timeout {
                let slow: Vec<_> = self.table.not_up().iter().map(|s| s.name()).collect();
                return Err(PipelineError::Stage(format!(
                    "stages not ready after {} ms: {}",
                    ms(timeout),
                    slow.join(", ")
                )));
            }
            let listeners: Vec<_> = ports.health.listeners().map(|(_, l)| l).collect();
            wait_any(&listeners, REAP_TICK)?;
        }
    }

    fn on_beat(&mut self, stage: Option<StageId>, state: Option<StageState>) {
        let (Some(stage), Some(state)) = (stage, state) else { return };
        match self.table.beat(stage, state, Instant::now()) {
            Beat::Recovered(took) => {
                tracing::info!(stage = %stage, recovery_ms = took.as_secs_f64() * 1e3, "stage ready again")
            }
            Beat::Ready => tracing::info!(stage = %stage, "stage ready"),
            Beat::Unchanged => {}
        }
    }

    /// `stage`'s process died or was killed: every role it served is lost.
    fn on_process_death(&mut self, stage: StageId, why: &str, ledger: &mut FrameLedger, ports: &mut Ports) {
        for role in self.roles(stage) {
            let why = if role == stage {
                why.to_string()
            } else {
                format!("{why} (shares the process of {stage})")
            };
            self.on_death(role, &why, ledger, ports);
        }
    }

    /// A stage died or was killed: the ledger loses it, its node is cleaned, and a restart is
    /// scheduled (or it stays down past the bound).
    fn on_death(&mut self, stage: StageId, why: &str, ledger: &mut FrameLedger, ports: &mut Ports) {
        // The loss is seen now: its recovery time counts from here, not from after the cleanup.
        let seen = Instant::now();
        ledger.stage_lost(stage, why);
        let host = self.host(stage);
        let pid = self.children.remove(&host).map(|c| c.id()).unwrap_or(0);
        self.recorder.profiler.instant(
            &format!("{why} {stage}"),
            pid,
            monotonic_ns(),
            serde_json::json!({ "stage": stage.name() }),
        );
        if let Err(e) = ports.health.cleanup_dead_nodes() {
            tracing::warn!(error = %e, "dead-node cleanup failed");
        }
        match self.table.lost(stage, seen) {
            Lost::Down => {
                let s = &self.config.supervisor;
                let restarts = self.table.row(stage).restarts.len();
                tracing::error!(stage = %stage, restarts, period_s = s.restart_period_s, "restart bound reached; stage stays down");
                ledger.set_down(stage, true);
            }
            Lost::RestartAfter(backoff) => {
                tracing::warn!(stage = %stage, why, backoff_ms = ms(backoff), "stage lost; restart scheduled")
            }
        }
    }

    /// The children that have exited (reaped), in pipeline order.
    fn exited(&mut self) -> Vec<(StageId, ExitStatus)> {
        self.children.iter_mut().filter_map(|(s, c)| Some((*s, c.try_wait().ok().flatten()?))).collect()
    }

    fn kill(&mut self, stage: StageId) {
        let host = self.host(stage);
        if let Some(child) = self.children.get_mut(&host) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Reaps exited children, restarts those whose backoff has passed and kills those not
    /// ready in time.
    fn supervise(&mut self, ledger: &mut FrameLedger, ports: &mut Ports) -> Result<(), PipelineError> {
        for (stage, status) in self.exited() {
            tracing::error!(stage = %stage, %status, "stage exited");
            self.on_process_death(stage, &format!("exited ({status})"), ledger, ports);
        }
        for stage in self.table.due(Instant::now()) {
            // Reaped and cleaned: the new node can take the old one's place.
            ports.health.reset(stage);
            self.spawn(stage)?;
            ledger.set_down(stage, false);
        }
        let timeout = Duration::from_millis(self.config.supervisor.startup_timeout_ms);
        for stage in self.table.overdue(Instant::now(), timeout) {
            if !self.external && !self.children.contains_key(&self.host(stage)) {
                // Its shared process was just killed for the other role.
                continue;
            }
            tracing::error!(stage = %stage, "stage not ready in time; killing it");
            self.kill(stage);
            self.on_process_death(stage, "not ready in time, killed", ledger, ports);
        }
        Ok(())
    }

    fn next_wake(&self, ledger: &FrameLedger, ports: &Ports) -> Duration {
        let mut t = REAP_TICK;
        if let Some(d) = ledger.next_deadline() {
            t = t.min(Duration::from_nanos(d.saturating_sub(monotonic_ns())));
        }
        if let Some(h) = ports.health.time_to_next_deadline() {
            t = t.min(h + Duration::from_millis(1));
        }
        t.max(Duration::from_micros(200))
    }

    fn serve(
        &mut self,
        ports: &mut Ports,
        mut input: Input<'_>,
        on_decision: &mut dyn FnMut(&Decision, usize),
        on_ready: &mut dyn FnMut(&Ready),
    ) -> Result<Served, PipelineError> {
        self.start_all(ports)?;
        if let Input::Live(live) = &input {
            let conn = self.out.join("serve.json");
            let info = dualpath_tensorbus::live::connection_info(
                &self.instance,
                &self.config.supervisor.bus_options(),
                self.config.serve.max_frame_bytes,
            )?;
            let text = serde_json::to_string_pretty(&info).expect("connection info serializes");
            std::fs::write(&conn, text).map_err(PipelineError::os("cannot write", &conn))?;
            let (frames, decisions) = live.service_names();
            on_ready(&Ready {
                instance: self.instance.to_string(),
                frames: frames.to_string(),
                decisions: decisions.to_string(),
                connection_file: conn,
            });
        }
        self.notify.send(&format!(
            "READY=1\nSTATUS=serving instance {}\nMAINPID={}",
            self.instance,
            std::process::id()
        ));
        let g = &self.config.gates;
        let mut ledger = FrameLedger::from_config(g);
        let started = Instant::now();
        let summary_every = Duration::from_secs(self.config.serve.summary_every_s);
        let mut last_summary = Instant::now();
        loop {
            if signal::stop_requested() {
                tracing::warn!(signal = signal::stop_signal(), "stop requested; ending the run");
                break;
            }
            {
                let mut listeners = ports.listeners();
                if let Input::Live(live) = &input {
                    listeners.push(live.listener());
                }
                wait_any(&listeners, self.next_wake(&ledger, ports))?;
            }
            // Deadlines are judged at a time taken before the messages are read: whatever
            // arrived up to then (even while this process was stopped or descheduled) is in
            // the ledger before any frame is decided on its deadline.
            let now = monotonic_ns();
            self.drain(&mut ledger, ports);
            self.supervise(&mut ledger, ports)?;
            if let Input::Live(live) = &mut input {
                // A capture stamp is checked against the time it is read: a frame captured
                // after `now` is not from the future.
                live.receive(&mut ledger, monotonic_ns())?;
            }
            // Dispatch while there is room and no stage is (re)starting.
            while ledger.open_frames() < g.frames_in_flight && self.table.settled() {
                let dispatched = match &mut input {
                    Input::Replay(queue) => queue.pop_front().map(|frame| {
                        ledger.admit(frame.frame_id, &frame.id, monotonic_ns());
                        (frame.frame_id, frame.input.clone())
                    }),
                    Input::Live(live) => live.next(&mut ledger).map(|a| (a.frame_id, Ok(a.input))),
                };
                let Some((frame_id, frame_input)) = dispatched else { break };
                Self::dispatch(frame_id, &frame_input, &mut ledger, ports)?;
            }
            if let Input::Live(live) = &mut input {
                live.enforce(&mut ledger, monotonic_ns());
            }
            // At `now`, not the time of this call: a stop or a deschedule after the drain would
            // otherwise expire frames whose in-time answers arrived meanwhile, unread (the
            // stopped-supervisor test caught this now and then). A frame due after `now` is
            // decided on the next turn, which `next_wake` makes immediate. The decisions are
            // stamped with the time they are made.
            Self::decide(&mut ledger, ports, now);
            self.recorder.emit(&mut ledger, &mut |d| input.publish(d), on_decision)?;
            self.notify.watchdog();
            if input.received().is_some() && last_summary.elapsed() >= summary_every {
                last_summary = Instant::now();
                self.write_summary(&self.summary(&Served::now(started, &ledger, &input), ports.rejected()));
            }
            if let Input::Replay(queue) = &input {
                if queue.is_empty() && ledger.pending() == 0 {
                    break;
                }
            }
        }
        if let Input::Live(live) = &mut input {
            self.finish_live(live, &mut ledger, ports, on_decision)?;
        }
        let served = Served::now(started, &ledger, &input);
        if served.received.is_some() {
            self.write_summary(&self.summary(&served, ports.rejected()));
        }
        Ok(served)
    }

    /// A serving run was told to stop: frames in flight get until their deadline (at most
    /// `stop_grace_ms`) to be decided as usual; what is left, and every frame still waiting or
    /// sent since, is decided now (`deadline` with the fallback chain, or `dropped_stale`),
    /// so every frame a client sent is answered before the services go away.
    fn finish_live(
        &mut self,
        live: &mut CameraFeed,
        ledger: &mut FrameLedger,
        ports: &mut Ports,
        on_decision: &mut dyn FnMut(&Decision, usize),
    ) -> Result<(), PipelineError> {
        let grace = Instant::now() + Duration::from_millis(self.config.supervisor.stop_grace_ms);
        while ledger.open_frames() > 0 && Instant::now() < grace {
            wait_any(&ports.listeners(), self.next_wake(ledger, ports))?;
            let now = monotonic_ns();
            self.drain(ledger, ports);
            self.supervise(ledger, ports)?;
            Self::decide(ledger, ports, now);
            self.recorder.emit(ledger, &mut |d| live.publish(d), on_decision)?;
        }
        let now = monotonic_ns();
        live.receive(ledger, now)?;
        live.drop_all(ledger, "the server is stopping");
        ledger.expire_all();
        Self::decide(ledger, ports, now);
        self.recorder.emit(ledger, &mut |d| live.publish(d), on_decision)?;
        Ok(())
    }

    /// Sends a frame's task (a bad input is decided at once and holds no slot).
    fn dispatch(
        frame_id: u64,
        input: &Result<FrameInput, String>,
        ledger: &mut FrameLedger,
        ports: &Ports,
    ) -> Result<(), PipelineError> {
        let now = monotonic_ns();
        match input {
            Err(reason) => {
                ledger.bad_input(frame_id, reason);
                Self::decide(ledger, ports, now);
            }
            Ok(input) => {
                let deadline = ledger.deadline_of(frame_id).unwrap_or(u64::MAX);
                match FrameTask::new(frame_id, now, deadline, &input.to_task_line()) {
                    Some(task) => {
                        ports.frames.send(task)?;
                    }
                    None => ledger.bad_input(frame_id, "frame line longer than the transport's 2048 bytes"),
                }
            }
        }
        Ok(())
    }

    /// Reads every queued message into the ledger. Deadlines are applied after (`decide`): a
    /// message counts by when it was sent, so what was sent in time is used however late it
    /// is read, and what was sent after its frame's deadline is late.
    fn drain(&mut self, ledger: &mut FrameLedger, ports: &mut Ports) {
        let _ = ports.p_complex.drain_events();
        while let Some(m) = ports.p_complex.next_valid() {
            if ledger.sent_late(m.frame_id, m.end_ns) {
                continue;
            }
            self.recorder.profiler.record_hop(
                &Topic::PComplex.hop_to(StageId::Supervisor),
                monotonic_ns().saturating_sub(m.end_ns),
            );
            ledger.span(m.frame_id, StageId::Arbiter, m.start_ns, m.end_ns);
            if let Some(route) = ledger.p_complex(m.frame_id, m.p_complex as f64) {
                if let Err(e) = ports.routes.send(ControlMessage::route_to(route, m.frame_id)) {
                    tracing::warn!(error = %e, "route send failed");
                }
            }
        }
        for (sub, path) in [(&ports.fast, DecodePath::Fast), (&ports.slow, DecodePath::Slow)] {
            let _ = sub.drain_events();
            while let Some(a) = sub.next_valid() {
                if ledger.sent_late(a.frame_id, a.end_ns) {
                    continue;
                }
                let hop = answer_topic(a.route().unwrap_or(path)).hop_to(StageId::Supervisor);
                self.recorder.profiler.record_hop(&hop, monotonic_ns().saturating_sub(a.end_ns));
                // The answer carries the decoder's span: `stages_ms` has it even when the
                // decoder's report is read after the decision is written.
                ledger.span(a.frame_id, StageId::decoder(path), a.start_ns, a.end_ns);
                let text = match a.status() {
                    Some(ReportStatus::Ok) => Ok(a.text.as_str().unwrap_or_default().to_string()),
                    Some(ReportStatus::Failed) => Err(a.text.as_str().unwrap_or_default().to_string()),
                    _ => continue,
                };
                ledger.answer(a.frame_id, path, Answer { text });
            }
        }
        for sub in &ports.reports {
            let _ = sub.drain_events();
            while let Some(r) = sub.next_valid() {
                let Some(stage) = r.stage() else { continue };
                self.recorder.span(ledger, stage, r.frame_id, "", r.start_ns..r.end_ns, r.pid);
                if let Some(hop) = stage.input_hop().filter(|_| r.input_hop_ns > 0) {
                    self.recorder.profiler.record_hop(&hop, r.input_hop_ns);
                }
                let c = self.copied.entry(stage).or_default();
                c.bytes += r.bytes_copied;
                c.frames += 1;
                let text = r.text.as_str().unwrap_or_default();
                match r.status() {
                    Some(ReportStatus::BadInput) => ledger.bad_input(r.frame_id, text),
                    Some(ReportStatus::Failed) if matches!(stage, StageId::Encoder | StageId::Arbiter) => {
                        ledger.stage_failed(r.frame_id, stage, text)
                    }
                    _ => {}
                }
            }
        }
        let events = ports.health.poll().unwrap_or_else(|e| {
            tracing::warn!(error = %e, "health poll failed");
            Vec::new()
        });
        for ev in events {
            match ev {
                HealthEvent::Beat(hb) => self.on_beat(hb.stage(), hb.state()),
                HealthEvent::MissedDeadline { stage, silent_for } => {
                    if self.table.row(stage).health == Health::Up
                        && (self.external || self.children.contains_key(&self.host(stage)))
                    {
                        tracing::error!(stage = %stage, silent_ms = ms(silent_for), "stage hung (missed heartbeats); killing it");
                        self.kill(stage);
                        self.on_process_death(stage, "hung (missed heartbeats), killed", ledger, ports);
                    }
                }
                other => tracing::debug!(event = ?other, "health event"),
            }
        }
    }

    /// Applies the gates to every open frame and cancels the remaining work of those decided
    /// (nobody should spend more time on them; a late answer is dropped anyway).
    fn decide(ledger: &mut FrameLedger, ports: &Ports, due_ns: u64) {
        for fid in ledger.poll_due(due_ns, monotonic_ns()) {
            let _ = ports.control.send(ControlMessage::new(ControlKind::CancelFrame, None, fid, 0));
        }
    }

    /// Asks every stage to stop (control message + SIGTERM), waits `stop_grace_ms`, kills what
    /// is left, reaps everything and cleans dead nodes.
    fn shutdown(&mut self, bus: &Bus, ports: &Ports) {
        if self.external {
            // The stages are their units'; they keep running for the next supervisor.
            return;
        }
        let _ = ports.control.send(ControlMessage::new(ControlKind::Shutdown, None, 0, 0));
        for c in self.children.values() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        let grace = Instant::now() + Duration::from_millis(self.config.supervisor.stop_grace_ms);
        for (stage, mut c) in std::mem::take(&mut self.children) {
            loop {
                match c.try_wait() {
                    Ok(Some(status)) => {
                        tracing::info!(stage = %stage, %status, "stage stopped");
                        break;
                    }
                    Ok(None) if Instant::now() < grace => std::thread::sleep(Duration::from_millis(10)),
                    _ => {
                        tracing::warn!(stage = %stage, "stage did not stop in time; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
        let report = bus.cleanup_dead_nodes();
        tracing::debug!(?report, "dead nodes cleaned at shutdown");
    }
}
