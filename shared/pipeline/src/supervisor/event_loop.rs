//! The supervisor's event loop: wait on every input's events, read what arrived into the
//! ledger, restart what died, dispatch while there is room, decide what is due, emit.

use std::time::{Duration, Instant};

use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    monotonic_ns, wait_any, ControlKind, ControlMessage, FrameTask, HealthEvent, ReportStatus, StageId, Topic,
};

use crate::camera::CameraFeed;
use crate::config::StageLaunch;
use crate::decision::Decision;
use crate::ledger::{Answer, FrameLedger};
use crate::scene::FrameInput;
use crate::signal;
use crate::supervisor::ports::{answer_topic, Ports};
use crate::supervisor::procs::Health;
use crate::supervisor::summary::Served;
use crate::supervisor::{ms, Feed, Ready, Supervisor, REAP_TICK};
use crate::PipelineError;

impl Supervisor<'_, '_> {
    /// How long the loop may sleep: until the next frame deadline, heartbeat deadline or
    /// reaping tick, whichever is first.
    pub(super) fn next_wake(&self, ledger: &FrameLedger, ports: &Ports) -> Duration {
        let mut t = REAP_TICK;
        if let Some(d) = ledger.next_deadline() {
            t = t.min(Duration::from_nanos(d.saturating_sub(monotonic_ns())));
        }
        if let Some(h) = ports.health.time_to_next_deadline() {
            t = t.min(h + Duration::from_millis(1));
        }
        t.max(Duration::from_micros(200))
    }

    /// Starts the stages, then serves `input` until it is done (a replay) or a stop is asked
    /// (camera frames, which are then all answered): every turn waits, reads every message
    /// into the ledger, supervises the processes, dispatches while there is room, decides
    /// what is due and emits the decisions in input order.
    pub(super) fn event_loop(
        &mut self,
        ports: &mut Ports,
        mut input: Feed<'_>,
        on_decision: &mut dyn FnMut(&Decision, usize),
        on_ready: &mut dyn FnMut(&Ready),
    ) -> Result<Served, PipelineError> {
        self.start_all(ports)?;
        if let Feed::Camera(live) = &input {
            let conn = self.out.join("serve.json");
            let info = dualpath_tensorbus::live::connection_info(
                &self.instance,
                &self.config.supervisor.bus_options(),
                self.config.serve.max_frame_bytes,
            )?;
            let text = serde_json::to_string_pretty(&info).expect("connection info serializes");
            std::fs::write(&conn, text).map_err(PipelineError::os("cannot write", &conn))?;
            let (frames, decisions) = live.service_names();
            on_ready(&Ready {
                instance: self.instance.to_string(),
                frames: frames.to_string(),
                decisions: decisions.to_string(),
                connection_file: conn,
            });
        }
        self.notify.send(&format!(
            "READY=1\nSTATUS=serving instance {}\nMAINPID={}",
            self.instance,
            std::process::id()
        ));
        let g = &self.config.gates;
        let mut ledger = FrameLedger::from_config(g);
        let started = Instant::now();
        let summary_every = Duration::from_secs(self.config.serve.summary_every_s);
        let mut last_summary = Instant::now();
        loop {
            if signal::stop_requested() {
                tracing::warn!(signal = signal::stop_signal(), "stop requested; ending the run");
                break;
            }
            // A frame decided last turn may have made room for a waiting one: dispatch it now.
            // Waiting first idled the pipeline until the next message or reaping tick, up to
            // 25 ms a frame (a replay ran at 0.57 times the monolithic throughput).
            let room =
                ledger.open_frames() < g.frames_in_flight && self.table.settled() && input.has_waiting();
            if !room {
                let mut listeners = ports.listeners();
                if let Feed::Camera(live) = &input {
                    listeners.push(live.listener());
                }
                wait_any(&listeners, self.next_wake(&ledger, ports))?;
            }
            // Deadlines are judged at a time taken before the messages are read: whatever
            // arrived up to then (even while this process was stopped or descheduled) is in
            // the ledger before any frame is decided on its deadline.
            let now = monotonic_ns();
            ports.announce_session();
            self.drain(&mut ledger, ports);
            self.supervise(&mut ledger, ports)?;
            if let Some(stage) = self.given_up_on {
                tracing::error!(stage = %stage, "a stage is past its restart bound; the serving run ends");
                break;
            }
            if let Feed::Camera(live) = &mut input {
                // A capture stamp is checked against the time it is read: a frame captured
                // after `now` is not from the future.
                live.receive(&mut ledger, monotonic_ns())?;
            }
            // Dispatch while there is room and no stage is (re)starting.
            while ledger.open_frames() < g.frames_in_flight && self.table.settled() {
                let dispatched = match &mut input {
                    Feed::Replay(queue) => queue.pop_front().map(|frame| {
                        ledger.admit(frame.frame_id, &frame.id, monotonic_ns());
                        (frame.frame_id, frame.input.clone())
                    }),
                    Feed::Camera(live) => live.next(&mut ledger).map(|a| (a.frame_id, Ok(a.input))),
                };
                let Some((frame_id, frame_input)) = dispatched else { break };
                Self::dispatch(frame_id, &frame_input, &mut ledger, ports)?;
            }
            if let Feed::Camera(live) = &mut input {
                live.enforce(&mut ledger, monotonic_ns());
            }
            // At `now`, not the time of this call: a stop or a deschedule after the drain would
            // otherwise expire frames whose in-time answers arrived meanwhile, unread (the
            // stopped-supervisor test caught this now and then). A frame due after `now` is
            // decided on the next turn, which `next_wake` makes immediate. The decisions are
            // stamped with the time they are made.
            Self::decide(&mut ledger, ports, now);
            self.recorder.emit(&mut ledger, &mut |d| input.publish(d), on_decision)?;
            self.notify.watchdog();
            if input.received().is_some() && last_summary.elapsed() >= summary_every {
                last_summary = Instant::now();
                self.write_summary(&self.summary(&Served::now(started, &ledger, &input), ports.rejected()));
            }
            if let Feed::Replay(queue) = &input {
                if queue.is_empty() && ledger.pending() == 0 {
                    break;
                }
            }
        }
        if let Feed::Camera(live) = &mut input {
            self.finish_camera(live, &mut ledger, ports, on_decision)?;
        }
        let served = Served::now(started, &ledger, &input);
        if served.received.is_some() {
            self.write_summary(&self.summary(&served, ports.rejected()));
        }
        Ok(served)
    }

    /// A serving run was told to stop: frames in flight get until their deadline (at most
    /// `stop_grace_ms`) to be decided as usual; what is left, and every frame still waiting or
    /// sent since, is decided now (`deadline` with the fallback chain, or `dropped_stale`),
    /// so every frame a client sent is answered before the services go away.
    fn finish_camera(
        &mut self,
        live: &mut CameraFeed,
        ledger: &mut FrameLedger,
        ports: &mut Ports,
        on_decision: &mut dyn FnMut(&Decision, usize),
    ) -> Result<(), PipelineError> {
        let grace = Instant::now() + Duration::from_millis(self.config.supervisor.stop_grace_ms);
        while ledger.open_frames() > 0 && Instant::now() < grace {
            wait_any(&ports.listeners(), self.next_wake(ledger, ports))?;
            let now = monotonic_ns();
            ports.announce_session();
            self.drain(ledger, ports);
            self.supervise(ledger, ports)?;
            Self::decide(ledger, ports, now);
            self.recorder.emit(ledger, &mut |d| live.publish(d), on_decision)?;
        }
        let now = monotonic_ns();
        live.receive(ledger, now)?;
        live.drop_all(ledger, "the server is stopping");
        ledger.expire_all();
        Self::decide(ledger, ports, now);
        self.recorder.emit(ledger, &mut |d| live.publish(d), on_decision)?;
        Ok(())
    }

    /// Sends a frame's task (a bad input is decided at once and holds no slot).
    fn dispatch(
        frame_id: u64,
        input: &Result<FrameInput, String>,
        ledger: &mut FrameLedger,
        ports: &Ports,
    ) -> Result<(), PipelineError> {
        let now = monotonic_ns();
        match input {
            Err(reason) => {
                ledger.bad_input(frame_id, reason);
                Self::decide(ledger, ports, now);
            }
            Ok(input) => {
                let deadline = ledger.deadline_of(frame_id).unwrap_or(u64::MAX);
                match FrameTask::new(frame_id, now, deadline, &input.to_task_line()) {
                    Some(task) => {
                        ports.frames.send(task)?;
                    }
                    None => ledger.bad_input(frame_id, "frame line longer than the transport's 2048 bytes"),
                }
            }
        }
        Ok(())
    }

    /// Reads every queued message into the ledger. Deadlines are applied after (`decide`): a
    /// message counts by when it was sent, so what was sent in time is used however late it
    /// is read, and what was sent after its frame's deadline is late.
    fn drain(&mut self, ledger: &mut FrameLedger, ports: &mut Ports) {
        let _ = ports.p_complex.drain_events();
        while let Some(m) = ports.p_complex.next_valid() {
            if ledger.sent_late(m.frame_id, m.end_ns) {
                continue;
            }
            self.recorder.profiler.record_hop(
                &Topic::PComplex.hop_to(StageId::Supervisor),
                monotonic_ns().saturating_sub(m.end_ns),
            );
            ledger.span(m.frame_id, StageId::Arbiter, m.start_ns, m.end_ns);
            if let Some(route) = ledger.p_complex(m.frame_id, m.p_complex as f64) {
                if let Err(e) = ports.routes.send(ControlMessage::route_to(route, m.frame_id)) {
                    tracing::warn!(error = %e, "route send failed");
                }
            }
        }
        for (sub, path) in [(&ports.fast, DecodePath::Fast), (&ports.slow, DecodePath::Slow)] {
            let _ = sub.drain_events();
            while let Some(a) = sub.next_valid() {
                if ledger.sent_late(a.frame_id, a.end_ns) {
                    continue;
                }
                let hop = answer_topic(a.route().unwrap_or(path)).hop_to(StageId::Supervisor);
                self.recorder.profiler.record_hop(&hop, monotonic_ns().saturating_sub(a.end_ns));
                // The answer carries the decoder's span: `stages_ms` has it even when the
                // decoder's report is read after the decision is written.
                ledger.span(a.frame_id, StageId::decoder(path), a.start_ns, a.end_ns);
                let text = match a.status() {
                    Some(ReportStatus::Ok) => Ok(a.text.as_str().unwrap_or_default().to_string()),
                    Some(ReportStatus::Failed) => Err(a.text.as_str().unwrap_or_default().to_string()),
                    _ => continue,
                };
                ledger.answer(a.frame_id, path, Answer { text });
            }
        }
        for sub in &ports.reports {
            let _ = sub.drain_events();
            while let Some(r) = sub.next_valid() {
                let Some(stage) = r.stage() else { continue };
                self.recorder.span(ledger, stage, r.frame_id, "", r.start_ns..r.end_ns, r.pid);
                if let Some(hop) = stage.input_hop().filter(|_| r.input_hop_ns > 0) {
                    self.recorder.profiler.record_hop(&hop, r.input_hop_ns);
                }
                let c = self.copied.entry(stage).or_default();
                c.bytes += r.bytes_copied;
                c.frames += 1;
                let text = r.text.as_str().unwrap_or_default();
                match r.status() {
                    Some(ReportStatus::BadInput) => ledger.bad_input(r.frame_id, text),
                    Some(ReportStatus::Overrun) => ledger.dropped_stale(r.frame_id, text),
                    Some(ReportStatus::Failed) if matches!(stage, StageId::Encoder | StageId::Arbiter) => {
                        ledger.stage_failed(r.frame_id, stage, text)
                    }
                    _ => {}
                }
            }
        }
        let events = ports.health.poll().unwrap_or_else(|e| {
            tracing::warn!(error = %e, "health poll failed");
            Vec::new()
        });
        for ev in events {
            match ev {
                HealthEvent::Beat(hb) => self.on_beat(hb.stage(), hb.state()),
                HealthEvent::MissedDeadline { stage, silent_for } => {
                    if self.table.row(stage).health == Health::Up
                        && (self.launch == StageLaunch::External
                            || self.children.contains_key(&self.process(stage)))
                    {
                        tracing::error!(stage = %stage, silent_ms = ms(silent_for), "stage hung (missed heartbeats); killing it");
                        self.kill(stage);
                        self.on_process_death(stage, "hung (missed heartbeats), killed", ledger, ports);
                    }
                }
                other => tracing::debug!(event = ?other, "health event"),
            }
        }
    }

    /// Applies the gates to every open frame and cancels the remaining work of those decided
    /// (nobody should spend more time on them; a late answer is dropped anyway).
    fn decide(ledger: &mut FrameLedger, ports: &Ports, due_ns: u64) {
        for fid in ledger.poll_due(due_ns, monotonic_ns()) {
            let _ = ports.control.send(ControlMessage::new(ControlKind::CancelFrame, None, fid, 0));
        }
    }
}
