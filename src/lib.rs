//! The `dualpath` command line as a library: one module per subcommand in [`commands`],
//! linked by the `dualpath` binary (every subcommand) and the `dualpath-supervisor` binary
//! (`run` alone), and the stage binaries' command line ([`stage`]).

pub mod commands;
pub mod stage;
