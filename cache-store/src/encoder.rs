//! Encoders: what turns a batch of preprocessed frames into embeddings.
//!
//! [`Encoder`] is the one interface the builder needs. Two come with this crate —
//! `TorchScriptEncoder` (feature `torch`, in `crate::torchscript`: any module exported from
//! PyTorch with `torch.jit.trace`/`script`) and [`IdentityEncoder`] (low-dim datasets: the
//! embedding is the chosen features concatenated); the Python package adds PyTorch modules.
//! Checkpoint formats of other crates — the trainer's stage-1 checkpoints — plug in through
//! `EncoderLoader`: the CLI passes the loaders it knows to `open_encoder`, which asks each in turn
//! whether it can read the path.

use std::path::{Path, PathBuf};

#[cfg(feature = "torch")]
use tch::Device;

use crate::spec::EncoderSpec;
use crate::{Error, Result};

#[cfg(feature = "torch")]
pub use crate::torchscript::{batch_tensors, output_values, TorchScriptEncoder, TorchScriptLoader};

/// Identity of an encoder, recorded in the cache manifest and hashed into the key.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EncoderInfo {
    /// `torchscript`, `identity`, or a loader's own name.
    pub kind: String,
    /// The checkpoint, if there is a file.
    pub path: Option<PathBuf>,
    /// blake3 of the checkpoint bytes (for `identity`, of a fixed tag).
    pub checkpoint_blake3: String,
    /// Where the input spec came from (a file, `command line`, or the checkpoint itself).
    pub spec_source: String,
}

/// One batch of encoder inputs, all `f32`, row-major.
#[derive(Clone, Debug, Default)]
pub struct PreparedBatch {
    /// Frames in the batch.
    pub rows: usize,
    /// Per image input, `[rows, C, H, W]`.
    pub images: Vec<Vec<f32>>,
    /// `[C, H, W]` per image input.
    pub image_shapes: Vec<[usize; 3]>,
    /// `[rows, d]`: the spec's `lowdim` features concatenated (empty when it has none).
    pub lowdim: Vec<f32>,
    /// `[rows, d']`: the spec's `append` features concatenated.
    pub append: Vec<f32>,
}

/// A frozen frame encoder.
pub trait Encoder: Send {
    /// Identity (kind, checkpoint hash) for the key and the manifest.
    fn info(&self) -> &EncoderInfo;

    /// The inputs it takes.
    fn spec(&self) -> &EncoderSpec;

    /// Runs the module on `batch`, returning `[rows, out]` values and `out` (the module's output
    /// width, without the appended features; 0 for [`IdentityEncoder`]).
    fn encode(&mut self, batch: &PreparedBatch) -> Result<(Vec<f32>, usize)>;
}

#[cfg(feature = "torch")]
/// Opens encoder checkpoints of one format.
pub trait EncoderLoader: Send + Sync {
    /// Short name of the format (`torchscript`, `ptpdata-stage1`, …).
    fn name(&self) -> &'static str;

    /// Whether `path` looks like this loader's format (cheap: a file name or a magic check).
    fn can_load(&self, path: &Path) -> bool;

    /// Loads `path` onto `device`; `spec` overrides whatever input spec the checkpoint carries.
    fn load(
        &self,
        path: &Path,
        spec: Option<EncoderSpec>,
        device: Device,
    ) -> Result<Box<dyn Encoder>>;
}

#[cfg(feature = "torch")]
/// Parses `cpu`, `cuda` or `cuda:N`, checking that the device is usable.
pub fn parse_device(s: &str) -> Result<Device> {
    let d = match s {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        _ => match s.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(n) => Device::Cuda(n),
            None => {
                return Err(Error::Device(format!(
                    "{s:?} is not a device; expected cpu, cuda or cuda:N"
                )))
            }
        },
    };
    if let Device::Cuda(n) = d {
        let count = tch::Cuda::device_count();
        if !tch::Cuda::is_available() || n as i64 >= count {
            return Err(Error::Device(format!(
                "{s} is not available: this libtorch sees {count} CUDA device(s) (the CPU libtorch \
                 that scripts/setup.sh installs has none; point LIBTORCH at a CUDA build to use one)"
            )));
        }
    }
    Ok(d)
}

#[cfg(feature = "torch")]
/// Opens `encoder` — `identity`, or a checkpoint path that one of `loaders` (tried in order) or
/// the built-in TorchScript loader can read.
pub fn open_encoder(
    encoder: &str,
    spec: Option<EncoderSpec>,
    device: Device,
    loaders: &[&dyn EncoderLoader],
) -> Result<Box<dyn Encoder>> {
    if encoder == "identity" {
        let spec = spec.ok_or_else(|| Error::Spec {
            file: None,
            why: "the identity encoder needs the low-dim features to concatenate (--lowdim-keys)"
                .into(),
        })?;
        return Ok(Box::new(IdentityEncoder::new(spec)?));
    }
    let path = Path::new(encoder);
    if !path.exists() {
        return Err(Error::EncoderNotFound(path.to_path_buf()));
    }
    for l in loaders {
        if l.can_load(path) {
            return l.load(path, spec, device);
        }
    }
    TorchScriptLoader.load(path, spec, device)
}

/// blake3 of a file, hex.
pub fn hash_checkpoint(path: &Path) -> Result<String> {
    ptpdata_schemas::fsutil::hash_file(path)
        .map(|(h, _)| h)
        .map_err(|e| Error::io(path, e))
}

/// The embedding is the spec's `append` features, concatenated.
pub struct IdentityEncoder {
    info: EncoderInfo,
    spec: EncoderSpec,
}

impl IdentityEncoder {
    /// An identity encoder over `spec.append` (its `lowdim` features are moved there; it takes
    /// no images).
    pub fn new(mut spec: EncoderSpec) -> Result<Self> {
        if !spec.images.is_empty() {
            return Err(Error::Spec {
                file: None,
                why: "the identity encoder takes no images; encode them with a checkpoint".into(),
            });
        }
        let mut append = std::mem::take(&mut spec.lowdim);
        append.append(&mut spec.append);
        spec.append = append;
        spec.output_dim = Some(0);
        Ok(IdentityEncoder {
            info: EncoderInfo {
                kind: "identity".into(),
                path: None,
                checkpoint_blake3: blake3::hash(b"ptpdata identity encoder v1")
                    .to_hex()
                    .to_string(),
                spec_source: "command line".into(),
            },
            spec,
        })
    }
}

impl Encoder for IdentityEncoder {
    fn info(&self) -> &EncoderInfo {
        &self.info
    }

    fn spec(&self) -> &EncoderSpec {
        &self.spec
    }

    fn encode(&mut self, _batch: &PreparedBatch) -> Result<(Vec<f32>, usize)> {
        Ok((Vec::new(), 0))
    }
}
