//! `dualpath`: the command-line front of the dual-process driving planner.
//!
//! Each subcommand lives in its own module under `src/commands/`; this file only
//! declares them and dispatches.

mod commands;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Dual-process vision-language driving planner: runtime, gates and tooling.
#[derive(Debug, Parser)]
#[command(name = "dualpath", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Validate S-CoT outputs against the nine traffic rules (scot.md section 4).
    Validate(commands::validate::Args),
    /// Score predictions against labels (scot.md section 5).
    Eval(commands::eval::Args),
}

fn main() -> ExitCode {
    commands::init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Validate(args) => commands::validate::run(args),
        Command::Eval(args) => commands::eval::run(args),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            eprintln!("dualpath: error: {err:#}");
            ExitCode::from(2)
        }
    }
}
