//! A decoder's ports: the frame task, the features and the route, joined by frame id.

use std::collections::BTreeMap;

use dualpath_scot::DecodePath;
use dualpath_tensorbus::{
    monotonic_ns, Bus, ControlMessage, DecoderAnswer, FrameTask, Listener, MessagePublisher,
    MessageSubscriber, ReportStatus, StageReport, TensorSubscriber, Wiring,
};

use crate::config::PipelineConfig;
use crate::process::bootstrap::StageArgs;
use crate::process::codec::{arrival, Decode};
use crate::process::inbox::Inbox;
use crate::process::ports::{Announce, Arrival, Done, Published, StagePorts};
use crate::process::runtime::Runtime;
use crate::scene::FrameInput;
use crate::stage::decoder::{DecodeResult, Decoder};
use crate::stage::{DecodeInput, Features};
use crate::PipelineError;

/// What a decoder holds for a frame until it can answer.
#[derive(Default)]
pub(crate) struct Pending {
    pub(crate) input: Option<FrameInput>,
    pub(crate) features: Option<Arrival<Features>>,
    pub(crate) routed: bool,
}

/// Frames a decoder keeps waiting for their missing parts, at most.
pub(crate) const MAX_PENDING: usize = 8;

/// A decoder's ports: it joins the frame task (for the prompt), the features and, unless it
/// is the speculative fast decoder, the route, by frame id.
pub(crate) struct DecoderPorts {
    pub(crate) features: TensorSubscriber,
    pub(crate) frames: MessageSubscriber<FrameTask>,
    pub(crate) routes: MessageSubscriber<ControlMessage>,
    pub(crate) answers: MessagePublisher<DecoderAnswer>,
    pub(crate) path: DecodePath,
    pub(crate) needs_route: bool,
    pub(crate) pending: BTreeMap<u64, Pending>,
}

impl DecoderPorts {
    /// Reads what arrived on the three inputs into `pending`.
    fn gather(&mut self, rt: &mut Runtime) {
        while let Some(task) = self.frames.take() {
            match FrameInput::decode(&task) {
                Ok((input, _)) => self.pending.entry(task.frame_id).or_default().input = Some(input),
                Err(e) => tracing::warn!(frame_id = task.frame_id, error = %e, "unusable frame task"),
            }
        }
        while let Some(m) = self.routes.take() {
            // Speculative: every frame is answered, whatever its route (the fast answer is the
            // slow frame's fallback).
            let Some(route) = m.route().filter(|_| self.needs_route) else { continue };
            if route == self.path {
                self.pending.entry(m.frame_id).or_default().routed = true;
            } else {
                // Not ours: nothing to do for this frame.
                self.pending.remove(&m.frame_id);
                rt.cancelled.insert(m.frame_id);
            }
        }
        while let Some(sample) = self.features.take() {
            let fid = sample.frame_id();
            if rt.cancelled.contains(&fid) {
                continue;
            }
            let a = arrival::<Features>(&sample, sample.received_ns());
            match &a.input {
                Ok(_) => self.pending.entry(fid).or_default().features = Some(a),
                Err(e) => {
                    let now = monotonic_ns();
                    rt.report(
                        StageReport::new(fid, rt.stage, ReportStatus::Failed, now, now)
                            .with_text(&e.to_string()),
                    )
                }
            }
        }
        while self.pending.len() > MAX_PENDING {
            self.pending.pop_first();
        }
    }
}

impl StagePorts<Decoder> for DecoderPorts {
    fn open(
        bus: &Bus,
        w: &Wiring,
        config: &PipelineConfig,
        _: &StageArgs,
        _: &Decoder,
    ) -> Result<Self, PipelineError> {
        let [features, frames, routes] = w.inputs else {
            return Err(PipelineError::Config(format!("{} joins features, frames and routes", w.stage)));
        };
        let path = w
            .stage
            .decode_path()
            .ok_or_else(|| PipelineError::Config(format!("{} is not a decoder", w.stage)))?;
        Ok(DecoderPorts {
            features: Inbox::open(bus, *features)?,
            frames: Inbox::open(bus, *frames)?,
            routes: Inbox::open(bus, *routes)?,
            answers: MessagePublisher::new(bus, w.outputs[0])?,
            path,
            // The fast decoder runs on every frame when speculative; otherwise it waits for
            // its route.
            needs_route: !(path == DecodePath::Fast && config.gates.speculative_fast),
            pending: BTreeMap::new(),
        })
    }

    fn listeners(&self) -> Vec<&Listener> {
        vec![self.frames.listener(), self.features.listener(), self.routes.listener()]
    }

    fn next(&mut self, rt: &mut Runtime, _: u64) -> Option<Arrival<DecodeInput>> {
        self.gather(rt);
        let fid = *self.pending.iter().find_map(|(fid, p)| {
            let ready = p.input.is_some()
                && p.features.is_some()
                && (!self.needs_route || p.routed)
                && !rt.cancelled.contains(fid);
            ready.then_some(fid)
        })?;
        let p = self.pending.remove(&fid)?;
        let (frame, a) = (p.input?, p.features?);
        let input = a.input.map(|features| DecodeInput { frame, features });
        Some(Arrival {
            frame_id: a.frame_id,
            start_ns: a.start_ns,
            hop_ns: a.hop_ns,
            copied: a.copied,
            input,
        })
    }

    fn forget(&mut self, fid: u64) {
        self.pending.remove(&fid);
    }

    fn publish(&mut self, done: Done<DecodeResult>, announce: Announce) -> Result<(), PipelineError> {
        let (fid, start, end_ns) = (done.frame_id, done.start_ns, monotonic_ns());
        let (status, text, tokens) = match done.result {
            Ok(r) if r.cancelled => (ReportStatus::Cancelled, String::new(), r.tokens),
            Ok(r) => (ReportStatus::Ok, r.text, r.tokens),
            Err(e) => (ReportStatus::Failed, e.to_string(), 0),
        };
        let mut msg = DecoderAnswer::new(fid, self.path, status, &text, tokens as u32, start, end_ns);
        if done.corrupt {
            msg.version = 99;
        }
        // The answer carries the text; the report only the status.
        announce(&Published { status, text: String::new(), copied: 0, end_ns });
        self.answers.send(msg)?;
        Ok(())
    }
}
