//! The shared decoder process (`[decoder] layout = "shared"`): both decoder roles over one copy
//! of the weights, one thread and one runtime each.

use dualpath_tensorbus::StageId;

use crate::config::{DecoderLayout, PipelineConfig};
use crate::process::bootstrap::{apply_compute, die_with_supervisor, read_run_key, StageArgs};
use crate::process::ports::decoder::DecoderPorts;
use crate::process::runtime::launch;
use crate::signal;
use crate::stage::decoder::Decoder;
use crate::PipelineError;

/// Runs both decoder roles in this process over one copy of the weights (`[decoder] layout =
/// "shared"`) until told to stop. Each role runs on its own thread with its own runtime (node,
/// heartbeats, control, reports, faults) and ports, and takes its own `[stages.<role>]`
/// placement, so the supervisor sees two stages. The process is one unit of failure: when a
/// role fails or panics the process exits, and the supervisor restarts both roles.
pub fn run_shared_decoder(args: &StageArgs) -> Result<(), PipelineError> {
    signal::install_stop_handlers()?;
    die_with_supervisor()?;
    let config = PipelineConfig::from_file(&args.config)?;
    apply_compute(&config);
    if config.decoder.layout != DecoderLayout::Shared {
        return Err(PipelineError::Config(format!(
            "{}: decoder.layout is \"separate\": the decoder roles run as dualpath-fast-decoder and dualpath-slow-decoder, not dualpath-decoder",
            args.config.display()
        )));
    }
    let _span = tracing::info_span!("shared decoder", pid = std::process::id()).entered();
    let key = read_run_key(&args.run)?;
    let (fast, slow) = Decoder::load_pair(&config)?;
    // One unit to systemd: ready with both roles, its watchdog fed while both beat.
    let notifiers = crate::notify::RoleNotifier::roles(2);
    let (done_tx, done_rx) = std::sync::mpsc::channel::<(StageId, Result<(), PipelineError>)>();
    std::thread::scope(|scope| {
        for (decoder, notify) in [fast, slow].into_iter().zip(notifiers) {
            let id = StageId::decoder(decoder.kind());
            let (config, done, key) = (&config, done_tx.clone(), key.clone());
            std::thread::Builder::new()
                .name(id.name().into())
                .spawn_scoped(scope, move || {
                    let run = std::panic::AssertUnwindSafe(|| {
                        crate::placement::apply_for(config, id.name())?;
                        let _span = tracing::info_span!("stage", stage = %id).entered();
                        launch::<_, DecoderPorts>(id, decoder, config, args, key, notify)
                    });
                    let result = std::panic::catch_unwind(run)
                        .unwrap_or_else(|_| Err(PipelineError::Stage(format!("the {id} thread panicked"))));
                    let _ = done.send((id, result));
                })
                .map_err(|error| PipelineError::Os {
                    what: format!("cannot start the {id} thread"),
                    error,
                })?;
        }
        drop(done_tx);
        // A role that stops with an error takes the process down: the supervisor restarts
        // the whole process, never half of it. A requested stop ends both roles.
        for (id, result) in done_rx.iter() {
            if let Err(e) = result {
                tracing::error!(stage = %id, error = %e, "decoder role failed; the shared process exits");
                eprintln!("dualpath-decoder: error: {id}: {e}");
                std::process::exit(1);
            }
        }
        Ok(())
    })
}
