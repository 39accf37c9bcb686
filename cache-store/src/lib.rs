//! Frame-embedding caches of a ptpdata store.
//!
//! The paper's speed-up comes from running the frozen short-context encoder once per frame instead
//! of `history × epochs` times. The official code writes the result into an `obs/embedding`
//! dataset of the source HDF5 with no record of which encoder made it; here every cache is an
//! immutable, versioned entry beside the store, keyed by what determines its contents:
//!
//! ```text
//! key = blake3("ptpdata-cache/1", blake3(checkpoint bytes), canonical JSON of the preprocessing,
//!              the store's content hash)
//! STORE/cache/<key>/manifest.json        what made it, what it covers (written last)
//! STORE/cache/<key>/shards/pPPPPP-rgGGGGG.parquet
//!                                        embeddings of one store row group: episode_index,
//!                                        frame_index, embedding FixedSizeList<f32|f16>[dim], zstd
//! STORE/cache/<key>/embeddings.bin       the same rows, raw little-endian [frames, dim], for mmap
//! ```
//!
//! Shards follow the store's row groups (whole episodes), which makes both of the incremental
//! cases cheap: a build killed half-way resumes from the shards already renamed into its staging
//! directory (`cache/.building-<key>/`), and a store that gained episodes (`--append` hard-links
//! the old parts, so their blake3 is unchanged) gets a new key whose build hard-links every shard
//! of an older entry made by the same encoder and preprocessing from the same part and row group,
//! and encodes only the rest. Readers only ever open `cache/<key>/`, which appears by one rename
//! once complete.
//!
//! Modules: [`spec`] (what the encoder takes, the preprocessing that enters the key), [`prep`]
//! (image resize / crop / normalisation), [`encoder`] (the `Encoder` trait, the identity encoder,
//! and the `EncoderLoader` hook through which the trainer's stage-1 checkpoints plug in),
//! `torchscript` (TorchScript modules through libtorch), [`builder`] (the parallel build),
//! [`entry`] (layout, list, verify, gc) and [`frames`] (the sampler backends: memory-mapped, in
//! memory, streaming); `live` encodes single frames the way an entry was built, for closed-loop
//! inference.
//!
//! Feature `torch` (default) brings libtorch: the TorchScript encoder, device parsing, the loader
//! hook and `live`. Without it the crate still lists, verifies, reads and builds caches with any
//! [`Encoder`] — the Python package builds it that way and runs PyTorch modules of its own.
#![warn(missing_docs)]

pub mod builder;
pub mod encoder;
pub mod entry;
pub mod frames;
#[cfg(feature = "torch")]
pub mod live;
pub mod prep;
pub mod remote;
pub mod spec;
#[cfg(feature = "torch")]
pub mod torchscript;

use std::path::{Path, PathBuf};

pub use builder::{build, for_each_batch, BuildOptions, BuildOutcome, BuildReport, Progress};
#[cfg(feature = "torch")]
pub use encoder::{open_encoder, EncoderLoader, TorchScriptEncoder, TorchScriptLoader};
pub use encoder::{Encoder, EncoderInfo, IdentityEncoder, PreparedBatch};
pub use entry::{
    gc, list, verify, verify_with_progress, CacheEntry, CacheManifest, EntryListing, GcReport,
    VerifyReport,
};
pub use frames::{cached_sampler, cached_streaming_sampler, Access, CacheEpisodes, CachedFrames};
#[cfg(feature = "torch")]
pub use live::{LiveEncoder, LiveFrame};
pub use spec::{EmbeddingDtype, EncoderSpec, ImageInput, Preprocessing};
#[cfg(feature = "torch")]
pub use tch;

/// Errors of the cache store.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// Reading the store failed.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The encoder checkpoint does not exist.
    #[error("encoder checkpoint {} does not exist", .0.display())]
    EncoderNotFound(PathBuf),
    /// The checkpoint could not be loaded.
    #[error("{}: cannot load the encoder: {why}", path.display())]
    BadCheckpoint {
        /// The checkpoint.
        path: PathBuf,
        /// Why.
        why: String,
    },
    /// The encoder's input spec is missing or inconsistent.
    #[error("encoder input spec{}: {why}", .file.as_ref().map(|f| format!(" {}", f.display())).unwrap_or_default())]
    Spec {
        /// The spec file, if it came from one.
        file: Option<PathBuf>,
        /// What is wrong.
        why: String,
    },
    /// A feature the spec names is not in the store (or is of the wrong kind).
    #[error("{why}; the store's features: {available}")]
    Feature {
        /// What is wrong.
        why: String,
        /// `name dtype shape kind` of each store feature.
        available: String,
    },
    /// The encoder's output does not have the expected shape.
    #[error("encoder output has shape {got:?}, expected [{batch}, {expected}] ({why}); nothing was written")]
    OutputShape {
        /// Shape the encoder returned.
        got: Vec<i64>,
        /// Frames in the batch.
        batch: usize,
        /// Expected width.
        expected: usize,
        /// Where the expectation came from.
        why: String,
    },
    /// The encoder failed while running.
    #[error("encoder forward pass failed: {0}")]
    Forward(String),
    /// The requested device cannot be used.
    #[error("device {0}")]
    Device(String),
    /// No cache entry matches.
    #[error("no cache entry {key:?} in {}; entries: {available:?}", store.display())]
    NoEntry {
        /// What was asked for (a key or prefix).
        key: String,
        /// The store.
        store: PathBuf,
        /// Keys present.
        available: Vec<String>,
    },
    /// A key prefix matches several entries.
    #[error("cache key prefix {key:?} is ambiguous: {matches:?}")]
    Ambiguous {
        /// The prefix.
        key: String,
        /// Keys it matches.
        matches: Vec<String>,
    },
    /// Another process is building the same entry.
    #[error("another process is building cache entry {key} in {} (lock {})", store.display(), lock.display())]
    Busy {
        /// The key.
        key: String,
        /// The store.
        store: PathBuf,
        /// The lock file.
        lock: PathBuf,
    },
    /// A cache file is malformed.
    #[error("{}: {what}", file.display())]
    Corrupt {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// The entry was made from other store contents.
    #[error("cache entry {key} was built for store content {entry_hash}, but the store now has {store_hash} (it changed since; rebuild with `ptpdata cache`)")]
    Stale {
        /// The key.
        key: String,
        /// Content hash recorded in the entry.
        entry_hash: String,
        /// Content hash of the store.
        store_hash: String,
    },
    /// Parquet encoding or decoding failed.
    #[error("parquet: {0}")]
    Parquet(#[from] parquet::errors::ParquetError),
    /// Arrow failed.
    #[error("arrow: {0}")]
    Arrow(#[from] arrow_schema::ArrowError),
    /// JSON failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    /// The sampler refused the windows.
    #[error(transparent)]
    Sampler(#[from] ptpdata_sampler::Error),
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Where the caches of a store live.
pub fn cache_dir(store_root: &Path) -> PathBuf {
    store_root.join(ptpdata_schemas::manifest::CACHE_DIR)
}

/// The folder whose `cache/` holds the entries of `store`: the store's own directory, or for a
/// store on object storage its local mirror, brought up to date with the entries published
/// beside it ([`remote`]).
pub fn cache_root(store: &ptpdata_schemas::Store) -> Result<PathBuf> {
    if store.is_remote() {
        remote::mirror_root(store)
    } else {
        Ok(store.root().to_path_buf())
    }
}
