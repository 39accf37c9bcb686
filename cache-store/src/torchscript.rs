//! The TorchScript encoder: any module exported from PyTorch with `torch.jit.trace`/`script` (or
//! traced from Rust with `tch::CModule::create_by_tracing`), run in inference mode through
//! libtorch. Behind the `torch` feature, so that the rest of the crate — and the Python wheel,
//! which must not carry a libtorch of its own — builds without `tch`.

use std::path::Path;

use tch::{CModule, Device, Kind, Tensor};

use crate::encoder::{hash_checkpoint, Encoder, EncoderInfo, EncoderLoader, PreparedBatch};
use crate::spec::{spec_beside, EncoderSpec};
use crate::{Error, Result};

/// Loads TorchScript modules.
pub struct TorchScriptLoader;

impl EncoderLoader for TorchScriptLoader {
    fn name(&self) -> &'static str {
        "torchscript"
    }

    fn can_load(&self, path: &Path) -> bool {
        // TorchScript archives are zip files.
        std::fs::File::open(path)
            .and_then(|mut f| {
                let mut magic = [0u8; 4];
                std::io::Read::read_exact(&mut f, &mut magic).map(|_| magic == *b"PK\x03\x04")
            })
            .unwrap_or(false)
    }

    fn load(
        &self,
        path: &Path,
        spec: Option<EncoderSpec>,
        device: Device,
    ) -> Result<Box<dyn Encoder>> {
        Ok(Box::new(TorchScriptEncoder::load(path, spec, device)?))
    }
}

/// A TorchScript module run in inference mode.
pub struct TorchScriptEncoder {
    info: EncoderInfo,
    spec: EncoderSpec,
    module: CModule,
    device: Device,
}

impl TorchScriptEncoder {
    /// Loads `path`; the spec is `spec` or the JSON beside the checkpoint.
    pub fn load(path: &Path, spec: Option<EncoderSpec>, device: Device) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::EncoderNotFound(path.to_path_buf()));
        }
        let (spec, spec_source) = match spec {
            Some(s) => (s, "command line".to_string()),
            None => match spec_beside(path) {
                Some(f) => (EncoderSpec::read(&f)?, f.display().to_string()),
                None => {
                    return Err(Error::Spec {
                        file: None,
                        why: format!(
                            "no input spec for {}: put {} beside it, or pass --spec FILE or \
                             --image-keys/--lowdim-keys/--append-keys",
                            path.display(),
                            path.with_extension("json").display()
                        ),
                    })
                }
            },
        };
        let mut module =
            CModule::load_on_device(path, device).map_err(|e| Error::BadCheckpoint {
                path: path.to_path_buf(),
                why: format!(
                "not a TorchScript module ({}); export it with torch.jit.trace or torch.jit.script \
                 and torch.jit.save",
                first_line(&e.to_string())
            ),
            })?;
        module.set_eval();
        Ok(TorchScriptEncoder {
            info: EncoderInfo {
                kind: "torchscript".into(),
                path: Some(path.to_path_buf()),
                checkpoint_blake3: hash_checkpoint(path)?,
                spec_source,
            },
            spec,
            module,
            device,
        })
    }
}

fn first_line(s: &str) -> &str {
    s.lines().next().unwrap_or(s)
}

/// Moves `batch` to `device` as the tensors a module's `forward` takes (images, then low-dim).
pub fn batch_tensors(batch: &PreparedBatch, device: Device) -> Vec<Tensor> {
    let b = batch.rows as i64;
    let mut inputs: Vec<Tensor> = batch
        .images
        .iter()
        .zip(&batch.image_shapes)
        .map(|(v, s)| {
            Tensor::from_slice(v)
                .view([b, s[0] as i64, s[1] as i64, s[2] as i64])
                .to_device(device)
        })
        .collect();
    if !batch.lowdim.is_empty() {
        let d = batch.lowdim.len() as i64 / b.max(1);
        inputs.push(
            Tensor::from_slice(&batch.lowdim)
                .view([b, d])
                .to_device(device),
        );
    }
    inputs
}

/// Copies a `[rows, d]` output tensor back to the host as `f32`, checking its shape.
pub fn output_values(
    out: &Tensor,
    rows: usize,
    expected: Option<usize>,
) -> Result<(Vec<f32>, usize)> {
    let size = out.size();
    let ok =
        size.len() == 2 && size[0] == rows as i64 && expected.is_none_or(|e| size[1] == e as i64);
    if !ok {
        return Err(Error::OutputShape {
            got: size,
            batch: rows,
            expected: expected.unwrap_or(0),
            why: if expected.is_some() {
                "output_dim of the input spec".into()
            } else {
                "one row per frame".into()
            },
        });
    }
    let d = size[1] as usize;
    let host = out.to_kind(Kind::Float).to_device(Device::Cpu).contiguous();
    let mut v = vec![0f32; rows * d];
    host.f_copy_data(&mut v, rows * d)
        .map_err(|e| Error::Forward(e.to_string()))?;
    Ok((v, d))
}

impl Encoder for TorchScriptEncoder {
    fn info(&self) -> &EncoderInfo {
        &self.info
    }

    fn spec(&self) -> &EncoderSpec {
        &self.spec
    }

    fn encode(&mut self, batch: &PreparedBatch) -> Result<(Vec<f32>, usize)> {
        let inputs = batch_tensors(batch, self.device);
        let out = tch::no_grad(|| self.module.forward_ts(&inputs))
            .map_err(|e| Error::Forward(first_line(&e.to_string()).to_string()))?;
        output_values(&out, batch.rows, self.spec.output_dim)
    }
}
