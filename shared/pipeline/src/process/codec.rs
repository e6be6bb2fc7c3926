//! The tensor codecs of the stage messages: a stage's input read in place from the message
//! that brings it ([`Decode`]), its output written into a loaned sample ([`Encode`]), and the
//! broken message a `corrupt` fault sends.

use candle_core::{Device, Tensor};
use dualpath_qwen3vl::{Preprocessed, VisionOutput};
use dualpath_tensorbus::{
    monotonic_ns, Bus, DType, FrameTask, MessagePublisher, MessageSubscriber, PComplex, TensorHeader,
    TensorPublisher, TensorSample, TensorSampleMut, TensorSpec, TensorSubscriber, Topic,
};

use crate::process::inbox::Inbox;
use crate::process::ports::{Announce, Arrival, Published};
use crate::scene::FrameInput;
use crate::stage::{copy_tensor_into, Features, Pixels};
use crate::PipelineError;

pub(crate) trait Decode: Sized {
    /// The subscriber it arrives on.
    type Inbox: Inbox;
    /// The input and the bytes copied out of shared memory to read it.
    fn decode(item: &<Self::Inbox as Inbox>::Item) -> Result<(Self, u64), PipelineError>;
}

/// `item` as the arrival of a frame taken up at `start_ns`.
pub(crate) fn arrival<I: Decode>(item: &<I::Inbox as Inbox>::Item, start_ns: u64) -> Arrival<I> {
    let (frame_id, hop_ns) = I::Inbox::stamp(item);
    let (input, copied) = match I::decode(item) {
        Ok((input, bytes)) => (Ok(input), bytes),
        Err(e) => (Err(e), 0),
    };
    Arrival { frame_id, start_ns, hop_ns, copied, input }
}

impl Decode for FrameInput {
    type Inbox = MessageSubscriber<FrameTask>;

    fn decode(task: &FrameTask) -> Result<(FrameInput, u64), PipelineError> {
        let frame = task.line.as_str().map_err(|e| e.to_string()).and_then(FrameInput::from_task_line);
        Ok((frame.map_err(PipelineError::BadInput)?, 0))
    }
}

impl Decode for Pixels {
    type Inbox = TensorSubscriber;

    fn decode(sample: &TensorSample) -> Result<(Pixels, u64), PipelineError> {
        let (values, bytes) = matrix_of(sample, 0, "pixel_values")?;
        Ok((Pixels { values, grid: grid_of(sample, 1)? }, bytes))
    }
}

impl Decode for Features {
    type Inbox = TensorSubscriber;

    /// The four maps and the grid, copied into candle tensors.
    fn decode(sample: &TensorSample) -> Result<(Features, u64), PipelineError> {
        let mut maps = Vec::with_capacity(4);
        let mut copied = 0;
        for i in 0..4 {
            let (t, bytes) = matrix_of(sample, i, &format!("feature map {i}"))?;
            maps.push(t);
            copied += bytes;
        }
        let grid = grid_of(sample, 4)?;
        let embeds = maps.remove(0);
        Ok((Features { vision: VisionOutput { embeds, deepstack: maps }, grid }, copied))
    }
}

/// The grid `(t, h, w)` stored as tensor `index` of a sample.
pub(crate) fn grid_of(sample: &TensorSample, index: usize) -> Result<[usize; 3], PipelineError> {
    let g = sample.as_slice::<i64>(index)?;
    if g.len() != 3 || g.iter().any(|&v| v <= 0) {
        return Err(PipelineError::Stage(format!("bad image_grid_thw {g:?}")));
    }
    Ok([g[0] as usize, g[1] as usize, g[2] as usize])
}

/// Tensor `index` of a sample as a `[rows, cols]` candle tensor (one copy) and its bytes.
pub(crate) fn matrix_of(
    sample: &TensorSample,
    index: usize,
    what: &str,
) -> Result<(Tensor, u64), PipelineError> {
    let v = sample.tensor(index)?;
    let shape = v.shape();
    if shape.len() != 2 {
        return Err(PipelineError::Stage(format!("{what} has shape {shape:?}")));
    }
    let data = v.as_slice::<f32>()?;
    if data.len() != shape[0] * shape[1] {
        return Err(PipelineError::Stage(format!(
            "{} values for a [{}, {}] tensor",
            data.len(),
            shape[0],
            shape[1]
        )));
    }
    // One copy into the framework's storage, which candle needs.
    let t = Tensor::from_slice(data, (shape[0], shape[1]), &Device::Cpu)?;
    Ok((t, std::mem::size_of_val(data) as u64))
}

/// A stage output and the publisher of the stage's output topic.
pub(crate) trait Encode {
    /// The publisher.
    type Outbox;
    /// Opens the publisher of `topic`.
    fn open(bus: &Bus, topic: Topic) -> Result<Self::Outbox, PipelineError>;
    /// Publishes the output of `frame_id`, whose work started at `start_ns` (`corrupt`: a
    /// broken message instead). `announce` is called with the bytes copied into shared memory
    /// once the output is written and before it is sent (see [`Announce`]).
    fn encode(
        &self,
        out: &Self::Outbox,
        frame_id: u64,
        start_ns: u64,
        corrupt: bool,
        announce: Announce,
    ) -> Result<(), PipelineError>;
}

/// A stage output written as one tensor sample.
pub(crate) trait TensorOutput {
    /// First guess of the sample's size.
    const BYTES: usize;
    /// The sample's tensors.
    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError>;
    /// Fills the loaned sample; returns the bytes copied into it.
    fn write(&self, sample: &mut TensorSampleMut) -> Result<u64, PipelineError>;
}

impl<T: TensorOutput> Encode for T {
    type Outbox = TensorPublisher;

    fn open(bus: &Bus, topic: Topic) -> Result<TensorPublisher, PipelineError> {
        Ok(TensorPublisher::new(bus, topic, T::BYTES)?)
    }

    fn encode(
        &self,
        out: &TensorPublisher,
        fid: u64,
        start: u64,
        corrupt: bool,
        announce: Announce,
    ) -> Result<(), PipelineError> {
        if corrupt {
            announce(&Published::ok(0));
            return send_corrupt(out, fid);
        }
        let mut s = out.loan(fid, &self.specs()?)?;
        s.set_start_ns(start);
        let copied = self.write(&mut s)?;
        announce(&Published::ok(copied));
        s.send()?;
        Ok(())
    }
}

/// The grid `(t, h, w)` as the `image_grid_thw` tensor holds it.
pub(crate) fn grid_tensor(g: [usize; 3]) -> [i64; 3] {
    [g[0] as i64, g[1] as i64, g[2] as i64]
}

/// The tensors of a `pixels` message: the patches `[patches, patch_dim]` and the grid.
pub(crate) fn pixels_specs(patches: usize, patch_dim: usize) -> [TensorSpec; 2] {
    [
        TensorSpec::new("pixel_values", DType::F32, &[patches, patch_dim]),
        TensorSpec::new("image_grid_thw", DType::I64, &[1, 3]),
    ]
}

impl TensorOutput for Preprocessed {
    const BYTES: usize = 4 << 20;

    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError> {
        Ok(pixels_specs(self.num_patches(), self.patch_dim).to_vec())
    }

    fn write(&self, s: &mut TensorSampleMut) -> Result<u64, PipelineError> {
        // The processor writes its own buffer; one copy into shared memory.
        s.tensor_mut::<f32>(0)?.copy_from_slice(&self.pixel_values);
        s.tensor_mut::<i64>(1)?.copy_from_slice(&grid_tensor(self.grid_thw));
        Ok(std::mem::size_of_val(self.pixel_values.as_slice()) as u64)
    }
}

impl TensorOutput for Features {
    const BYTES: usize = 1 << 20;

    fn specs(&self) -> Result<Vec<TensorSpec>, PipelineError> {
        let (n, d) = self.vision.embeds.dims2()?;
        let maps =
            dualpath_qwen3vl::FEATURE_MAP_NAMES.iter().map(|name| TensorSpec::new(name, DType::F32, &[n, d]));
        Ok(maps.chain([TensorSpec::new("image_grid_thw", DType::I64, &[1, 3])]).collect())
    }

    fn write(&self, s: &mut TensorSampleMut) -> Result<u64, PipelineError> {
        let mut copied = 0;
        for (i, t) in self.vision.feature_maps().into_iter().enumerate() {
            // One copy out of candle's storage into the loaned sample.
            copied += copy_tensor_into(t, s.tensor_mut::<f32>(i)?)? as u64;
        }
        s.tensor_mut::<i64>(4)?.copy_from_slice(&grid_tensor(self.grid));
        Ok(copied)
    }
}

/// The arbiter's output: P_complex.
impl Encode for f32 {
    type Outbox = MessagePublisher<PComplex>;

    fn open(bus: &Bus, topic: Topic) -> Result<Self::Outbox, PipelineError> {
        Ok(MessagePublisher::new(bus, topic)?)
    }

    fn encode(
        &self,
        out: &Self::Outbox,
        fid: u64,
        start: u64,
        corrupt: bool,
        announce: Announce,
    ) -> Result<(), PipelineError> {
        let mut msg = PComplex::new(fid, *self, start, monotonic_ns());
        if corrupt {
            msg.version = 99;
        }
        announce(&Published::ok(0));
        out.send(msg)?;
        Ok(())
    }
}

/// Sends a tensor message whose header claims more bytes than its payload holds (`corrupt`).
pub(crate) fn send_corrupt(publisher: &TensorPublisher, frame_id: u64) -> Result<(), PipelineError> {
    let mut s = publisher.loan_raw(256)?;
    *s.header_mut() = TensorHeader {
        magic: dualpath_tensorbus::TENSOR_MAGIC,
        version: dualpath_tensorbus::FORMAT_VERSION,
        header_size: dualpath_tensorbus::HEADER_SIZE,
        frame_id,
        producer_id: publisher.producer_id(),
        stage: publisher.stage().code(),
        tensor_count: 1,
        payload_len: 1 << 20,
        ..TensorHeader::default()
    };
    s.send()?;
    Ok(())
}
