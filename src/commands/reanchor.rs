//! `dualpath reanchor --labels L --decisions D --out O`: action-anchored labels over the
//! planner's own decoded facts (docs/training.md, "The slow action on its own facts").

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_dataengine::reanchor::{reanchor, Reanchored};
use dualpath_scot::{RecordDecoder, Rule};

use super::read_records;

/// Arguments of `dualpath reanchor`.
#[derive(Debug, clap::Args)]
#[command(after_help = "Example:\n  \
    # the planner's slow answers on training frames (tau 0: every frame slow)\n  \
    dualpath run --monolithic --config slow.toml --scenes ann/train --out out/own\n  \
    dualpath reanchor --labels ann/labels.jsonl --decisions out/own/decisions.jsonl --out own-labels.jsonl")]
pub struct Args {
    /// The frames' labels (the logged action is taken from here), JSON lines as `annotate` writes.
    #[arg(long, value_name = "FILE")]
    pub labels: PathBuf,
    /// The planner's answers, a `decisions.jsonl` (or predictions file); slow answers are used.
    #[arg(long, value_name = "FILE")]
    pub decisions: PathBuf,
    /// Where the re-anchored labels go, JSON lines in the labels format (replaced).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

/// Runs the command: one label line per slow answer whose re-anchored S-CoT passes the
/// validator, a count of every other kind of answer on standard error.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let (labels, _) = read_records(&args.labels, RecordDecoder::label)?;
    let labels: HashMap<_, _> = labels.into_iter().map(|l| (l.id.clone(), l)).collect();
    let (decisions, _) = read_records(&args.decisions, RecordDecoder::prediction)?;
    let file = File::create(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut out = BufWriter::new(file);
    let (mut written, mut fast, mut unparseable, mut breaks, mut unlabelled) = (0, 0, 0, 0, 0);
    let mut per_rule = [0usize; Rule::ALL.len()];
    for d in &decisions {
        let Some(label) = labels.get(&d.id) else {
            unlabelled += 1;
            continue;
        };
        match reanchor(label, &d.output) {
            Reanchored::Label(l) => {
                serde_json::to_writer(&mut out, &l)?;
                out.write_all(b"\n")?;
                written += 1;
            }
            Reanchored::FastOutput => fast += 1,
            Reanchored::Unparseable(_) => unparseable += 1,
            Reanchored::BreaksRules(v) => {
                breaks += 1;
                for rule in v {
                    per_rule[rule as usize] += 1;
                }
            }
        }
    }
    out.flush().with_context(|| format!("cannot write {}", args.out.display()))?;
    let rules: Vec<String> = Rule::ALL
        .iter()
        .zip(per_rule)
        .filter(|(_, n)| *n > 0)
        .map(|(r, n)| format!("{} {n}", r.id()))
        .collect();
    eprintln!(
        "reanchor: {} decisions: {written} re-anchored -> {}; dropped: {breaks} break a rule under \
         the planner's facts ({}), {fast} fast answers, {unparseable} not a valid S-CoT, {unlabelled} without a label",
        decisions.len(),
        args.out.display(),
        if rules.is_empty() { "none".to_owned() } else { rules.join(", ") },
    );
    if written == 0 {
        anyhow::bail!("no decision of {} could be re-anchored", args.decisions.display());
    }
    Ok(ExitCode::SUCCESS)
}
