//! The `#[repr(C)]` tensor header every tensor message carries as its iceoryx2 user header,
//! and the validation every reader runs against the payload before touching it.
//!
//! # Layout (format version 2: version 1 plus the trailing `mac`)
//!
//! A tensor message is one iceoryx2 sample: `[u8]` payload + [`TensorHeader`] user header.
//! The payload holds up to [`MAX_TENSORS`] tensors back to back, each starting at an offset
//! that is a multiple of [`TENSOR_ALIGN`] (64) bytes from the payload start; gaps between
//! tensors are padding. The payload ends exactly where the last tensor ends.
//!
//! [`TensorHeader`] is `#[repr(C)]` with `align(64)` and a size that is a multiple of 64, so
//! iceoryx2's chunk layout (chunk aligned to the largest alignment, user header aligned, then
//! the `u8` payload right after it) puts the payload start on a 64-byte boundary; publishers
//! check this on every loan and readers check every tensor's address against its dtype's
//! alignment, so a layout surprise is an error, never a misaligned `&[f32]`. Shared-memory
//! segments are mapped at page-aligned addresses in every process, so an alignment that holds
//! in the producer holds in every consumer.
//!
//! # Versioning
//!
//! `magic` identifies the format, `version` its revision ([`FORMAT_VERSION`]), `header_size`
//! the `size_of::<TensorHeader>()` the producer was built with. The iceoryx2 type name of the
//! header carries the version too (`dualpath.TensorHeader.v2`), so a process built with an
//! incompatible layout cannot even open the service. A change of any field's meaning or
//! position bumps the version and the type name.

use iceoryx2::prelude::ZeroCopySend;

use crate::auth::{mac_fields, MacFields, MacInput, RunKey, MAC_LEN};
pub use crate::dtype::{DType, Element};
use crate::error::RejectedMessage;

/// `b"DPTB"` (dualpath tensor bus), little-endian.
pub const TENSOR_MAGIC: u32 = u32::from_le_bytes(*b"DPTB");
/// The header format revision this crate writes and reads.
pub const FORMAT_VERSION: u16 = 2;
/// Capacity of the per-message tensor table (the encoder needs 4: embeddings + 3 DeepStack
/// levels; preprocess needs 2: pixel patches + grid).
pub const MAX_TENSORS: usize = 8;
/// Capacity of the shape array.
pub const MAX_RANK: usize = 6;
/// Every tensor starts at a multiple of this many bytes from the payload start.
pub const TENSOR_ALIGN: usize = 64;
/// Bytes of a tensor's role name (ASCII, NUL padded).
pub const NAME_LEN: usize = 16;

/// One entry of the tensor table: where a tensor lies in the payload and what it is.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("dualpath.TensorDesc.v1")]
pub struct TensorDesc {
    /// Role name, ASCII, NUL padded (e.g. `embeds`, `deepstack0`). Informational.
    pub name: [u8; NAME_LEN],
    /// [`DType`] code.
    pub dtype: u32,
    /// Number of used entries of `shape` (1..=[`MAX_RANK`]).
    pub rank: u32,
    /// Shape, outermost first; entries at and beyond `rank` are 0.
    pub shape: [u64; MAX_RANK],
    /// Byte offset of the first element from the payload start (multiple of [`TENSOR_ALIGN`]).
    pub offset: u64,
    /// Byte length (= shape product x dtype size).
    pub byte_len: u64,
}

impl TensorDesc {
    /// The role name as text (up to the first NUL; lossy for non-UTF-8 bytes).
    pub fn name(&self) -> String {
        let end = self.name.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
        String::from_utf8_lossy(&self.name[..end]).into_owned()
    }

    /// The used part of the shape (`rank` entries; clamped to [`MAX_RANK`]).
    pub fn dims(&self) -> &[u64] {
        &self.shape[..(self.rank as usize).min(MAX_RANK)]
    }

    /// The dtype, if the code is known.
    pub fn dtype(&self) -> Option<DType> {
        DType::from_code(self.dtype)
    }
}

/// The fixed header of every tensor message (iceoryx2 user header).
///
/// Field order is chosen so there is no implicit padding before `tensors`; the struct is
/// 64-byte aligned (see the module doc for why).
#[repr(C)]
#[repr(align(64))]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("dualpath.TensorHeader.v2")]
pub struct TensorHeader {
    /// [`TENSOR_MAGIC`].
    pub magic: u32,
    /// [`FORMAT_VERSION`].
    pub version: u16,
    /// `size_of::<TensorHeader>()` of the producer's build.
    pub header_size: u16,
    /// Pipeline frame id (the input-order index of the frame).
    pub frame_id: u64,
    /// Producer id: derived from the sending iceoryx2 publisher's unique id, so a restarted
    /// stage is a new producer (readers track frame-id monotonicity per producer).
    pub producer_id: u64,
    /// Per-producer message counter, starting at 0 (gaps show dropped messages).
    pub sequence: u64,
    /// [`crate::StageId`] code of the producing stage.
    pub stage: u32,
    /// Number of used entries of `tensors` (1..=[`MAX_TENSORS`]).
    pub tensor_count: u32,
    /// Total payload bytes (= end of the last tensor).
    pub payload_len: u64,
    /// CLOCK_MONOTONIC ns when the producer started working on this frame.
    pub start_ns: u64,
    /// CLOCK_MONOTONIC ns when the producer finished writing the payload (set at send).
    pub end_ns: u64,
    /// Reserved, written as 0.
    pub reserved: u64,
    /// The tensor table; entries at and beyond `tensor_count` are all-zero.
    pub tensors: [TensorDesc; MAX_TENSORS],
    /// MAC of every field above under the run key (zero on an unkeyed bus).
    pub mac: [u8; MAC_LEN],
}

mac_fields!(TensorDesc { name, dtype, rank, shape, offset, byte_len });

impl<const N: usize> MacFields for [TensorDesc; N] {
    fn feed(&self, m: &mut MacInput<'_>) {
        for t in self {
            t.feed(m);
        }
    }
}

// Every field but `mac` itself.
mac_fields!(TensorHeader {
    magic,
    version,
    header_size,
    frame_id,
    producer_id,
    sequence,
    stage,
    tensor_count,
    payload_len,
    start_ns,
    end_ns,
    reserved,
    tensors
});

impl TensorHeader {
    /// The header laid out at the start of `bytes` (any bit pattern is a header; validity is
    /// [`validate`]'s to judge), or `None` when `bytes` is shorter than [`HEADER_SIZE`]. For
    /// readers of raw bytes: fuzzing, a C producer's buffer.
    pub fn from_bytes(bytes: &[u8]) -> Option<TensorHeader> {
        if bytes.len() < core::mem::size_of::<TensorHeader>() {
            return None;
        }
        // SAFETY: the length was checked; the read is unaligned; every field is an integer or
        // an array of integers, for which every bit pattern is a value.
        Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<TensorHeader>()) })
    }

    /// Sets `mac` to the MAC of the other fields under `key`.
    pub fn sign(&mut self, key: &RunKey) {
        self.mac = key.sign(self);
    }

    /// Checks `mac` under `key`.
    pub fn verify(&self, key: &RunKey) -> Result<(), RejectedMessage> {
        key.verify(self, &self.mac)
    }
}

const _: () = assert!(core::mem::size_of::<TensorHeader>().is_multiple_of(TENSOR_ALIGN));
const _: () = assert!(core::mem::align_of::<TensorHeader>() == TENSOR_ALIGN);
const _: () = assert!(core::mem::size_of::<TensorHeader>() <= u16::MAX as usize);

/// `size_of::<TensorHeader>()` as written into `header_size`.
pub const HEADER_SIZE: u16 = core::mem::size_of::<TensorHeader>() as u16;

impl Default for TensorHeader {
    /// A header with magic, version and size filled and everything else zero.
    fn default() -> Self {
        TensorHeader {
            magic: TENSOR_MAGIC,
            version: FORMAT_VERSION,
            header_size: HEADER_SIZE,
            frame_id: 0,
            producer_id: 0,
            sequence: 0,
            stage: 0,
            tensor_count: 0,
            payload_len: 0,
            start_ns: 0,
            end_ns: 0,
            reserved: 0,
            tensors: [TensorDesc::default(); MAX_TENSORS],
            mac: [0; MAC_LEN],
        }
    }
}

/// What a producer wants to send: one entry per tensor, in payload order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorSpec {
    /// Role name (at most [`NAME_LEN`] ASCII bytes).
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape (1..=[`MAX_RANK`] dimensions).
    pub shape: Vec<usize>,
}

impl TensorSpec {
    /// A tensor spec.
    pub fn new(name: &str, dtype: DType, shape: &[usize]) -> Self {
        TensorSpec { name: name.to_owned(), dtype, shape: shape.to_vec() }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Rounds `v` up to a multiple of [`TENSOR_ALIGN`].
pub const fn align_up(v: usize) -> usize {
    v.div_ceil(TENSOR_ALIGN) * TENSOR_ALIGN
}

/// Computes the tensor table and total payload length for `specs` (offsets 64-aligned,
/// payload ending at the last tensor's end).
pub fn layout(specs: &[TensorSpec]) -> Result<([TensorDesc; MAX_TENSORS], usize, u32), String> {
    if specs.is_empty() || specs.len() > MAX_TENSORS {
        return Err(format!("{} tensors, the header holds 1..={MAX_TENSORS}", specs.len()));
    }
    let mut table = [TensorDesc::default(); MAX_TENSORS];
    let mut cursor = 0usize;
    for (i, spec) in specs.iter().enumerate() {
        if spec.shape.is_empty() || spec.shape.len() > MAX_RANK {
            return Err(format!(
                "tensor {i} ({}) has rank {}, the header holds 1..={MAX_RANK}",
                spec.name,
                spec.shape.len()
            ));
        }
        if !spec.name.is_ascii() || spec.name.len() > NAME_LEN {
            return Err(format!("tensor {i} name {:?} is not ASCII of at most {NAME_LEN} bytes", spec.name));
        }
        let bytes = spec
            .shape
            .iter()
            .try_fold(spec.dtype.size(), |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("tensor {i} ({}) size overflows", spec.name))?;
        let offset = align_up(cursor);
        let desc = &mut table[i];
        desc.name[..spec.name.len()].copy_from_slice(spec.name.as_bytes());
        desc.dtype = spec.dtype.code();
        desc.rank = spec.shape.len() as u32;
        for (axis, &d) in spec.shape.iter().enumerate() {
            desc.shape[axis] = d as u64;
        }
        desc.offset = offset as u64;
        desc.byte_len = bytes as u64;
        cursor = offset.checked_add(bytes).ok_or_else(|| format!("payload size overflows at tensor {i}"))?;
    }
    Ok((table, cursor, specs.len() as u32))
}

/// Checks a header against the payload it came with: magic, version, header size, tensor
/// count, and per tensor dtype, rank, canonical shape, shape product x dtype size == byte
/// length, offset alignment, ordering, bounds, the payload length, the data addresses'
/// alignment in this process, the unused table entries and the timestamps.
///
/// Frame-id monotonicity and the producer id need state and the sample origin; the
/// subscriber checks them after this.
pub fn validate(header: &TensorHeader, payload: &[u8]) -> Result<(), RejectedMessage> {
    if header.magic != TENSOR_MAGIC {
        return Err(RejectedMessage::BadMagic { found: header.magic, expected: TENSOR_MAGIC });
    }
    if header.version != FORMAT_VERSION {
        return Err(RejectedMessage::UnsupportedVersion { found: header.version, supported: FORMAT_VERSION });
    }
    if header.header_size != HEADER_SIZE {
        return Err(RejectedMessage::HeaderSizeMismatch { found: header.header_size, expected: HEADER_SIZE });
    }
    let count = header.tensor_count;
    if count == 0 || count as usize > MAX_TENSORS {
        return Err(RejectedMessage::BadTensorCount { found: count, max: MAX_TENSORS as u32 });
    }
    let payload_len = payload.len() as u64;
    let base = payload.as_ptr() as usize;
    let mut prev_end = 0u64;
    for (index, desc) in header.tensors[..count as usize].iter().enumerate() {
        let dtype =
            DType::from_code(desc.dtype).ok_or(RejectedMessage::UnknownDType { index, code: desc.dtype })?;
        if desc.rank == 0 || desc.rank as usize > MAX_RANK {
            return Err(RejectedMessage::BadRank { index, rank: desc.rank, max: MAX_RANK as u32 });
        }
        let rank = desc.rank as usize;
        if let Some((axis, &value)) = desc.shape.iter().enumerate().skip(rank).find(|(_, &v)| v != 0) {
            return Err(RejectedMessage::ShapeBeyondRank { index, axis, rank: desc.rank, value });
        }
        let expected = desc.shape[..rank]
            .iter()
            .try_fold(dtype.size() as u64, |acc, &d| acc.checked_mul(d))
            .ok_or(RejectedMessage::ShapeOverflow { index })?;
        if expected != desc.byte_len {
            return Err(RejectedMessage::ShapeLengthMismatch {
                index,
                shape: desc.shape[..rank].to_vec(),
                dtype_size: dtype.size(),
                expected,
                byte_len: desc.byte_len,
            });
        }
        if desc.offset % TENSOR_ALIGN as u64 != 0 {
            return Err(RejectedMessage::MisalignedOffset {
                index,
                offset: desc.offset,
                align: TENSOR_ALIGN,
            });
        }
        if desc.offset < prev_end {
            return Err(RejectedMessage::Overlap { index, offset: desc.offset, prev_end });
        }
        let end = desc.offset.checked_add(desc.byte_len).ok_or(RejectedMessage::ShapeOverflow { index })?;
        if end > payload_len {
            return Err(RejectedMessage::OutOfBounds { index, offset: desc.offset, end, payload_len });
        }
        // In bounds, so the offset fits usize.
        let addr = base.wrapping_add(desc.offset as usize);
        if !addr.is_multiple_of(dtype.align()) {
            return Err(RejectedMessage::MisalignedData { index, addr, align: dtype.align() });
        }
        prev_end = end;
    }
    if header.payload_len != payload_len || prev_end != payload_len {
        return Err(RejectedMessage::PayloadLengthMismatch {
            header: header.payload_len,
            actual: payload_len,
            tensors_end: prev_end,
        });
    }
    if let Some(index) = (count as usize..MAX_TENSORS).find(|&i| header.tensors[i] != TensorDesc::default()) {
        return Err(RejectedMessage::StaleTableEntry { index });
    }
    if header.end_ns < header.start_ns {
        return Err(RejectedMessage::BadTimestamps { start_ns: header.start_ns, end_ns: header.end_ns });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn specs() -> Vec<TensorSpec> {
        vec![
            TensorSpec::new("embeds", DType::F32, &[3, 5]),
            TensorSpec::new("grid", DType::I64, &[1, 3]),
            TensorSpec::new("mask", DType::U8, &[7]),
        ]
    }

    #[test]
    fn layout_is_aligned_and_tight() {
        let (table, len, count) = layout(&specs()).unwrap();
        assert_eq!(count, 3);
        assert_eq!(table[0].offset, 0);
        assert_eq!(table[0].byte_len, 60);
        assert_eq!(table[1].offset, 64);
        assert_eq!(table[1].byte_len, 24);
        assert_eq!(table[2].offset, 128);
        assert_eq!(len, 135);
        assert_eq!(table[0].name(), "embeds");
        assert_eq!(table[1].dims(), &[1, 3]);
    }

    #[test]
    fn layout_rejects_bad_specs() {
        assert!(layout(&[]).is_err());
        assert!(layout(&[TensorSpec::new("x", DType::F32, &[])]).is_err());
        assert!(layout(&[TensorSpec::new("x", DType::F32, &[1; 7])]).is_err());
        assert!(layout(&[TensorSpec::new("a_name_too_long_x", DType::F32, &[1])]).is_err());
        assert!(layout(&[TensorSpec::new("x", DType::F64, &[usize::MAX, 2])]).is_err());
    }

    #[test]
    fn header_is_64_byte_sized_and_aligned() {
        assert_eq!(core::mem::align_of::<TensorHeader>(), 64);
        assert_eq!(core::mem::size_of::<TensorHeader>() % 64, 0);
        assert_eq!(core::mem::size_of::<TensorDesc>(), 88);
    }

    #[test]
    fn field_offsets_match_docs_transport_md() {
        // Asserts each `field = offset` of struct `$t`.
        macro_rules! offsets {
            ($t:ty: $($field:ident = $at:expr),+) => {
                $(assert_eq!(core::mem::offset_of!($t, $field), $at, stringify!($field));)+
            };
        }
        offsets!(TensorHeader:
            magic = 0, version = 4, header_size = 6, frame_id = 8, producer_id = 16, sequence = 24,
            stage = 32, tensor_count = 36, payload_len = 40, start_ns = 48, end_ns = 56, reserved = 64,
            tensors = 72);
        assert_eq!(HEADER_SIZE, 832);
        offsets!(TensorDesc: dtype = 16, rank = 20, shape = 24, offset = 72, byte_len = 80);
    }

    #[test]
    fn dtype_codes_round_trip() {
        for d in
            [DType::F32, DType::BF16, DType::F16, DType::F64, DType::I64, DType::I32, DType::U8, DType::U32]
        {
            assert_eq!(DType::from_code(d.code()), Some(d));
        }
        assert_eq!(DType::from_code(0), None);
        assert_eq!(DType::from_code(99), None);
    }
}
