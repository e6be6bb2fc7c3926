//! The stages of a pipeline and the topics they exchange: the one place that lists every
//! service of an instance (the stage <-> topic map of `shared/spec/pipeline.md`).

use core::fmt;

/// A process of the pipeline. The code is what [`crate::TensorHeader::stage`] and
/// [`crate::Heartbeat::stage`] carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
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

    /// The wire code.
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// Decodes a wire code.
    pub const fn from_code(code: u32) -> Option<StageId> {
        Some(match code {
            1 => StageId::Preprocess,
            2 => StageId::Encoder,
            3 => StageId::Arbiter,
            4 => StageId::FastDecoder,
            5 => StageId::SlowDecoder,
            6 => StageId::Supervisor,
            _ => return None,
        })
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
    Frames,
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
    pub const ALL: [Topic; 19] = [
        Topic::Frames,
        Topic::Pixels,
        Topic::Features,
        Topic::PComplex,
        Topic::Route,
        Topic::FastAnswer,
        Topic::SlowAnswer,
        Topic::Control,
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
            Topic::Frames => "frames".into(),
            Topic::Pixels => "pixels".into(),
            Topic::Features => "features".into(),
            Topic::PComplex => "p_complex".into(),
            Topic::Route => "route".into(),
            Topic::FastAnswer => "answer/fast".into(),
            Topic::SlowAnswer => "answer/slow".into(),
            Topic::Control => "control".into(),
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

    /// The stage that publishes on this topic.
    pub fn producer(self) -> StageId {
        match self {
            Topic::Frames | Topic::Route | Topic::Control => StageId::Supervisor,
            Topic::Pixels => StageId::Preprocess,
            Topic::Features => StageId::Encoder,
            Topic::PComplex => StageId::Arbiter,
            Topic::FastAnswer => StageId::FastDecoder,
            Topic::SlowAnswer => StageId::SlowDecoder,
            Topic::Heartbeat(stage) | Topic::Report(stage) => stage,
        }
    }

    /// The stages that subscribe to this topic.
    pub fn consumers(self) -> &'static [StageId] {
        match self {
            // The decoders read the frame's ego state and command for their prompts.
            Topic::Frames => &[StageId::Preprocess, StageId::FastDecoder, StageId::SlowDecoder],
            Topic::Pixels => &[StageId::Encoder],
            Topic::Features => &[StageId::Arbiter, StageId::FastDecoder, StageId::SlowDecoder],
            // The fast decoder reads routes only when it is not speculative.
            Topic::Route => &[StageId::FastDecoder, StageId::SlowDecoder],
            // Stages may watch the supervisor (and exit when it is gone).
            Topic::Heartbeat(StageId::Supervisor) => &StageId::WORKERS,
            Topic::PComplex
            | Topic::FastAnswer
            | Topic::SlowAnswer
            | Topic::Heartbeat(_)
            | Topic::Report(_) => &[StageId::Supervisor],
            Topic::Control => &StageId::WORKERS,
        }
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
                max_publishers: 2,
                buffer: 2,
                borrowed: 2,
                loaned: 1,
                history: 0,
                safe_overflow: true,
            },
            // Heartbeats: only the latest one matters.
            Topic::Heartbeat(_) => Qos {
                max_subscribers: 4,
                max_publishers: 2,
                buffer: 1,
                borrowed: 1,
                loaned: 1,
                history: 1,
                safe_overflow: true,
            },
            _ => Qos {
                max_subscribers: 8,
                max_publishers: 2,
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

/// Publish-subscribe quality of service of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Maximum subscribers.
    pub max_subscribers: usize,
    /// Maximum publishers (2: a restarted stage may overlap its dying predecessor).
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
