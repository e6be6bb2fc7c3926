//! `dualpath-supervisor`: the supervisor as its own program (for systemd units in `deploy/`):
//! exactly `dualpath run`, from the same source file, without the other subcommands.

#[path = "../../src/commands/run.rs"]
mod run;

use std::process::ExitCode;

use clap::Parser;

/// The dualpath supervisor: starts, watches and restarts the stage processes, applies the
/// routing, validation and deadline gates, writes one decision per frame.
#[derive(Debug, Parser)]
#[command(name = "dualpath-supervisor", version)]
struct Cli {
    #[command(flatten)]
    args: run::Args,
}

fn main() -> ExitCode {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi).with_writer(std::io::stderr).init();
    match run::run(Cli::parse().args) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("dualpath-supervisor: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
