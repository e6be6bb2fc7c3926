//! Which supervisor run a stage that shares a key file serves (`dualpath_tensorbus::session`).
//!
//! Such a stage is started by a service manager and outlives supervisor runs. It loads its
//! model once, then waits for a supervisor's [`SessionAnnouncement`] before it joins the bus
//! under that run's key ([`first_session`]); while it serves, a newer announcement (the
//! supervisor restarted) ends the stage loop, and the stage joins again under the new
//! session with the same model ([`SessionWatch`]). A stage the supervisor started holds that
//! run's own key and watches nothing.

use std::time::{Duration, Instant};

use dualpath_tensorbus::session::this_boot;
use dualpath_tensorbus::{
    wait_any, Bus, BusOptions, InstanceId, Listener, MessageSubscriber, RunKey, RunSession,
    SessionAnnouncement, StageId, Topic,
};

use crate::config::PipelineConfig;
use crate::notify::RoleNotifier;
use crate::process::bootstrap::StageArgs;
use crate::signal;
use crate::PipelineError;

/// The announcements of supervisor runs, and the session this stage serves.
pub(crate) struct SessionWatch {
    announcements: MessageSubscriber<SessionAnnouncement>,
    boot: [u8; 16],
    current: Option<RunSession>,
}

impl SessionWatch {
    /// Watches the announcements on `bus`, serving `current`.
    pub(crate) fn open(bus: &Bus, current: Option<RunSession>) -> Result<SessionWatch, PipelineError> {
        Ok(SessionWatch {
            announcements: MessageSubscriber::new(bus, Topic::Session)?,
            boot: this_boot()?,
            current,
        })
    }

    /// A session newer than the current one, if one was announced since the last call
    /// (older or repeated announcements are read and ignored; forged ones are rejected by
    /// their MAC).
    pub(crate) fn newer(&mut self) -> Option<RunSession> {
        let _ = self.announcements.drain_events();
        let mut newest = None;
        while let Some(a) = self.announcements.next_valid() {
            let s = a.session();
            if s.supersedes(newest.as_ref().or(self.current.as_ref()), &self.boot) {
                tracing::info!(supervisor_pid = a.pid, "a new supervisor run was announced");
                newest = Some(s);
            }
        }
        if newest.is_some() {
            self.current = newest;
        }
        newest
    }

    /// The listener woken by each announcement.
    pub(crate) fn listener(&self) -> &Listener {
        self.announcements.listener()
    }
}

/// Waits for the first supervisor run to be announced; `None` when the stage was told to stop
/// first. Meanwhile the stage is ready to its service manager (its model is loaded) and
/// feeds its watchdog, so a supervisor that starts late costs the stage nothing.
pub(crate) fn first_session(
    stage: StageId,
    config: &PipelineConfig,
    args: &StageArgs,
    key: &RunKey,
    notify: &RoleNotifier,
) -> Result<Option<RunSession>, PipelineError> {
    let instance = InstanceId::new(&args.run.instance)?;
    let bus = Bus::open(
        &instance,
        stage,
        BusOptions { key: Some(key.clone()), ..config.supervisor.bus_options() },
    )?;
    let mut watch = SessionWatch::open(&bus, None)?;
    let interval = Duration::from_millis(config.supervisor.heartbeat_interval_ms);
    notify.ready();
    let waiting = Instant::now();
    tracing::info!("waiting for a supervisor run to be announced");
    loop {
        notify.beat();
        if let Some(s) = watch.newer() {
            tracing::info!(waited_ms = waiting.elapsed().as_millis() as u64, "joining the supervisor run");
            return Ok(Some(s));
        }
        if signal::stop_requested() {
            return Ok(None);
        }
        if let Err(e) = wait_any(&[watch.listener()], interval) {
            tracing::warn!(error = %e, "wait failed");
            std::thread::sleep(interval);
        }
    }
}
