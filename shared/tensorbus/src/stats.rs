//! Transport counters, shared by the ports of a process, so the pipeline can report bytes
//! moved and bytes copied per frame.

use std::sync::atomic::{AtomicU64, Ordering};

/// Counters of one port (or of several ports sharing the same `Arc<TransportStats>`).
///
/// "Copied" counts only bytes that left or entered shared memory by a copy this crate made
/// on the caller's request ([`crate::TensorSampleMut::write_from`],
/// [`crate::TensorView::to_vec`], [`crate::TensorView::copy_to`]). Writing into a loaned view
/// in place and reading a view in place copy nothing and are counted as sent / viewed bytes.
#[derive(Debug, Default)]
pub struct TransportStats {
    samples_sent: AtomicU64,
    bytes_sent: AtomicU64,
    samples_received: AtomicU64,
    bytes_viewed: AtomicU64,
    bytes_copied: AtomicU64,
    rejected: AtomicU64,
}

/// A copy of the counters at one moment; subtract two to get per-frame figures.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StatsSnapshot {
    /// Samples published.
    pub samples_sent: u64,
    /// Payload bytes published (written in place or copied in).
    pub bytes_sent: u64,
    /// Valid samples received.
    pub samples_received: u64,
    /// Payload bytes of received samples, exposed in place.
    pub bytes_viewed: u64,
    /// Bytes copied into or out of shared memory on request.
    pub bytes_copied: u64,
    /// Messages rejected by validation.
    pub rejected: u64,
}

impl StatsSnapshot {
    /// `self - earlier`, field by field (saturating).
    pub fn since(&self, earlier: &StatsSnapshot) -> StatsSnapshot {
        StatsSnapshot {
            samples_sent: self.samples_sent.saturating_sub(earlier.samples_sent),
            bytes_sent: self.bytes_sent.saturating_sub(earlier.bytes_sent),
            samples_received: self.samples_received.saturating_sub(earlier.samples_received),
            bytes_viewed: self.bytes_viewed.saturating_sub(earlier.bytes_viewed),
            bytes_copied: self.bytes_copied.saturating_sub(earlier.bytes_copied),
            rejected: self.rejected.saturating_sub(earlier.rejected),
        }
    }
}

impl TransportStats {
    /// The current values.
    pub fn snapshot(&self) -> StatsSnapshot {
        StatsSnapshot {
            samples_sent: self.samples_sent.load(Ordering::Relaxed),
            bytes_sent: self.bytes_sent.load(Ordering::Relaxed),
            samples_received: self.samples_received.load(Ordering::Relaxed),
            bytes_viewed: self.bytes_viewed.load(Ordering::Relaxed),
            bytes_copied: self.bytes_copied.load(Ordering::Relaxed),
            rejected: self.rejected.load(Ordering::Relaxed),
        }
    }

    /// Bytes copied so far.
    pub fn bytes_copied(&self) -> u64 {
        self.bytes_copied.load(Ordering::Relaxed)
    }

    pub(crate) fn sent(&self, bytes: usize) {
        self.samples_sent.fetch_add(1, Ordering::Relaxed);
        self.bytes_sent.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    pub(crate) fn received(&self, bytes: usize) {
        self.samples_received.fetch_add(1, Ordering::Relaxed);
        self.bytes_viewed.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    pub(crate) fn copied(&self, bytes: usize) {
        self.bytes_copied.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    pub(crate) fn rejected(&self) {
        self.rejected.fetch_add(1, Ordering::Relaxed);
    }
}
