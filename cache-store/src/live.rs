//! Encoding live frames the way a cache entry was built, for closed-loop inference.
//!
//! A stage-2 policy was trained on the embeddings of one cache entry. Run in an environment, it
//! must see embeddings of the frames it meets made by the same encoder with the same
//! preprocessing — so the encoder is reopened from what the entry's manifest records (kind,
//! checkpoint path, whose blake3 must still match, and the resolved input spec), images go through
//! the same [`ImagePrep`] tables, appended features are concatenated after the module's output,
//! and values are rounded through `f16` when the entry stores `f16`.

use std::path::Path;

use tch::Device;

use crate::encoder::{hash_checkpoint, open_encoder, Encoder, EncoderLoader, PreparedBatch};
use crate::entry::CacheEntry;
use crate::prep::ImagePrep;
use crate::spec::{EmbeddingDtype, EncoderSpec};
use crate::{Error, Result};

/// One live frame: images (`uint8 [H, W, C]` with their shape) and low-dim values, by store
/// feature name.
#[derive(Clone, Copy, Debug)]
pub struct LiveFrame<'a> {
    /// Images by feature name.
    pub images: &'a [(&'a str, &'a [u8], [usize; 3])],
    /// Low-dim values by feature name.
    pub lowdim: &'a [(&'a str, &'a [f32])],
}

impl LiveFrame<'_> {
    fn image(&self, name: &str) -> Result<(&[u8], [usize; 3])> {
        self.images
            .iter()
            .find(|i| i.0 == name)
            .map(|i| (i.1, i.2))
            .ok_or_else(|| missing(name, "image", self.images.iter().map(|i| i.0)))
    }

    fn values(&self, name: &str) -> Result<&[f32]> {
        self.lowdim
            .iter()
            .find(|i| i.0 == name)
            .map(|i| i.1)
            .ok_or_else(|| missing(name, "low-dim", self.lowdim.iter().map(|i| i.0)))
    }
}

fn missing<'a>(name: &str, kind: &str, have: impl Iterator<Item = &'a str>) -> Error {
    Error::Feature {
        why: format!("the encoder takes the {kind} feature {name:?}, which the live observation does not have"),
        available: have.collect::<Vec<_>>().join(", "),
    }
}

/// The encoder of a cache entry, for one frame at a time.
pub struct LiveEncoder {
    encoder: Box<dyn Encoder>,
    spec: EncoderSpec,
    dtype: EmbeddingDtype,
    dim: usize,
    preps: Vec<Option<(ImagePrep, [usize; 3])>>,
}

impl LiveEncoder {
    /// Reopens the encoder `entry` was built with (`loaders` as for the build) on `device`.
    pub fn open(
        entry: &CacheEntry,
        device: Device,
        loaders: &[&dyn EncoderLoader],
    ) -> Result<LiveEncoder> {
        let m = &entry.manifest;
        let spec = m.preprocessing.spec.clone();
        let encoder = if m.encoder.kind == "identity" {
            open_encoder("identity", Some(spec.clone()), device, loaders)?
        } else {
            let path = m.encoder.path.as_deref().ok_or_else(|| Error::Spec {
                file: Some(entry.dir.join("manifest.json")),
                why: format!(
                    "the {} encoder of entry {} has no checkpoint path",
                    m.encoder.kind, m.key
                ),
            })?;
            let now = hash_checkpoint(path)?;
            if now != m.encoder.checkpoint_blake3 {
                return Err(Error::BadCheckpoint {
                    path: path.to_path_buf(),
                    why: format!(
                        "it changed since cache entry {} was built from it (blake3 {} then, {} now)",
                        m.key, m.encoder.checkpoint_blake3, now
                    ),
                });
            }
            open_encoder(&path_str(path)?, Some(spec.clone()), device, loaders)?
        };
        let spec = encoder.spec().clone();
        Ok(LiveEncoder {
            preps: vec![None; spec.images.len()],
            encoder,
            spec,
            dtype: m.dtype,
            dim: m.embedding_dim,
        })
    }

    /// An encoder exported beside a policy that was trained with it in the loop (the end-to-end
    /// baseline's `encoder_ema.pt` and its spec), with no cache entry between them: its output
    /// is used as it comes (`f32`), as the policy saw it during training.
    pub fn from_export(path: &Path, device: Device) -> Result<LiveEncoder> {
        let encoder = open_encoder(&path_str(path)?, None, device, &[])?;
        let spec = encoder.spec().clone();
        let dim = spec.output_dim.ok_or_else(|| Error::Spec {
            file: Some(path.to_path_buf()),
            why: "the export's spec has no output_dim".into(),
        })?;
        if !spec.append.is_empty() {
            return Err(Error::Spec {
                file: Some(path.to_path_buf()),
                why: format!(
                    "an exported policy encoder appends no features, this spec appends {:?}",
                    spec.append
                ),
            });
        }
        Ok(LiveEncoder {
            preps: vec![None; spec.images.len()],
            encoder,
            spec,
            dtype: EmbeddingDtype::F32,
            dim,
        })
    }

    /// Width of an embedding.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The embedding of one frame.
    pub fn encode(&mut self, frame: &LiveFrame) -> Result<Vec<f32>> {
        let mut b = PreparedBatch {
            rows: 1,
            ..Default::default()
        };
        for (k, im) in self.spec.images.iter().enumerate() {
            let (px, shape) = frame.image(&im.feature)?;
            if self.preps[k].as_ref().is_none_or(|p| p.1 != shape) {
                self.preps[k] = Some((ImagePrep::new(im, shape), shape));
            }
            let (prep, _) = self.preps[k].as_ref().expect("set above");
            if px.len() != prep.src_len() {
                return Err(Error::Feature {
                    why: format!(
                        "live image {:?} has {} bytes, its shape {shape:?} needs {}",
                        im.feature,
                        px.len(),
                        prep.src_len()
                    ),
                    available: String::new(),
                });
            }
            let mut out = vec![0f32; prep.out_len()];
            prep.apply(px, &mut out);
            b.images.push(out);
            b.image_shapes.push(prep.out_shape());
        }
        for n in &self.spec.lowdim {
            b.lowdim.extend_from_slice(frame.values(n)?);
        }
        for n in &self.spec.append {
            b.append.extend_from_slice(frame.values(n)?);
        }
        let (out, _) = self.encoder.encode(&b)?;
        let mut e = out;
        e.extend_from_slice(&b.append);
        if e.len() != self.dim {
            return Err(Error::OutputShape {
                got: vec![1, e.len() as i64],
                batch: 1,
                expected: self.dim,
                why: "the entry's embedding width".into(),
            });
        }
        if self.dtype == EmbeddingDtype::F16 {
            for v in &mut e {
                *v = half::f16::from_f32(*v).to_f32();
            }
        }
        Ok(e)
    }
}

fn path_str(p: &Path) -> Result<String> {
    p.to_str().map(str::to_string).ok_or_else(|| Error::Spec {
        file: Some(p.to_path_buf()),
        why: "the checkpoint path is not UTF-8".into(),
    })
}
