//! Long-context robot policies on libtorch (tch): the paper's two-stage recipe.
//!
//! - [`models`]: the stage-1 observation encoders (robomimic's ResNet-18 with GroupNorm and
//!   spatial-softmax keypoints; a small CNN for CPU runs), traceable to TorchScript so that
//!   `ptpdata cache --encoder` runs the same weights.
//! - [`transformer`]: the Diffusion-Policy-style diffusion transformer over action tokens,
//!   conditioned on observation-embedding tokens by cross-attention.
//! - [`diffusion`]: DDPM schedule and DDPM / DDIM steps.
//! - [`ptp`]: which tokens enter the loss (`--ptp none|full|K`) and the self-verification score.
//! - [`optim`]: AdamW, cosine schedule with warm-up, clipping, EMA — all state as named tensors.
//! - [`train`]: stage 2 — the decoder on cached embeddings, checkpoints and exact resume.
//! - [`policy`]: a trained policy: sampling and self-verified inference.
//! - [`predict`]: self-verified inference at one recorded step (`ptpdata predict`).
//! - [`setup`]: what a run is made from — its windows, normalisers and decoder shape — as
//!   `ptpdata train` chooses them.
//! - [`augment`]: ldp's colour jitter on image models' training windows.
//! - [`stage1`]: the cache store's hook for stage-1 run directories.
//! - [`agent`]: a stage-2 policy in closed loop: live frames through its cache entry's encoder,
//!   the observation history and the executed past, self-verified plans.
#![warn(missing_docs)]

pub mod agent;
pub mod augment;
pub mod diffusion;
pub mod models;
pub mod optim;
pub mod policy;
pub mod predict;
pub mod ptp;
pub mod setup;
pub mod stage1;
pub mod train;
pub mod transformer;

use std::path::{Path, PathBuf};

pub use tch;

/// Errors of the trainer.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint is missing pieces or does not fit.
    #[error("checkpoint {}: {why}", path.display())]
    Checkpoint {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// The inputs do not fit the model or each other.
    #[error("{0}")]
    Input(String),
    /// The loss became NaN or infinite.
    #[error("the loss became {loss} at step {step}; stopped (the last good checkpoint is in {})", checkpoint.display())]
    NonFinite {
        /// Step at which it happened.
        step: u64,
        /// The value.
        loss: f64,
        /// Where the last good checkpoint is.
        checkpoint: PathBuf,
    },
    /// The sampler refused.
    #[error(transparent)]
    Sampler(#[from] ptpdata_sampler::Error),
    /// The cache refused.
    #[error(transparent)]
    Cache(#[from] ptpdata_cache_store::Error),
    /// The store refused.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
}

impl Error {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Error::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// libtorch's random generator is process-global: unit tests that seed it and compare what it
/// drew take turns through this lock.
#[cfg(test)]
pub(crate) static TEST_TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
