//! `dualpath validate [FILE|-]`: checks `{id, output}` lines against the nine
//! rules and writes one verdict a line (scot.md section 7).

use std::io::{self, BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_scot::{check_output, LineOutcome, RecordDecoder, Rule};
use serde::Serialize;

use super::{for_each_line, open_input, InputLine};

/// Arguments of `dualpath validate`.
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  dualpath validate examples/predictions.jsonl > verdicts.jsonl\n  \
    echo '{\"id\":\"s1\",\"output\":\"action: lateral=left; longitudinal=keep\"}' | dualpath validate")]
pub struct Args {
    /// JSON-lines file of `{"id": .., "output": ..}` objects; `-` or absent reads standard input.
    pub file: Option<PathBuf>,
}

#[derive(Serialize)]
struct Verdict<'a> {
    id: &'a str,
    pass: bool,
    violations: Vec<&'static str>,
    error: Option<String>,
}

#[derive(Serialize)]
struct SkippedVerdict<'a> {
    line: usize,
    error: &'a str,
}

/// Runs the command; exit status 0 whenever the input could be read.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let path = args.file.unwrap_or_else(|| PathBuf::from("-"));
    let name = if path.as_os_str() == "-" { "standard input".to_owned() } else { path.display().to_string() };
    let reader = open_input(&path)?;
    let stdout = io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    let mut decoder = RecordDecoder::new();
    let (mut passed, mut failed, mut format, mut skipped) = (0usize, 0usize, 0usize, 0usize);
    let mut per_rule = [0usize; 9];
    let mut write_error = None;

    for_each_line(reader, &name, |line| {
        let outcome = match line {
            InputLine::Text(text) => decoder.output_record(&text),
            InputLine::NotUtf8 => LineOutcome::Skipped(decoder.undecodable("not valid UTF-8")),
        };
        let written = match outcome {
            LineOutcome::Blank => return,
            LineOutcome::Skipped(s) => {
                skipped += 1;
                serde_json::to_writer(&mut out, &SkippedVerdict { line: s.line, error: &s.reason })
            }
            LineOutcome::Record(record) => {
                let verdict = match check_output(&record.output) {
                    Ok(checked) => {
                        for rule in checked.violations {
                            per_rule[rule as usize] += 1;
                        }
                        if checked.passes() {
                            passed += 1;
                        } else {
                            failed += 1;
                        }
                        Verdict {
                            id: &record.id,
                            pass: checked.passes(),
                            violations: checked.violations.ids(),
                            error: None,
                        }
                    }
                    Err(failure) => {
                        format += 1;
                        failed += 1;
                        Verdict {
                            id: &record.id,
                            pass: false,
                            violations: vec!["format"],
                            error: Some(failure.to_string()),
                        }
                    }
                };
                serde_json::to_writer(&mut out, &verdict)
            }
        };
        if let Err(e) = written.map_err(io::Error::from).and_then(|()| out.write_all(b"\n")) {
            write_error.get_or_insert(e);
        }
    })?;
    if let Some(e) = write_error {
        return Err(e).context("cannot write to standard output");
    }
    out.flush().context("cannot write to standard output")?;

    let mut summary = format!(
        "validate: {} outputs: {passed} pass, {failed} fail ({format} format); {skipped} lines skipped",
        passed + failed
    );
    for rule in Rule::ALL {
        let n = per_rule[rule as usize];
        if n > 0 {
            summary.push_str(&format!("\n  {:<24} {n}", rule.id()));
        }
    }
    eprintln!("{summary}");
    Ok(ExitCode::SUCCESS)
}
