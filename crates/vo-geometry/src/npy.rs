//! Minimal NumPy `.npy` (format 1.0/2.0) reader and writer for little-endian f32/f64 arrays.
//!
//! Used for SfMLearner-style depth predictions (N×h×w float32) and the test fixtures.

use std::io::{Read, Write};
use std::path::Path;

/// Errors from reading or writing a `.npy` file.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// File that failed.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The file is not a valid `.npy` array of a supported type.
    #[error("{path}: {reason}")]
    Format {
        /// File that failed.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
}

/// A dense array read from a `.npy` file, converted to f32, in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// Shape, outermost first.
    pub shape: Vec<usize>,
    /// Values in row-major (C) order.
    pub data: Vec<f32>,
}

fn fmt_err(path: &Path, reason: impl Into<String>) -> NpyError {
    NpyError::Format {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pos = header.find(&format!("'{key}'"))?;
    let rest = &header[pos + key.len() + 2..];
    let colon = rest.find(':')?;
    Some(rest[colon + 1..].trim_start())
}

/// Reads a little-endian `<f4` or `<f8` C-order `.npy` file into f32 values.
pub fn read_npy(path: &Path) -> Result<NpyArray, NpyError> {
    let io = |source| NpyError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes).map_err(io)?;
    parse_npy(&bytes).map_err(|reason| fmt_err(path, reason))
}

fn parse_npy(bytes: &[u8]) -> Result<NpyArray, String> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err("not a .npy file (bad magic)".into());
    }
    let major = bytes[6];
    let (hlen, hstart) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err("truncated header".into());
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = bytes.get(hstart..hstart + hlen).ok_or("truncated header")?;
    let header = std::str::from_utf8(header).map_err(|_| "header is not text")?;
    let descr = header_value(header, "descr").ok_or("header has no 'descr'")?;
    let elem = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(format!(
            "unsupported dtype {}; expected little-endian float32 or float64",
            descr.split(',').next().unwrap_or("")
        ));
    };
    let fortran = header_value(header, "fortran_order").ok_or("header has no 'fortran_order'")?;
    if fortran.starts_with("True") {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape_s = header_value(header, "shape").ok_or("header has no 'shape'")?;
    let open = shape_s.find('(').ok_or("malformed shape")?;
    let close = shape_s.find(')').ok_or("malformed shape")?;
    let mut shape = Vec::new();
    for part in shape_s[open + 1..close].split(',') {
        let p = part.trim();
        if p.is_empty() {
            continue;
        }
        shape.push(
            p.parse::<usize>()
                .map_err(|_| format!("bad shape entry '{p}'"))?,
        );
    }
    let count: usize = shape.iter().product();
    let body = &bytes[hstart + hlen..];
    if body.len() != count * elem {
        return Err(format!(
            "data is {} bytes, shape {:?} needs {}",
            body.len(),
            shape,
            count * elem
        ));
    }
    let data = if elem == 4 {
        body.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        body.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("chunk of 8")) as f32)
            .collect()
    };
    Ok(NpyArray { shape, data })
}

/// Writes a little-endian float32 C-order `.npy` file (format 1.0).
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), NpyError> {
    let count: usize = shape.iter().product();
    if count != data.len() {
        return Err(fmt_err(
            path,
            format!(
                "shape {:?} needs {} values, got {}",
                shape,
                count,
                data.len()
            ),
        ));
    }
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_txt = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_txt}, }}");
    // Pad so that the data starts on a 64-byte boundary, as NumPy does.
    let total = 10 + header.len() + 1;
    let pad = (64 - total % 64) % 64;
    header.push_str(&" ".repeat(pad));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let io = |source| NpyError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut f = std::fs::File::create(path).map_err(io)?;
    f.write_all(&out).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let dir = std::env::temp_dir().join(format!("vo-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        write_npy_f32(&p, &[2, 3, 4], &data).unwrap();
        let a = read_npy(&p).unwrap();
        assert_eq!(a.shape, vec![2, 3, 4]);
        assert_eq!(a.data, data);
    }

    #[test]
    fn rejects_garbage_and_wrong_size() {
        assert!(parse_npy(b"hello world").is_err());
        let dir = std::env::temp_dir().join(format!("vo-npy2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("b.npy");
        write_npy_f32(&p, &[4], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        bytes.truncate(bytes.len() - 4);
        let err = parse_npy(&bytes).unwrap_err();
        assert!(err.contains("needs"), "{err}");
    }

    #[test]
    fn reads_shared_middlebury_depth() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/middlebury_motorcycle/motorcycle_depth_m.npy");
        if !p.exists() {
            eprintln!("SKIPPED: {} not found (../shared/data absent)", p.display());
            return;
        }
        let a = read_npy(&p).unwrap();
        assert_eq!(a.shape, vec![500, 741]);
    }
}
