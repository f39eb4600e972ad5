//! Fuzz target `trajectory`: the parser the property tests call, fed arbitrary bytes; a panic or an
//! error that does not name the file is a finding (see fuzz/README.md).

#![no_main]

use libfuzzer_sys::fuzz_target;
use vo_metrics::traj::{parse_trajectory, FormatHint};

const PATH: &str = "fuzz/input";

/// Every error must name the file it is about, on one line.
fn named<T, E: std::fmt::Display>(r: Result<T, E>) {
    if let Err(e) = r {
        let msg = e.to_string();
        assert!(msg.contains(PATH) && !msg.contains('\n'), "{msg}");
    }
}

fuzz_target!(|data: &[u8]| {
    // The first byte picks the format hint, so forced formats are fuzzed too.
    let Some((&pick, rest)) = data.split_first() else {
        return;
    };
    let hint = match pick % 3 {
        0 => FormatHint::Auto,
        1 => FormatHint::Kitti,
        _ => FormatHint::Tum,
    };
    let text = String::from_utf8_lossy(rest);
    named(parse_trajectory(&text, PATH, hint));
});
