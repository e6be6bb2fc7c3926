//! Arbitrary bytes as a `scenes.jsonl`: every line is a frame, a bad-input frame or a skipped
//! line, never a panic.
#![no_main]

use dualpath_pipeline::scene::{parse_scenes, ImagePaths};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = parse_scenes(data, std::path::Path::new("/scenes"), ImagePaths::Confined);
});
