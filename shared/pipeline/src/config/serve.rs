//! `[serve]`: what a serving run (`dualpath serve`) does with camera frames.

use serde::Deserialize;

/// What `dualpath serve` does with a frame that arrives while the pipeline is busy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StalePolicy {
    /// One frame waits; a newer one replaces it and the replaced one is answered
    /// `dropped_stale` (a vehicle wants the freshest view).
    #[default]
    Latest,
    /// Up to `serve.queue_depth` frames wait in arrival order; past that the oldest waiting
    /// one is answered `dropped_stale`.
    Queue,
}

/// `[serve]`: live serving.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServeConfig {
    /// The instance name clients join (`dualpath/<instance>/frames`); `--instance` overrides.
    pub instance: String,
    /// Frames waiting while the pipeline is busy.
    pub stale: StalePolicy,
    /// Waiting frames under `stale = "queue"`.
    pub queue_depth: usize,
    /// How often `summary.json` is rewritten while serving, seconds.
    pub summary_every_s: u64,
    /// Put the full emitted text (the S-CoT of a slow frame) in each published decision;
    /// without it the record's `output` is left out (`decisions.jsonl` always has it).
    pub decision_text: bool,
    /// Largest frame a client may send, bytes (it sizes the client's shared memory).
    pub max_frame_bytes: usize,
    /// A stage past its restart bound ends the serving run (every frame answered first), and
    /// `dualpath serve` exits with status 3, so a service manager restarts it from scratch;
    /// `false` keeps serving, every frame that needs the stage decided `stage_down`.
    pub exit_on_stage_down: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            instance: "vehicle".into(),
            stale: StalePolicy::Latest,
            queue_depth: 4,
            summary_every_s: 10,
            decision_text: false,
            max_frame_bytes: 1920 * 1080 * 4,
            exit_on_stage_down: true,
        }
    }
}
