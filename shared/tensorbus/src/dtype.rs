//! Element types of tensors: the header's dtype code and the Rust types a tensor can be
//! viewed as in place.

wire_codes! {
    /// Element type of a tensor. Stored in the header as its `u32` code.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum DType {
        /// IEEE-754 binary32.
        F32 = 1,
        /// bfloat16 (stored as raw `u16`).
        BF16 = 2,
        /// IEEE-754 binary16 (stored as raw `u16`).
        F16 = 3,
        /// IEEE-754 binary64.
        F64 = 4,
        /// Signed 64-bit integer.
        I64 = 5,
        /// Signed 32-bit integer.
        I32 = 6,
        /// Unsigned byte.
        U8 = 7,
        /// Unsigned 32-bit integer.
        U32 = 8,
    }
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::U8 => 1,
            DType::BF16 | DType::F16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F64 | DType::I64 => 8,
        }
    }

    /// Required alignment of the element type (equal to its size for all supported types).
    pub const fn align(self) -> usize {
        self.size()
    }
}

/// An element type that a tensor can be viewed as in place.
///
/// # Safety
///
/// Implementors must be plain-old-data: every bit pattern of `size_of::<Self>()` bytes is a
/// valid value, no padding, no drop glue, and `align_of::<Self>() <= DTYPE.align()`.
pub unsafe trait Element: Copy + 'static {
    /// The dtype code this Rust type corresponds to.
    const DTYPE: DType;
}

/// Implements [`Element`] for plain-old-data types.
macro_rules! elements {
    ($($t:ty => $d:ident),+ $(,)?) => {
        $(
            // SAFETY: a primitive number type: size = its dtype's size, alignment <= that, no
            // padding, every bit pattern a valid value, no drop glue.
            unsafe impl Element for $t {
                const DTYPE: DType = DType::$d;
            }
        )+
    };
}

elements!(f32 => F32, f64 => F64, i64 => I64, i32 => I32, u32 => U32, u8 => U8);
