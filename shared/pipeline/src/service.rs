//! The stage processes: what `dualpath-preprocess`, `dualpath-encoder`, `dualpath-arbiter`,
//! `dualpath-fast-decoder` and `dualpath-slow-decoder` run ([`run_stage`]).
//!
//! Every stage: loads its part of the config and its model, joins the instance's bus, beats
//! `Starting` then `Ready`, and serves frames until told to stop (SIGTERM, a `Shutdown`
//! control message, or its parent's death): it finishes the frame in hand, drops its ports and
//! node, and exits 0. It waits on its inputs' iceoryx2 events (never a sleep loop), beats at
//! least every `supervisor.heartbeat_interval_ms` (between decode tokens too), and sends one
//! [`StageReport`] per frame beside its output. Tensors are read in place from the shared
//! memory sample and written into a loaned sample; the copies candle needs (into and out of
//! its own storage) are counted and reported.
//!
//! One generic runtime ([`serve`]) does this for every stage: heartbeats, control messages,
//! cancellation, reports and faults are handled once. What differs per stage is its
//! [`Stage`] (the work, shared with the monolithic runner) and its [`StagePorts`]: how the
//! inputs of its row of the topology table are read (and joined, for the decoders) into the
//! stage's input, and how its output is published.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use dualpath_qwen3vl::{Preprocessed, VisionOutput};
use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    monotonic_ns, wait_any, Bus, BusOptions, CameraSample, CameraSubscriber, ControlKind, ControlMessage,
    DType, DecoderAnswer, DetachedTensorSample, FrameTask, Heartbeater, InstanceId, Listener,
    MessagePublisher, MessageSubscriber, PComplex, ReportStatus, RunKey, StageId, StageReport, StageState,
    TensorHeader, TensorPublisher, TensorSample, TensorSampleMut, TensorSpec, TensorSubscriber, Topic,
    Wiring, FRAME_BUFFER,
};

use crate::config::{DecoderLayout, PipelineConfig};
use crate::fault::{work_under, FaultKind, FaultPlan, FaultSpec};
use crate::scene::{FrameInput, ImageRef};
use crate::signal;
use crate::stage::arbiter::ArbiterStage;
use crate::stage::decoder::{DecodeResult, Decoder};
use crate::stage::encoder::Encoder;
use crate::stage::preprocess::{ImageInput, Patches, Preprocessor};
use crate::stage::{copy_tensor_into, DecodeInput, Features, Pixels, Stage};
use crate::PipelineError;

/// A stage process's arguments: `--config FILE --instance ID --key-fd FD [--fault SPEC]...`
/// (parsed by the stage binaries).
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

/// The parts every stage process has: bus, heartbeats, control, reports, faults.
struct Runtime {
    stage: StageId,
    heartbeat: Heartbeater,
    control: MessageSubscriber<ControlMessage>,
    reports: MessagePublisher<StageReport>,
    faults: FaultPlan,
    interval: Duration,
    last_beat: Instant,
    cancelled: BTreeSet<u64>,
    stopping: bool,
    parent: i32,
    /// systemd's socket, when the stage runs as a `Type=notify` unit of its own: its
    /// heartbeats feed the unit's watchdog (with the other role's, in the shared decoder).
    notify: crate::notify::RoleNotifier,
    // Declared last: ports are dropped before their node.
    bus: Bus,
}

impl Runtime {
    fn new(
        stage: StageId,
        config: &PipelineConfig,
        args: &StageArgs,
        key: RunKey,
        notify: crate::notify::RoleNotifier,
    ) -> Result<Runtime, PipelineError> {
        let instance = InstanceId::new(&args.run.instance)?;
        let bus =
            Bus::open(&instance, stage, BusOptions { key: Some(key), ..config.supervisor.bus_options() })?;
        let rt = Runtime {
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
    fn beat_if_due(&mut self, state: StageState, frame: Option<u64>) {
        if self.last_beat.elapsed() >= self.interval {
            self.beat(state, frame);
        }
    }

    fn beat(&mut self, state: StageState, frame: Option<u64>) {
        if let Err(e) = self.heartbeat.beat(state, frame) {
            tracing::warn!(error = %e, "heartbeat failed");
        }
        self.notify.beat();
        self.last_beat = Instant::now();
    }

    /// Reads control messages; returns the frames cancelled by this call.
    fn poll_control(&mut self) -> Vec<u64> {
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

    fn should_stop(&mut self) -> bool {
        // SAFETY: getppid has no preconditions.
        let orphaned = unsafe { libc::getppid() } != self.parent;
        if orphaned && !self.stopping {
            tracing::warn!("supervisor is gone; stopping");
        }
        self.stopping |= signal::stop_requested() || orphaned;
        self.stopping
    }

    /// Takes the fault for `frame_id`; `crash` and `hang` act here and never return.
    fn fault(&mut self, frame_id: u64) -> Option<FaultSpec> {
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

    fn report(&self, r: StageReport) {
        if let Err(e) = self.reports.send(r) {
            tracing::warn!(error = %e, "report failed");
        }
    }

    fn wait(&self, listeners: &[&Listener]) {
        let mut all: Vec<_> = listeners.to_vec();
        all.push(self.control.listener());
        let left = self.interval.saturating_sub(self.last_beat.elapsed()).max(Duration::from_millis(1));
        if let Err(e) = wait_any(&all, left) {
            tracing::warn!(error = %e, "wait failed");
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// The variable through which the supervisor gives the stages it starts its pid.
pub const SUPERVISOR_PID_ENV: &str = "DUALPATH_SUPERVISOR_PID";

/// Dies with the supervisor rather than linger as an orphan holding shared memory
/// (`PR_SET_PDEATHSIG`). That flag only covers a parent that dies after it is set: a
/// supervisor killed between starting this process and this call has already left it to
/// init, which `$DUALPATH_SUPERVISOR_PID` shows. (A stage a service manager starts has no
/// such variable.)
fn die_with_supervisor() -> Result<(), PipelineError> {
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of this process; getppid has no
    // preconditions.
    let parent = unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
        libc::getppid()
    };
    match std::env::var(SUPERVISOR_PID_ENV).ok().and_then(|p| p.parse::<i32>().ok()) {
        Some(supervisor) if supervisor != parent => Err(PipelineError::Stage(format!(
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
fn apply_compute(config: &PipelineConfig) {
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
fn read_run_key(run: &RunHandle) -> Result<RunKey, PipelineError> {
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

/// Runs both decoder roles in this process over one copy of the weights (`[decoder] layout =
/// "shared"`) until told to stop. Each role runs on its own thread with its own runtime (node,
/// heartbeats, control, reports, faults) and ports, and takes its own `[stages.<role>]`
/// placement, so the supervisor sees two stages. The process is one unit of failure: when a
/// role fails or panics the process exits, and the supervisor restarts both roles.
pub fn run_shared_decoder(args: &StageArgs) -> Result<(), PipelineError> {
    signal::install_stop_handlers()?;
    die_with_supervisor()?;
    let config = PipelineConfig::from_file(&args.config)?;
    apply_compute(&config);
    if config.decoder.layout != DecoderLayout::Shared {
        return Err(PipelineError::Config(format!(
            "{}: decoder.layout is \"separate\": the decoder roles run as dualpath-fast-decoder and dualpath-slow-decoder, not dualpath-decoder",
            args.config.display()
        )));
    }
    let _span = tracing::info_span!("shared decoder", pid = std::process::id()).entered();
    let key = read_run_key(&args.run)?;
    let (fast, slow) = Decoder::load_pair(&config)?;
    // One unit to systemd: ready with both roles, its watchdog fed while both beat.
    let notifiers = crate::notify::RoleNotifier::roles(2);
    let (done_tx, done_rx) = std::sync::mpsc::channel::<(StageId, Result<(), PipelineError>)>();
    std::thread::scope(|scope| {
        for (decoder, notify) in [fast, slow].into_iter().zip(notifiers) {
            let id = StageId::decoder(decoder.kind());
            let (config, done, key) = (&config, done_tx.clone(), key.clone());
            std::thread::Builder::new()
                .name(id.name().into())
                .spawn_scoped(scope, move || {
                    let run = std::panic::AssertUnwindSafe(|| {
                        crate::placement::apply_for(config, id.name())?;
                        let _span = tracing::info_span!("stage", stage = %id).entered();
                        launch::<_, DecoderPorts>(id, decoder, config, args, key, notify)
                    });
                    let result = std::panic::catch_unwind(run)
                        .unwrap_or_else(|_| Err(PipelineError::Stage(format!("the {id} thread panicked"))));
                    let _ = done.send((id, result));
                })
                .map_err(|error| PipelineError::Os {
                    what: format!("cannot start the {id} thread"),
                    error,
                })?;
        }
        drop(done_tx);
        // A role that stops with an error takes the process down: the supervisor restarts
        // the whole process, never half of it. A requested stop ends both roles.
        for (id, result) in done_rx.iter() {
            if let Err(e) = result {
                tracing::error!(stage = %id, error = %e, "decoder role failed; the shared process exits");
                eprintln!("dualpath-decoder: error: {id}: {e}");
                std::process::exit(1);
            }
        }
        Ok(())
    })
}

/// Joins the bus with a loaded stage, opens its ports and serves.
fn launch<S: Stage, P: StagePorts<S>>(
    id: StageId,
    mut stage: S,
    config: &PipelineConfig,
    args: &StageArgs,
    key: RunKey,
    notify: crate::notify::RoleNotifier,
) -> Result<(), PipelineError> {
    let mut rt = Runtime::new(id, config, args, key, notify)?;
    // Declared after the runtime: dropped before its node.
    let mut ports = P::open(&rt.bus, id.wiring(), config, args, &stage)?;
    serve(&mut rt, &mut stage, &mut ports)
}

/// One frame whose input is complete, as a stage's ports deliver it.
struct Arrival<I> {
    frame_id: u64,
    /// When the stage took the frame up (the start of its span).
    start_ns: u64,
    /// Publish-to-receive time of the main input.
    hop_ns: u64,
    /// Bytes copied out of shared memory for the input.
    copied: u64,
    /// The input, or why it cannot be read.
    input: Result<I, PipelineError>,
}

/// What publishing a frame's result made of it, for its report.
struct Published {
    status: ReportStatus,
    text: String,
    /// Bytes copied into shared memory.
    copied: u64,
    end_ns: u64,
}

impl Published {
    /// A result published (`copied` bytes) now.
    fn ok(copied: u64) -> Published {
        Published { status: ReportStatus::Ok, text: String::new(), copied, end_ns: monotonic_ns() }
    }

    /// Nothing published: the input was bad or the stage failed.
    fn failed(e: &PipelineError) -> Published {
        let status =
            if matches!(e, PipelineError::Input(_)) { ReportStatus::BadInput } else { ReportStatus::Failed };
        Published { status, text: e.to_string(), copied: 0, end_ns: monotonic_ns() }
    }
}

/// How one stage's frames arrive over the bus and how its output leaves.
trait StagePorts<S: Stage>: Sized {
    /// Opens the topics of the stage's row of the topology table (`stage`: the loaded stage,
    /// for ports that size their messages by its settings).
    fn open(
        bus: &Bus,
        wiring: &Wiring,
        config: &PipelineConfig,
        args: &StageArgs,
        stage: &S,
    ) -> Result<Self, PipelineError>;
    /// The input listeners to wait on.
    fn listeners(&self) -> Vec<&Listener>;
    /// The next frame whose input is complete; `now` is when the stage takes it up.
    fn next(&mut self, rt: &mut Runtime, now: u64) -> Option<Arrival<S::Input>>;
    /// A cancelled frame: drop what is held for it.
    fn forget(&mut self, _frame_id: u64) {}
    /// Publishes a frame's result.
    fn publish(&mut self, done: Done<S::Output>) -> Result<Published, PipelineError>;
}

/// A frame's result, to publish.
struct Done<O> {
    frame_id: u64,
    /// When the stage took the frame up.
    start_ns: u64,
    result: Result<O, PipelineError>,
    /// A `corrupt` fault asks for a broken message instead.
    corrupt: bool,
}

/// The loop of every stage: sleep on the inputs' events, and for each frame whose input is
/// complete beat `Busy`, inject its fault, run the work (polling control and beating between
/// decode tokens), publish, send the report, beat `Ready`. `Err` is a transport failure: the
/// stage exits and the supervisor restarts it.
fn serve<S: Stage, P: StagePorts<S>>(
    rt: &mut Runtime,
    stage: &mut S,
    ports: &mut P,
) -> Result<(), PipelineError> {
    rt.beat(StageState::Ready, None);
    rt.notify.ready();
    while !rt.should_stop() {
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
            let done = ports.publish(Done { frame_id: fid, start_ns: a.start_ns, result, corrupt })?;
            let mut report =
                StageReport::new(fid, rt.stage, done.status, a.start_ns, done.end_ns).with_text(&done.text);
            report.bytes_copied = a.copied + done.copied;
            report.input_hop_ns = a.hop_ns;
            rt.report(report);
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
    Ok(())
}

/// Sends a tensor message whose header claims more bytes than its payload holds (`corrupt`).
fn send_corrupt(publisher: &TensorPublisher, frame_id: u64) -> Result<(), PipelineError> {
    let mut s = publisher.loan_raw(256)?;
    *s.header_mut() = TensorHeader {
        magic: dualpath_tensorbus::TENSOR_MAGIC,
        version: dualpath_tensorbus::FORMAT_VERSION,
        header_size: dualpath_tensorbus::HEADER_SIZE,
        frame_id,
        producer_id: publisher.producer_id(),
        stage: publisher.stage().code(),
        tensor_count: 1,
        payload_len: 1 << 20,
        ..TensorHeader::default()
    };
    s.send()?;
    Ok(())
}

/// A subscriber a stage reads frames from.
trait Inbox: Sized {
    /// What one message on it is.
    type Item;
    /// Opens the subscriber of `topic`.
    fn open(bus: &Bus, topic: Topic) -> Result<Self, PipelineError>;
    /// Its event listener.
    fn events(&self) -> &Listener;
    /// The next valid item (pending events drained first).
    fn take(&self) -> Option<Self::Item>;
    /// The item's frame id and publish-to-receive time.
    fn stamp(item: &Self::Item) -> (u64, u64);
}

/// Implements [`Inbox`] for a subscriber type of the bus: `stamp` reads the item's frame id
/// and hop.
macro_rules! inbox {
    ($port:ty, $item:ty, |$i:ident| $stamp:expr) => {
        impl Inbox for $port {
            type Item = $item;
            fn open(bus: &Bus, topic: Topic) -> Result<Self, PipelineError> {
                Ok(<$port>::new(bus, topic)?)
            }
            fn events(&self) -> &Listener {
                self.listener()
            }
            fn take(&self) -> Option<$item> {
                let _ = self.drain_events();
                self.next_valid()
            }
            fn stamp($i: &$item) -> (u64, u64) {
                $stamp
            }
        }
    };
}

inbox!(MessageSubscriber<FrameTask>, FrameTask, |t| (t.frame_id, monotonic_ns().saturating_sub(t.issued_ns)));
inbox!(MessageSubscriber<ControlMessage>, ControlMessage, |m| (m.frame_id, 0));
inbox!(TensorSubscriber, TensorSample, |s| (s.frame_id(), s.hop_ns()));

/// A stage input read from the message that brings a frame.
trait Decode: Sized {
    /// The subscriber it arrives on.
    type Inbox: Inbox;
    /// The input and the bytes copied out of shared memory to read it.
    fn decode(item: &<Self::Inbox as Inbox>::Item) -> Result<(Self, u64), PipelineError>;
}

/// `item` as the arrival of a frame taken up at `start_ns`.
fn arrival<I: Decode>(item: &<I::Inbox as Inbox>::Item, start_ns: u64) -> Arrival<I> {
    let (frame_id, hop_ns) = I::Inbox::stamp(item);
    let (input, copied) = match I::decode(item) {
        Ok((input, bytes)) => (Ok(input), bytes),
        Err(e) => (Err(e), 0),
    };
    Arrival { frame_id, start_ns, hop_ns, copied, input }
}

impl Decode for FrameInput {
    type Inbox = MessageSubscriber<FrameTask>;

    fn decode(task: &FrameTask) -> Result<(FrameInput, u64), PipelineError> {
        let frame = task.line.as_str().map_err(|e| e.to_string()).and_then(FrameInput::from_task_line);
        Ok((frame.map_err(PipelineError::Input)?, 0))
    }
}

impl Decode for Pixels {
    type Inbox = TensorSubscriber;

    fn decode(sample: &TensorSample) -> Result<(Pixels, u64), PipelineError> {
        let (values, bytes) = matrix_of(sample, 0, "pixel_values")?;
        Ok((Pixels { values, grid: grid_of(sample, 1)? }, bytes))
    }
}

impl Decode for Features {
    type Inbox = TensorSubscriber;

    /// The four maps and the grid, copied into candle tensors.
    fn decode(sample: &TensorSample) -> Result<(Features, u64), PipelineError> {
        let mut maps = Vec::with_capacity(4);
        let mut copied = 0;
        for i in 0..4 {
            let (t, bytes) = matrix_of(sample, i, &format!("feature map {i}"))?;
            maps.push(t);
            copied += bytes;
        }
        let grid = grid_of(sample, 4)?;
        let embeds = maps.remove(0);
        Ok((Features { vision: VisionOutput { embeds, deepstack: maps }, grid }, copied))
    }
}

/// The grid `(t, h, w)` stored as tensor `index` of a sample.
fn grid_of(sample: &TensorSample, index: usize) -> Result<[usize; 3], PipelineError> {
    let g = sample.as_slice::<i64>(index)?;
    if g.len() != 3 || g.iter().any(|&v| v <= 0) {
        return Err(PipelineError::Stage(format!("bad image_grid_thw {g:?}")));
    }
    Ok([g[0] as usize, g[1] as usize, g[2] as usize])
}

/// Tensor `index` of a sample as a `[rows, cols]` candle tensor (one copy) and its bytes.
fn matrix_of(sample: &TensorSample, index: usize, what: &str) -> Result<(Tensor, u64), PipelineError> {
    let v = sample.tensor(index)?;
    let shape = v.shape();
    if shape.len() != 2 {
        return Err(PipelineError::Stage(format!("{what} has shape {shape:?}")));
    }
    let data = v.as_slice::<f32>()?;
    if data.len() != shape[0] * shape[1] {
        return Err(PipelineError::Stage(format!(
            "{} values for a [{}, {}] tensor",
            data.len(),
            shape[0],
            shape[1]
        )));
    }
    // One copy into the framework's storage, which candle needs.
    let t = Tensor::from_slice(data, (shape[0], shape[1]), &Device::Cpu)?;
    Ok((t, std::mem::size_of_val(data) as u64))
}

/// A stage output and the publisher of the stage's output topic.
trait Encode {
    /// The publisher.
    type Outbox;
    /// Opens the publisher of `topic`.
    fn open(bus: &Bus, topic: Topic) -> Result<Self::Outbox, PipelineError>;
    /// Publishes the output of `frame_id`, whose work started at `start_ns` (`corrupt`: a
    /// broken message instead); returns the bytes copied into shared memory.
    fn encode(
        &self,
        out: &Self::Outbox,
        frame_id: u64,
        start_ns: u64,
        corrupt: bool,
    ) -> Result<u64, PipelineError>;
}

/// A stage output written as one tensor sample.
trait TensorOutput {
    /// First guess of the sample's size.
    const BYTES: usize;
    /// The sample's tensors.
    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError>;
    /// Fills the loaned sample; returns the bytes copied into it.
    fn write(&self, sample: &mut TensorSampleMut) -> Result<u64, PipelineError>;
}

impl<T: TensorOutput> Encode for T {
    type Outbox = TensorPublisher;

    fn open(bus: &Bus, topic: Topic) -> Result<TensorPublisher, PipelineError> {
        Ok(TensorPublisher::new(bus, topic, T::BYTES)?)
    }

    fn encode(
        &self,
        out: &TensorPublisher,
        fid: u64,
        start: u64,
        corrupt: bool,
    ) -> Result<u64, PipelineError> {
        if corrupt {
            send_corrupt(out, fid)?;
            return Ok(0);
        }
        let mut s = out.loan(fid, &self.specs()?)?;
        s.set_start_ns(start);
        let copied = self.write(&mut s)?;
        s.send()?;
        Ok(copied)
    }
}

/// The grid `(t, h, w)` as the `image_grid_thw` tensor holds it.
fn grid_tensor(g: [usize; 3]) -> [i64; 3] {
    [g[0] as i64, g[1] as i64, g[2] as i64]
}

/// The tensors of a `pixels` message: the patches `[patches, patch_dim]` and the grid.
fn pixels_specs(patches: usize, patch_dim: usize) -> [TensorSpec; 2] {
    [
        TensorSpec::new("pixel_values", DType::F32, &[patches, patch_dim]),
        TensorSpec::new("image_grid_thw", DType::I64, &[1, 3]),
    ]
}

impl TensorOutput for Preprocessed {
    const BYTES: usize = 4 << 20;

    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError> {
        Ok(pixels_specs(self.num_patches(), self.patch_dim).to_vec())
    }

    fn write(&self, s: &mut TensorSampleMut) -> Result<u64, PipelineError> {
        // The processor writes its own buffer; one copy into shared memory.
        s.tensor_mut::<f32>(0)?.copy_from_slice(&self.pixel_values);
        s.tensor_mut::<i64>(1)?.copy_from_slice(&grid_tensor(self.grid_thw));
        Ok(std::mem::size_of_val(self.pixel_values.as_slice()) as u64)
    }
}

impl TensorOutput for Features {
    const BYTES: usize = 1 << 20;

    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError> {
        let (n, d) = self.vision.embeds.dims2()?;
        let maps =
            dualpath_qwen3vl::FEATURE_MAP_NAMES.iter().map(|name| TensorSpec::new(name, DType::F32, &[n, d]));
        Ok(maps.chain([TensorSpec::new("image_grid_thw", DType::I64, &[1, 3])]).collect())
    }

    fn write(&self, s: &mut TensorSampleMut) -> Result<u64, PipelineError> {
        let mut copied = 0;
        for (i, t) in self.vision.feature_maps().into_iter().enumerate() {
            // One copy out of candle's storage into the loaned sample.
            copied += copy_tensor_into(t, s.tensor_mut::<f32>(i)?)? as u64;
        }
        s.tensor_mut::<i64>(4)?.copy_from_slice(&grid_tensor(self.grid));
        Ok(copied)
    }
}

/// The arbiter's output: P_complex.
impl Encode for f32 {
    type Outbox = MessagePublisher<PComplex>;

    fn open(bus: &Bus, topic: Topic) -> Result<Self::Outbox, PipelineError> {
        Ok(MessagePublisher::new(bus, topic)?)
    }

    fn encode(&self, out: &Self::Outbox, fid: u64, start: u64, corrupt: bool) -> Result<u64, PipelineError> {
        let mut msg = PComplex::new(fid, *self, start, monotonic_ns());
        if corrupt {
            msg.version = 99;
        }
        out.send(msg)?;
        Ok(0)
    }
}

/// The ports of a stage with one input and one output: preprocess (frame task -> pixels),
/// encoder (pixels -> features) and arbiter (features -> P_complex).
struct Pipe<I: Decode, O: Encode> {
    input: I::Inbox,
    output: O::Outbox,
}

impl<I: Decode, O: Encode, S: Stage<Input = I, Output = O>> StagePorts<S> for Pipe<I, O> {
    fn open(bus: &Bus, w: &Wiring, _: &PipelineConfig, _: &StageArgs, _: &S) -> Result<Self, PipelineError> {
        Ok(Pipe { input: Inbox::open(bus, w.inputs[0])?, output: O::open(bus, w.outputs[0])? })
    }

    fn listeners(&self) -> Vec<&Listener> {
        vec![self.input.events()]
    }

    fn next(&mut self, _: &mut Runtime, now: u64) -> Option<Arrival<I>> {
        // The sample is released as soon as its values are copied out.
        Some(arrival(&self.input.take()?, now))
    }

    fn publish(&mut self, done: Done<O>) -> Result<Published, PipelineError> {
        match done.result {
            Ok(out) => {
                Ok(Published::ok(out.encode(&self.output, done.frame_id, done.start_ns, done.corrupt)?))
            }
            Err(e) => Ok(Published::failed(&e)),
        }
    }
}

/// The preprocess stage's ports: frame tasks in, pixels out, and, on a serving instance, the
/// camera frames the tasks name. Every camera frame a client sends reaches this stage's
/// subscriber; the stage holds the newest ones (in shared memory, not copied) until the
/// supervisor dispatches one or a later frame of the same source shows it will never be.
struct PreprocessPorts {
    tasks: MessageSubscriber<FrameTask>,
    camera: Option<CameraSubscriber>,
    /// Camera frames received, oldest first.
    held: VecDeque<CameraSample>,
    output: TensorPublisher,
    /// The processor's settings: a camera frame's output sample is loaned at its size.
    image: dualpath_qwen3vl::preprocess::ImageProcessorConfig,
}

impl PreprocessPorts {
    /// Takes every camera frame received into `held`, keeping at most `FRAME_BUFFER - 1`
    /// (one more may be in work): to make room for a new one, the oldest goes first.
    fn gather(&mut self) {
        let Some(camera) = &self.camera else { return };
        loop {
            match camera.has_samples() {
                Ok(true) => {}
                Ok(false) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "camera frame receive failed");
                    break;
                }
            }
            if self.held.len() >= FRAME_BUFFER - 1 {
                self.held.pop_front();
            }
            match camera.next() {
                Ok(Some(sample)) => self.held.push_back(sample),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "camera frame receive failed");
                    break;
                }
            }
        }
    }

    /// The `pixels` sample a camera frame's patches will be written into, sized for the frame;
    /// `None` when the header does not describe an image (the work says why) or the loan
    /// fails (the patches are then computed in this process and copied).
    fn loan_for(&self, frame: &CameraSample, frame_id: u64) -> Option<DetachedTensorSample> {
        let h = frame.header();
        h.check_layout(frame.payload().len()).ok()?;
        let grid =
            dualpath_qwen3vl::preprocess::output_grid(h.width as usize, h.height as usize, &self.image)
                .ok()?;
        match self.output.loan(frame_id, &pixels_specs(grid[1] * grid[2], self.image.patch_dim())) {
            Ok(s) => Some(s.detach()),
            Err(e) => {
                tracing::warn!(frame_id, error = %e, "pixels loan failed; the patches are copied instead");
                None
            }
        }
    }

    /// The held sample of `(source_id, frame_id)` (gathered first). Older frames of the same
    /// source are released: the supervisor dispatches a source's frames in the order they came.
    fn take_camera(&mut self, source_id: u64, frame_id: u64) -> Result<CameraSample, PipelineError> {
        let at = self.held.iter().position(|s| {
            let h = s.header();
            h.source_id == source_id && h.frame_id == frame_id
        });
        let Some(at) = at else {
            return Err(PipelineError::Input(format!(
                "camera frame {frame_id} of source {source_id} is not in shared memory any more \
                 (sent before this stage started, or overwritten by {} newer frames)",
                FRAME_BUFFER - 1
            )));
        };
        let sample = self.held.remove(at).expect("position is in range");
        let mut i = 0;
        self.held.retain(|s| {
            i += 1;
            i > at || s.header().source_id != source_id
        });
        Ok(sample)
    }
}

impl StagePorts<Preprocessor> for PreprocessPorts {
    fn open(
        bus: &Bus,
        w: &Wiring,
        _: &PipelineConfig,
        args: &StageArgs,
        stage: &Preprocessor,
    ) -> Result<Self, PipelineError> {
        let camera = if args.live { Some(CameraSubscriber::new(bus.node(), bus.instance())?) } else { None };
        Ok(PreprocessPorts {
            tasks: Inbox::open(bus, w.inputs[0])?,
            camera,
            held: VecDeque::new(),
            output: Preprocessed::open(bus, w.outputs[0])?,
            image: stage.image_config().clone(),
        })
    }

    fn listeners(&self) -> Vec<&Listener> {
        let mut l = vec![self.tasks.events()];
        l.extend(self.camera.as_ref().map(|c| c.listener()));
        l
    }

    fn next(&mut self, _: &mut Runtime, now: u64) -> Option<Arrival<ImageInput>> {
        self.gather();
        let task = self.tasks.take()?;
        let (frame_id, hop_ns) = <MessageSubscriber<FrameTask> as Inbox>::stamp(&task);
        let input = FrameInput::decode(&task).and_then(|(frame, _)| match frame.image {
            ImageRef::File(path) => Ok(ImageInput::File(path)),
            ImageRef::Camera { source_id, frame_id: camera_id } => {
                self.take_camera(source_id, camera_id).map(|frame| {
                    let into = self.loan_for(&frame, frame_id);
                    ImageInput::Camera { frame, into }
                })
            }
        });
        Some(Arrival { frame_id, start_ns: now, hop_ns, copied: 0, input })
    }

    fn publish(&mut self, done: Done<Patches>) -> Result<Published, PipelineError> {
        match done.result {
            Ok(Patches::Owned(out)) => {
                Ok(Published::ok(out.encode(&self.output, done.frame_id, done.start_ns, done.corrupt)?))
            }
            Ok(Patches::Loaned(mut sample)) => {
                if done.corrupt {
                    drop(sample);
                    send_corrupt(&self.output, done.frame_id)?;
                } else {
                    sample.set_start_ns(done.start_ns);
                    self.output.send_detached(sample)?;
                }
                // Written in place: nothing copied.
                Ok(Published::ok(0))
            }
            Err(e) => Ok(Published::failed(&e)),
        }
    }
}

/// What a decoder holds for a frame until it can answer.
#[derive(Default)]
struct Pending {
    input: Option<FrameInput>,
    features: Option<Arrival<Features>>,
    routed: bool,
}

/// Frames a decoder keeps waiting for their missing parts, at most.
const MAX_PENDING: usize = 8;

/// A decoder's ports: it joins the frame task (for the prompt), the features and, unless it
/// is the speculative fast decoder, the route, by frame id.
struct DecoderPorts {
    features: TensorSubscriber,
    frames: MessageSubscriber<FrameTask>,
    routes: MessageSubscriber<ControlMessage>,
    answers: MessagePublisher<DecoderAnswer>,
    path: DecodePath,
    needs_route: bool,
    pending: BTreeMap<u64, Pending>,
}

impl DecoderPorts {
    /// Reads what arrived on the three inputs into `pending`.
    fn gather(&mut self, rt: &mut Runtime) {
        while let Some(task) = self.frames.take() {
            match FrameInput::decode(&task) {
                Ok((input, _)) => self.pending.entry(task.frame_id).or_default().input = Some(input),
                Err(e) => tracing::warn!(frame_id = task.frame_id, error = %e, "unusable frame task"),
            }
        }
        while let Some(m) = self.routes.take() {
            // Speculative: every frame is answered, whatever its route (the fast answer is the
            // slow frame's fallback).
            let Some(route) = m.route().filter(|_| self.needs_route) else { continue };
            if route == self.path {
                self.pending.entry(m.frame_id).or_default().routed = true;
            } else {
                // Not ours: nothing to do for this frame.
                self.pending.remove(&m.frame_id);
                rt.cancelled.insert(m.frame_id);
            }
        }
        while let Some(sample) = self.features.take() {
            let fid = sample.frame_id();
            if rt.cancelled.contains(&fid) {
                continue;
            }
            let a = arrival::<Features>(&sample, sample.received_ns());
            match &a.input {
                Ok(_) => self.pending.entry(fid).or_default().features = Some(a),
                Err(e) => {
                    let now = monotonic_ns();
                    rt.report(
                        StageReport::new(fid, rt.stage, ReportStatus::Failed, now, now)
                            .with_text(&e.to_string()),
                    )
                }
            }
        }
        while self.pending.len() > MAX_PENDING {
            self.pending.pop_first();
        }
    }
}

impl StagePorts<Decoder> for DecoderPorts {
    fn open(
        bus: &Bus,
        w: &Wiring,
        config: &PipelineConfig,
        _: &StageArgs,
        _: &Decoder,
    ) -> Result<Self, PipelineError> {
        let [features, frames, routes] = w.inputs else {
            return Err(PipelineError::Config(format!("{} joins features, frames and routes", w.stage)));
        };
        let path = w
            .stage
            .decode_path()
            .ok_or_else(|| PipelineError::Config(format!("{} is not a decoder", w.stage)))?;
        Ok(DecoderPorts {
            features: Inbox::open(bus, *features)?,
            frames: Inbox::open(bus, *frames)?,
            routes: Inbox::open(bus, *routes)?,
            answers: MessagePublisher::new(bus, w.outputs[0])?,
            path,
            // The fast decoder runs on every frame when speculative; otherwise it waits for
            // its route.
            needs_route: !(path == DecodePath::Fast && config.gates.speculative_fast),
            pending: BTreeMap::new(),
        })
    }

    fn listeners(&self) -> Vec<&Listener> {
        vec![self.frames.listener(), self.features.listener(), self.routes.listener()]
    }

    fn next(&mut self, rt: &mut Runtime, _: u64) -> Option<Arrival<DecodeInput>> {
        self.gather(rt);
        let fid = *self.pending.iter().find_map(|(fid, p)| {
            let ready = p.input.is_some()
                && p.features.is_some()
                && (!self.needs_route || p.routed)
                && !rt.cancelled.contains(fid);
            ready.then_some(fid)
        })?;
        let p = self.pending.remove(&fid)?;
        let (frame, a) = (p.input?, p.features?);
        let input = a.input.map(|features| DecodeInput { frame, features });
        Some(Arrival {
            frame_id: a.frame_id,
            start_ns: a.start_ns,
            hop_ns: a.hop_ns,
            copied: a.copied,
            input,
        })
    }

    fn forget(&mut self, fid: u64) {
        self.pending.remove(&fid);
    }

    fn publish(&mut self, done: Done<DecodeResult>) -> Result<Published, PipelineError> {
        let (fid, start, end_ns) = (done.frame_id, done.start_ns, monotonic_ns());
        let (status, text, tokens) = match done.result {
            Ok(r) if r.cancelled => (ReportStatus::Cancelled, String::new(), r.tokens),
            Ok(r) => (ReportStatus::Ok, r.text, r.tokens),
            Err(e) => (ReportStatus::Failed, e.to_string(), 0),
        };
        let mut msg = DecoderAnswer::new(fid, self.path, status, &text, tokens as u32, start, end_ns);
        if done.corrupt {
            msg.version = 99;
        }
        self.answers.send(msg)?;
        // The answer carries the text; the report only the status.
        Ok(Published { status, text: String::new(), copied: 0, end_ns })
    }
}
