//! The preprocess stage's ports: frame tasks and, when serving, camera frames in; pixels out.

use std::collections::VecDeque;

use dualpath_qwen3vl::Preprocessed;
use dualpath_tensorbus::{
    Bus, CameraSample, CameraSubscriber, DetachedTensorSample, FrameTask, Listener, MessageSubscriber,
    TensorPublisher, Wiring, FRAME_BUFFER,
};

use crate::config::PipelineConfig;
use crate::process::bootstrap::StageArgs;
use crate::process::codec::{pixels_specs, send_corrupt, Decode, Encode};
use crate::process::inbox::Inbox;
use crate::process::ports::{Announce, Arrival, Done, Published, StagePorts};
use crate::process::runtime::Runtime;
use crate::scene::{FrameInput, ImageRef};
use crate::stage::preprocess::{ImageInput, Patches, Preprocessor};
use crate::PipelineError;

/// The preprocess stage's ports: frame tasks in, pixels out, and, on a serving instance, the
/// camera frames the tasks name. Every camera frame a client sends reaches this stage's
/// subscriber; the stage holds the newest ones (in shared memory, not copied) until the
/// supervisor dispatches one or a later frame of the same source shows it will never be.
pub(crate) struct PreprocessPorts {
    pub(crate) tasks: MessageSubscriber<FrameTask>,
    pub(crate) camera: Option<CameraSubscriber>,
    /// Camera frames received, oldest first.
    pub(crate) held: VecDeque<CameraSample>,
    pub(crate) output: TensorPublisher,
    /// The processor's settings: a camera frame's output sample is loaned at its size.
    pub(crate) image: dualpath_qwen3vl::preprocess::ImageProcessorConfig,
}

impl PreprocessPorts {
    /// Takes every camera frame received into `held`, keeping at most `FRAME_BUFFER - 1`
    /// (one more may be in work): to make room for a new one, the oldest goes first, but
    /// never `keep` (the `(source_id, frame_id)` of the task in hand: under a flood, the
    /// frames queued while this stage waited would otherwise push out the very frame it was
    /// just sent to work on).
    fn gather(&mut self, keep: Option<(u64, u64)>) {
        let Some(camera) = &self.camera else { return };
        // Every wake-up is read, a frame or not (a client that left notifies too).
        if let Err(e) = camera.drain_events() {
            tracing::warn!(error = %e, "camera events could not be read");
        }
        loop {
            match camera.has_samples() {
                Ok(true) => {}
                Ok(false) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "camera frame receive failed");
                    break;
                }
            }
            if self.held.len() >= FRAME_BUFFER - 1 {
                let kept = |s: &CameraSample| {
                    let h = s.header();
                    Some((h.source_id, h.frame_id)) == keep
                };
                if let Some(oldest) = self.held.iter().position(|s| !kept(s)) {
                    self.held.remove(oldest);
                }
            }
            match camera.next() {
                Ok(Some(sample)) => self.held.push_back(sample),
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "camera frame receive failed");
                    break;
                }
            }
        }
    }

    /// The `pixels` sample a camera frame's patches will be written into, sized for the frame;
    /// `None` when the header does not describe an image (the work says why) or the loan
    /// fails (the patches are then computed in this process and copied).
    fn loan_for(&self, frame: &CameraSample, frame_id: u64) -> Option<DetachedTensorSample> {
        let h = frame.header();
        h.check_layout(frame.payload().len()).ok()?;
        let grid =
            dualpath_qwen3vl::preprocess::output_grid(h.width as usize, h.height as usize, &self.image)
                .ok()?;
        match self.output.loan(frame_id, &pixels_specs(grid[1] * grid[2], self.image.patch_dim())) {
            Ok(s) => Some(s.detach()),
            Err(e) => {
                tracing::warn!(frame_id, error = %e, "pixels loan failed; the patches are copied instead");
                None
            }
        }
    }

    /// The held sample of `(source_id, frame_id)` (gathered first). Older frames of the same
    /// source are released: the supervisor dispatches a source's frames in the order they came.
    fn take_camera(&mut self, source_id: u64, frame_id: u64) -> Result<CameraSample, PipelineError> {
        let at = self.held.iter().position(|s| {
            let h = s.header();
            h.source_id == source_id && h.frame_id == frame_id
        });
        let Some(at) = at else {
            return Err(PipelineError::Overrun(format!(
                "camera frame {frame_id} of source {source_id} is not in shared memory any more \
                 (sent before this stage started, or overwritten by {} newer frames)",
                FRAME_BUFFER - 1
            )));
        };
        let sample = self.held.remove(at).expect("position is in range");
        let mut i = 0;
        self.held.retain(|s| {
            i += 1;
            i > at || s.header().source_id != source_id
        });
        Ok(sample)
    }
}

impl StagePorts<Preprocessor> for PreprocessPorts {
    fn open(
        bus: &Bus,
        w: &Wiring,
        _: &PipelineConfig,
        args: &StageArgs,
        stage: &Preprocessor,
    ) -> Result<Self, PipelineError> {
        let camera = if args.live { Some(CameraSubscriber::new(bus.node(), bus.instance())?) } else { None };
        Ok(PreprocessPorts {
            tasks: Inbox::open(bus, w.inputs[0])?,
            camera,
            held: VecDeque::new(),
            output: Preprocessed::open(bus, w.outputs[0])?,
            image: stage.image_config().clone(),
        })
    }

    fn listeners(&self) -> Vec<&Listener> {
        let mut l = vec![self.tasks.events()];
        l.extend(self.camera.as_ref().map(|c| c.listener()));
        l
    }

    fn next(&mut self, _: &mut Runtime, now: u64) -> Option<Arrival<ImageInput>> {
        // The task first: the frames gathered after it must not push out the one it names.
        let Some(task) = self.tasks.take() else {
            self.gather(None);
            return None;
        };
        let decoded = FrameInput::decode(&task);
        let keep = match &decoded {
            Ok((FrameInput { image: ImageRef::Camera { source_id, frame_id }, .. }, _)) => {
                Some((*source_id, *frame_id))
            }
            _ => None,
        };
        self.gather(keep);
        let (frame_id, hop_ns) = <MessageSubscriber<FrameTask> as Inbox>::stamp(&task);
        let input = decoded.and_then(|(frame, _)| match frame.image {
            ImageRef::File(path) => Ok(ImageInput::File(path)),
            ImageRef::Camera { source_id, frame_id: camera_id } => {
                self.take_camera(source_id, camera_id).map(|frame| {
                    let into = self.loan_for(&frame, frame_id);
                    ImageInput::Camera { frame, into }
                })
            }
        });
        Some(Arrival { frame_id, start_ns: now, hop_ns, copied: 0, input })
    }

    fn publish(&mut self, done: Done<Patches>, announce: Announce) -> Result<(), PipelineError> {
        match done.result {
            Ok(Patches::Owned(out)) => {
                out.encode(&self.output, done.frame_id, done.start_ns, done.corrupt, announce)
            }
            Ok(Patches::Loaned(mut sample)) => {
                // Written in place: nothing copied.
                announce(&Published::ok(0));
                if done.corrupt {
                    drop(sample);
                    send_corrupt(&self.output, done.frame_id)?;
                } else {
                    sample.set_start_ns(done.start_ns);
                    self.output.send_detached(sample)?;
                }
                Ok(())
            }
            Err(e) => {
                announce(&Published::failed(&e));
                Ok(())
            }
        }
    }
}
