//! The paper's comparison as a library: what `ptpdata experiment` measures and how it reports
//! it, apart from the command line that starts it, so that a change to how the experiment
//! measures touches only this crate and other front ends (the Python package) can reuse it.
//!
//! - [`stats`]: the exact sign test and the paired comparisons on shared units;
//! - [`report`]: `results.md` from `results.json`.
//!
//! The plan, the step runner and the offline decision measure still live in the CLI's
//! `commands/experiment.rs` (moving them here is the next step of issue 31).

pub mod report;
pub mod stats;

pub use report::results_md;
pub use stats::{paired, paired_comparisons, sign_test};

/// What reading an experiment's files can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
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
