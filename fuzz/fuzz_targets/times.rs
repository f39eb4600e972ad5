//! Fuzz target `times`: the parser the property tests call, fed arbitrary bytes; a panic or an
//! error that does not name the file is a finding (see fuzz/README.md).

#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use vo_data::odometry::parse_times;

const PATH: &str = "fuzz/input";

/// Every error must name the file it is about, on one line.
fn named<T, E: std::fmt::Display>(r: Result<T, E>) {
    if let Err(e) = r {
        let msg = e.to_string();
        assert!(msg.contains(PATH) && !msg.contains('\n'), "{msg}");
    }
}

fuzz_target!(|data: &[u8]| {
    named(parse_times(&String::from_utf8_lossy(data), Path::new(PATH)));
});
