//! Latency recording: an HDR histogram in nanoseconds plus an exact maximum and sum.
//!
//! The crate-private `Recorder` is the one place a latency is turned into numbers; [`LatencyStats`]
//! is what leaves the crate. Percentiles come from the histogram (3 significant digits, so within 0.1%
//! of the true value), while `max_ms` and `mean_ms` are exact: the recorder keeps its own maximum and
//! sum next to the histogram, because a bucketed maximum would report the top of the bucket, not the
//! worst frame.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// Significant decimal digits the histograms keep (relative error at most 10^-3).
pub const SIGNIFICANT_DIGITS: u8 = 3;

/// Latency statistics of one series (a stage, a hop or the end-to-end frame time).
///
/// All times are milliseconds as `f64`, rounded to microsecond resolution (3 decimals).
/// `p50_ms`, `p95_ms` and `p99_ms` come from an HDR histogram with 3 significant digits (relative
/// error at most 0.1%, and never above `max_ms`); `mean_ms` and `max_ms` are exact.
/// A series with no samples has `count == 0` and every time `0.0` (this is also [`Default`]).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LatencyStats {
    /// Number of samples recorded.
    pub count: u64,
    /// Arithmetic mean, exact (from the sum of the samples).
    pub mean_ms: f64,
    /// Median, from the histogram.
    pub p50_ms: f64,
    /// 95th percentile, from the histogram.
    pub p95_ms: f64,
    /// 99th percentile, from the histogram.
    pub p99_ms: f64,
    /// Largest sample, exact.
    pub max_ms: f64,
}

/// Nanoseconds to milliseconds, rounded to whole microseconds.
pub(crate) fn ns_to_ms(ns: f64) -> f64 {
    (ns / 1_000.0).round() / 1_000.0
}

/// One latency series: auto-resizing HDR histogram in ns, with exact max and sum alongside.
#[derive(Debug, Clone)]
pub(crate) struct Recorder {
    hist: Histogram<u64>,
    max_ns: u64,
    sum_ns: u128,
}

impl Recorder {
    /// An empty series.
    pub(crate) fn new() -> Recorder {
        // `Histogram::new` auto-resizes; 3 significant digits is always a valid precision.
        let hist = Histogram::new(SIGNIFICANT_DIGITS).expect("3 significant digits is a valid precision");
        Recorder { hist, max_ns: 0, sum_ns: 0 }
    }

    /// Records one sample; values are clamped to at least 1 ns (the histogram cannot hold 0).
    pub(crate) fn record(&mut self, ns: u64) {
        let ns = ns.max(1);
        if let Err(err) = self.hist.record(ns) {
            // Only possible where usize cannot index the resized histogram (32-bit, absurd values).
            tracing::warn!(ns, %err, "latency beyond the histogram's range; clamped");
            self.hist.saturating_record(ns);
        }
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Number of samples.
    pub(crate) fn count(&self) -> u64 {
        self.hist.len()
    }

    /// The statistics of the series (all zero when empty).
    pub(crate) fn stats(&self) -> LatencyStats {
        let count = self.count();
        if count == 0 {
            return LatencyStats::default();
        }
        // The histogram reports the top of a sample's bucket: never let that exceed the true max.
        let pct = |q: f64| ns_to_ms(self.hist.value_at_quantile(q).min(self.max_ns) as f64);
        LatencyStats {
            count,
            mean_ms: ns_to_ms(self.sum_ns as f64 / count as f64),
            p50_ms: pct(0.50),
            p95_ms: pct(0.95),
            p99_ms: pct(0.99),
            max_ms: ns_to_ms(self.max_ns as f64),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn within(actual: f64, expected: f64, rel: f64) -> bool {
        (actual - expected).abs() <= expected * rel
    }

    #[test]
    fn percentiles_of_1_to_1000_ms_are_within_a_tenth_of_a_percent() {
        let mut r = Recorder::new();
        // Recorded in a scrambled order: percentiles must not depend on it.
        for i in 0..1000u64 {
            r.record(((i * 7919) % 1000 + 1) * MS);
        }
        let s = r.stats();
        assert_eq!(s.count, 1000);
        assert!(within(s.p50_ms, 500.0, 1e-3), "p50 {}", s.p50_ms);
        assert!(within(s.p95_ms, 950.0, 1e-3), "p95 {}", s.p95_ms);
        assert!(within(s.p99_ms, 990.0, 1e-3), "p99 {}", s.p99_ms);
        assert_eq!(s.max_ms, 1000.0);
        assert_eq!(s.mean_ms, 500.5);
    }

    #[test]
    fn max_is_exact_not_the_top_of_its_bucket() {
        let mut r = Recorder::new();
        // 123.456789 ms: its bucket at 3 significant digits is about 65 µs wide.
        r.record(123_456_789);
        r.record(1_000);
        let s = r.stats();
        assert_eq!(s.max_ms, 123.457);
        // p99 would be the top of the bucket; it is clamped to the exact max.
        assert!(s.p99_ms <= s.max_ms);
        assert!(within(s.p99_ms, 123.457, 1e-3));
    }

    #[test]
    fn empty_series_is_all_zero() {
        let s = Recorder::new().stats();
        assert_eq!(s, LatencyStats::default());
        assert_eq!(s.count, 0);
        assert_eq!((s.mean_ms, s.p50_ms, s.p95_ms, s.p99_ms, s.max_ms), (0.0, 0.0, 0.0, 0.0, 0.0));
    }

    #[test]
    fn zero_is_clamped_to_one_nanosecond_and_huge_values_resize() {
        let mut r = Recorder::new();
        r.record(0);
        assert_eq!(r.count(), 1);
        // An hour: far past the initial range, the histogram grows.
        r.record(3_600_000 * MS);
        let s = r.stats();
        assert_eq!(s.count, 2);
        assert_eq!(s.max_ms, 3_600_000.0);
        assert_eq!(s.p50_ms, 0.0, "1 ns rounds to 0.000 ms");
    }

    #[test]
    fn milliseconds_have_microsecond_resolution() {
        assert_eq!(ns_to_ms(1_234_567.0), 1.235);
        assert_eq!(ns_to_ms(499.0), 0.0);
        assert_eq!(ns_to_ms(500.0), 0.001);
    }
}
