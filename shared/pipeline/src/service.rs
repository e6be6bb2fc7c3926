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

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use dualpath_qwen3vl::VisionOutput;
use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    monotonic_ns, wait_any, Bus, ControlKind, ControlMessage, DType, DecoderAnswer, FrameTask, Heartbeater,
    InstanceId, MessagePublisher, MessageSubscriber, PComplex, RecvError, ReportStatus, StageId, StageReport,
    StageState, TensorHeader, TensorPublisher, TensorSample, TensorSpec, TensorSubscriber, Topic,
};

/// An iceoryx2 event listener of this transport.
type Listener = dualpath_tensorbus::iceoryx2::port::listener::Listener<
    dualpath_tensorbus::iceoryx2::prelude::ipc::Service,
>;

use crate::config::PipelineConfig;
use crate::fault::{FaultKind, FaultPlan, FaultSpec, GARBAGE_TEXT};
use crate::scene::FrameInput;
use crate::signal;
use crate::stage::arbiter::ArbiterStage;
use crate::stage::decoder::Decoder;
use crate::stage::encoder::Encoder;
use crate::stage::preprocess::Preprocessor;
use crate::stage::{copy_tensor_into, tensor_from_slice};
use crate::PipelineError;

/// A stage process's command line: `--config FILE --instance ID [--fault SPEC]...`.
#[derive(Debug, Clone)]
pub struct StageArgs {
    /// The run config.
    pub config: PathBuf,
    /// The pipeline instance to join.
    pub instance: String,
    /// Faults (in addition to the config's).
    pub faults: Vec<FaultSpec>,
}

impl StageArgs {
    /// Parses the arguments after the program name.
    pub fn parse(args: impl IntoIterator<Item = String>) -> Result<StageArgs, String> {
        let mut config = None;
        let mut instance = None;
        let mut faults = Vec::new();
        let mut it = args.into_iter();
        while let Some(a) = it.next() {
            let mut value = |name: &str| it.next().ok_or_else(|| format!("{name} needs a value"));
            match a.as_str() {
                "--config" => config = Some(PathBuf::from(value("--config")?)),
                "--instance" => instance = Some(value("--instance")?),
                "--fault" => faults.push(value("--fault")?.parse::<FaultSpec>()?),
                other => return Err(format!("unexpected argument `{other}`")),
            }
        }
        Ok(StageArgs {
            config: config.ok_or("--config FILE is required")?,
            instance: instance.ok_or("--instance ID is required")?,
            faults,
        })
    }

    /// The usage line of a stage binary.
    pub fn usage(stage: StageId) -> String {
        format!(
            "usage: dualpath-{} --config FILE --instance ID [--fault STAGE:KIND@FRAME[:MS]]...\n\
             A stage process of the dualpath pipeline, normally started by the supervisor (`dualpath run`).",
            stage.name()
        )
    }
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
    // Declared last: ports are dropped before their node.
    bus: Bus,
}

impl Runtime {
    fn new(stage: StageId, config: &PipelineConfig, args: &StageArgs) -> Result<Runtime, PipelineError> {
        let instance = InstanceId::new(&args.instance)?;
        let bus = Bus::open(&instance, stage, config.supervisor.bus_options())?;
        let heartbeat = Heartbeater::new(&bus)?;
        let control = MessageSubscriber::new(&bus, Topic::Control)?;
        let reports = MessagePublisher::new(&bus, Topic::Report(stage))?;
        let specs = crate::run::merged_faults(config, &args.faults);
        let rt = Runtime {
            stage,
            heartbeat,
            control,
            reports,
            faults: FaultPlan::for_stage(stage, &specs),
            interval: Duration::from_millis(config.supervisor.heartbeat_interval_ms),
            last_beat: Instant::now(),
            cancelled: BTreeSet::new(),
            stopping: false,
            // SAFETY: getppid has no preconditions.
            parent: unsafe { libc::getppid() },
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
        self.last_beat = Instant::now();
    }

    /// Reads control messages; returns the frames cancelled by this call.
    fn poll_control(&mut self) -> Vec<u64> {
        let mut newly = Vec::new();
        let _ = self.control.drain_events();
        loop {
            match self.control.try_receive() {
                Ok(Some(m)) if m.is_for(self.stage) => match m.kind() {
                    Some(ControlKind::Shutdown) => self.stopping = true,
                    Some(ControlKind::CancelFrame) => {
                        self.cancelled.insert(m.frame_id);
                        newly.push(m.frame_id);
                    }
                    _ => {}
                },
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(RecvError::Rejected(_)) => {}
                Err(RecvError::Bus(e)) => {
                    tracing::warn!(error = %e, "control receive failed");
                    break;
                }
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
        let f = self.faults.take(frame_id)?;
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
            FaultKind::Corrupt | FaultKind::Garbage => {}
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

/// Runs `stage` until it is told to stop. Errors before `Ready` (config, model, bus) are
/// returned (the binary prints them and exits 1); per-frame problems are reports.
pub fn run_stage(stage: StageId, args: &StageArgs) -> Result<(), PipelineError> {
    signal::install_stop_handlers()?;
    // Die with the supervisor rather than linger as an orphan holding shared memory.
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
    }
    let config = PipelineConfig::from_file(&args.config)?;
    let _span = tracing::info_span!("stage", stage = %stage, pid = std::process::id()).entered();
    match stage {
        StageId::Preprocess => preprocess_loop(&config, args),
        StageId::Encoder => encoder_loop(&config, args),
        StageId::Arbiter => arbiter_loop(&config, args),
        StageId::FastDecoder => decoder_loop(&config, args, DecodePath::Fast),
        StageId::SlowDecoder => decoder_loop(&config, args, DecodePath::Slow),
        StageId::Supervisor => Err(PipelineError::Config("the supervisor is not a stage".into())),
    }
}

fn is_corrupt(f: &Option<FaultSpec>) -> bool {
    matches!(f, Some(FaultSpec { kind: FaultKind::Corrupt, .. }))
}

/// Sends a tensor message whose header claims more bytes than its payload holds (`corrupt`).
fn send_corrupt(publisher: &TensorPublisher, frame_id: u64, stage: StageId) -> Result<(), PipelineError> {
    let mut s = publisher.loan_raw(256)?;
    *s.header_mut() = TensorHeader {
        magic: dualpath_tensorbus::TENSOR_MAGIC,
        version: dualpath_tensorbus::FORMAT_VERSION,
        header_size: dualpath_tensorbus::HEADER_SIZE,
        frame_id,
        producer_id: publisher.producer_id(),
        stage: stage.code(),
        tensor_count: 1,
        payload_len: 1 << 20,
        ..TensorHeader::default()
    };
    s.send()?;
    tracing::warn!(frame_id, "fault injection: sent a corrupt header");
    Ok(())
}

/// The input port of a single-input stage (preprocess: frame tasks; encoder, arbiter: tensors).
trait StageInput {
    type Item;
    /// The next valid item (rejected ones are logged by the port and skipped).
    fn next(&self) -> Option<Self::Item>;
    fn frame_id(item: &Self::Item) -> u64;
    /// Publish-to-receive time of the item.
    fn hop_ns(item: &Self::Item) -> u64;
    fn drain(&self);
    fn listener(&self) -> &Listener;
}

impl StageInput for MessageSubscriber<FrameTask> {
    type Item = FrameTask;
    fn next(&self) -> Option<FrameTask> {
        self.next_valid()
    }
    fn frame_id(t: &FrameTask) -> u64 {
        t.frame_id
    }
    fn hop_ns(t: &FrameTask) -> u64 {
        monotonic_ns().saturating_sub(t.issued_ns)
    }
    fn drain(&self) {
        let _ = self.drain_events();
    }
    fn listener(&self) -> &Listener {
        MessageSubscriber::listener(self)
    }
}

impl StageInput for TensorSubscriber {
    type Item = TensorSample;
    fn next(&self) -> Option<TensorSample> {
        self.next_valid()
    }
    fn frame_id(s: &TensorSample) -> u64 {
        s.frame_id()
    }
    fn hop_ns(s: &TensorSample) -> u64 {
        s.hop_ns()
    }
    fn drain(&self) {
        let _ = self.drain_events();
    }
    fn listener(&self) -> &Listener {
        TensorSubscriber::listener(self)
    }
}

/// The loop of a single-input stage: sleep on the input's event, and for each item beat
/// `Busy`, inject its fault, run `work` (which publishes the output and returns the frame's
/// report), send the report with the input hop, beat `Ready`. `Err` from `work` is a transport
/// failure: the stage exits and the supervisor restarts it.
fn serve<I: StageInput>(
    rt: &mut Runtime,
    input: &I,
    mut work: impl FnMut(&mut Runtime, I::Item, u64, &Option<FaultSpec>) -> Result<StageReport, PipelineError>,
) -> Result<(), PipelineError> {
    rt.beat(StageState::Ready, None);
    while !rt.should_stop() {
        rt.poll_control();
        input.drain();
        while let Some(item) = input.next() {
            let start = monotonic_ns();
            let fid = I::frame_id(&item);
            let hop = I::hop_ns(&item);
            rt.beat(StageState::Busy, Some(fid));
            let fault = rt.fault(fid);
            let _span = tracing::info_span!("frame", stage = %rt.stage, frame_id = fid).entered();
            let mut report = work(rt, item, start, &fault)?;
            report.input_hop_ns = hop;
            rt.report(report);
            rt.beat(StageState::Ready, Some(fid));
            if rt.should_stop() {
                break;
            }
        }
        rt.beat_if_due(StageState::Ready, None);
        rt.wait(&[input.listener()]);
    }
    rt.beat(StageState::Stopping, None);
    Ok(())
}

/// The report of a frame whose work returned `result` (the bytes copied, or why it failed).
fn report_of(rt: &Runtime, fid: u64, start: u64, result: Result<u64, PipelineError>) -> StageReport {
    match result {
        Ok(copied) => {
            let mut r = StageReport::new(fid, rt.stage, ReportStatus::Ok, start, monotonic_ns());
            r.bytes_copied = copied;
            r
        }
        Err(e) => StageReport::new(fid, rt.stage, ReportStatus::Failed, start, monotonic_ns())
            .with_text(&e.to_string()),
    }
}

fn preprocess_loop(config: &PipelineConfig, args: &StageArgs) -> Result<(), PipelineError> {
    let pre = Preprocessor::load(config)?;
    let mut rt = Runtime::new(StageId::Preprocess, config, args)?;
    let w = StageId::Preprocess.wiring();
    let frames = MessageSubscriber::<FrameTask>::new(&rt.bus, w.inputs[0])?;
    let pixels = TensorPublisher::new(&rt.bus, w.outputs[0], 4 << 20)?;
    serve(&mut rt, &frames, |rt, task, start, fault| {
        let fid = task.frame_id;
        let input = task.line.as_str().map_err(|e| e.to_string()).and_then(FrameInput::from_task_line);
        let px = match input.and_then(|i| pre.run(&i)) {
            Ok(px) => px,
            Err(reason) => {
                return Ok(StageReport::new(fid, rt.stage, ReportStatus::BadInput, start, monotonic_ns())
                    .with_text(&reason))
            }
        };
        if is_corrupt(fault) {
            send_corrupt(&pixels, fid, rt.stage)?;
            return Ok(report_of(rt, fid, start, Ok(0)));
        }
        let specs = [
            TensorSpec::new("pixel_values", DType::F32, &[px.num_patches(), px.patch_dim]),
            TensorSpec::new("image_grid_thw", DType::I64, &[1, 3]),
        ];
        let mut s = pixels.loan(fid, &specs)?;
        s.set_start_ns(start);
        // The processor writes its own buffer; one copy into shared memory.
        s.tensor_mut::<f32>(0)?.copy_from_slice(&px.pixel_values);
        let g = px.grid_thw;
        s.tensor_mut::<i64>(1)?.copy_from_slice(&[g[0] as i64, g[1] as i64, g[2] as i64]);
        s.send()?;
        Ok(report_of(rt, fid, start, Ok((px.pixel_values.len() * 4) as u64)))
    })
}

fn grid_of(sample: &TensorSample, index: usize) -> Result<[usize; 3], PipelineError> {
    let g = sample.as_slice::<i64>(index)?;
    if g.len() != 3 || g.iter().any(|&v| v <= 0) {
        return Err(PipelineError::Stage(format!("bad image_grid_thw {g:?}")));
    }
    Ok([g[0] as usize, g[1] as usize, g[2] as usize])
}

fn encoder_loop(config: &PipelineConfig, args: &StageArgs) -> Result<(), PipelineError> {
    let enc = Encoder::load(config)?;
    let mut rt = Runtime::new(StageId::Encoder, config, args)?;
    let w = StageId::Encoder.wiring();
    let pixels = TensorSubscriber::new(&rt.bus, w.inputs[0])?;
    let features = TensorPublisher::new(&rt.bus, w.outputs[0], 1 << 20)?;
    serve(&mut rt, &pixels, |rt, sample, start, fault| {
        let fid = sample.frame_id();
        let computed = (|| -> Result<_, PipelineError> {
            let view = sample.tensor(0)?;
            let shape = view.shape();
            if shape.len() != 2 {
                return Err(PipelineError::Stage(format!("pixel_values has shape {shape:?}")));
            }
            let grid = grid_of(&sample, 1)?;
            // One copy out of shared memory into candle's storage.
            let px = tensor_from_slice(view.as_slice::<f32>()?, shape[0], shape[1], enc.device())?;
            Ok((enc.run(&px, grid)?, grid, (shape[0] * shape[1] * 4) as u64))
        })();
        // Release the input sample before publishing.
        drop(sample);
        let (out, grid, mut copied) = match computed {
            Ok(c) => c,
            Err(e) => return Ok(report_of(rt, fid, start, Err(e))),
        };
        if is_corrupt(fault) {
            send_corrupt(&features, fid, StageId::Encoder)?;
            return Ok(report_of(rt, fid, start, Ok(copied)));
        }
        let (n, d) = out.embeds.dims2()?;
        let mut specs: Vec<TensorSpec> = dualpath_qwen3vl::FEATURE_MAP_NAMES
            .iter()
            .map(|name| TensorSpec::new(name, DType::F32, &[n, d]))
            .collect();
        specs.push(TensorSpec::new("image_grid_thw", DType::I64, &[1, 3]));
        let mut s = features.loan(fid, &specs)?;
        s.set_start_ns(start);
        for (i, t) in out.feature_maps().into_iter().enumerate() {
            // One copy out of candle's storage into the loaned sample.
            copied += copy_tensor_into(t, s.tensor_mut::<f32>(i)?)? as u64;
        }
        s.tensor_mut::<i64>(4)?.copy_from_slice(&[grid[0] as i64, grid[1] as i64, grid[2] as i64]);
        s.send()?;
        Ok(report_of(rt, fid, start, Ok(copied)))
    })
}

/// The four maps and the grid of a features sample, copied into candle tensors.
fn features_of(
    sample: &TensorSample,
    device: &Device,
) -> Result<(VisionOutput, [usize; 3], u64), PipelineError> {
    let mut maps = Vec::with_capacity(4);
    let mut copied = 0u64;
    for i in 0..4 {
        let v = sample.tensor(i)?;
        let shape = v.shape();
        if shape.len() != 2 {
            return Err(PipelineError::Stage(format!("feature map {i} has shape {shape:?}")));
        }
        let data = v.as_slice::<f32>()?;
        copied += std::mem::size_of_val(data) as u64;
        maps.push(tensor_from_slice(data, shape[0], shape[1], device)?);
    }
    let grid = grid_of(sample, 4)?;
    let embeds = maps.remove(0);
    Ok((VisionOutput { embeds, deepstack: maps }, grid, copied))
}

fn arbiter_loop(config: &PipelineConfig, args: &StageArgs) -> Result<(), PipelineError> {
    let arb = ArbiterStage::load(config)?;
    let mut rt = Runtime::new(StageId::Arbiter, config, args)?;
    let w = StageId::Arbiter.wiring();
    let features = TensorSubscriber::new(&rt.bus, w.inputs[0])?;
    let scores = MessagePublisher::<PComplex>::new(&rt.bus, w.outputs[0])?;
    serve(&mut rt, &features, |rt, sample, start, fault| {
        let fid = sample.frame_id();
        let scored = features_of(&sample, &Device::Cpu).and_then(|(v, _, copied)| {
            drop(sample);
            let maps: Vec<Tensor> = v.feature_maps().into_iter().cloned().collect();
            Ok((arb.score(&maps)?, copied))
        });
        let (p, copied) = match scored {
            Ok(s) => s,
            Err(e) => return Ok(report_of(rt, fid, start, Err(e))),
        };
        let mut msg = PComplex::new(fid, p, start, monotonic_ns());
        if is_corrupt(fault) {
            msg.version = 99;
            tracing::warn!(frame_id = fid, "fault injection: corrupt P_complex message");
        }
        scores.send(msg)?;
        Ok(report_of(rt, fid, start, Ok(copied)))
    })
}

/// What a decoder holds for a frame until it can answer.
#[derive(Default)]
struct Pending {
    input: Option<FrameInput>,
    features: Option<(VisionOutput, [usize; 3], u64, u64, u64)>, // + bytes copied, hop ns, received ns
    route: Option<DecodePath>,
}

/// Frames a decoder keeps waiting for their missing parts, at most.
const MAX_PENDING: usize = 8;

fn decoder_loop(config: &PipelineConfig, args: &StageArgs, kind: DecodePath) -> Result<(), PipelineError> {
    let (stage, my_route) = (StageId::decoder(kind), kind);
    let w = stage.wiring();
    // The fast decoder runs on every frame when speculative; otherwise it waits for its route.
    let needs_route = !(kind == DecodePath::Fast && config.gates.speculative_fast);
    let mut dec = Decoder::load(config, kind)?;
    let mut rt = Runtime::new(stage, config, args)?;
    let [features, frames, routes] = w.inputs else {
        return Err(PipelineError::Config(format!("{stage} joins features, frames and routes")));
    };
    let features = TensorSubscriber::new(&rt.bus, *features)?;
    let frames = MessageSubscriber::<FrameTask>::new(&rt.bus, *frames)?;
    let routes = MessageSubscriber::<ControlMessage>::new(&rt.bus, *routes)?;
    let answers = MessagePublisher::<DecoderAnswer>::new(&rt.bus, w.outputs[0])?;
    let mut pending: BTreeMap<u64, Pending> = BTreeMap::new();
    rt.beat(StageState::Ready, None);
    while !rt.should_stop() {
        for fid in rt.poll_control() {
            pending.remove(&fid);
        }
        let _ = frames.drain_events();
        while let Some(task) = frames.next_valid() {
            match task.line.as_str().map_err(|e| e.to_string()).and_then(FrameInput::from_task_line) {
                Ok(input) => pending.entry(task.frame_id).or_default().input = Some(input),
                Err(e) => tracing::warn!(frame_id = task.frame_id, error = %e, "unusable frame task"),
            }
        }
        let _ = routes.drain_events();
        while let Some(m) = routes.next_valid() {
            let Some(route) = m.route() else { continue };
            if !needs_route {
                // Speculative: every frame is answered, whatever its route (the fast answer is
                // the slow frame's fallback).
                continue;
            }
            if route == my_route {
                pending.entry(m.frame_id).or_default().route = Some(route);
            } else {
                // Not ours: nothing to do for this frame.
                pending.remove(&m.frame_id);
                rt.cancelled.insert(m.frame_id);
            }
        }
        let _ = features.drain_events();
        while let Some(sample) = features.next_valid() {
            let fid = sample.frame_id();
            if rt.cancelled.contains(&fid) {
                continue;
            }
            let hop = sample.hop_ns();
            let received = sample.received_ns();
            match features_of(&sample, &Device::Cpu) {
                Ok((v, grid, copied)) => {
                    pending.entry(fid).or_default().features = Some((v, grid, copied, hop, received))
                }
                Err(e) => {
                    let now = monotonic_ns();
                    rt.report(
                        StageReport::new(fid, stage, ReportStatus::Failed, now, now)
                            .with_text(&e.to_string()),
                    )
                }
            }
        }
        while pending.len() > MAX_PENDING {
            pending.pop_first();
        }
        let ready: Vec<u64> = pending
            .iter()
            .filter(|(fid, p)| {
                p.input.is_some()
                    && p.features.is_some()
                    && (!needs_route || p.route.is_some())
                    && !rt.cancelled.contains(fid)
            })
            .map(|(fid, _)| *fid)
            .collect();
        for fid in ready {
            let p = pending.remove(&fid).expect("ready entry");
            let (input, (vision, grid, copied, hop, received)) =
                (p.input.expect("input"), p.features.expect("features"));
            let start = received;
            rt.beat(StageState::Busy, Some(fid));
            let fault = rt.fault(fid);
            let _span = tracing::info_span!("decode", kind = ?kind, frame_id = fid).entered();
            let garbage = matches!(fault, Some(FaultSpec { kind: FaultKind::Garbage, .. }));
            let result = if garbage {
                // The junk replaces the answer; no time is spent decoding it.
                tracing::warn!(frame_id = fid, "fault injection: garbage answer");
                Ok(crate::stage::decoder::DecodeResult {
                    text: GARBAGE_TEXT.to_string(),
                    tokens: 0,
                    cancelled: false,
                })
            } else {
                let rt_ref = &mut rt;
                dec.answer(&input, &vision, grid, &mut || {
                    rt_ref.beat_if_due(StageState::Busy, Some(fid));
                    rt_ref.poll_control();
                    // SIGTERM does not cancel: the frame in hand is finished.
                    rt_ref.cancelled.contains(&fid)
                })
            };
            let end = monotonic_ns();
            let (status, text, tokens) = match result {
                Ok(r) if r.cancelled => (ReportStatus::Cancelled, String::new(), r.tokens),
                Ok(r) => (ReportStatus::Ok, r.text, r.tokens),
                Err(e) => (ReportStatus::Failed, e.to_string(), 0),
            };
            let mut msg = DecoderAnswer::new(fid, my_route, status, &text, tokens as u32, start, end);
            if is_corrupt(&fault) {
                msg.version = 99;
                tracing::warn!(frame_id = fid, "fault injection: corrupt answer message");
            }
            answers.send(msg)?;
            let mut r = StageReport::new(fid, stage, status, start, end);
            r.bytes_copied = copied;
            r.input_hop_ns = hop;
            rt.report(r);
            rt.beat(StageState::Ready, Some(fid));
            if rt.should_stop() {
                break;
            }
        }
        rt.beat_if_due(StageState::Ready, None);
        rt.wait(&[frames.listener(), features.listener(), routes.listener()]);
    }
    rt.beat(StageState::Stopping, None);
    Ok(())
}

/// The `main` of a stage binary: logs to stderr (`RUST_LOG`, default `info`), parses
/// [`StageArgs`], runs [`run_stage`]; exit 0 on a requested stop, 1 on an error before or while
/// serving (printed), 2 on bad arguments.
pub fn stage_main(stage: StageId) -> std::process::ExitCode {
    crate::init_logging("info");
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--help" || a == "-h") {
        println!("{}", StageArgs::usage(stage));
        return std::process::ExitCode::SUCCESS;
    }
    let args = match StageArgs::parse(args) {
        Ok(a) => a,
        Err(e) => {
            eprintln!("dualpath-{}: {e}\n{}", stage.name(), StageArgs::usage(stage));
            return std::process::ExitCode::from(2);
        }
    };
    match run_stage(stage, &args) {
        Ok(()) => {
            tracing::info!("stopped");
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!(error = %e, "stage failed");
            eprintln!("dualpath-{}: error: {e}", stage.name());
            std::process::ExitCode::from(1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(v: &[&str]) -> Result<StageArgs, String> {
        StageArgs::parse(v.iter().map(|s| s.to_string()))
    }

    #[test]
    fn stage_arguments_parse_and_name_what_is_wrong() {
        let a = args(&["--config", "c.toml", "--instance", "run-1", "--fault", "encoder:crash@3"]).unwrap();
        assert_eq!(a.config, PathBuf::from("c.toml"));
        assert_eq!(a.instance, "run-1");
        assert_eq!(a.faults.len(), 1);
        assert!(args(&["--instance", "x"]).unwrap_err().contains("--config"));
        assert!(args(&["--config", "c"]).unwrap_err().contains("--instance"));
        assert!(args(&["--config"]).unwrap_err().contains("needs a value"));
        assert!(args(&["--config", "c", "--instance", "x", "--bogus"]).unwrap_err().contains("--bogus"));
        assert!(args(&["--config", "c", "--instance", "x", "--fault", "encoder:melt@1"])
            .unwrap_err()
            .contains("unknown fault kind"));
    }
}
