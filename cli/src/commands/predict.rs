//! `ptpdata predict RUN --store STORE --episode E --t T`: self-verified inference at one step of a
//! recorded episode — the observation history from the policy's cache, the executed past from
//! the store's actions — next to the action that was really taken.
//!
//! A policy trained with its encoder in the loop (`train policy --end-to-end`) has no cache of
//! its own; it reads the store's cache of the encoder it acts through (the EMA export beside its
//! checkpoint, `ptpdata cache --encoder RUN/checkpoint/encoder_ema.pt STORE`), which embeds
//! frames exactly as the trained policy saw them in evaluation.

use crate::choices::choices;
use std::path::PathBuf;

use anyhow::Context;
use ptpdata_cache_store::{cached_sampler, Access, CacheEntry};
use ptpdata_sampler::{Batch, Selection};
use ptpdata_schemas::Store;
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::{Policy, Prediction, SampleOptions};
use serde::Serialize;

use crate::util::print_json;

/// Arguments of `ptpdata predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run directory (or its checkpoint/) of `ptpdata train decoder` (or of `train policy
    /// --end-to-end`, whose observations come from the store's cache of its own encoder export).
    pub run: PathBuf,
    /// The store the policy's cache belongs to.
    #[arg(long)]
    pub store: PathBuf,
    /// Read the observations from this cache entry of STORE instead (default: the policy's own
    /// cache key; for an end-to-end policy, the entry built from its encoder_ema.pt). Its
    /// embedding width must be the policy's observation width.
    #[arg(long, value_name = "KEY")]
    pub cache: Option<String>,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Step inside the episode.
    #[arg(long, default_value_t = 20)]
    pub t: i64,
    /// Samples drawn in one batch once the executed past is known.
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    /// Actions returned.
    #[arg(long, default_value_t = 1)]
    pub action_steps: usize,
    /// Denoising steps.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// ddpm or ddim.
    #[arg(long, default_value = "ddpm", value_parser = choices::<SamplerKind>(SamplerKind::NAMES))]
    pub sampler: SamplerKind,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
    /// Also write what another implementation of the policy (the Python package's
    /// `ptpdata.torch.load_policy`) is checked against, as JSON: the observation history, the
    /// executed past, every sample drawn with the verification scores and choice, and the
    /// denoiser's output on fixed inputs at the first and last diffusion steps.
    #[arg(long, value_name = "FILE")]
    pub dump: Option<PathBuf>,
}

#[derive(Serialize)]
struct Probe {
    t: i64,
    n: usize,
    x: Vec<f32>,
    eps: Vec<f32>,
}

#[derive(Serialize)]
struct Dump<'a> {
    obs: &'a [f32],
    past: &'a [f32],
    options: &'a SampleOptions,
    samples: Vec<f32>,
    scores: &'a [f32],
    chosen: usize,
    actions: &'a [Vec<f32>],
    probes: Vec<Probe>,
}

#[derive(Serialize)]
struct Out {
    episode: u64,
    t: i64,
    #[serde(flatten)]
    prediction: Prediction,
    /// What the demonstration did at those steps.
    recorded: Vec<Vec<f32>>,
}

impl Args {
    /// The complete cache entry of `store` built from the end-to-end policy's own encoder
    /// export (the same file, by its blake3), or an error that says how to build it.
    fn own_encoder_entry(&self, store: &Store) -> anyhow::Result<String> {
        let inner = self.run.join(ptpdata_trainer::train::CHECKPOINT_DIR);
        let dir = if inner.is_dir() {
            inner
        } else {
            self.run.clone()
        };
        let pt = dir.join("encoder_ema.pt");
        if !pt.is_file() {
            anyhow::bail!(
                "{}: the policy names no cache entry and has no {} (an end-to-end policy's encoder export); pass --cache KEY",
                self.run.display(),
                pt.display()
            );
        }
        let hash = ptpdata_cache_store::encoder::hash_checkpoint(&pt)?;
        let root = ptpdata_cache_store::cache_root(store)?;
        let found = ptpdata_cache_store::entry::complete_entries(&root)?
            .into_iter()
            .find(|e| e.manifest.encoder.checkpoint_blake3 == hash);
        match found {
            Some(e) => Ok(e.manifest.key),
            None => anyhow::bail!(
                "{}: no cache of this end-to-end policy's encoder in {}; build it with `ptpdata cache --encoder {} {}` (or pass --cache KEY)",
                self.run.display(),
                self.store.display(),
                pt.display(),
                self.store.display()
            ),
        }
    }

    pub fn run(&self) -> anyhow::Result<i32> {
        ptpdata_trainer::tch::set_num_threads(
            std::thread::available_parallelism().map_or(1, |n| n.get()) as i32,
        );
        let policy = Policy::load(&self.run, ptpdata_trainer::tch::Device::Cpu)?;
        let c = &policy.config;
        let store = Store::open(&self.store)?;
        let key = match (&self.cache, &c.cache_key) {
            (Some(k), _) => k.clone(),
            (None, Some(k)) => k.clone(),
            (None, None) => self.own_encoder_entry(&store)?,
        };
        let entry = CacheEntry::open(&store, &key)?;
        if entry.manifest.embedding_dim != c.decoder.obs_dim {
            anyhow::bail!(
                "cache {key} of {} has {}-wide embeddings, the policy takes {}-wide observations (another encoder's cache?)",
                self.store.display(),
                entry.manifest.embedding_dim,
                c.decoder.obs_dim
            );
        }
        let d = &c.decoder;
        let spec = c.window_spec();
        let sampler = cached_sampler(
            &store,
            &entry,
            spec,
            &c.action_key,
            &Selection::All,
            Access::Mmap,
        )?;
        let w = (0..sampler.len())
            .find(|&i| {
                let info = sampler.window_info(i);
                info.episode_index == self.episode && info.t == self.t
            })
            .with_context(|| {
                format!(
                    "no window at episode {} step {} (steps run from 0 to the episode length - {})",
                    self.episode,
                    self.t,
                    spec.pad_after_clamped().min(d.horizon) + 1
                )
            })?;
        let mut b = Batch::default();
        sampler.fill_batch(&[w], &mut b);
        let info = sampler.window_info(w);
        let ad = d.action_dim;
        // the executed past: the recorded actions before t that lie inside the episode
        let past_tokens = (0..d.n_obs - 1).filter(|&i| !info.action_is_pad[i]).count();
        let first = d.n_obs - 1 - past_tokens;
        let past = &b.actions[first * ad..(d.n_obs - 1) * ad];
        let prediction = policy.predict(
            &b.obs[0],
            past,
            &SampleOptions {
                samples: self.samples,
                action_steps: self.action_steps,
                steps: self.steps,
                kind: self.sampler,
                seed: self.seed,
            },
        )?;
        if let Some(path) = &self.dump {
            let opts = SampleOptions {
                samples: prediction.samples,
                action_steps: self.action_steps,
                steps: self.steps,
                kind: self.sampler,
                seed: self.seed,
            };
            // the same seed draws the same samples predict scored
            let samples = policy.sample(
                &b.obs[0],
                prediction.samples,
                opts.steps,
                opts.kind,
                opts.seed,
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
            let dump = Dump {
                obs: &b.obs[0],
                past,
                options: &opts,
                samples,
                scores: &prediction.scores,
                chosen: prediction.chosen,
                actions: &prediction.actions,
                probes,
            };
            let f = std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?;
            serde_json::to_writer(std::io::BufWriter::new(f), &dump)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        let from = d.n_obs - 1;
        let recorded: Vec<Vec<f32>> = (from..from + prediction.actions.len())
            .map(|i| b.actions[i * ad..(i + 1) * ad].to_vec())
            .collect();
        let out = Out {
            episode: self.episode,
            t: self.t,
            prediction,
            recorded,
        };
        if self.json {
            print_json(&out)?;
        } else {
            println!(
                "episode {} t {}: {} samples, chose {} (verification MSE {:.4}; all: {})",
                out.episode,
                out.t,
                out.prediction.samples,
                out.prediction.chosen,
                out.prediction
                    .scores
                    .get(out.prediction.chosen)
                    .copied()
                    .unwrap_or(0.0),
                out.prediction
                    .scores
                    .iter()
                    .map(|s| format!("{s:.4}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            for (k, (a, r)) in out.prediction.actions.iter().zip(&out.recorded).enumerate() {
                let f = |v: &[f32]| {
                    v.iter()
                        .map(|x| format!("{x:+.3}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                println!(
                    "  t+{k}: predicted [{}]\n        recorded  [{}]",
                    f(a),
                    f(r)
                );
            }
        }
        Ok(0)
    }
}
