//! What `ptpdata bench` measures with, as a library (issue 31 moves the benchmarks here one
//! by one; so far the process timer they and the experiment share).
//!
//! - [`process`]: run a child process to completion and report its wall time and peak RSS.

pub mod process;

/// What timing a child process can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The program could not be started.
    #[error("cannot start {command}: {source}")]
    Start {
        /// The command, as `Command`'s `Debug` prints it.
        command: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// It exited unsuccessfully (or was killed).
    #[error("{command} failed: {stderr}")]
    Failed {
        /// The command, as `Command`'s `Debug` prints it.
        command: String,
        /// What it wrote to standard error.
        stderr: String,
    },
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
