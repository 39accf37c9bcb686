//! `ptpdata bench …` as a library: each benchmark prints ptpdata next to a named reference (a
//! Python library, the ffmpeg command line, memcpy, local disk), measured in one run, so that a
//! ratio never compares numbers from two machines or two days.
//!
//! Each module is one benchmark: its options (`clap` arguments, which `ptpdata bench` nests
//! as subcommands) and its `run`. The benchmarks time `ptpdata` commands as child processes of the
//! binary they run in ([`std::env::current_exe`]), so that what is measured is what a user types.
//!
//! - [`process`]: run a child process to completion and report its wall time and peak RSS;
//! - [`output`]: the tables' and `--json`'s formatting;
//! - [`ingest`], [`sampler`], [`cache`], [`train`], [`lerobot`], [`zarr`], [`mcap`],
//!   [`collect`], [`threads`], [`s3`]: the benchmarks.

pub mod cache;
pub mod collect;
pub mod ingest;
pub mod lerobot;
pub mod mcap;
pub mod output;
pub mod process;
pub mod s3;
pub mod sampler;
pub mod threads;
pub mod train;
pub mod zarr;

/// What a benchmark can fail with.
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
    /// A benchmark cannot go on: a reference is missing, or a result disagrees with what was
    /// measured on the other side.
    #[error("{0}")]
    Check(String),
    /// A step failed; `what` says which.
    #[error("{what}: {source}")]
    Step {
        /// What was being done.
        what: String,
        /// Why.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A file could not be read or written.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// A result could not be read or written as JSON.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A store could not be read or written.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
    /// Ingest failed.
    #[error(transparent)]
    Ingest(#[from] ptpdata_ingest::Error),
    /// The sampler refused.
    #[error(transparent)]
    Sampler(#[from] ptpdata_sampler::Error),
    /// The cache refused.
    #[error(transparent)]
    Cache(#[from] ptpdata_cache_store::Error),
    /// Training failed.
    #[error(transparent)]
    Trainer(#[from] ptpdata_trainer::Error),
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] ptpdata_sim::Error),
    /// An MCAP recording could not be written.
    #[error(transparent)]
    Mcap(#[from] ::mcap::McapError),
    /// libtorch failed.
    #[error(transparent)]
    Torch(#[from] ptpdata_trainer::tch::TchError),
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Says what was being done when a step failed (`.context("…")`, `.with_context(|| …)`), on a
/// `Result` (the cause is kept as the source) or an `Option` (`None` becomes [`Error::Check`]).
pub trait Context<T> {
    /// The step, named.
    fn context(self, what: impl std::fmt::Display) -> Result<T>;
    /// The step, named when it fails.
    fn with_context<S: std::fmt::Display>(self, what: impl FnOnce() -> S) -> Result<T>;
}

impl<T, E: std::error::Error + Send + Sync + 'static> Context<T> for std::result::Result<T, E> {
    fn context(self, what: impl std::fmt::Display) -> Result<T> {
        self.map_err(|e| Error::Step {
            what: what.to_string(),
            source: Box::new(e),
        })
    }
    fn with_context<S: std::fmt::Display>(self, what: impl FnOnce() -> S) -> Result<T> {
        self.map_err(|e| Error::Step {
            what: what().to_string(),
            source: Box::new(e),
        })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, what: impl std::fmt::Display) -> Result<T> {
        self.ok_or_else(|| Error::Check(what.to_string()))
    }
    fn with_context<S: std::fmt::Display>(self, what: impl FnOnce() -> S) -> Result<T> {
        self.ok_or_else(|| Error::Check(what().to_string()))
    }
}

/// Returns [`Error::Check`] with a formatted message.
#[macro_export]
macro_rules! bail {
    ($($t:tt)*) => {
        return Err($crate::Error::Check(format!($($t)*)))
    };
}

/// Returns [`Error::Check`] with a formatted message unless `cond` holds.
#[macro_export]
macro_rules! ensure {
    ($cond:expr, $($t:tt)*) => {
        if !$cond {
            $crate::bail!($($t)*);
        }
    };
}
