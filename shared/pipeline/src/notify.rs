//! systemd's service notification protocol (`sd_notify(3)`), written out: a datagram of
//! `KEY=VALUE` lines to the socket named by `$NOTIFY_SOCKET` (a path, or `@name` for the
//! abstract namespace). A `Type=notify` unit learns `READY=1` when every stage is up and
//! `STOPPING=1` on shutdown; with `WatchdogSec=` it expects `WATCHDOG=1` at least every
//! `$WATCHDOG_USEC`, and this process sends it from the loop that also reads the stages'
//! heartbeats: at half the interval, so one slow turn does not trip it. Outside systemd
//! (no `$NOTIFY_SOCKET`) every call does nothing.

use std::os::unix::net::UnixDatagram;
use std::time::{Duration, Instant};

/// The notification socket of this process, if systemd gave one.
#[derive(Debug)]
pub struct Notifier {
    target: Option<(UnixDatagram, std::os::unix::net::SocketAddr)>,
    watchdog: Option<Duration>,
    last_watchdog: Option<Instant>,
}

impl Notifier {
    /// Reads `$NOTIFY_SOCKET`, `$WATCHDOG_USEC` and `$WATCHDOG_PID` (the watchdog is ours
    /// only when the pid is this process's, or unset).
    pub fn from_env() -> Notifier {
        let target = std::env::var_os("NOTIFY_SOCKET").filter(|s| !s.is_empty()).and_then(|s| {
            let s = s.to_string_lossy().into_owned();
            let addr = if let Some(name) = s.strip_prefix('@') {
                use std::os::linux::net::SocketAddrExt;
                std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())
            } else {
                std::os::unix::net::SocketAddr::from_pathname(&s)
            };
            match (UnixDatagram::unbound(), addr) {
                (Ok(sock), Ok(addr)) => Some((sock, addr)),
                (Err(e), _) | (_, Err(e)) => {
                    tracing::warn!(socket = %s, error = %e, "NOTIFY_SOCKET unusable; not notifying systemd");
                    None
                }
            }
        });
        let ours = std::env::var("WATCHDOG_PID")
            .ok()
            .and_then(|p| p.parse::<u32>().ok())
            .is_none_or(|p| p == std::process::id());
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|u| u.parse::<u64>().ok())
            .filter(|&u| u > 0 && ours)
            .map(Duration::from_micros);
        Notifier { target, watchdog, last_watchdog: None }
    }

    /// Whether systemd is listening.
    pub fn is_active(&self) -> bool {
        self.target.is_some()
    }

    /// Sends `state` (newline-separated `KEY=VALUE` lines).
    pub fn send(&self, state: &str) {
        if let Some((sock, addr)) = &self.target {
            if let Err(e) = sock.send_to_addr(state.as_bytes(), addr) {
                tracing::warn!(error = %e, "sd_notify failed");
            }
        }
    }

    /// Sends `WATCHDOG=1` when half the watchdog interval has passed since the last one.
    pub fn watchdog(&mut self) {
        let Some(interval) = self.watchdog else { return };
        if self.last_watchdog.is_none_or(|t| t.elapsed() >= interval / 2) {
            self.send("WATCHDOG=1");
            self.last_watchdog = Some(Instant::now());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ready_and_watchdog_reach_the_socket_named_by_notify_socket() {
        let dir = std::env::temp_dir().join(format!("dualpath-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let addr = std::os::unix::net::SocketAddr::from_pathname(&path).unwrap();
        let mut n = Notifier {
            target: Some((UnixDatagram::unbound().unwrap(), addr)),
            watchdog: Some(Duration::from_secs(10)),
            last_watchdog: None,
        };
        n.send("READY=1");
        n.watchdog();
        // Within half the interval: not sent again.
        n.watchdog();
        let mut buf = [0u8; 64];
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"READY=1");
        let len = server.recv(&mut buf).unwrap();
        assert_eq!(&buf[..len], b"WATCHDOG=1");
        server.set_nonblocking(true).unwrap();
        assert!(server.recv(&mut buf).is_err(), "a second WATCHDOG=1 came too soon");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
