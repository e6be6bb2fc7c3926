//! The runtime every stage process shares ([`run_stage`]): bus, heartbeats, control,
//! cancellation, reports and faults, and the one stage loop ([`stage_loop`]) that runs a
//! [`Stage`] behind its [`StagePorts`].

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use dualpath_tensorbus::{
    monotonic_ns, wait_any, Bus, BusOptions, ControlKind, ControlMessage, Heartbeater, InstanceId, Listener,
    MessagePublisher, MessageSubscriber, RunKey, RunSession, StageId, StageReport, StageState, Topic,
};

use crate::config::{DecoderLayout, PipelineConfig};
use crate::fault::{work_under, FaultKind, FaultPlan, FaultSpec};
use crate::process::bootstrap::{apply_compute, die_with_supervisor, read_run_key, StageArgs};
use crate::process::inbox::Inbox;
use crate::process::ports::decoder::DecoderPorts;
use crate::process::ports::preprocess::PreprocessPorts;
use crate::process::ports::{Done, Pipe, StagePorts};
use crate::process::session::{first_session, SessionWatch};
use crate::signal;
use crate::stage::arbiter::ArbiterStage;
use crate::stage::decoder::Decoder;
use crate::stage::encoder::Encoder;
use crate::stage::preprocess::Preprocessor;
use crate::stage::Stage;
use crate::PipelineError;

/// The parts every stage process has: bus, heartbeats, control, reports, faults.
pub(crate) struct Runtime {
    pub(crate) stage: StageId,
    pub(crate) heartbeat: Heartbeater,
    pub(crate) control: MessageSubscriber<ControlMessage>,
    pub(crate) reports: MessagePublisher<StageReport>,
    pub(crate) faults: FaultPlan,
    pub(crate) interval: Duration,
    pub(crate) last_beat: Instant,
    pub(crate) cancelled: BTreeSet<u64>,
    pub(crate) stopping: bool,
    pub(crate) parent: i32,
    /// systemd's socket, when the stage runs as a `Type=notify` unit of its own: its
    /// heartbeats feed the unit's watchdog (with the other role's, in the shared decoder).
    pub(crate) notify: crate::notify::RoleNotifier,
    /// The supervisor runs announced, for a stage that shares a key file (`None`: the key
    /// is this run's own).
    pub(crate) session: Option<SessionWatch>,
    // Declared last: ports are dropped before their node.
    pub(crate) bus: Bus,
}

/// Why a stage loop ended.
pub(crate) enum LoopEnd {
    /// The stage was told to stop.
    Stopped,
    /// A newer supervisor run was announced: serve it.
    NewSession(RunSession),
}

impl Runtime {
    /// Joins the bus under `key`, bound to `session` when the key is a shared file's.
    pub(crate) fn new(
        stage: StageId,
        config: &PipelineConfig,
        args: &StageArgs,
        key: RunKey,
        session: Option<RunSession>,
        notify: crate::notify::RoleNotifier,
    ) -> Result<Runtime, PipelineError> {
        let instance = InstanceId::new(&args.run.instance)?;
        let bus = Bus::open(
            &instance,
            stage,
            BusOptions { key: Some(key), session, ..config.supervisor.bus_options() },
        )?;
        let rt = Runtime {
            session: session.map(|s| SessionWatch::open(&bus, Some(s))).transpose()?,
            stage,
            heartbeat: Heartbeater::new(&bus)?,
            control: MessageSubscriber::new(&bus, Topic::Control)?,
            reports: MessagePublisher::new(&bus, Topic::Report(stage))?,
            faults: FaultPlan::new(&crate::run::merged_faults(config, &args.faults)),
            interval: Duration::from_millis(config.supervisor.heartbeat_interval_ms),
            last_beat: Instant::now(),
            cancelled: BTreeSet::new(),
            stopping: false,
            // SAFETY: getppid has no preconditions.
            parent: unsafe { libc::getppid() },
            notify,
            bus,
        };
        rt.heartbeat.beat(StageState::Starting, None)?;
        Ok(rt)
    }

    /// Beats if the interval has passed.
    pub(crate) fn beat_if_due(&mut self, state: StageState, frame: Option<u64>) {
        if self.last_beat.elapsed() >= self.interval {
            self.beat(state, frame);
        }
    }

    pub(crate) fn beat(&mut self, state: StageState, frame: Option<u64>) {
        if let Err(e) = self.heartbeat.beat(state, frame) {
            tracing::warn!(error = %e, "heartbeat failed");
        }
        self.notify.beat();
        self.last_beat = Instant::now();
    }

    /// Reads control messages; returns the frames cancelled by this call.
    pub(crate) fn poll_control(&mut self) -> Vec<u64> {
        let mut newly = Vec::new();
        while let Some(m) = self.control.take() {
            match m.kind().filter(|_| m.is_for(self.stage)) {
                Some(ControlKind::Shutdown) => self.stopping = true,
                Some(ControlKind::CancelFrame) => {
                    self.cancelled.insert(m.frame_id);
                    newly.push(m.frame_id);
                }
                _ => {}
            }
        }
        // Keep the set small: frames are cancelled in rough order.
        while self.cancelled.len() > 64 {
            self.cancelled.pop_first();
        }
        newly
    }

    pub(crate) fn should_stop(&mut self) -> bool {
        // SAFETY: getppid has no preconditions.
        let orphaned = unsafe { libc::getppid() } != self.parent;
        if orphaned && !self.stopping {
            tracing::warn!("supervisor is gone; stopping");
        }
        self.stopping |= signal::stop_requested() || orphaned;
        self.stopping
    }

    /// Takes the fault for `frame_id`; `crash` and `hang` act here and never return.
    pub(crate) fn fault(&mut self, frame_id: u64) -> Option<FaultSpec> {
        let f = self.faults.take(self.stage, frame_id)?;
        match f.kind {
            FaultKind::Crash => {
                tracing::error!(frame_id, "fault injection: crash (abort)");
                std::process::abort();
            }
            FaultKind::Hang => {
                tracing::error!(frame_id, "fault injection: hang (no work, no heartbeats)");
                loop {
                    std::thread::park();
                }
            }
            FaultKind::Slow => {
                let until = Instant::now() + Duration::from_millis(f.ms.unwrap_or(0));
                while Instant::now() < until {
                    self.beat_if_due(StageState::Busy, Some(frame_id));
                    std::thread::sleep((until - Instant::now()).min(self.interval));
                }
            }
            FaultKind::Corrupt | FaultKind::Garbage | FaultKind::Nan => {}
        }
        Some(f)
    }

    pub(crate) fn report(&self, r: StageReport) {
        if let Err(e) = self.reports.send(r) {
            tracing::warn!(error = %e, "report failed");
        }
    }

    pub(crate) fn wait(&self, listeners: &[&Listener]) {
        let mut all: Vec<_> = listeners.to_vec();
        all.push(self.control.listener());
        all.extend(self.session.as_ref().map(SessionWatch::listener));
        let left = self.interval.saturating_sub(self.last_beat.elapsed()).max(Duration::from_millis(1));
        if let Err(e) = wait_any(&all, left) {
            tracing::warn!(error = %e, "wait failed");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Runs `stage` until it is told to stop. Errors before `Ready` (config, model, bus) are
/// returned (the binary prints them and exits 1); per-frame problems are reports.
pub fn run_stage(stage: StageId, args: &StageArgs) -> Result<(), PipelineError> {
    signal::install_stop_handlers()?;
    die_with_supervisor()?;
    let config = PipelineConfig::from_file(&args.config)?;
    apply_compute(&config);
    crate::placement::apply_for(&config, stage.name())?;
    let _span = tracing::info_span!("stage", stage = %stage, pid = std::process::id()).entered();
    if stage.decode_path().is_some() && config.decoder.layout == DecoderLayout::Shared {
        return Err(PipelineError::Config(format!(
            "{}: decoder.layout = \"shared\" serves both decoder roles from dualpath-decoder; start it instead of dualpath-{stage}",
            args.config.display()
        )));
    }
    let key = read_run_key(&args.run)?;
    let notify = crate::notify::RoleNotifier::roles(1).pop().expect("one role");
    match (stage, stage.decode_path()) {
        (_, Some(path)) => {
            launch::<_, DecoderPorts>(stage, Decoder::load(&config, path)?, &config, args, key, notify)
        }
        (StageId::Preprocess, _) => {
            launch::<_, PreprocessPorts>(stage, Preprocessor::load(&config)?, &config, args, key, notify)
        }
        (StageId::Encoder, _) => {
            launch::<_, Pipe<_, _>>(stage, Encoder::load(&config)?, &config, args, key, notify)
        }
        (StageId::Arbiter, _) => {
            launch::<_, Pipe<_, _>>(stage, ArbiterStage::load(&config)?, &config, args, key, notify)
        }
        _ => Err(PipelineError::Config("the supervisor is not a stage".into())),
    }
}

/// Joins the bus with a loaded stage, opens its ports and serves. A stage that shares a key
/// file first waits for a supervisor run, and joins again, with the same model, under each
/// newer run announced (`process::session`).
pub(crate) fn launch<S: Stage, P: StagePorts<S>>(
    id: StageId,
    mut stage: S,
    config: &PipelineConfig,
    args: &StageArgs,
    key: RunKey,
    mut notify: crate::notify::RoleNotifier,
) -> Result<(), PipelineError> {
    let mut session = None;
    if args.run.shares_key_file() {
        match first_session(id, config, args, &key, &notify)? {
            Some(s) => session = Some(s),
            None => return Ok(()),
        }
    }
    loop {
        let mut rt = Runtime::new(id, config, args, key.clone(), session, notify)?;
        // Declared after the runtime: dropped before its node.
        let mut ports = P::open(&rt.bus, id.wiring(), config, args, &stage)?;
        let end = stage_loop(&mut rt, &mut stage, &mut ports)?;
        drop(ports);
        notify = rt.notify;
        match end {
            LoopEnd::Stopped => return Ok(()),
            LoopEnd::NewSession(s) => {
                tracing::info!("joining the new supervisor run");
                session = Some(s);
            }
        }
    }
}

/// The loop of every stage: sleep on the inputs' events, and for each frame whose input is
/// complete beat `Busy`, inject its fault, run the work (polling control and beating between
/// decode tokens), publish, send the report, beat `Ready`. `Err` is a transport failure: the
/// stage exits and the supervisor restarts it.
pub(crate) fn stage_loop<S: Stage, P: StagePorts<S>>(
    rt: &mut Runtime,
    stage: &mut S,
    ports: &mut P,
) -> Result<LoopEnd, PipelineError> {
    rt.beat(StageState::Ready, None);
    rt.notify.ready();
    while !rt.should_stop() {
        if let Some(s) = rt.session.as_mut().and_then(SessionWatch::newer) {
            return Ok(LoopEnd::NewSession(s));
        }
        for fid in rt.poll_control() {
            ports.forget(fid);
        }
        while let Some(a) = ports.next(rt, monotonic_ns()) {
            let fid = a.frame_id;
            rt.beat(StageState::Busy, Some(fid));
            let fault = rt.fault(fid);
            let _span = tracing::info_span!("frame", stage = %rt.stage, frame_id = fid).entered();
            let result = a.input.and_then(|input| {
                work_under(stage, fault.as_ref(), input, &mut || {
                    rt.beat_if_due(StageState::Busy, Some(fid));
                    rt.poll_control();
                    // SIGTERM does not cancel: the frame in hand is finished.
                    rt.cancelled.contains(&fid)
                })
            });
            let corrupt = matches!(fault, Some(FaultSpec { kind: FaultKind::Corrupt, .. }));
            if corrupt {
                tracing::warn!(frame_id = fid, "fault injection: corrupt output message");
            }
            let done = Done { frame_id: fid, start_ns: a.start_ns, result, corrupt };
            ports.publish(done, &mut |p| {
                let mut report =
                    StageReport::new(fid, rt.stage, p.status, a.start_ns, p.end_ns).with_text(&p.text);
                report.bytes_copied = a.copied + p.copied;
                report.input_hop_ns = a.hop_ns;
                rt.report(report);
            })?;
            rt.beat(StageState::Ready, Some(fid));
            if rt.should_stop() {
                break;
            }
        }
        rt.beat_if_due(StageState::Ready, None);
        rt.wait(&ports.listeners());
    }
    rt.beat(StageState::Stopping, None);
    rt.notify.stopping();
    Ok(LoopEnd::Stopped)
}
