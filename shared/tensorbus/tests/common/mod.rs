//! Helpers shared by the integration tests.
#![allow(dead_code)]

use dualpath_tensorbus::{instance_files, Bus, BusOptions, InstanceId, StageId};

/// A fresh instance id per test, so parallel tests never share a service or a file.
pub fn instance(tag: &str) -> InstanceId {
    InstanceId::unique(tag)
}

/// Logging on, a fresh instance for `tag`, and this process's bus on it as `stage`.
pub fn joined(tag: &str, stage: StageId) -> (InstanceId, Bus) {
    init_tracing();
    let id = instance(tag);
    let bus = Bus::open(&id, stage, BusOptions::default()).unwrap();
    (id, bus)
}

/// The mapping of this process that contains `addr`: (start, end, path) from /proc/self/maps.
pub fn mapping_of(addr: usize) -> Option<(usize, usize, String)> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    for line in maps.lines() {
        let mut parts = line.split_whitespace();
        let range = parts.next()?;
        let (lo, hi) = range.split_once('-')?;
        let lo = usize::from_str_radix(lo, 16).ok()?;
        let hi = usize::from_str_radix(hi, 16).ok()?;
        if (lo..hi).contains(&addr) {
            let path = parts.nth(4).unwrap_or("").to_owned();
            return Some((lo, hi, path));
        }
    }
    None
}

/// Asserts that `[addr, addr + len)` lies inside one shared-memory mapping of `instance`
/// (a /dev/shm file carrying the instance prefix): the data was not copied to the heap.
pub fn assert_in_instance_shm(addr: usize, len: usize, instance: &InstanceId) {
    let (lo, hi, path) = mapping_of(addr).unwrap_or_else(|| panic!("{addr:#x} is not mapped"));
    let prefix = dualpath_tensorbus::instance_prefix(instance, &BusOptions::default()).unwrap();
    assert!(
        path.starts_with(&format!("/dev/shm/{prefix}")),
        "{addr:#x} lies in {path:?}, not in a /dev/shm segment of {prefix}"
    );
    assert!(addr + len <= hi && addr >= lo, "{addr:#x}+{len} overruns mapping {lo:#x}-{hi:#x}");
}

/// Asserts that no file of `instance` is left in /dev/shm or under iceoryx2's root path.
pub fn assert_no_files(instance: &InstanceId) {
    let files = instance_files(instance, &BusOptions::default()).unwrap();
    assert!(files.is_empty(), "files of {instance} left behind: {files:?}");
}

/// Sets up a tracing subscriber once (so rejection warnings show with --nocapture).
pub fn init_tracing() {
    use std::sync::Once;
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = tracing_subscriber::fmt()
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .with_test_writer()
            .try_init();
    });
}
