//! Message authentication under a per-run key: every fixed message and every tensor header of
//! a keyed bus carries a MAC (HMAC-SHA-256, cut to [`MAC_LEN`] bytes) over all its fields, and
//! a keyed reader rejects a message whose MAC does not verify. A process that can open the
//! instance's shared memory but does not hold the key can therefore neither inject a message
//! nor alter one in flight. Tensor payloads are not covered (their size makes the MAC cost
//! grow with the data); the header that describes them is.
//!
//! The key is made by the supervisor ([`RunKey::generate`]) and handed to each child on an
//! inherited pipe ([`RunKey::send_to_child`], [`RunKey::read_from_fd`]): never on the command
//! line, in the environment or in shared memory, where another process of the same user could
//! read it.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};

use hmac::{Hmac, Mac as _};
use sha2::Sha256;

use crate::error::{BusError, RejectedMessage};

/// Bytes of the MAC a message carries.
pub const MAC_LEN: usize = 16;
/// Bytes of a run key.
pub const KEY_LEN: usize = 32;

/// The secret of one run. Its `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct RunKey([u8; KEY_LEN]);

impl core::fmt::Debug for RunKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("RunKey(..)")
    }
}

impl RunKey {
    /// A fresh key from the kernel's random source.
    pub fn generate() -> Result<RunKey, BusError> {
        let mut key = [0u8; KEY_LEN];
        fill_random(&mut key, "the run key")?;
        Ok(RunKey(key))
    }

    /// A key from its bytes (tests, and a caller with its own key store).
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> RunKey {
        RunKey(bytes)
    }

    /// A pipe holding the key for a child: returns the read end, which the child inherits
    /// (its close-on-exec flag is cleared) and reads with [`RunKey::read_from_fd`]. The write
    /// end is closed before returning, so the child reads exactly the key, then end of file.
    /// The caller closes the read end after spawning the child.
    pub fn send_to_child(&self) -> Result<OwnedFd, BusError> {
        let io =
            |what: &str, e: std::io::Error| BusError::Io { what: format!("run key pipe: {what}"), source: e };
        let mut fds = [0 as RawFd; 2];
        // SAFETY: `fds` has room for the two descriptors pipe2 writes.
        if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
            return Err(io("pipe2", std::io::Error::last_os_error()));
        }
        // SAFETY: both descriptors were just created and are owned by nobody else.
        let (read, write) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let mut writer = std::fs::File::from(write);
        std::io::Write::write_all(&mut writer, &self.0).map_err(|e| io("write", e))?;
        drop(writer);
        // SAFETY: F_SETFD on a descriptor this function owns.
        if unsafe { libc::fcntl(read.as_raw_fd(), libc::F_SETFD, 0) } != 0 {
            return Err(io("clear close-on-exec", std::io::Error::last_os_error()));
        }
        Ok(read)
    }

    /// Reads the key from the inherited descriptor `fd` and closes it.
    pub fn read_from_fd(fd: RawFd) -> Result<RunKey, BusError> {
        let io =
            |e: std::io::Error| BusError::Io { what: format!("reading the run key from fd {fd}"), source: e };
        // SAFETY: fcntl(F_GETFD) only checks that the descriptor is open.
        if fd < 0 || unsafe { libc::fcntl(fd, libc::F_GETFD) } < 0 {
            return Err(io(std::io::Error::last_os_error()));
        }
        // SAFETY: the descriptor is open and was handed to this process to own.
        let mut file = std::fs::File::from(unsafe { OwnedFd::from_raw_fd(fd) });
        let mut key = [0u8; KEY_LEN];
        std::io::Read::read_exact(&mut file, &mut key).map_err(io)?;
        let mut rest = [0u8; 1];
        if std::io::Read::read(&mut file, &mut rest).map_err(io)? != 0 {
            return Err(io(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                "more than a key on the pipe",
            )));
        }
        Ok(RunKey(key))
    }

    /// Reads a key file (the stages of a deployment whose processes are started by a service
    /// manager share one: systemd's `LoadCredential=`): exactly [`KEY_LEN`] bytes, a regular
    /// file of this user that nobody else can read or write.
    pub fn read_from_file(path: &std::path::Path) -> Result<RunKey, BusError> {
        use std::os::unix::fs::MetadataExt;
        let bad = |why: String| BusError::Io {
            what: format!("run key file {}", path.display()),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, why),
        };
        let meta = std::fs::metadata(path)
            .map_err(|e| BusError::Io { what: format!("run key file {}", path.display()), source: e })?;
        if !meta.is_file() {
            return Err(bad("not a regular file".into()));
        }
        // SAFETY: geteuid has no preconditions.
        let me = unsafe { libc::geteuid() };
        if meta.uid() != me {
            return Err(bad(format!("owned by uid {}, not this user ({me})", meta.uid())));
        }
        if meta.mode() & 0o077 != 0 {
            return Err(bad(format!("mode {:o} lets others read it; chmod 600", meta.mode() & 0o777)));
        }
        // Sized before it is read: a huge file is refused, not read whole first.
        if meta.len() != KEY_LEN as u64 {
            return Err(bad(format!(
                "{} bytes, a key is {KEY_LEN} (e.g. head -c {KEY_LEN} /dev/urandom)",
                meta.len()
            )));
        }
        let bytes = std::fs::read(path)
            .map_err(|e| BusError::Io { what: format!("run key file {}", path.display()), source: e })?;
        let key: [u8; KEY_LEN] = bytes.as_slice().try_into().map_err(|_| {
            bad(format!("{} bytes, a key is {KEY_LEN} (e.g. head -c {KEY_LEN} /dev/urandom)", bytes.len()))
        })?;
        Ok(RunKey(key))
    }

    /// Writes a fresh key to a new file, owner-only (it must not exist yet).
    pub fn create_file(path: &std::path::Path) -> Result<RunKey, BusError> {
        use std::os::unix::fs::OpenOptionsExt;
        let key = RunKey::generate()?;
        let io = |e: std::io::Error| BusError::Io {
            what: format!("creating run key file {}", path.display()),
            source: e,
        };
        let mut f =
            std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(path).map_err(io)?;
        std::io::Write::write_all(&mut f, &key.0).map_err(io)?;
        Ok(key)
    }

    /// The key of one use of this key, named by `context`: HMAC-SHA256 of the context under
    /// this key. Each topic of each instance signs with its own ([`crate::Bus::topic_key`]),
    /// so a message signed for one topic or instance is refused on another, though every
    /// process of a deployment shares one key file.
    pub fn derive(&self, context: &str) -> RunKey {
        let mut mac = <Hmac<Sha256>>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(b"dualpath-topic-key\0");
        mac.update(context.as_bytes());
        let mut key = [0u8; KEY_LEN];
        key.copy_from_slice(&mac.finalize().into_bytes()[..KEY_LEN]);
        RunKey(key)
    }

    /// The key of one supervisor run under this key (a key file that outlives supervisor
    /// starts): HMAC-SHA256 of the session under this key. Every topic but
    /// [`crate::Topic::Session`] signs with a key derived from it, so a message of one
    /// supervisor run verifies in no other ([`crate::session`]).
    pub fn for_session(&self, session: &crate::RunSession) -> RunKey {
        let mut mac = <Hmac<Sha256>>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        mac.update(b"dualpath-session-key\0");
        mac.update(&session.boot_id);
        mac.update(&session.started_ns.to_le_bytes());
        mac.update(&session.nonce);
        let mut key = [0u8; KEY_LEN];
        key.copy_from_slice(&mac.finalize().into_bytes()[..KEY_LEN]);
        RunKey(key)
    }

    fn mac(&self, fields: &dyn MacFields) -> Hmac<Sha256> {
        let mut mac = <Hmac<Sha256>>::new_from_slice(&self.0).expect("HMAC takes a key of any length");
        fields.feed(&mut MacInput(&mut mac));
        mac
    }

    /// The MAC of `fields`.
    pub(crate) fn sign(&self, fields: &dyn MacFields) -> [u8; MAC_LEN] {
        let tag = self.mac(fields).finalize().into_bytes();
        let mut out = [0u8; MAC_LEN];
        out.copy_from_slice(&tag[..MAC_LEN]);
        out
    }

    /// Checks `tag` against the MAC of `fields` (in constant time).
    pub(crate) fn verify(&self, fields: &dyn MacFields, tag: &[u8; MAC_LEN]) -> Result<(), RejectedMessage> {
        self.mac(fields).verify_truncated_left(tag).map_err(|_| RejectedMessage::BadMac)
    }
}

/// Fills `buf` from the kernel's random source (`getrandom`); `what` names it in an error.
pub(crate) fn fill_random(buf: &mut [u8], what: &str) -> Result<(), BusError> {
    let mut filled = 0;
    while filled < buf.len() {
        // SAFETY: the pointer and length describe the unfilled tail of `buf`.
        let n = unsafe { libc::getrandom(buf[filled..].as_mut_ptr().cast(), buf.len() - filled, 0) };
        if n < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(BusError::Io { what: format!("drawing {what} (getrandom)"), source: e });
        }
        filled += n as usize;
    }
    Ok(())
}

/// What a message feeds to its MAC, field by field (never raw struct bytes, whose padding is
/// not defined).
pub(crate) struct MacInput<'a>(&'a mut Hmac<Sha256>);

impl MacInput<'_> {
    pub(crate) fn bytes(&mut self, b: &[u8]) {
        self.0.update(b);
    }
}

/// A value that feeds its fields to a MAC in a fixed order.
pub(crate) trait MacFields {
    fn feed(&self, m: &mut MacInput<'_>);
}

/// Implements [`MacFields`] for a struct by feeding the named fields in the order given.
macro_rules! mac_fields {
    ($t:ty { $($field:ident),+ $(,)? }) => {
        impl $crate::auth::MacFields for $t {
            fn feed(&self, m: &mut $crate::auth::MacInput<'_>) {
                $( $crate::auth::MacFields::feed(&self.$field, m); )+
            }
        }
    };
}
pub(crate) use mac_fields;

macro_rules! mac_le_bytes {
    ($($t:ty),*) => {$(
        impl MacFields for $t {
            fn feed(&self, m: &mut MacInput<'_>) {
                m.bytes(&self.to_le_bytes());
            }
        }
    )*};
}
mac_le_bytes!(u16, u32, u64, f32);

impl<const N: usize> MacFields for [u8; N] {
    fn feed(&self, m: &mut MacInput<'_>) {
        m.bytes(self);
    }
}

impl<const N: usize> MacFields for [u64; N] {
    fn feed(&self, m: &mut MacInput<'_>) {
        for x in self {
            x.feed(m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_key_crosses_a_pipe_and_a_changed_field_fails_the_mac() {
        let key = RunKey::generate().unwrap();
        let fd = key.send_to_child().unwrap();
        let got = RunKey::read_from_fd(std::os::fd::IntoRawFd::into_raw_fd(fd)).unwrap();
        assert_eq!(got, key);
        assert_eq!(format!("{key:?}"), "RunKey(..)");
        let tag = key.sign(&7u64);
        assert!(key.verify(&7u64, &tag).is_ok());
        assert_eq!(key.verify(&8u64, &tag), Err(RejectedMessage::BadMac));
        assert!(RunKey::from_bytes([1; KEY_LEN]).verify(&7u64, &tag).is_err());
        assert!(RunKey::read_from_fd(-1).is_err());
    }

    #[test]
    fn a_key_file_of_the_wrong_size_is_refused_before_it_is_read() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("dualpath-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("huge.key");
        // 200 MB, sparse: reading it whole is what the check avoids.
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(200 << 20).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        let e = RunKey::read_from_file(&path).unwrap_err().to_string();
        assert!(e.contains("209715200 bytes, a key is 32"), "{e}");
        f.set_len(KEY_LEN as u64).unwrap();
        assert!(RunKey::read_from_file(&path).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
