//! What an encoder takes and what enters the cache key.
//!
//! A TorchScript module has no self-describing input signature, so the caller says which store
//! features it takes and how they are preprocessed — in a small JSON beside the checkpoint
//! (`encoder.pt` → `encoder.json` or `encoder.pt.json`) or on the command line:
//!
//! ```json
//! { "images": [ { "feature": "obs.agentview_image", "crop": [76, 76],
//!                 "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225] } ],
//!   "lowdim": [],
//!   "append": ["obs.robot0_eef_pos", "obs.robot0_eef_quat", "obs.robot0_gripper_qpos"],
//!   "output_dim": 64 }
//! ```
//!
//! `forward` receives one `float32 [B, C, H, W]` tensor per image input (pixels / 255, resized,
//! centre-cropped, then `(x - mean) / std`), followed by one `float32 [B, d]` tensor of the
//! `lowdim` features concatenated, if any, and returns `[B, output_dim]`. The `append` features
//! are concatenated after the module's output, which is how the paper's 137-d Square embedding is
//! made (two 64-d camera features + 9 low-dim values). Every field of the spec and the embedding
//! dtype enter the cache key ([`Preprocessing`]), so changing any of them makes a new entry.

use std::path::{Path, PathBuf};

use ptpdata_schemas::{DType, Feature, Store};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// One image input of the encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInput {
    /// Store feature (a `uint8 [H, W, C]` image).
    pub feature: String,
    /// Bilinear resize to `[height, width]` first (half-pixel centres, no antialiasing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resize: Option<[usize; 2]>,
    /// Then a centre crop to `[height, width]` (offsets `(H - h) / 2`, rounded down, as
    /// robomimic's eval-time crop).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crop: Option<[usize; 2]>,
    /// Per-channel mean subtracted from pixels in `[0, 1]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<Vec<f32>>,
    /// Per-channel standard deviation divided by, after the mean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<Vec<f32>>,
}

/// The inputs of an encoder (see the module docs).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    /// Image inputs, in argument order.
    #[serde(default)]
    pub images: Vec<ImageInput>,
    /// Low-dim features concatenated into the last argument (none: no such argument).
    #[serde(default)]
    pub lowdim: Vec<String>,
    /// Low-dim features concatenated after the module's output.
    #[serde(default)]
    pub append: Vec<String>,
    /// Width of the module's output (without `append`); when absent it is read off a probe batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output_dim: Option<usize>,
}

/// How embeddings are stored.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EmbeddingDtype {
    /// 32-bit floats.
    #[default]
    F32,
    /// 16-bit floats: half the bytes, ~3 significant digits.
    F16,
}

impl EmbeddingDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            EmbeddingDtype::F32 => 4,
            EmbeddingDtype::F16 => 2,
        }
    }

    /// numpy-style name.
    pub fn name(self) -> &'static str {
        match self {
            EmbeddingDtype::F32 => "float32",
            EmbeddingDtype::F16 => "float16",
        }
    }
}

impl EmbeddingDtype {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell
    /// completions.
    pub const NAMES: &'static [&'static str] = &["f32", "f16"];
}

impl std::str::FromStr for EmbeddingDtype {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" | "float32" => Ok(EmbeddingDtype::F32),
            "f16" | "float16" => Ok(EmbeddingDtype::F16),
            _ => Err(format!("unknown dtype {s:?}; expected f32 or f16")),
        }
    }
}

/// Everything besides the checkpoint bytes and the store that determines the cache contents.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preprocessing {
    /// Encoder kind (`torchscript`, `identity`, …): the same bytes loaded differently could
    /// compute something else.
    pub encoder_kind: String,
    /// The input spec, with `output_dim` resolved.
    pub spec: EncoderSpec,
    /// Storage dtype.
    pub dtype: EmbeddingDtype,
}

impl Preprocessing {
    /// Canonical JSON: keys sorted at every level, no whitespace.
    pub fn canonical_json(&self) -> String {
        let v = serde_json::to_value(self).expect("plain data serializes");
        let mut out = String::new();
        write_canonical(&v, &mut out);
        out
    }

    /// Width of an embedding row: the module's output plus the appended features.
    pub fn embedding_dim(&self, store: &Store) -> usize {
        self.spec.output_dim.unwrap_or(0)
            + self
                .spec
                .append
                .iter()
                .filter_map(|n| store.feature(n))
                .map(|(_, f)| f.elements().max(1))
                .sum::<usize>()
    }
}

fn write_canonical(v: &serde_json::Value, out: &mut String) {
    use serde_json::Value;
    match v {
        Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String(k.clone()).to_string());
                out.push(':');
                write_canonical(&m[k], out);
            }
            out.push('}');
        }
        Value::Array(a) => {
            out.push('[');
            for (i, x) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_canonical(x, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// The cache key: hex blake3 (128 bits) over the checkpoint hash, the canonical preprocessing
/// and the store's content hash.
pub fn cache_key(checkpoint_blake3: &str, pre: &Preprocessing, store_content_hash: &str) -> String {
    let mut h = blake3::Hasher::new();
    for part in [
        "ptpdata-cache/1",
        checkpoint_blake3,
        &pre.canonical_json(),
        store_content_hash,
    ] {
        h.update(&(part.len() as u64).to_le_bytes());
        h.update(part.as_bytes());
    }
    h.finalize().to_hex()[..32].to_string()
}

/// The spec file beside a checkpoint, if there is one.
pub fn spec_beside(checkpoint: &Path) -> Option<PathBuf> {
    let mut with_json = checkpoint.as_os_str().to_owned();
    with_json.push(".json");
    [checkpoint.with_extension("json"), PathBuf::from(with_json)]
        .into_iter()
        .find(|p| p.is_file() && p != checkpoint)
}

impl ImageInput {
    /// `feature` preprocessed as `like` is (its resize, crop and normalisation).
    pub fn like(feature: &str, like: &ImageInput) -> ImageInput {
        ImageInput {
            feature: feature.into(),
            ..like.clone()
        }
    }

    /// torchvision's ImageNet normalisation (per-channel mean and standard deviation of pixels
    /// in `[0, 1]`), as pretrained ResNets expect.
    pub fn imagenet(mut self) -> ImageInput {
        self.mean = Some(vec![0.485, 0.456, 0.406]);
        self.std = Some(vec![0.229, 0.224, 0.225]);
        self
    }
}

impl EncoderSpec {
    /// Reads a spec file.
    pub fn read(path: &Path) -> Result<EncoderSpec> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        serde_json::from_slice(&bytes).map_err(|e| Error::Spec {
            file: Some(path.to_path_buf()),
            why: e.to_string(),
        })
    }

    /// Checks the spec against `store`: every feature exists, images are `uint8 [H, W, C]`, crops
    /// fit, normalisation has one value per channel, low-dim features are numeric vectors.
    pub fn check(&self, store: &Store, file: Option<&Path>) -> Result<()> {
        let spec_err = |why: String| Error::Spec {
            file: file.map(Path::to_path_buf),
            why,
        };
        if self.images.is_empty() && self.lowdim.is_empty() && self.append.is_empty() {
            return Err(spec_err(
                "it names no input: give image features, lowdim or append features".into(),
            ));
        }
        for im in &self.images {
            let f = feature(store, &im.feature)?;
            if !f.is_image() || f.dtype != DType::Uint8 || f.shape.len() != 3 {
                return Err(Error::Feature {
                    why: format!(
                        "feature {:?} is {} {:?} ({:?}), not a uint8 [H, W, C] image",
                        im.feature, f.dtype, f.shape, f.kind
                    ),
                    available: describe_features(store),
                });
            }
            let (h, w, c) = (f.shape[0], f.shape[1], f.shape[2]);
            let (rh, rw) = im.resize.map(|[a, b]| (a, b)).unwrap_or((h, w));
            if rh == 0 || rw == 0 {
                return Err(spec_err(format!("{}: resize to {rh}x{rw}", im.feature)));
            }
            if let Some([ch, cw]) = im.crop {
                if ch == 0 || cw == 0 || ch > rh || cw > rw {
                    return Err(spec_err(format!(
                        "{}: crop {ch}x{cw} does not fit the {rh}x{rw} image",
                        im.feature
                    )));
                }
            }
            for (name, v) in [("mean", &im.mean), ("std", &im.std)] {
                if let Some(v) = v {
                    if v.len() != c {
                        return Err(spec_err(format!(
                            "{}: {name} has {} values for {c} channels",
                            im.feature,
                            v.len()
                        )));
                    }
                }
            }
            if im.std.as_ref().is_some_and(|s| s.contains(&0.0)) {
                return Err(spec_err(format!("{}: std has a zero", im.feature)));
            }
        }
        for n in self.lowdim.iter().chain(&self.append) {
            let f = feature(store, n)?;
            if f.is_image() {
                return Err(Error::Feature {
                    why: format!("feature {n:?} is an image, not a low-dim vector"),
                    available: describe_features(store),
                });
            }
        }
        Ok(())
    }

    /// Output size `[C, H, W]` of image input `i` for a store image of shape `[H, W, C]`.
    pub fn image_out_shape(im: &ImageInput, store_shape: &[usize]) -> [usize; 3] {
        let (h, w, c) = (store_shape[0], store_shape[1], store_shape[2]);
        let (rh, rw) = im.resize.map(|[a, b]| (a, b)).unwrap_or((h, w));
        let (oh, ow) = im.crop.map(|[a, b]| (a, b)).unwrap_or((rh, rw));
        [c, oh, ow]
    }
}

fn feature<'a>(store: &'a Store, name: &str) -> Result<&'a Feature> {
    store
        .feature(name)
        .map(|(_, f)| f)
        .ok_or_else(|| Error::Feature {
            why: format!("the encoder spec names feature {name:?}, which the store does not have"),
            available: describe_features(store),
        })
}

/// `name dtype shape kind` of each feature, for error messages.
pub fn describe_features(store: &Store) -> String {
    store
        .manifest()
        .features
        .iter()
        .map(|f| format!("{} {} {:?} {:?}", f.name, f.dtype, f.shape, f.kind).to_lowercase())
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_json_sorts_keys_and_key_changes_with_every_input() {
        let pre = Preprocessing {
            encoder_kind: "torchscript".into(),
            spec: EncoderSpec {
                images: vec![ImageInput {
                    feature: "img".into(),
                    resize: None,
                    crop: Some([76, 76]),
                    mean: None,
                    std: None,
                }],
                lowdim: vec![],
                append: vec!["pos".into()],
                output_dim: Some(64),
            },
            dtype: EmbeddingDtype::F32,
        };
        let j = pre.canonical_json();
        assert!(j.starts_with(r#"{"dtype":"f32","encoder_kind":"torchscript","spec":{"append":["pos"],"images":[{"crop":[76,76],"feature":"img"}]"#), "{j}");
        let k = cache_key("a", &pre, "s");
        assert_eq!(k.len(), 32);
        assert_ne!(k, cache_key("b", &pre, "s"));
        assert_ne!(k, cache_key("a", &pre, "t"));
        let mut p2 = pre.clone();
        p2.dtype = EmbeddingDtype::F16;
        assert_ne!(k, cache_key("a", &p2, "s"));
        let mut p3 = pre.clone();
        p3.spec.images[0].crop = Some([72, 72]);
        assert_ne!(k, cache_key("a", &p3, "s"));
        assert_eq!(k, cache_key("a", &pre.clone(), "s"));
    }
}
