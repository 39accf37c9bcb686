//! The paper's comparison as a library: what `ptpdata experiment` measures and how it reports
//! it, apart from the command line that starts it, so that a change to how the experiment
//! measures touches only this crate and other front ends (the Python package) can reuse it.
//!
//! - [`runner`]: the steps as child processes, each as soon as its inputs exist, with markers
//!   that make a rerun resume;
//! - [`stats`]: the exact sign test and the paired comparisons on shared units;
//! - [`report`]: `results.md` from `results.json`.
//!
//! The plan and the offline decision measure still live in the CLI's `commands/experiment.rs`
//! (moving them here is the next step of issue 31).

use std::path::PathBuf;

pub mod report;
pub mod runner;
pub mod stats;

pub use report::results_md;
pub use runner::{Job, Runner};
pub use stats::{paired, paired_comparisons, sign_test};

/// What running an experiment's steps and reading its files can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or directory could not be read, written, created or moved.
    #[error("{what} {}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// What was being done.
        what: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A marker, plan or results file is not the JSON it should be.
    #[error("{}: {what}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// A step whose record was asked for has not finished.
    #[error("{step} has not finished ({} missing)", marker.display())]
    NotFinished {
        /// The step.
        step: String,
        /// Its marker.
        marker: PathBuf,
    },
    /// A cache step's report names no cache key.
    #[error("{step}: the cache report names no key")]
    NoKey {
        /// The step.
        step: String,
    },
    /// A step's process could not be started or failed.
    #[error(transparent)]
    Process(#[from] ptpdata_bench::Error),
    /// Steps failed (each line: the step and why); the others ran.
    #[error("{} step(s) failed (logs in {}; rerun the same command to retry them):\n{}", failed.len(), logs.display(), failed.join("\n"))]
    StepsFailed {
        /// The experiment's `logs/`.
        logs: PathBuf,
        /// One line per failed step.
        failed: Vec<String>,
    },
    /// A file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A line of an evaluation's `episodes.jsonl` is not an episode record.
    #[error("{path}: line {line}: {what}")]
    Episode {
        /// The file.
        path: String,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        what: String,
    },
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
