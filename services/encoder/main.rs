//! `dualpath-encoder`: the encoder stage process of the dualpath pipeline, normally started by
//! the supervisor (`dualpath run`, `dualpath-supervisor`) or a systemd unit from `deploy/`.
//! Everything it does is `dualpath_pipeline::service`; this binary only names the stage.

fn main() -> std::process::ExitCode {
    dualpath_pipeline::service::stage_main(dualpath_tensorbus::StageId::Encoder)
}
