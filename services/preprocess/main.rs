//! `dualpath-preprocess`: the preprocess stage process of the dualpath pipeline, normally started by
//! the supervisor (`dualpath run`, `dualpath serve`, `dualpath-supervisor`) or a systemd unit
//! from `deploy/units/`.
//! Everything it does is `dualpath_pipeline::process` (the stage command line, then the stage
//! runtime); this binary only names the stage.

fn main() -> std::process::ExitCode {
    dualpath_pipeline::process::main(dualpath_tensorbus::StageId::Preprocess)
}
