//! Long-context robot policies on libtorch (tch).
//!
//! So far: [`models`] — the observation encoders of the paper's stage 1 (robomimic's ResNet-18
//! with GroupNorm and spatial-softmax keypoints, and a small CNN that trains in minutes on a CPU),
//! traceable to TorchScript so that `ptpdata cache --encoder` can run them. The stage-2
//! diffusion-transformer decoder, the PTP loss and self-verification come next (issue 5).
#![warn(missing_docs)]

pub mod models;

pub use tch;
