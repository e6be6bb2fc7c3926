//! The supervisor's process table: each stage's health state and restart history, and the
//! restart policy (OTP one_for_one: at most `restart_intensity` restarts within
//! `restart_period_s`, each after a doubling backoff). Pure state: no processes, no clocks
//! (callers pass `now`), so every transition is unit-tested.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use dualpath_tensorbus::{StageId, StageState};

use crate::config::SupervisorConfig;

/// When a lost stage comes back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RestartPolicy {
    /// Restarts allowed within `period`; one more and the stage stays down.
    pub intensity: u32,
    /// The sliding window of the bound.
    pub period: Duration,
    /// Delay before the first restart in the window.
    pub backoff_initial: Duration,
    /// Upper bound of the backoff.
    pub backoff_max: Duration,
}

impl RestartPolicy {
    /// The policy of a run's `[supervisor]`.
    pub fn from_config(s: &SupervisorConfig) -> RestartPolicy {
        RestartPolicy {
            intensity: s.restart_intensity,
            period: Duration::from_secs(s.restart_period_s),
            backoff_initial: Duration::from_millis(s.backoff_initial_ms),
            backoff_max: Duration::from_millis(s.backoff_max_ms),
        }
    }

    /// A stage was lost at `now` with the restart times in `history`: forgets the restarts
    /// older than the period, then returns the delay before the next restart (recorded in the
    /// history) or `None` when the bound is reached.
    pub fn next_restart(&self, history: &mut VecDeque<Instant>, now: Instant) -> Option<Duration> {
        while history.front().is_some_and(|t| now.duration_since(*t) > self.period) {
            history.pop_front();
        }
        if history.len() as u32 >= self.intensity {
            return None;
        }
        let factor = 1u32 << history.len().min(16);
        let backoff = self.backoff_initial.saturating_mul(factor).min(self.backoff_max);
        history.push_back(now);
        Some(backoff)
    }
}

/// Where a stage is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Health {
    /// Spawned (at the instant), loading; not yet ready.
    Starting(Instant),
    /// Ready (heartbeating).
    Up,
    /// Dead or killed; to be restarted when the backoff ends (at the instant).
    Restarting(Instant),
    /// Not running: before the first start, or past the restart bound.
    Down,
}

/// One stage's row.
#[derive(Debug, Clone)]
pub struct StageRow {
    /// The stage.
    pub stage: StageId,
    /// Its health.
    pub health: Health,
    /// Restart times within the policy's window.
    pub restarts: VecDeque<Instant>,
    /// Restarts over the whole run.
    pub total_restarts: u32,
    /// Processes started so far (the next one's number, for its log file).
    pub incarnation: u32,
    /// When the stage was found dead or hung, while it is away (the first loss counts when
    /// a restarted process is lost again before it is ready).
    pub lost_since: Option<Instant>,
    /// Each return so far: from the loss seen to the new process's first ready beat.
    pub recoveries: Vec<Duration>,
}

/// What a heartbeat did to a stage's row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beat {
    /// Nothing changed: the stage was up already, or is still loading.
    Unchanged,
    /// A first start is now up.
    Ready,
    /// A restarted stage is up again, this long after it was lost.
    Recovered(Duration),
}

/// What became of a lost stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lost {
    /// Restarted after the backoff.
    RestartAfter(Duration),
    /// Past the bound: it stays down.
    Down,
}

/// Every worker stage's row, in pipeline order.
#[derive(Debug, Clone)]
pub struct ProcessTable {
    policy: RestartPolicy,
    rows: Vec<StageRow>,
}

impl ProcessTable {
    /// Rows for `stages`, all down (not started).
    pub fn new(stages: &[StageId], policy: RestartPolicy) -> ProcessTable {
        let rows = stages
            .iter()
            .map(|&stage| StageRow {
                stage,
                health: Health::Down,
                restarts: VecDeque::new(),
                total_restarts: 0,
                incarnation: 0,
                lost_since: None,
                recoveries: Vec::new(),
            })
            .collect();
        ProcessTable { policy, rows }
    }

    /// The rows.
    pub fn rows(&self) -> &[StageRow] {
        &self.rows
    }

    /// A stage's row.
    pub fn row(&self, stage: StageId) -> &StageRow {
        self.rows.iter().find(|r| r.stage == stage).expect("a worker stage")
    }

    fn row_mut(&mut self, stage: StageId) -> &mut StageRow {
        self.rows.iter_mut().find(|r| r.stage == stage).expect("a worker stage")
    }

    /// A process of `stage` was spawned at `now`; returns its incarnation number.
    pub fn started(&mut self, stage: StageId, now: Instant) -> u32 {
        let r = self.row_mut(stage);
        r.health = Health::Starting(now);
        r.incarnation += 1;
        r.incarnation - 1
    }

    /// A heartbeat at `now`: a starting stage that is ready or busy is up; a restarted one
    /// records its recovery time.
    pub fn beat(&mut self, stage: StageId, state: StageState, now: Instant) -> Beat {
        let Some(r) = self.rows.iter_mut().find(|r| r.stage == stage) else { return Beat::Unchanged };
        if !matches!(r.health, Health::Starting(_)) || !matches!(state, StageState::Ready | StageState::Busy)
        {
            return Beat::Unchanged;
        }
        r.health = Health::Up;
        match r.lost_since.take() {
            Some(lost) => {
                let took = now.saturating_duration_since(lost);
                r.recoveries.push(took);
                Beat::Recovered(took)
            }
            None => Beat::Ready,
        }
    }

    /// `stage` died or was killed at `now`: a restart is scheduled, or it stays down.
    pub fn lost(&mut self, stage: StageId, now: Instant) -> Lost {
        let policy = self.policy;
        let r = self.row_mut(stage);
        r.lost_since.get_or_insert(now);
        match policy.next_restart(&mut r.restarts, now) {
            Some(backoff) => {
                r.total_restarts += 1;
                r.health = Health::Restarting(now + backoff);
                Lost::RestartAfter(backoff)
            }
            None => {
                r.health = Health::Down;
                Lost::Down
            }
        }
    }

    /// The stages whose health is `which`.
    fn stages(&self, which: impl Fn(Health) -> bool) -> Vec<StageId> {
        self.rows.iter().filter(|r| which(r.health)).map(|r| r.stage).collect()
    }

    /// Stages whose backoff has ended at `now` (to be spawned again).
    pub fn due(&self, now: Instant) -> Vec<StageId> {
        self.stages(|h| matches!(h, Health::Restarting(at) if now >= at))
    }

    /// Stages still starting `timeout` after they were spawned.
    pub fn overdue(&self, now: Instant, timeout: Duration) -> Vec<StageId> {
        self.stages(|h| matches!(h, Health::Starting(since) if now.duration_since(since) > timeout))
    }

    /// Stages that are not up.
    pub fn not_up(&self) -> Vec<StageId> {
        self.stages(|h| h != Health::Up)
    }

    /// Stages down (past the restart bound, or never started).
    pub fn down(&self) -> Vec<StageId> {
        self.stages(|h| h == Health::Down)
    }

    /// Whether every stage is up.
    pub fn all_up(&self) -> bool {
        self.not_up().is_empty()
    }

    /// Whether no stage is starting or restarting (new frames may be dispatched).
    pub fn settled(&self) -> bool {
        self.rows.iter().all(|r| matches!(r.health, Health::Up | Health::Down))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(intensity: u32) -> RestartPolicy {
        RestartPolicy {
            intensity,
            period: Duration::from_secs(10),
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_millis(350),
        }
    }

    #[test]
    fn backoff_doubles_up_to_its_bound_then_the_intensity_stops_restarts() {
        let p = policy(4);
        let t0 = Instant::now();
        let mut h = VecDeque::new();
        let ms = |d: Option<Duration>| d.map(|d| d.as_millis());
        assert_eq!(ms(p.next_restart(&mut h, t0)), Some(100));
        assert_eq!(ms(p.next_restart(&mut h, t0 + Duration::from_secs(1))), Some(200));
        assert_eq!(ms(p.next_restart(&mut h, t0 + Duration::from_secs(2))), Some(350));
        assert_eq!(ms(p.next_restart(&mut h, t0 + Duration::from_secs(3))), Some(350));
        assert_eq!(p.next_restart(&mut h, t0 + Duration::from_secs(4)), None);
        assert_eq!(h.len(), 4);
    }

    #[test]
    fn restarts_older_than_the_period_are_forgotten() {
        let p = policy(2);
        let t0 = Instant::now();
        let mut h = VecDeque::new();
        p.next_restart(&mut h, t0).unwrap();
        p.next_restart(&mut h, t0 + Duration::from_secs(1)).unwrap();
        assert_eq!(p.next_restart(&mut h, t0 + Duration::from_secs(5)), None);
        // 11 s after the first: only the second is in the window, and the backoff restarts low
        assert_eq!(p.next_restart(&mut h, t0 + Duration::from_secs(11)), Some(Duration::from_millis(200)));
        assert_eq!(h.len(), 2);
        assert_eq!(policy(0).next_restart(&mut VecDeque::new(), t0), None);
    }

    #[test]
    fn the_table_walks_start_ready_lost_restart_down() {
        let t0 = Instant::now();
        let mut t = ProcessTable::new(&[StageId::Encoder, StageId::Arbiter], policy(1));
        assert!(t.settled() && !t.all_up());
        assert_eq!(t.started(StageId::Encoder, t0), 0);
        t.started(StageId::Arbiter, t0);
        assert!(!t.settled());
        assert_eq!(t.beat(StageId::Encoder, StageState::Starting, t0), Beat::Unchanged);
        assert_eq!(t.beat(StageId::Encoder, StageState::Ready, t0), Beat::Ready);
        assert_eq!(t.beat(StageId::Encoder, StageState::Busy, t0), Beat::Unchanged, "already up");
        assert_eq!(t.not_up(), vec![StageId::Arbiter]);
        assert_eq!(t.overdue(t0 + Duration::from_secs(2), Duration::from_secs(1)), vec![StageId::Arbiter]);
        assert_eq!(t.beat(StageId::Arbiter, StageState::Busy, t0), Beat::Ready);
        assert!(t.all_up() && t.settled());

        assert_eq!(t.lost(StageId::Encoder, t0), Lost::RestartAfter(Duration::from_millis(100)));
        assert!(!t.settled());
        assert!(t.due(t0 + Duration::from_millis(99)).is_empty());
        assert_eq!(t.due(t0 + Duration::from_millis(100)), vec![StageId::Encoder]);
        assert_eq!(t.started(StageId::Encoder, t0), 1);
        assert_eq!(t.lost(StageId::Encoder, t0 + Duration::from_secs(1)), Lost::Down);
        assert_eq!(t.row(StageId::Encoder).health, Health::Down);
        assert_eq!(t.row(StageId::Encoder).total_restarts, 1);
        assert!(t.settled());
    }

    #[test]
    fn a_recovery_is_timed_from_the_first_loss_to_the_first_ready_beat() {
        let t0 = Instant::now();
        let ms = Duration::from_millis;
        let mut t = ProcessTable::new(&[StageId::Arbiter], policy(3));
        t.started(StageId::Arbiter, t0);
        assert_eq!(t.beat(StageId::Arbiter, StageState::Ready, t0), Beat::Ready);
        t.lost(StageId::Arbiter, t0 + ms(1000));
        t.started(StageId::Arbiter, t0 + ms(1100));
        // Lost again while loading: the recovery still counts from the first loss.
        t.lost(StageId::Arbiter, t0 + ms(1150));
        t.started(StageId::Arbiter, t0 + ms(1350));
        assert_eq!(t.beat(StageId::Arbiter, StageState::Starting, t0 + ms(1400)), Beat::Unchanged);
        assert_eq!(t.beat(StageId::Arbiter, StageState::Ready, t0 + ms(1420)), Beat::Recovered(ms(420)));
        assert_eq!(t.beat(StageId::Arbiter, StageState::Busy, t0 + ms(1500)), Beat::Unchanged);
        t.lost(StageId::Arbiter, t0 + ms(2000));
        t.started(StageId::Arbiter, t0 + ms(2400));
        assert_eq!(t.beat(StageId::Arbiter, StageState::Busy, t0 + ms(2450)), Beat::Recovered(ms(450)));
        assert_eq!(t.row(StageId::Arbiter).recoveries, vec![ms(420), ms(450)]);
    }
}
