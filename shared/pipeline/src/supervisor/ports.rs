//! The ports the supervisor owns: tasks, routes and control out; P_complex, the decoders'
//! answers, the stages' reports and heartbeats in.

use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    Bus, ControlMessage, DecoderAnswer, FrameTask, HealthMonitor, MessagePublisher, MessageSubscriber,
    PComplex, StageId, StageReport, Topic,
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
}

impl Ports {
    pub(super) fn open(bus: &Bus) -> Result<Ports, PipelineError> {
        Ok(Ports {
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
