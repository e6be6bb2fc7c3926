//! Files a run is pointed at (images, scenes, prompts, configs) and files it writes, handled
//! so that a hostile path cannot block, exhaust or redirect the process.
//!
//! - [`read_regular`] opens without blocking (a FIFO's open would otherwise wait for a
//!   writer), refuses anything but a regular file (a FIFO, a device such as `/dev/zero`, a
//!   directory, a socket) and refuses a file over its byte bound before reading it; the read
//!   itself stops at the bound too, so a file that grows while it is read cannot exceed it.
//! - [`create_output`] replaces the file at a path with a new one and never writes through a
//!   planted symlink or hard link: the old entry is unlinked and the new file is created
//!   exclusively, without following links.

use std::fs::{File, OpenOptions};
use std::io::{self, Read};
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::Path;

/// What kind of file `meta` is, in words (for errors about non-regular files).
fn kind(meta: &std::fs::Metadata) -> &'static str {
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// Reads a whole regular file of at most `max_bytes` bytes. The error (kind `InvalidInput`
/// for a file of the wrong type or size) says what the file is and which bound it broke; the
/// caller adds the path.
pub fn read_regular(path: &Path, max_bytes: u64) -> io::Result<Vec<u8>> {
    let file = OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path)?;
    let meta = file.metadata()?;
    if !meta.is_file() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("is {}, not a regular file", kind(&meta)),
        ));
    }
    if meta.len() > max_bytes {
        return Err(too_large(meta.len(), max_bytes));
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    file.take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(too_large(bytes.len() as u64, max_bytes));
    }
    Ok(bytes)
}

/// As [`read_regular`], as UTF-8 text.
pub fn read_regular_text(path: &Path, max_bytes: u64) -> io::Result<String> {
    String::from_utf8(read_regular(path, max_bytes)?).map_err(|e| {
        io::Error::new(
            io::ErrorKind::InvalidData,
            format!("is not UTF-8 (invalid byte at offset {})", e.utf8_error().valid_up_to()),
        )
    })
}

fn too_large(len: u64, max_bytes: u64) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, format!("is {len} bytes, over the limit of {max_bytes}"))
}

/// Creates `path` as a new, empty regular file (mode 0644 before the umask), replacing what
/// was there. A symlink or hard link at `path` is removed, never written through; a directory
/// at `path` is an error. If something else creates `path` between the removal and the
/// creation, the creation fails instead of following it.
pub fn create_output(path: &Path) -> io::Result<File> {
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.is_dir() => {
            return Err(io::Error::new(io::ErrorKind::InvalidInput, "is a directory"));
        }
        Ok(_) => std::fs::remove_file(path)?,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    OpenOptions::new().write(true).create_new(true).mode(0o644).custom_flags(libc::O_NOFOLLOW).open(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("dualpath-file-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn special_files_and_oversized_files_are_refused() {
        let dir = tmp("read");
        let fifo = dir.join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        let e = read_regular(&fifo, 1 << 20).unwrap_err();
        assert!(e.to_string().contains("a FIFO"), "{e}");
        let e = read_regular(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert!(e.to_string().contains("character device"), "{e}");
        let e = read_regular(&dir, 1 << 20).unwrap_err();
        assert!(e.to_string().contains("a directory"), "{e}");
        let big = dir.join("big");
        std::fs::write(&big, vec![0u8; 100]).unwrap();
        let e = read_regular(&big, 99).unwrap_err();
        assert!(e.to_string().contains("over the limit of 99"), "{e}");
        assert_eq!(read_regular(&big, 100).unwrap().len(), 100);
        std::fs::write(&big, b"ok\xff").unwrap();
        assert!(read_regular_text(&big, 100).unwrap_err().to_string().contains("offset 2"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn outputs_replace_links_instead_of_writing_through_them() {
        use std::io::Write;
        let dir = tmp("write");
        let victim = dir.join("victim");
        std::fs::write(&victim, b"keep").unwrap();
        let out = dir.join("decisions.jsonl");
        std::os::unix::fs::symlink(&victim, &out).unwrap();
        create_output(&out).unwrap().write_all(b"new").unwrap();
        let hard = dir.join("summary.json");
        std::fs::hard_link(&victim, &hard).unwrap();
        create_output(&hard).unwrap().write_all(b"new").unwrap();
        assert_eq!(std::fs::read(&victim).unwrap(), b"keep");
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        assert!(!std::fs::symlink_metadata(&out).unwrap().file_type().is_symlink());
        assert!(create_output(&dir).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
