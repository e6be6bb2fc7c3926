//! Live input (`dualpath serve`): camera frames from the instance's `frames` service, judged
//! and queued under the stale-frame policy, and the decisions published on `decisions`.
//!
//! A frame's life here, in the order the supervisor drives it:
//!
//! 1. [`CameraFeed::receive`]: every sample is read (header only; the pixels stay in shared
//!    memory for the preprocess stage). A header that fails a check (layout, ego bounds,
//!    command, capture time, a repeated id) is admitted and decided `bad_input` at once,
//!    with the reason. A good one waits.
//! 2. [`CameraFeed::next`]: while the pipeline has room, the oldest waiting frame is admitted
//!    (its deadline counts from its capture time) and dispatched.
//! 3. [`CameraFeed::enforce`]: what still waits beyond the policy's room is admitted and
//!    decided `dropped_stale` (`latest`: one waits; `queue`: `queue_depth` wait, the oldest
//!    goes first), and a waiting frame whose deadline has passed is admitted so the ledger
//!    decides it `deadline`.
//! 4. [`CameraFeed::publish`]: each decision, as it is emitted in admission order, gets the
//!    frame's ids and stamps and is published to the clients.
//!
//! So every frame a client sends is answered exactly once: decided, degraded or dropped.

use std::collections::{BTreeMap, HashSet, VecDeque};

use dualpath_tensorbus::{
    monotonic_ns, CameraFrameHeader, CameraSubscriber, DecisionMessage, DecisionPublisher, InstanceId,
    Listener, DECISION_RECORD_CAP,
};

use crate::config::{ServeConfig, StalePolicy};
use crate::decision::{Decision, LiveStamp};
use crate::ledger::FrameLedger;
use crate::scene::{ego_state, Command, FrameInput, ImageRef};
use crate::PipelineError;

/// Sources whose frame sequences are followed at once.
const MAX_SOURCES: usize = 1024;

/// How far in the future a capture time may lie (clock granularity between processes).
const CAPTURE_SLACK_NS: u64 = 1_000_000;

/// `map`'s entry for `source`, made (the default) if absent. At most [`MAX_SOURCES`] sources
/// are followed, against a client that invents source ids: a new one past the bound makes
/// the lowest forgotten.
fn source_entry<V: Default>(map: &mut BTreeMap<u64, V>, source: u64) -> &mut V {
    if !map.contains_key(&source) && map.len() >= MAX_SOURCES {
        map.pop_first();
    }
    map.entry(source).or_default()
}

/// A frame that passed its checks and waits for room in the pipeline.
#[derive(Debug, Clone)]
struct Waiting {
    stamp: LiveStamp,
    input: FrameInput,
}

/// A frame admitted to the ledger, to dispatch.
#[derive(Debug, Clone)]
pub struct Admitted {
    /// Pipeline frame id.
    pub frame_id: u64,
    /// Admission time (the capture time).
    pub admitted_ns: u64,
    /// What the stages read.
    pub input: FrameInput,
}

/// The live side of a serving supervisor (see the module docs).
#[derive(Debug)]
pub struct CameraFeed {
    policy: StalePolicy,
    depth: usize,
    deadline_ns: u64,
    decision_text: bool,
    waiting: VecDeque<Waiting>,
    /// Pipeline frame id of the next admission.
    next_id: u64,
    /// Admitted frames not yet published: their stamps, and whether the frame holds its
    /// `(source_id, frame_id)` in `open` (a repeated id's answer must not release it).
    admitted: BTreeMap<u64, (LiveStamp, bool)>,
    /// `(source_id, frame_id)` of frames received and not yet answered.
    open: HashSet<(u64, u64)>,
    /// Frames received.
    pub received: u64,
    /// Frames answered `dropped_stale`.
    pub dropped: u64,
    /// Decisions published: the next one's sequence number.
    published: u64,
    /// Decisions published for each source: the next one's `source_sequence` (at most
    /// [`MAX_SOURCES`] sources are followed).
    published_by_source: BTreeMap<u64, u64>,
    /// The last `sequence` read from each source that numbers its frames (at most
    /// [`MAX_SOURCES`] sources are followed).
    last_sequence: BTreeMap<u64, u32>,
    /// Frames the sources numbered but this server never read (gaps in their sequences):
    /// pushed out of the `frames` queue before the supervisor read them.
    pub lost_before_read: u64,
    // Ports last: dropped before the node that the caller owns.
    frames: CameraSubscriber,
    decisions: DecisionPublisher,
}

impl CameraFeed {
    /// Opens (creates) the instance's `frames` and `decisions` services on the supervisor's
    /// node.
    pub fn open(
        node: &dualpath_tensorbus::iceoryx2::prelude::Node<
            dualpath_tensorbus::iceoryx2::prelude::ipc::Service,
        >,
        instance: &InstanceId,
        serve: &ServeConfig,
        deadline_ms: u64,
    ) -> Result<CameraFeed, PipelineError> {
        Ok(CameraFeed {
            policy: serve.stale,
            depth: match serve.stale {
                StalePolicy::Latest => 1,
                StalePolicy::Queue => serve.queue_depth,
            },
            deadline_ns: deadline_ms.saturating_mul(1_000_000),
            decision_text: serve.decision_text,
            waiting: VecDeque::new(),
            next_id: 0,
            admitted: BTreeMap::new(),
            open: HashSet::new(),
            received: 0,
            dropped: 0,
            published: 0,
            published_by_source: BTreeMap::new(),
            last_sequence: BTreeMap::new(),
            lost_before_read: 0,
            frames: CameraSubscriber::new(node, instance)?,
            decisions: DecisionPublisher::new(node, instance)?,
        })
    }

    /// The listener woken by every frame a client sends.
    pub fn listener(&self) -> &Listener {
        self.frames.listener()
    }

    /// The two service names, for the ready line.
    pub fn service_names(&self) -> (&str, &str) {
        (self.frames.service_name(), self.decisions.service_name())
    }

    /// Frames waiting for room.
    pub fn waiting(&self) -> usize {
        self.waiting.len()
    }

    fn admit(&mut self, ledger: &mut FrameLedger, stamp: LiveStamp, id: &str) -> u64 {
        let fid = self.next_id;
        self.next_id += 1;
        ledger.admit(fid, id, stamp.capture_ns);
        self.admitted.insert(fid, (stamp, true));
        fid
    }

    /// Reads every frame sent since the last call (step 1 of the module docs). Each capture
    /// time is judged against the time its frame is read (at least `turn_ns`, when the
    /// caller's turn began): under a flood, frames keep arriving while the queue is drained,
    /// and one captured after the turn began is not from the future.
    pub fn receive(&mut self, ledger: &mut FrameLedger, turn_ns: u64) -> Result<(), PipelineError> {
        while let Some(sample) = self.frames.next()? {
            let now_ns = monotonic_ns().max(turn_ns);
            self.received += 1;
            let h = *sample.header();
            let payload = sample.payload().len();
            // The header is all the supervisor reads; the preprocess stage holds its own
            // reference to the pixels.
            drop(sample);
            let stamp = LiveStamp {
                source_id: h.source_id,
                frame_id: h.frame_id,
                capture_ns: h.capture_ns,
                decided_ns: 0,
                sequence: 0,
                source_sequence: 0,
                repeated: false,
                send_sequence: h.sequence,
            };
            self.count_sequence(h.source_id, h.sequence);
            let key = (h.source_id, h.frame_id);
            let checked = self.check(&h, payload, now_ns);
            let repeated = !self.open.insert(key);
            match checked {
                Ok(input) if !repeated => self.waiting.push_back(Waiting { stamp, input }),
                other => {
                    let reason = match other {
                        Err(reason) => reason,
                        Ok(_) => format!(
                            "frame id {} of source {} is already in the pipeline (each frame id once)",
                            h.frame_id, h.source_id
                        ),
                    };
                    tracing::warn!(source_id = h.source_id, frame_id = h.frame_id, %reason, "bad camera frame");
                    // A capture time that cannot be trusted does not set the deadline.
                    let at = if h.capture_ns == 0 || h.capture_ns > now_ns + CAPTURE_SLACK_NS {
                        now_ns
                    } else {
                        h.capture_ns
                    };
                    let fid =
                        self.admit(ledger, LiveStamp { capture_ns: at, ..stamp }, &h.frame_id.to_string());
                    // Keep the client's capture stamp in the record; a repeated id leaves the
                    // frame that holds it holding it, and its answer says it is the repeat's.
                    self.admitted.insert(fid, (LiveStamp { repeated, ..stamp }, !repeated));
                    ledger.bad_input(fid, &reason);
                }
            }
        }
        Ok(())
    }

    /// Counts the frames a source numbered before `n` that were never read (a flood pushed
    /// them out of the queue). A number at or below the last one is a client that started
    /// counting again: it counts from there.
    fn count_sequence(&mut self, source: u64, n: u32) {
        if n == 0 {
            return;
        }
        // 0: none read yet (a source that numbers its frames starts at 1).
        let last = source_entry(&mut self.last_sequence, source);
        if *last != 0 && n > *last {
            self.lost_before_read += u64::from(n - *last - 1);
        }
        *last = n;
    }

    /// The `source_sequence` of `source`'s next decision, counted. A source forgotten for
    /// room starts again at 0, which its client reads as a new server run.
    fn next_of_source(&mut self, source: u64) -> u64 {
        let n = source_entry(&mut self.published_by_source, source);
        *n += 1;
        *n - 1
    }

    /// The frame's input, or why it is `bad_input`.
    fn check(&self, h: &CameraFrameHeader, payload: usize, now_ns: u64) -> Result<FrameInput, String> {
        h.check_layout(payload)?;
        if h.capture_ns == 0 || h.capture_ns > now_ns + CAPTURE_SLACK_NS {
            return Err(format!(
                "capture_ns {} is not a CLOCK_MONOTONIC time of this machine up to now ({now_ns})",
                h.capture_ns
            ));
        }
        let ego = ego_state(h.speed_mps, h.accel_mps2, h.yaw_rate_rps)?;
        let command = Command::from_code(h.command).ok_or_else(|| {
            format!("command {} is not 0 (straight), 1 (left), 2 (right) or 3 (unknown)", h.command)
        })?;
        Ok(FrameInput {
            id: h.frame_id.to_string(),
            image: ImageRef::Camera { source_id: h.source_id, frame_id: h.frame_id },
            ego,
            command,
        })
    }

    /// Admits the oldest waiting frame (step 2), to dispatch.
    pub fn next(&mut self, ledger: &mut FrameLedger) -> Option<Admitted> {
        let w = self.waiting.pop_front()?;
        let frame_id = self.admit(ledger, w.stamp, &w.input.id);
        Some(Admitted { frame_id, admitted_ns: w.stamp.capture_ns, input: w.input })
    }

    /// Applies the stale-frame policy and the deadline to the frames still waiting (step 3).
    pub fn enforce(&mut self, ledger: &mut FrameLedger, now_ns: u64) {
        while self.waiting.len() > self.depth {
            let w = self.waiting.pop_front().expect("longer than the depth");
            let fid = self.admit(ledger, w.stamp, &w.input.id);
            let why = match self.policy {
                StalePolicy::Latest => "a newer frame replaced it while the pipeline was busy".to_string(),
                StalePolicy::Queue => format!("the queue of {} waiting frames was full", self.depth),
            };
            ledger.dropped_stale(fid, &why);
            self.dropped += 1;
        }
        // Waiting frames are in arrival order, not capture order: check them all.
        let mut i = 0;
        while i < self.waiting.len() {
            if self.waiting[i].stamp.capture_ns.saturating_add(self.deadline_ns) <= now_ns {
                let w = self.waiting.remove(i).expect("index in range");
                // Admitted with nothing to come, the ledger decides it `deadline`.
                self.admit(ledger, w.stamp, &w.input.id);
            } else {
                i += 1;
            }
        }
    }

    /// Answers every waiting frame `dropped_stale` with `reason` (the server is stopping).
    pub fn drop_all(&mut self, ledger: &mut FrameLedger, reason: &str) {
        while let Some(w) = self.waiting.pop_front() {
            let fid = self.admit(ledger, w.stamp, &w.input.id);
            ledger.dropped_stale(fid, reason);
            self.dropped += 1;
        }
    }

    /// Stamps a decision being emitted with its live ids and publishes it (step 4). A
    /// decision that is not a live frame's (none are) is left as is.
    pub fn publish(&mut self, d: &mut Decision) {
        let Some((mut stamp, holds_key)) = self.admitted.remove(&d.frame_id) else { return };
        if holds_key {
            self.open.remove(&(stamp.source_id, stamp.frame_id));
        }
        stamp.decided_ns = d.decided_ns;
        stamp.sequence = self.published;
        stamp.source_sequence = self.next_of_source(stamp.source_id);
        // Counted whether or not the send succeeds: a client sees a decision lost here as a gap.
        self.published += 1;
        d.live = Some(stamp);
        let mut record = serde_json::to_value(&*d).expect("decision serializes");
        let strip_text = |r: &mut serde_json::Value| {
            if let Some(o) = r.as_object_mut() {
                o.remove("output");
                o.remove("rejected_output");
            }
        };
        if !self.decision_text {
            strip_text(&mut record);
        }
        let mut text = record.to_string();
        if text.len() > DECISION_RECORD_CAP {
            // The text is what can be long: the published record goes without it.
            strip_text(&mut record);
            record["output_truncated"] = true.into();
            text = record.to_string();
        }
        let record = text;
        let msg = DecisionMessage::new(
            stamp.source_id,
            stamp.frame_id,
            stamp.capture_ns,
            stamp.decided_ns,
            &record,
        );
        match msg {
            Some(m) => {
                if let Err(e) = self.decisions.send(m) {
                    tracing::warn!(error = %e, frame_id = stamp.frame_id, "decision publish failed");
                }
            }
            None => tracing::error!(
                frame_id = stamp.frame_id,
                bytes = record.len(),
                "decision record too long to publish"
            ),
        }
    }
}
