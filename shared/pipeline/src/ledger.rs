//! The frame ledger: every frame from admission to its one decision, emitted in input order.
//!
//! Both runners feed it the same events (P_complex, answers, stage reports, stage losses,
//! time) and it applies the gates; the supervisor over iceoryx2, the monolithic runner
//! in-process. It decides a frame as soon as the outcome can no longer improve:
//!
//! * the routed decoder's answer arrived: the validation gate decides;
//! * a stage the routed answer needs was lost with the frame inside, or is down for good:
//!   `stage_down:<stage>` with the fallback chain (a slow frame waits for a speculative fast
//!   answer that can still come, as its fallback, until the deadline);
//! * the deadline passed: `deadline` with the fallback chain over what arrived;
//! * the input is bad: `bad_input` with the minimal-risk action.
//!
//! After its decision a frame's late messages are dropped (counted), never used for another
//! frame.

use std::collections::{BTreeMap, BTreeSet};

use dualpath_scot::DecodePath;
use dualpath_tensorbus::StageId;

use crate::decision::{Decision, StagesMs};
use crate::gate::{Degraded, GateOutcome, RoutingGate, ValidationGate};

/// A decoder's answer for a frame: text, or the decoder's error on this frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// The text, or why the decoder produced none.
    pub text: Result<String, String>,
}

#[derive(Debug, Default)]
struct Entry {
    id: String,
    admitted_ns: u64,
    deadline_ns: u64,
    p: Option<f64>,
    route: Option<DecodePath>,
    fast: Option<Answer>,
    slow: Option<Answer>,
    /// Each stage's span of the frame, CLOCK_MONOTONIC ns.
    spans: BTreeMap<StageId, std::ops::Range<u64>>,
    lost: BTreeSet<StageId>,
    /// Decided without any stage's work: `bad_input` or `dropped_stale`, with the reason.
    refused: Option<(Degraded, String)>,
    note: Option<String>,
    decision: Option<Decision>,
}

impl Entry {
    fn has_features(&self) -> bool {
        self.spans.contains_key(&StageId::Encoder)
            || self.p.is_some()
            || self.fast.is_some()
            || self.slow.is_some()
    }

    fn has_output(&self, stage: StageId) -> bool {
        match stage {
            StageId::Preprocess => self.spans.contains_key(&StageId::Preprocess) || self.has_features(),
            StageId::Encoder => self.has_features(),
            StageId::Arbiter => self.p.is_some(),
            StageId::FastDecoder => self.fast.is_some(),
            StageId::SlowDecoder => self.slow.is_some(),
            StageId::Supervisor => true,
        }
    }
}

/// Counters of the ledger.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LedgerCounts {
    /// Messages for frames already decided (late answers), dropped.
    pub late_messages: u64,
    /// Messages for frames never admitted, dropped.
    pub unknown_frames: u64,
}

/// Frames in flight and their decisions (see the module docs).
#[derive(Debug)]
pub struct FrameLedger {
    routing: RoutingGate,
    validation: ValidationGate,
    speculative_fast: bool,
    deadline_ns: u64,
    entries: BTreeMap<u64, Entry>,
    next_emit: u64,
    down: BTreeSet<StageId>,
    counts: LedgerCounts,
}

impl FrameLedger {
    /// A ledger with the run's gates.
    pub fn new(
        routing: RoutingGate,
        validation: ValidationGate,
        speculative_fast: bool,
        deadline_ns: u64,
    ) -> Self {
        FrameLedger {
            routing,
            validation,
            speculative_fast,
            deadline_ns,
            entries: BTreeMap::new(),
            next_emit: 0,
            down: BTreeSet::new(),
            counts: LedgerCounts::default(),
        }
    }

    /// The ledger of a run's `[gates]`.
    pub fn from_config(g: &crate::config::GateConfig) -> Self {
        FrameLedger::new(
            RoutingGate { tau: g.tau },
            ValidationGate { policy: g.fallback },
            g.speculative_fast,
            g.deadline_ms.saturating_mul(1_000_000),
        )
    }

    /// Admits frame `frame_id` (frames are admitted in id order, 0, 1, 2, ...).
    pub fn admit(&mut self, frame_id: u64, id: &str, now_ns: u64) {
        self.entries.insert(
            frame_id,
            Entry {
                id: id.to_string(),
                admitted_ns: now_ns,
                deadline_ns: now_ns.saturating_add(self.deadline_ns),
                ..Entry::default()
            },
        );
    }

    /// The deadline of an admitted frame.
    pub fn deadline_of(&self, frame_id: u64) -> Option<u64> {
        self.entries.get(&frame_id).map(|e| e.deadline_ns)
    }

    fn open(&mut self, frame_id: u64) -> Option<&mut Entry> {
        match self.entries.get_mut(&frame_id) {
            Some(e) if e.decision.is_none() => Some(e),
            Some(_) => {
                self.counts.late_messages += 1;
                None
            }
            None => {
                self.counts.unknown_frames += 1;
                None
            }
        }
    }

    /// Whether a message about `frame_id` sent at `sent_ns` (its producer's CLOCK_MONOTONIC
    /// timestamp) came after the frame's deadline: such a message is late and counted, however
    /// soon it is read. Judging by the send time, not the read time, keeps a supervisor that
    /// was slow to read (stopped, descheduled) from turning answers given in time into
    /// deadline misses.
    pub fn sent_late(&mut self, frame_id: u64, sent_ns: u64) -> bool {
        let late =
            self.entries.get(&frame_id).is_some_and(|e| e.decision.is_none() && sent_ns > e.deadline_ns);
        if late {
            self.counts.late_messages += 1;
        }
        late
    }

    /// The frame's input is unusable.
    pub fn bad_input(&mut self, frame_id: u64, reason: &str) {
        self.refuse(frame_id, Degraded::BadInput, reason);
    }

    /// A live frame is dropped unprocessed (`reason`: why), by the stale-frame policy.
    pub fn dropped_stale(&mut self, frame_id: u64, reason: &str) {
        self.refuse(frame_id, Degraded::DroppedStale, reason);
    }

    fn refuse(&mut self, frame_id: u64, why: Degraded, reason: &str) {
        if let Some(e) = self.open(frame_id) {
            e.refused = Some((why, reason.to_string()));
        }
    }

    /// A stage finished the frame (its span, for `stages_ms` and progress).
    pub fn span(&mut self, frame_id: u64, stage: StageId, start_ns: u64, end_ns: u64) {
        if let Some(e) = self.entries.get_mut(&frame_id) {
            // Spans of decided frames still complete the record until it is emitted.
            e.spans.insert(stage, start_ns..end_ns);
        }
    }

    /// The Arbiter's P_complex; returns the route when the frame is still open (the caller
    /// forwards it to the decoders).
    pub fn p_complex(&mut self, frame_id: u64, p: f64) -> Option<DecodePath> {
        let route = self.routing.route(p);
        let e = self.open(frame_id)?;
        e.p = Some(p);
        e.route = Some(route);
        Some(route)
    }

    /// A decoder's answer.
    pub fn answer(&mut self, frame_id: u64, route: DecodePath, answer: Answer) {
        if let Some(e) = self.open(frame_id) {
            match route {
                DecodePath::Fast => e.fast = Some(answer),
                DecodePath::Slow => e.slow = Some(answer),
            }
        }
    }

    /// `stage` failed on this frame alone (a model error, non-finite values): the frame lost it.
    pub fn stage_failed(&mut self, frame_id: u64, stage: StageId, message: &str) {
        if let Some(e) = self.open(frame_id) {
            e.lost.insert(stage);
            e.note = Some(format!("{stage}: {message}"));
        }
    }

    /// `stage` died or hung (`why`, for the decisions' `detail`): every open frame it had not
    /// produced its output for lost it.
    pub fn stage_lost(&mut self, stage: StageId, why: &str) {
        for e in self.entries.values_mut().filter(|e| e.decision.is_none()) {
            if !e.has_output(stage) {
                e.lost.insert(stage);
                e.note.get_or_insert_with(|| format!("{stage}: {why}"));
            }
        }
    }

    /// `stage` is down past its restart bound (or back up: `false`).
    pub fn set_down(&mut self, stage: StageId, down: bool) {
        if down {
            self.down.insert(stage);
        } else {
            self.down.remove(&stage);
        }
    }

    /// Brings every open frame's deadline to now: the next [`FrameLedger::poll`] decides
    /// them all with what has arrived (a stopping run answers every frame it admitted).
    pub fn expire_all(&mut self) {
        for e in self.entries.values_mut().filter(|e| e.decision.is_none()) {
            e.deadline_ns = 0;
        }
    }

    /// Open (admitted, undecided) frames.
    pub fn open_frames(&self) -> usize {
        self.entries.values().filter(|e| e.decision.is_none()).count()
    }

    /// Admitted frames not yet emitted.
    pub fn pending(&self) -> usize {
        self.entries.len()
    }

    /// The earliest deadline of an open frame.
    pub fn next_deadline(&self) -> Option<u64> {
        self.entries.values().filter(|e| e.decision.is_none()).map(|e| e.deadline_ns).min()
    }

    /// Counters.
    pub fn counts(&self) -> LedgerCounts {
        self.counts
    }

    /// Decides every open frame whose outcome can no longer improve at `now_ns`; returns the
    /// ids decided by this call (the caller cancels their remaining work).
    pub fn poll(&mut self, now_ns: u64) -> Vec<u64> {
        self.poll_due(now_ns, now_ns)
    }

    /// [`poll`](Self::poll) with deadlines judged at `due_ns` and the decisions stamped
    /// `decided_ns`, the time they are made. The two differ when the caller judges at a time
    /// taken before it read its queues; a frame admitted since then must not read as decided
    /// before it was admitted.
    pub fn poll_due(&mut self, due_ns: u64, decided_ns: u64) -> Vec<u64> {
        let decided_ns = decided_ns.max(due_ns);
        let mut decided = Vec::new();
        let ids: Vec<u64> =
            self.entries.iter().filter(|(_, e)| e.decision.is_none()).map(|(k, _)| *k).collect();
        for id in ids {
            let t0 = dualpath_tensorbus::monotonic_ns();
            if let Some((route, outcome, detail)) = self.judge(id, due_ns) {
                let gate_ms = dualpath_tensorbus::monotonic_ns().saturating_sub(t0) as f64 / 1e6;
                let e = self.entries.get_mut(&id).expect("open entry");
                let detail = detail.or_else(|| e.note.clone());
                e.decision = Some(build(id, e, route, outcome, detail, decided_ns, gate_ms));
                decided.push(id);
            }
        }
        decided
    }

    /// The decisions ready to be written, in input order (each exactly once).
    pub fn drain_ready(&mut self) -> Vec<Decision> {
        let mut out = Vec::new();
        while let Some(e) = self.entries.get(&self.next_emit) {
            if e.decision.is_none() {
                break;
            }
            let mut e = self.entries.remove(&self.next_emit).expect("entry");
            let mut d = e.decision.take().expect("decided");
            d.stages_ms = stages_ms(&e, d.stages_ms.gate);
            out.push(d);
            self.next_emit += 1;
        }
        out
    }

    fn can(&self, e: &Entry, stage: StageId) -> bool {
        !e.lost.contains(&stage) && !self.down.contains(&stage)
    }

    /// The first stage on the way to `target`'s output (its [`StageId::upstream`] chain of
    /// the topology table) that cannot deliver, if any.
    fn blocked(&self, e: &Entry, target: StageId) -> Option<StageId> {
        if e.has_output(target) {
            return None;
        }
        target.upstream().into_iter().find(|&s| !e.has_output(s) && !self.can(e, s))
    }

    /// The `detail` of a frame that a stage cannot serve and that has no note of its own.
    fn down_detail(&self, stage: StageId) -> String {
        if self.down.contains(&stage) {
            format!("{stage}: down (past its restart bound)")
        } else {
            format!("{stage}: lost this frame")
        }
    }

    fn fast_text(e: &Entry) -> Option<&str> {
        e.fast.as_ref().and_then(|a| a.text.as_deref().ok())
    }

    /// Whether a slow frame should still wait for the speculative fast answer (its fallback).
    fn fast_may_come(&self, e: &Entry, now_ns: u64) -> bool {
        self.speculative_fast
            && e.fast.is_none()
            && now_ns < e.deadline_ns
            && self.blocked(e, StageId::FastDecoder).is_none()
    }

    fn judge(&self, id: u64, now_ns: u64) -> Option<(DecodePath, GateOutcome, Option<String>)> {
        let e = &self.entries[&id];
        let gate = &self.validation;
        if let Some((why, reason)) = &e.refused {
            return Some((DecodePath::Slow, gate.fallback(*why, None, None), Some(reason.clone())));
        }
        let Some(route) = e.route else {
            // Unrouted: an unknown scene is treated as complex (route `slow`).
            if let Some(stage) = self.blocked(e, StageId::Arbiter) {
                if self.fast_may_come(e, now_ns) {
                    return None;
                }
                let o = gate.fallback(Degraded::StageDown(stage), None, Self::fast_text(e));
                let why = e.note.clone().unwrap_or_else(|| self.down_detail(stage));
                return Some((DecodePath::Slow, o, Some(why)));
            }
            if now_ns >= e.deadline_ns {
                return Some((
                    DecodePath::Slow,
                    gate.fallback(Degraded::Deadline, None, Self::fast_text(e)),
                    None,
                ));
            }
            return None;
        };
        let stage = StageId::decoder(route);
        let primary = match route {
            DecodePath::Fast => &e.fast,
            DecodePath::Slow => &e.slow,
        };
        let fast_fallback = if route == DecodePath::Slow { Self::fast_text(e) } else { None };
        if let Some(ans) = primary {
            return Some(match &ans.text {
                Ok(text) => (route, gate.decide(route, text, fast_fallback), None),
                Err(msg) => {
                    if route == DecodePath::Slow && self.fast_may_come(e, now_ns) {
                        return None;
                    }
                    (route, gate.fallback(Degraded::StageDown(stage), None, fast_fallback), Some(msg.clone()))
                }
            });
        }
        if let Some(blocked) = self.blocked(e, stage) {
            if route == DecodePath::Slow && self.fast_may_come(e, now_ns) {
                return None;
            }
            let why = e.note.clone().unwrap_or_else(|| self.down_detail(blocked));
            return Some((
                route,
                gate.fallback(Degraded::StageDown(blocked), None, fast_fallback),
                Some(why),
            ));
        }
        if now_ns >= e.deadline_ns {
            return Some((route, gate.fallback(Degraded::Deadline, None, fast_fallback), None));
        }
        None
    }
}

fn ms(span: Option<&std::ops::Range<u64>>) -> Option<f64> {
    span.map(|s| s.end.saturating_sub(s.start) as f64 / 1e6)
}

fn stages_ms(e: &Entry, gate: Option<f64>) -> StagesMs {
    StagesMs {
        preprocess: ms(e.spans.get(&StageId::Preprocess)),
        encoder: ms(e.spans.get(&StageId::Encoder)),
        arbiter: ms(e.spans.get(&StageId::Arbiter)),
        fast: ms(e.spans.get(&StageId::FastDecoder)),
        slow: ms(e.spans.get(&StageId::SlowDecoder)),
        gate,
    }
}

fn build(
    frame_id: u64,
    e: &Entry,
    route: DecodePath,
    o: GateOutcome,
    detail: Option<String>,
    now_ns: u64,
    gate_ms: f64,
) -> Decision {
    Decision {
        id: e.id.clone(),
        route,
        p_complex: e.p,
        output: o.output,
        action: o.action,
        validation: o.validation,
        degraded: o.degraded,
        latency_ms: now_ns.saturating_sub(e.admitted_ns) as f64 / 1e6,
        stages_ms: StagesMs { gate: Some(gate_ms), ..StagesMs::default() },
        action_source: o.source,
        rejected_output: o.rejected_output,
        detail,
        live: None,
        frame_id,
        admitted_ns: e.admitted_ns,
        decided_ns: now_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::FallbackPolicy;
    use crate::gate::ActionSource;

    const FAST: &str = "action: lateral=straight; longitudinal=keep";

    fn ledger(speculative: bool) -> FrameLedger {
        FrameLedger::new(
            RoutingGate { tau: 0.7 },
            ValidationGate { policy: FallbackPolicy::Chain },
            speculative,
            1_000,
        )
    }

    fn ok(t: &str) -> Answer {
        Answer { text: Ok(t.to_string()) }
    }

    #[test]
    fn decisions_come_out_once_in_input_order() {
        let mut l = ledger(true);
        l.admit(0, "a", 0);
        l.admit(1, "b", 0);
        assert_eq!(l.p_complex(1, 0.1), Some(DecodePath::Fast));
        l.answer(1, DecodePath::Fast, ok(FAST));
        assert_eq!(l.poll(10), vec![1]);
        assert!(l.drain_ready().is_empty(), "frame 0 is still open");
        l.p_complex(0, 0.2);
        l.answer(0, DecodePath::Fast, ok(FAST));
        l.poll(20);
        let d = l.drain_ready();
        assert_eq!(d.iter().map(|d| d.id.as_str()).collect::<Vec<_>>(), vec!["a", "b"]);
        assert!(d.iter().all(|d| d.degraded.is_none() && d.action_source == ActionSource::Model));
        // late messages are dropped
        l.answer(0, DecodePath::Slow, ok(FAST));
        assert!(l.drain_ready().is_empty());
        assert_eq!(l.counts().unknown_frames, 1);
    }

    #[test]
    fn a_dropped_stale_frame_is_decided_at_once_with_the_minimal_risk_action_in_its_place() {
        let mut l = ledger(true);
        l.admit(0, "a", 0);
        l.admit(1, "b", 0);
        l.dropped_stale(1, "replaced by a newer frame");
        assert_eq!(l.poll(1), vec![1]);
        assert!(l.drain_ready().is_empty(), "frame 0 is still open: order holds");
        l.p_complex(0, 0.1);
        l.answer(0, DecodePath::Fast, ok(FAST));
        l.poll(2);
        let d = l.drain_ready();
        assert_eq!(d[1].degraded, Some(Degraded::DroppedStale));
        assert_eq!(d[1].action_source, ActionSource::MinimalRisk);
        assert_eq!(d[1].detail.as_deref(), Some("replaced by a newer frame"));
        assert_eq!(serde_json::to_value(&d[1]).unwrap()["degraded"], "dropped_stale");
    }

    #[test]
    fn deadlines_are_judged_at_the_due_time_and_decisions_stamped_when_made() {
        let mut l = ledger(true);
        l.admit(0, "a", 0);
        l.p_complex(0, 0.9);
        l.answer(0, DecodePath::Fast, ok(FAST));
        // Admitted after the due time was taken (read in the same turn) and refused at once.
        l.admit(1, "b", 600);
        l.dropped_stale(1, "replaced by a newer frame");
        // Frame 0 is not due at 500 even though the decisions are made at 1_200.
        assert_eq!(l.poll_due(500, 1_200), vec![1]);
        assert_eq!(l.poll_due(1_000, 1_300), vec![0]);
        let d = l.drain_ready();
        assert_eq!((d[0].decided_ns, d[0].latency_ms), (1_300, 1_300.0 / 1e6));
        assert_eq!(d[1].decided_ns, 1_200);
        assert!(d.iter().all(|d| d.decided_ns >= d.admitted_ns));
    }

    #[test]
    fn deadline_uses_the_fast_answer_and_drops_the_late_slow_one() {
        let mut l = ledger(true);
        l.admit(0, "a", 0);
        l.p_complex(0, 0.9);
        l.answer(0, DecodePath::Fast, ok(FAST));
        assert!(l.poll(999).is_empty());
        assert_eq!(l.poll(1_000), vec![0]);
        l.answer(0, DecodePath::Slow, ok("late"));
        assert_eq!(l.counts().late_messages, 1);
        let d = &l.drain_ready()[0];
        assert_eq!(d.degraded, Some(Degraded::Deadline));
        assert_eq!((d.route, d.action_source), (DecodePath::Slow, ActionSource::FastAnswer));
    }

    #[test]
    fn a_message_counts_by_when_it_was_sent_not_when_it_is_read() {
        let mut l = ledger(false);
        l.admit(0, "a", 0);
        l.admit(1, "b", 0);
        // Both read at 5_000, long past the 1_000 deadline: frame 0's were sent in time.
        for (fid, sent_ns) in [(0, 900), (1, 1_100)] {
            if !l.sent_late(fid, sent_ns) {
                l.p_complex(fid, 0.1);
                l.answer(fid, DecodePath::Fast, ok(FAST));
            }
        }
        assert_eq!(l.poll(5_000), vec![0, 1]);
        let d = l.drain_ready();
        assert_eq!((d[0].degraded, d[0].action_source), (None, ActionSource::Model));
        assert_eq!(d[1].degraded, Some(Degraded::Deadline));
        assert_eq!(l.counts().late_messages, 1);
    }

    #[test]
    fn a_lost_stage_decides_the_frames_that_needed_it() {
        let mut l = ledger(true);
        l.admit(0, "a", 0);
        l.admit(1, "b", 0);
        l.span(0, StageId::Encoder, 0, 1);
        l.p_complex(0, 0.9);
        // the encoder dies: frame 1 had no features yet, frame 0 had
        l.stage_lost(StageId::Encoder, "exit");
        assert_eq!(l.poll(5), vec![1]);
        // the slow decoder dies with frame 0 inside: it waits for the fast answer, then falls back
        l.stage_lost(StageId::SlowDecoder, "hang");
        assert!(l.poll(6).is_empty());
        l.answer(0, DecodePath::Fast, ok(FAST));
        assert_eq!(l.poll(7), vec![0]);
        let d = l.drain_ready();
        assert_eq!(d[0].degraded, Some(Degraded::StageDown(StageId::SlowDecoder)));
        assert_eq!(d[0].action_source, ActionSource::FastAnswer);
        assert_eq!(d[1].degraded, Some(Degraded::StageDown(StageId::Encoder)));
        assert_eq!(d[1].action_source, ActionSource::MinimalRisk);
    }

    #[test]
    fn down_stages_and_bad_input_decide_at_once() {
        let mut l = ledger(false);
        l.set_down(StageId::Arbiter, true);
        l.admit(0, "a", 0);
        l.admit(1, "b", 0);
        l.bad_input(1, "no `ego`");
        assert_eq!(l.poll(0), vec![0, 1]);
        let d = l.drain_ready();
        assert_eq!(d[0].degraded, Some(Degraded::StageDown(StageId::Arbiter)));
        assert_eq!(d[1].degraded, Some(Degraded::BadInput));
        assert_eq!(d[1].detail.as_deref(), Some("no `ego`"));
        assert_eq!(d[1].action, dualpath_scot::MetaAction::MINIMAL_RISK);
    }
}
