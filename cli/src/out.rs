//! Standard output that cannot panic (issue 21, "Messages"): `println!` panics when stdout is
//! full (`> /dev/full`) or closed (`| head -c1`); every stdout write of `vo` goes through
//! [`outln!`] / [`out!`] instead, which return a [`StdoutError`] for the caller's `?`.
//!
//! Drop-in use inside any `run(..) -> anyhow::Result<()>`:
//!
//! ```ignore
//! outln!("wrote {}", path.display())?;   // was: println!("wrote {}", path.display());
//! out!("{}", report.table())?;           // was: print!("{}", report.table());
//! ```
//!
//! The cli crate denies `clippy::print_stdout`, so a new `println!` fails the lint.

use std::fmt;
use std::io::{self, Write};

/// A failed write to standard output; `main` exits 1 on it (quietly for a closed pipe).
#[derive(Debug, thiserror::Error)]
#[error("writing to standard output: {0}")]
pub struct StdoutError(#[from] pub io::Error);

impl StdoutError {
    /// True when the reader went away (EPIPE, e.g. `vo ... | head -c1`): nothing to tell it.
    pub fn is_broken_pipe(&self) -> bool {
        self.0.kind() == io::ErrorKind::BrokenPipe
    }
}

/// Writes `args` to the locked stdout and flushes, so a full device is reported here and not
/// lost in a buffer dropped at exit.
pub fn write_fmt(args: fmt::Arguments<'_>) -> Result<(), StdoutError> {
    let mut lock = io::stdout().lock();
    lock.write_fmt(args)?;
    lock.flush()?;
    Ok(())
}

/// `print!` that returns `Result<(), StdoutError>` instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::out::write_fmt(format_args!($($arg)*))
    };
}

/// `println!` that returns `Result<(), StdoutError>` instead of panicking.
macro_rules! outln {
    () => {
        $crate::out::write_fmt(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::out::write_fmt(format_args!("{}\n", format_args!($($arg)*)))
    };
}
