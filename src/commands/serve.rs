//! `dualpath serve --config configs/default.toml --out DIR [--instance NAME]
//! [--fault STAGE:KIND@FRAME[:MS]]...`: live serving. The supervisor starts the stage
//! processes (or, under `supervisor.stages = "external"`, waits for those a service manager
//! starts) and serves camera frames that clients publish on `dualpath/<instance>/frames`
//! until SIGTERM or SIGINT, publishing every decision on `dualpath/<instance>/decisions`. It
//! prints one ready line on stdout once every stage is up (with the service names and the
//! connection file clients read), rewrites `<out>/summary.json` every `serve.summary_every_s`
//! and at exit, and writes each decision to `<out>/decisions.jsonl` (an earlier run's log
//! there is kept as `decisions.<n>.jsonl`). Exit status 3: a stage went past its restart
//! bound (`serve.exit_on_stage_down`).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use dualpath_pipeline::fault::FaultSpec;
use dualpath_pipeline::supervisor::{self, Ready, ServeOptions};
use dualpath_pipeline::PipelineConfig;

/// Arguments of `dualpath serve`.
#[derive(Debug, clap::Args)]
#[command(
    after_help = "Examples:\n  dualpath serve --config configs/default.toml --out out/serve\n  cargo run --release -p dualpath-client --example replay -- --connection out/serve/serve.json --scenes examples/replay --hz 10"
)]
pub struct Args {
    /// Run configuration (TOML; `[serve]` holds the live settings).
    #[arg(long, default_value = "configs/default.toml")]
    pub config: PathBuf,
    /// Output folder: `decisions.jsonl`, `summary.json`, `serve.json`, `logs/`.
    #[arg(long)]
    pub out: PathBuf,
    /// The instance to serve (default: the config's `serve.instance`).
    #[arg(long)]
    pub instance: Option<String>,
    /// Put the full S-CoT text in every published decision (`serve.decision_text`).
    #[arg(long)]
    pub decision_text: bool,
    /// Inject a fault, `STAGE:KIND@FRAME[:MS]`, FRAME counted in admission order from 0;
    /// repeatable.
    #[arg(long = "fault", value_parser = parse_fault)]
    pub faults: Vec<FaultSpec>,
}

fn parse_fault(s: &str) -> Result<FaultSpec, String> {
    s.parse()
}

/// Runs the command: exit 0 after a SIGTERM or SIGINT that stopped it cleanly.
pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let mut config = PipelineConfig::from_file(&args.config)?;
    config.serve.decision_text |= args.decision_text;
    for (i, f) in args.faults.iter().enumerate() {
        f.validate().map_err(|e| anyhow::anyhow!("--fault #{}: {e}", i + 1))?;
    }
    let opts =
        ServeOptions { out: args.out.clone(), instance: args.instance.clone(), faults: args.faults.clone() };
    let mut on_ready = |r: &Ready| {
        // One line a script or a unit can wait for.
        println!(
            "dualpath serve: ready instance={} frames={} decisions={} connection={}",
            r.instance,
            r.frames,
            r.decisions,
            r.connection_file.display()
        );
    };
    let summary = supervisor::run_live(&config, &args.config, &opts, &mut on_ready, &mut |_, _| {})
        .with_context(|| format!("serve (config {})", args.config.display()))?;
    let stopped_by = match (&summary.given_up_on, &summary.interrupted_by) {
        (Some(stage), _) => format!("{stage} past its restart bound"),
        (None, Some(signal)) => signal.clone(),
        (None, None) => "the end of input".to_string(),
    };
    eprintln!(
        "dualpath serve: stopped by {stopped_by} after {} frames, {} decisions ({})",
        summary.frames,
        summary.decisions,
        summary.counts.degraded.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
    );
    // A service manager restarts a unit that fails: the stage gets a fresh bound.
    Ok(if summary.given_up_on.is_some() { ExitCode::from(3) } else { ExitCode::SUCCESS })
}
