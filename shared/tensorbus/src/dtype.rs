//! Element types of tensors: the header's dtype code and the Rust types a tensor can be
//! viewed as in place.

/// Declares the dtypes from one table: each variant's wire code, its size in bytes and the
/// Rust type it is viewed as (when it has one), so the three cannot drift apart. Makes the
/// [`DType`] enum (through `wire_codes!`), [`DType::size`] and the [`Element`] impls.
macro_rules! dtypes {
    ($( $(#[$doc:meta])* $variant:ident = $code:literal, $size:literal bytes $(, as $rust:ty)?; )+) => {
        wire_codes! {
            /// Element type of a tensor. Stored in the header as its `u32` code.
            #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
            pub enum DType { $( $(#[$doc])* $variant = $code, )+ }
        }

        impl DType {
            /// Bytes per element.
            pub const fn size(self) -> usize {
                match self {
                    $( DType::$variant => $size, )+
                }
            }
        }

        $( $(
            // SAFETY: a primitive number type of `$size` bytes: alignment <= its size, no
            // padding, every bit pattern a valid value, no drop glue.
            unsafe impl Element for $rust {
                const DTYPE: DType = DType::$variant;
            }
        )? )+
    };
}

dtypes! {
    /// IEEE-754 binary32.
    F32 = 1, 4 bytes, as f32;
    /// bfloat16 (stored as raw `u16`; no in-place view).
    BF16 = 2, 2 bytes;
    /// IEEE-754 binary16 (stored as raw `u16`; no in-place view).
    F16 = 3, 2 bytes;
    /// IEEE-754 binary64.
    F64 = 4, 8 bytes, as f64;
    /// Signed 64-bit integer.
    I64 = 5, 8 bytes, as i64;
    /// Signed 32-bit integer.
    I32 = 6, 4 bytes, as i32;
    /// Unsigned byte.
    U8 = 7, 1 bytes, as u8;
    /// Unsigned 32-bit integer.
    U32 = 8, 4 bytes, as u32;
}

impl DType {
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
