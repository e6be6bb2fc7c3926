//! Fault injection (`docs/pipeline.md`, "Supervision and faults"): a stage told to
//! fail at a chosen frame. Off unless a config `[[faults]]` entry or a `--fault` flag asks.
//!
//! A fault fires once, when its stage starts work on the frame whose pipeline frame id (the
//! 0-based position of the frame among the scenes file's frames) is `frame`. A restarted stage
//! never sees that frame again (it was lost with its predecessor), so a crash does not loop.

use std::fmt;
use std::str::FromStr;

use dualpath_tensorbus::StageId;
use serde::{Deserialize, Deserializer};

use crate::stage::{Cancelled, Stage};
use crate::PipelineError;

/// What goes wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultKind {
    /// `abort()`: the process dies by SIGABRT.
    Crash,
    /// Stop working and heartbeating (until killed).
    Hang,
    /// Add `ms` milliseconds to the frame's work (heartbeats go on).
    Slow,
    /// Publish a message whose header does not match its payload (tensor stages) or whose
    /// fields are invalid (fixed-message stages).
    Corrupt,
    /// A decoder emits junk text instead of its answer.
    Garbage,
    /// The encoder's feature maps come out non-finite (NaN), as a numerically broken model's
    /// would; the stages that read them refuse them.
    Nan,
}

impl FaultKind {
    /// Every kind.
    pub const ALL: [FaultKind; 6] = [
        FaultKind::Crash,
        FaultKind::Hang,
        FaultKind::Slow,
        FaultKind::Corrupt,
        FaultKind::Garbage,
        FaultKind::Nan,
    ];

    /// The config / flag spelling.
    pub fn name(self) -> &'static str {
        match self {
            FaultKind::Crash => "crash",
            FaultKind::Hang => "hang",
            FaultKind::Slow => "slow",
            FaultKind::Corrupt => "corrupt",
            FaultKind::Garbage => "garbage",
            FaultKind::Nan => "nan",
        }
    }
}

/// One injected fault.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// The stage that fails.
    #[serde(deserialize_with = "stage_by_name")]
    pub stage: StageId,
    /// How.
    pub kind: FaultKind,
    /// At which frame (pipeline frame id, 0-based input order).
    pub frame: u64,
    /// Added latency for `slow`.
    #[serde(default)]
    pub ms: Option<u64>,
}

fn stage_by_name<'de, D: Deserializer<'de>>(d: D) -> Result<StageId, D::Error> {
    parse_worker(&String::deserialize(d)?).map_err(serde::de::Error::custom)
}

fn parse_worker(s: &str) -> Result<StageId, String> {
    match StageId::from_name(s) {
        Some(StageId::Supervisor) | None => Err(format!(
            "unknown stage `{s}` (expected preprocess, encoder, arbiter, fast-decoder or slow-decoder)"
        )),
        Some(st) => Ok(st),
    }
}

impl FaultSpec {
    /// Checks that the kind fits the stage and `ms` is given exactly for `slow`.
    pub fn validate(&self) -> Result<(), String> {
        let decoder = matches!(self.stage, StageId::FastDecoder | StageId::SlowDecoder);
        if self.kind == FaultKind::Garbage && !decoder {
            return Err(format!("`garbage` is a decoder fault; {} cannot inject it", self.stage));
        }
        if self.kind == FaultKind::Nan && self.stage != StageId::Encoder {
            return Err(format!("`nan` is an encoder fault; {} cannot inject it", self.stage));
        }
        match (self.kind, self.ms) {
            (FaultKind::Slow, None) => Err("`slow` needs `ms` (milliseconds to add)".into()),
            (FaultKind::Slow, Some(_)) => Ok(()),
            (k, Some(_)) => Err(format!("`ms` only applies to `slow`, not `{}`", k.name())),
            _ => Ok(()),
        }
    }
}

/// `STAGE:KIND@FRAME[:MS]`, e.g. `encoder:crash@3`, `slow-decoder:slow@2:800`.
impl FromStr for FaultSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let usage = || format!("bad fault `{s}`: expected STAGE:KIND@FRAME[:MS], e.g. encoder:crash@3");
        let (stage, rest) = s.split_once(':').ok_or_else(usage)?;
        let (kind, at) = rest.split_once('@').ok_or_else(usage)?;
        let stage = parse_worker(stage)?;
        let kind = FaultKind::ALL.into_iter().find(|k| k.name() == kind).ok_or_else(|| {
            format!("unknown fault kind `{kind}` (expected crash, hang, slow, corrupt, garbage or nan)")
        })?;
        let (frame, ms) = match at.split_once(':') {
            Some((f, ms)) => (f, Some(ms.parse::<u64>().map_err(|_| usage())?)),
            None => (at, None),
        };
        let frame = frame.parse::<u64>().map_err(|_| usage())?;
        let spec = FaultSpec { stage, kind, frame, ms };
        spec.validate()?;
        Ok(spec)
    }
}

impl fmt::Display for FaultSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}@{}", self.stage, self.kind.name(), self.frame)?;
        if let Some(ms) = self.ms {
            write!(f, ":{ms}")?;
        }
        Ok(())
    }
}

/// The faults of a run, consumed as they fire.
#[derive(Debug, Clone, Default)]
pub struct FaultPlan {
    pending: Vec<FaultSpec>,
}

impl FaultPlan {
    /// A plan of `specs`.
    pub fn new(specs: &[FaultSpec]) -> FaultPlan {
        FaultPlan { pending: specs.to_vec() }
    }

    /// The fault to inject when `stage` works on `frame_id`, if any (removed from the plan: it
    /// fires once).
    pub fn take(&mut self, stage: StageId, frame_id: u64) -> Option<FaultSpec> {
        let at = self.pending.iter().position(|f| f.stage == stage && f.frame == frame_id)?;
        let f = self.pending.remove(at);
        tracing::warn!(fault = %f, "injecting fault");
        Some(f)
    }
}

/// Runs `stage` on `input` under the frame's fault: `garbage` puts the stage's junk output in
/// place of the work, `nan` poisons the work's output; the other kinds act around it (crash,
/// hang and slow before it, in the runner; corrupt on the publisher).
pub fn work_under<S: Stage>(
    stage: &mut S,
    fault: Option<&FaultSpec>,
    input: S::Input,
    cancelled: Cancelled,
) -> Result<S::Output, PipelineError> {
    if fault.is_some_and(|f| f.kind == FaultKind::Garbage) {
        if let Some(junk) = stage.garbage() {
            tracing::warn!("fault injection: garbage answer");
            return Ok(junk);
        }
    }
    let out = stage.work(input, cancelled)?;
    if fault.is_some_and(|f| f.kind == FaultKind::Nan) {
        if let Some(poisoned) = stage.poisoned(&out)? {
            tracing::warn!("fault injection: non-finite output");
            return Ok(poisoned);
        }
    }
    Ok(out)
}

/// Junk text a `garbage` decoder emits: not an S-CoT, not an action line.
pub const GARBAGE_TEXT: &str = "qx7 lateral==?? ;; <unk> drive drive drive";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flag_syntax_round_trips_and_checks_kinds() {
        let f: FaultSpec = "slow-decoder:slow@2:800".parse().unwrap();
        assert_eq!((f.stage, f.kind, f.frame, f.ms), (StageId::SlowDecoder, FaultKind::Slow, 2, Some(800)));
        assert_eq!(f.to_string(), "slow-decoder:slow@2:800");
        assert!("encoder:crash@3".parse::<FaultSpec>().is_ok());
        assert!("encoder:garbage@3".parse::<FaultSpec>().unwrap_err().contains("decoder fault"));
        assert!("encoder:nan@3".parse::<FaultSpec>().is_ok());
        assert!("arbiter:nan@3".parse::<FaultSpec>().unwrap_err().contains("encoder fault"));
        assert!("encoder:slow@3".parse::<FaultSpec>().unwrap_err().contains("needs `ms`"));
        assert!("supervisor:crash@3".parse::<FaultSpec>().unwrap_err().contains("unknown stage"));
        assert!("encoder:melt@3".parse::<FaultSpec>().unwrap_err().contains("unknown fault kind"));
        assert!("encoder-crash".parse::<FaultSpec>().unwrap_err().contains("STAGE:KIND@FRAME"));
    }

    #[test]
    fn a_fault_fires_once_on_its_stage_and_frame() {
        let specs = vec!["encoder:crash@3".parse().unwrap(), "arbiter:hang@1".parse().unwrap()];
        let mut plan = FaultPlan::new(&specs);
        assert!(plan.take(StageId::Encoder, 2).is_none());
        assert!(plan.take(StageId::Encoder, 1).is_none());
        assert_eq!(plan.take(StageId::Encoder, 3).unwrap().kind, FaultKind::Crash);
        assert!(plan.take(StageId::Encoder, 3).is_none());
    }
}
