//! Minimal NumPy `.npy` (format 1.0/2.0) reader and writer for little-endian f32/f64 arrays.
//!
//! Used for SfMLearner-style depth predictions (N×h×w float32) and the test fixtures.

use std::io::Read;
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
    /// The array handed to the writer does not match its shape.
    #[error("{path}: {reason}")]
    Format {
        /// File that failed.
        path: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The file is not a valid `.npy` array of a supported type.
    #[error("{path}: {problem}")]
    Invalid {
        /// File that failed.
        path: String,
        /// What is wrong with it.
        problem: NpyProblem,
    },
}

/// What is wrong with the bytes of a `.npy` file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NpyProblem {
    /// The file does not start with `\x93NUMPY`.
    #[error("not a .npy file (bad magic)")]
    BadMagic,
    /// A format version this reader does not know.
    #[error("unsupported .npy version {0}")]
    Version(u8),
    /// The file ends inside its header.
    #[error("truncated header")]
    TruncatedHeader,
    /// The header is not text.
    #[error("header is not text")]
    HeaderNotText,
    /// The header is not a `{...}` dictionary.
    #[error("header is not a dictionary: `{0}`")]
    HeaderNotDict(String),
    /// A required header key is absent.
    #[error("header has no '{0}'")]
    MissingKey(&'static str),
    /// A dtype other than little-endian float32 / float64.
    #[error("unsupported dtype {0}; expected little-endian float32 or float64")]
    Dtype(String),
    /// `fortran_order` is `True`.
    #[error("Fortran-order arrays are not supported")]
    FortranOrder,
    /// `fortran_order` is neither `True` nor `False`.
    #[error("fortran_order must be True or False, found `{0}`")]
    BadFortranOrder(String),
    /// The shape is not a `( … )` tuple.
    #[error("malformed shape `{0}`: expected a tuple like (2, 3)")]
    MalformedShape(String),
    /// A shape entry is not a non-negative integer.
    #[error("bad shape entry '{0}'")]
    ShapeEntry(String),
    /// The shape is `()` (a scalar).
    #[error("shape () is a scalar; expected an array")]
    ScalarShape,
    /// An axis of length 0.
    #[error("shape {0:?} has an axis of length 0 (an empty array)")]
    ZeroDimension(Vec<usize>),
    /// The element count or byte size does not fit in memory addresses.
    #[error("shape {0:?} is too large (its byte size overflows)")]
    ShapeOverflow(Vec<usize>),
    /// The data section does not match the shape.
    #[error("data is {got} bytes, shape {shape:?} needs {want}")]
    DataSize {
        /// Bytes after the header.
        got: usize,
        /// The header's shape.
        shape: Vec<usize>,
        /// Bytes the shape needs.
        want: usize,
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

/// The text after `'key':` in the header; an absent key is an error naming it.
fn header_value<'a>(header: &'a str, key: &'static str) -> Result<&'a str, NpyProblem> {
    let quoted = format!("'{key}'");
    let pos = header.find(&quoted).ok_or(NpyProblem::MissingKey(key))?;
    let rest = &header[pos + quoted.len()..];
    let rest = rest
        .trim_start()
        .strip_prefix(':')
        .ok_or(NpyProblem::MissingKey(key))?;
    Ok(rest.trim_start())
}

/// At most 40 characters of header text, control characters escaped, for one-line messages.
fn shown(text: &str) -> String {
    let mut out = String::new();
    for c in text.chars().take(40) {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

/// Parses the `'shape': (a, b, …)` tuple with checked arithmetic on the element count.
fn parse_shape(value: &str) -> Result<Vec<usize>, NpyProblem> {
    let snippet = || shown(value);
    let inner = value
        .strip_prefix('(')
        .and_then(|v| v.split_once(')'))
        .map(|(inner, _)| inner)
        .ok_or_else(|| NpyProblem::MalformedShape(snippet()))?;
    if inner.contains('(') {
        return Err(NpyProblem::MalformedShape(snippet()));
    }
    let mut shape = Vec::new();
    let parts: Vec<&str> = inner.split(',').collect();
    for (k, part) in parts.iter().enumerate() {
        let p = part.trim();
        // Only the last part may be empty: `(3,)` is a tuple, `(,3)` and `(3,,4)` are not.
        if p.is_empty() && k + 1 == parts.len() && k > 0 {
            continue;
        }
        if p.is_empty() && parts.len() == 1 {
            continue;
        }
        let d = p
            .parse::<usize>()
            .map_err(|_| NpyProblem::ShapeEntry(shown(p)))?;
        shape.push(d);
    }
    if shape.is_empty() {
        return Err(NpyProblem::ScalarShape);
    }
    if shape.contains(&0) {
        return Err(NpyProblem::ZeroDimension(shape));
    }
    Ok(shape)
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
    parse_npy(&bytes, path)
}

/// Parses the bytes of a `.npy` file; `path` only names the source in errors. Never panics:
/// every malformed header, shape or size is an [`NpyError::Invalid`].
pub fn parse_npy(bytes: &[u8], path: &Path) -> Result<NpyArray, NpyError> {
    parse_npy_bytes(bytes).map_err(|problem| NpyError::Invalid {
        path: path.display().to_string(),
        problem,
    })
}

fn parse_npy_bytes(bytes: &[u8]) -> Result<NpyArray, NpyProblem> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(NpyProblem::BadMagic);
    }
    let (hlen, hstart) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            let b = bytes.get(8..12).ok_or(NpyProblem::TruncatedHeader)?;
            (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize, 12)
        }
        v => return Err(NpyProblem::Version(v)),
    };
    let hend = hstart
        .checked_add(hlen)
        .ok_or(NpyProblem::TruncatedHeader)?;
    let header = bytes.get(hstart..hend).ok_or(NpyProblem::TruncatedHeader)?;
    let header = std::str::from_utf8(header).map_err(|_| NpyProblem::HeaderNotText)?;
    let dict = header.trim();
    if !(dict.starts_with('{') && dict.ends_with('}')) {
        return Err(NpyProblem::HeaderNotDict(shown(dict)));
    }
    let descr = header_value(header, "descr")?;
    let elem = if descr.starts_with("'<f4'") {
        4
    } else if descr.starts_with("'<f8'") {
        8
    } else {
        return Err(NpyProblem::Dtype(shown(
            descr.split(',').next().unwrap_or(""),
        )));
    };
    let fortran = header_value(header, "fortran_order")?;
    if fortran.starts_with("True") {
        return Err(NpyProblem::FortranOrder);
    }
    if !fortran.starts_with("False") {
        return Err(NpyProblem::BadFortranOrder(shown(
            fortran.split(',').next().unwrap_or(""),
        )));
    }
    let shape = parse_shape(header_value(header, "shape")?)?;
    let want = shape
        .iter()
        .try_fold(elem, |acc: usize, &d| acc.checked_mul(d))
        .ok_or_else(|| NpyProblem::ShapeOverflow(shape.clone()))?;
    let body = &bytes[hend..];
    if body.len() != want {
        return Err(NpyProblem::DataSize {
            got: body.len(),
            shape,
            want,
        });
    }
    let data = if elem == 4 {
        body.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        body.chunks_exact(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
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
    crate::io::write_atomic(path, &out).map_err(|e| NpyError::Io {
        path: path.display().to_string(),
        source: e.source,
    })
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
        assert!(parse_npy(b"hello world", Path::new("h.npy")).is_err());
        let dir = std::env::temp_dir().join(format!("vo-npy2-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("b.npy");
        write_npy_f32(&p, &[4], &[1.0, 2.0, 3.0, 4.0]).unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        bytes.truncate(bytes.len() - 4);
        let err = parse_npy(&bytes, &p).unwrap_err().to_string();
        assert!(err.contains("needs"), "{err}");
    }

    /// A format-1.0 file with the given header dictionary and `body` bytes of data.
    fn npy_with_header(dict: &str, body: usize) -> Vec<u8> {
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        let header = format!("{dict}\n");
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        out.extend(std::iter::repeat_n(0u8, body));
        out
    }

    fn problem(dict: &str, body: usize) -> (NpyProblem, String) {
        let e = parse_npy(&npy_with_header(dict, body), Path::new("x/d.npy")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("x/d.npy: "), "{msg}");
        match e {
            NpyError::Invalid { problem, .. } => (problem, msg),
            other => panic!("expected Invalid, got {other:?}"),
        }
    }

    #[test]
    fn header_problems_are_typed_errors_naming_the_file() {
        let ok = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
        let a = parse_npy(&npy_with_header(ok, 24), Path::new("a.npy")).unwrap();
        assert_eq!(a.shape, vec![2, 3]);
        let one = "{'descr': '<f8', 'fortran_order': False, 'shape': (3,), }";
        assert_eq!(
            parse_npy(&npy_with_header(one, 24), Path::new("a"))
                .unwrap()
                .shape,
            vec![3]
        );

        // Overflow of the element count and of the byte size.
        let (p, msg) = problem(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (18446744073709551615, 2), }",
            0,
        );
        assert!(matches!(p, NpyProblem::ShapeOverflow(_)), "{msg}");
        assert!(msg.contains("too large"), "{msg}");
        let (p, _) = problem(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (4611686018427387904,), }",
            0,
        );
        assert!(matches!(p, NpyProblem::ShapeOverflow(_)));
        // A shape entry beyond usize.
        let (p, msg) = problem(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999999,), }",
            0,
        );
        assert!(matches!(p, NpyProblem::ShapeEntry(_)), "{msg}");
        // Zero dimensions: an empty axis and a scalar.
        let (p, msg) = problem(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (0, 3), }",
            0,
        );
        assert_eq!(p, NpyProblem::ZeroDimension(vec![0, 3]));
        assert!(msg.contains("axis of length 0"), "{msg}");
        let (p, msg) = problem("{'descr': '<f4', 'fortran_order': False, 'shape': (), }", 4);
        assert_eq!(p, NpyProblem::ScalarShape, "{msg}");
        // Reversed and missing brackets, empty entries.
        for bad in [")2, 3(", "[2, 3]", "(2, 3", "(,3)", "(2,,3)", "((2, 3))"] {
            let dict = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {bad}, }}");
            let (p, msg) = problem(&dict, 24);
            assert!(
                matches!(p, NpyProblem::MalformedShape(_) | NpyProblem::ShapeEntry(_)),
                "{bad}: {msg}"
            );
        }
        // Fortran order, a bad fortran_order and wrong dtypes.
        let (p, msg) = problem(
            "{'descr': '<f4', 'fortran_order': True, 'shape': (2,), }",
            8,
        );
        assert_eq!(p, NpyProblem::FortranOrder);
        assert!(
            msg.contains("Fortran-order arrays are not supported"),
            "{msg}"
        );
        let (p, _) = problem("{'descr': '<f4', 'fortran_order': 1, 'shape': (2,), }", 8);
        assert_eq!(p, NpyProblem::BadFortranOrder("1".into()));
        for dtype in ["'>f4'", "'<i4'", "'|u1'", "'<f2'"] {
            let dict = format!("{{'descr': {dtype}, 'fortran_order': False, 'shape': (2,), }}");
            let (p, msg) = problem(&dict, 8);
            assert_eq!(p, NpyProblem::Dtype(dtype.into()));
            assert!(
                msg.contains("expected little-endian float32 or float64"),
                "{msg}"
            );
        }
        // Missing keys, not a dictionary, truncated and non-text headers, unknown versions.
        let (p, _) = problem("{'descr': '<f4', 'shape': (2,), }", 8);
        assert_eq!(p, NpyProblem::MissingKey("fortran_order"));
        let (p, _) = problem("'descr': '<f4'", 8);
        assert!(matches!(p, NpyProblem::HeaderNotDict(_)));
        let mut trunc = npy_with_header(ok, 24);
        trunc[8] = 0xff;
        trunc[9] = 0xff;
        let e = parse_npy(&trunc, Path::new("t.npy"))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "t.npy: truncated header");
        let mut v9 = npy_with_header(ok, 24);
        v9[6] = 9;
        let e = parse_npy(&v9, Path::new("v.npy")).unwrap_err().to_string();
        assert_eq!(e, "v.npy: unsupported .npy version 9");
        let mut v2 = npy_with_header(ok, 24);
        v2[6] = 2;
        v2.truncate(11);
        let e = parse_npy(&v2, Path::new("v.npy")).unwrap_err().to_string();
        assert_eq!(e, "v.npy: truncated header");
        let mut bin = npy_with_header(ok, 24);
        bin[12] = 0xff;
        let e = parse_npy(&bin, Path::new("b.npy")).unwrap_err().to_string();
        assert_eq!(e, "b.npy: header is not text");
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
