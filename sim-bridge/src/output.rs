//! Lines to stdout and stderr that survive a closed pipe. `println!` and `eprintln!` panic when
//! the reader has gone (`sim-bridge plot ... | head -1`: EPIPE, since Rust ignores SIGPIPE);
//! [`outln!`] and [`errln!`] instead drop that line and every later one on the same stream, so
//! the command still finishes what it writes to files (CSV, plot, JSON) and exits with success.
//! `rollout --out -`, whose output is stdout itself, stops at the closed pipe
//! ([`is_broken_pipe`]).

use std::io::{self, Write};
use std::sync::atomic::{AtomicBool, Ordering};

static STDOUT_CLOSED: AtomicBool = AtomicBool::new(false);
static STDERR_CLOSED: AtomicBool = AtomicBool::new(false);

/// `println!` that drops its line once stdout's reader has gone; any other write error
/// panics, as `println!` does.
macro_rules! outln {
    ($($arg:tt)*) => { $crate::output::stdout_line(format_args!($($arg)*)) };
}

/// `eprintln!` that drops its line once stderr's reader has gone (and on any other error:
/// there is nowhere left to report it).
macro_rules! errln {
    ($($arg:tt)*) => { $crate::output::stderr_line(format_args!($($arg)*)) };
}

pub(crate) use {errln, outln};

pub fn stdout_line(args: std::fmt::Arguments<'_>) {
    if STDOUT_CLOSED.load(Ordering::Relaxed) {
        return;
    }
    match writeln!(io::stdout().lock(), "{args}") {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => STDOUT_CLOSED.store(true, Ordering::Relaxed),
        Err(e) => panic!("failed printing to stdout: {e}"),
    }
}

pub fn stderr_line(args: std::fmt::Arguments<'_>) {
    if STDERR_CLOSED.load(Ordering::Relaxed) {
        return;
    }
    if let Err(e) = writeln!(io::stderr().lock(), "{args}") {
        if e.kind() == io::ErrorKind::BrokenPipe {
            STDERR_CLOSED.store(true, Ordering::Relaxed);
        }
    }
}

/// Whether `e` is, or was caused by, a write to a pipe whose reader has gone.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.downcast_ref::<io::Error>().is_some_and(|io| io.kind() == io::ErrorKind::BrokenPipe))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_broken_pipe_is_found_under_context() {
        let e = anyhow::Error::from(io::Error::from(io::ErrorKind::BrokenPipe)).context("writing the rollout");
        assert!(is_broken_pipe(&e));
        assert!(!is_broken_pipe(&anyhow::Error::from(io::Error::from(io::ErrorKind::NotFound))));
        assert!(!is_broken_pipe(&anyhow::anyhow!("no io error")));
    }
}
