//! The stages of a pipeline and the topics they exchange: the one place that lists every
//! service of an instance and the topology table ([`WIRING`], the stage <-> topic map of
//! `docs/pipeline.md`). Who publishes and who reads a topic ([`Topic::producer`],
//! [`Topic::consumers`]), the ports each stage opens, the IPC hop names of the profile and
//! the stages a result depends on ([`StageId::upstream`]) are all read from the table.

use core::fmt;

use dualpath_scot::DecodePath;

wire_codes! {
    /// A process of the pipeline. The code is what [`crate::TensorHeader::stage`] and
    /// [`crate::Heartbeat::stage`] carry.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
    pub enum StageId {
        /// Reads frames, writes pixel patches + grid.
        Preprocess = 1,
        /// Reads pixel patches, writes the M = 4 feature maps.
        Encoder = 2,
        /// Reads the feature maps, writes P_complex.
        Arbiter = 3,
        /// Reads the feature maps, writes the fast (one action line) answer.
        FastDecoder = 4,
        /// Reads the feature maps, writes the slow (six-line S-CoT) answer.
        SlowDecoder = 5,
        /// Starts and watches the stages, applies the gates, writes decisions.
        Supervisor = 6,
    }
}

impl StageId {
    /// Every stage, in pipeline order.
    pub const ALL: [StageId; 6] = [
        StageId::Preprocess,
        StageId::Encoder,
        StageId::Arbiter,
        StageId::FastDecoder,
        StageId::SlowDecoder,
        StageId::Supervisor,
    ];

    /// The stages the supervisor starts and watches (all but itself).
    pub const WORKERS: [StageId; 5] =
        [StageId::Preprocess, StageId::Encoder, StageId::Arbiter, StageId::FastDecoder, StageId::SlowDecoder];

    /// Short name, as used in service names, stage binaries and `stages_ms` keys.
    pub const fn name(self) -> &'static str {
        match self {
            StageId::Preprocess => "preprocess",
            StageId::Encoder => "encoder",
            StageId::Arbiter => "arbiter",
            StageId::FastDecoder => "fast-decoder",
            StageId::SlowDecoder => "slow-decoder",
            StageId::Supervisor => "supervisor",
        }
    }

    /// Parses [`StageId::name`].
    pub fn from_name(name: &str) -> Option<StageId> {
        StageId::ALL.into_iter().find(|s| s.name() == name)
    }
}

impl fmt::Display for StageId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// How one process is wired: the data topics it reads and writes. Every worker also reads
/// [`Topic::Control`] (and, sharing a key file, [`Topic::Session`]) and writes its own [`Topic::Report`] and [`Topic::Heartbeat`] (the
/// stage runtime's business, not the table's).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wiring {
    /// The process.
    pub stage: StageId,
    /// What it reads. For a worker the first is its main input: the arrival that starts a
    /// frame's work and whose IPC hop its report measures; the others are joined to it by
    /// frame id.
    pub inputs: &'static [Topic],
    /// What it writes.
    pub outputs: &'static [Topic],
}

/// The topology table: every process of an instance, in pipeline order. Adding a stage means
/// a row here (and a [`StageId`]).
pub const WIRING: [Wiring; 6] = [
    Wiring {
        stage: StageId::Supervisor,
        inputs: &[Topic::PComplex, Topic::FastAnswer, Topic::SlowAnswer],
        outputs: &[Topic::Tasks, Topic::Route, Topic::Control],
    },
    Wiring { stage: StageId::Preprocess, inputs: &[Topic::Tasks], outputs: &[Topic::Pixels] },
    Wiring { stage: StageId::Encoder, inputs: &[Topic::Pixels], outputs: &[Topic::Features] },
    Wiring { stage: StageId::Arbiter, inputs: &[Topic::Features], outputs: &[Topic::PComplex] },
    // The decoders read the frame's ego state and command for their prompts, and the route
    // (the fast decoder only when it is not speculative).
    Wiring {
        stage: StageId::FastDecoder,
        inputs: &[Topic::Features, Topic::Tasks, Topic::Route],
        outputs: &[Topic::FastAnswer],
    },
    Wiring {
        stage: StageId::SlowDecoder,
        inputs: &[Topic::Features, Topic::Tasks, Topic::Route],
        outputs: &[Topic::SlowAnswer],
    },
];

impl StageId {
    /// The stage's row of [`WIRING`].
    pub fn wiring(self) -> &'static Wiring {
        WIRING.iter().find(|w| w.stage == self).expect("every stage has a row in WIRING")
    }

    /// The topic whose arrival starts the stage's work on a frame (`None` for the supervisor).
    pub fn main_input(self) -> Option<Topic> {
        (self != StageId::Supervisor).then(|| self.wiring().inputs[0])
    }

    /// The stages a result of `self` depends on, from the first to `self` itself, following
    /// main inputs back to the supervisor (e.g. `[preprocess, encoder, arbiter]`).
    pub fn upstream(self) -> Vec<StageId> {
        let mut chain = vec![self];
        let mut at = self;
        while let Some(input) = at.main_input() {
            at = input.producer();
            if at == StageId::Supervisor || chain.contains(&at) {
                break;
            }
            chain.push(at);
        }
        chain.reverse();
        chain
    }

    /// The profile's name of the IPC hop into the stage's main input, e.g.
    /// `"preprocess->encoder"`.
    pub fn input_hop(self) -> Option<String> {
        self.main_input().map(|t| t.hop_to(self))
    }
}

/// What a topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PayloadKind {
    /// A [`crate::TensorHeader`] + `[u8]` tensor message.
    Tensor,
    /// A fixed-size `#[repr(C)]` message (the type is named in the doc of the topic).
    Fixed,
}

/// Every topic of a pipeline instance. Each is one iceoryx2 publish-subscribe service plus an
/// event service of the same name (the "data ready" notification), both named
/// `dualpath/<instance>/<topic>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    /// Supervisor -> preprocess: one [`crate::FrameTask`] per input frame.
    Tasks,
    /// Preprocess -> encoder: tensor message (pixel patches + grid t,h,w).
    Pixels,
    /// Encoder -> arbiter, fast decoder, slow decoder: tensor message with the M = 4 feature
    /// maps (embeddings + 3 DeepStack levels) in one sample, read in place by all three.
    Features,
    /// Arbiter -> supervisor: one [`crate::PComplex`] per frame.
    PComplex,
    /// Supervisor -> slow decoder: the routing decision, a [`crate::ControlMessage`] of kind
    /// `Route` per frame routed slow (the fast decoder runs on every frame).
    Route,
    /// Fast decoder -> supervisor: [`crate::DecoderAnswer`].
    FastAnswer,
    /// Slow decoder -> supervisor: [`crate::DecoderAnswer`].
    SlowAnswer,
    /// Supervisor -> all stages: [`crate::ControlMessage`] (shutdown, cancel frame).
    Control,
    /// Supervisor -> all stages: the [`crate::SessionAnnouncement`] of the supervisor run,
    /// where the stages share a key file ([`crate::session`]); signed under the key itself.
    Session,
    /// Stage -> supervisor: one [`crate::StageReport`] per frame a stage finished (timing, IPC
    /// hop, bytes copied, bad input); telemetry beside the data path, never on it.
    Report(StageId),
    /// Stage -> supervisor: [`crate::Heartbeat`]s of one stage; the event service has the
    /// heartbeat deadline and the dead-notifier event. The supervisor's own heartbeat goes
    /// the other way (supervisor -> stages).
    Heartbeat(StageId),
}

impl Topic {
    /// Every topic of an instance, heartbeats included.
    pub const ALL: [Topic; 20] = [
        Topic::Tasks,
        Topic::Pixels,
        Topic::Features,
        Topic::PComplex,
        Topic::Route,
        Topic::FastAnswer,
        Topic::SlowAnswer,
        Topic::Control,
        Topic::Session,
        Topic::Heartbeat(StageId::Preprocess),
        Topic::Heartbeat(StageId::Encoder),
        Topic::Heartbeat(StageId::Arbiter),
        Topic::Heartbeat(StageId::FastDecoder),
        Topic::Heartbeat(StageId::SlowDecoder),
        Topic::Heartbeat(StageId::Supervisor),
        Topic::Report(StageId::Preprocess),
        Topic::Report(StageId::Encoder),
        Topic::Report(StageId::Arbiter),
        Topic::Report(StageId::FastDecoder),
        Topic::Report(StageId::SlowDecoder),
    ];

    /// The topic part of the service name.
    pub fn path(self) -> String {
        match self {
            Topic::Tasks => "tasks".into(),
            Topic::Pixels => "pixels".into(),
            Topic::Features => "features".into(),
            Topic::PComplex => "p_complex".into(),
            Topic::Route => "route".into(),
            Topic::FastAnswer => "answer/fast".into(),
            Topic::SlowAnswer => "answer/slow".into(),
            Topic::Control => "control".into(),
            Topic::Session => "session".into(),
            Topic::Heartbeat(stage) => format!("heartbeat/{}", stage.name()),
            Topic::Report(stage) => format!("report/{}", stage.name()),
        }
    }

    /// Tensor or fixed message.
    pub fn payload_kind(self) -> PayloadKind {
        match self {
            Topic::Pixels | Topic::Features => PayloadKind::Tensor,
            _ => PayloadKind::Fixed,
        }
    }

    /// The stage that publishes on this topic ([`WIRING`]; a stage's own reports and
    /// heartbeats).
    pub fn producer(self) -> StageId {
        match self {
            Topic::Heartbeat(stage) | Topic::Report(stage) => stage,
            Topic::Session => StageId::Supervisor,
            data => WIRING
                .iter()
                .find(|w| w.outputs.contains(&data))
                .map(|w| w.stage)
                .expect("every data topic is some stage's output in WIRING"),
        }
    }

    /// The stages that subscribe to this topic ([`WIRING`]; control reaches every worker,
    /// reports and heartbeats go to the supervisor).
    pub fn consumers(self) -> Vec<StageId> {
        match self {
            // Stages may watch the supervisor (and exit when it is gone).
            Topic::Heartbeat(StageId::Supervisor) | Topic::Control | Topic::Session => {
                StageId::WORKERS.to_vec()
            }
            Topic::Heartbeat(_) | Topic::Report(_) => vec![StageId::Supervisor],
            data => WIRING.iter().filter(|w| w.inputs.contains(&data)).map(|w| w.stage).collect(),
        }
    }

    /// The profile's name of the IPC hop from this topic's producer to `consumer`, e.g.
    /// `"encoder->arbiter"`.
    pub fn hop_to(self, consumer: StageId) -> String {
        format!("{}->{consumer}", self.producer())
    }

    /// Topics a stage publishes on (heartbeat included).
    pub fn published_by(stage: StageId) -> Vec<Topic> {
        Topic::ALL.into_iter().filter(|t| t.producer() == stage).collect()
    }

    /// Topics a stage subscribes to.
    pub fn consumed_by(stage: StageId) -> Vec<Topic> {
        Topic::ALL.into_iter().filter(|t| t.consumers().contains(&stage)).collect()
    }

    /// Publish-subscribe QoS of this topic (the same on every open, so the first opener can be
    /// any process).
    pub fn qos(self) -> Qos {
        match self {
            // Up to `in_flight` frames queued per consumer; one borrowed at a time per
            // consumer plus one being worked on. Sizes the shared memory: chunks =
            // subscribers x (buffer + borrowed) + loaned.
            Topic::Pixels | Topic::Features => Qos {
                max_subscribers: 4,
                max_publishers: 1,
                buffer: 2,
                borrowed: 2,
                loaned: 1,
                history: 0,
                safe_overflow: true,
            },
            // Heartbeats: only the latest one matters, and a late subscriber gets it.
            Topic::Heartbeat(_) => LATEST_ONLY,
            // The session likewise; every worker reads it, with room for a dead one's port
            // not yet cleaned.
            Topic::Session => Qos { max_subscribers: 8, ..LATEST_ONLY },
            _ => Qos {
                max_subscribers: 8,
                max_publishers: 1,
                buffer: 16,
                borrowed: 2,
                loaned: 2,
                history: 0,
                safe_overflow: true,
            },
        }
    }
}

impl fmt::Display for Topic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.path())
    }
}

/// A topic whose latest message is all that matters: a queue of one, kept for a subscriber
/// that connects later.
const LATEST_ONLY: Qos = Qos {
    max_subscribers: 4,
    max_publishers: 1,
    buffer: 1,
    borrowed: 1,
    loaned: 1,
    history: 1,
    safe_overflow: true,
};

/// Publish-subscribe quality of service of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Maximum subscribers.
    pub max_subscribers: usize,
    /// Maximum publishers: 1, the topic's one producer. A second publisher is refused, so no
    /// other process can send on a topic while its stage is up; a restarted stage gets the
    /// place once its dead predecessor's port is cleaned up (on the new node's creation).
    pub max_publishers: usize,
    /// Subscriber queue length.
    pub buffer: usize,
    /// Samples a subscriber may hold at once.
    pub borrowed: usize,
    /// Samples a publisher may loan at once.
    pub loaned: usize,
    /// History delivered to late subscribers.
    pub history: usize,
    /// Overwrite the oldest queued sample when a queue is full. Always true here: a hung
    /// consumer must never block its producer (the supervisor bounds frames in flight, and a
    /// frame lost to overflow ends as a deadline decision).
    pub safe_overflow: bool,
}

impl StageId {
    /// The decoder of a decode path.
    pub const fn decoder(path: DecodePath) -> StageId {
        match path {
            DecodePath::Fast => StageId::FastDecoder,
            DecodePath::Slow => StageId::SlowDecoder,
        }
    }

    /// The decode path of a decoder (`None` for the other stages): [`StageId::decoder`]'s
    /// inverse.
    pub const fn decode_path(self) -> Option<DecodePath> {
        match self {
            StageId::FastDecoder => Some(DecodePath::Fast),
            StageId::SlowDecoder => Some(DecodePath::Slow),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stage_has_one_row_and_every_data_topic_one_producer() {
        for stage in StageId::ALL {
            assert_eq!(WIRING.iter().filter(|w| w.stage == stage).count(), 1, "{stage}");
        }
        for t in Topic::ALL {
            let producers = WIRING.iter().filter(|w| w.outputs.contains(&t)).count();
            let expected = usize::from(!matches!(t, Topic::Heartbeat(_) | Topic::Report(_) | Topic::Session));
            assert_eq!(producers, expected, "{t}");
        }
        assert_eq!(
            Topic::Tasks.consumers(),
            vec![StageId::Preprocess, StageId::FastDecoder, StageId::SlowDecoder]
        );
        assert_eq!(
            Topic::Features.consumers(),
            vec![StageId::Arbiter, StageId::FastDecoder, StageId::SlowDecoder]
        );
        assert_eq!(Topic::SlowAnswer.consumers(), vec![StageId::Supervisor]);
        assert_eq!(Topic::Route.producer(), StageId::Supervisor);
    }

    #[test]
    fn chains_and_hops_follow_main_inputs() {
        use StageId::*;
        assert_eq!(Arbiter.upstream(), vec![Preprocess, Encoder, Arbiter]);
        assert_eq!(FastDecoder.upstream(), vec![Preprocess, Encoder, FastDecoder]);
        assert_eq!(SlowDecoder.upstream(), vec![Preprocess, Encoder, SlowDecoder]);
        assert_eq!(Preprocess.upstream(), vec![Preprocess]);
        assert_eq!(Supervisor.upstream(), vec![Supervisor]);
        let hops: Vec<_> = StageId::WORKERS.iter().map(|s| s.input_hop().unwrap()).collect();
        assert_eq!(
            hops,
            [
                "supervisor->preprocess",
                "preprocess->encoder",
                "encoder->arbiter",
                "encoder->fast-decoder",
                "encoder->slow-decoder"
            ]
        );
        assert_eq!(Supervisor.input_hop(), None);
        assert_eq!(Topic::FastAnswer.hop_to(Supervisor), "fast-decoder->supervisor");
        assert_eq!(StageId::decoder(DecodePath::Slow).wiring().outputs, &[Topic::SlowAnswer]);
    }
}
