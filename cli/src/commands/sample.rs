//! `ptpdata sample STORE`: show the training windows the sampler makes, for debugging.

use std::path::PathBuf;

use anyhow::Context;
use ptpdata_sampler::{show, Batch, Sampler, Selection, WindowInfo, WindowSpec};
use ptpdata_schemas::Store;
use serde::Serialize;

use crate::util::print_json;

/// Arguments of `ptpdata sample`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store directory, or `s3://bucket/prefix`.
    pub store: PathBuf,
    /// History length (observations per window).
    #[arg(long, default_value_t = 16)]
    pub n_obs: usize,
    /// Action tokens per window (past + current + future).
    #[arg(long, default_value_t = 32)]
    pub horizon: usize,
    /// History stride (ldp's subsample); the future stays dense.
    #[arg(long, default_value_t = 1)]
    pub subsample: usize,
    /// Steps a window may start before its episode (clamped to sequence_length - 1). Default:
    /// train's, n_obs * subsample - 1 (a window anchored at every step from the first on).
    #[arg(long)]
    pub pad_before: Option<usize>,
    /// Steps a window may run past its episode (clamped to sequence_length - 1). Default:
    /// train's, horizon - n_obs.
    #[arg(long)]
    pub pad_after: Option<usize>,
    /// Observation features (default: every low-dim state feature except a simulator's full
    /// state, robomimic's `states`, which is privileged: name it to observe it).
    #[arg(long, num_args = 1.., value_delimiter = ',')]
    pub obs: Option<Vec<String>>,
    /// Observations from this embedding-cache entry (key or prefix, see `ptpdata cache list`)
    /// instead of store features.
    #[arg(long, conflicts_with = "obs")]
    pub cache: Option<String>,
    /// Action feature (default: the store's first action feature).
    #[arg(long)]
    pub action: Option<String>,
    /// Only episodes of this split / filter key.
    #[arg(long, conflicts_with = "val_ratio")]
    pub split: Option<String>,
    /// Hold out this fraction of episodes (seeded); windows come from the rest, or from the
    /// held-out ones with --val.
    #[arg(long)]
    pub val_ratio: Option<f64>,
    /// Seed of the --val-ratio split.
    #[arg(long, default_value_t = 42)]
    pub split_seed: u64,
    /// Only these episodes (episode_index values, comma-separated; --split / --val-ratio then
    /// select among them).
    #[arg(long, num_args = 1.., value_delimiter = ',')]
    pub episodes: Option<Vec<u64>>,
    /// With --val-ratio: the held-out episodes.
    #[arg(long, requires = "val_ratio")]
    pub val: bool,
    /// Windows to show.
    #[arg(long, default_value_t = 3)]
    pub show: usize,
    /// Show every window.
    #[arg(long)]
    pub all: bool,
    /// Include the window contents (observation and action values) in --json output.
    #[arg(long)]
    pub contents: bool,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Shown {
    #[serde(flatten)]
    info: WindowInfo,
    #[serde(skip_serializing_if = "Option::is_none")]
    obs: Option<Vec<Vec<f32>>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    actions: Option<Vec<f32>>,
}

#[derive(Serialize)]
struct Report<'a> {
    spec: &'a WindowSpec,
    sequence_length: usize,
    obs_keys: &'a [String],
    action_key: &'a str,
    episodes: usize,
    skipped_episodes: usize,
    windows: usize,
    shown: Vec<Shown>,
    /// For a store on object storage: bytes its Parquet readers fetched (ranged reads of the
    /// columns and pages needed).
    #[serde(skip_serializing_if = "Option::is_none")]
    bytes_fetched: Option<u64>,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let store = Store::open(&self.store)
            .with_context(|| format!("cannot open store {}", self.store.display()))?;
        let feats = &store.manifest().features;
        let obs_keys: Vec<String> = match (&self.obs, &self.cache) {
            (Some(k), _) => k.clone(),
            (None, Some(key)) => vec![format!("cache:{key}")],
            // Not robomimic's `states`: the simulator's full state is privileged (name it).
            (None, None) => feats
                .iter()
                .filter(|f| f.observed_by_default())
                .map(|f| f.name.clone())
                .collect(),
        };
        anyhow::ensure!(
            !obs_keys.is_empty(),
            "the store has no low-dim observation features (simulator state such as `states` is \
             not observed unless named); name some with --obs"
        );
        let action_key = ptpdata_trainer::setup::action_key(&store, self.action.as_deref())?;
        let train = WindowSpec::training(self.n_obs, self.horizon, self.subsample);
        let spec = WindowSpec {
            pad_before: self.pad_before.unwrap_or(train.pad_before),
            pad_after: self.pad_after.unwrap_or(train.pad_after),
            ..train
        };
        let selection = match (&self.split, self.val_ratio) {
            (Some(s), _) => Selection::Split(s.clone()),
            (None, Some(r)) if self.val => Selection::Val {
                val_ratio: r,
                seed: self.split_seed,
            },
            (None, Some(r)) => Selection::Train {
                val_ratio: r,
                seed: self.split_seed,
            },
            (None, None) => Selection::All,
        };
        let selection = match &self.episodes {
            Some(e) => Selection::Episodes {
                episodes: e.clone(),
                within: Box::new(selection),
            },
            None => selection,
        };
        let sampler = match &self.cache {
            Some(key) => ptpdata_cache_store::CacheEntry::open(&store, key).and_then(|entry| {
                ptpdata_cache_store::cached_sampler(
                    &store,
                    &entry,
                    spec,
                    &action_key,
                    &selection,
                    ptpdata_cache_store::Access::Mmap,
                )
            })?,
            None => Sampler::from_store(&store, spec, &obs_keys, &action_key, &selection)
                .with_context(|| format!("cannot sample {}", self.store.display()))?,
        };
        if sampler.skipped_episodes() > 0 {
            eprintln!(
                "warning: {} of {} episodes are shorter than one window ({} steps, pads {} before / {} after) and were skipped",
                sampler.skipped_episodes(),
                sampler.episodes().len(),
                spec.sequence_length(),
                spec.pad_before_clamped(),
                spec.pad_after_clamped()
            );
        }
        let n = if self.all {
            sampler.len()
        } else {
            self.show.min(sampler.len())
        };
        let mut shown = Vec::with_capacity(n);
        let mut batch = Batch::default();
        for i in 0..n {
            let (obs, actions) = if self.contents {
                sampler.fill_batch(&[i], &mut batch);
                (Some(batch.obs.clone()), Some(batch.actions.clone()))
            } else {
                (None, None)
            };
            shown.push(Shown {
                info: sampler.window_info(i),
                obs,
                actions,
            });
        }
        let report = Report {
            spec: &spec,
            sequence_length: spec.sequence_length(),
            obs_keys: &obs_keys,
            action_key: &action_key,
            episodes: sampler.episodes().len(),
            skipped_episodes: sampler.skipped_episodes(),
            windows: sampler.len(),
            shown,
            bytes_fetched: store
                .remote()
                .map(|d| d.remote.fetched.load(std::sync::atomic::Ordering::Relaxed)),
        };
        if self.json {
            print_json(&report)?;
            return Ok(0);
        }
        use std::io::Write;
        let mut o = std::io::stdout().lock();
        writeln!(
            o,
            "{} windows over {} episodes (sequence_length {}, obs at positions {:?}, actions at {:?})",
            report.windows,
            report.episodes,
            report.sequence_length,
            spec.obs_positions(),
            spec.action_positions()
        )?;
        writeln!(o, "obs: {}   action: {}", obs_keys.join(", "), action_key)?;
        for (i, s) in report.shown.iter().enumerate() {
            let w = &s.info;
            writeln!(
                o,
                "window {i}: episode {} t={} start={} dp_index={:?}",
                w.episode_index, w.t, w.start, w.dp_index
            )?;
            writeln!(
                o,
                "  obs rows     {}   obs_is_pad    {}",
                show::rows(&w.obs_rows),
                show::pad_mask(&w.obs_is_pad)
            )?;
            writeln!(
                o,
                "  action rows  {}   action_is_pad {}",
                show::rows(&w.action_rows),
                show::pad_mask(&w.action_is_pad)
            )?;
        }
        Ok(0)
    }
}
