//! Opening the iceoryx2 services of a topic with the same settings from every process, so
//! any process may be the one that creates them (`open_or_create`).

use core::fmt::Debug;
use core::time::Duration;
use std::cell::{Cell, RefCell};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

use crate::bus::Bus;
use crate::error::{BusError, ServiceOp};
use crate::header::TensorHeader;
use crate::topic::Topic;

/// Event id a producer sends after each sample ("data ready").
pub const EVENT_SAMPLE: EventId = EventId::new(0);
/// Event id iceoryx2 emits when a notifier (producer) of the topic is created.
pub const EVENT_PRODUCER_CREATED: EventId = EventId::new(1);
/// Event id iceoryx2 emits when a notifier (producer) of the topic is dropped.
pub const EVENT_PRODUCER_DROPPED: EventId = EventId::new(2);
/// Event id iceoryx2 emits after it cleaned up a dead notifier's node (a producer died).
pub const EVENT_PRODUCER_DEAD: EventId = EventId::new(3);

/// One slice of an unbounded wait (the wait is repeated; only bounds a single kernel wait).
pub(crate) const LONG_WAIT: core::time::Duration = core::time::Duration::from_secs(3600);

/// What one drain of a topic's listener saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EventSummary {
    /// "Data ready" notifications.
    pub samples: u64,
    /// Producers created.
    pub producers_created: u64,
    /// Producers dropped (orderly).
    pub producers_dropped: u64,
    /// Producers found dead (after dead-node cleanup).
    pub producers_dead: u64,
}

impl EventSummary {
    pub(crate) fn count(&mut self, id: EventId, count: u64) {
        match id.as_value() {
            0 => self.samples += count,
            1 => self.producers_created += count,
            2 => self.producers_dropped += count,
            3 => self.producers_dead += count,
            _ => {}
        }
    }
}

pub(crate) type TensorService = publish_subscribe::PortFactory<ipc::Service, [u8], TensorHeader>;
pub(crate) type FixedService<T> = publish_subscribe::PortFactory<ipc::Service, T, ()>;
pub(crate) type EventService = event::PortFactory<ipc::Service>;

pub(crate) fn open_event(bus: &Bus, topic: Topic) -> Result<EventService, BusError> {
    let name = bus.iox_service_name(topic)?;
    let mut builder = bus
        .node()
        .service_builder(&name)
        .event()
        .notifier_created_event(EVENT_PRODUCER_CREATED)
        .notifier_dropped_event(EVENT_PRODUCER_DROPPED)
        .notifier_dead_event(EVENT_PRODUCER_DEAD);
    builder = match topic {
        Topic::Heartbeat(_) => builder.deadline(bus.options().heartbeat_deadline),
        _ => builder.disable_deadline(),
    };
    builder
        .open_or_create()
        .map_err(BusError::service(ServiceOp::Open, &format!("{} (event)", bus.service_name(topic))))
}

/// Opens (or creates) the publish-subscribe service of `topic` from a typed builder, with the
/// topic's QoS (one macro: tensor and fixed services have builders of different types).
macro_rules! open_pubsub {
    ($bus:expr, $topic:expr, $builder:expr) => {{
        let q = $topic.qos();
        $builder
            .max_subscribers(q.max_subscribers)
            .max_publishers(q.max_publishers)
            .subscriber_max_buffer_size(q.buffer)
            .subscriber_max_borrowed_samples(q.borrowed)
            .history_size(q.history)
            .enable_safe_overflow(q.safe_overflow)
            .open_or_create()
            .map_err(BusError::service(ServiceOp::Open, &$bus.service_name($topic)))
    }};
}

pub(crate) fn open_tensor_service(bus: &Bus, topic: Topic) -> Result<TensorService, BusError> {
    let name = bus.iox_service_name(topic)?;
    open_pubsub!(
        bus,
        topic,
        bus.node().service_builder(&name).publish_subscribe::<[u8]>().user_header::<TensorHeader>()
    )
}

pub(crate) fn open_fixed_service<T: Debug + ZeroCopySend + 'static>(
    bus: &Bus,
    topic: Topic,
) -> Result<FixedService<T>, BusError> {
    let name = bus.iox_service_name(topic)?;
    open_pubsub!(bus, topic, bus.node().service_builder(&name).publish_subscribe::<T>())
}

/// What every subscriber of a topic holds, whatever its payload: the iceoryx2 subscriber
/// and the topic's event listener, the service name that its errors and logs name, the
/// per-producer frame order and the count of rejected messages. A subscriber kind adds only
/// how it reads and validates one sample.
#[derive(Debug)]
pub(crate) struct SubscriberPort<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend + 'static>
{
    pub(crate) service_name: String,
    tracker: RefCell<FrameTracker>,
    rejected: Cell<u64>,
    key: Option<crate::RunKey>,
    // Field order = drop order: ports before their services.
    pub(crate) subscriber: Subscriber<ipc::Service, P, H>,
    listener: Listener<ipc::Service>,
    _service: publish_subscribe::PortFactory<ipc::Service, P, H>,
    _event: EventService,
}

impl<P: IceoryxSend + Debug + ?Sized + 'static, H: Debug + ZeroCopySend + 'static> SubscriberPort<P, H> {
    /// Creates the subscriber (with the topic's buffer size) of the opened `service` and the
    /// listener of the topic's event service.
    pub(crate) fn open(
        bus: &Bus,
        topic: Topic,
        service: publish_subscribe::PortFactory<ipc::Service, P, H>,
    ) -> Result<Self, BusError> {
        let service_name = bus.service_name(topic);
        let event = open_event(bus, topic)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(topic.qos().buffer)
            .create()
            .map_err(BusError::port("subscriber", &service_name))?;
        let listener =
            event.listener_builder().create().map_err(BusError::port("listener", &service_name))?;
        Ok(SubscriberPort {
            service_name,
            tracker: RefCell::new(FrameTracker::default()),
            rejected: Cell::new(0),
            key: bus.topic_key(topic),
            subscriber,
            listener,
            _service: service,
            _event: event,
        })
    }

    pub(crate) fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    pub(crate) fn drain_events(&self) -> Result<EventSummary, BusError> {
        drain(&self.service_name, &self.listener)
    }

    /// The error of a failed `receive` on this port.
    pub(crate) fn receive_failed<E: std::error::Error + Send + Sync + 'static>(&self, e: E) -> BusError {
        BusError::service(ServiceOp::Receive, &self.service_name)(e)
    }

    /// The run key messages must verify under (`None`: an unkeyed bus).
    pub(crate) fn key(&self) -> Option<&crate::RunKey> {
        self.key.as_ref()
    }

    /// Whether `frame_id` from `producer` keeps that producer's frame order.
    pub(crate) fn check_order(&self, producer: u64, frame_id: u64) -> Result<(), crate::RejectedMessage> {
        self.tracker.borrow().check(producer, frame_id)
    }

    /// Records an accepted message of `producer` for `frame_id`.
    pub(crate) fn accept(&self, producer: u64, frame_id: u64) {
        self.tracker.borrow_mut().accept(producer, frame_id);
    }

    /// Counts and logs a rejected message (`kind`: "tensor" or "fixed"); returns the error the
    /// caller hands out.
    pub(crate) fn reject(
        &self,
        kind: &'static str,
        reason: crate::RejectedMessage,
        producer: u64,
        frame_id: Option<u64>,
    ) -> crate::RecvError {
        self.rejected.set(self.rejected.get() + 1);
        tracing::warn!(service = %self.service_name, producer, frame_id, %reason, "rejected {kind} message");
        crate::RecvError::Rejected(reason)
    }

    /// Messages rejected so far.
    pub(crate) fn rejected(&self) -> u64 {
        self.rejected.get()
    }

    /// Waits on the listener until `try_receive` gives a message or `timeout` passes.
    pub(crate) fn receive_until<R>(
        &self,
        timeout: Duration,
        try_receive: impl FnMut() -> Result<Option<R>, crate::RecvError>,
    ) -> Result<Option<R>, crate::RecvError> {
        receive_until(&self.service_name, &self.listener, timeout, try_receive)
    }
}

/// The public methods every subscriber kind takes from its [`SubscriberPort`] (a field
/// `port`) and its `try_receive`, written once so their names and meaning cannot drift.
/// `$item` is what one receive hands out.
macro_rules! subscriber_port_methods {
    ($item:ty) => {
        /// The full service name.
        pub fn service_name(&self) -> &str {
            &self.port.service_name
        }

        /// Messages rejected so far (each is logged as it is rejected).
        pub fn rejected(&self) -> u64 {
            self.port.rejected()
        }

        /// The topic's event listener, to attach to a caller's iceoryx2 `WaitSet`
        /// (`waitset.attach_notification(sub.listener())`). After a wake-up call
        /// `drain_events`, then `try_receive` until it returns `None`.
        pub fn listener(&self) -> &iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service> {
            self.port.listener()
        }

        /// Consumes pending notifications without blocking (producer lifecycle events are
        /// logged).
        pub fn drain_events(&self) -> Result<$crate::EventSummary, $crate::BusError> {
            self.port.drain_events()
        }

        /// Waits (on the topic's event listener: the thread sleeps in the kernel) until a
        /// message arrives or `timeout` passes. `Ok(None)` on timeout; rejections as in
        /// `try_receive`.
        pub fn receive_timeout(
            &self,
            timeout: std::time::Duration,
        ) -> Result<Option<$item>, $crate::RecvError> {
            self.port.receive_until(timeout, || self.try_receive())
        }

        /// The next valid queued message: rejected ones (logged, counted in `rejected`) are
        /// skipped; a transport error is logged and returns `None`.
        pub fn next_valid(&self) -> Option<$item> {
            $crate::ports::next_valid(|| self.try_receive())
        }
    };
}
pub(crate) use subscriber_port_methods;

pub(crate) fn notifier(service: &str, ev: &EventService) -> Result<Notifier<ipc::Service>, BusError> {
    ev.notifier_builder().default_event_id(EVENT_SAMPLE).create().map_err(BusError::port("notifier", service))
}

/// Sends the "data ready" event; a missed deadline is logged, not an error (the sample and
/// the notification were delivered).
pub(crate) fn notify(service: &str, notifier: &Notifier<ipc::Service>) -> Result<(), BusError> {
    use iceoryx2::port::notifier::NotifierNotifyError;
    match notifier.notify() {
        Ok(_) => Ok(()),
        Err(NotifierNotifyError::MissedDeadline) => {
            tracing::warn!(service, "notification sent after the service deadline had passed");
            Ok(())
        }
        Err(e) => Err(BusError::service(ServiceOp::Send, service)(e)),
    }
}

/// Drains pending notifications without blocking.
pub(crate) fn drain(service: &str, listener: &Listener<ipc::Service>) -> Result<EventSummary, BusError> {
    let mut summary = EventSummary::default();
    listener
        .try_wait(|a| summary.count(a.id, a.count))
        .map_err(BusError::service(ServiceOp::Receive, service))?;
    log_lifecycle(service, &summary);
    Ok(summary)
}

/// The event-driven receive loop of every subscriber: try, and while nothing is there,
/// sleep on the topic's listener until `timeout` has passed in all. A timeout too large
/// to represent (e.g. `Duration::MAX`) waits without end.
fn receive_until<R>(
    service: &str,
    listener: &Listener<ipc::Service>,
    timeout: core::time::Duration,
    mut try_receive: impl FnMut() -> Result<Option<R>, crate::RecvError>,
) -> Result<Option<R>, crate::RecvError> {
    let deadline = std::time::Instant::now().checked_add(timeout);
    loop {
        if let Some(r) = try_receive()? {
            return Ok(Some(r));
        }
        let remaining = match deadline {
            Some(d) => d.saturating_duration_since(std::time::Instant::now()),
            None => LONG_WAIT,
        };
        if remaining.is_zero() {
            return Ok(None);
        }
        wait(service, listener, remaining)?;
    }
}

/// Blocks until a notification arrives or `timeout` passes; drains what arrived.
pub(crate) fn wait(
    service: &str,
    listener: &Listener<ipc::Service>,
    timeout: core::time::Duration,
) -> Result<EventSummary, BusError> {
    let mut summary = EventSummary::default();
    listener
        .timed_wait(|a| summary.count(a.id, a.count), timeout)
        .map_err(BusError::service(ServiceOp::Receive, service))?;
    log_lifecycle(service, &summary);
    Ok(summary)
}

fn log_lifecycle(service: &str, s: &EventSummary) {
    if s.producers_dead > 0 {
        tracing::warn!(service, dead = s.producers_dead, "a producer of this topic died");
    }
    if s.producers_created > 0 || s.producers_dropped > 0 {
        tracing::debug!(
            service,
            created = s.producers_created,
            dropped = s.producers_dropped,
            "producer lifecycle"
        );
    }
}

/// Folds a 128-bit iceoryx2 port id into the 64-bit producer id of the headers.
pub(crate) fn fold_id(v: u128) -> u64 {
    (v as u64) ^ ((v >> 64) as u64)
}

/// Tracks the last accepted frame id per producer (bounded: the oldest producer is forgotten
/// beyond 32, which only matters after 32 restarts of one stage in one run).
#[derive(Debug, Default)]
pub(crate) struct FrameTracker {
    last: Vec<(u64, u64)>,
}

impl FrameTracker {
    const CAP: usize = 32;

    /// Accepts `frame_id` if it is greater than the last accepted one of `producer`.
    pub(crate) fn check(&self, producer: u64, frame_id: u64) -> Result<(), crate::RejectedMessage> {
        match self.last.iter().find(|(p, _)| *p == producer) {
            Some(&(_, last)) if frame_id <= last => {
                Err(crate::RejectedMessage::NonMonotonicFrame { producer, frame_id, last })
            }
            _ => Ok(()),
        }
    }

    /// Records an accepted frame.
    pub(crate) fn accept(&mut self, producer: u64, frame_id: u64) {
        if let Some(e) = self.last.iter_mut().find(|(p, _)| *p == producer) {
            e.1 = frame_id;
            return;
        }
        if self.last.len() == Self::CAP {
            self.last.remove(0);
        }
        self.last.push((producer, frame_id));
    }
}

/// Sleeps (one iceoryx2 `WaitSet`; the thread blocks in the kernel) until any of `listeners`
/// is notified or `timeout` passes. The caller then drains and receives from each port. A
/// process that waits on several inputs (a decoder: frames, features, routes, control; the
/// supervisor: every answer, report and heartbeat) uses this instead of polling.
pub fn wait_any(listeners: &[&Listener<ipc::Service>], timeout: Duration) -> Result<(), BusError> {
    if timeout.is_zero() {
        return Ok(());
    }
    let timeout = timeout.min(LONG_WAIT);
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| BusError::WaitSet { what: "create", source: BusError::boxed(e) })?;
    let _tick = waitset
        .attach_interval(timeout)
        .map_err(|e| BusError::WaitSet { what: "attach timeout interval", source: BusError::boxed(e) })?;
    let mut guards = Vec::with_capacity(listeners.len());
    for l in listeners {
        guards.push(
            waitset
                .attach_notification(*l)
                .map_err(|e| BusError::WaitSet { what: "attach listener", source: BusError::boxed(e) })?,
        );
    }
    // A signal (SIGTERM) ends the wait early (`Interrupt` / `TerminationRequest` results): the
    // caller checks its stop flag on every return.
    waitset
        .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
        .map(|_| ())
        .map_err(|e| BusError::WaitSet { what: "wait", source: BusError::boxed(e) })
}

/// The next valid message of a port (`recv` is its `try_receive`): rejected messages (logged
/// and counted by the port) are skipped; a transport error is logged and ends the batch.
pub(crate) fn next_valid<T>(mut recv: impl FnMut() -> Result<Option<T>, crate::RecvError>) -> Option<T> {
    loop {
        match recv() {
            Ok(m) => return m,
            Err(crate::RecvError::Rejected(_)) => {}
            Err(crate::RecvError::Bus(e)) => {
                tracing::warn!(error = %e, "receive failed");
                return None;
            }
        }
    }
}
