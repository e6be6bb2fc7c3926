//! systemd's service notification protocol (`sd_notify(3)`), written out: a datagram of
//! `KEY=VALUE` lines to the socket named by `$NOTIFY_SOCKET` (a path, or `@name` for the
//! abstract namespace). A `Type=notify` unit learns `READY=1` when every stage is up and
//! `STOPPING=1` on shutdown; with `WatchdogSec=` it expects `WATCHDOG=1` at least every
//! `$WATCHDOG_USEC`, and this process sends it from the loop that also reads the stages'
//! heartbeats: at half the interval, so one slow turn does not trip it. Outside systemd
//! (no `$NOTIFY_SOCKET`) every call does nothing.

use std::os::unix::net::UnixDatagram;
use std::sync::{Arc, Mutex};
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

/// The notifier as one stage role of this process sees it. A process serving several roles
/// (the shared decoder) is one unit to systemd: it is ready when every role is, and its
/// watchdog is fed only while every role still beats, so one hung role starves the unit's
/// watchdog just as a hung stage process does. A one-role process behaves as [`Notifier`].
#[derive(Debug)]
pub struct RoleNotifier {
    roles: Arc<Mutex<Roles>>,
    role: usize,
}

#[derive(Debug)]
struct Roles {
    notifier: Notifier,
    ready: Vec<bool>,
    beaten: Vec<bool>,
    stopping: bool,
}

impl RoleNotifier {
    /// One notifier per role of this process, all over `$NOTIFY_SOCKET`.
    pub fn roles(count: usize) -> Vec<RoleNotifier> {
        Self::over(Notifier::from_env(), count)
    }

    fn over(notifier: Notifier, count: usize) -> Vec<RoleNotifier> {
        let roles = Arc::new(Mutex::new(Roles {
            notifier,
            ready: vec![false; count],
            beaten: vec![false; count],
            stopping: false,
        }));
        (0..count).map(|role| RoleNotifier { roles: roles.clone(), role }).collect()
    }

    fn with<R>(&self, f: impl FnOnce(&mut Roles) -> R) -> R {
        // A role that panicked holding the lock leaves plain flags behind: still usable.
        f(&mut self.roles.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// This role is ready; `READY=1` goes out with the last role's.
    pub fn ready(&self) {
        self.with(|r| {
            if !std::mem::replace(&mut r.ready[self.role], true) && r.ready.iter().all(|&x| x) {
                r.notifier.send("READY=1");
            }
        })
    }

    /// This role beat; the watchdog is fed once every role has beaten since it last was.
    pub fn beat(&self) {
        self.with(|r| {
            r.beaten[self.role] = true;
            if r.beaten.iter().all(|&x| x) {
                r.notifier.watchdog();
                r.beaten.iter_mut().for_each(|x| *x = false);
            }
        })
    }

    /// The process is stopping (`STOPPING=1`, sent once).
    pub fn stopping(&self) {
        self.with(|r| {
            if !std::mem::replace(&mut r.stopping, true) {
                r.notifier.send("STOPPING=1");
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listening(name: &str) -> (std::path::PathBuf, UnixDatagram, Notifier) {
        let dir = std::env::temp_dir().join(format!("dualpath-notify-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let server = UnixDatagram::bind(&path).unwrap();
        server.set_nonblocking(true).unwrap();
        let addr = std::os::unix::net::SocketAddr::from_pathname(&path).unwrap();
        let n = Notifier {
            target: Some((UnixDatagram::unbound().unwrap(), addr)),
            // Zero: every call that may feed the watchdog does.
            watchdog: Some(Duration::ZERO),
            last_watchdog: None,
        };
        (dir, server, n)
    }

    fn received(server: &UnixDatagram) -> Vec<String> {
        let mut buf = [0u8; 64];
        let mut out = Vec::new();
        while let Ok(len) = server.recv(&mut buf) {
            out.push(String::from_utf8_lossy(&buf[..len]).into_owned());
        }
        out
    }

    #[test]
    fn a_two_role_process_is_ready_with_both_and_its_watchdog_starves_when_one_stops_beating() {
        let (dir, server, n) = listening("roles");
        let roles = RoleNotifier::over(n, 2);
        roles[0].ready();
        roles[0].ready();
        assert!(received(&server).is_empty(), "READY=1 before the second role was ready");
        roles[1].ready();
        assert_eq!(received(&server), ["READY=1"]);
        roles[0].beat();
        roles[1].beat();
        assert_eq!(received(&server), ["WATCHDOG=1"]);
        // Role 1 hangs: role 0 beating alone never feeds the watchdog.
        for _ in 0..5 {
            roles[0].beat();
        }
        assert!(received(&server).is_empty(), "a hung role's watchdog was fed by its partner");
        roles[1].beat();
        assert_eq!(received(&server), ["WATCHDOG=1"]);
        roles[1].stopping();
        roles[0].stopping();
        assert_eq!(received(&server), ["STOPPING=1"]);
        // One role: exactly a plain notifier.
        let (dir1, server1, n1) = listening("one");
        let one = RoleNotifier::over(n1, 1);
        one[0].ready();
        one[0].beat();
        one[0].beat();
        assert_eq!(received(&server1), ["READY=1", "WATCHDOG=1", "WATCHDOG=1"]);
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&dir1).unwrap();
    }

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
