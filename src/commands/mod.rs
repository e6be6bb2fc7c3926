//! One module per `dualpath` subcommand, plus the line reader they share.

pub mod annotate;
pub mod arbiter;
pub mod baseline;
pub mod datagen;
pub mod encode;
pub mod eval;
pub mod features;
pub mod forward;
pub mod model;
pub mod preprocess;
pub mod reanchor;
pub mod reward;
pub mod run;
pub mod serve;
pub mod targets;
pub mod validate;

use std::fs::File;
use std::io::{self, BufRead, BufReader};
use std::path::Path;

use anyhow::Context;
use dualpath_scot::{LineOutcome, RecordDecoder, SkippedLine};

/// `--device` and `--dtype` of the commands that run a model in their own process, as
/// `[compute] device` and `dtype` are for a run's stages.
#[derive(Debug, Clone, clap::Args)]
pub struct ComputeArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a CUDA build: scripts/build-cuda.sh).
    #[arg(long, default_value = "cpu")]
    pub device: dualpath_qwen3vl::DeviceSpec,
    /// The model's precision: f32, bf16 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: dualpath_qwen3vl::Precision,
}

impl ComputeArgs {
    /// Opens the device (an error names what is missing).
    pub fn open(&self) -> anyhow::Result<dualpath_qwen3vl::candle_core::Device> {
        Ok(self.device.open()?)
    }
}

/// A progress bar over `len` `unit`s (frames, samples) on stderr, or a hidden one
/// (`--no-progress`): one style for every long-running command.
pub fn progress_bar(len: u64, unit: &str, hidden: bool) -> indicatif::ProgressBar {
    let bar = if hidden { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(len) };
    let template =
        format!("{{elapsed_precise}} [{{bar:40}}] {{pos}}/{{len}} {unit} ({{per_sec}}, eta {{eta}})");
    bar.set_style(
        indicatif::ProgressStyle::with_template(&template).expect("a fixed template").progress_chars("=> "),
    );
    bar
}

/// Logs go to stderr, filtered by `RUST_LOG` (default `warn`).
pub fn init_tracing() {
    dualpath_pipeline::process::init_logging("warn");
}

/// One physical line of a JSON-lines input: its text, or why it is not text.
pub enum InputLine {
    /// The line without its `\n`.
    Text(String),
    /// The line is not valid UTF-8.
    NotUtf8,
}

/// Opens `path` for line reading; `-` is standard input.
pub fn open_input(path: &Path) -> anyhow::Result<Box<dyn BufRead>> {
    if path == Path::new("-") {
        return Ok(Box::new(BufReader::new(io::stdin())));
    }
    let file = File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    Ok(Box::new(BufReader::with_capacity(1 << 16, file)))
}

/// Calls `f` for every line of `reader`. A line that is not UTF-8 is passed as
/// [`InputLine::NotUtf8`] so the caller can report it and go on; only a read
/// error of the stream itself stops the loop.
pub fn for_each_line(
    mut reader: impl BufRead,
    name: &str,
    mut f: impl FnMut(InputLine),
) -> anyhow::Result<()> {
    let mut buf = Vec::with_capacity(4096);
    loop {
        buf.clear();
        let n = reader.read_until(b'\n', &mut buf).with_context(|| format!("cannot read {name}"))?;
        if n == 0 {
            return Ok(());
        }
        if buf.last() == Some(&b'\n') {
            buf.pop();
        }
        match String::from_utf8(std::mem::take(&mut buf)) {
            Ok(text) => f(InputLine::Text(text)),
            Err(_) => f(InputLine::NotUtf8),
        }
    }
}

/// Decodes every line of `path` with `decode` (labels, predictions: a [`RecordDecoder`]
/// method), reporting skipped lines on stderr; the records and how many lines were skipped.
pub fn read_records<T>(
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
