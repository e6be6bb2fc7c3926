//! `dualpath-decoder`: the shared decoder process of `[decoder] layout = "shared"`. It holds
//! the planner's text model once and serves the fast-decoder and slow-decoder roles on two
//! threads, each with its own KV cache, its own heartbeats and its own ports, so the
//! supervisor and the frame ledger see the same two stages as with one process each. Started
//! by the supervisor or, under `supervisor.stages = "external"`, as the systemd unit
//! `dualpath-stage@decoder` (`deploy/units/`); everything it does is
//! `dualpath_pipeline::process::run_shared_decoder`.

fn main() -> std::process::ExitCode {
    dualpath_pipeline::process::main_shared_decoder()
}
