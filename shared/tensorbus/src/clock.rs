//! Producer timestamps: CLOCK_MONOTONIC nanoseconds, comparable across the processes of one
//! machine (unlike `std::time::Instant`, whose value cannot be shared).

/// Nanoseconds of CLOCK_MONOTONIC (since boot, excluding suspend). Every process of the
/// machine reads the same clock, so a producer's `end_ns` and a consumer's receive time give
/// the hop latency.
pub fn monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// Nanoseconds of CLOCK_BOOTTIME (since boot, suspend included): what orders the supervisor
/// runs of one boot (`crate::session`), since a suspend between two starts still counts.
pub fn boottime_ns() -> u64 {
    clock_ns(libc::CLOCK_BOOTTIME)
}

fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC and CLOCK_BOOTTIME exist on
    // every supported Linux kernel, so the call cannot fail with valid arguments.
    let rc = unsafe { libc::clock_gettime(clock, &mut ts) };
    debug_assert_eq!(rc, 0, "clock_gettime({clock}) failed");
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

#[cfg(test)]
mod tests {
    #[test]
    fn monotonic_never_goes_back() {
        let a = super::monotonic_ns();
        let b = super::monotonic_ns();
        assert!(a > 0 && b >= a);
    }
}
