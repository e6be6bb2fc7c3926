//! The evaluation metrics of scot.md section 5 and the report of section 7.
//!
//! Decisions where the spec is silent (also in docs/scot.md):
//! - The predicted meta-action is the one of a *whole* output that parses
//!   (fast or slow form). A slow output whose six lines do not all parse has
//!   no action, even if its last line alone would parse: the spec defines an
//!   action only for the two valid forms.
//! - F1_per of a sample whose prediction is a fast output (no S-CoT) is 0,
//!   like an unparseable one.
//! - Latency groups split by the prediction's `route`; predictions whose id
//!   has no label are ignored everywhere, latency included.

use std::collections::HashMap;

use serde::Serialize;

use crate::parse::parse_output;
use crate::perception::{f1_per, PerceptionItems};
use crate::records::{Label, Prediction};
use crate::types::Output;
use crate::validate::validate;
use crate::vocab::{DecodePath, Lateral, Longitudinal};

/// Per-class F1 of the lateral values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LateralF1 {
    /// `straight`
    pub straight: Option<f64>,
    /// `left`
    pub left: Option<f64>,
    /// `right`
    pub right: Option<f64>,
}

/// Per-class F1 of the longitudinal values.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LongitudinalF1 {
    /// `keep`
    pub keep: Option<f64>,
    /// `accelerate`
    pub accelerate: Option<f64>,
    /// `decelerate`
    pub decelerate: Option<f64>,
    /// `stop`
    pub stop: Option<f64>,
}

/// Routing quality: positive = complex, predicted positive = route `slow`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RoutingReport {
    /// F1 of the positive class.
    pub f1: Option<f64>,
    /// FN / (TP + FN).
    pub fnr: Option<f64>,
    /// TP / (TP + FP).
    pub precision: Option<f64>,
    /// TP / (TP + FN).
    pub recall: Option<f64>,
    /// Share of samples routed slow.
    pub slow_share: Option<f64>,
}

/// Latency statistics of one group, in milliseconds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyStats {
    /// Mean.
    pub mean: f64,
    /// Median (linear interpolation between closest ranks).
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
}

impl LatencyStats {
    /// Statistics of `values`; `None` when empty.
    pub fn of(values: &mut [f64]) -> Option<LatencyStats> {
        if values.is_empty() {
            return None;
        }
        values.sort_by(f64::total_cmp);
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        Some(LatencyStats {
            mean,
            p50: percentile(values, 50.0),
            p95: percentile(values, 95.0),
            p99: percentile(values, 99.0),
            max: values[values.len() - 1],
        })
    }
}

/// numpy's default (`linear`) percentile of sorted, non-empty `values`.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let rank = q / 100.0 * (sorted.len() - 1) as f64;
    let lo = rank.floor() as usize;
    let hi = rank.ceil() as usize;
    let frac = rank - lo as f64;
    sorted[lo] + (sorted[hi] - sorted[lo]) * frac
}

/// Latency per path and overall; a group with no samples is `null`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LatencyReport {
    /// Every matched prediction with `latency_ms`.
    pub all: Option<LatencyStats>,
    /// Those routed fast.
    pub fast: Option<LatencyStats>,
    /// Those routed slow.
    pub slow: Option<LatencyStats>,
}

/// The JSON object `dualpath eval` writes (scot.md section 7), keys in order.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// The number of labels.
    pub samples: usize,
    /// Share of samples whose predicted meta-action equals the reference.
    pub planning_accuracy: Option<f64>,
    /// One-vs-rest F1 per lateral value.
    pub lateral_f1: LateralF1,
    /// One-vs-rest F1 per longitudinal value.
    pub longitudinal_f1: LongitudinalF1,
    /// Mean perception F1 over complex samples.
    pub f1_per: Option<f64>,
    /// Passing / complex samples routed slow.
    pub lcs: Option<f64>,
    /// Complex samples with a passing S-CoT / all complex samples.
    pub lcs_strict: Option<f64>,
    /// Routing quality.
    pub routing: RoutingReport,
    /// Latency statistics.
    pub latency_ms: LatencyReport,
    /// Lines skipped in both input files.
    pub skipped_lines: usize,
    /// Labels without a prediction.
    pub missing_predictions: usize,
    /// Predictions whose id has no label.
    pub unknown_ids: usize,
}

/// One-vs-rest counts for one class value.
#[derive(Debug, Clone, Copy, Default)]
struct ClassCounts {
    tp: usize,
    fp: usize,
    fn_: usize,
}

impl ClassCounts {
    fn f1(self) -> Option<f64> {
        let denom = 2 * self.tp + self.fp + self.fn_;
        ratio(2 * self.tp, denom)
    }
}

fn ratio(num: usize, denom: usize) -> Option<f64> {
    (denom > 0).then(|| num as f64 / denom as f64)
}

/// Scores `predictions` against `labels`. Ids are assumed unique within each
/// list (as [`RecordDecoder`](crate::RecordDecoder) guarantees);
/// `skipped_lines` is passed through to the report.
pub fn evaluate(labels: &[Label], predictions: &[Prediction], skipped_lines: usize) -> EvalReport {
    let by_id: HashMap<&str, &Prediction> = predictions.iter().map(|p| (p.id.as_str(), p)).collect();
    let label_ids: std::collections::HashSet<&str> = labels.iter().map(|l| l.id.as_str()).collect();
    let unknown_ids = predictions.iter().filter(|p| !label_ids.contains(p.id.as_str())).count();

    let mut lateral = [ClassCounts::default(); 3];
    let mut longitudinal = [ClassCounts::default(); 4];
    let mut correct = 0usize;
    let mut complex = 0usize;
    let mut f1_per_sum = 0.0;
    let mut complex_slow = 0usize;
    let mut complex_slow_passing = 0usize;
    let mut complex_passing = 0usize;
    let (mut tp, mut fp, mut fn_, mut slow) = (0usize, 0usize, 0usize, 0usize);
    let mut missing = 0usize;
    let (mut lat_all, mut lat_fast, mut lat_slow) = (Vec::new(), Vec::new(), Vec::new());

    for label in labels {
        let prediction = by_id.get(label.id.as_str()).copied();
        if prediction.is_none() {
            missing += 1;
        }
        let route = prediction.map_or(DecodePath::Fast, |p| p.route);
        let output = prediction.and_then(|p| parse_output(&p.output).ok());
        let action = output.as_ref().map(Output::action);

        if action == Some(label.action) {
            correct += 1;
        }
        count_class(&mut lateral, Lateral::index(label.action.lateral), action.map(|a| a.lateral.index()));
        count_class(
            &mut longitudinal,
            Longitudinal::index(label.action.longitudinal),
            action.map(|a| a.longitudinal.index()),
        );

        let passing = output.as_ref().and_then(Output::scot).is_some_and(|s| validate(s).is_empty());
        if route == DecodePath::Slow {
            slow += 1;
        }
        if label.complex {
            complex += 1;
            if let (Some(pred), Some(reference)) =
                (output.as_ref().and_then(Output::scot), label.scot.as_ref())
            {
                f1_per_sum += f1_per(&PerceptionItems::of(pred), &PerceptionItems::of(reference));
            }
            if passing {
                complex_passing += 1;
            }
            match route {
                DecodePath::Slow => {
                    tp += 1;
                    complex_slow += 1;
                    if passing {
                        complex_slow_passing += 1;
                    }
                }
                DecodePath::Fast => fn_ += 1,
            }
        } else if route == DecodePath::Slow {
            fp += 1;
        }

        if let Some(ms) = prediction.and_then(|p| p.latency_ms) {
            lat_all.push(ms);
            match route {
                DecodePath::Fast => lat_fast.push(ms),
                DecodePath::Slow => lat_slow.push(ms),
            }
        }
    }

    let n = labels.len();
    EvalReport {
        samples: n,
        planning_accuracy: ratio(correct, n),
        lateral_f1: LateralF1 { straight: lateral[0].f1(), left: lateral[1].f1(), right: lateral[2].f1() },
        longitudinal_f1: LongitudinalF1 {
            keep: longitudinal[0].f1(),
            accelerate: longitudinal[1].f1(),
            decelerate: longitudinal[2].f1(),
            stop: longitudinal[3].f1(),
        },
        f1_per: (complex > 0).then(|| f1_per_sum / complex as f64),
        lcs: ratio(complex_slow_passing, complex_slow),
        lcs_strict: ratio(complex_passing, complex),
        routing: RoutingReport {
            f1: ratio(2 * tp, 2 * tp + fp + fn_),
            fnr: ratio(fn_, tp + fn_),
            precision: ratio(tp, tp + fp),
            recall: ratio(tp, tp + fn_),
            slow_share: ratio(slow, n),
        },
        latency_ms: LatencyReport {
            all: LatencyStats::of(&mut lat_all),
            fast: LatencyStats::of(&mut lat_fast),
            slow: LatencyStats::of(&mut lat_slow),
        },
        skipped_lines,
        missing_predictions: missing,
        unknown_ids,
    }
}

/// One-vs-rest update: `predicted` is `None` for an unparseable prediction
/// (a false negative for the reference class, a false positive for none).
fn count_class(counts: &mut [ClassCounts], reference: usize, predicted: Option<usize>) {
    match predicted {
        Some(p) if p == reference => counts[reference].tp += 1,
        Some(p) => {
            counts[p].fp += 1;
            counts[reference].fn_ += 1;
        }
        None => counts[reference].fn_ += 1,
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{:.2}", v * 100.0))
}

impl EvalReport {
    /// The paper's Table 1 columns (percentages), then routing and latency: the table
    /// `dualpath eval` and `dualpath run` print.
    pub fn render_table(&self) -> String {
        let r = self;
        let mut s = String::new();
        let head =
            ["Plan.Acc", "straight", "left", "right", "keep", "accel", "decel", "stop", "F1_per", "LCS"];
        let row = [
            pct(r.planning_accuracy),
            pct(r.lateral_f1.straight),
            pct(r.lateral_f1.left),
            pct(r.lateral_f1.right),
            pct(r.longitudinal_f1.keep),
            pct(r.longitudinal_f1.accelerate),
            pct(r.longitudinal_f1.decelerate),
            pct(r.longitudinal_f1.stop),
            pct(r.f1_per),
            pct(r.lcs),
        ];
        s.push_str(&format!("{} samples (%; lateral F1 x3, longitudinal F1 x4)\n", r.samples));
        for h in head {
            s.push_str(&format!("{h:>9}"));
        }
        s.push('\n');
        for v in &row {
            s.push_str(&format!("{v:>9}"));
        }
        s.push('\n');
        let g = &r.routing;
        s.push_str(&format!(
            "routing: F1 {}  FNR {}  precision {}  recall {}  slow {}   LCS_strict {}\n",
            pct(g.f1),
            pct(g.fnr),
            pct(g.precision),
            pct(g.recall),
            pct(g.slow_share),
            pct(r.lcs_strict)
        ));
        let lat = |name: &str, l: &Option<LatencyStats>| match l {
            None => format!("latency {name:>4}: -\n"),
            Some(l) => format!(
                "latency {name:>4}: mean {:.1}  p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1} ms\n",
                l.mean, l.p50, l.p95, l.p99, l.max
            ),
        };
        s.push_str(&lat("all", &r.latency_ms.all));
        s.push_str(&lat("fast", &r.latency_ms.fast));
        s.push_str(&lat("slow", &r.latency_ms.slow));
        s.push_str(&format!(
            "skipped lines {}  missing predictions {}  unknown ids {}\n",
            r.skipped_lines, r.missing_predictions, r.unknown_ids
        ));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_match_numpy_linear() {
        let v = [1.0, 2.0, 3.0, 4.0, 10.0];
        // numpy.percentile([1,2,3,4,10], [50, 95, 99]) = [3.0, 8.8, 9.76]
        assert_eq!(percentile(&v, 50.0), 3.0);
        assert!((percentile(&v, 95.0) - 8.8).abs() < 1e-12);
        assert!((percentile(&v, 99.0) - 9.76).abs() < 1e-12);
        assert_eq!(percentile(&[7.0], 99.0), 7.0);
    }

    #[test]
    fn empty_sets_give_nulls() {
        let r = evaluate(&[], &[], 0);
        assert_eq!(r.samples, 0);
        assert_eq!(r.planning_accuracy, None);
        assert_eq!(r.routing.f1, None);
        assert_eq!(r.latency_ms.all, None);
        let json = serde_json::to_value(&r).unwrap();
        assert!(json["lateral_f1"]["left"].is_null());
    }
}
