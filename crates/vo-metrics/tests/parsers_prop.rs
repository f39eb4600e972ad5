//! Property tests of the trajectory reader (issue 21): KITTI 12- and 13-column and TUM files,
//! broken every way `support/mutations.rs` knows, never panic or hang, and every error names the
//! file with its line and column.

#[path = "../../vo-geometry/tests/support/mutations.rs"]
mod mutations;

use std::time::Instant;

use proptest::prelude::*;
use vo_metrics::traj::{parse_trajectory, FormatHint};

const PATH: &str = "fake/dir/traj.txt";

const KITTI: &str = "1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00
9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 -1.154865e-03 -2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01
9.999910e-01 1.048972e-03 -4.131348e-03 -9.374345e-02 -1.058514e-03 9.999968e-01 -2.308104e-03 -5.676064e-02 4.128913e-03 2.312456e-03 9.999887e-01 1.716275e+00
";

fn kitti_indexed() -> String {
    KITTI
        .lines()
        .enumerate()
        .map(|(i, l)| format!("{} {l}\n", 3 * i + 1))
        .collect()
}

const TUM: &str = "# timestamp tx ty tz qx qy qz qw
1305031102.175304 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248
1305031102.211214 1.3303 0.6256 1.6464 0.6579 0.6161 -0.2932 -0.3189
1305031102.243211 1.3160 0.6254 1.6302 0.6609 0.6145 -0.2893 -0.3201
";

fn check_parse(bytes: &[u8], hint: FormatHint) -> Result<(), TestCaseError> {
    let text = String::from_utf8_lossy(bytes);
    let t0 = Instant::now();
    let r = parse_trajectory(&text, PATH, hint);
    if let Err(e) = &r {
        let msg = e.to_string();
        // path:line:column: every parse error of a trajectory is located.
        let located = msg
            .strip_prefix(PATH)
            .and_then(|m| m.strip_prefix(':'))
            .map(|m| m.split(':').take(2).all(|n| n.parse::<usize>().is_ok()));
        prop_assert_eq!(located, Some(true), "{}", msg);
    }
    if let Ok(t) = &r {
        for g in &t.t_world_cam {
            prop_assert!(g.translation.iter().all(|v| v.is_finite()));
            prop_assert!(g.rotation.iter().all(|v| v.is_finite()));
        }
    }
    mutations::check(r, PATH, t0)
}

proptest! {
    #![proptest_config(mutations::config(2000))]

    #[test]
    fn kitti_12_column(bytes in mutations::hostile(KITTI.into()), forced in any::<bool>()) {
        check_parse(&bytes, if forced { FormatHint::Kitti } else { FormatHint::Auto })?;
    }

    #[test]
    fn kitti_13_column(bytes in mutations::hostile(kitti_indexed().into_bytes())) {
        check_parse(&bytes, FormatHint::Auto)?;
    }

    #[test]
    fn tum(bytes in mutations::hostile(TUM.into()), forced in any::<bool>()) {
        check_parse(&bytes, if forced { FormatHint::Tum } else { FormatHint::Auto })?;
    }
}

#[test]
fn a_byte_order_mark_and_crlf_are_accepted() {
    let text = format!("\u{feff}{}", KITTI.replace('\n', "\r\n"));
    let t = parse_trajectory(&text, PATH, FormatHint::Auto).unwrap();
    assert_eq!(t.len(), 3);
    let t = parse_trajectory(&format!("\u{feff}{TUM}"), PATH, FormatHint::Auto).unwrap();
    assert_eq!(t.len(), 3);
}
