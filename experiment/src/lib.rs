//! The paper's comparison as a library: what `ptpdata experiment` measures and how it reports
//! it, apart from the command line that starts it, so that a change to how the experiment
//! measures touches only this crate and other front ends (the Python package) can reuse it.
//!
//! - [`plan`]: what was asked ([`Request`]) and what will run ([`Plan`]), with the defaults of
//!   the full and `--quick` runs and the paper's three variants;
//! - [`Request::run`] (`run.rs`, with the step command lines in `jobs.rs`): the experiment
//!   itself, resumable, writing `results.{json,md,png}`;
//! - [`runner`]: the steps as child processes, each as soon as its inputs exist, with markers
//!   that make a rerun resume;
//! - [`offline`]: the offline decision measure on held-out demonstrations;
//! - [`stats`]: the exact sign test and the paired comparisons on shared units;
//! - [`report`]: `results.md` and `results.png` from `results.json`;
//! - [`closed_loop`]: a trained policy, a replay and a store's scene for `ptpdata eval`;
//! - [`plot`]: the PNG charts (also `loss.png` of a training run and `ptpdata view --png`).
//!
//! `ptpdata experiment` parses its arguments into a [`Request`] and calls [`Request::run`].

use std::path::PathBuf;

pub mod closed_loop;
mod jobs;
pub mod offline;
pub mod plan;
pub mod plot;
pub mod report;
mod run;
pub mod runner;
pub mod stats;

pub use offline::{Offline, OfflineReport};
pub use plan::{Plan, Request};
pub use report::{results_md, results_plot};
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
    /// The request cannot run as asked (an unknown variant, an option this task or store
    /// cannot serve); nothing was written.
    #[error("{0}")]
    Invalid(String),
    /// A store that was named could not be opened.
    #[error("cannot open the store {}: {source}", path.display())]
    OpenStore {
        /// The store.
        path: PathBuf,
        /// Why.
        #[source]
        source: ptpdata_schemas::Error,
    },
    /// A PNG could not be encoded.
    #[error("{}: cannot write the PNG: {source}", path.display())]
    Png {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: png::EncodingError,
    },
    /// The offline measure cannot be made on these demonstrations or with this policy.
    #[error("offline decision measure: {0}")]
    Offline(String),
    /// A policy checkpoint could not be loaded.
    #[error("cannot load {}: {source}", path.display())]
    Policy {
        /// The checkpoint.
        path: PathBuf,
        /// Why.
        #[source]
        source: ptpdata_trainer::Error,
    },
    /// Sampling from a policy or scoring it failed.
    #[error(transparent)]
    Trainer(#[from] ptpdata_trainer::Error),
    /// A store could not be read.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
    /// An embedding cache could not be opened or read.
    #[error(transparent)]
    Cache(#[from] ptpdata_cache_store::Error),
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

/// An I/O error on `path`, saying what was being done (`.map_err(io(path, "cannot read"))`).
pub(crate) fn io<'a>(
    path: &'a std::path::Path,
    what: &'a str,
) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        path: path.into(),
        what: what.into(),
        source,
    }
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
