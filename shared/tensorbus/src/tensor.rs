//! Tensor messages: a publisher that loans a shared-memory sample sized for the tensors and
//! lets the producer write them in place, and a subscriber that validates every header
//! against its payload and hands out views into shared memory.

use std::cell::Cell;
use std::sync::Arc;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;

use crate::auth::RunKey;
use crate::bus::Bus;
use crate::clock::monotonic_ns;
use crate::error::{BusError, RecvError, RejectedMessage, ServiceOp};
use crate::header::{self, DType, Element, TensorDesc, TensorHeader, TensorSpec, TENSOR_ALIGN};
use crate::ports::{self, EventService, SubscriberPort, TensorService};
use crate::stats::TransportStats;
use crate::topic::{PayloadKind, StageId, Topic};

fn check_tensor_topic(topic: Topic) -> Result<(), BusError> {
    if topic.payload_kind() != PayloadKind::Tensor {
        return Err(BusError::Layout(format!("topic {topic} carries fixed messages, not tensors")));
    }
    Ok(())
}

/// Publishes tensor messages on one topic.
#[derive(Debug)]
pub struct TensorPublisher {
    service_name: String,
    stage: StageId,
    producer_id: u64,
    sequence: Cell<u64>,
    stats: Arc<TransportStats>,
    key: Option<RunKey>,
    // Field order = drop order: ports before their services.
    publisher: Publisher<ipc::Service, [u8], TensorHeader>,
    notifier: Notifier<ipc::Service>,
    _service: TensorService,
    _event: EventService,
}

impl TensorPublisher {
    /// Opens (or creates) `topic` and its event service and creates the publisher.
    ///
    /// `initial_max_bytes` is the first guess of the payload size; larger loans grow the
    /// shared-memory segment (power-of-two strategy), so the guess only saves a reallocation.
    pub fn new(bus: &Bus, topic: Topic, initial_max_bytes: usize) -> Result<TensorPublisher, BusError> {
        check_tensor_topic(topic)?;
        let service_name = bus.service_name(topic);
        let service = ports::open_tensor_service(bus, topic)?;
        let event = ports::open_event(bus, topic)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(initial_max_bytes.max(TENSOR_ALIGN))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(topic.qos().loaned)
            .create()
            .map_err(BusError::port("publisher", &service_name))?;
        let notifier = ports::notifier(&bus.service_name(topic), &event)?;
        Ok(TensorPublisher {
            producer_id: ports::fold_id(publisher.id().value()),
            service_name,
            stage: bus.stage(),
            sequence: Cell::new(0),
            stats: Arc::new(TransportStats::default()),
            key: bus.topic_key(topic),
            publisher,
            notifier,
            _service: service,
            _event: event,
        })
    }

    /// The producer id written into every header.
    pub fn producer_id(&self) -> u64 {
        self.producer_id
    }

    /// The full service name.
    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    /// The stage whose bus opened it (written into every header).
    pub fn stage(&self) -> StageId {
        self.stage
    }

    /// This publisher's counters.
    pub fn stats(&self) -> &Arc<TransportStats> {
        &self.stats
    }

    /// Loans a sample sized for `specs` (offsets 64-byte aligned) with its header filled in
    /// for `frame_id`; write the tensors through [`TensorSampleMut::tensor_mut`] (in place)
    /// and [`TensorSampleMut::send`] it.
    ///
    /// The loaned bytes are not cleared: they hold whatever an earlier sample left there
    /// (or zeros), so the producer must write every element it sends.
    pub fn loan(&self, frame_id: u64, specs: &[TensorSpec]) -> Result<TensorSampleMut<'_>, BusError> {
        let (table, len, count) = header::layout(specs).map_err(BusError::Layout)?;
        let mut sample = self.loan_bytes(len)?;
        let h = sample.user_header_mut();
        *h = TensorHeader {
            frame_id,
            producer_id: self.producer_id,
            stage: self.stage.code(),
            tensor_count: count,
            payload_len: len as u64,
            start_ns: monotonic_ns(),
            tensors: table,
            ..TensorHeader::default()
        };
        Ok(TensorSampleMut { publisher: self, sample })
    }

    /// Loans `payload_len` bytes with a default header and no validation, for fault
    /// injection (`corrupt`) and tests: the caller writes any header it likes. Readers reject
    /// what does not validate.
    pub fn loan_raw(&self, payload_len: usize) -> Result<RawTensorSample<'_>, BusError> {
        let sample = self.loan_bytes(payload_len)?;
        Ok(RawTensorSample { publisher: self, sample })
    }

    fn loan_bytes(&self, len: usize) -> Result<SampleMut<ipc::Service, [u8], TensorHeader>, BusError> {
        let uninit = self.publisher.loan_slice_uninit(len).map_err(|e| BusError::Loan {
            service: self.service_name.clone(),
            bytes: len,
            source: BusError::boxed(e),
        })?;
        // SAFETY: the payload lies in a POSIX shared-memory segment; the kernel zero-fills
        // such a segment when it is sized, and iceoryx2 never de-initialises a chunk when it
        // is returned, so every byte holds a defined value (zero or an earlier sample's
        // data). `u8` has no invalid values, so treating them as initialised is sound; the
        // stale contents are documented on `loan`.
        let sample = unsafe { uninit.assume_init() };
        let addr = sample.payload().as_ptr() as usize;
        if !addr.is_multiple_of(TENSOR_ALIGN) {
            return Err(BusError::Layout(format!(
                "iceoryx2 placed the payload at {addr:#x}, not {TENSOR_ALIGN}-byte aligned"
            )));
        }
        Ok(sample)
    }

    /// Sends a sample this publisher loaned and [`TensorSampleMut::detach`]ed, as
    /// [`TensorSampleMut::send`] does.
    pub fn send_detached(&self, s: DetachedTensorSample) -> Result<usize, BusError> {
        if s.producer_id != self.producer_id {
            return Err(BusError::Layout(
                "a detached sample goes back to the publisher that loaned it".into(),
            ));
        }
        self.send_sample(s.sample)
    }

    fn send_sample(
        &self,
        mut sample: SampleMut<ipc::Service, [u8], TensorHeader>,
    ) -> Result<usize, BusError> {
        let seq = self.sequence.get();
        {
            let h = sample.user_header_mut();
            h.sequence = seq;
            h.end_ns = monotonic_ns().max(h.start_ns);
            if let Some(key) = &self.key {
                h.sign(key);
            }
        }
        let bytes = sample.payload().len();
        let receivers = sample.send().map_err(BusError::service(ServiceOp::Send, &self.service_name))?;
        self.sequence.set(seq + 1);
        self.stats.sent(bytes);
        ports::notify(&self.service_name, &self.notifier)?;
        Ok(receivers)
    }
}

/// A loaned tensor sample: the header is filled, the tensors are written in place, then it is
/// sent. Dropping it without sending returns the memory.
#[derive(Debug)]
pub struct TensorSampleMut<'p> {
    publisher: &'p TensorPublisher,
    sample: SampleMut<ipc::Service, [u8], TensorHeader>,
}

impl TensorSampleMut<'_> {
    /// The header as it will be sent (sequence and `end_ns` are set by [`Self::send`]).
    pub fn header(&self) -> &TensorHeader {
        self.sample.user_header()
    }

    /// Overrides the producer start timestamp (default: the loan time), e.g. with the time
    /// the stage received its input.
    pub fn set_start_ns(&mut self, ns: u64) {
        self.sample.user_header_mut().start_ns = ns;
    }

    /// Address of the payload's first byte in this process.
    pub fn payload_ptr(&self) -> *const u8 {
        self.sample.payload().as_ptr()
    }

    /// Tensor `index` as a mutable slice of `T` in shared memory (64-byte aligned).
    pub fn tensor_mut<T: Element>(&mut self, index: usize) -> Result<&mut [T], BusError> {
        loaned_tensor_mut(&mut self.sample, index)
    }

    /// The sample without its borrow of the publisher, to travel with the work that fills it
    /// (the preprocess stage writes patches straight into it); [`TensorPublisher::send_detached`]
    /// sends it.
    pub fn detach(self) -> DetachedTensorSample {
        DetachedTensorSample { producer_id: self.publisher.producer_id, sample: self.sample }
    }

    /// All tensors as disjoint mutable byte slices, in table order, for producers that write
    /// several tensors at once (e.g. from parallel workers). Use [`cast_slice_mut`] for typed
    /// access.
    pub fn tensors_bytes_mut(&mut self) -> Vec<(TensorDesc, &mut [u8])> {
        let h = *self.sample.user_header();
        let mut rest: &mut [u8] = self.sample.payload_mut();
        let mut consumed = 0usize;
        let mut out = Vec::with_capacity(h.tensor_count as usize);
        for desc in &h.tensors[..h.tensor_count as usize] {
            let skip = desc.offset as usize - consumed;
            let (_, tail) = core::mem::take(&mut rest).split_at_mut(skip);
            let (mine, tail) = tail.split_at_mut(desc.byte_len as usize);
            rest = tail;
            consumed = (desc.offset + desc.byte_len) as usize;
            out.push((*desc, mine));
        }
        out
    }

    /// Copies `src` into tensor `index` (for producers whose output lives in their own
    /// storage); the bytes are counted as copied.
    pub fn write_from<T: Element>(&mut self, index: usize, src: &[T]) -> Result<(), BusError> {
        let stats = Arc::clone(&self.publisher.stats);
        let dst = self.tensor_mut::<T>(index)?;
        if dst.len() != src.len() {
            return Err(BusError::Layout(format!(
                "tensor {index} holds {} elements, source has {}",
                dst.len(),
                src.len()
            )));
        }
        dst.copy_from_slice(src);
        stats.copied(core::mem::size_of_val(src));
        Ok(())
    }

    /// Stamps sequence and `end_ns`, sends the sample and notifies the topic's listeners.
    /// Returns the number of subscribers it was delivered to.
    pub fn send(self) -> Result<usize, BusError> {
        self.publisher.send_sample(self.sample)
    }
}

/// Tensor `index` of a loaned sample as a mutable slice of `T` (the one accessor of both loan
/// kinds).
fn loaned_tensor_mut<T: Element>(
    sample: &mut SampleMut<ipc::Service, [u8], TensorHeader>,
    index: usize,
) -> Result<&mut [T], BusError> {
    let h = sample.user_header();
    if index >= h.tensor_count as usize {
        return Err(BusError::NoSuchTensor { index, count: h.tensor_count as usize });
    }
    let desc = h.tensors[index];
    let dtype = desc.dtype().unwrap_or(DType::U8);
    if dtype != T::DTYPE {
        return Err(BusError::DTypeMismatch { index, actual: dtype, requested: T::DTYPE });
    }
    let bytes = &mut sample.payload_mut()[desc.offset as usize..(desc.offset + desc.byte_len) as usize];
    Ok(cast_mut(bytes))
}

/// A loaned tensor sample detached from its publisher ([`TensorSampleMut::detach`]): its
/// tensors are written in place, then [`TensorPublisher::send_detached`] of the publisher
/// that loaned it sends it. Dropping it returns the memory.
#[derive(Debug)]
pub struct DetachedTensorSample {
    producer_id: u64,
    sample: SampleMut<ipc::Service, [u8], TensorHeader>,
}

impl DetachedTensorSample {
    /// The header as it will be sent.
    pub fn header(&self) -> &TensorHeader {
        self.sample.user_header()
    }

    /// Tensor `index` as a mutable slice of `T` in shared memory.
    pub fn tensor_mut<T: Element>(&mut self, index: usize) -> Result<&mut [T], BusError> {
        loaned_tensor_mut(&mut self.sample, index)
    }

    /// Overrides the producer start timestamp.
    pub fn set_start_ns(&mut self, ns: u64) {
        self.sample.user_header_mut().start_ns = ns;
    }
}

/// A loaned sample with a header the caller controls (fault injection, tests).
#[derive(Debug)]
pub struct RawTensorSample<'p> {
    publisher: &'p TensorPublisher,
    sample: SampleMut<ipc::Service, [u8], TensorHeader>,
}

impl RawTensorSample<'_> {
    /// The header, to corrupt at will.
    pub fn header_mut(&mut self) -> &mut TensorHeader {
        self.sample.user_header_mut()
    }

    /// The payload bytes.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// Sends as is (sequence and `end_ns` are not touched; on a keyed bus the header is signed
    /// as it stands) and notifies.
    pub fn send(mut self) -> Result<usize, BusError> {
        if let Some(key) = &self.publisher.key {
            self.sample.user_header_mut().sign(key);
        }
        let bytes = self.sample.payload().len();
        let receivers =
            self.sample.send().map_err(BusError::service(ServiceOp::Send, &self.publisher.service_name))?;
        self.publisher.stats.sent(bytes);
        ports::notify(&self.publisher.service_name, &self.publisher.notifier)?;
        Ok(receivers)
    }
}

/// Receives tensor messages from one topic, validating each before exposing it.
#[derive(Debug)]
pub struct TensorSubscriber {
    port: SubscriberPort<[u8], TensorHeader>,
    stats: Arc<TransportStats>,
}

impl TensorSubscriber {
    /// Opens (or creates) `topic` and its event service and creates subscriber and listener.
    pub fn new(bus: &Bus, topic: Topic) -> Result<TensorSubscriber, BusError> {
        check_tensor_topic(topic)?;
        let service = ports::open_tensor_service(bus, topic)?;
        Ok(TensorSubscriber {
            port: SubscriberPort::open(bus, topic, service)?,
            stats: Arc::new(TransportStats::default()),
        })
    }

    ports::subscriber_port_methods!(TensorSample);

    /// This subscriber's counters (views and copies of its samples count here).
    pub fn stats(&self) -> &Arc<TransportStats> {
        &self.stats
    }

    /// Takes the next queued message without waiting (polling). `Ok(None)`: nothing queued.
    /// `Err(Rejected)`: a message arrived and failed validation; it is released and logged,
    /// and the next call returns the next message.
    pub fn try_receive(&self) -> Result<Option<TensorSample>, RecvError> {
        let Some(sample) = self.port.subscriber.receive().map_err(|e| self.port.receive_failed(e))? else {
            return Ok(None);
        };
        let received_ns = monotonic_ns();
        let (producer, frame_id) = (sample.user_header().producer_id, sample.user_header().frame_id);
        match self.check(&sample) {
            Ok(()) => {
                self.port.accept(producer, frame_id);
                self.stats.received(sample.payload().len());
                Ok(Some(TensorSample { sample, received_ns, stats: Arc::clone(&self.stats) }))
            }
            Err(reason) => {
                self.stats.rejected();
                Err(self.port.reject("tensor", reason, producer, Some(frame_id)))
            }
        }
    }

    fn check(&self, sample: &Sample<ipc::Service, [u8], TensorHeader>) -> Result<(), RejectedMessage> {
        let h = sample.user_header();
        header::validate(h, sample.payload())?;
        let origin = ports::fold_id(sample.origin().value());
        if h.producer_id != origin {
            return Err(RejectedMessage::ProducerMismatch { header: h.producer_id, origin });
        }
        if let Some(key) = self.port.key() {
            h.verify(key)?;
        }
        self.port.check_order(h.producer_id, h.frame_id)
    }
}

/// A received, validated tensor message. Views borrow it, so they cannot outlive the
/// shared-memory sample; dropping it returns the sample to its producer.
#[derive(Debug)]
pub struct TensorSample {
    sample: Sample<ipc::Service, [u8], TensorHeader>,
    received_ns: u64,
    stats: Arc<TransportStats>,
}

impl TensorSample {
    /// The validated header.
    pub fn header(&self) -> &TensorHeader {
        self.sample.user_header()
    }

    /// The frame id.
    pub fn frame_id(&self) -> u64 {
        self.header().frame_id
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.header().tensor_count as usize
    }

    /// Whether the message has no tensors (never true for a validated message).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// CLOCK_MONOTONIC ns when this process took the sample.
    pub fn received_ns(&self) -> u64 {
        self.received_ns
    }

    /// Hop latency: producer's send stamp to this process's receive, ns.
    pub fn hop_ns(&self) -> u64 {
        self.received_ns.saturating_sub(self.header().end_ns)
    }

    /// The whole payload, in place.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    /// Tensor `index`, in place.
    pub fn tensor(&self, index: usize) -> Result<TensorView<'_>, BusError> {
        let h = self.header();
        if index >= h.tensor_count as usize {
            return Err(BusError::NoSuchTensor { index, count: h.tensor_count as usize });
        }
        let desc = h.tensors[index];
        let start = desc.offset as usize;
        let bytes = &self.sample.payload()[start..start + desc.byte_len as usize];
        Ok(TensorView { index, desc, bytes, stats: &self.stats })
    }

    /// Tensor `index` as a `&[T]` in shared memory (the common case: `as_slice::<f32>(0)`).
    pub fn as_slice<T: Element>(&self, index: usize) -> Result<&[T], BusError> {
        self.tensor(index)?.as_slice()
    }

    /// Every tensor, in place.
    pub fn tensors(&self) -> Vec<TensorView<'_>> {
        (0..self.len()).filter_map(|i| self.tensor(i).ok()).collect()
    }
}

/// One tensor of a received message, in shared memory.
#[derive(Debug, Clone, Copy)]
pub struct TensorView<'a> {
    index: usize,
    desc: TensorDesc,
    bytes: &'a [u8],
    stats: &'a TransportStats,
}

impl<'a> TensorView<'a> {
    /// The tensor's table entry.
    pub fn desc(&self) -> &TensorDesc {
        &self.desc
    }

    /// Role name.
    pub fn name(&self) -> String {
        self.desc.name()
    }

    /// Element type (validated).
    pub fn dtype(&self) -> DType {
        self.desc.dtype().unwrap_or(DType::U8)
    }

    /// Shape.
    pub fn shape(&self) -> Vec<usize> {
        self.desc.dims().iter().map(|&d| d as usize).collect()
    }

    /// Raw bytes, in place.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// The elements as `&[T]`, in place; `T` must match the dtype.
    pub fn as_slice<T: Element>(&self) -> Result<&'a [T], BusError> {
        if self.dtype() != T::DTYPE {
            return Err(BusError::DTypeMismatch {
                index: self.index,
                actual: self.dtype(),
                requested: T::DTYPE,
            });
        }
        Ok(cast(self.bytes))
    }

    /// Copies the elements into a new `Vec` (for consumers that need owned storage); counted
    /// as copied bytes.
    pub fn to_vec<T: Element>(&self) -> Result<Vec<T>, BusError> {
        let v = self.as_slice::<T>()?.to_vec();
        self.stats.copied(self.bytes.len());
        Ok(v)
    }

    /// Copies the elements into a reusable buffer (cleared first); counted as copied bytes.
    pub fn copy_to<T: Element>(&self, dst: &mut Vec<T>) -> Result<(), BusError> {
        let src = self.as_slice::<T>()?;
        dst.clear();
        dst.extend_from_slice(src);
        self.stats.copied(self.bytes.len());
        Ok(())
    }
}

/// Views aligned bytes as `&[T]`. The callers pass slices whose address was checked against
/// `T`'s alignment (header validation, or the loan's 64-byte check) and whose length is a
/// multiple of `size_of::<T>()`; a misaligned slice (unreachable) yields an empty view
/// rather than a panic.
fn cast<T: Element>(bytes: &[u8]) -> &[T] {
    let size = core::mem::size_of::<T>();
    if !(bytes.as_ptr() as usize).is_multiple_of(core::mem::align_of::<T>()) {
        return &[];
    }
    // SAFETY: the address is aligned for T (checked above; the header validation and the
    // 64-byte layout guarantee it), the length is rounded down to whole elements, the bytes
    // are initialised shared memory borrowed for 'a, and T: Element is plain old data
    // (every bit pattern valid).
    unsafe { core::slice::from_raw_parts(bytes.as_ptr().cast::<T>(), bytes.len() / size) }
}

fn cast_mut<T: Element>(bytes: &mut [u8]) -> &mut [T] {
    let size = core::mem::size_of::<T>();
    if !(bytes.as_ptr() as usize).is_multiple_of(core::mem::align_of::<T>()) {
        return &mut [];
    }
    // SAFETY: as in `cast`, plus the borrow is unique (&mut), so no aliasing view exists.
    unsafe { core::slice::from_raw_parts_mut(bytes.as_mut_ptr().cast::<T>(), bytes.len() / size) }
}

/// Views a mutable byte slice from [`TensorSampleMut::tensors_bytes_mut`] as `&mut [T]`.
/// Returns an empty slice if the bytes are not aligned for `T` (never for tensor slices of
/// a loaned sample, which are 64-byte aligned).
pub fn cast_slice_mut<T: Element>(bytes: &mut [u8]) -> &mut [T] {
    cast_mut(bytes)
}
