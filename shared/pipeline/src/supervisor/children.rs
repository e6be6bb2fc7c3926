//! The stage processes of a run: which process serves each stage ([`Process`]), starting,
//! reaping, killing and restarting them, and what a death does to the ledger.

use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use dualpath_tensorbus::{
    monotonic_ns, wait_any, Bus, ControlKind, ControlMessage, HealthEvent, StageId, StageState,
};

use crate::config::{DecoderLayout, StageLaunch};
use crate::ledger::FrameLedger;
use crate::signal;
use crate::supervisor::ports::Ports;
use crate::supervisor::procs::{Beat, Lost};
use crate::supervisor::{ms, Source, Supervisor, REAP_TICK, SHARED_DECODER};
use crate::PipelineError;

/// An OS process of the run: one stage's own, or, under `[decoder] layout = "shared"`, the
/// one that serves both decoder roles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub(super) enum Process {
    /// `dualpath-<stage>`.
    Stage(StageId),
    /// `dualpath-decoder`.
    SharedDecoder,
}

impl Process {
    /// The process that serves `stage` under `layout`.
    pub(super) fn of(stage: StageId, layout: DecoderLayout) -> Process {
        match (stage.decode_path(), layout) {
            (Some(_), DecoderLayout::Shared) => Process::SharedDecoder,
            _ => Process::Stage(stage),
        }
    }

    /// The stages it serves: both decoders for the shared decoder.
    pub(super) fn roles(self) -> Vec<StageId> {
        match self {
            Process::Stage(stage) => vec![stage],
            Process::SharedDecoder => vec![StageId::FastDecoder, StageId::SlowDecoder],
        }
    }

    /// Its name: the stage's, or `decoder`.
    pub(super) fn name(self) -> &'static str {
        match self {
            Process::Stage(stage) => stage.name(),
            Process::SharedDecoder => SHARED_DECODER,
        }
    }

    /// Its binary in `bin_dir`: `dualpath-<name>`.
    pub(super) fn binary(self, bin_dir: &Path) -> PathBuf {
        bin_dir.join(format!("dualpath-{}", self.name()))
    }
}

impl Supervisor<'_, '_> {
    /// The process that serves `stage` in this run.
    pub(super) fn process(&self, stage: StageId) -> Process {
        Process::of(stage, self.layout)
    }

    pub(super) fn log_path(&self, stage: StageId, incarnation: u32) -> Option<PathBuf> {
        let name = self.process(stage).name();
        self.logs.as_ref().map(|d| d.join(format!("{name}.{incarnation}.log")))
    }

    pub(super) fn spawn(&mut self, stage: StageId) -> Result<(), PipelineError> {
        if self.launch == StageLaunch::External {
            // Its unit starts (and restarts) it; what is awaited is its `Ready` beat.
            tracing::info!(stage = %stage, "waiting for the stage (started by its service manager)");
            self.table.started(stage, Instant::now());
            return Ok(());
        }
        let process = self.process(stage);
        if self.children.contains_key(&process) {
            // The shared decoder process started for the other role serves this one too.
            self.table.started(stage, Instant::now());
            return Ok(());
        }
        let roles = process.roles();
        let bin = process.binary(&self.bin_dir);
        let incarnation = self.table.row(stage).incarnation;
        let mut cmd = Command::new(&bin);
        cmd.arg("--config").arg(&self.config_path).arg("--instance").arg(self.instance.as_str());
        for f in self.recorder.faults.iter().filter(|f| roles.contains(&f.stage)) {
            cmd.arg("--fault").arg(f.to_string());
        }
        if self.source == Source::Camera {
            cmd.arg("--live");
        }
        cmd.env(crate::process::SUPERVISOR_PID_ENV, std::process::id().to_string());
        let inherited = std::env::var(crate::config::ComputeConfig::SPIN_ENV).ok();
        cmd.envs(self.config.compute.stage_env(inherited.as_deref()));
        cmd.stdin(Stdio::null()).stdout(Stdio::null());
        // systemd's socket is the supervisor's: its children are watched through heartbeats.
        for var in ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"] {
            cmd.env_remove(var);
        }
        // Own process group: a terminal's Ctrl-C reaches the supervisor alone, which then stops
        // the stages in order.
        std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
        if let Some(path) = self.log_path(stage, incarnation) {
            let file = dualpath_qwen3vl::file::create_output(&path)
                .map_err(PipelineError::os("cannot create", &path))?;
            cmd.stderr(file);
        }
        // The key on a pipe the child inherits (never its argv or environment); the parent's
        // copy of the read end is closed once the child has it.
        let key_pipe = self.key.send_to_child()?;
        cmd.arg("--key-fd").arg(key_pipe.as_raw_fd().to_string());
        let child = cmd.spawn().map_err(PipelineError::os("cannot start", &bin));
        drop(key_pipe);
        let child = child?;
        let pid = child.id();
        let name = process.name();
        tracing::info!(stage = %stage, process = name, pid, incarnation, "stage started");
        self.recorder.profiler.name_process(pid, &format!("{name} #{incarnation}"));
        self.children.insert(process, child);
        self.table.started(stage, Instant::now());
        Ok(())
    }

    /// Where to find a stage's log, for error messages.
    pub(super) fn log_hint(&self, stage: StageId, incarnation: u32) -> String {
        match self.log_path(stage, incarnation) {
            Some(path) => {
                let tail = std::fs::read_to_string(&path)
                    .ok()
                    .and_then(|t| t.lines().rev().find(|l| !l.trim().is_empty()).map(str::to_string))
                    .unwrap_or_default();
                format!("; see {} ({tail})", path.display())
            }
            None => String::new(),
        }
    }

    /// Starts every stage and waits until all are ready. A stage that exits or does not get
    /// ready in `startup_timeout_ms` fails the run (a config or model problem).
    pub(super) fn start_all(&mut self, ports: &mut Ports) -> Result<(), PipelineError> {
        for stage in StageId::WORKERS {
            self.spawn(stage)?;
            ports.health.reset(stage);
        }
        let timeout = Duration::from_millis(self.config.supervisor.startup_timeout_ms);
        let started = Instant::now();
        loop {
            ports.announce_session();
            for ev in ports.health.poll()? {
                if let HealthEvent::Beat(hb) = ev {
                    self.on_beat(hb.stage(), hb.state());
                }
            }
            if let Some((process, status)) = self.exited().first() {
                let stage = &process.roles()[0];
                let hint = self.log_hint(*stage, self.table.row(*stage).incarnation.saturating_sub(1));
                return Err(PipelineError::Startup(format!(
                    "stage {stage} exited during startup ({status}){hint}"
                )));
            }
            if self.table.all_up() {
                return Ok(());
            }
            if signal::stop_requested() {
                return Err(PipelineError::Startup("stopped by a signal during startup".into()));
            }
            if started.elapsed() > timeout {
                let slow: Vec<_> = self.table.not_up().iter().map(|s| s.name()).collect();
                return Err(PipelineError::Startup(format!(
                    "stages not ready after {} ms: {}",
                    ms(timeout),
                    slow.join(", ")
                )));
            }
            let listeners: Vec<_> = ports.health.listeners().map(|(_, l)| l).collect();
            wait_any(&listeners, REAP_TICK)?;
        }
    }

    pub(super) fn on_beat(&mut self, stage: Option<StageId>, state: Option<StageState>) {
        let (Some(stage), Some(state)) = (stage, state) else { return };
        match self.table.beat(stage, state, Instant::now()) {
            Beat::Recovered(took) => {
                tracing::info!(stage = %stage, recovery_ms = took.as_secs_f64() * 1e3, "stage ready again")
            }
            Beat::Ready => tracing::info!(stage = %stage, "stage ready"),
            Beat::Unchanged => {}
        }
    }

    /// `stage`'s process died or was killed: every role it served is lost.
    pub(super) fn on_process_death(
        &mut self,
        stage: StageId,
        why: &str,
        ledger: &mut FrameLedger,
        ports: &mut Ports,
    ) {
        for role in self.process(stage).roles() {
            let why = if role == stage {
                why.to_string()
            } else {
                format!("{why} (shares the process of {stage})")
            };
            self.on_death(role, &why, ledger, ports);
        }
    }

    /// A stage died or was killed: the ledger loses it, its node is cleaned, and a restart is
    /// scheduled (or it stays down past the bound).
    pub(super) fn on_death(
        &mut self,
        stage: StageId,
        why: &str,
        ledger: &mut FrameLedger,
        ports: &mut Ports,
    ) {
        // The loss is seen now: its recovery time counts from here, not from after the cleanup.
        let seen = Instant::now();
        ledger.stage_lost(stage, why);
        let process = self.process(stage);
        let pid = self.children.remove(&process).map(|c| c.id()).unwrap_or(0);
        self.recorder.profiler.instant(
            &format!("{why} {stage}"),
            pid,
            monotonic_ns(),
            serde_json::json!({ "stage": stage.name() }),
        );
        if let Err(e) = ports.health.cleanup_dead_nodes() {
            tracing::warn!(error = %e, "dead-node cleanup failed");
        }
        match self.table.lost(stage, seen) {
            Lost::Down => {
                let s = &self.config.supervisor;
                let restarts = self.table.row(stage).restarts.len();
                tracing::error!(stage = %stage, restarts, period_s = s.restart_period_s, "restart bound reached; stage stays down");
                ledger.set_down(stage, true);
                if self.source == Source::Camera && self.config.serve.exit_on_stage_down {
                    // A serving run cannot recover it: end it so the service manager starts afresh.
                    self.given_up_on.get_or_insert(stage);
                }
            }
            Lost::RestartAfter(backoff) => {
                tracing::warn!(stage = %stage, why, backoff_ms = ms(backoff), "stage lost; restart scheduled")
            }
        }
    }

    /// The children that have exited (reaped), in pipeline order.
    pub(super) fn exited(&mut self) -> Vec<(Process, ExitStatus)> {
        self.children.iter_mut().filter_map(|(s, c)| Some((*s, c.try_wait().ok().flatten()?))).collect()
    }

    /// Kills and reaps the process that serves `stage`.
    pub(super) fn kill(&mut self, stage: StageId) {
        let process = self.process(stage);
        if let Some(child) = self.children.get_mut(&process) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Reaps exited children, restarts those whose backoff has passed and kills those not
    /// ready in time.
    pub(super) fn supervise(
        &mut self,
        ledger: &mut FrameLedger,
        ports: &mut Ports,
    ) -> Result<(), PipelineError> {
        for (process, status) in self.exited() {
            let stage = process.roles()[0];
            tracing::error!(stage = %stage, process = process.name(), %status, "stage exited");
            self.on_process_death(stage, &format!("exited ({status})"), ledger, ports);
        }
        for stage in self.table.due(Instant::now()) {
            // Reaped and cleaned: the new node can take the old one's place.
            ports.health.reset(stage);
            self.spawn(stage)?;
            ledger.set_down(stage, false);
        }
        let timeout = Duration::from_millis(self.config.supervisor.startup_timeout_ms);
        for stage in self.table.overdue(Instant::now(), timeout) {
            if self.launch == StageLaunch::Spawn && !self.children.contains_key(&self.process(stage)) {
                // Its shared process was just killed for the other role.
                continue;
            }
            tracing::error!(stage = %stage, "stage not ready in time; killing it");
            self.kill(stage);
            self.on_process_death(stage, "not ready in time, killed", ledger, ports);
        }
        Ok(())
    }

    /// Asks every stage to stop (control message + SIGTERM), waits `stop_grace_ms`, kills what
    /// is left, reaps everything and cleans dead nodes.
    pub(super) fn shutdown(&mut self, bus: &Bus, ports: &Ports) {
        if self.launch == StageLaunch::External {
            // The stages are their units'; they keep running for the next supervisor.
            return;
        }
        let _ = ports.control.send(ControlMessage::new(ControlKind::Shutdown, None, 0, 0));
        for c in self.children.values() {
            // SAFETY: kill(2) on our own child's pid.
            unsafe {
                libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
            }
        }
        let grace = Instant::now() + Duration::from_millis(self.config.supervisor.stop_grace_ms);
        for (process, mut c) in std::mem::take(&mut self.children) {
            let process = process.name();
            loop {
                match c.try_wait() {
                    Ok(Some(status)) => {
                        tracing::info!(process, %status, "stage stopped");
                        break;
                    }
                    Ok(None) if Instant::now() < grace => std::thread::sleep(Duration::from_millis(10)),
                    _ => {
                        tracing::warn!(process, "stage did not stop in time; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
        let report = bus.cleanup_dead_nodes();
        tracing::debug!(?report, "dead nodes cleaned at shutdown");
    }
}
