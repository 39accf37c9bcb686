//! What a training run is made from, given a store: its windows (cached embeddings for stage 2,
//! cameras and low-dim features for an image model), the action and observation normalisers and
//! the decoder's shape — the choices `ptpdata train decoder|encoder|policy` make before the loop,
//! here so that every front end (the CLI, the benchmarks, the Python package) makes the same ones.
//!
//! [`Recipe::decoder`] prepares stage 2 on a cache entry, [`Recipe::image`] stage 1 and the
//! end-to-end baseline; both return a [`Prepared`] whose [`Prepared::data`] is what
//! [`crate::train::train_model`] takes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use ptpdata_cache_store::{cached_sampler, Access, CacheEntry, CachedFrames};
use ptpdata_sampler::{
    select_episodes, Frames, ImageFrames, InMemoryFrames, Sampler, Selection, StackedFrames,
    WindowSpec,
};
use ptpdata_schemas::{FeatureKind, Store};

use crate::models::{Backbone, EncoderConfig};
use crate::policy::{quaternion_dims, ActionNorm, Normalizer};
use crate::train::{DecoderData, ImageModel};
use crate::transformer::DecoderConfig;
use crate::{Error, Result};

/// The observation normalisation rules of stage 2 (`train decoder --obs-norm`): `auto` is
/// max-abs for an identity (low-dim) cache and none for an encoder's, as Diffusion Policy's
/// low-dim workspaces; `hybrid` scales positions by their own range and leaves quaternions as
/// they are; `minmax` scales every dimension by its own range.
pub const OBS_NORMS: [&str; 5] = ["auto", "none", "maxabs", "hybrid", "minmax"];

/// The options every training run shares that shape its data and model.
#[derive(Clone, Debug)]
pub struct Recipe {
    /// The windows.
    pub spec: WindowSpec,
    /// Fraction of episodes held out for validation (0: none).
    pub val_ratio: f64,
    /// Seed of the train/validation split.
    pub seed: u64,
    /// The action feature (default: the store's action feature).
    pub action: Option<String>,
    /// How actions are normalised.
    pub action_norm: ActionNorm,
    /// Decoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Decoder width.
    pub width: usize,
    /// Attention / residual dropout.
    pub dropout: f64,
}

/// The inputs of an image model: which cameras and low-dim features it observes, its encoder.
#[derive(Clone, Debug)]
pub struct ImageInputs<'a> {
    /// Cameras (default: every image feature).
    pub image_keys: Option<Vec<String>>,
    /// Low-dim features (default: the robot's `obs.*` / `observation.*` state features, without
    /// those named in `skip`).
    pub lowdim_keys: Option<Vec<String>>,
    /// State features the default leaves out (the collectors' object pose: robomimic's and
    /// Diffusion Policy's image configs observe the robot and the cameras only).
    pub skip: &'a [&'a str],
    /// The encoder's backbone.
    pub backbone: Backbone,
    /// Crop `[h, w]` (default: 90 % of the frame).
    pub crop: Option<[usize; 2]>,
    /// Encoder output features per camera.
    pub feature_dim: usize,
}

/// A run's data and model, ready for the loop.
pub struct Prepared {
    /// Training windows.
    pub train: Sampler,
    /// Validation windows (when `val_ratio > 0`).
    pub val: Option<Sampler>,
    /// The decoder.
    pub config: DecoderConfig,
    /// The image side, for image models.
    pub image: Option<ImageModel>,
    normalizer: Normalizer,
    obs_normalizer: Option<Normalizer>,
    action_key: String,
    cache_key: Option<String>,
    store_content_hash: String,
}

impl Prepared {
    /// What [`crate::train::train_model`] takes.
    pub fn data(&self) -> DecoderData<'_> {
        DecoderData {
            train: &self.train,
            val: self.val.as_ref(),
            normalizer: self.normalizer.clone(),
            obs_normalizer: self.obs_normalizer.clone(),
            action_key: self.action_key.clone(),
            cache_key: self.cache_key.clone(),
            store_content_hash: self.store_content_hash.clone(),
        }
    }
}

impl Recipe {
    fn selections(&self) -> (Selection, Selection) {
        let (val_ratio, seed) = (self.val_ratio, self.seed);
        (
            Selection::Train { val_ratio, seed },
            Selection::Val { val_ratio, seed },
        )
    }

    fn decoder_config(&self, action_dim: usize, obs_dim: usize) -> DecoderConfig {
        DecoderConfig {
            layers: self.layers,
            heads: self.heads,
            width: self.width,
            dropout: self.dropout,
            ..DecoderConfig::paper(action_dim, obs_dim, self.spec.n_obs, self.spec.horizon)
        }
    }

    /// Stage 2: the decoder on cache entry `cache` of `store`, observations normalised by
    /// `obs_norm` (one of [`OBS_NORMS`]).
    pub fn decoder(&self, store: &Store, cache: &str, obs_norm: &str) -> Result<Prepared> {
        let action = action_key(store, self.action.as_deref())?;
        let entry = CacheEntry::open(store, cache)?;
        let (tr, va) = self.selections();
        let sampler =
            |sel: &Selection| cached_sampler(store, &entry, self.spec, &action, sel, Access::Mmap);
        let train = sampler(&tr)?;
        let val = if self.val_ratio > 0.0 {
            Some(sampler(&va)?)
        } else {
            None
        };
        let (dims, action_dim) = train.dims();
        let rule = match obs_norm {
            "auto" if entry.manifest.encoder.kind == "identity" => "maxabs",
            "auto" => "none",
            m => m,
        };
        let obs_normalizer = match rule {
            "none" => None,
            r => Some(obs_normalizer(&entry, store, r)?),
        };
        Ok(Prepared {
            config: self.decoder_config(action_dim, dims[0]),
            train,
            val,
            image: None,
            normalizer: action_normalizer(store, &action, self.action_norm)?,
            obs_normalizer,
            action_key: action,
            cache_key: Some(entry.manifest.key.clone()),
            store_content_hash: store.manifest().content_hash.clone(),
        })
    }

    /// Stage 1 or the end-to-end baseline: an image model on `store`'s frames.
    pub fn image(&self, store: &Store, inputs: &ImageInputs<'_>) -> Result<Prepared> {
        let action = action_key(store, self.action.as_deref())?;
        let (model, frames, obs_cols) = image_model(store, inputs, &action)?;
        let action_col = obs_cols.len();
        let (tr, va) = self.selections();
        let sampler = |sel: &Selection| -> Result<Sampler> {
            Ok(Sampler::new(
                self.spec,
                select_episodes(store, sel)?,
                frames.clone(),
                obs_cols.clone(),
                action_col,
            )?)
        };
        let train = sampler(&tr)?;
        let val = if self.val_ratio > 0.0 {
            Some(sampler(&va)?)
        } else {
            None
        };
        let action_dim = train.dims().1;
        Ok(Prepared {
            config: self.decoder_config(action_dim, model.encoder.output_dim()),
            train,
            val,
            image: Some(model),
            normalizer: action_normalizer(store, &action, self.action_norm)?,
            obs_normalizer: None,
            action_key: action,
            cache_key: None,
            store_content_hash: store.manifest().content_hash.clone(),
        })
    }
}

/// The action feature: `given`, else the store's (first) action feature.
pub fn action_key(store: &Store, given: Option<&str>) -> Result<String> {
    match given {
        Some(a) => Ok(a.to_string()),
        None => store
            .manifest()
            .features
            .iter()
            .find(|f| f.kind == FeatureKind::Action)
            .map(|f| f.name.clone())
            .ok_or_else(|| {
                Error::Input("the store has no action feature; name one with --action".into())
            }),
    }
}

/// The action normaliser `rule` from the store's statistics of `action`.
pub fn action_normalizer(store: &Store, action: &str, rule: ActionNorm) -> Result<Normalizer> {
    let st = store.stats()?;
    let a = st
        .features
        .get(action)
        .ok_or_else(|| Error::Input(format!("stats.json has no {action:?}")))?;
    Ok(Normalizer::from_stats(rule, &a.min, &a.max))
}

/// The observation normaliser `rule` (`maxabs`, `hybrid`, `minmax`) over every embedding of a
/// cache entry of `store`.
pub fn obs_normalizer(entry: &CacheEntry, store: &Store, rule: &str) -> Result<Normalizer> {
    let (lo, hi) = obs_range(entry)?;
    Ok(match rule {
        "maxabs" => Normalizer::from_max_abs(&lo, &hi),
        "minmax" => Normalizer::from_range(&lo, &hi),
        "hybrid" => {
            // The entry's rows: the module's output (unchanged: an encoder's features), then
            // the appended store features by name.
            let spec = &entry.manifest.preprocessing.spec;
            let mut dims = vec![true; spec.output_dim.unwrap_or(0)];
            let mut feats = Vec::new();
            for name in &spec.append {
                let (_, f) = store.feature(name).ok_or_else(|| {
                    Error::Input(format!(
                        "cache entry {} appends feature {name:?}, which the store lacks",
                        entry.manifest.key
                    ))
                })?;
                feats.push((name.clone(), f.elements()));
            }
            dims.extend(quaternion_dims(&feats));
            if dims.len() != lo.len() {
                return Err(Error::Input(format!(
                    "cache entry {}: its spec describes {} dimensions, its rows have {}",
                    entry.manifest.key,
                    dims.len(),
                    lo.len()
                )));
            }
            Normalizer::hybrid(&lo, &hi, &dims)
        }
        other => {
            return Err(Error::Input(format!(
                "unknown observation normalisation {other:?}"
            )))
        }
    })
}

/// Per-dimension minima and maxima over every embedding of a cache entry.
fn obs_range(entry: &CacheEntry) -> Result<(Vec<f64>, Vec<f64>)> {
    let frames = CachedFrames::open(entry, Access::Mmap)?;
    let d = frames.embedding_dim();
    let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
    let n = entry.manifest.frames;
    let mut buf = Vec::new();
    for start in (0..n).step_by(4096) {
        let rows: Vec<u64> = (start..(start + 4096).min(n)).collect();
        buf.resize(rows.len() * d, 0.0);
        frames.gather(0, &rows, &mut buf);
        for row in buf.chunks_exact(d) {
            for (k, &v) in row.iter().enumerate() {
                lo[k] = lo[k].min(f64::from(v));
                hi[k] = hi[k].max(f64::from(v));
            }
        }
    }
    if n == 0 {
        return Err(Error::Input(format!(
            "cache entry {} has no frames",
            entry.manifest.key
        )));
    }
    Ok((lo, hi))
}

/// The image model of a store and the frames it samples from: the cameras (`uint8` in memory)
/// then the low-dim observations, then the action column last; the third value is the
/// observation columns.
pub fn image_model(
    store: &Store,
    inputs: &ImageInputs<'_>,
    action: &str,
) -> Result<(ImageModel, Arc<dyn Frames>, Vec<usize>)> {
    let feats = &store.manifest().features;
    let image_keys = inputs.image_keys.clone().unwrap_or_else(|| {
        feats
            .iter()
            .filter(|f| f.is_image())
            .map(|f| f.name.clone())
            .collect()
    });
    if image_keys.is_empty() {
        return Err(Error::Input("the store has no image features".into()));
    }
    let lowdim_keys = inputs.lowdim_keys.clone().unwrap_or_else(|| {
        feats
            .iter()
            .filter(|f| {
                // robomimic's `obs.*`, LeRobot's and the collectors' `observation.*` (not the
                // raw simulator `states`, nor what `skip` names)
                !f.is_image()
                    && f.kind == FeatureKind::State
                    && (f.name.starts_with("obs.") || f.name.starts_with("observation."))
                    && !inputs.skip.contains(&f.name.as_str())
            })
            .map(|f| f.name.clone())
            .collect()
    });
    let shape = store
        .feature(&image_keys[0])
        .map(|(_, f)| f.shape.clone())
        .ok_or_else(|| Error::Input(format!("no image feature {:?}", image_keys[0])))?;
    if shape.len() != 3 {
        return Err(Error::Input(format!("{} is not [H, W, C]", image_keys[0])));
    }
    let crop = inputs.crop.unwrap_or([
        (shape[0] as f64 * 0.9).round() as usize,
        (shape[1] as f64 * 0.9).round() as usize,
    ]);
    let cams: Arc<dyn Frames> = Arc::new(ImageFrames::load(store, &image_keys)?);
    let mut cols = lowdim_keys.clone();
    cols.push(action.to_string());
    let low = InMemoryFrames::load(store, &cols)?;
    let lowdim_dims: Vec<usize> = (0..lowdim_keys.len()).map(|i| low.dim(i)).collect();
    let frames: Arc<dyn Frames> = Arc::new(StackedFrames::new(vec![cams, Arc::new(low)]));
    // the low-dim observations are normalised to [-1, 1] from the store's statistics (DP)
    let stats = store.stats()?;
    let (mut lo, mut hi) = (Vec::new(), Vec::new());
    for k in &lowdim_keys {
        let f = stats
            .features
            .get(k)
            .ok_or_else(|| Error::Input(format!("stats.json has no {k:?}")))?;
        lo.extend_from_slice(&f.min);
        hi.extend_from_slice(&f.max);
    }
    let norm = Normalizer::from_min_max(&lo, &hi);
    let encoder = EncoderConfig {
        backbone: inputs.backbone,
        cameras: image_keys.len(),
        image: [shape[2], crop[0], crop[1]],
        keypoints: 32,
        feature_dim: inputs.feature_dim,
        lowdim_dim: lowdim_dims.iter().sum(),
        lowdim_scale: norm.scale,
        lowdim_offset: norm.offset,
        signed_images: true,
    };
    let obs_cols: Vec<usize> = (0..image_keys.len() + lowdim_keys.len()).collect();
    Ok((
        ImageModel {
            encoder,
            store_image: [shape[0], shape[1], shape[2]],
            image_keys,
            lowdim_keys,
            lowdim_dims,
        },
        frames,
        obs_cols,
    ))
}

/// End-to-end windows over every episode of a store (all cameras, the default low-dim
/// features), for `ptpdata bench train`.
pub fn image_sampler(
    store: &Store,
    spec: WindowSpec,
    inputs: &ImageInputs<'_>,
) -> Result<(ImageModel, Sampler)> {
    let action = action_key(store, None)?;
    let (model, frames, obs_cols) = image_model(store, inputs, &action)?;
    let n = obs_cols.len();
    let s = Sampler::new(
        spec,
        select_episodes(store, &Selection::All)?,
        frames,
        obs_cols,
        n,
    )?;
    Ok((model, s))
}

/// Makes `out` ready for a run: with `resume`, as it is (the loop continues its checkpoint);
/// otherwise it must hold no run, unless `overwrite` — then the old run's checkpoints, metrics
/// and plot go first, so that nothing of it is mistaken for the new one's.
pub fn claim_run_dir(out: &Path, resume: bool, overwrite: bool) -> Result<()> {
    if resume {
        return Ok(());
    }
    let ours = |n: &str| {
        n == "checkpoint" || n.starts_with("checkpoint-") || n == "metrics.csv" || n == "loss.png"
    };
    let found: Vec<PathBuf> = std::fs::read_dir(out)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| ours(&e.file_name().to_string_lossy()))
        .map(|e| e.path())
        .collect();
    if found.is_empty() {
        return Ok(());
    }
    if !overwrite {
        let step = std::fs::read(out.join("checkpoint").join("train.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| v.get("step").and_then(|s| s.as_u64()));
        return Err(Error::Input(format!(
            "{} already holds a run ({}): pass --resume to continue it or --overwrite to train \
             a new one in its place",
            out.display(),
            match step {
                Some(s) => format!("checkpoint at step {s}"),
                None => "metrics.csv or checkpoints".into(),
            }
        )));
    }
    for p in found {
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        r.map_err(|e| Error::io(&p, e))?;
    }
    Ok(())
}
