//! The `dualpath` command line as a library: one module per subcommand in [`commands`],
//! linked by the `dualpath` binary (every subcommand) and the `dualpath-supervisor` binary
//! (`run` alone), and the stage binaries' command line ([`stage`]).

pub mod commands;
pub mod stage;

/// Logs of a dualpath process go to stderr, filtered by `RUST_LOG` (else `default_filter`),
/// coloured on a terminal. The one logging setup of every dualpath binary.
pub fn init_logging(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(ansi)
        .with_writer(std::io::stderr)
        .try_init();
}
