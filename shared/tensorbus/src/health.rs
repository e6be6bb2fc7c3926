//! Heartbeats and liveness (pipeline.md's health_monitoring prior art): every stage has a
//! heartbeat topic whose event service carries the heartbeat deadline and a dead-notifier
//! event; the supervisor's [`HealthMonitor`] waits on all of them, reports beats, missed
//! deadlines and deaths, and runs dead-node cleanup after every death it sees.

use std::cell::Cell;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;

use crate::bus::{Bus, CleanupReport};
use crate::error::{BusError, RecvError, ServiceOp};
use crate::message::{Heartbeat, MessagePublisher, MessageSubscriber, StageState};
use crate::ports;
use crate::topic::{StageId, Topic};

/// Sends a stage's heartbeats: a [`MessagePublisher`] of [`Heartbeat`]s on the stage's
/// heartbeat topic, numbering them.
#[derive(Debug)]
pub struct Heartbeater {
    stage: StageId,
    sequence: Cell<u64>,
    publisher: MessagePublisher<Heartbeat>,
}

impl Heartbeater {
    /// Opens (or creates) the heartbeat topic of the bus's stage.
    pub fn new(bus: &Bus) -> Result<Heartbeater, BusError> {
        let stage = bus.stage();
        let publisher = MessagePublisher::new(bus, Topic::Heartbeat(stage))?;
        Ok(Heartbeater { stage, sequence: Cell::new(0), publisher })
    }

    /// The heartbeat deadline of the service (the longest allowed gap between beats).
    pub fn deadline(&self) -> Option<Duration> {
        self.publisher.deadline()
    }

    /// Sends one heartbeat. A beat after the deadline has passed is delivered (and logged);
    /// the monitor has then already reported the stage as missing.
    pub fn beat(&self, state: StageState, frame_id: Option<u64>) -> Result<(), BusError> {
        let seq = self.sequence.get();
        self.publisher.send(Heartbeat::new(self.stage, state, frame_id, seq))?;
        self.sequence.set(seq + 1);
        Ok(())
    }
}

/// What the monitor saw.
#[derive(Debug, Clone, PartialEq)]
pub enum HealthEvent {
    /// A valid heartbeat.
    Beat(Heartbeat),
    /// No heartbeat from `stage` within the deadline (reported once per silence; a later
    /// beat re-arms it).
    MissedDeadline {
        /// The silent stage.
        stage: StageId,
        /// Time since its last beat (or since watching started / was reset).
        silent_for: Duration,
    },
    /// iceoryx2 reported that a heartbeat notifier of `stage` belonged to a dead node (emitted
    /// after that node's resources were cleaned up).
    NotifierDead {
        /// The stage.
        stage: StageId,
    },
    /// A heartbeat notifier of `stage` was created (a stage started).
    Connected {
        /// The stage.
        stage: StageId,
    },
    /// A heartbeat notifier of `stage` was dropped (orderly exit).
    Disconnected {
        /// The stage.
        stage: StageId,
    },
    /// Dead-node cleanup ran after a missed deadline or a death.
    Cleaned(CleanupReport),
}

/// One watched stage: a [`MessageSubscriber`] of its heartbeats and its deadline clock.
#[derive(Debug)]
struct Watch {
    stage: StageId,
    deadline: Duration,
    last_seen: Instant,
    missed: bool,
    last: Option<Heartbeat>,
    beats: MessageSubscriber<Heartbeat>,
}

/// The supervisor's view of its stages' liveness.
#[derive(Debug)]
pub struct HealthMonitor {
    config: iceoryx2::config::Config,
    watches: Vec<Watch>,
}

impl HealthMonitor {
    /// Opens (or creates, with the bus's heartbeat deadline) the heartbeat topics of
    /// `stages`. The deadline clock of every stage starts now.
    pub fn new(bus: &Bus, stages: &[StageId]) -> Result<HealthMonitor, BusError> {
        let mut watches = Vec::with_capacity(stages.len());
        for &stage in stages {
            let beats = MessageSubscriber::new(bus, Topic::Heartbeat(stage))?;
            let deadline = beats.listener().deadline().unwrap_or(bus.options().heartbeat_deadline);
            watches.push(Watch {
                stage,
                deadline,
                last_seen: Instant::now(),
                missed: false,
                last: None,
                beats,
            });
        }
        Ok(HealthMonitor { config: bus.iceoryx2_config().clone(), watches })
    }

    /// Restarts `stage`'s deadline window (call when (re)starting it).
    pub fn reset(&mut self, stage: StageId) {
        for w in self.watches.iter_mut().filter(|w| w.stage == stage) {
            w.last_seen = Instant::now();
            w.missed = false;
        }
    }

    /// The last valid heartbeat of `stage`.
    pub fn last_beat(&self, stage: StageId) -> Option<Heartbeat> {
        self.watches.iter().find(|w| w.stage == stage).and_then(|w| w.last)
    }

    /// The heartbeat listeners, to attach to the caller's own `WaitSet`; combine with
    /// [`Self::time_to_next_deadline`] as its timeout and call [`Self::poll`] on wake-up.
    pub fn listeners(&self) -> impl Iterator<Item = (StageId, &Listener<ipc::Service>)> {
        self.watches.iter().map(|w| (w.stage, w.beats.listener()))
    }

    /// Time until the earliest not-yet-reported deadline expires (`None`: every watched
    /// stage is already reported missing).
    pub fn time_to_next_deadline(&self) -> Option<Duration> {
        let now = Instant::now();
        self.watches
            .iter()
            .filter(|w| !w.missed)
            .map(|w| (w.last_seen + w.deadline).saturating_duration_since(now))
            .min()
    }

    /// Collects what happened without blocking: heartbeats, lifecycle events, missed
    /// deadlines. After a missed deadline or a death it runs dead-node cleanup and reports it.
    pub fn poll(&mut self) -> Result<Vec<HealthEvent>, BusError> {
        let mut events = Vec::new();
        let now = Instant::now();
        for w in &mut self.watches {
            let mut dead = 0u64;
            let mut created = 0u64;
            let mut dropped = 0u64;
            w.beats
                .listener()
                .try_wait(|a| match a.id {
                    id if id == ports::EVENT_PRODUCER_DEAD => dead += 1,
                    id if id == ports::EVENT_PRODUCER_CREATED => created += 1,
                    id if id == ports::EVENT_PRODUCER_DROPPED => dropped += 1,
                    _ => {}
                })
                .map_err(BusError::service(ServiceOp::Receive, w.beats.service_name()))?;
            if created > 0 {
                events.push(HealthEvent::Connected { stage: w.stage });
            }
            loop {
                let hb = match w.beats.try_receive() {
                    Ok(Some(hb)) => hb,
                    Ok(None) => break,
                    // Logged and counted by the port.
                    Err(RecvError::Rejected(_)) => continue,
                    Err(RecvError::Bus(e)) => return Err(e),
                };
                if hb.stage == w.stage.code() {
                    w.last_seen = now;
                    w.missed = false;
                    w.last = Some(hb);
                    events.push(HealthEvent::Beat(hb));
                } else {
                    tracing::warn!(service = %w.beats.service_name(), stage = hb.stage, "heartbeat of another stage on this topic")
                }
            }
            if dropped > 0 {
                events.push(HealthEvent::Disconnected { stage: w.stage });
            }
            if dead > 0 {
                tracing::warn!(stage = %w.stage, "heartbeat notifier found dead");
                events.push(HealthEvent::NotifierDead { stage: w.stage });
            }
            let silent_for = now.saturating_duration_since(w.last_seen);
            if !w.missed && silent_for > w.deadline {
                w.missed = true;
                tracing::warn!(stage = %w.stage, ?silent_for, deadline = ?w.deadline, "heartbeat deadline missed");
                events.push(HealthEvent::MissedDeadline { stage: w.stage, silent_for });
            }
        }
        let deaths = events
            .iter()
            .any(|e| matches!(e, HealthEvent::MissedDeadline { .. } | HealthEvent::NotifierDead { .. }));
        if deaths {
            let report = self.cleanup_dead_nodes()?;
            if report.cleaned > 0 || report.failed > 0 {
                events.push(HealthEvent::Cleaned(report));
            }
        }
        Ok(events)
    }

    /// Blocks (iceoryx2 `WaitSet` on every heartbeat listener; the thread sleeps in the
    /// kernel) until a heartbeat or lifecycle event arrives, the next deadline expires, or
    /// `timeout` passes; then [`Self::poll`]s. May return an empty list on timeout.
    pub fn wait(&mut self, timeout: Duration) -> Result<Vec<HealthEvent>, BusError> {
        if timeout.is_zero() {
            return self.poll();
        }
        let mut timeout = timeout.min(ports::LONG_WAIT);
        if let Some(next) = self.time_to_next_deadline() {
            // +1 ms so the deadline has strictly passed when we look.
            timeout = timeout.min(next + Duration::from_millis(1));
        }
        {
            let waitset = WaitSetBuilder::new()
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .map_err(|e| BusError::WaitSet { what: "create", source: BusError::boxed(e) })?;
            // Bounds the wait even when no stage is watched.
            let _tick = waitset.attach_interval(timeout).map_err(|e| BusError::WaitSet {
                what: "attach timeout interval",
                source: BusError::boxed(e),
            })?;
            let mut guards = Vec::with_capacity(self.watches.len());
            for w in &self.watches {
                guards.push(waitset.attach_notification(w.beats.listener()).map_err(|e| {
                    BusError::WaitSet { what: "attach heartbeat listener", source: BusError::boxed(e) }
                })?);
            }
            waitset
                .wait_and_process_once_with_timeout(|_| CallbackProgression::Stop, timeout)
                .map_err(|e| BusError::WaitSet { what: "wait", source: BusError::boxed(e) })?;
        }
        self.poll()
    }

    /// Removes the resources of every dead node of the instance (the example daemon's
    /// `find_and_cleanup_dead_nodes`); iceoryx2 then emits the dead-notifier events.
    pub fn cleanup_dead_nodes(&self) -> Result<CleanupReport, BusError> {
        let mut report = CleanupReport::default();
        Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state {
                let name = view.details().as_ref().map(|d| d.name().as_str().to_owned());
                let pid = view.details().as_ref().map(|d| d.process_id().value());
                match view.try_remove_stale_resources() {
                    Ok(()) => {
                        tracing::info!(node = ?name, ?pid, "cleaned up dead node");
                        report.cleaned += 1;
                    }
                    Err(e) => {
                        tracing::warn!(node = ?name, ?pid, error = ?e, "dead node cleanup failed");
                        report.failed += 1;
                    }
                }
            }
            CallbackProgression::Continue
        })
        .map_err(|e| BusError::Cleanup { what: format!("listing nodes failed: {e:?}") })?;
        Ok(report)
    }
}
