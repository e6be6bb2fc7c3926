//! Arbitrary bytes as a tensor message (header, then payload) and as each fixed message: the
//! checks every reader runs must judge them without panicking or reading out of bounds.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    dualpath_tensorbus::check_raw_message(data);
});
