//! `dualpath eval --labels L --predictions P`: the metrics of scot.md section 5
//! as the JSON object of section 7 on stdout, a Table-1 style summary on stderr.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use dualpath_scot::{evaluate, EvalReport, LatencyStats, LineOutcome, RecordDecoder, SkippedLine};

use super::{for_each_line, open_input, InputLine};

/// Arguments of `dualpath eval`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Example:\n  dualpath eval --labels examples/labels.jsonl --predictions examples/predictions.jsonl"
)]
pub struct Args {
    /// Labels, JSON lines: {"id", "complex", "action", "scot"}.
    #[arg(long, value_name = "FILE")]
    pub labels: PathBuf,
    /// Predictions (or a decisions.jsonl), JSON lines: {"id", "route", "p_complex", "output", "latency_ms"}.
    #[arg(long, value_name = "FILE")]
    pub predictions: PathBuf,
    /// Do not print the table on standard error.
    #[arg(long)]
    pub quiet: bool,
}

/// Decodes every line of `path` with `decode`, reporting skipped lines on stderr.
fn read_records<T>(
    path: &Path,
    mut decode: impl FnMut(&mut RecordDecoder, &str) -> LineOutcome<T>,
) -> anyhow::Result<(Vec<T>, usize)> {
    let name = path.display().to_string();
    let mut decoder = RecordDecoder::new();
    let mut records = Vec::new();
    let mut skipped = 0;
    let mut report = |s: SkippedLine| {
        skipped += 1;
        eprintln!("{name}:{}: skipped: {}", s.line, s.reason);
    };
    for_each_line(open_input(path)?, &name, |line| match line {
        InputLine::NotUtf8 => report(decoder.undecodable("not valid UTF-8")),
        InputLine::Text(text) => match decode(&mut decoder, &text) {
            LineOutcome::Blank => {}
            LineOutcome::Record(r) => records.push(r),
            LineOutcome::Skipped(s) => report(s),
        },
    })?;
    Ok((records, skipped))
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let (labels, skipped_labels) = read_records(&args.labels, RecordDecoder::label)?;
    let (predictions, skipped_predictions) = read_records(&args.predictions, RecordDecoder::prediction)?;
    let report = evaluate(&labels, &predictions, skipped_labels + skipped_predictions);
    println!("{}", serde_json::to_string_pretty(&report)?);
    if !args.quiet {
        eprint!("{}", table(&report));
    }
    Ok(ExitCode::SUCCESS)
}

fn pct(v: Option<f64>) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{:.2}", v * 100.0))
}

/// The paper's Table 1 columns (percentages), then routing and latency.
fn table(r: &EvalReport) -> String {
    let mut s = String::new();
    let head = ["Plan.Acc", "straight", "left", "right", "keep", "accel", "decel", "stop", "F1_per", "LCS"];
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
