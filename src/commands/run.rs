//! `dualpath run --config configs/default.toml --scenes DIR --out DIR [--trace] [--monolithic]
//! [--fault STAGE:KIND@FRAME[:MS]]...`: the main job. The supervisor starts the stage
//! processes (or, with `--monolithic`, runs their code in this process), replays the scenes
//! folder and writes `decisions.jsonl` (flushed per frame), `summary.json` and, with
//! `--trace`, `trace.json` (Chrome trace; open it in Perfetto). The end-of-run table goes to
//! stderr. The `dualpath-supervisor` binary runs this module alone.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_pipeline::fault::FaultSpec;
use dualpath_pipeline::scene::ImagePaths;
use dualpath_pipeline::{monolithic, supervisor, PipelineConfig, RunOptions, RunSummary};

/// Arguments of `dualpath run`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  dualpath run --config configs/default.toml --scenes examples/replay --out out/run\n  dualpath run --scenes examples/replay --out out/mono --monolithic\n  dualpath run --scenes examples/replay --out out/faults --fault encoder:crash@3 --fault slow-decoder:hang@7"
)]
pub struct Args {
    /// Run configuration (TOML; relative paths in it are taken from its folder).
    #[arg(long, default_value = "configs/default.toml")]
    pub config: PathBuf,
    /// Replay folder with `scenes.jsonl` (and optionally `labels.jsonl` for the metrics).
    #[arg(long)]
    pub scenes: PathBuf,
    /// Output folder (created; `decisions.jsonl` and `summary.json` are replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write a Chrome trace, `<out>/trace.json`.
    #[arg(long)]
    pub trace: bool,
    /// Run every stage in this process (same code and gates): the benchmark baseline.
    #[arg(long)]
    pub monolithic: bool,
    /// Inject a fault, `STAGE:KIND@FRAME[:MS]` (crash, hang, slow:MS, corrupt, garbage), in
    /// addition to the config's `[[faults]]`; repeatable.
    #[arg(long = "fault", value_parser = parse_fault)]
    pub faults: Vec<FaultSpec>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Let the scenes' `image` paths point outside the scenes folder (absolute paths, `..`,
    /// symlinks out); by default such a frame is `bad_input`.
    #[arg(long)]
    pub images_anywhere: bool,
}

fn parse_fault(s: &str) -> Result<FaultSpec, String> {
    s.parse()
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let config = PipelineConfig::from_file(&args.config)?;
    for (i, f) in args.faults.iter().enumerate() {
        f.validate().map_err(|e| anyhow::anyhow!("--fault #{}: {e}", i + 1))?;
    }
    let opts = RunOptions {
        scenes: args.scenes.clone(),
        out: args.out.clone(),
        trace: args.trace,
        faults: args.faults.clone(),
        images: if args.images_anywhere { ImagePaths::Anywhere } else { ImagePaths::Confined },
    };
    let bar = if !args.quiet {
        let b = indicatif::ProgressBar::new(0);
        b.set_style(
            indicatif::ProgressStyle::with_template("{prefix} {bar:30} {pos}/{len} frames {per_sec} {msg}")
                .expect("progress template"),
        );
        b.set_prefix(if args.monolithic { "monolithic" } else { "pipeline" });
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut degraded = 0usize;
    let mut on_decision = |d: &dualpath_pipeline::Decision, total: usize| {
        bar.set_length(total as u64);
        bar.inc(1);
        if d.degraded.is_some() {
            degraded += 1;
            bar.set_message(format!("{degraded} degraded"));
        }
    };
    let mut summary = if args.monolithic {
        monolithic::run(&config, &opts, &mut on_decision)
    } else {
        supervisor::run(&config, &args.config, &opts, &mut on_decision)
    }
    .with_context(|| format!("run on {}", args.scenes.display()))?;
    bar.finish_and_clear();
    // The summary's metrics are `dualpath eval`'s, of the decisions against the scenes' labels;
    // an interrupted run decided only some frames, so it has none.
    let labels = args.scenes.join("labels.jsonl");
    if labels.is_file() && summary.interrupted_by.is_none() {
        summary.eval = Some(super::eval::evaluate_files(&labels, &args.out.join("decisions.jsonl"))?);
    }
    let path = args.out.join("summary.json");
    let text = serde_json::to_string_pretty(&summary).expect("summary serializes");
    dualpath_qwen3vl::file::create_output(&path)
        .and_then(|mut file| std::io::Write::write_all(&mut file, (text + "\n").as_bytes()))
        .with_context(|| format!("cannot write {}", path.display()))?;
    eprint!("{}", render(&summary));
    eprintln!(
        "wrote {} and summary.json{}",
        args.out.join("decisions.jsonl").display(),
        if args.trace { " and trace.json" } else { "" }
    );
    if let Some(signal) = &summary.interrupted_by {
        eprintln!(
            "run interrupted by {signal} after {} of {} frames: the summary has no eval",
            summary.decisions, summary.frames
        );
        // The shell's convention for a process ended by a signal: 128 + its number.
        return Ok(ExitCode::from(128 + dualpath_pipeline::signal::stop_signal() as u8));
    }
    Ok(ExitCode::SUCCESS)
}

/// The end-of-run table on stderr: latency percentiles per stage and hop, routing mix, degraded
/// counts, restarts, and the eval table when labels were present.
fn render(summary: &RunSummary) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "{} run: {} frames, {} decisions in {:.2} s ({:.2} frames/s){}\n",
        summary.mode,
        summary.frames,
        summary.decisions,
        summary.wall_s,
        summary.throughput_fps,
        summary.instance.as_ref().map(|i| format!(", instance {i}")).unwrap_or_default()
    ));
    s.push_str(&summary.profile.render_table());
    let r = &summary.counts.routing;
    s.push_str(&format!(
        "routing (tau {:.2}): fast {}  slow {}  unrouted {}\n",
        r.tau, r.fast, r.slow, r.unrouted
    ));
    let join = |m: &BTreeMap<String, usize>| {
        m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join("  ")
    };
    s.push_str(&format!("degraded: {}\n", join(&summary.counts.degraded)));
    s.push_str(&format!("action source: {}\n", join(&summary.counts.action_source)));
    s.push_str(&format!(
        "slow answers validated: {} passed of {}\n",
        summary.counts.validation_passed, summary.counts.validated
    ));
    if !summary.restarts.is_empty() || !summary.stages_down.is_empty() {
        let restarts =
            summary.restarts.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join("  ");
        s.push_str(&format!("restarts: {restarts}  down: [{}]\n", summary.stages_down.join(", ")));
    }
    if let Some(t) = &summary.transport {
        let copied = t
            .bytes_copied_per_frame
            .iter()
            .map(|(k, v)| format!("{k} {:.1} KiB", v / 1024.0))
            .collect::<Vec<_>>()
            .join("  ");
        s.push_str(&format!(
            "bytes copied per frame: {copied}  rejected messages: {}\n",
            t.rejected_messages
        ));
    }
    if !summary.skipped_lines.is_empty() {
        s.push_str(&format!("scenes lines skipped: {}\n", summary.skipped_lines.len()));
    }
    if let Some(e) = &summary.eval {
        s.push_str(&e.render_table());
    }
    s
}
