//! `--monolithic`: every stage's code ([`crate::stage`]) in one process, one frame at a time,
//! with the same ledger and gates as the supervisor. The baseline of the pipeline benchmark and
//! a debugging aid. Tensors pass as framework tensors (no shared memory, no copies between
//! stages). `crash` and `hang` faults need separate processes and are refused here.

use std::time::Instant;

use dualpath_qwen3vl::VisionOutput;
use dualpath_scot::DecodePath;
use dualpath_tensorbus::{monotonic_ns, StageId};

use crate::config::PipelineConfig;
use crate::decision::Decision;
use crate::fault::{work_under, FaultKind, FaultPlan, FaultSpec};
use crate::ledger::{Answer, FrameLedger};
use crate::report::RunSummary;
use crate::run::{merged_faults, RunOptions, RunRecorder};
use crate::scene::{read_scenes, FrameInput};
use crate::stage::arbiter::ArbiterStage;
use crate::stage::decoder::Decoder;
use crate::stage::encoder::Encoder;
use crate::stage::preprocess::{ImageInput, Patches, Preprocessor};
use crate::stage::{DecodeInput, Pixels, Stage};
use crate::PipelineError;

/// All five stages, loaded in one process.
#[derive(Debug)]
pub struct MonolithicPlanner {
    preprocess: Preprocessor,
    encoder: Encoder,
    arbiter: ArbiterStage,
    fast: Decoder,
    slow: Decoder,
}

impl MonolithicPlanner {
    /// Loads every stage's model from the config.
    pub fn load(config: &PipelineConfig) -> Result<MonolithicPlanner, PipelineError> {
        config.check_models()?;
        let encoder = Encoder::load(config)?;
        let arbiter = ArbiterStage::load(config)?;
        Ok(MonolithicPlanner {
            preprocess: Preprocessor::load(config)?,
            encoder,
            arbiter,
            fast: Decoder::load(config, DecodePath::Fast)?,
            slow: Decoder::load(config, DecodePath::Slow)?,
        })
    }
}

/// Checks that every fault can be injected in one process.
pub fn check_faults(faults: &[FaultSpec]) -> Result<(), PipelineError> {
    match faults.iter().find(|f| matches!(f.kind, FaultKind::Crash | FaultKind::Hang)) {
        Some(f) => Err(PipelineError::Config(format!(
            "fault {f}: `{}` needs separate stage processes; drop --monolithic",
            f.kind.name()
        ))),
        None => Ok(()),
    }
}

fn slow_fault(f: &Option<FaultSpec>) {
    if let Some(FaultSpec { kind: FaultKind::Slow, ms: Some(ms), .. }) = f {
        std::thread::sleep(std::time::Duration::from_millis(*ms));
    }
}

/// Runs the replay in one process; `on_decision` sees each decision as it is written.
pub fn run(
    config: &PipelineConfig,
    opts: &RunOptions,
    on_decision: &mut dyn FnMut(&Decision, usize),
) -> Result<RunSummary, PipelineError> {
    check_faults(&merged_faults(config, &opts.faults))?;
    if config.compute.threads > 0 {
        // Before any model work: rayon's pool and candle's matmuls read it on first use.
        std::env::set_var(crate::config::ComputeConfig::ENV, config.compute.threads.to_string());
    }
    if let Some(spin) = config.compute.spin_limit {
        // Before any model work too: candle reads it when its pool starts.
        std::env::set_var(crate::config::ComputeConfig::SPIN_ENV, spin.to_string());
    }
    crate::signal::install_stop_handlers()?;
    let scenes = read_scenes(&opts.scenes, opts.images)?;
    let mut planner = MonolithicPlanner::load(config)?;
    let mut recorder = RunRecorder::new("monolithic", "monolithic", config, opts, &scenes)?;
    let mut ledger = FrameLedger::from_config(&config.gates);
    let mut faults = FaultPlan::new(&recorder.faults);
    let started = Instant::now();
    for i in 0..recorder.frames.len() {
        if crate::signal::stop_requested() {
            tracing::warn!(signal = crate::signal::stop_signal(), "stop requested; ending the run");
            break;
        }
        let frame = recorder.frames[i];
        let fid = frame.frame_id;
        ledger.admit(fid, &frame.id, monotonic_ns());
        match &frame.input {
            Err(reason) => ledger.bad_input(fid, reason),
            Ok(input) => run_frame(&mut planner, &mut ledger, &mut faults, &mut recorder, fid, input, config),
        }
        ledger.poll(monotonic_ns());
        recorder.emit(&mut ledger, &mut |_| {}, on_decision)?;
    }
    let wall_s = started.elapsed().as_secs_f64();
    recorder.finish(ledger.counts().late_messages, wall_s)
}

/// `stage` worked on the frame from `start` until now.
fn span(
    recorder: &mut RunRecorder,
    ledger: &mut FrameLedger,
    stage: StageId,
    fid: u64,
    id: &str,
    start: u64,
) {
    recorder.span(ledger, stage, fid, id, start..monotonic_ns(), std::process::id());
}

fn run_frame(
    p: &mut MonolithicPlanner,
    ledger: &mut FrameLedger,
    faults: &mut FaultPlan,
    recorder: &mut RunRecorder,
    fid: u64,
    input: &FrameInput,
    config: &PipelineConfig,
) {
    let id = input.id.as_str();
    let never = &mut || false;
    // 1. preprocess
    let t = monotonic_ns();
    slow_fault(&faults.take(StageId::Preprocess, fid));
    let pre = match ImageInput::file_of(input)
        .and_then(|image| p.preprocess.work(image, never))
        .and_then(Patches::owned)
    {
        Ok(pre) => pre,
        Err(reason) => return ledger.bad_input(fid, &reason.to_string()),
    };
    span(recorder, ledger, StageId::Preprocess, fid, id, t);
    // 2. encoder
    let t = monotonic_ns();
    let fault = faults.take(StageId::Encoder, fid);
    slow_fault(&fault);
    let features = pre
        .to_tensor(p.encoder.device())
        .map_err(PipelineError::from)
        .and_then(|values| p.encoder.work(Pixels { values, grid: pre.grid_thw }, never));
    let mut features = match features {
        Ok(f) => f,
        Err(e) => return ledger.stage_failed(fid, StageId::Encoder, &e.to_string()),
    };
    if matches!(fault, Some(FaultSpec { kind: FaultKind::Corrupt, .. })) {
        // In one process there is no header to break: corrupt the features instead.
        features.vision = nan_features(&features.vision).unwrap_or(features.vision);
    }
    span(recorder, ledger, StageId::Encoder, fid, id, t);
    // 3. arbiter
    let t = monotonic_ns();
    slow_fault(&faults.take(StageId::Arbiter, fid));
    let route = match p.arbiter.work(features.clone(), never) {
        Ok(pc) => ledger.p_complex(fid, pc as f64),
        Err(e) => {
            ledger.stage_failed(fid, StageId::Arbiter, &e.to_string());
            None
        }
    };
    span(recorder, ledger, StageId::Arbiter, fid, id, t);
    let deadline = ledger.deadline_of(fid).unwrap_or(u64::MAX);
    // 4. decoders: the fast one speculatively (or when routed fast), the slow one when routed slow.
    for path in DecodePath::ALL.iter().copied() {
        let wanted = match path {
            DecodePath::Fast => config.gates.speculative_fast || route == Some(DecodePath::Fast),
            DecodePath::Slow => route == Some(DecodePath::Slow),
        };
        if !wanted {
            continue;
        }
        let stage = StageId::decoder(path);
        let t = monotonic_ns();
        let fault = faults.take(stage, fid);
        slow_fault(&fault);
        let decoder = if path == DecodePath::Fast { &mut p.fast } else { &mut p.slow };
        let input = DecodeInput { frame: input.clone(), features: features.clone() };
        let result = work_under(decoder, fault.as_ref(), input, &mut || monotonic_ns() >= deadline);
        span(recorder, ledger, stage, fid, id, t);
        // A late answer is never used: the deadline is applied before it is recorded.
        ledger.poll(monotonic_ns());
        match result {
            Ok(r) if r.cancelled => {}
            Ok(r) => ledger.answer(fid, path, Answer { text: Ok(r.text) }),
            Err(e) => ledger.answer(fid, path, Answer { text: Err(e.to_string()) }),
        }
    }
}

fn nan_features(v: &VisionOutput) -> candle_core::Result<VisionOutput> {
    let nan = |t: &candle_core::Tensor| t.affine(0.0, f64::NAN);
    Ok(VisionOutput {
        embeds: nan(&v.embeds)?,
        deepstack: v.deepstack.iter().map(nan).collect::<Result<_, _>>()?,
    })
}
