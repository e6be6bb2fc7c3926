//! The `dualpath` command line as a library: one module per subcommand in [`commands`],
//! linked by the `dualpath` binary (every subcommand) and the `dualpath-supervisor` binary
//! (`run` alone).

pub mod commands;
