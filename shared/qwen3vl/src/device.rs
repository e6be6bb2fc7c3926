//! Where the models run and in what precision: `[compute] device`, `dtype` and
//! `text_weights`, parsed here and opened here, so every stage process and every command of
//! the CLI reads them the same way and fails the same way.
//!
//! A CUDA build (`--features cuda`, scripts/build-cuda.sh) loads the CUDA libraries when a
//! device is opened, not when the program starts: the same binary runs `device = "cpu"` on
//! a machine without a GPU. Opening `cuda` there fails with an error that names the missing
//! library or device, before any model is loaded.

use std::fmt;
use std::str::FromStr;

use candle_core::{DType, Device};

use crate::Error;

/// One spelling per variant of a setting, in one table: parsing, printing, serde and the
/// error's list of choices all come from it, so they cannot drift apart.
macro_rules! spellings {
    ($ty:ident, $key:literal, { $($variant:ident => $text:literal),+ $(,)? }) => {
        impl $ty {
            /// Every spelling the setting accepts, in order.
            pub const SPELLINGS: &'static [&'static str] = &[$($text),+];
        }

        impl FromStr for $ty {
            type Err = Error;

            fn from_str(s: &str) -> Result<Self, Error> {
                match s {
                    $($text => Ok(Self::$variant),)+
                    _ => Err(Error::Config(format!("{} \"{s}\" is not {}", $key, choices(Self::SPELLINGS)))),
                }
            }
        }

        impl TryFrom<String> for $ty {
            type Error = Error;

            fn try_from(s: String) -> Result<Self, Error> {
                s.parse()
            }
        }

        impl fmt::Display for $ty {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(match self {
                    $(Self::$variant => $text),+
                })
            }
        }
    };
}

/// `"a"`, `"a" or "b"`, `"a", "b" or "c"`.
fn choices(spellings: &[&str]) -> String {
    let quoted: Vec<String> = spellings.iter().map(|s| format!("\"{s}\"")).collect();
    match quoted.split_last() {
        Some((last, [])) => last.clone(),
        Some((last, rest)) => format!("{} or {last}", rest.join(", ")),
        None => String::new(),
    }
}

/// `[compute] device`: the CPU, or one CUDA device by its ordinal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum DeviceSpec {
    /// The CPU (f32 through the crate's own kernels).
    #[default]
    Cpu,
    /// CUDA device `N` (`"cuda"` is `"cuda:0"`).
    Cuda(usize),
}

impl TryFrom<String> for DeviceSpec {
    type Error = Error;

    fn try_from(s: String) -> Result<Self, Error> {
        s.parse()
    }
}

impl FromStr for DeviceSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(Self::Cuda(n)),
                _ => Err(Error::Config(format!(
                    "device \"{s}\" is not \"cpu\", \"cuda\" or \"cuda:N\" (N a device ordinal)"
                ))),
            },
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// The libraries candle's CUDA backend loads when it opens a device, in the order it needs
/// them, with what each one is. Each is found under the names the loader tries
/// (`libNAME.so`, then the versioned ones).
#[cfg(feature = "cuda")]
const CUDA_LIBRARIES: [(&str, &str); 4] = [
    ("cuda", "the NVIDIA driver's CUDA library: is an NVIDIA driver (R580 or newer) installed?"),
    ("cublas", "cuBLAS 13: install the nvidia-cublas wheel or a CUDA 13 toolkit, or add its lib folder to LD_LIBRARY_PATH"),
    ("cublasLt", "cuBLASLt 13, shipped with cuBLAS"),
    ("curand", "cuRAND 10: install the nvidia-curand wheel or a CUDA 13 toolkit"),
];

impl DeviceSpec {
    /// Whether this is a GPU.
    pub fn is_cuda(&self) -> bool {
        matches!(self, Self::Cuda(_))
    }

    /// Opens the device. A CUDA device needs a binary built with the `cuda` feature, the
    /// CUDA libraries on the loader's path and the device itself; each missing piece is an
    /// [`Error::Device`] that names it.
    pub fn open(&self) -> Result<Device, Error> {
        match *self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(ordinal) => open_cuda(ordinal),
        }
    }
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(ordinal: usize) -> Result<Device, Error> {
    Err(Error::Device(format!(
        "device \"cuda:{ordinal}\": this binary is built without CUDA; build it with \
         scripts/build-cuda.sh (cargo's `cuda` feature), or set [compute] device = \"cpu\""
    )))
}

#[cfg(feature = "cuda")]
fn open_cuda(ordinal: usize) -> Result<Device, Error> {
    for (name, what) in CUDA_LIBRARIES {
        if !library_loads(name) {
            return Err(Error::Device(format!(
                "device \"cuda:{ordinal}\": lib{name}.so (or a versioned lib{name}.so.N) is not on the \
                 library path: {what}; set [compute] device = \"cpu\" to run without it"
            )));
        }
    }
    // The loader resolves each library's symbols on first use and panics where one is
    // missing (a driver older than the toolkit): caught here, it is an error like the others.
    match std::panic::catch_unwind(|| Device::new_cuda(ordinal)) {
        Ok(Ok(device)) => Ok(device),
        Ok(Err(e)) => Err(Error::Device(format!("device \"cuda:{ordinal}\": {e}"))),
        Err(panic) => {
            let why = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("the CUDA library panicked");
            Err(Error::Device(format!("device \"cuda:{ordinal}\": {why}")))
        }
    }
}

/// Whether `libNAME.so` or one of its versioned names loads, as candle's loader will try.
#[cfg(feature = "cuda")]
fn library_loads(name: &str) -> bool {
    ["", ".13", ".12", ".11", ".10", ".9", ".1"].iter().any(|suffix| {
        let file = std::ffi::CString::new(format!("lib{name}.so{suffix}")).expect("no NUL in a library name");
        // SAFETY: dlopen with a NUL-terminated name; the handle is kept (never closed), as
        // the CUDA backend opens the same library again and keeps it for the process's life.
        !unsafe { libc::dlopen(file.as_ptr(), libc::RTLD_LAZY | libc::RTLD_LOCAL) }.is_null()
    })
}

/// `[compute] dtype`: the precision of the models' weights and activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum Precision {
    /// f32: the CPU's own kernels, and the reference every other setting is held to.
    #[default]
    F32,
    /// bfloat16: what a 4B deployment runs on a GPU.
    Bf16,
    /// IEEE half precision.
    F16,
}

impl Precision {
    /// The candle dtype.
    pub fn dtype(&self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 => DType::BF16,
            Self::F16 => DType::F16,
        }
    }
}

spellings!(Precision, "dtype", { F32 => "f32", Bf16 => "bf16", F16 => "f16" });

/// `[compute] text_weights`: how the text decoder's linear layers (attention, MLP and the
/// LM head) hold their weights. Decoding one token reads every weight once, so it is bound
/// by memory bandwidth; block-quantized weights read 3.8x (q8_0) or 7.1x (q4k) fewer bytes
/// than f32. Activations stay in the [`Precision`] of the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum TextWeights {
    /// As loaded, in the model's dtype.
    #[default]
    Dense,
    /// ggml's Q8_0: blocks of 32 weights, 8-bit, one f16 scale (8.5 bits a weight).
    Q8_0,
    /// ggml's Q4_K: super-blocks of 256 weights, 4-bit with 6-bit scales (4.5 bits a weight).
    Q4K,
}

impl TextWeights {
    /// The ggml block type, or `None` for dense weights.
    pub fn ggml(&self) -> Option<candle_core::quantized::GgmlDType> {
        match self {
            Self::Dense => None,
            Self::Q8_0 => Some(candle_core::quantized::GgmlDType::Q8_0),
            Self::Q4K => Some(candle_core::quantized::GgmlDType::Q4K),
        }
    }
}

spellings!(TextWeights, "text_weights", { Dense => "dense", Q8_0 => "q8_0", Q4K => "q4k" });

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_print_back() {
        for (s, d) in
            [("cpu", DeviceSpec::Cpu), ("cuda:0", DeviceSpec::Cuda(0)), ("cuda:3", DeviceSpec::Cuda(3))]
        {
            assert_eq!(s.parse::<DeviceSpec>().unwrap(), d);
            assert_eq!(d.to_string(), s);
        }
        assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
    }

    #[test]
    fn bad_device_names_say_what_is_allowed() {
        for s in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", ""] {
            let e = s.parse::<DeviceSpec>().unwrap_err().to_string();
            assert!(e.contains(&format!("\"{s}\"")) && e.contains("cuda:N"), "{s}: {e}");
        }
    }

    #[test]
    fn the_cpu_always_opens() {
        assert!(DeviceSpec::Cpu.open().unwrap().is_cpu());
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_names_the_build() {
        let e = DeviceSpec::Cuda(1).open().unwrap_err().to_string();
        assert!(
            e.contains("cuda:1") && e.contains("built without CUDA") && e.contains("build-cuda.sh"),
            "{e}"
        );
    }

    #[test]
    fn precisions_and_weight_formats_parse() {
        assert_eq!("bf16".parse::<Precision>().unwrap().dtype(), DType::BF16);
        assert_eq!("f16".parse::<Precision>().unwrap().dtype(), DType::F16);
        assert!("fp32".parse::<Precision>().unwrap_err().to_string().contains("\"fp32\""));
        assert_eq!("q8_0".parse::<TextWeights>().unwrap(), TextWeights::Q8_0);
        assert_eq!(TextWeights::Q4K.to_string(), "q4k");
        assert!("int8".parse::<TextWeights>().unwrap_err().to_string().contains("q4k"));
    }
}
