//! CPU affinity and scheduling of a pipeline process (`[stages.<name>]` of the config),
//! applied by the process to itself at start: a stage pinned away from the encoder's cores,
//! a decoder under `SCHED_FIFO` on a real-time kernel. The OS may refuse (real-time
//! priorities need `CAP_SYS_NICE` or an `RLIMIT_RTPRIO`, `LimitRTPRIO=` in a unit; a CPU
//! outside the allowed set is invalid): the start then fails with a message naming the
//! setting and what to grant, never silently running with other settings.

use crate::config::{PipelineConfig, StagePlacement};
use crate::PipelineError;

/// A scheduling policy with its priority.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sched {
    /// `SCHED_OTHER` (the default time-sharing policy).
    Other,
    /// `SCHED_BATCH`.
    Batch,
    /// `SCHED_IDLE`.
    Idle,
    /// `SCHED_FIFO` at a priority 1..=99.
    Fifo(i32),
    /// `SCHED_RR` at a priority 1..=99.
    RoundRobin(i32),
}

impl Sched {
    /// Parses `other`, `batch`, `idle`, `fifo:<1-99>`, `rr:<1-99>`.
    pub fn parse(s: &str) -> Result<Sched, String> {
        let (name, prio) = match s.split_once(':') {
            Some((n, p)) => (n, Some(p)),
            None => (s, None),
        };
        let real_time = |make: fn(i32) -> Sched| match prio {
            None => Err(format!("sched = \"{s}\": a real-time policy needs a priority, e.g. \"{name}:50\"")),
            Some(p) => match p.parse::<i32>() {
                Ok(v) if (1..=99).contains(&v) => Ok(make(v)),
                _ => Err(format!("sched = \"{s}\": priority `{p}` is not in 1..=99")),
            },
        };
        let plain = |v: Sched| match prio {
            Some(_) => Err(format!("sched = \"{s}\": `{name}` takes no priority")),
            None => Ok(v),
        };
        match name {
            "other" => plain(Sched::Other),
            "batch" => plain(Sched::Batch),
            "idle" => plain(Sched::Idle),
            "fifo" => real_time(Sched::Fifo),
            "rr" => real_time(Sched::RoundRobin),
            _ => Err(format!("sched = \"{s}\" is not one of other, batch, idle, fifo:<1-99>, rr:<1-99>")),
        }
    }

    fn policy_and_priority(self) -> (libc::c_int, libc::c_int) {
        match self {
            Sched::Other => (libc::SCHED_OTHER, 0),
            Sched::Batch => (libc::SCHED_BATCH, 0),
            Sched::Idle => (libc::SCHED_IDLE, 0),
            Sched::Fifo(p) => (libc::SCHED_FIFO, p),
            Sched::RoundRobin(p) => (libc::SCHED_RR, p),
        }
    }
}

/// A process's placement, checked.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Placement {
    /// CPUs to run on; empty: leave the affinity as inherited.
    pub cpus: Vec<usize>,
    /// Scheduling; `None`: leave it as inherited.
    pub sched: Option<Sched>,
}

impl Placement {
    /// Checks a `[stages.<name>]` table.
    pub fn parse(p: &StagePlacement) -> Result<Placement, String> {
        let max = libc::CPU_SETSIZE as usize;
        if let Some(c) = p.cpus.iter().find(|&&c| c >= max) {
            return Err(format!("cpus: CPU {c} is beyond the {max} a CPU set can hold"));
        }
        let sched = p.sched.as_deref().map(Sched::parse).transpose()?;
        Ok(Placement { cpus: p.cpus.clone(), sched })
    }

    /// Applies the placement to the calling process (all its threads created afterwards
    /// inherit it). `who` names the process in errors.
    pub fn apply(&self, who: &str) -> Result<(), PipelineError> {
        if !self.cpus.is_empty() {
            // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it (the CPU
            // numbers were checked against CPU_SETSIZE).
            let rc = unsafe {
                let mut set: libc::cpu_set_t = std::mem::zeroed();
                for &c in &self.cpus {
                    libc::CPU_SET(c, &mut set);
                }
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
            };
            if rc != 0 {
                let e = std::io::Error::last_os_error();
                return Err(PipelineError::Config(format!(
                    "[stages.{who}] cpus = {:?}: sched_setaffinity failed: {e} (is every CPU online and allowed to this process, e.g. by its cgroup's cpuset?)",
                    self.cpus
                )));
            }
        }
        if let Some(sched) = self.sched {
            let (policy, priority) = sched.policy_and_priority();
            let param = libc::sched_param { sched_priority: priority };
            // SAFETY: sched_setscheduler on this process with a valid sched_param.
            let rc = unsafe { libc::sched_setscheduler(0, policy, &param) };
            if rc != 0 {
                let e = std::io::Error::last_os_error();
                let hint = if e.raw_os_error() == Some(libc::EPERM) {
                    " (not permitted: a real-time policy needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least the priority, e.g. LimitRTPRIO= in its systemd unit)"
                } else {
                    ""
                };
                return Err(PipelineError::Config(format!(
                    "[stages.{who}] sched = {sched:?}: sched_setscheduler failed: {e}{hint}"
                )));
            }
        }
        if !self.cpus.is_empty() || self.sched.is_some() {
            tracing::info!(process = who, cpus = ?self.cpus, sched = ?self.sched, "placement applied");
        }
        Ok(())
    }
}

/// The placement of `[stages.<name>]`, checked (the error names the table).
pub fn checked(name: &str, p: &StagePlacement) -> Result<Placement, PipelineError> {
    Placement::parse(p).map_err(|e| PipelineError::Config(format!("[stages.{name}]: {e}")))
}

/// Applies `[stages.<name>]` of `config` to the calling process, when the table is there.
pub fn apply_for(config: &PipelineConfig, name: &str) -> Result<(), PipelineError> {
    match config.stages.get(name) {
        Some(p) => checked(name, p)?.apply(name),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_parse_and_bad_ones_say_what_is_wrong() {
        assert_eq!(Sched::parse("fifo:50"), Ok(Sched::Fifo(50)));
        assert_eq!(Sched::parse("rr:1"), Ok(Sched::RoundRobin(1)));
        assert_eq!(Sched::parse("other"), Ok(Sched::Other));
        assert!(Sched::parse("fifo").unwrap_err().contains("needs a priority"));
        assert!(Sched::parse("fifo:0").unwrap_err().contains("1..=99"));
        assert!(Sched::parse("batch:3").unwrap_err().contains("takes no priority"));
        assert!(Sched::parse("deadline").unwrap_err().contains("not one of"));
        let p = StagePlacement { cpus: vec![100_000], sched: None };
        assert!(Placement::parse(&p).unwrap_err().contains("100000"));
    }

    #[test]
    fn affinity_to_the_cpus_already_allowed_applies_and_a_refused_policy_names_its_setting() {
        // The CPU this thread runs on is always allowed.
        // SAFETY: sched_getcpu has no preconditions.
        let cpu = unsafe { libc::sched_getcpu() }.max(0) as usize;
        let run = |p: Placement| std::thread::spawn(move || p.apply("encoder")).join().unwrap();
        run(Placement { cpus: vec![cpu], sched: Some(Sched::Other) }).unwrap();
        // SCHED_FIFO without CAP_SYS_NICE or RLIMIT_RTPRIO is refused (as root it is allowed:
        // then there is nothing to check here).
        if unsafe { libc::geteuid() } != 0 {
            let e = run(Placement { cpus: vec![], sched: Some(Sched::Fifo(50)) });
            if let Err(e) = e {
                let e = e.to_string();
                assert!(e.contains("[stages.encoder]") && e.contains("sched_setscheduler"), "{e}");
            }
        }
    }
}
