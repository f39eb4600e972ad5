//! Property test of the `.npy` reader (issue 21): hostile bytes never panic or hang, and every
//! error names the file.

#[path = "support/mutations.rs"]
mod mutations;

use std::path::Path;
use std::time::Instant;

use proptest::prelude::*;
use vo_geometry::npy::parse_npy;

const PATH: &str = "fake/dir/depth.npy";

fn valid_npy(dict: &str, body: &[u8]) -> Vec<u8> {
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    let header = format!("{dict}\n");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(body);
    out
}

fn f4() -> Vec<u8> {
    let body: Vec<u8> = (0..6).flat_map(|i| (i as f32).to_le_bytes()).collect();
    valid_npy(
        "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }",
        &body,
    )
}

proptest! {
    #![proptest_config(mutations::config(3000))]

    #[test]
    fn npy_never_panics_and_errors_name_the_file(bytes in mutations::hostile(f4())) {
        let t0 = Instant::now();
        let r = parse_npy(&bytes, Path::new(PATH));
        if let Ok(a) = &r {
            let count: usize = a.shape.iter().product();
            prop_assert_eq!(count, a.data.len());
        }
        mutations::check(r, PATH, t0)?;
    }

    #[test]
    fn npy_shapes_of_any_size_are_checked(
        dims in proptest::collection::vec(any::<u64>(), 0..5),
        f8 in any::<bool>(),
        body in 0usize..64,
    ) {
        let shape: Vec<String> = dims.iter().map(u64::to_string).collect();
        let dict = format!(
            "{{'descr': '<f{}', 'fortran_order': False, 'shape': ({},), }}",
            if f8 { 8 } else { 4 },
            shape.join(", ")
        );
        let t0 = Instant::now();
        mutations::check(parse_npy(&valid_npy(&dict, &vec![0; body]), Path::new(PATH)), PATH, t0)?;
    }
}
