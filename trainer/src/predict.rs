//! Self-verified inference at one step of a recorded episode (`ptpdata predict`): the
//! observation history from a cache of the store, the executed past from the store's actions,
//! and next to the prediction the actions that were really taken. With a dump, also what another
//! implementation of the policy (the Python package's `load_policy`) is checked against.
//!
//! A policy trained with its encoder in the loop (`train policy --end-to-end`) has no cache of
//! its own; it reads the store's cache of the encoder it acts through (the EMA export beside its
//! checkpoint, `ptpdata cache --encoder RUN/checkpoint/encoder_ema.pt STORE`), which embeds
//! frames exactly as the trained policy saw them in evaluation.

use std::path::Path;

use ptpdata_cache_store::{cached_sampler, Access, CacheEntry};
use ptpdata_sampler::{Batch, Selection};
use ptpdata_schemas::Store;
use serde::Serialize;

use crate::policy::{Policy, Prediction, SampleOptions};
use crate::{Error, Result};

/// The denoiser's output on fixed inputs at one diffusion step.
#[derive(Clone, Debug, Serialize)]
pub struct Probe {
    /// Diffusion step.
    pub t: i64,
    /// Sequences.
    pub n: usize,
    /// The inputs (`n` sequences of `[horizon, action_dim]`).
    pub x: Vec<f32>,
    /// The predicted noise.
    pub eps: Vec<f32>,
}

/// What another implementation is checked against: the inputs, every sample drawn with the
/// verification scores and choice, and two denoiser probes.
#[derive(Clone, Debug, Serialize)]
pub struct Dump {
    /// The observation history.
    pub obs: Vec<f32>,
    /// The executed past.
    pub past: Vec<f32>,
    /// The sampling options.
    pub options: SampleOptions,
    /// Every sample drawn.
    pub samples: Vec<f32>,
    /// Their verification scores.
    pub scores: Vec<f32>,
    /// The chosen sample.
    pub chosen: usize,
    /// The actions returned.
    pub actions: Vec<Vec<f32>>,
    /// The denoiser at the first and the last diffusion step.
    pub probes: Vec<Probe>,
}

/// A prediction at one recorded step.
#[derive(Clone, Debug, Serialize)]
pub struct StepPrediction {
    /// The episode.
    pub episode: u64,
    /// The step.
    pub t: i64,
    /// What the policy chose.
    #[serde(flatten)]
    pub prediction: Prediction,
    /// What the demonstration did at those steps.
    pub recorded: Vec<Vec<f32>>,
}

/// The complete cache entry of `store` built from the end-to-end policy's own encoder export in
/// `run` (the same file, by its blake3), or an error that says how to build it.
pub fn own_encoder_entry(run: &Path, store: &Store) -> Result<String> {
    let pt = crate::agent::encoder_export(run);
    if !pt.is_file() {
        return Err(Error::Input(format!(
            "{}: the policy names no cache entry and has no {} (an end-to-end policy's encoder export); pass --cache KEY",
            run.display(),
            pt.display()
        )));
    }
    let hash = ptpdata_cache_store::encoder::hash_checkpoint(&pt)?;
    let root = ptpdata_cache_store::cache_root(store)?;
    let found = ptpdata_cache_store::entry::complete_entries(&root)?
        .into_iter()
        .find(|e| e.manifest.encoder.checkpoint_blake3 == hash);
    match found {
        Some(e) => Ok(e.manifest.key),
        None => Err(Error::Input(format!(
            "{}: no cache of this end-to-end policy's encoder in {}; build it with `ptpdata cache --encoder {} {}` (or pass --cache KEY)",
            run.display(),
            store.root().display(),
            pt.display(),
            store.root().display()
        ))),
    }
}

/// Predicts with `policy` (loaded from `run`) at step `t` of episode `episode` of `store`,
/// reading observations from cache entry `cache` (default: the policy's own, else its encoder
/// export's); with `dump`, also what another implementation is checked against.
pub fn predict_at(
    policy: &Policy,
    run: &Path,
    store: &Store,
    cache: Option<&str>,
    (episode, t): (u64, i64),
    opts: &SampleOptions,
    dump: bool,
) -> Result<(StepPrediction, Option<Dump>)> {
    let c = &policy.config;
    let key = match (cache, &c.cache_key) {
        (Some(k), _) => k.to_string(),
        (None, Some(k)) => k.clone(),
        (None, None) => own_encoder_entry(run, store)?,
    };
    let entry = CacheEntry::open(store, &key)?;
    if entry.manifest.embedding_dim != c.decoder.obs_dim {
        return Err(Error::Input(format!(
            "cache {key} of {} has {}-wide embeddings, the policy takes {}-wide observations (another encoder's cache?)",
            store.root().display(),
            entry.manifest.embedding_dim,
            c.decoder.obs_dim
        )));
    }
    let d = &c.decoder;
    let spec = c.window_spec();
    let sampler = cached_sampler(
        store,
        &entry,
        spec,
        &c.action_key,
        &Selection::All,
        Access::Mmap,
    )?;
    let w = (0..sampler.len())
        .find(|&i| {
            let info = sampler.window_info(i);
            info.episode_index == episode && info.t == t
        })
        .ok_or_else(|| {
            Error::Input(format!(
                "no window at episode {episode} step {t} (steps run from 0 to the episode length - {})",
                spec.pad_after_clamped().min(d.horizon) + 1
            ))
        })?;
    let mut b = Batch::default();
    sampler.fill_batch(&[w], &mut b);
    let info = sampler.window_info(w);
    let ad = d.action_dim;
    // the executed past: the recorded actions before t that lie inside the episode
    let past_tokens = (0..d.n_obs - 1).filter(|&i| !info.action_is_pad[i]).count();
    let first = d.n_obs - 1 - past_tokens;
    let past = &b.actions[first * ad..(d.n_obs - 1) * ad];
    let prediction = policy.predict(&b.obs[0], past, opts)?;
    let dump = if dump {
        let options = SampleOptions {
            samples: prediction.samples,
            ..*opts
        };
        // the same seed draws the same samples predict scored
        let samples = policy.sample(
            &b.obs[0],
            prediction.samples,
            options.steps,
            options.kind,
            options.seed,
        )?;
        let n = 3;
        let len = n * d.horizon * ad;
        // fixed, spread inputs: a golden-ratio sequence over [-2, 2)
        let x: Vec<f32> = (0..len)
            .map(|j| ((j as f64 * 0.618_033_988_7).fract() * 4.0 - 2.0) as f32)
            .collect();
        let mut probes = Vec::new();
        for t in [c.diffusion_steps as i64 - 1, 0] {
            let eps = policy.denoise(&x, n, t, &b.obs[0])?;
            probes.push(Probe {
                t,
                n,
                x: x.clone(),
                eps,
            });
        }
        Some(Dump {
            obs: b.obs[0].clone(),
            past: past.to_vec(),
            options,
            samples,
            scores: prediction.scores.clone(),
            chosen: prediction.chosen,
            actions: prediction.actions.clone(),
            probes,
        })
    } else {
        None
    };
    let from = d.n_obs - 1;
    let recorded: Vec<Vec<f32>> = (from..from + prediction.actions.len())
        .map(|i| b.actions[i * ad..(i + 1) * ad].to_vec())
        .collect();
    Ok((
        StepPrediction {
            episode,
            t,
            prediction,
            recorded,
        },
        dump,
    ))
}
