//! `dualpath eval --labels L --predictions P`: the metrics of scot.md section 5
//! as the JSON object of section 7 on stdout, a Table-1 style summary on stderr.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use dualpath_scot::{evaluate, EvalReport, RecordDecoder};

use super::read_records;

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

/// The metrics of `predictions` (or a `decisions.jsonl`) against `labels`; skipped lines of
/// either are reported on stderr and counted.
pub fn evaluate_files(labels: &Path, predictions: &Path) -> anyhow::Result<EvalReport> {
    let (labels, skipped_labels) = read_records(labels, RecordDecoder::label)?;
    let (predictions, skipped_predictions) = read_records(predictions, RecordDecoder::prediction)?;
    Ok(evaluate(&labels, &predictions, skipped_labels + skipped_predictions))
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let report = evaluate_files(&args.labels, &args.predictions)?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    if !args.quiet {
        eprint!("{}", report.render_table());
    }
    Ok(ExitCode::SUCCESS)
}
