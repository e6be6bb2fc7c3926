//! # dualpath-pipeline: the runtime of the dual-process planner
//!
//! What `docs/pipeline.md` promises, in the order a frame flows:
//!
//! 1. [`scene`]: `scenes.jsonl` lines -> frames (or `bad_input`, or skipped lines).
//! 2. [`stage`]: the work of each stage (preprocess, encoder, arbiter, decoders), shared by
//!    both modes.
//! 3. [`gate`]: the routing gate (tau), the validation gate and the fallback chain.
//! 4. [`ledger`]: every frame from admission to exactly one decision, in input order, with the
//!    deadline and stage losses applied.
//! 5. [`decision`] and [`report`]: `decisions.jsonl` (flushed per frame) and `summary.json`.
//!
//! The two runners: [`process`] (one OS process per stage over iceoryx2, started and watched by
//! [`supervisor`]) and [`monolithic`] (the same stage code in one process: the benchmark
//! baseline and a debugging aid). [`config`] is the run configuration, [`fault`] the fault
//! injection.
//!
//! ## Not this crate's business
//!
//! The S-CoT format and rules (`dualpath-scot`), model maths (`dualpath-qwen3vl`,
//! `dualpath-arbiter`), the transport's wire format (`dualpath-tensorbus`) and latency
//! statistics (`dualpath-profile`). It never parses S-CoT text itself.

pub mod camera;
pub mod config;
pub mod decision;
pub mod decision_log;
pub mod fault;
pub mod gate;
pub mod ledger;
pub mod monolithic;
pub mod notify;
pub mod placement;
pub mod process;
pub mod report;
pub mod run;
pub mod scene;
pub mod signal;
pub mod stage;
pub mod supervisor;

pub use config::PipelineConfig;
pub use decision::Decision;
pub use report::RunSummary;
pub use run::RunOptions;

/// What can go wrong in a run (a frame's problems are decisions, not errors).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A config value or file is wrong: the key or file, and why.
    #[error("config: {0}")]
    Config(String),
    /// The run cannot use what it was given: the scenes folder, an output file, the
    /// instance to serve, the stage binaries.
    #[error("{0}")]
    Run(String),
    /// One frame's input cannot be used (its image, task line or camera frame): the frame
    /// is decided `bad_input` and the run goes on. The only error a stage reports as
    /// `bad_input` rather than as its own failure.
    #[error("{0}")]
    BadInput(String),
    /// One frame's input was gone before the stage could read it (a camera frame pushed out
    /// by newer ones, or sent before the stage started): the frame is decided
    /// `dropped_stale` with this reason, as any frame dropped for load.
    #[error("{0}")]
    Overrun(String),
    /// A model could not be loaded or run.
    #[error("model: {0}")]
    Model(String),
    /// A stage's computation failed on a frame (a tensor of the wrong shape, non-finite
    /// values, a panicked thread): the frame falls back, the stage goes on.
    #[error("stage: {0}")]
    Stage(String),
    /// The stage processes could not be brought up: one exited or was not ready in time,
    /// a stop came first, or a stage outlived its supervisor.
    #[error("startup: {0}")]
    Startup(String),
    /// The transport failed.
    #[error("transport: {0}")]
    Bus(#[from] dualpath_tensorbus::BusError),
    /// An OS call failed.
    #[error("{what}: {error}")]
    Os {
        /// What was attempted.
        what: String,
        /// The OS error.
        error: std::io::Error,
    },
}

impl PipelineError {
    /// The error of an OS call on `path` that failed: `what` names the call ("cannot create").
    pub fn os(what: &str, path: &std::path::Path) -> impl FnOnce(std::io::Error) -> PipelineError {
        let what = format!("{what} {}", path.display());
        move |error| PipelineError::Os { what, error }
    }
}

impl From<dualpath_qwen3vl::Error> for PipelineError {
    fn from(e: dualpath_qwen3vl::Error) -> Self {
        PipelineError::Model(e.to_string())
    }
}

impl From<candle_core::Error> for PipelineError {
    fn from(e: candle_core::Error) -> Self {
        PipelineError::Model(e.to_string())
    }
}
