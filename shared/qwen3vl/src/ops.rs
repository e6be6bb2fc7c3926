//! Element-wise activations with a fast CPU path.
//!
//! candle 0.11's CPU unary kernels for `gelu` (tanh form) and `silu` cost ~20-50 ns an
//! element, which made GELU the largest single cost of the vision tower; here the f32
//! CPU case runs the same formulas over plain slices on the candle thread count, and
//! every other device/dtype keeps candle's kernels.

use candle_core::{DType, Device, Tensor};

fn map_f32_cpu(x: &Tensor, f: fn(f32) -> f32) -> candle_core::Result<Option<Tensor>> {
    if !matches!(x.device(), Device::Cpu) || x.dtype() != DType::F32 {
        return Ok(None);
    }
    let mut v: Vec<f32> = x.flatten_all()?.to_vec1()?;
    let threads = candle_core::utils::get_num_threads().max(1);
    // Below ~64k elements a thread costs more than it saves.
    let chunk = v.len().div_ceil(threads).max(65536);
    if v.len() <= chunk {
        // One chunk: no thread at all (a decode step's activations are a few hundred values,
        // and spawning per call cost more than the whole op).
        v.iter_mut().for_each(|e| *e = f(*e));
    } else {
        std::thread::scope(|s| {
            let mut parts = v.chunks_mut(chunk);
            let first = parts.next().expect("non-empty");
            for part in parts {
                s.spawn(move || part.iter_mut().for_each(|e| *e = f(*e)));
            }
            first.iter_mut().for_each(|e| *e = f(*e));
        });
    }
    Ok(Some(Tensor::from_vec(v, x.shape(), x.device())?))
}

/// tanh as a [13/6] rational function (Eigen's `generic_fast_tanh_float`, a few ulp
/// from the exact value): libm's `tanhf` costs ~45 ns here, which dominated the
/// vision MLP; this form is branch-free and vectorizes.
#[allow(clippy::excessive_precision)]
pub(crate) fn fast_tanh(x: f32) -> f32 {
    const A1: f32 = 4.893_524_558_917_86e-3;
    const A3: f32 = 6.372_619_288_754_36e-4;
    const A5: f32 = 1.485_722_357_179_79e-5;
    const A7: f32 = 5.122_297_090_371_14e-8;
    const A9: f32 = -8.604_671_522_137_35e-11;
    const A11: f32 = 2.000_187_904_824_77e-13;
    const A13: f32 = -2.760_768_477_423_55e-16;
    const B0: f32 = 4.893_525_185_543_85e-3;
    const B2: f32 = 2.268_434_632_439_00e-3;
    const B4: f32 = 1.185_347_056_866_54e-4;
    const B6: f32 = 1.198_258_394_667_02e-6;
    let c = x.clamp(-7.905_311, 7.905_311);
    let x2 = c * c;
    let mut p = x2 * A13 + A11;
    p = x2 * p + A9;
    p = x2 * p + A7;
    p = x2 * p + A5;
    p = x2 * p + A3;
    p = x2 * p + A1;
    p *= c;
    let mut q = x2 * B6 + B4;
    q = x2 * q + B2;
    q = x2 * q + B0;
    // Tiny inputs: tanh(x) = x to f32 precision.
    if x.abs() < 4e-4 {
        x
    } else {
        p / q
    }
}

/// torch's `gelu(approximate="tanh")`: 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))).
pub(crate) fn gelu_tanh(x: &Tensor) -> candle_core::Result<Tensor> {
    fn f(x: f32) -> f32 {
        const K: f32 = 0.797_884_6; // sqrt(2 / pi)
        0.5 * x * (1.0 + fast_tanh(K * (x + 0.044_715 * x * x * x)))
    }
    match map_f32_cpu(x, f)? {
        Some(t) => Ok(t),
        None => x.gelu(),
    }
}

/// SiLU: x / (1 + exp(-x)).
pub(crate) fn silu(x: &Tensor) -> candle_core::Result<Tensor> {
    fn f(x: f32) -> f32 {
        x / (1.0 + (-x).exp())
    }
    match map_f32_cpu(x, f)? {
        Some(t) => Ok(t),
        None => x.silu(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_tanh_is_within_a_few_ulp() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let e = (fast_tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(e);
        }
        assert!(worst < 1e-6, "max abs error {worst}");
        assert_eq!(fast_tanh(100.0), fast_tanh(7.905_311));
        assert!((fast_tanh(-100.0) + 1.0).abs() < 1e-6);
    }

    #[test]
    fn fast_paths_match_candle_kernels() {
        let x = Tensor::randn(0f32, 3.0, (300, 700), &Device::Cpu).unwrap();
        for (ours, theirs) in
            [(gelu_tanh(&x).unwrap(), x.gelu().unwrap()), (silu(&x).unwrap(), x.silu().unwrap())]
        {
            let d: f32 = (ours - theirs).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
            assert!(d < 1e-5, "max diff {d}");
        }
    }
}
