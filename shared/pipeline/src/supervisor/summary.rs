//! What a run of the supervisor adds to the run's summary: its wall time, the frames it
//! received, restarts, recoveries and the bytes each stage copied.

use std::time::Instant;

use crate::ledger::FrameLedger;
use crate::report::{RunSummary, TransportSummary};
use crate::supervisor::{Feed, Supervisor};

/// What the event loop reports at its end (or so far).
pub(super) struct Served {
    /// Wall time of the frames, seconds.
    pub(super) wall_s: f64,
    /// Messages for frames already decided, dropped.
    pub(super) late_messages: u64,
    /// Live frames received (a serving run; a replay counts its scenes' frames).
    pub(super) received: Option<u64>,
    /// Frames clients numbered that were never read (a serving run).
    pub(super) lost_before_read: Option<u64>,
}

impl Served {
    /// The figures of a loop that started at `started`, as they are now.
    pub(super) fn now(started: Instant, ledger: &FrameLedger, input: &Feed) -> Served {
        Served {
            wall_s: started.elapsed().as_secs_f64(),
            late_messages: ledger.counts().late_messages,
            received: input.received(),
            lost_before_read: input.lost_before_read(),
        }
    }
}

/// Bytes a stage copied, over the frames it reported.
#[derive(Debug, Default)]
pub(super) struct Copied {
    pub(super) bytes: u64,
    pub(super) frames: u64,
}

impl Supervisor<'_, '_> {
    /// The run's summary so far: the replay's, with the supervisor's restarts and transport
    /// figures.
    pub(super) fn summary(&self, served: &Served, rejected: u64) -> RunSummary {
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
            given_up_on: self.given_up_on.map(|s| s.name().to_string()),
            frames_lost_before_read: served.lost_before_read,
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
    pub(super) fn write_summary(&self, summary: &RunSummary) {
        let path = self.out.join("summary.json");
        let tmp = self.out.join(".summary.json.tmp");
        let text = serde_json::to_string_pretty(summary).expect("summary serializes");
        if let Err(e) = std::fs::write(&tmp, text).and_then(|()| std::fs::rename(&tmp, &path)) {
            tracing::warn!(error = %e, path = %path.display(), "cannot write the rolling summary");
        }
    }
}
