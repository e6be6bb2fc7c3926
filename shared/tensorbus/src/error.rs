//! Error types: [`BusError`] for failures of the transport itself, [`RejectedMessage`] for
//! messages that arrived but failed validation.

use crate::dtype::DType;

/// A failure of the transport: creating, opening or using an iceoryx2 resource, or a caller
/// error such as an invalid instance id or a tensor layout that does not fit the header.
///
/// Each variant names what failed; iceoryx2's own error is kept as the `source`.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The instance id is not usable as a service-name and file-name component.
    #[error("invalid instance id {id:?}: {reason}")]
    InvalidInstanceId {
        /// The rejected id.
        id: String,
        /// Why it was rejected.
        reason: &'static str,
    },
    /// The iceoryx2 configuration could not be read or parsed.
    #[error("iceoryx2 config {origin}: {reason}")]
    Config {
        /// Where the config came from (a path, or "embedded").
        origin: String,
        /// What went wrong.
        reason: String,
    },
    /// A service or node name could not be built (too long, invalid characters).
    #[error("invalid iceoryx2 name {name:?}: {reason}")]
    InvalidName {
        /// The rejected name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The iceoryx2 node of this process could not be created.
    #[error("creating the iceoryx2 node {name:?} failed")]
    Node {
        /// The node name.
        name: String,
        /// iceoryx2's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// An iceoryx2 call on a service failed: opening or creating it (incompatible settings,
    /// permissions, ...), sending on it, or receiving or waiting for an event on it (not a
    /// validation failure: those are [`RejectedMessage`]s).
    #[error("{op} {service:?} failed")]
    Service {
        /// What was attempted.
        op: ServiceOp,
        /// The full service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("creating the {port} port of {service:?} failed")]
    Port {
        /// Which kind of port.
        port: &'static str,
        /// The full service name.
        service: String,
        /// iceoryx2's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Loaning a sample from the publisher's shared memory failed (out of memory, too many
    /// loans).
    #[error("loaning a {bytes}-byte sample on {service:?} failed")]
    Loan {
        /// The full service name.
        service: String,
        /// The requested payload size.
        bytes: usize,
        /// iceoryx2's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The iceoryx2 root folder cannot be trusted (another user's, open to others, a link).
    #[error(
        "iceoryx2 root folder {path:?} {reason}; remove it if it is yours, or give this user a private \
         one: set XDG_RUNTIME_DIR to an owner-only folder (systemd: RuntimeDirectory=, as the units \
         in deploy/ do; a login session has /run/user/<uid>), or name another root-path in an \
         iceoryx2 config (DUALPATH_IOX2_CONFIG)"
    )]
    UnsafeRoot {
        /// The folder.
        path: std::path::PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// A WaitSet could not be created, attached or run.
    #[error("waitset: {what}")]
    WaitSet {
        /// What was attempted.
        what: &'static str,
        /// iceoryx2's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Listing or cleaning nodes failed.
    #[error("node cleanup: {what}")]
    Cleanup {
        /// What was attempted.
        what: String,
    },
    /// The tensor specification given to a publisher does not fit the header format.
    #[error("tensor layout: {0}")]
    Layout(String),
    /// A client opened a public service of an instance that nothing serves.
    #[error("cannot open {service}: is `dualpath serve` running on this instance, as this user? ({source})")]
    NotServed {
        /// The service.
        service: String,
        /// iceoryx2's error.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A typed view was requested with the wrong element type.
    #[error("tensor {index} has dtype {actual:?}, not {requested:?}")]
    DTypeMismatch {
        /// Tensor index in the message.
        index: usize,
        /// The dtype in the header.
        actual: DType,
        /// The dtype the caller asked for.
        requested: DType,
    },
    /// A tensor index beyond the message's tensor count.
    #[error("tensor index {index} out of range (message has {count})")]
    NoSuchTensor {
        /// Requested index.
        index: usize,
        /// Tensors in the message.
        count: usize,
    },
    /// A termination (SIGTERM) or interrupt (SIGINT) signal arrived while waiting.
    #[error("wait interrupted by a termination or interrupt signal")]
    Interrupted,
    /// Filesystem access (resource listing / removal) failed.
    #[error("{what}: {source}")]
    Io {
        /// What was attempted.
        what: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
}

/// The operation on a service that a [`BusError::Service`] names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceOp {
    /// Opening or creating the service.
    Open,
    /// Sending a sample or a notification.
    Send,
    /// Receiving a sample or waiting for an event.
    Receive,
}

impl std::fmt::Display for ServiceOp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ServiceOp::Open => "opening or creating service",
            ServiceOp::Send => "sending on",
            ServiceOp::Receive => "receiving on",
        })
    }
}

impl BusError {
    /// The `map_err` of every port creation: which port of which service failed.
    pub(crate) fn port<'a, E: std::error::Error + Send + Sync + 'static>(
        port: &'static str,
        service: &'a str,
    ) -> impl FnOnce(E) -> BusError + 'a {
        move |e| BusError::Port { port, service: service.to_owned(), source: BusError::boxed(e) }
    }

    pub(crate) fn service<E: std::error::Error + Send + Sync + 'static>(
        op: ServiceOp,
        service: &str,
    ) -> impl FnOnce(E) -> BusError + '_ {
        move |e| BusError::Service { op, service: service.to_owned(), source: BusError::boxed(e) }
    }

    pub(crate) fn boxed<E: std::error::Error + Send + Sync + 'static>(
        e: E,
    ) -> Box<dyn std::error::Error + Send + Sync> {
        Box::new(e)
    }
}

/// Why a received message was rejected by validation. A rejected message is never exposed to
/// the caller: the sample is released, the reason is logged (tracing `warn`) and returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RejectedMessage {
    /// The magic number is not the one of this message kind.
    #[error("bad magic {found:#010x} (expected {expected:#010x})")]
    BadMagic {
        /// Found value.
        found: u32,
        /// Expected value.
        expected: u32,
    },
    /// The format version is not supported by this reader.
    #[error("unsupported format version {found} (this reader speaks {supported})")]
    UnsupportedVersion {
        /// Found version.
        found: u16,
        /// Version this reader supports.
        supported: u16,
    },
    /// The header size written by the producer differs from this reader's header layout.
    #[error("header size {found} does not match this reader's layout ({expected})")]
    HeaderSizeMismatch {
        /// Found size.
        found: u16,
        /// Expected size.
        expected: u16,
    },
    /// The tensor count is zero or larger than the header's table.
    #[error("tensor count {found} outside 1..={max}")]
    BadTensorCount {
        /// Found count.
        found: u32,
        /// Table capacity.
        max: u32,
    },
    /// A tensor's dtype code is unknown.
    #[error("tensor {index}: unknown dtype code {code}")]
    UnknownDType {
        /// Tensor index.
        index: usize,
        /// The raw dtype code.
        code: u32,
    },
    /// A tensor's rank is zero or larger than the shape array.
    #[error("tensor {index}: rank {rank} outside 1..={max}")]
    BadRank {
        /// Tensor index.
        index: usize,
        /// Found rank.
        rank: u32,
        /// Shape capacity.
        max: u32,
    },
    /// A shape entry beyond the rank is non-zero (the shape array is not canonical).
    #[error("tensor {index}: shape entry {axis} beyond rank {rank} is {value}, not 0")]
    ShapeBeyondRank {
        /// Tensor index.
        index: usize,
        /// Axis index.
        axis: usize,
        /// Tensor rank.
        rank: u32,
        /// The non-zero value.
        value: u64,
    },
    /// The product of the shape times the dtype size, or offset + length, overflows.
    #[error("tensor {index}: shape product x dtype size or offset + length overflows")]
    ShapeOverflow {
        /// Tensor index.
        index: usize,
    },
    /// Shape product x dtype size differs from the tensor's byte length.
    #[error("tensor {index}: shape {shape:?} x {dtype_size} bytes = {expected} != byte length {byte_len}")]
    ShapeLengthMismatch {
        /// Tensor index.
        index: usize,
        /// The shape (first `rank` entries).
        shape: Vec<u64>,
        /// Bytes per element.
        dtype_size: usize,
        /// Shape product x dtype size.
        expected: u64,
        /// Byte length in the header.
        byte_len: u64,
    },
    /// A tensor's offset is not a multiple of the format's tensor alignment.
    #[error("tensor {index}: offset {offset} not a multiple of {align}")]
    MisalignedOffset {
        /// Tensor index.
        index: usize,
        /// The offset.
        offset: u64,
        /// Required alignment.
        align: usize,
    },
    /// A tensor's data address in this process is not aligned for its dtype.
    #[error("tensor {index}: data address {addr:#x} not aligned to {align}")]
    MisalignedData {
        /// Tensor index.
        index: usize,
        /// The address.
        addr: usize,
        /// Required alignment.
        align: usize,
    },
    /// A tensor starts before the previous one ends (tensors must be ordered and disjoint).
    #[error("tensor {index}: offset {offset} overlaps the previous tensor ending at {prev_end}")]
    Overlap {
        /// Tensor index.
        index: usize,
        /// Its offset.
        offset: u64,
        /// End of the previous tensor.
        prev_end: u64,
    },
    /// A tensor extends past the payload.
    #[error("tensor {index}: bytes {offset}..{end} exceed the payload of {payload_len} bytes")]
    OutOfBounds {
        /// Tensor index.
        index: usize,
        /// Its offset.
        offset: u64,
        /// Its end.
        end: u64,
        /// Payload length.
        payload_len: u64,
    },
    /// The payload length in the header differs from the sample's actual payload length, or
    /// the last tensor does not end the payload.
    #[error("payload length: header says {header}, sample has {actual}, tensors end at {tensors_end}")]
    PayloadLengthMismatch {
        /// Header value.
        header: u64,
        /// Sample payload length.
        actual: u64,
        /// End of the last tensor.
        tensors_end: u64,
    },
    /// Unused tensor-table entries are not zeroed.
    #[error("tensor table entry {index} beyond the tensor count is not empty")]
    StaleTableEntry {
        /// Entry index.
        index: usize,
    },
    /// The producer's end timestamp precedes its start timestamp.
    #[error("producer timestamps: end {end_ns} < start {start_ns}")]
    BadTimestamps {
        /// Start, ns.
        start_ns: u64,
        /// End, ns.
        end_ns: u64,
    },
    /// The MAC does not verify under the run key: the message was not sent by a holder of
    /// the key, or it was altered after it was sent.
    #[error("bad MAC: not sent by a holder of the run key, or altered")]
    BadMac,
    /// The producer id in the header is not the id of the iceoryx2 publisher that sent it.
    #[error("producer id {header:#x} is not the sending publisher's {origin:#x}")]
    ProducerMismatch {
        /// Header value.
        header: u64,
        /// Derived from the sending publisher's unique id.
        origin: u64,
    },
    /// The frame id is not greater than the last one accepted from the same producer.
    #[error("frame id {frame_id} from producer {producer:#x} is not after the last accepted {last}")]
    NonMonotonicFrame {
        /// The producer.
        producer: u64,
        /// Frame id received.
        frame_id: u64,
        /// Last accepted frame id of that producer.
        last: u64,
    },
    /// A bounded text field has a length beyond its capacity.
    #[error("text length {len} exceeds capacity {cap}")]
    TextTooLong {
        /// Declared length.
        len: u32,
        /// Capacity.
        cap: usize,
    },
    /// A bounded text field is not valid UTF-8.
    #[error("text is not valid UTF-8 (error at byte {valid_up_to})")]
    TextNotUtf8 {
        /// Position of the first invalid byte.
        valid_up_to: usize,
    },
    /// An enum-coded field of a fixed message holds an unknown value.
    #[error("field {field}: unknown code {code}")]
    UnknownCode {
        /// The field.
        field: &'static str,
        /// The raw value.
        code: u32,
    },
    /// A floating-point field is not finite or outside its range.
    #[error("field {field}: value {value} outside {range}")]
    OutOfRange {
        /// The field.
        field: &'static str,
        /// The value.
        value: f64,
        /// The allowed range, in words.
        range: &'static str,
    },
}

/// What a receive call produced when it did not produce a valid message.
#[derive(Debug, thiserror::Error)]
pub enum RecvError {
    /// A message arrived and was rejected; it has been released.
    #[error("rejected message: {0}")]
    Rejected(#[from] RejectedMessage),
    /// The transport failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}
