//! What a run is given ([`RunOptions`], the scenes) and what both runners do around their
//! frame loop, once: split the scenes into frames and skipped lines, merge the faults, open
//! `decisions.jsonl` and the profiler ([`RunRecorder::new`]), emit decisions as the ledger
//! releases them, and at the end write the trace and build the [`RunSummary`]
//! ([`RunRecorder::finish`]).

use std::ops::Range;
use std::path::{Path, PathBuf};

use dualpath_profile::{Profiler, Span};
use dualpath_qwen3vl::file::create_output;
use dualpath_tensorbus::StageId;

use crate::config::{EncoderBackend, PipelineConfig};
use crate::decision::Decision;
use crate::decision_log::{DecisionLog, OnLogError};
use crate::fault::FaultSpec;
use crate::ledger::FrameLedger;
use crate::report::{DecisionCounts, RunSummary};
use crate::scene::{Frame, ImagePaths, SceneLine, SkippedScene};
use crate::PipelineError;

/// What `dualpath run` was asked to do.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The scenes folder (`scenes.jsonl`, images, optional `labels.jsonl`).
    pub scenes: PathBuf,
    /// Output folder.
    pub out: PathBuf,
    /// Write `trace.json` (Chrome trace).
    pub trace: bool,
    /// Faults added to the config's (from `--fault`).
    pub faults: Vec<FaultSpec>,
    /// Where the scenes' images may be (inside the scenes folder unless asked otherwise).
    pub images: ImagePaths,
}

/// The frames of a scenes file, in order, and its skipped lines (each logged).
pub fn split_scenes(scenes: &[SceneLine]) -> (Vec<&Frame>, Vec<SkippedScene>) {
    let mut frames = Vec::new();
    let mut skipped = Vec::new();
    for l in scenes {
        match l {
            SceneLine::Frame(f) => frames.push(f),
            SceneLine::Skipped(s) => {
                tracing::warn!(line = s.line, error = %s.error, "scenes line skipped");
                skipped.push(s.clone());
            }
        }
    }
    (frames, skipped)
}

/// The faults of a run: the config's `[[faults]]`, then the `--fault` flags.
pub fn merged_faults(config: &PipelineConfig, extra: &[FaultSpec]) -> Vec<FaultSpec> {
    config.faults.iter().chain(extra).cloned().collect()
}

/// A run between its setup and its summary.
#[derive(Debug)]
pub struct RunRecorder<'s> {
    /// `pipeline` or `monolithic`.
    mode: &'static str,
    /// The encoder's backend.
    encoder: EncoderBackend,
    /// The frames, in input order.
    pub frames: Vec<&'s Frame>,
    skipped: Vec<SkippedScene>,
    /// `<out>/decisions.jsonl`, a whole line flushed per decision (a killed run keeps what
    /// it decided).
    log: DecisionLog,
    /// The output folder.
    out: PathBuf,
    /// Whether `trace.json` is written at the end.
    trace: bool,
    counts: DecisionCounts,
    /// Decisions written.
    written: usize,
    /// The run's profile (spans, hops, end-to-end).
    pub profiler: Profiler,
    /// Every fault of the run.
    pub faults: Vec<FaultSpec>,
}

impl<'s> RunRecorder<'s> {
    /// Splits `scenes`, creates `<out>/decisions.jsonl` and the profiler (this process named
    /// `process` in the trace) of a replay, whose log replaces an earlier one and whose first
    /// failed log write ends the run.
    pub fn new(
        mode: &'static str,
        process: &str,
        config: &PipelineConfig,
        opts: &RunOptions,
        scenes: &'s [SceneLine],
    ) -> Result<RunRecorder<'s>, PipelineError> {
        let log = DecisionLog::create(&opts.out, OnLogError::Fail)?;
        RunRecorder::open(mode, process, config, log, opts.trace, &opts.faults, scenes)
    }

    /// The recorder of a serving run (`dualpath serve`) writing to `out`: no scenes and never
    /// a trace (it would grow for hours); an earlier run's log there is kept, and a log line
    /// that cannot be written is counted, not fatal (the decision is still published).
    pub fn serving(
        config: &PipelineConfig,
        out: &Path,
        faults: &[FaultSpec],
    ) -> Result<RunRecorder<'static>, PipelineError> {
        let log = DecisionLog::create(out, OnLogError::Count)?;
        RunRecorder::open("serve", "supervisor", config, log, false, faults, &[])
    }

    fn open(
        mode: &'static str,
        process: &str,
        config: &PipelineConfig,
        log: DecisionLog,
        trace: bool,
        faults: &[FaultSpec],
        scenes: &'s [SceneLine],
    ) -> Result<RunRecorder<'s>, PipelineError> {
        let (frames, skipped) = split_scenes(scenes);
        let out = log.path().parent().unwrap_or(Path::new(".")).to_path_buf();
        let mut profiler = Profiler::new(trace);
        profiler.name_process(std::process::id(), process);
        Ok(RunRecorder {
            mode,
            encoder: config.encoder.backend,
            frames,
            skipped,
            log,
            out,
            trace,
            counts: DecisionCounts::new(config.gates.tau),
            written: 0,
            profiler,
            faults: merged_faults(config, faults),
        })
    }

    /// Writes every decision the ledger has ready to `decisions.jsonl` (flushed), the tally and
    /// the profile's end-to-end series, in input order; `stamp` may complete each before it is
    /// written (a live frame's ids), `on_decision` sees each with the frame total.
    pub fn emit(
        &mut self,
        ledger: &mut FrameLedger,
        stamp: &mut dyn FnMut(&mut Decision),
        on_decision: &mut dyn FnMut(&Decision, usize),
    ) -> Result<(), PipelineError> {
        for mut d in ledger.drain_ready() {
            stamp(&mut d);
            self.profiler.record_frame(d.frame_id, &d.id, d.admitted_ns, d.decided_ns);
            self.log.write_line(&serde_json::to_string(&d).expect("decision serializes"))?;
            self.counts.add(&d);
            self.written += 1;
            on_decision(&d, self.frames.len());
        }
        Ok(())
    }

    /// `stage` worked on `frame_id` (scene `frame`, when known) over `span` in process `pid`:
    /// the ledger and the profile record it.
    pub fn span(
        &mut self,
        ledger: &mut FrameLedger,
        stage: StageId,
        frame_id: u64,
        frame: &str,
        span: Range<u64>,
        pid: u32,
    ) {
        ledger.span(frame_id, stage, span.start, span.end);
        let (start_ns, end_ns) = (span.start, span.end);
        let stage = stage.name().to_string();
        self.profiler.record_span(Span { stage, frame_id, frame: frame.to_string(), start_ns, end_ns, pid });
    }

    /// Writes the trace (when asked) and returns the summary; the pipeline-only parts are left
    /// for the supervisor to fill.
    pub fn finish(self, late_messages: u64, wall_s: f64) -> Result<RunSummary, PipelineError> {
        self.write_trace()?;
        Ok(self.summary(late_messages, wall_s))
    }

    /// Writes `trace.json` when the run keeps a trace.
    pub fn write_trace(&self) -> Result<(), PipelineError> {
        if self.trace {
            let path = self.out.join("trace.json");
            create_output(&path)
                .and_then(|file| self.profiler.write_chrome_trace_to(file))
                .map_err(PipelineError::os("cannot write", &path))?;
        }
        Ok(())
    }

    /// The summary so far (a serving run rewrites it as it goes).
    pub fn summary(&self, late_messages: u64, wall_s: f64) -> RunSummary {
        let decisions = self.written;
        RunSummary {
            mode: self.mode.to_string(),
            encoder: self.encoder.name().to_string(),
            instance: None,
            frames: self.frames.len(),
            decisions,
            interrupted_by: crate::signal::stop_signal_name().map(str::to_string),
            given_up_on: None,
            frames_lost_before_read: None,
            decision_log: self.log.summary().clone(),
            skipped_lines: self.skipped.clone(),
            eval: None,
            counts: self.counts.clone(),
            restarts: Default::default(),
            recovery_ms: Default::default(),
            stages_down: Vec::new(),
            faults: self.faults.iter().map(|f| f.to_string()).collect(),
            late_messages,
            transport: None,
            wall_s,
            throughput_fps: decisions as f64 / wall_s.max(1e-9),
            profile: self.profiler.summary(),
        }
    }
}
