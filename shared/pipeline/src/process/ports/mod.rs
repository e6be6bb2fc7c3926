//! How a stage's frames arrive and its output leaves ([`StagePorts`]): [`Pipe`] for the
//! stages with one input and one output, [`preprocess`] and [`decoder`] for the two that join
//! more.

pub(crate) mod decoder;
pub(crate) mod preprocess;

use dualpath_tensorbus::{monotonic_ns, Bus, Listener, ReportStatus, Wiring};

use crate::config::PipelineConfig;
use crate::process::bootstrap::StageArgs;
use crate::process::codec::{arrival, Decode, Encode};
use crate::process::inbox::Inbox;
use crate::process::runtime::Runtime;
use crate::stage::Stage;
use crate::PipelineError;

/// One frame whose input is complete, as a stage's ports deliver it.
pub(crate) struct Arrival<I> {
    pub(crate) frame_id: u64,
    /// When the stage took the frame up (the start of its span).
    pub(crate) start_ns: u64,
    /// Publish-to-receive time of the main input.
    pub(crate) hop_ns: u64,
    /// Bytes copied out of shared memory for the input.
    pub(crate) copied: u64,
    /// The input, or why it cannot be read.
    pub(crate) input: Result<I, PipelineError>,
}

/// What publishing a frame's result made of it, for its report.
pub(crate) struct Published {
    pub(crate) status: ReportStatus,
    pub(crate) text: String,
    /// Bytes copied into shared memory.
    pub(crate) copied: u64,
    pub(crate) end_ns: u64,
}

impl Published {
    /// A result published (`copied` bytes) now.
    pub(crate) fn ok(copied: u64) -> Published {
        Published { status: ReportStatus::Ok, text: String::new(), copied, end_ns: monotonic_ns() }
    }

    /// Nothing published: the input was bad or gone, or the stage failed.
    pub(crate) fn failed(e: &PipelineError) -> Published {
        let status = match e {
            PipelineError::BadInput(_) => ReportStatus::BadInput,
            PipelineError::Overrun(_) => ReportStatus::Overrun,
            _ => ReportStatus::Failed,
        };
        Published { status, text: e.to_string(), copied: 0, end_ns: monotonic_ns() }
    }
}

/// Sends a frame's report. A stage's [`StagePorts::publish`] calls it exactly once per frame,
/// after the output is written and before it is sent (or, with no output, instead), so the
/// report is on its way to the supervisor before anything downstream of the output is: a
/// decision never goes out without the spans of the stages before it, however the processes
/// are scheduled.
pub(crate) type Announce<'a> = &'a mut dyn FnMut(&Published);

/// How one stage's frames arrive over the bus and how its output leaves.
pub(crate) trait StagePorts<S: Stage>: Sized {
    /// Opens the topics of the stage's row of the topology table (`stage`: the loaded stage,
    /// for ports that size their messages by its settings).
    fn open(
        bus: &Bus,
        wiring: &Wiring,
        config: &PipelineConfig,
        args: &StageArgs,
        stage: &S,
    ) -> Result<Self, PipelineError>;
    /// The input listeners to wait on.
    fn listeners(&self) -> Vec<&Listener>;
    /// The next frame whose input is complete; `now` is when the stage takes it up.
    fn next(&mut self, rt: &mut Runtime, now: u64) -> Option<Arrival<S::Input>>;
    /// A cancelled frame: drop what is held for it.
    fn forget(&mut self, _frame_id: u64) {}
    /// Publishes a frame's result, calling `announce` once, before the output is sent.
    fn publish(&mut self, done: Done<S::Output>, announce: Announce) -> Result<(), PipelineError>;
}

/// A frame's result, to publish.
pub(crate) struct Done<O> {
    pub(crate) frame_id: u64,
    /// When the stage took the frame up.
    pub(crate) start_ns: u64,
    pub(crate) result: Result<O, PipelineError>,
    /// A `corrupt` fault asks for a broken message instead.
    pub(crate) corrupt: bool,
}

/// The ports of a stage with one input and one output: the encoder (pixels -> features) and
/// the arbiter (features -> P_complex). The preprocess stage, which also reads camera
/// frames, has `PreprocessPorts` (`ports/preprocess.rs`).
pub(crate) struct Pipe<I: Decode, O: Encode> {
    pub(crate) input: I::Inbox,
    pub(crate) output: O::Outbox,
}

impl<I: Decode, O: Encode, S: Stage<Input = I, Output = O>> StagePorts<S> for Pipe<I, O> {
    fn open(bus: &Bus, w: &Wiring, _: &PipelineConfig, _: &StageArgs, _: &S) -> Result<Self, PipelineError> {
        Ok(Pipe { input: Inbox::open(bus, w.inputs[0])?, output: O::open(bus, w.outputs[0])? })
    }

    fn listeners(&self) -> Vec<&Listener> {
        vec![self.input.events()]
    }

    fn next(&mut self, _: &mut Runtime, now: u64) -> Option<Arrival<I>> {
        // The sample is released as soon as its values are copied out.
        Some(arrival(&self.input.take()?, now))
    }

    fn publish(&mut self, done: Done<O>, announce: Announce) -> Result<(), PipelineError> {
        match done.result {
            Ok(out) => out.encode(&self.output, done.frame_id, done.start_ns, done.corrupt, announce),
            Err(e) => {
                announce(&Published::failed(&e));
                Ok(())
            }
        }
    }
}
