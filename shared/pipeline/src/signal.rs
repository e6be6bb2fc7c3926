//! SIGTERM / SIGINT as a flag: a stage finishes its frame, releases its ports and exits 0; the
//! supervisor stops dispatching, shuts the stages down and cleans up. Handlers only store an
//! atomic (async-signal-safe); loops check [`stop_requested`] at every wake-up.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static SIGNAL: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(sig: libc::c_int) {
    SIGNAL.store(sig, Ordering::SeqCst);
    STOP.store(true, Ordering::SeqCst);
}

/// Installs the SIGTERM and SIGINT handlers (without SA_RESTART, so blocking waits return).
pub fn install_stop_handlers() -> Result<(), crate::PipelineError> {
    for sig in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only stores atomics; sigaction is given a zeroed, filled struct.
        let rc = unsafe {
            let mut sa: libc::sigaction = std::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as usize;
            libc::sigemptyset(&mut sa.sa_mask);
            libc::sigaction(sig, &sa, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(crate::PipelineError::Os {
                what: format!("cannot install the handler of signal {sig}"),
                error: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}

/// Whether SIGTERM or SIGINT arrived.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// The signal that asked to stop (0 if none).
pub fn stop_signal() -> i32 {
    SIGNAL.load(Ordering::SeqCst)
}

/// The name of the signal that asked to stop (`SIGTERM`, `SIGINT`), if one did.
pub fn stop_signal_name() -> Option<&'static str> {
    match stop_signal() {
        libc::SIGTERM => Some("SIGTERM"),
        libc::SIGINT => Some("SIGINT"),
        _ => None,
    }
}
