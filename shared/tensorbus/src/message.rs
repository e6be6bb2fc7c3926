//! Small fixed-size `#[repr(C)]` messages (frame tasks, P_complex, decoder answers,
//! heartbeats, control) and the typed publisher / subscriber that carry them.

use core::fmt::Debug;
use std::time::Duration;

use dualpath_scot::DecodePath;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;

use crate::auth::{MacFields, MacInput, RunKey, MAC_LEN};
use crate::bus::Bus;
use crate::error::{BusError, RecvError, RejectedMessage, ServiceOp};
use crate::ports::{self, EventService, FixedService, SubscriberPort};
use crate::topic::{PayloadKind, StageId, Topic};

/// Format revision of the fixed messages.
pub const MESSAGE_VERSION: u32 = 2;

/// Implemented by `fixed_message!` alone, so no type outside this crate is a
/// [`FixedMessage`] (whose `from_bytes` relies on the macro's field types).
mod sealed {
    pub trait Sealed {}
}

/// A fixed-size message type that can travel on a topic (the types of this crate; sealed).
pub trait FixedMessage: Copy + Debug + Default + ZeroCopySend + sealed::Sealed + 'static {
    /// The magic number of this message kind (first field).
    const MAGIC: u32;
    /// The message's magic field.
    fn magic(&self) -> u32;
    /// The message's version field.
    fn version(&self) -> u32;
    /// Frame id used for the per-producer monotonicity check; `None` for messages that are
    /// not one-per-frame (heartbeats, control).
    fn frame_id(&self) -> Option<u64>;
    /// Kind-specific checks (codes, ranges, text) beyond magic, version and frame order.
    fn validate_fields(&self) -> Result<(), RejectedMessage>;
    /// Sets the message's MAC (its last field) to the MAC of every other field under `key`.
    fn sign(&mut self, key: &RunKey);
    /// Checks the message's MAC under `key`.
    fn verify(&self, key: &RunKey) -> Result<(), RejectedMessage>;

    /// The message laid out at the start of `bytes`, or `None` when they are too short. Every
    /// bit pattern is a message of a `fixed_message!` type (its fields are integers, `f32`,
    /// byte arrays and [`BoundedText`]); [`FixedMessage::validate`] judges it.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() < core::mem::size_of::<Self>() {
            return None;
        }
        // SAFETY: the length was checked and the read is unaligned; the trait is implemented
        // only by `fixed_message!`, whose field types have no invalid bit patterns.
        Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }

    /// All checks but frame order.
    fn validate(&self) -> Result<(), RejectedMessage> {
        if self.magic() != Self::MAGIC {
            return Err(RejectedMessage::BadMagic { found: self.magic(), expected: Self::MAGIC });
        }
        if self.version() != MESSAGE_VERSION {
            return Err(RejectedMessage::UnsupportedVersion {
                found: self.version().min(u16::MAX as u32) as u16,
                supported: MESSAGE_VERSION as u16,
            });
        }
        self.validate_fields()
    }
}

/// UTF-8 text of at most `N` bytes, stored inline.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
pub struct BoundedText<const N: usize> {
    len: u32,
    bytes: [u8; N],
}

impl<const N: usize> Default for BoundedText<N> {
    fn default() -> Self {
        BoundedText { len: 0, bytes: [0; N] }
    }
}

impl<const N: usize> Debug for BoundedText<N> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self.as_str() {
            Ok(s) => write!(f, "{s:?}"),
            Err(e) => write!(f, "<invalid text: {e}>"),
        }
    }
}

impl<const N: usize> MacFields for BoundedText<N> {
    /// The length and the used bytes (the bytes past `len` carry nothing).
    fn feed(&self, m: &mut MacInput<'_>) {
        self.len.feed(m);
        m.bytes(&self.bytes[..(self.len as usize).min(N)]);
    }
}

impl<const N: usize> BoundedText<N> {
    /// Capacity in bytes.
    pub const CAPACITY: usize = N;

    /// Stores `s`; `None` if it is longer than `N` bytes.
    pub fn new(s: &str) -> Option<Self> {
        if s.len() > N {
            return None;
        }
        let mut t = Self::default();
        t.bytes[..s.len()].copy_from_slice(s.as_bytes());
        t.len = s.len() as u32;
        Some(t)
    }

    /// Stores `s` cut at the last character boundary that fits; returns whether it was cut.
    pub fn truncating(s: &str) -> (Self, bool) {
        let mut end = s.len().min(N);
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        (Self::new(&s[..end]).unwrap_or_default(), end < s.len())
    }

    /// The text, validated (length within capacity, UTF-8).
    pub fn as_str(&self) -> Result<&str, RejectedMessage> {
        let len = self.len as usize;
        if len > N {
            return Err(RejectedMessage::TextTooLong { len: self.len, cap: N });
        }
        core::str::from_utf8(&self.bytes[..len])
            .map_err(|e| RejectedMessage::TextNotUtf8 { valid_up_to: e.valid_up_to() })
    }

    /// Raw length field and bytes (fault injection, tests).
    pub fn raw_parts_mut(&mut self) -> (&mut u32, &mut [u8; N]) {
        (&mut self.len, &mut self.bytes)
    }
}

/// A type a `u32` code field of a message decodes to.
pub(crate) trait FromCode: Sized {
    /// Decodes `code`; `None` when no value has it.
    fn from_code(code: u32) -> Option<Self>;
}

impl FromCode for DecodePath {
    fn from_code(code: u32) -> Option<DecodePath> {
        path_from_code(code.into())
    }
}

/// The frame id of an `ordered` message; an unordered one need not have the field.
macro_rules! ordered_frame_id {
    (true, $m:expr) => {
        Some($m.frame_id)
    };
    (false, $m:expr) => {
        None
    };
}

/// Declares a fixed message: the `#[repr(C)]` struct, whose first fields are always `magic`
/// and `version`, and its [`FixedMessage`] impl. `ordered` messages are one per frame (their
/// `frame_id` is checked for monotonicity per producer). A field written `pub f: u32 as T` is
/// a code of `T`: it gets the accessor `f() -> Option<T>`, and a message whose code is unknown
/// is rejected. `check` holds the kind's other field checks.
macro_rules! fixed_message {
    (
        $(#[$meta:meta])*
        pub struct $name:ident = $magic:literal, ordered = $ordered:tt {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty $(as $code:ty)?, )*
        }
        check($m:ident) $check:block
    ) => {
        $(#[$meta])*
        #[repr(C)]
        pub struct $name {
            #[doc = concat!("`", stringify!($magic), "`.")]
            pub magic: u32,
            /// [`MESSAGE_VERSION`].
            pub version: u32,
            $( $(#[$fmeta])* pub $field: $ty, )*
            /// MAC of every field above under the run key (zero on an unkeyed bus).
            pub mac: [u8; MAC_LEN],
        }

        impl MacFields for $name {
            fn feed(&self, m: &mut MacInput<'_>) {
                self.magic.feed(m);
                self.version.feed(m);
                $( self.$field.feed(m); )*
            }
        }

        impl $name {
            /// A message with this kind's magic and the current version, every other field
            /// zero (constructors fill them in).
            fn blank() -> Self {
                Self { magic: Self::MAGIC, version: MESSAGE_VERSION, ..Self::default() }
            }

            $( $(
                #[doc = concat!("The `", stringify!($field), "` code decoded (validated messages always have one).")]
                pub fn $field(&self) -> Option<$code> {
                    <$code as FromCode>::from_code(self.$field)
                }
            )? )*
        }

        impl sealed::Sealed for $name {}

        impl FixedMessage for $name {
            const MAGIC: u32 = u32::from_le_bytes(*$magic);
            fn magic(&self) -> u32 {
                self.magic
            }
            fn version(&self) -> u32 {
                self.version
            }
            fn frame_id(&self) -> Option<u64> {
                ordered_frame_id!($ordered, self)
            }
            fn sign(&mut self, key: &RunKey) {
                self.mac = key.sign(self);
            }
            fn verify(&self, key: &RunKey) -> Result<(), RejectedMessage> {
                key.verify(self, &self.mac)
            }
            fn validate_fields(&self) -> Result<(), RejectedMessage> {
                $( $( known(<$code as FromCode>::from_code(self.$field), stringify!($field), self.$field)?; )? )*
                let $m = self;
                $check
            }
        }
    };
}

/// A decoded code field, or the rejection naming it.
fn known<T>(decoded: Option<T>, field: &'static str, code: u32) -> Result<T, RejectedMessage> {
    decoded.ok_or(RejectedMessage::UnknownCode { field, code })
}

/// A producer's start and end timestamps, in order.
fn ordered_span(start_ns: u64, end_ns: u64) -> Result<(), RejectedMessage> {
    if end_ns < start_ns {
        return Err(RejectedMessage::BadTimestamps { start_ns, end_ns });
    }
    Ok(())
}

/// Capacity of [`FrameTask::line`].
pub const FRAME_LINE_CAP: usize = 2048;
/// Capacity of [`DecoderAnswer::text`].
pub const ANSWER_TEXT_CAP: usize = 4096;

fixed_message! {
    /// Supervisor -> preprocess: one input frame. The transport does not interpret the line: it
    /// is the frame's `scenes.jsonl` line (or whatever the stages agree on).
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.FrameTask.v2")]
    pub struct FrameTask = b"DPFT", ordered = true {
        /// Pipeline frame id (input order).
        pub frame_id: u64,
        /// CLOCK_MONOTONIC ns when the supervisor issued the frame.
        pub issued_ns: u64,
        /// CLOCK_MONOTONIC ns by which the decision is due (0: none).
        pub deadline_ns: u64,
        /// The frame description.
        pub line: BoundedText<FRAME_LINE_CAP>,
    }
    check(m) {
        m.line.as_str().map(|_| ())
    }
}

impl FrameTask {
    /// A task; `None` if the line does not fit.
    pub fn new(frame_id: u64, issued_ns: u64, deadline_ns: u64, line: &str) -> Option<Self> {
        Some(FrameTask { frame_id, issued_ns, deadline_ns, line: BoundedText::new(line)?, ..Self::blank() })
    }
}

fixed_message! {
    /// Arbiter -> supervisor: the complexity score of one frame.
    #[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
    #[type_name("dualpath.PComplex.v2")]
    pub struct PComplex = b"DPPC", ordered = true {
        /// Frame id.
        pub frame_id: u64,
        /// P_complex in [0, 1].
        pub p_complex: f32,
        /// Reserved, 0.
        pub reserved: u32,
        /// CLOCK_MONOTONIC ns: producer start.
        pub start_ns: u64,
        /// CLOCK_MONOTONIC ns: producer end.
        pub end_ns: u64,
    }
    check(m) {
        if !(0.0..=1.0).contains(&m.p_complex) {
            return Err(RejectedMessage::OutOfRange { field: "p_complex", value: m.p_complex as f64, range: "[0, 1]" });
        }
        ordered_span(m.start_ns, m.end_ns)
    }
}

impl PComplex {
    /// A score message.
    pub fn new(frame_id: u64, p_complex: f32, start_ns: u64, end_ns: u64) -> Self {
        PComplex { frame_id, p_complex, start_ns, end_ns, ..Self::blank() }
    }
}

/// The wire code of a decode path: 1 fast, 2 slow.
pub const fn path_code(path: DecodePath) -> u32 {
    path.index() as u32 + 1
}

/// Decodes [`path_code`].
pub fn path_from_code(code: u64) -> Option<DecodePath> {
    DecodePath::ALL.get(usize::try_from(code.checked_sub(1)?).ok()?).copied()
}

fixed_message! {
    /// Fast / slow decoder -> supervisor: the answer text of one frame.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.DecoderAnswer.v2")]
    pub struct DecoderAnswer = b"DPDA", ordered = true {
        /// Frame id.
        pub frame_id: u64,
        /// [`path_code`] of the decoder that answered.
        pub route: u32 as DecodePath,
        /// [`ReportStatus`] code: `Ok` (text produced, the supervisor's to validate), `Failed`
        /// (`text` holds the error) or `Cancelled` (`text` is empty).
        pub status: u32 as ReportStatus,
        /// Tokens generated.
        pub tokens: u32,
        /// 1 if the text was cut to fit [`ANSWER_TEXT_CAP`].
        pub truncated: u32,
        /// CLOCK_MONOTONIC ns: producer start.
        pub start_ns: u64,
        /// CLOCK_MONOTONIC ns: producer end.
        pub end_ns: u64,
        /// The answer (UTF-8).
        pub text: BoundedText<ANSWER_TEXT_CAP>,
    }
    check(m) {
        ordered_span(m.start_ns, m.end_ns)?;
        m.text.as_str().map(|_| ())
    }
}

impl DecoderAnswer {
    /// An answer; text longer than [`ANSWER_TEXT_CAP`] is cut and marked `truncated`.
    pub fn new(
        frame_id: u64,
        route: DecodePath,
        status: ReportStatus,
        text: &str,
        tokens: u32,
        start_ns: u64,
        end_ns: u64,
    ) -> Self {
        let (text, cut) = BoundedText::truncating(text);
        DecoderAnswer {
            frame_id,
            route: path_code(route),
            status: status as u32,
            tokens,
            truncated: cut as u32,
            start_ns,
            end_ns,
            text,
            ..Self::blank()
        }
    }
}

wire_codes! {
    /// What became of a frame in a stage, as its [`StageReport`] (and a decoder's
    /// [`DecoderAnswer`]) says.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum ReportStatus {
        /// Output published.
        Ok = 0,
        /// The frame's input is unusable (image missing, unreadable or over the pixel limit);
        /// `text` says why. Nothing was published for it.
        BadInput = 1,
        /// The stage failed on this frame (model error, non-finite values); `text` says why.
        Failed = 2,
        /// The frame was cancelled (deadline) before the stage finished it.
        Cancelled = 3,
        /// The frame's input was gone before the stage could read it: a camera frame that
        /// newer ones pushed out of the stage's hold under overload, or that came before the
        /// stage (re)started. A genuine frame, dropped for load: the supervisor decides it
        /// `dropped_stale`, never `bad_input`. Nothing was published for it.
        Overrun = 4,
    }
}

/// Longest [`StageReport::text`] in bytes.
pub const REPORT_TEXT_CAP: usize = 512;

fixed_message! {
    /// Stage -> supervisor (on [`Topic::Report`]): one per frame a stage finished, beside the
    /// data path: the span for the profile, the IPC time of the input hop, bytes copied, and
    /// why a frame produced nothing.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.StageReport.v2")]
    pub struct StageReport = b"DPSR", ordered = true {
        /// Frame id.
        pub frame_id: u64,
        /// [`StageId`] code of the reporting stage.
        pub stage: u32 as StageId,
        /// [`ReportStatus`] code.
        pub status: u32 as ReportStatus,
        /// OS process id of the reporting stage (a restarted stage has a new one).
        pub pid: u32,
        /// Reserved, 0.
        pub reserved: u32,
        /// CLOCK_MONOTONIC ns: the stage started the frame (input received).
        pub start_ns: u64,
        /// CLOCK_MONOTONIC ns: output published (or the frame given up).
        pub end_ns: u64,
        /// Publish-to-receive time of the stage's main input, ns (0 when not measured).
        pub input_hop_ns: u64,
        /// Bytes the stage copied out of or into shared memory for this frame.
        pub bytes_copied: u64,
        /// Why, for `BadInput` / `Failed` (UTF-8).
        pub text: BoundedText<REPORT_TEXT_CAP>,
    }
    check(m) {
        ordered_span(m.start_ns, m.end_ns)?;
        m.text.as_str().map(|_| ())
    }
}

impl StageReport {
    /// A report; `text` longer than [`REPORT_TEXT_CAP`] is cut.
    pub fn new(frame_id: u64, stage: StageId, status: ReportStatus, start_ns: u64, end_ns: u64) -> Self {
        StageReport {
            frame_id,
            stage: stage.code(),
            status: status as u32,
            pid: std::process::id(),
            start_ns,
            end_ns,
            ..Self::blank()
        }
    }

    /// Sets the text (cut to [`REPORT_TEXT_CAP`] bytes on a character boundary).
    pub fn with_text(mut self, text: &str) -> Self {
        self.text = BoundedText::truncating(text).0;
        self
    }
}

wire_codes! {
    /// A stage's state, as its heartbeats report it.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum StageState {
        /// Loading its config and model.
        Starting = 1,
        /// Ready for frames, none in progress.
        Ready = 2,
        /// Working on `frame_id`.
        Busy = 3,
        /// Finishing the current frame before exiting (SIGTERM received).
        Stopping = 4,
    }
}

fixed_message! {
    /// Stage -> supervisor: alive signal with what the stage is doing.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.Heartbeat.v2")]
    pub struct Heartbeat = b"DPHB", ordered = false {
        /// [`StageId`] code.
        pub stage: u32 as StageId,
        /// OS process id of the stage.
        pub pid: u32,
        /// [`StageState`] code.
        pub state: u32 as StageState,
        /// Reserved, 0.
        pub reserved: u32,
        /// Last frame started (with `Busy`) or finished; `u64::MAX` before the first frame.
        pub frame_id: u64,
        /// Per-process heartbeat counter.
        pub sequence: u64,
        /// CLOCK_MONOTONIC ns when sent.
        pub timestamp_ns: u64,
    }
    check(_m) {
        Ok(())
    }
}

impl Heartbeat {
    /// A beat of this process: `stage` in `state`, at `frame_id`, number `sequence`, now.
    pub fn new(stage: StageId, state: StageState, frame_id: Option<u64>, sequence: u64) -> Self {
        Heartbeat {
            stage: stage.code(),
            pid: std::process::id(),
            state: state as u32,
            frame_id: frame_id.unwrap_or(u64::MAX),
            sequence,
            timestamp_ns: crate::clock::monotonic_ns(),
            ..Self::blank()
        }
    }
}

wire_codes! {
    /// What a control message asks.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum ControlKind {
        /// Finish the current frame, release resources, exit 0 (as SIGTERM).
        Shutdown = 1,
        /// Drop `frame_id` if it is queued or in progress (deadline passed).
        CancelFrame = 2,
        /// Route `frame_id` to the decoder whose [`path_code`] is `arg` (on [`Topic::Route`];
        /// the fast decoder reads it only when it is not speculative).
        Route = 3,
    }
}

fixed_message! {
    /// Supervisor -> stages.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.ControlMessage.v2")]
    pub struct ControlMessage = b"DPCM", ordered = false {
        /// [`ControlKind`] code.
        pub kind: u32 as ControlKind,
        /// Target [`StageId`] code, 0 for every stage.
        pub target: u32,
        /// The frame concerned (CancelFrame, Route).
        pub frame_id: u64,
        /// Kind-specific argument.
        pub arg: u64,
    }
    check(m) {
        if m.kind() == Some(ControlKind::Route) && m.route().is_none() {
            return Err(RejectedMessage::UnknownCode { field: "arg", code: m.arg.min(u32::MAX as u64) as u32 });
        }
        if m.target != 0 {
            known(StageId::from_code(m.target), "target", m.target)?;
        }
        Ok(())
    }
}

impl ControlMessage {
    /// A control message; `target: None` addresses every stage.
    pub fn new(kind: ControlKind, target: Option<StageId>, frame_id: u64, arg: u64) -> Self {
        ControlMessage {
            kind: kind as u32,
            target: target.map_or(0, StageId::code),
            frame_id,
            arg,
            ..Self::blank()
        }
    }

    /// The routing decision of `frame_id` (to every stage).
    pub fn route_to(path: DecodePath, frame_id: u64) -> Self {
        ControlMessage::new(ControlKind::Route, None, frame_id, path_code(path).into())
    }

    /// The path of a `Route` message (`None` for other kinds).
    pub fn route(&self) -> Option<DecodePath> {
        (self.kind() == Some(ControlKind::Route)).then(|| path_from_code(self.arg)).flatten()
    }

    /// Whether the message addresses `stage`.
    pub fn is_for(&self, stage: StageId) -> bool {
        self.target == 0 || self.target == stage.code()
    }
}

fixed_message! {
    /// Supervisor -> stages that share a key file: the supervisor run they now serve
    /// ([`crate::session`]). Signed under the key file's own topic key, never a session's.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
    #[type_name("dualpath.SessionAnnouncement.v2")]
    pub struct SessionAnnouncement = b"DPSA", ordered = false {
        /// [`crate::RunSession::boot_id`].
        pub boot_id: [u8; 16],
        /// [`crate::RunSession::started_ns`].
        pub started_ns: u64,
        /// [`crate::RunSession::nonce`].
        pub nonce: [u8; crate::session::NONCE_LEN],
        /// The supervisor's process id (for logs).
        pub pid: u32,
        /// Reserved, 0.
        pub reserved: u32,
    }
    check(_m) {
        Ok(())
    }
}

impl SessionAnnouncement {
    /// The announcement of `session` by this process.
    pub fn of(session: &crate::RunSession) -> Self {
        SessionAnnouncement {
            boot_id: session.boot_id,
            started_ns: session.started_ns,
            nonce: session.nonce,
            pid: std::process::id(),
            ..Self::blank()
        }
    }

    /// The session announced.
    pub fn session(&self) -> crate::RunSession {
        crate::RunSession { boot_id: self.boot_id, started_ns: self.started_ns, nonce: self.nonce }
    }
}

fn check_fixed_topic(topic: Topic) -> Result<(), BusError> {
    if topic.payload_kind() != PayloadKind::Fixed {
        return Err(BusError::Layout(format!("topic {topic} carries tensors, not fixed messages")));
    }
    Ok(())
}

/// Publishes fixed messages of type `T` on one topic (copying the few bytes into a loaned
/// sample) and notifies the topic's listeners.
#[derive(Debug)]
pub struct MessagePublisher<T: FixedMessage> {
    service_name: String,
    key: Option<RunKey>,
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    _service: FixedService<T>,
    _event: EventService,
}

impl<T: FixedMessage> MessagePublisher<T> {
    /// Opens (or creates) `topic` and creates publisher and notifier.
    pub fn new(bus: &Bus, topic: Topic) -> Result<Self, BusError> {
        check_fixed_topic(topic)?;
        let service_name = bus.service_name(topic);
        let service = ports::open_fixed_service::<T>(bus, topic)?;
        let event = ports::open_event(bus, topic)?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(topic.qos().loaned)
            .create()
            .map_err(BusError::port("publisher", &service_name))?;
        let notifier = ports::notifier(&bus.service_name(topic), &event)?;
        let key = bus.topic_key(topic);
        Ok(MessagePublisher { service_name, key, publisher, notifier, _service: service, _event: event })
    }

    /// The full service name.
    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    /// The event deadline of the topic (heartbeat topics: the longest allowed gap between
    /// messages).
    pub fn deadline(&self) -> Option<Duration> {
        self.notifier.deadline()
    }

    /// Sends `msg` (not validated: fault injection may send bad messages on purpose; signed on
    /// a keyed bus) and notifies. Returns the number of subscribers reached.
    pub fn send(&self, mut msg: T) -> Result<usize, BusError> {
        if let Some(key) = &self.key {
            msg.sign(key);
        }
        let n =
            self.publisher.send_copy(msg).map_err(BusError::service(ServiceOp::Send, &self.service_name))?;
        ports::notify(&self.service_name, &self.notifier)?;
        Ok(n)
    }
}

/// Receives fixed messages of type `T` from one topic, validating each.
#[derive(Debug)]
pub struct MessageSubscriber<T: FixedMessage> {
    port: SubscriberPort<T, ()>,
}

impl<T: FixedMessage> MessageSubscriber<T> {
    /// Opens (or creates) `topic` and creates subscriber and listener.
    pub fn new(bus: &Bus, topic: Topic) -> Result<Self, BusError> {
        check_fixed_topic(topic)?;
        let service = ports::open_fixed_service::<T>(bus, topic)?;
        Ok(MessageSubscriber { port: SubscriberPort::open(bus, topic, service)? })
    }

    ports::subscriber_port_methods!(T);

    /// Takes the next queued message without waiting. The message is copied out and the
    /// sample released before it is checked (magic, version, fields, then frame order).
    pub fn try_receive(&self) -> Result<Option<T>, RecvError> {
        let Some(sample) = self.port.subscriber.receive().map_err(|e| self.port.receive_failed(e))? else {
            return Ok(None);
        };
        let msg: T = *sample.payload();
        let producer = ports::fold_id(sample.origin().value());
        drop(sample);
        let verdict = msg
            .validate()
            .and_then(|()| self.port.key().map_or(Ok(()), |key| msg.verify(key)))
            .and_then(|()| match msg.frame_id() {
                Some(f) => self.port.check_order(producer, f),
                None => Ok(()),
            });
        match verdict {
            Ok(()) => {
                if let Some(f) = msg.frame_id() {
                    self.port.accept(producer, f);
                }
                Ok(Some(msg))
            }
            Err(reason) => Err(self.port.reject("fixed", reason, producer, msg.frame_id())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_text_round_trips_and_truncates_on_char_boundary() {
        let t = BoundedText::<8>::new("héllo").unwrap();
        assert_eq!(t.as_str().unwrap(), "héllo");
        assert!(BoundedText::<4>::new("hello").is_none());
        let (t, cut) = BoundedText::<2>::truncating("hé");
        assert!(cut);
        assert_eq!(t.as_str().unwrap(), "h");
    }

    #[test]
    fn corrupt_text_is_rejected() {
        let mut t = BoundedText::<4>::new("ab").unwrap();
        *t.raw_parts_mut().0 = 9;
        assert_eq!(t.as_str(), Err(RejectedMessage::TextTooLong { len: 9, cap: 4 }));
        let (len, bytes) = t.raw_parts_mut();
        *len = 2;
        bytes[0] = 0xff;
        assert!(matches!(t.as_str(), Err(RejectedMessage::TextNotUtf8 { valid_up_to: 0 })));
    }

    #[test]
    fn fixed_messages_validate() {
        assert!(PComplex::new(1, 0.5, 1, 2).validate().is_ok());
        assert!(matches!(
            PComplex::new(1, f32::NAN, 1, 2).validate(),
            Err(RejectedMessage::OutOfRange { .. })
        ));
        assert!(matches!(PComplex::default().validate(), Err(RejectedMessage::BadMagic { .. })));
        let mut a = DecoderAnswer::new(3, DecodePath::Slow, ReportStatus::Ok, "x", 1, 1, 2);
        assert!(a.validate().is_ok());
        a.route = 9;
        assert!(matches!(a.validate(), Err(RejectedMessage::UnknownCode { field: "route", .. })));
        let c = ControlMessage::new(ControlKind::CancelFrame, Some(StageId::SlowDecoder), 4, 0);
        assert!(c.validate().is_ok() && c.is_for(StageId::SlowDecoder) && !c.is_for(StageId::Encoder));
    }
}
