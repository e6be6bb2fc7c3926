//! The `dualpath` command line as a library: one module per subcommand in [`commands`],
//! linked by the `dualpath` binary (every subcommand) and the `dualpath-supervisor` binary
//! (`run` alone). The stage binaries are `dualpath-services`, over `dualpath_pipeline::process`.

pub mod commands;
