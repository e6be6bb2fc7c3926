//! Feeds arbitrary bytes to the parser and the validator. Beyond "never
//! panics", it checks the writer/parser contract on every input that parses:
//! writing the value back and parsing again gives the same value.
#![no_main]

use dualpath_scot::{check_output, parse_output, Output};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = check_output(text);
    if let Ok(output) = parse_output(text) {
        let written = output.to_string();
        let again = parse_output(&written).expect("canonical text parses");
        assert_eq!(again, output);
        if let Output::Slow(scot) = &output {
            assert_eq!(scot.to_string(), written);
        }
    }
});
