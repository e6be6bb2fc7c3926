//! `dualpath-supervisor`: the supervisor of a replay as its own program: exactly
//! `dualpath run` (the same `commands::run` module), without the other subcommands. It does
//! not serve: the units in `deploy/` run `dualpath serve`.

use std::process::ExitCode;

use clap::Parser;
use dualpath_cli::commands::{self, run};

/// The dualpath supervisor: starts, watches and restarts the stage processes, applies the
/// routing, validation and deadline gates, writes one decision per frame.
#[derive(Debug, Parser)]
#[command(name = "dualpath-supervisor", version)]
struct Cli {
    #[command(flatten)]
    args: run::Args,
}

fn main() -> ExitCode {
    commands::init_tracing();
    match run::run(Cli::parse().args) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("dualpath-supervisor: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
