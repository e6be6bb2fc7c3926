//! Arbitrary text as a run config: loaded or refused with a message, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = dualpath_pipeline::PipelineConfig::from_toml(text, std::path::Path::new("/configs"));
    }
});
