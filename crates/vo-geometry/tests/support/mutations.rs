//! Hostile inputs for the parsers' property tests (issue 21), shared by every crate's
//! `tests/parsers_prop.rs` through `#[path]`: random bytes, and valid files broken the ways real
//! files break (truncation, a flipped byte, a duplicated / deleted / swapped line, huge numbers,
//! NaN / inf tokens, a UTF-8 BOM, CRLF line ends, an empty file).

#![allow(dead_code)]

use std::time::{Duration, Instant};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestCaseError};

/// Tokens that replace a number: extremes, non-finite spellings and things that only look numeric.
pub const HOSTILE_TOKENS: [&str; 24] = [
    "1e308",
    "1e309",
    "-1e309",
    "1e-320",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "infinity",
    "0",
    "-0",
    "99999999999999999999999999",
    "18446744073709551616",
    "-1",
    "0x10",
    "1.2.3",
    "+",
    "-",
    "e5",
    "1_000",
    "\u{feff}1",
    "１",
    "",
    "\0",
];

/// One way of breaking a file; positions are taken modulo the current length.
#[derive(Debug, Clone)]
pub enum Mutation {
    /// Keep only the first `n` bytes.
    Truncate(usize),
    /// XOR one byte with a non-zero mask.
    Flip(usize, u8),
    /// Insert one byte.
    Insert(usize, u8),
    /// Repeat line `k`.
    DuplicateLine(usize),
    /// Remove line `k`.
    DeleteLine(usize),
    /// Exchange lines `a` and `b`.
    SwapLines(usize, usize),
    /// Replace whitespace-separated token `k` by `HOSTILE_TOKENS[j]`.
    Token(usize, usize),
    /// Prepend a UTF-8 byte-order mark.
    Bom,
    /// Turn every `\n` into `\r\n`.
    Crlf,
    /// Drop everything.
    Empty,
}

fn split_lines(bytes: &[u8]) -> Vec<Vec<u8>> {
    bytes
        .split_inclusive(|&b| b == b'\n')
        .map(<[u8]>::to_vec)
        .collect()
}

impl Mutation {
    /// Applies this mutation to `bytes`.
    pub fn apply(&self, bytes: &mut Vec<u8>) {
        let len = bytes.len();
        match *self {
            Mutation::Truncate(n) => bytes.truncate(n % (len + 1)),
            Mutation::Flip(at, mask) if len > 0 => bytes[at % len] ^= mask | 1,
            Mutation::Insert(at, b) => bytes.insert(at % (len + 1), b),
            Mutation::DuplicateLine(k) | Mutation::DeleteLine(k) | Mutation::SwapLines(k, _) => {
                let mut lines = split_lines(bytes);
                if lines.is_empty() {
                    return;
                }
                let i = k % lines.len();
                match *self {
                    Mutation::DuplicateLine(_) => {
                        let l = lines[i].clone();
                        lines.insert(i, l);
                    }
                    Mutation::DeleteLine(_) => {
                        lines.remove(i);
                    }
                    Mutation::SwapLines(_, b) => {
                        let j = b % lines.len();
                        lines.swap(i, j);
                    }
                    _ => unreachable!(),
                }
                *bytes = lines.concat();
            }
            Mutation::Token(k, j) => {
                let spans: Vec<(usize, usize)> = token_spans(bytes);
                if spans.is_empty() {
                    return;
                }
                let (a, b) = spans[k % spans.len()];
                let tok = HOSTILE_TOKENS[j % HOSTILE_TOKENS.len()].as_bytes();
                bytes.splice(a..b, tok.iter().copied());
            }
            Mutation::Bom => {
                bytes.splice(0..0, "\u{feff}".bytes());
            }
            Mutation::Crlf => {
                *bytes = bytes
                    .iter()
                    .flat_map(|&b| {
                        if b == b'\n' {
                            vec![b'\r', b'\n']
                        } else {
                            vec![b]
                        }
                    })
                    .collect();
            }
            Mutation::Empty => bytes.clear(),
            Mutation::Flip(..) => {}
        }
    }
}

/// Byte ranges of the ASCII-whitespace-separated tokens of `bytes`.
fn token_spans(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, b) in bytes.iter().enumerate() {
        if b.is_ascii_whitespace() {
            if let Some(s) = start.take() {
                out.push((s, i));
            }
        } else if start.is_none() {
            start = Some(i);
        }
    }
    if let Some(s) = start {
        out.push((s, bytes.len()));
    }
    out
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let n = 0usize..4096;
    prop_oneof![
        1 => n.clone().prop_map(Mutation::Truncate),
        1 => (n.clone(), any::<u8>()).prop_map(|(a, m)| Mutation::Flip(a, m)),
        1 => (n.clone(), any::<u8>()).prop_map(|(a, b)| Mutation::Insert(a, b)),
        1 => n.clone().prop_map(Mutation::DuplicateLine),
        1 => n.clone().prop_map(Mutation::DeleteLine),
        1 => (n.clone(), n.clone()).prop_map(|(a, b)| Mutation::SwapLines(a, b)),
        4 => (n.clone(), 0usize..HOSTILE_TOKENS.len()).prop_map(|(k, j)| Mutation::Token(k, j)),
        1 => Just(Mutation::Bom),
        1 => Just(Mutation::Crlf),
        1 => Just(Mutation::Empty),
    ]
}

/// Random bytes, or `valid` broken by one to four mutations (or left intact).
pub fn hostile(valid: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let seed = valid.clone();
    prop_oneof![
        1 => proptest::collection::vec(any::<u8>(), 0..256),
        1 => Just(valid),
        8 => proptest::collection::vec(mutation(), 1..5).prop_map(move |ms| {
            let mut b = seed.clone();
            for m in &ms {
                m.apply(&mut b);
            }
            b
        }),
    ]
}

/// A bounded, reproducible run: `cases` inputs, a fixed seed, nothing written to disk.
pub fn config(cases: u32) -> Config {
    Config {
        cases,
        failure_persistence: None,
        rng_seed: RngSeed::Fixed(0x5eed_0021),
        ..Config::default()
    }
}

/// How long one parse may take before it counts as a hang.
pub const HANG: Duration = Duration::from_secs(2);

/// Checks one parse: it returned in time, and an error names `path`.
pub fn check<T, E: std::fmt::Display>(
    result: Result<T, E>,
    path: &str,
    started: Instant,
) -> Result<(), TestCaseError> {
    prop_assert!(started.elapsed() < HANG, "took {:?}", started.elapsed());
    if let Err(e) = result {
        let msg = e.to_string();
        prop_assert!(msg.contains(path), "error does not name {path}: {msg}");
        prop_assert!(!msg.contains('\n'), "error is not one line: {msg:?}");
    }
    Ok(())
}
