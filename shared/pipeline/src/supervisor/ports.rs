//! The ports the supervisor owns: tasks, routes and control out; P_complex, the decoders'
//! answers, the stages' reports and heartbeats in.

use std::time::{Duration, Instant};

use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    Bus, ControlMessage, DecoderAnswer, FrameTask, HealthMonitor, MessagePublisher, MessageSubscriber,
    PComplex, SessionAnnouncement, StageId, StageReport, Topic,
};

use crate::PipelineError;

/// The topic a decoder answers on.
pub(super) fn answer_topic(path: DecodePath) -> Topic {
    StageId::decoder(path).wiring().outputs[0]
}

/// The ports the supervisor owns (dropped before its bus).
pub(super) struct Ports {
    pub(super) frames: MessagePublisher<FrameTask>,
    pub(super) routes: MessagePublisher<ControlMessage>,
    pub(super) control: MessagePublisher<ControlMessage>,
    pub(super) p_complex: MessageSubscriber<PComplex>,
    pub(super) fast: MessageSubscriber<DecoderAnswer>,
    pub(super) slow: MessageSubscriber<DecoderAnswer>,
    pub(super) reports: Vec<MessageSubscriber<StageReport>>,
    pub(super) health: HealthMonitor,
    /// The run's session, announced to stages that share a key file (`None`: the stages
    /// hold this run's own key).
    pub(super) session: Option<SessionBeacon>,
}

/// Announces the supervisor run to the stages, again every interval: the topic keeps the
/// last announcement for a stage that starts later, and a repeat reaches one whose
/// subscription was not connected yet.
pub(super) struct SessionBeacon {
    publisher: MessagePublisher<SessionAnnouncement>,
    announcement: SessionAnnouncement,
    every: Duration,
    last: Option<Instant>,
}

impl SessionBeacon {
    /// Sends the announcement if `every` has passed since the last.
    pub(super) fn announce_if_due(&mut self) {
        if self.last.is_some_and(|t| t.elapsed() < self.every) {
            return;
        }
        self.last = Some(Instant::now());
        if let Err(e) = self.publisher.send(self.announcement) {
            tracing::warn!(error = %e, "session announcement failed");
        }
    }
}

impl Ports {
    /// The supervisor's ports on `bus`; the session beacon, repeating every `announce_every`,
    /// when the bus is bound to a session.
    pub(super) fn open(bus: &Bus, announce_every: Duration) -> Result<Ports, PipelineError> {
        let session = match &bus.options().session {
            Some(s) => Some(SessionBeacon {
                publisher: MessagePublisher::new(bus, Topic::Session)?,
                announcement: SessionAnnouncement::of(s),
                every: announce_every,
                last: None,
            }),
            None => None,
        };
        Ok(Ports {
            session,
            frames: MessagePublisher::new(bus, Topic::Tasks)?,
            routes: MessagePublisher::new(bus, Topic::Route)?,
            control: MessagePublisher::new(bus, Topic::Control)?,
            p_complex: MessageSubscriber::new(bus, Topic::PComplex)?,
            fast: MessageSubscriber::new(bus, answer_topic(DecodePath::Fast))?,
            slow: MessageSubscriber::new(bus, answer_topic(DecodePath::Slow))?,
            reports: StageId::WORKERS
                .iter()
                .map(|s| MessageSubscriber::new(bus, Topic::Report(*s)))
                .collect::<Result<_, _>>()?,
            health: HealthMonitor::new(bus, &StageId::WORKERS)?,
        })
    }

    /// Announces the run's session to the stages when it is due (a no-op without one).
    pub(super) fn announce_session(&mut self) {
        if let Some(b) = &mut self.session {
            b.announce_if_due();
        }
    }

    /// What the event loop sleeps on: every answer, report and heartbeat topic.
    pub(super) fn listeners(&self) -> Vec<&dualpath_tensorbus::Listener> {
        let mut l = vec![self.p_complex.listener(), self.fast.listener(), self.slow.listener()];
        l.extend(self.reports.iter().map(|r| r.listener()));
        l.extend(self.health.listeners().map(|(_, l)| l));
        l
    }

    /// Messages rejected by the supervisor's readers (bad header or fields).
    pub(super) fn rejected(&self) -> u64 {
        self.p_complex.rejected()
            + self.fast.rejected()
            + self.slow.rejected()
            + self.reports.iter().map(|r| r.rejected()).sum::<u64>()
    }
}
