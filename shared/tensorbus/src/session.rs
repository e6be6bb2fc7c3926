//! The supervisor run a keyed bus is bound to, where the key outlives supervisor runs.
//!
//! Stages a service manager starts share one key file, which lives across supervisor
//! starts, and frame ids start again at 0 with every run: signed with that key alone, a
//! message recorded in one run would verify in the next. So each supervisor start draws a
//! [`RunSession`] and announces it on [`crate::Topic::Session`] (a [`SessionAnnouncement`]
//! signed under the key file's own topic key); every other topic signs under the key
//! derived for the session ([`crate::RunKey::for_session`]), and a stage reopens its bus
//! under each newer session it is told of.
//!
//! A stage follows only a newer session of this boot ([`RunSession::supersedes`]): an older
//! announcement replayed while no supervisor holds the topic (it has one publisher, the
//! supervisor) is ignored once the stage knows a newer one, and one recorded in an earlier
//! boot never applies. Without a current session a replayed old one can make a stage listen
//! under a dead run's key, but nothing it then sends verifies for the live supervisor, and the
//! live supervisor's next announcement moves it on.
//!
//! A supervisor that starts its stages itself draws a new key per run and needs none of
//! this ([`crate::BusOptions::session`] is `None`).

use crate::auth::fill_random;
use crate::error::BusError;

/// Bytes of a session's random part.
pub const NONCE_LEN: usize = 16;

/// Where the kernel states this boot's id.
const BOOT_ID: &str = "/proc/sys/kernel/random/boot_id";

/// One supervisor run: this boot, the time it started and a random part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunSession {
    /// The kernel's boot id (`/proc/sys/kernel/random/boot_id`, as 16 bytes).
    pub boot_id: [u8; 16],
    /// CLOCK_BOOTTIME ns when the supervisor started: later runs of one boot have larger.
    pub started_ns: u64,
    /// Random (`getrandom`): two starts in the same nanosecond still differ.
    pub nonce: [u8; NONCE_LEN],
}

impl RunSession {
    /// A new session for a supervisor starting now.
    pub fn begin() -> Result<RunSession, BusError> {
        let mut nonce = [0u8; NONCE_LEN];
        fill_random(&mut nonce, "the run session")?;
        Ok(RunSession { boot_id: this_boot()?, started_ns: crate::clock::boottime_ns(), nonce })
    }

    /// Whether a stage that holds `current` (`None`: none yet) moves to this session: it is
    /// of `boot` (this machine's boot id, [`this_boot`]) and started after `current`.
    pub fn supersedes(&self, current: Option<&RunSession>, boot: &[u8; 16]) -> bool {
        self.boot_id == *boot && current.is_none_or(|c| self.started_ns > c.started_ns)
    }
}

/// This boot's id, from the kernel.
pub fn this_boot() -> Result<[u8; 16], BusError> {
    let bad = |why: String| BusError::Io {
        what: format!("reading the boot id ({BOOT_ID})"),
        source: std::io::Error::new(std::io::ErrorKind::InvalidData, why),
    };
    let text = std::fs::read_to_string(BOOT_ID)
        .map_err(|e| BusError::Io { what: format!("reading the boot id ({BOOT_ID})"), source: e })?;
    parse_boot_id(text.trim()).ok_or_else(|| bad(format!("{:?} is not a UUID", text.trim())))
}

/// A UUID's 32 hex digits (dashes ignored) as 16 bytes.
fn parse_boot_id(text: &str) -> Option<[u8; 16]> {
    let hex: Vec<u8> = text.bytes().filter(|&b| b != b'-').collect();
    if hex.len() != 32 {
        return None;
    }
    let mut out = [0u8; 16];
    for (i, pair) in hex.chunks(2).enumerate() {
        out[i] = u8::from_str_radix(std::str::from_utf8(pair).ok()?, 16).ok()?;
    }
    Some(out)
}

pub use crate::message::SessionAnnouncement;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_follows_only_a_newer_session_of_its_boot() {
        let boot = this_boot().unwrap();
        let first = RunSession::begin().unwrap();
        let second = RunSession::begin().unwrap();
        assert!(second.started_ns > first.started_ns && second.nonce != first.nonce);
        assert!(first.supersedes(None, &boot));
        assert!(second.supersedes(Some(&first), &boot));
        // A replayed older announcement, or the current one again, moves nothing.
        assert!(!first.supersedes(Some(&second), &boot));
        assert!(!second.supersedes(Some(&second), &boot));
        // One recorded in another boot never applies, however late its clock.
        let other_boot = RunSession { boot_id: [0xAB; 16], started_ns: u64::MAX, ..second };
        assert!(!other_boot.supersedes(None, &boot));
    }

    #[test]
    fn the_boot_id_is_read_as_a_uuid() {
        assert_eq!(
            parse_boot_id("0f1e2d3c-4b5a-6978-8796-a5b4c3d2e1f0"),
            Some([
                0x0f, 0x1e, 0x2d, 0x3c, 0x4b, 0x5a, 0x69, 0x78, 0x87, 0x96, 0xa5, 0xb4, 0xc3, 0xd2, 0xe1,
                0xf0
            ])
        );
        assert_eq!(parse_boot_id("0f1e"), None);
        assert_eq!(parse_boot_id("zz1e2d3c-4b5a-6978-8796-a5b4c3d2e1f0"), None);
    }
}
