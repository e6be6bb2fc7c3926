//! # dualpath-tensorbus: zero-copy tensor transport over iceoryx2
//!
//! The transport of the multi-process pipeline (`docs/pipeline.md`): it owns
//! every iceoryx2 service of a pipeline instance and the `#[repr(C)]` messages on them.
//!
//! * [`Bus`]: one instance ([`InstanceId`]) as seen from one process (one [`StageId`]):
//!   the iceoryx2 node, the shipped config (`configs/iceoryx2.toml`), the instance's file
//!   prefix, dead-node cleanup ([`Bus::cleanup_dead_nodes`], [`purge_instance`]) and the
//!   instance's files ([`instance_files`]).
//! * [`Topic`]: the one list of services (`dualpath/<instance>/<topic>`) with the stage <->
//!   topic map ([`Topic::producer`], [`Topic::consumers`]) and per-topic QoS.
//! * [`TensorHeader`] (+ [`TensorDesc`] table): the fixed header of every tensor message, up
//!   to [`MAX_TENSORS`] tensors per sample so the encoder's four feature maps travel in
//!   one sample read by the Arbiter and both decoders.
//! * [`TensorPublisher`] / [`TensorSampleMut`]: loan a sample sized for the tensors, write
//!   them in place (`&mut [f32]` in shared memory), send; consumers are woken by an event.
//! * [`TensorSubscriber`] / [`TensorSample`] / [`TensorView`]: wait on the event (never a
//!   sleep or a spin), validate the header against the payload, then `&[f32]` in place, or a
//!   [`RejectedMessage`] with the reason (logged).
//! * Fixed messages ([`FrameTask`], [`PComplex`], [`DecoderAnswer`], [`Heartbeat`],
//!   [`ControlMessage`], [`SessionAnnouncement`]) on [`MessagePublisher`] /
//!   [`MessageSubscriber`].
//! * [`RunKey`] signs every message of a keyed bus; [`session`] binds it to one
//!   supervisor run where the key is a file that outlives runs.
//! * [`Heartbeater`] / [`HealthMonitor`]: heartbeat deadlines, dead-notifier events and
//!   dead-node cleanup after every death.
//! * [`live`]'s public services of a serving instance: [`CameraFrameHeader`] frames in
//!   ([`LiveClient::send_frame`], [`CameraSubscriber`]) and [`DecisionMessage`]s out
//!   ([`DecisionPublisher`]), for clients outside the run.
//! * [`TransportStats`]: bytes sent, viewed in place and copied, per port.
//!
//! ## Not this crate's business
//!
//! It knows nothing of models, tokenizers, S-CoT, gates or decisions: tensor names are
//! labels, answer text is opaque UTF-8, a frame task's line is opaque text. It starts no
//! processes and handles no signals (nodes and wait sets are created with iceoryx2 signal
//! handling disabled; stages own their SIGTERM handling). Callers are expected to be
//! single-threaded per port (iceoryx2 `ipc::Service` ports are not `Sync`).
//!
//! ## Example
//!
//! ```no_run
//! use std::time::Duration;
//! use dualpath_tensorbus::*;
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let instance = InstanceId::new("run-1")?;
//! // encoder process
//! let bus = Bus::open(&instance, StageId::Encoder, BusOptions::default())?;
//! let publisher = TensorPublisher::new(&bus, Topic::Features, 4 << 20)?;
//! let specs = [TensorSpec::new("embeds", DType::F32, &[256, 1024])];
//! let mut sample = publisher.loan(7, &specs)?;
//! sample.tensor_mut::<f32>(0)?.fill(0.5); // the model writes here, in shared memory
//! sample.send()?;
//!
//! // arbiter process
//! let bus = Bus::open(&instance, StageId::Arbiter, BusOptions::default())?;
//! let features = TensorSubscriber::new(&bus, Topic::Features)?;
//! if let Some(frame) = features.receive_timeout(Duration::from_millis(100))? {
//!     let embeds: &[f32] = frame.as_slice(0)?; // in place, no copy
//!     assert_eq!(embeds.len(), 256 * 1024);
//! }
//! # Ok(())
//! # }
//! ```

/// Declares a `u32` wire-code enum (the derives are the caller's) with its `code` and
/// `from_code`.
macro_rules! wire_codes {
    (
        $(#[$meta:meta])*
        pub enum $name:ident { $( $(#[$vmeta:meta])* $variant:ident = $code:literal, )+ }
    ) => {
        $(#[$meta])*
        #[repr(u32)]
        pub enum $name { $( $(#[$vmeta])* $variant = $code, )+ }

        impl $name {
            /// The wire code.
            pub const fn code(self) -> u32 {
                self as u32
            }

            /// Decodes a wire code.
            pub const fn from_code(code: u32) -> Option<$name> {
                match code {
                    $( $code => Some($name::$variant), )+
                    _ => None,
                }
            }
        }

        impl $crate::message::FromCode for $name {
            fn from_code(code: u32) -> Option<$name> {
                $name::from_code(code)
            }
        }
    };
}

mod auth;
mod bus;
mod clock;
mod dtype;
mod error;
mod header;
mod health;
pub mod live;
mod message;
mod ports;
pub mod session;
mod stats;
mod tensor;
mod topic;

pub use auth::{RunKey, KEY_LEN, MAC_LEN};
pub use bus::{
    base_config, cleanup_dead_nodes, config_at, ensure_private_root, instance_config, instance_files,
    instance_prefix, private_root, purge_instance, service_name, Bus, BusOptions, CleanupReport, InstanceId,
    NodeInfo, CONFIG_ENV, EMBEDDED_ICEORYX2_CONFIG, MAX_INSTANCE_LEN, SHM_DIR,
};
pub use clock::monotonic_ns;
pub use error::{BusError, RecvError, RejectedMessage, ServiceOp};
pub use header::{
    align_up, layout, validate, DType, Element, TensorDesc, TensorHeader, TensorSpec, FORMAT_VERSION,
    HEADER_SIZE, MAX_RANK, MAX_TENSORS, NAME_LEN, TENSOR_ALIGN, TENSOR_MAGIC,
};
pub use health::{HealthEvent, HealthMonitor, Heartbeater};
pub use live::{
    CameraFrameHeader, CameraSample, CameraSubscriber, DecisionMessage, DecisionPublisher, DriveCommand,
    LiveClient, LiveService, PixelFormat, CAMERA_MAGIC, CAMERA_VERSION, DECISION_MAGIC, DECISION_RECORD_CAP,
    DECISION_VERSION, FRAME_BUFFER, MAX_CAMERA_SIDE,
};
pub use message::{
    path_code, path_from_code, BoundedText, ControlKind, ControlMessage, DecoderAnswer, FixedMessage,
    FrameTask, Heartbeat, MessagePublisher, MessageSubscriber, PComplex, ReportStatus, SessionAnnouncement,
    StageReport, StageState, ANSWER_TEXT_CAP, FRAME_LINE_CAP, MESSAGE_VERSION, REPORT_TEXT_CAP,
};
pub use ports::{
    wait_any, EventSummary, EVENT_PRODUCER_CREATED, EVENT_PRODUCER_DEAD, EVENT_PRODUCER_DROPPED, EVENT_SAMPLE,
};
pub use session::RunSession;
pub use stats::{StatsSnapshot, TransportStats};
pub use tensor::{
    cast_slice_mut, DetachedTensorSample, RawTensorSample, TensorPublisher, TensorSample, TensorSampleMut,
    TensorSubscriber, TensorView,
};
pub use topic::{PayloadKind, Qos, StageId, Topic, Wiring, WIRING};

/// Judges arbitrary bytes as every kind of message a reader checks: as a tensor message (the
/// header, then the payload) and as each fixed message, under the checks a reader runs
/// (format, then the MAC under a fixed key). Returns how many kinds accepted them. For the
/// fuzz target and its corpus replay: whatever the bytes, no panic and no read out of bounds.
pub fn check_raw_message(bytes: &[u8]) -> usize {
    let key = RunKey::from_bytes([7; KEY_LEN]);
    let mut accepted = 0;
    if let Some(h) = TensorHeader::from_bytes(bytes) {
        let payload = &bytes[core::mem::size_of::<TensorHeader>()..];
        accepted += usize::from(validate(&h, payload).and_then(|()| h.verify(&key)).is_ok());
    }
    fn fixed<T: FixedMessage>(bytes: &[u8], key: &RunKey) -> usize {
        T::from_bytes(bytes).map_or(0, |m| usize::from(m.validate().and_then(|()| m.verify(key)).is_ok()))
    }
    accepted += fixed::<FrameTask>(bytes, &key);
    accepted += fixed::<PComplex>(bytes, &key);
    accepted += fixed::<DecoderAnswer>(bytes, &key);
    accepted += fixed::<StageReport>(bytes, &key);
    accepted += fixed::<Heartbeat>(bytes, &key);
    accepted += fixed::<ControlMessage>(bytes, &key);
    accepted += fixed::<SessionAnnouncement>(bytes, &key);
    accepted
}

/// The event listener of a topic, as subscribers hand it out (to wait on with [`wait_any`]).
pub type Listener = iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>;

/// The iceoryx2 crate this transport is built on (for callers that build their own
/// `WaitSet` around the listeners this crate hands out).
pub use iceoryx2;
