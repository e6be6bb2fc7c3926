//! `dualpath-slow-decoder`: the slow-decoder stage process of the dualpath pipeline, normally started by
//! the supervisor (`dualpath run`, `dualpath-supervisor`) or a systemd unit from `deploy/`.
//! Everything it does is `dualpath_pipeline::service` (behind the stage command line of
//! `dualpath_cli::stage`); this binary only names the stage.

fn main() -> std::process::ExitCode {
    dualpath_cli::stage::main(dualpath_tensorbus::StageId::SlowDecoder)
}
