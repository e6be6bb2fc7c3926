//! The run summary: per-stage, per-hop and end-to-end [`LatencyStats`], plus named counters, as JSON
//! and as an aligned plain-text table.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{self, BufWriter, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::stats::LatencyStats;

/// The pipeline's stages in the order reports list them (and their trace thread ids: index + 1).
///
/// `fast` and `slow` are the short names the decisions' `stages_ms` uses, accepted as aliases of the
/// decoders. Stages not in this list come after it, alphabetically.
pub const STAGE_ORDER: &[&str] =
    &["preprocess", "encoder", "arbiter", "fast-decoder", "fast", "slow-decoder", "slow", "gate"];

/// Position of `stage` in [`STAGE_ORDER`], if it is one of the pipeline's stages.
pub fn stage_rank(stage: &str) -> Option<usize> {
    STAGE_ORDER.iter().position(|s| *s == stage)
}

/// Sort key of a stage: known stages by rank, then every other name alphabetically.
fn stage_key(stage: &str) -> (usize, &str) {
    (stage_rank(stage).unwrap_or(usize::MAX), stage)
}

/// Sort key of a hop `"from->to"`: by its source stage, then its destination, then its name.
fn hop_key(hop: &str) -> ((usize, &str), (usize, &str), &str) {
    match hop.split_once("->") {
        Some((from, to)) => (stage_key(from.trim()), stage_key(to.trim()), hop),
        None => (stage_key(hop), (usize::MAX, ""), hop),
    }
}

/// Everything a run's profile reports, as written next to the decisions (`serde_json`).
///
/// The maps are keyed by name (sorted alphabetically in the JSON); [`ProfileSummary::ordered_stages`]
/// and [`ProfileSummary::ordered_hops`] give the pipeline order the table uses.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct ProfileSummary {
    /// Per-stage latency (span duration), by stage name.
    pub stages: BTreeMap<String, LatencyStats>,
    /// Per-hop IPC latency (publish to receive), by hop name, e.g. `"encoder->arbiter"`.
    pub hops: BTreeMap<String, LatencyStats>,
    /// End-to-end frame latency.
    pub end_to_end: LatencyStats,
    /// Named event counts (e.g. the routing mix: `"route:fast"`, `"route:slow"`); empty if none.
    #[serde(default)]
    pub counts: BTreeMap<String, u64>,
}

impl ProfileSummary {
    /// Stages in report order: [`STAGE_ORDER`] first, then the others alphabetically.
    pub fn ordered_stages(&self) -> Vec<(&str, &LatencyStats)> {
        let mut rows: Vec<_> = self.stages.iter().map(|(k, v)| (k.as_str(), v)).collect();
        rows.sort_by(|a, b| stage_key(a.0).cmp(&stage_key(b.0)));
        rows
    }

    /// Hops in report order: by source stage, then destination stage (each as [`STAGE_ORDER`], then
    /// alphabetically), so `preprocess->encoder` comes before `encoder->arbiter`.
    pub fn ordered_hops(&self) -> Vec<(&str, &LatencyStats)> {
        let mut rows: Vec<_> = self.hops.iter().map(|(k, v)| (k.as_str(), v)).collect();
        rows.sort_by(|a, b| hop_key(a.0).cmp(&hop_key(b.0)));
        rows
    }

    /// An aligned plain-text table, one line per row, ending in a newline.
    ///
    /// Sections: `stages` (report order, see [`ProfileSummary::ordered_stages`]), `hops` (see
    /// [`ProfileSummary::ordered_hops`]), the `end-to-end` row, then `counts`. An empty `stages`,
    /// `hops` or `counts` section is left out; the `end-to-end` row is always there. Columns: count,
    /// p50, p95, p99, max, mean, in milliseconds with 3 decimals.
    pub fn render_table(&self) -> String {
        const INDENT: &str = "  ";
        const COLS: [&str; 6] = ["count", "p50 ms", "p95 ms", "p99 ms", "max ms", "mean ms"];
        let stages = self.ordered_stages();
        let hops = self.ordered_hops();
        let name_width = stages
            .iter()
            .chain(&hops)
            .map(|(name, _)| INDENT.len() + name.chars().count())
            .chain(self.counts.keys().map(|name| INDENT.len() + name.chars().count()))
            .chain(["end-to-end".len(), "stages".len()])
            .max()
            .unwrap_or(0);
        let num_width = 10;

        let mut out = String::new();
        let _ = write!(out, "{:<name_width$}", "");
        for col in COLS {
            let _ = write!(out, " {col:>num_width$}");
        }
        out.push('\n');

        let row = |out: &mut String, name: &str, s: &LatencyStats| {
            let _ = write!(out, "{name:<name_width$} {:>num_width$}", s.count);
            for v in [s.p50_ms, s.p95_ms, s.p99_ms, s.max_ms, s.mean_ms] {
                let _ = write!(out, " {v:>num_width$.3}");
            }
            out.push('\n');
        };
        for (title, rows) in [("stages", &stages), ("hops", &hops)] {
            if rows.is_empty() {
                continue;
            }
            out.push_str(title);
            out.push('\n');
            for (name, s) in rows.iter() {
                row(&mut out, &format!("{INDENT}{name}"), s);
            }
        }
        row(&mut out, "end-to-end", &self.end_to_end);
        if !self.counts.is_empty() {
            out.push_str("counts\n");
            for (name, n) in &self.counts {
                let _ = writeln!(out, "{:<name_width$} {n:>num_width$}", format!("{INDENT}{name}"));
            }
        }
        out
    }

    /// Writes the summary as pretty-printed JSON to `path` (created or truncated).
    pub fn write_json(&self, path: &Path) -> io::Result<()> {
        let mut out = BufWriter::new(std::fs::File::create(path)?);
        serde_json::to_writer_pretty(&mut out, self)?;
        out.write_all(b"\n")?;
        out.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(count: u64, ms: f64) -> LatencyStats {
        LatencyStats { count, mean_ms: ms, p50_ms: ms, p95_ms: ms, p99_ms: ms, max_ms: ms }
    }

    fn summary() -> ProfileSummary {
        let mut s = ProfileSummary::default();
        // Inserted in an order unlike the report order.
        for (i, name) in
            ["zeta", "gate", "slow-decoder", "alpha", "arbiter", "fast-decoder", "encoder", "preprocess"]
                .into_iter()
                .enumerate()
        {
            s.stages.insert(name.to_string(), stats(i as u64 + 1, 1.5));
        }
        for hop in [
            "arbiter->slow-decoder",
            "encoder->arbiter",
            "preprocess->encoder",
            "x->y",
            "encoder->fast-decoder",
        ] {
            s.hops.insert(hop.to_string(), stats(3, 0.25));
        }
        s.end_to_end = stats(10, 431.2);
        s.counts.insert("route:slow".into(), 4);
        s.counts.insert("route:fast".into(), 6);
        s
    }

    #[test]
    fn stages_and_hops_are_in_pipeline_order() {
        let s = summary();
        let stages: Vec<_> = s.ordered_stages().into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            stages,
            ["preprocess", "encoder", "arbiter", "fast-decoder", "slow-decoder", "gate", "alpha", "zeta"]
        );
        let hops: Vec<_> = s.ordered_hops().into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            hops,
            [
                "preprocess->encoder",
                "encoder->arbiter",
                "encoder->fast-decoder",
                "arbiter->slow-decoder",
                "x->y"
            ]
        );
    }

    #[test]
    fn table_has_every_row_in_order_and_aligned() {
        let s = summary();
        let table = s.render_table();
        let lines: Vec<&str> = table.lines().collect();
        let first_word: Vec<&str> =
            lines.iter().skip(1).map(|l| l.split_whitespace().next().unwrap()).collect();
        assert_eq!(
            first_word,
            [
                "stages",
                "preprocess",
                "encoder",
                "arbiter",
                "fast-decoder",
                "slow-decoder",
                "gate",
                "alpha",
                "zeta",
                "hops",
                "preprocess->encoder",
                "encoder->arbiter",
                "encoder->fast-decoder",
                "arbiter->slow-decoder",
                "x->y",
                "end-to-end",
                "counts",
                "route:fast",
                "route:slow",
            ]
        );
        for col in ["count", "p50 ms", "p95 ms", "p99 ms", "max ms", "mean ms"] {
            assert!(lines[0].contains(col), "header lacks {col}: {}", lines[0]);
        }
        // Every data row is as wide as the header (right-aligned columns).
        let width = lines[0].len();
        for line in lines.iter().filter(|l| l.contains('.')) {
            assert_eq!(line.len(), width, "misaligned: {line:?}");
        }
        let e2e = lines.iter().find(|l| l.starts_with("end-to-end")).unwrap();
        assert!(e2e.contains("431.200"), "{e2e}");
        assert!(e2e.split_whitespace().nth(1) == Some("10"), "{e2e}");
    }

    #[test]
    fn empty_summary_renders_the_end_to_end_row_only() {
        let table = ProfileSummary::default().render_table();
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 2, "{table}");
        assert!(lines[1].starts_with("end-to-end"));
        assert!(lines[1].contains("0.000"));
    }

    #[test]
    fn json_round_trips_and_counts_default_to_empty() {
        let s = summary();
        let text = serde_json::to_string(&s).unwrap();
        assert_eq!(serde_json::from_str::<ProfileSummary>(&text).unwrap(), s);
        let bare = r#"{"stages": {}, "hops": {}, "end_to_end":
            {"count": 0, "mean_ms": 0.0, "p50_ms": 0.0, "p95_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}}"#;
        assert!(serde_json::from_str::<ProfileSummary>(bare).unwrap().counts.is_empty());
    }

    #[test]
    fn write_json_writes_the_summary() {
        let path = std::env::temp_dir().join(format!("dualpath-profile-summary-{}.json", std::process::id()));
        let s = summary();
        s.write_json(&path).unwrap();
        let back: ProfileSummary = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, s);
    }
}
