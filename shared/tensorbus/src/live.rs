//! The two public services of a serving instance (`dualpath serve`): camera frames in,
//! decisions out. Unlike the [`crate::Topic`]s between the stages they have many
//! publishers or subscribers (the clients), carry no run-key MAC (a client has no key; what
//! it sends is input to distrust, and every field is checked) and keep their layout fixed
//! for clients in other languages: Python (ctypes) and C (`include/dualpath_live.h`).
//!
//! * `dualpath/<instance>/frames`: one sample per camera frame, [`CameraFrameHeader`] as the
//!   user header and the raw pixels as the `[u8]` payload, written once by the client into
//!   the loaned sample and read in place by the preprocess stage. The supervisor reads only
//!   the header.
//! * `dualpath/<instance>/decisions`: one [`DecisionMessage`] per frame received, whatever
//!   became of it (decided, degraded or dropped as stale).
//!
//! Each has an event service of the same name: a client notifies `frames` after each send,
//! the supervisor notifies `decisions` after each decision, so nobody polls.

use core::fmt::Debug;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::bus::{instance_config, BusOptions, InstanceId};
use crate::error::{BusError, ServiceOp};
use crate::message::BoundedText;
use crate::ports::{self, EVENT_PRODUCER_CREATED, EVENT_PRODUCER_DEAD, EVENT_PRODUCER_DROPPED};

/// Magic of a camera frame header: `DPCF` read as a little-endian `u32`.
pub const CAMERA_MAGIC: u32 = u32::from_le_bytes(*b"DPCF");
/// Layout revision of [`CameraFrameHeader`].
pub const CAMERA_VERSION: u32 = 1;
/// Magic of a decision message: `DPDC` read as a little-endian `u32`.
pub const DECISION_MAGIC: u32 = u32::from_le_bytes(*b"DPDC");
/// Layout revision of [`DecisionMessage`].
pub const DECISION_VERSION: u32 = 1;
/// Largest width or height a camera frame may declare.
pub const MAX_CAMERA_SIDE: u32 = 16_384;
/// Capacity of [`DecisionMessage::record`]: the JSON decision record, S-CoT text included.
pub const DECISION_RECORD_CAP: usize = 8192;

/// How many clients may publish frames at once.
pub const MAX_FRAME_PUBLISHERS: usize = 8;
/// How many clients may read decisions at once.
pub const MAX_DECISION_SUBSCRIBERS: usize = 16;
/// Frames a subscriber of `frames` may queue and hold: the preprocess stage keeps the frames
/// the supervisor may still dispatch (the waiting ones and the one in work).
pub const FRAME_BUFFER: usize = 8;
/// Decisions queued per client before the oldest is overwritten.
pub const DECISION_BUFFER: usize = 64;

/// One of the two public services.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveService {
    /// Client -> pipeline: camera frames.
    Frames,
    /// Pipeline -> clients: decisions.
    Decisions,
}

impl LiveService {
    /// The last part of the service name.
    pub const fn path(self) -> &'static str {
        match self {
            LiveService::Frames => "frames",
            LiveService::Decisions => "decisions",
        }
    }

    /// `dualpath/<instance>/<path>`.
    pub fn service_name(self, instance: &InstanceId) -> String {
        format!("dualpath/{instance}/{}", self.path())
    }
}

wire_codes! {
    /// How a camera frame's pixels are laid out in a row.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum PixelFormat {
        /// 3 bytes a pixel: red, green, blue.
        Rgb8 = 1,
        /// 3 bytes a pixel: blue, green, red (OpenCV's order).
        Bgr8 = 2,
        /// 4 bytes a pixel: red, green, blue, alpha (alpha is ignored).
        Rgba8 = 3,
    }
}

impl PixelFormat {
    /// Every format.
    pub const ALL: [PixelFormat; 3] = [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Rgba8];

    /// Bytes a pixel.
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 => 4,
        }
    }

    /// Byte offsets of red, green and blue within a pixel.
    pub const fn rgb_offsets(self) -> [usize; 3] {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Rgba8 => [0, 1, 2],
            PixelFormat::Bgr8 => [2, 1, 0],
        }
    }

    /// The spelling on command lines: `rgb8`, `bgr8`, `rgba8`.
    pub const fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "rgb8",
            PixelFormat::Bgr8 => "bgr8",
            PixelFormat::Rgba8 => "rgba8",
        }
    }

    /// Parses [`PixelFormat::name`].
    pub fn from_name(s: &str) -> Option<PixelFormat> {
        PixelFormat::ALL.into_iter().find(|f| f.name() == s)
    }
}

wire_codes! {
    /// The navigation command of a camera frame (NAVSIM's driving command), as the header's
    /// `command` code.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum DriveCommand {
        /// Go straight.
        Straight = 0,
        /// Turn or change left.
        Left = 1,
        /// Turn or change right.
        Right = 2,
        /// No command.
        Unknown = 3,
    }
}

impl DriveCommand {
    /// Every command, in code order.
    pub const ALL: [DriveCommand; 4] =
        [DriveCommand::Straight, DriveCommand::Left, DriveCommand::Right, DriveCommand::Unknown];

    /// The spelling in scenes files and prompts: `straight`, `left`, `right`, `unknown`.
    pub const fn name(self) -> &'static str {
        match self {
            DriveCommand::Straight => "straight",
            DriveCommand::Left => "left",
            DriveCommand::Right => "right",
            DriveCommand::Unknown => "unknown",
        }
    }

    /// Parses [`DriveCommand::name`].
    pub fn from_name(s: &str) -> Option<DriveCommand> {
        DriveCommand::ALL.into_iter().find(|c| c.name() == s)
    }
}

/// The header of one camera frame (`#[repr(C)]`, 80 bytes, 8-byte aligned; the C declaration
/// is `include/dualpath_live.h`, checked by a test). The payload holds `height` rows of
/// `stride` bytes; the last row needs only `width * bytes_per_pixel`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("dualpath.CameraFrame.v1")]
pub struct CameraFrameHeader {
    /// [`CAMERA_MAGIC`].
    pub magic: u32,
    /// [`CAMERA_VERSION`].
    pub version: u32,
    /// The client's id, echoed in its decisions (two clients tell theirs apart by it).
    pub source_id: u64,
    /// The client's frame id, echoed in the decision.
    pub frame_id: u64,
    /// When the camera captured the frame, CLOCK_MONOTONIC ns: the frame's deadline counts
    /// from here.
    pub capture_ns: u64,
    /// Ego speed, m/s.
    pub speed_mps: f64,
    /// Ego longitudinal acceleration, m/s².
    pub accel_mps2: f64,
    /// Ego yaw rate, rad/s.
    pub yaw_rate_rps: f64,
    /// [`DriveCommand`] code: 0 straight, 1 left, 2 right, 3 unknown.
    pub command: u32,
    /// [`PixelFormat`] code.
    pub pixel_format: u32,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes from the start of one row to the next (at least `width * bytes_per_pixel`).
    pub stride: u32,
    /// The client's count of the frames it sent from this `source_id`, from 1 (0: not
    /// counted). The server counts the numbers it never read as frames lost before it read
    /// them, and echoes the number in the frame's decision (`send_sequence`).
    pub sequence: u32,
}

impl CameraFrameHeader {
    /// A header with the magic and version set and every other field zero.
    pub fn new() -> CameraFrameHeader {
        CameraFrameHeader { magic: CAMERA_MAGIC, version: CAMERA_VERSION, ..CameraFrameHeader::default() }
    }

    /// The pixel format, when the code is known.
    pub fn format(&self) -> Option<PixelFormat> {
        PixelFormat::from_code(self.pixel_format)
    }

    /// The bytes the pixels of this header need: `stride * (height - 1) + width * bpp`.
    pub fn pixel_bytes(&self) -> Option<usize> {
        let bpp = self.format()?.bytes_per_pixel();
        let (w, h, stride) = (self.width as usize, self.height as usize, self.stride as usize);
        stride.checked_mul(h.checked_sub(1)?)?.checked_add(w.checked_mul(bpp)?)
    }

    /// Checks the header's layout fields against a payload of `payload_len` bytes (what a
    /// reader must know before it touches a pixel). The ego state and command are the
    /// pipeline's to judge.
    pub fn check_layout(&self, payload_len: usize) -> Result<(), String> {
        if self.magic != CAMERA_MAGIC {
            return Err(format!(
                "camera frame header: magic {:#010x}, expected {CAMERA_MAGIC:#010x}",
                self.magic
            ));
        }
        if self.version != CAMERA_VERSION {
            return Err(format!(
                "camera frame header: version {}, this pipeline reads {CAMERA_VERSION}",
                self.version
            ));
        }
        let format = self.format().ok_or_else(|| {
            format!(
                "camera frame header: pixel_format {} is not 1 (rgb8), 2 (bgr8) or 3 (rgba8)",
                self.pixel_format
            )
        })?;
        for (name, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_CAMERA_SIDE {
                return Err(format!("camera frame header: {name} {v} is outside [1, {MAX_CAMERA_SIDE}]"));
            }
        }
        let row = self.width as usize * format.bytes_per_pixel();
        if (self.stride as usize) < row {
            return Err(format!(
                "camera frame header: stride {} is less than width {} x {} bytes ({row})",
                self.stride,
                self.width,
                format.bytes_per_pixel()
            ));
        }
        let need = self.pixel_bytes().unwrap_or(usize::MAX);
        if payload_len < need {
            return Err(format!(
                "camera frame: payload of {payload_len} bytes, the header's {}x{} {} at stride {} needs {need}",
                self.width,
                self.height,
                format.name(),
                self.stride
            ));
        }
        Ok(())
    }
}

/// One decision, as the supervisor publishes it (`#[repr(C)]`; C: `include/dualpath_live.h`).
/// `record` is the decision's JSON line as `decisions.jsonl` has it, with `source_id`,
/// `frame_id`, `capture_ns` and `decided_ns`; the fixed fields repeat what a client needs
/// without parsing it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("dualpath.Decision.v1")]
pub struct DecisionMessage {
    /// [`DECISION_MAGIC`].
    pub magic: u32,
    /// [`DECISION_VERSION`].
    pub version: u32,
    /// The client's id from the frame header.
    pub source_id: u64,
    /// The client's frame id.
    pub frame_id: u64,
    /// The frame's capture time, CLOCK_MONOTONIC ns.
    pub capture_ns: u64,
    /// When the pipeline decided it, CLOCK_MONOTONIC ns.
    pub decided_ns: u64,
    /// The JSON decision record (UTF-8).
    pub record: BoundedText<DECISION_RECORD_CAP>,
}

impl Default for DecisionMessage {
    fn default() -> Self {
        DecisionMessage {
            magic: DECISION_MAGIC,
            version: DECISION_VERSION,
            source_id: 0,
            frame_id: 0,
            capture_ns: 0,
            decided_ns: 0,
            record: BoundedText::default(),
        }
    }
}

impl DecisionMessage {
    /// A decision for `(source_id, frame_id)`; `None` when the record is over
    /// [`DECISION_RECORD_CAP`] bytes.
    pub fn new(
        source_id: u64,
        frame_id: u64,
        capture_ns: u64,
        decided_ns: u64,
        record: &str,
    ) -> Option<DecisionMessage> {
        Some(DecisionMessage {
            source_id,
            frame_id,
            capture_ns,
            decided_ns,
            record: BoundedText::new(record)?,
            ..DecisionMessage::default()
        })
    }

    /// The record, after the magic, version and text checks.
    pub fn record(&self) -> Result<&str, String> {
        if self.magic != DECISION_MAGIC || self.version != DECISION_VERSION {
            return Err(format!("decision message: magic {:#010x} version {}", self.magic, self.version));
        }
        self.record.as_str().map_err(|e| format!("decision message: {e}"))
    }
}

/// What a client needs to join a serving instance, as the JSON `dualpath serve` writes to
/// `<out>/serve.json` (a client in another language reads it to configure its iceoryx2 node):
/// the instance, the iceoryx2 root folder and file prefix, the two service names, the type
/// names of their messages, and the largest frame the server expects (a client sizes its
/// first shared-memory loan by it, so its segment never has to grow).
pub fn connection_info(
    instance: &InstanceId,
    options: &BusOptions,
    max_frame_bytes: usize,
) -> Result<serde_json::Value, BusError> {
    let config = instance_config(instance, options)?;
    Ok(serde_json::json!({
        "instance": instance.as_str(),
        "max_frame_bytes": max_frame_bytes,
        "iceoryx2": {
            "root_path": config.global.root_path().as_string().to_string(),
            "prefix": config.global.prefix.as_string().to_string(),
        },
        "services": {
            "frames": LiveService::Frames.service_name(instance),
            "decisions": LiveService::Decisions.service_name(instance),
        },
        "types": {
            // SAFETY: `type_name` only reads the name the derive attribute gave.
            "frame_header": unsafe { <CameraFrameHeader as ZeroCopySend>::type_name() },
            "frame_header_size": core::mem::size_of::<CameraFrameHeader>(),
            // SAFETY: as above.
            "decision": unsafe { <DecisionMessage as ZeroCopySend>::type_name() },
            "decision_size": core::mem::size_of::<DecisionMessage>(),
            "decision_record_cap": DECISION_RECORD_CAP,
        },
        "pid": std::process::id(),
    }))
}

type FrameService = publish_subscribe::PortFactory<ipc::Service, [u8], CameraFrameHeader>;
type DecisionService = publish_subscribe::PortFactory<ipc::Service, DecisionMessage, ()>;
type EventService = event::PortFactory<ipc::Service>;

/// Whether a port creates the service (the serving instance) or joins one (a client, which
/// fails when nothing serves the instance).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Open {
    Create,
    Join,
}

fn iox_name(instance: &InstanceId, service: LiveService) -> Result<(String, ServiceName), BusError> {
    let name = service.service_name(instance);
    let iox = crate::bus::iox_service_name(&name)?;
    Ok((name, iox))
}

/// The error a client gets when nothing serves the instance.
fn not_served<E: std::error::Error + Send + Sync + 'static>(name: &str) -> impl FnOnce(E) -> BusError + '_ {
    move |e| BusError::NotServed { service: name.to_string(), source: BusError::boxed(e) }
}

fn frame_service(
    node: &Node<ipc::Service>,
    instance: &InstanceId,
    open: Open,
) -> Result<FrameService, BusError> {
    let (name, iox) = iox_name(instance, LiveService::Frames)?;
    let builder = node.service_builder(&iox).publish_subscribe::<[u8]>().user_header::<CameraFrameHeader>();
    match open {
        Open::Create => builder
            .max_publishers(MAX_FRAME_PUBLISHERS)
            // The supervisor, the preprocess stage and a restarted preprocess stage whose dead
            // predecessor is not cleaned up yet.
            .max_subscribers(3)
            .subscriber_max_buffer_size(FRAME_BUFFER)
            .subscriber_max_borrowed_samples(FRAME_BUFFER)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(BusError::service(ServiceOp::Open, &name)),
        Open::Join => builder.open().map_err(not_served(&name)),
    }
}

fn decision_service(
    node: &Node<ipc::Service>,
    instance: &InstanceId,
    open: Open,
) -> Result<DecisionService, BusError> {
    let (name, iox) = iox_name(instance, LiveService::Decisions)?;
    let builder = node.service_builder(&iox).publish_subscribe::<DecisionMessage>();
    match open {
        Open::Create => builder
            .max_publishers(1)
            .max_subscribers(MAX_DECISION_SUBSCRIBERS)
            .subscriber_max_buffer_size(DECISION_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(BusError::service(ServiceOp::Open, &name)),
        Open::Join => builder.open().map_err(not_served(&name)),
    }
}

fn event_service(
    node: &Node<ipc::Service>,
    instance: &InstanceId,
    service: LiveService,
    open: Open,
) -> Result<EventService, BusError> {
    let (name, iox) = iox_name(instance, service)?;
    let builder = node.service_builder(&iox).event();
    match open {
        Open::Create => builder
            .max_notifiers(MAX_DECISION_SUBSCRIBERS)
            .max_listeners(MAX_DECISION_SUBSCRIBERS)
            .notifier_created_event(EVENT_PRODUCER_CREATED)
            .notifier_dropped_event(EVENT_PRODUCER_DROPPED)
            .notifier_dead_event(EVENT_PRODUCER_DEAD)
            .disable_deadline()
            .open_or_create()
            .map_err(BusError::service(ServiceOp::Open, &format!("{name} (event)"))),
        Open::Join => builder.open().map_err(not_served(&name)),
    }
}

impl ClientPorts {
    fn open(
        node: &Node<ipc::Service>,
        instance: &InstanceId,
        frames_name: &str,
        decisions_name: &str,
        max_frame_bytes: usize,
    ) -> Result<ClientPorts, BusError> {
        let frames = frame_service(node, instance, Open::Join)?;
        let frames_event = event_service(node, instance, LiveService::Frames, Open::Join)?;
        let decisions = decision_service(node, instance, Open::Join)?;
        let decisions_event = event_service(node, instance, LiveService::Decisions, Open::Join)?;
        let publisher = frames
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(BusError::port("publisher", frames_name))?;
        let frames_notifier = ports::notifier(frames_name, &frames_event)?;
        let subscriber = decisions
            .subscriber_builder()
            .buffer_size(DECISION_BUFFER)
            .create()
            .map_err(BusError::port("subscriber", decisions_name))?;
        // Connected now, not at the first read: a decision lies in a connection this client
        // holds, which outlives the server's publisher, so what the server answered before it
        // stopped is still read after it is gone.
        subscriber.update_connections().map_err(BusError::service(ServiceOp::Open, decisions_name))?;
        let decisions_listener = decisions_event
            .listener_builder()
            .create()
            .map_err(BusError::port("listener", decisions_name))?;
        Ok(ClientPorts {
            publisher,
            frames_notifier,
            subscriber,
            decisions_listener,
            _frames: frames,
            _frames_event: frames_event,
            _decisions: decisions,
            _decisions_event: decisions_event,
        })
    }
}

/// A camera frame as the pipeline received it: the header and the pixels, in shared memory
/// until dropped.
#[derive(Debug)]
pub struct CameraSample {
    sample: Sample<ipc::Service, [u8], CameraFrameHeader>,
}

impl CameraSample {
    /// The header as the client wrote it (check it with [`CameraFrameHeader::check_layout`]).
    pub fn header(&self) -> &CameraFrameHeader {
        self.sample.user_header()
    }

    /// The payload, in place.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    /// The pixels after the layout check: `header.pixel_bytes()` bytes, in place.
    pub fn pixels(&self) -> Result<&[u8], String> {
        let h = self.header();
        h.check_layout(self.payload().len())?;
        Ok(&self.payload()[..h.pixel_bytes().unwrap_or(0)])
    }
}

/// The pipeline's reader of `frames` (the supervisor, for headers, and the preprocess stage,
/// for pixels). It creates the service when it is first.
#[derive(Debug)]
pub struct CameraSubscriber {
    service_name: String,
    // Field order = drop order: ports before their services.
    subscriber: Subscriber<ipc::Service, [u8], CameraFrameHeader>,
    listener: Listener<ipc::Service>,
    _service: FrameService,
    _event: EventService,
}

impl CameraSubscriber {
    /// Opens (or creates) `frames` of `instance` on `node`.
    pub fn new(node: &Node<ipc::Service>, instance: &InstanceId) -> Result<CameraSubscriber, BusError> {
        let service_name = LiveService::Frames.service_name(instance);
        let service = frame_service(node, instance, Open::Create)?;
        let event = event_service(node, instance, LiveService::Frames, Open::Create)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(FRAME_BUFFER)
            .create()
            .map_err(BusError::port("subscriber", &service_name))?;
        let listener =
            event.listener_builder().create().map_err(BusError::port("listener", &service_name))?;
        Ok(CameraSubscriber { service_name, subscriber, listener, _service: service, _event: event })
    }

    /// The listener woken by every frame sent.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// The full service name.
    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    /// Whether a frame is waiting to be taken with [`CameraSubscriber::next`].
    pub fn has_samples(&self) -> Result<bool, BusError> {
        self.subscriber.has_samples().map_err(BusError::service(ServiceOp::Receive, &self.service_name))
    }

    /// Reads the listener's pending events (frames sent, clients that came or went). A
    /// caller that waits on [`CameraSubscriber::listener`] must read them each time it wakes,
    /// or the wait returns at once, forever: a client that left made the preprocess stage
    /// spin at 100 % CPU until the next frame.
    pub fn drain_events(&self) -> Result<crate::EventSummary, BusError> {
        ports::drain(&self.service_name, &self.listener)
    }

    /// The next frame received (pending wake-ups are drained first), valid or not: the
    /// caller judges the header.
    pub fn next(&self) -> Result<Option<CameraSample>, BusError> {
        // A failed drain only means a later wake-up may be spurious.
        let _ = ports::drain(&self.service_name, &self.listener);
        let sample =
            self.subscriber.receive().map_err(BusError::service(ServiceOp::Receive, &self.service_name))?;
        Ok(sample.map(|sample| CameraSample { sample }))
    }
}

/// The pipeline's writer of `decisions` (the supervisor).
#[derive(Debug)]
pub struct DecisionPublisher {
    service_name: String,
    publisher: Publisher<ipc::Service, DecisionMessage, ()>,
    notifier: Notifier<ipc::Service>,
    _service: DecisionService,
    _event: EventService,
}

impl DecisionPublisher {
    /// Opens (or creates) `decisions` of `instance` on `node`.
    pub fn new(node: &Node<ipc::Service>, instance: &InstanceId) -> Result<DecisionPublisher, BusError> {
        let service_name = LiveService::Decisions.service_name(instance);
        let service = decision_service(node, instance, Open::Create)?;
        let event = event_service(node, instance, LiveService::Decisions, Open::Create)?;
        // A fixed-size message: in the static segment of the bus config's default, which a
        // client maps when it connects, so what is sent survives this publisher.
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(BusError::port("publisher", &service_name))?;
        let notifier = ports::notifier(&service_name, &event)?;
        Ok(DecisionPublisher { service_name, publisher, notifier, _service: service, _event: event })
    }

    /// The full service name.
    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    /// Publishes one decision and wakes the clients.
    pub fn send(&self, message: DecisionMessage) -> Result<(), BusError> {
        let sample = self.publisher.loan_uninit().map_err(|e| BusError::Loan {
            service: self.service_name.clone(),
            bytes: core::mem::size_of::<DecisionMessage>(),
            source: BusError::boxed(e),
        })?;
        sample
            .write_payload(message)
            .send()
            .map_err(BusError::service(ServiceOp::Send, &self.service_name))?;
        ports::notify(&self.service_name, &self.notifier)
    }
}

/// A client of a serving instance: its own iceoryx2 node on the instance's config, a frame
/// publisher and a decision subscriber. The Rust client crate (`dualpath-client`) wraps it.
#[derive(Debug)]
pub struct LiveClient {
    instance: InstanceId,
    frames_name: String,
    decisions_name: String,
    config: iceoryx2::config::Config,
    // `Option` only so `Drop` can release the ports, then the node, then look for leftovers.
    ports: Option<ClientPorts>,
    node: Option<Node<ipc::Service>>,
}

/// A client's ports and their services (field order = drop order).
#[derive(Debug)]
struct ClientPorts {
    publisher: Publisher<ipc::Service, [u8], CameraFrameHeader>,
    frames_notifier: Notifier<ipc::Service>,
    subscriber: Subscriber<ipc::Service, DecisionMessage, ()>,
    decisions_listener: Listener<ipc::Service>,
    _frames: FrameService,
    _frames_event: EventService,
    _decisions: DecisionService,
    _decisions_event: EventService,
}

impl Drop for LiveClient {
    /// Ports, then the node; the last node of the instance out removes its management
    /// segment (as [`crate::Bus`] does), so a client leaves no file behind.
    fn drop(&mut self) {
        drop(self.ports.take());
        drop(self.node.take());
        crate::bus::remove_global_mgmt_if_last(&self.config);
    }
}

impl LiveClient {
    /// Joins `instance` (served by `dualpath serve` as this user), with room for frames of up
    /// to `max_frame_bytes` before the first grows the shared memory.
    pub fn connect(
        instance: &InstanceId,
        options: &BusOptions,
        max_frame_bytes: usize,
    ) -> Result<LiveClient, BusError> {
        LiveClient::connect_with(instance, &instance_config(instance, options)?, max_frame_bytes)
    }

    /// As [`LiveClient::connect`], on an iceoryx2 config the caller built (the root folder and
    /// file prefix of a connection file, see [`connection_info`]).
    pub fn connect_with(
        instance: &InstanceId,
        config: &iceoryx2::config::Config,
        max_frame_bytes: usize,
    ) -> Result<LiveClient, BusError> {
        let node = crate::bus::create_node(&format!("dualpath-client-{}", std::process::id()), config)?;
        let frames_name = LiveService::Frames.service_name(instance);
        let decisions_name = LiveService::Decisions.service_name(instance);
        let ports = ClientPorts::open(&node, instance, &frames_name, &decisions_name, max_frame_bytes);
        let mut client = LiveClient {
            instance: instance.clone(),
            frames_name,
            decisions_name,
            config: config.clone(),
            ports: None,
            node: Some(node),
        };
        // On an error the client is dropped: its node goes (and with it, when last, the
        // management segment).
        client.ports = Some(ports?);
        Ok(client)
    }

    fn ports(&self) -> &ClientPorts {
        self.ports.as_ref().expect("the ports live until the client is dropped")
    }

    /// Whether the instance's server is there: its supervisor's node (`dualpath-supervisor`)
    /// is listed and its process alive. A server that stopped has removed its node; one that
    /// was killed leaves it dead until a cleanup. It lists the instance's node folder, so a
    /// caller checks it now and then, not per frame.
    pub fn server_alive(&self) -> Result<bool, BusError> {
        let supervisor = crate::bus::stage_node_name(crate::StageId::Supervisor);
        Ok(crate::bus::list_nodes(&self.config)?
            .iter()
            .any(|n| n.alive && n.name.as_deref() == Some(supervisor.as_str())))
    }

    /// The instance this client joined.
    pub fn instance(&self) -> &InstanceId {
        &self.instance
    }

    /// The iceoryx2 node (for callers that build their own wait set).
    pub fn node(&self) -> &Node<ipc::Service> {
        self.node.as_ref().expect("the node lives until the client is dropped")
    }

    /// Sends one frame: loans `header.pixel_bytes()` bytes of shared memory, lets `fill`
    /// write the pixels there (in place: this is the only time they are written), and sends
    /// the sample. The header's layout is checked first; a bad one is refused here, before
    /// anything is sent.
    pub fn send_frame(
        &self,
        header: CameraFrameHeader,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), BusError> {
        // The layout checks name what is wrong; with them passed the size is known.
        header.check_layout(usize::MAX).map_err(BusError::Layout)?;
        let len = header.pixel_bytes().unwrap_or(0);
        self.send_raw(header, len, fill)
    }

    /// Sends `header` with `len` payload bytes and no checks (tests of the pipeline's own
    /// checks, fault injection).
    pub fn send_raw(
        &self,
        header: CameraFrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), BusError> {
        // The answer to this frame must find this client connected to the publisher that
        // is there now (a restarted server's is new), or it is lost if that server stops
        // before the next read.
        self.ports()
            .subscriber
            .update_connections()
            .map_err(BusError::service(ServiceOp::Receive, &self.decisions_name))?;
        let uninit = self.ports().publisher.loan_slice_uninit(len).map_err(|e| BusError::Loan {
            service: self.frames_name.clone(),
            bytes: len,
            source: BusError::boxed(e),
        })?;
        // SAFETY: the payload lies in a POSIX shared-memory segment that the kernel zero-fills
        // when it is sized and iceoryx2 never de-initialises, so each byte is zero or an
        // earlier frame's; `u8` has no invalid values.
        let mut sample = unsafe { uninit.assume_init() };
        *sample.user_header_mut() = header;
        fill(sample.payload_mut());
        sample.send().map_err(BusError::service(ServiceOp::Send, &self.frames_name))?;
        self.ports()
            .frames_notifier
            .notify()
            .map_err(BusError::service(ServiceOp::Send, &self.frames_name))?;
        Ok(())
    }

    /// The next decision queued for this client, without waiting.
    pub fn try_decision(&self) -> Result<Option<DecisionMessage>, BusError> {
        // A failed drain only means a later wake-up may be spurious.
        let _ = ports::drain(&self.decisions_name, &self.ports().decisions_listener);
        let s = self
            .ports()
            .subscriber
            .receive()
            .map_err(BusError::service(ServiceOp::Receive, &self.decisions_name))?;
        Ok(s.map(|s| *s.payload()))
    }

    /// Waits up to `timeout` for the next decision.
    pub fn decision_timeout(&self, timeout: Duration) -> Result<Option<DecisionMessage>, BusError> {
        let until = std::time::Instant::now() + timeout;
        loop {
            if let Some(d) = self.try_decision()? {
                return Ok(Some(d));
            }
            let left = until.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            let _ = self
                .ports()
                .decisions_listener
                .timed_wait(|_| {}, left)
                .map_err(BusError::service(ServiceOp::Receive, &self.decisions_name))?;
        }
    }
}
