//! The ptpdata episode store: the on-disk contract every other crate reads and writes.
//!
//! A store is a directory (see `docs/store-format.md` for the byte-level contract):
//!
//! ```text
//! STORE/
//!   manifest.json            commit record, written last: features, provenance, file hashes
//!   episodes.parquet         one row per episode: name, length, row range, part, row group, splits
//!   frames/part-00000.parquet  episode_index, frame_index, timestamp, one column per feature
//!   stats.json               per-feature statistics, global and per episode
//! ```
//!
//! This crate owns that layout and nothing else: it knows no input format (those live in
//! `ptpdata-ingest`) and no training concern. Its key types are [`Feature`] (a typed column),
//! [`StoreWriter`]/[`PartWriter`] (atomic, parallel-friendly writing), [`Store`] (reading by
//! episode or by column), [`StatsBuilder`] and [`validate()`].
//!
//! Why Parquet: any Arrow reader (pyarrow, polars, duckdb) opens the store unchanged, row groups
//! give random access to whole episodes, and zstd keeps images small without a custom codec.
#![warn(missing_docs)]

pub mod episodes;
pub mod feature;
pub mod fsutil;
pub mod manifest;
pub mod part;
pub mod pq;
pub mod reader;
#[cfg(feature = "object-store")]
pub mod remote;
pub mod shard;
pub mod stats;
pub mod validate;
pub mod values;
pub mod writer;

use std::path::{Path, PathBuf};

pub use episodes::EpisodeRecord;
pub use feature::{DType, Feature, FeatureKind};
pub use manifest::{FileEntry, Manifest, SourceInfo};
pub use part::PartWriter;
pub use pq::guard;
pub use reader::Store;
pub use stats::{FeatureStats, StatsBuilder, StoreStats};
pub use validate::{
    validate, validate_with_progress, ByteProgress, NoProgress, Problem, ValidationReport,
};
pub use values::{EpisodeData, Values};
pub use writer::{
    write_store, DatasetMeta, EpisodeInfo, PartOutput, StoreWriter, WriteMode, WriterOptions,
};

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An I/O error on a named path.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The directory is not a (committed) store.
    #[error("{} is not a ptpdata store: {why}", path.display())]
    NotAStore {
        /// The directory.
        path: PathBuf,
        /// Why not.
        why: String,
    },
    /// The target exists and the write mode does not allow touching it.
    #[error("{} already exists; pass --overwrite to replace it or --append to add episodes", .0.display())]
    Exists(PathBuf),
    /// Another process holds the target's write lock and did not let go in time.
    #[error("{} is being written by another process{} (lock file {}); gave up after {waited_s:.0} s — run again when it has finished, or wait longer with --lock-wait", path.display(), holder.map(|p| format!(" (PID {p})")).unwrap_or_default(), lock.display())]
    Busy {
        /// The target.
        path: PathBuf,
        /// Its lock file.
        lock: PathBuf,
        /// The PID recorded by the holder, if any.
        holder: Option<u32>,
        /// Seconds waited.
        waited_s: f64,
    },
    /// The target changed between the start of a write and its commit (a writer that does not
    /// take the lock, or a directory made by hand); the write is not committed.
    #[error("{}: {what} while this write ran; nothing was committed (run it again)", path.display())]
    Changed {
        /// The target.
        path: PathBuf,
        /// What changed.
        what: String,
    },
    /// Appending data whose features differ from the store's.
    #[error("cannot append: the store has features [{store}] but the new data has [{new}]")]
    FeatureMismatch {
        /// The store's features.
        store: String,
        /// The new data's features.
        new: String,
    },
    /// A store file does not hold what the format says.
    #[error("{file}: {what}")]
    Corrupt {
        /// File relative to the store root.
        file: String,
        /// What is wrong.
        what: String,
    },
    /// A sharded write whose shards cannot be committed (missing, from different plans, …).
    #[error("{}: {why}", staging.display())]
    Shards {
        /// The staging directory.
        staging: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// Object storage refused or failed a request.
    #[error("{url}: {what}")]
    Remote {
        /// The object's address.
        url: String,
        /// What went wrong.
        what: String,
    },
    /// Another writer created the same version of a store on object storage first; nothing of
    /// this write is visible.
    #[error("{url} already exists: another writer committed this version first; nothing of this write was committed (run it again to write on top of the new version)")]
    Conflict {
        /// The version record's address.
        url: String,
    },
    /// Data that does not fit the declared features.
    #[error("{0}")]
    Schema(String),
    /// A feature, camera or dataset name that could not safely name a file or folder (see
    /// [`feature::name_problem`]).
    #[error("{what} {name:?} cannot be used: {why} (names must not contain '/', '\\', '..' or control characters, nor start with '.')")]
    BadName {
        /// What the name names (`feature`, `dataset name`).
        what: String,
        /// The name.
        name: String,
        /// What is wrong with it.
        why: &'static str,
    },
    /// The target cannot be written as asked (it is a mount point, say), found before any work.
    #[error("{}: {why}", path.display())]
    Unwritable {
        /// The target.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// The store was replaced (an `--overwrite`, an `--append`) after this reader opened it: its
    /// files are no longer the ones the manifest it read describes.
    #[error("{}: the store was replaced after it was opened ({what}); open it again to read the new version", path.display())]
    Replaced {
        /// The store.
        path: PathBuf,
        /// What changed.
        what: String,
    },
    /// An episode index past the end.
    #[error("no episode {0} in the store")]
    NoSuchEpisode(u64),
    /// Arrow error.
    #[error(transparent)]
    Arrow(#[from] arrow_schema::ArrowError),
    /// Parquet error.
    #[error(transparent)]
    Parquet(#[from] parquet::errors::ParquetError),
    /// JSON error.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Whether `p` names a store on object storage (`s3://bucket/prefix`) rather than a local path.
pub fn is_remote(p: &Path) -> bool {
    p.to_str().is_some_and(|s| s.starts_with("s3://"))
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
