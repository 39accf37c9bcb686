//! Training windows over a ptpdata store: past and future action tokens, observation history,
//! pad masks, batches.
//!
//! The contract is Diffusion Policy's (REFERENCE §1), reproduced exactly — the same windows, in
//! the same order before shuffling, with the same edge replication — plus what DP leaves out:
//! LeRobot-style pad masks and the window's anchor `(episode_index, t)`. See [`spec`] for the
//! semantics and `tests/e2e/py/dp_sampler.py` for the numpy port it is tested against.
//!
//! Key types: [`WindowSpec`] (shape of a window), [`Sampler`] (the window list over selected
//! episodes, reading vectors through a [`Frames`] backend), [`Batch`] (contiguous `f32` buffers a
//! trainer wraps as tensors without copying) and [`Order`] (deterministic shuffle per epoch,
//! sharding, drop-last, endless iteration).
//!
//! [`Prefetch`] fills batches on worker threads ahead of the consumer, in the same order as a
//! single thread would.
//!
//! [`StreamingSampler`] serves data larger than RAM: it reads whole episodes from the Parquet
//! parts into a shuffle buffer of bounded size and draws windows from it.
#![warn(missing_docs)]

pub mod backend;
pub mod prefetch;
pub mod show;
pub mod spec;
pub mod stream;

use std::sync::Arc;

use ptpdata_schemas::Store;
use serde::Serialize;

pub use backend::{Frames, ImageFrames, InMemoryFrames, Precision, StackedFrames};
pub use prefetch::Prefetch;
pub use spec::{dp_index, frame_at, Window, WindowSpec};
pub use stream::{EpisodeColumns, StreamStats, StreamingSampler};

/// Errors of the sampler.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The window spec is inconsistent.
    #[error("invalid window spec: {0}")]
    Spec(String),
    /// No selected episode is long enough for one window.
    #[error("no episode can hold a window of {needed} steps (sequence_length minus the clamped pads); the longest selected episode has {longest} steps: lower n_obs, horizon or subsample, or raise pad_before / pad_after")]
    NoWindows {
        /// Steps an episode needs for one window.
        needed: usize,
        /// Longest selected episode.
        longest: u64,
    },
    /// A feature name the store does not have.
    #[error("no feature {name:?} in the store; available: {available:?}")]
    UnknownFeature {
        /// Asked for.
        name: String,
        /// Present.
        available: Vec<String>,
    },
    /// A feature that cannot be a vector input.
    #[error("feature {name:?} cannot be sampled as a vector: {why}")]
    NotLowDim {
        /// The feature.
        name: String,
        /// Why not.
        why: String,
    },
    /// A split / filter key the store does not have.
    #[error("no split {split:?} in the store; splits: {available:?}")]
    UnknownSplit {
        /// Asked for.
        split: String,
        /// Present.
        available: Vec<String>,
    },
    /// An episode index the store does not have.
    #[error(
        "episode {episode} is not in the store (it has {count} episodes, indices {first}..={last})"
    )]
    UnknownEpisode {
        /// Asked for.
        episode: u64,
        /// Episodes in the store.
        count: usize,
        /// Its smallest episode index.
        first: u64,
        /// Its largest.
        last: u64,
    },
    /// Store error.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
    /// An error of a backend outside this crate (the embedding cache, say).
    #[error(transparent)]
    Backend(Box<dyn std::error::Error + Send + Sync>),
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Which episodes windows are drawn from.
#[derive(Clone, Debug, PartialEq)]
pub enum Selection {
    /// Every episode.
    All,
    /// Episodes in this split / filter key.
    Split(String),
    /// The training side of a seeded episode-level split (`val_ratio` of the episodes held out,
    /// at least one and at most all but one when `val_ratio > 0`).
    Train {
        /// Fraction held out.
        val_ratio: f64,
        /// Seed of the split.
        seed: u64,
    },
    /// The held-out side of that split.
    Val {
        /// Fraction held out.
        val_ratio: f64,
        /// Seed of the split.
        seed: u64,
    },
    /// Only the episodes with these `episode_index` values (LeRobot's `episodes=`), in store
    /// order, and among them what `within` selects (a seeded split is then drawn over them).
    Episodes {
        /// Episode indices; each must exist.
        episodes: Vec<u64>,
        /// The selection applied to those episodes.
        within: Box<Selection>,
    },
}

/// One step of splitmix64 on `state`: the small, seedable generator behind the sampler's
/// shuffles and the trainer's dropout masks.
pub fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// splitmix64.
pub(crate) struct Rng(pub(crate) u64);
impl Rng {
    fn next(&mut self) -> u64 {
        splitmix64(&mut self.0)
    }
    pub(crate) fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

pub(crate) fn shuffle<T>(v: &mut [T], rng: &mut Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.below(i + 1));
    }
}

/// An episode the sampler draws from.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct EpisodeRef {
    /// The store's episode index.
    pub episode_index: u64,
    /// Its first global row.
    pub from_row: u64,
    /// Its length.
    pub len: usize,
}

/// Everything about one window, for inspection (`ptpdata sample`) and tests.
#[derive(Clone, Debug, Serialize)]
pub struct WindowInfo {
    /// The store's episode index.
    pub episode_index: u64,
    /// Episode-local current step (may lie in the padding before the episode).
    pub t: i64,
    /// Episode-local first step of the window.
    pub start: i64,
    /// Diffusion Policy's `[buffer_start, buffer_end, sample_start, sample_end]`.
    pub dp_index: [i64; 4],
    /// Global rows of the observations.
    pub obs_rows: Vec<u64>,
    /// Global rows of the action tokens.
    pub action_rows: Vec<u64>,
    /// Padding flags of the observations.
    pub obs_is_pad: Vec<bool>,
    /// Padding flags of the action tokens.
    pub action_is_pad: Vec<bool>,
}

/// A batch as contiguous buffers.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Windows in the batch.
    pub size: usize,
    /// Per observation column, `[size, n_obs, dim]`.
    pub obs: Vec<Vec<f32>>,
    /// `[size, horizon, action_dim]`.
    pub actions: Vec<f32>,
    /// `[size, n_obs]`, 1 where the observation is edge padding.
    pub obs_is_pad: Vec<u8>,
    /// `[size, horizon]`, 1 where the action token is edge padding.
    pub action_is_pad: Vec<u8>,
    /// `(episode_index, t)` per window.
    pub anchors: Vec<(u64, i64)>,
    /// The prefetch worker that filled it (recycled batches go back to it, so that its buffers
    /// stay in that core's cache).
    origin: usize,
}

/// Windows over the selected episodes of a store.
pub struct Sampler {
    spec: WindowSpec,
    episodes: Vec<EpisodeRef>,
    windows: Vec<Window>,
    frames: Arc<dyn Frames>,
    obs_cols: Vec<usize>,
    action_col: usize,
    skipped_episodes: usize,
    obs_pos: Vec<usize>,
    act_pos: Vec<usize>,
}

/// Chooses the episodes of `store` that `selection` names.
pub fn select_episodes(store: &Store, selection: &Selection) -> Result<Vec<EpisodeRef>> {
    select_among(store, selection, None)
}

fn select_among(
    store: &Store,
    selection: &Selection,
    only: Option<&std::collections::BTreeSet<u64>>,
) -> Result<Vec<EpisodeRef>> {
    let records: Vec<&ptpdata_schemas::EpisodeRecord> = store
        .episodes()
        .iter()
        .filter(|e| only.is_none_or(|o| o.contains(&e.episode_index)))
        .collect();
    let all: Vec<EpisodeRef> = records
        .iter()
        .map(|e| EpisodeRef {
            episode_index: e.episode_index,
            from_row: e.from_row,
            len: e.length as usize,
        })
        .collect();
    Ok(match selection {
        Selection::All => all,
        Selection::Episodes { episodes, within } => {
            let have: std::collections::BTreeSet<u64> =
                store.episodes().iter().map(|e| e.episode_index).collect();
            if let Some(&missing) = episodes.iter().find(|e| !have.contains(e)) {
                return Err(Error::UnknownEpisode {
                    episode: missing,
                    count: have.len(),
                    first: have.first().copied().unwrap_or(0),
                    last: have.last().copied().unwrap_or(0),
                });
            }
            let mut set: std::collections::BTreeSet<u64> = episodes.iter().copied().collect();
            if let Some(o) = only {
                set.retain(|e| o.contains(e));
            }
            select_among(store, within, Some(&set))?
        }
        Selection::Split(s) => {
            if !store.manifest().splits.contains_key(s) {
                return Err(Error::UnknownSplit {
                    split: s.clone(),
                    available: store.manifest().splits.keys().cloned().collect(),
                });
            }
            let keep: Vec<bool> = records.iter().map(|e| e.splits.contains(s)).collect();
            all.into_iter()
                .zip(keep)
                .filter(|(_, k)| *k)
                .map(|(e, _)| e)
                .collect()
        }
        Selection::Train { val_ratio, seed } | Selection::Val { val_ratio, seed } => {
            let n = all.len();
            let n_val = if *val_ratio <= 0.0 || n < 2 {
                0
            } else {
                ((n as f64 * val_ratio).round() as usize).clamp(1, n - 1)
            };
            let mut order: Vec<usize> = (0..n).collect();
            shuffle(&mut order, &mut Rng(*seed ^ 0x5EED_5A11));
            let mut is_val = vec![false; n];
            for &i in &order[..n_val] {
                is_val[i] = true;
            }
            let want_val = matches!(selection, Selection::Val { .. });
            all.into_iter()
                .enumerate()
                .filter(|(i, _)| is_val[*i] == want_val)
                .map(|(_, e)| e)
                .collect()
        }
    })
}

impl Sampler {
    /// A sampler over `episodes`, reading observation columns `obs_cols` and the action column
    /// `action_col` of `frames`.
    pub fn new(
        spec: WindowSpec,
        episodes: Vec<EpisodeRef>,
        frames: Arc<dyn Frames>,
        obs_cols: Vec<usize>,
        action_col: usize,
    ) -> Result<Self> {
        spec.validate()?;
        let mut windows = Vec::new();
        let mut skipped = 0;
        for (k, e) in episodes.iter().enumerate() {
            let r = spec.starts(e.len);
            if r.is_empty() {
                skipped += 1;
            }
            windows.extend(r.map(|start| Window {
                episode: k as u32,
                start,
            }));
        }
        if windows.is_empty() {
            return Err(Error::NoWindows {
                needed: (spec.sequence_length() - spec.pad_after_clamped())
                    .saturating_sub(spec.pad_before_clamped())
                    .max(1),
                longest: episodes.iter().map(|e| e.len as u64).max().unwrap_or(0),
            });
        }
        Ok(Sampler {
            obs_pos: spec.obs_positions(),
            act_pos: spec.action_positions(),
            spec,
            episodes,
            windows,
            frames,
            obs_cols,
            action_col,
            skipped_episodes: skipped,
        })
    }

    /// A sampler reading low-dim features of `store` from memory: observations `obs_keys`
    /// (concatenated per column), actions `action_key`.
    pub fn from_store(
        store: &Store,
        spec: WindowSpec,
        obs_keys: &[String],
        action_key: &str,
        selection: &Selection,
    ) -> Result<Self> {
        Self::from_store_as(store, spec, obs_keys, action_key, selection, Precision::F32)
    }

    /// [`Sampler::from_store`] holding the observation columns at `precision` (actions stay
    /// `f32`: they are small and the loss is computed on them; batches are always `f32`).
    pub fn from_store_as(
        store: &Store,
        spec: WindowSpec,
        obs_keys: &[String],
        action_key: &str,
        selection: &Selection,
        precision: Precision,
    ) -> Result<Self> {
        let mut names: Vec<String> = obs_keys.to_vec();
        names.push(action_key.to_string());
        let mut precisions = vec![precision; obs_keys.len()];
        precisions.push(Precision::F32);
        let frames = Arc::new(InMemoryFrames::load_as(store, &names, &precisions)?);
        let episodes = select_episodes(store, selection)?;
        Sampler::new(
            spec,
            episodes,
            frames,
            (0..obs_keys.len()).collect(),
            obs_keys.len(),
        )
    }

    /// The spec.
    pub fn spec(&self) -> &WindowSpec {
        &self.spec
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    /// True when there are no windows (never, after construction).
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// The windows, in DP's order (episode by episode, start ascending).
    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    /// The selected episodes.
    pub fn episodes(&self) -> &[EpisodeRef] {
        &self.episodes
    }

    /// Episodes too short for any window (skipped).
    pub fn skipped_episodes(&self) -> usize {
        self.skipped_episodes
    }

    /// Widths of the observation columns, then the action width.
    pub fn dims(&self) -> (Vec<usize>, usize) {
        (
            self.obs_cols.iter().map(|&c| self.frames.dim(c)).collect(),
            self.frames.dim(self.action_col),
        )
    }

    /// Everything about window `i`.
    pub fn window_info(&self, i: usize) -> WindowInfo {
        let w = self.windows[i];
        let e = self.episodes[w.episode as usize];
        let rows = |ps: &[usize]| -> (Vec<u64>, Vec<bool>) {
            ps.iter()
                .map(|&p| {
                    let (f, pad) = frame_at(w.start, p, e.len);
                    (e.from_row + f as u64, pad)
                })
                .unzip()
        };
        let (obs_rows, obs_is_pad) = rows(&self.obs_pos);
        let (action_rows, action_is_pad) = rows(&self.act_pos);
        WindowInfo {
            episode_index: e.episode_index,
            t: w.start + self.spec.current_position() as i64,
            start: w.start,
            dp_index: dp_index(&self.spec, w.start, e.len, e.from_row),
            obs_rows,
            action_rows,
            obs_is_pad,
            action_is_pad,
        }
    }

    /// Fills `batch` with windows `ids` (reusing its buffers).
    pub fn fill_batch(&self, ids: &[usize], batch: &mut Batch) {
        let (obs_dims, a_dim) = self.dims();
        batch.shape_for(&self.spec, ids.len(), &obs_dims, a_dim);
        let mut slot = self.slot();
        for (k, &i) in ids.iter().enumerate() {
            let w = self.windows[i];
            slot.fill(
                batch,
                k,
                &*self.frames,
                self.episodes[w.episode as usize],
                w.start,
            );
        }
    }

    fn slot(&self) -> Slot<'_> {
        Slot::new(
            &self.spec,
            &self.obs_pos,
            &self.act_pos,
            &self.obs_cols,
            self.action_col,
        )
    }
}

impl Batch {
    /// Sizes the buffers for `size` windows (keeping allocations).
    pub(crate) fn shape_for(
        &mut self,
        spec: &WindowSpec,
        size: usize,
        obs_dims: &[usize],
        a_dim: usize,
    ) {
        let (n_obs, h) = (spec.n_obs, spec.horizon);
        self.size = size;
        self.obs.resize_with(obs_dims.len(), Vec::new);
        for (buf, d) in self.obs.iter_mut().zip(obs_dims) {
            buf.resize(size * n_obs * d, 0.0);
        }
        self.actions.resize(size * h * a_dim, 0.0);
        self.obs_is_pad.resize(size * n_obs, 0);
        self.action_is_pad.resize(size * h, 0);
        self.anchors.clear();
    }
}

/// How to write one window into a batch slot; shared by the in-memory and streaming samplers.
pub(crate) struct Slot<'a> {
    spec: &'a WindowSpec,
    obs_pos: &'a [usize],
    act_pos: &'a [usize],
    obs_cols: &'a [usize],
    action_col: usize,
    obs_rows: Vec<u64>,
    act_rows: Vec<u64>,
}

impl<'a> Slot<'a> {
    pub(crate) fn new(
        spec: &'a WindowSpec,
        obs_pos: &'a [usize],
        act_pos: &'a [usize],
        obs_cols: &'a [usize],
        action_col: usize,
    ) -> Self {
        Slot {
            spec,
            obs_pos,
            act_pos,
            obs_cols,
            action_col,
            obs_rows: vec![0; spec.n_obs],
            act_rows: vec![0; spec.horizon],
        }
    }

    /// Writes the window of episode `e` starting at `start` into slot `k` of `batch`, reading
    /// rows `e.from_row + local` of `frames`.
    pub(crate) fn fill(
        &mut self,
        batch: &mut Batch,
        k: usize,
        frames: &dyn Frames,
        e: EpisodeRef,
        start: i64,
    ) {
        let (n_obs, h) = (self.spec.n_obs, self.spec.horizon);
        for (j, &p) in self.obs_pos.iter().enumerate() {
            let (f, pad) = frame_at(start, p, e.len);
            self.obs_rows[j] = e.from_row + f as u64;
            batch.obs_is_pad[k * n_obs + j] = pad as u8;
        }
        for (j, &p) in self.act_pos.iter().enumerate() {
            let (f, pad) = frame_at(start, p, e.len);
            self.act_rows[j] = e.from_row + f as u64;
            batch.action_is_pad[k * h + j] = pad as u8;
        }
        for (buf, &c) in batch.obs.iter_mut().zip(self.obs_cols) {
            let d = frames.dim(c);
            frames.gather(
                c,
                &self.obs_rows,
                &mut buf[k * n_obs * d..(k + 1) * n_obs * d],
            );
        }
        let a = frames.dim(self.action_col);
        frames.gather(
            self.action_col,
            &self.act_rows,
            &mut batch.actions[k * h * a..(k + 1) * h * a],
        );
        batch
            .anchors
            .push((e.episode_index, start + self.spec.current_position() as i64));
    }
}

/// The order windows are visited in.
#[derive(Clone, Copy, Debug)]
pub struct Order {
    /// Windows per batch.
    pub batch_size: usize,
    /// Shuffle seed (`None`: DP's order, unshuffled).
    pub seed: Option<u64>,
    /// This process's rank.
    pub rank: usize,
    /// Number of processes sharing the windows.
    pub world_size: usize,
    /// Drop the last incomplete batch.
    pub drop_last: bool,
}

impl Default for Order {
    fn default() -> Self {
        Order {
            batch_size: 64,
            seed: Some(0),
            rank: 0,
            world_size: 1,
            drop_last: true,
        }
    }
}

impl Order {
    /// Window ids of `epoch` for this rank: shuffled by (seed, epoch), then every
    /// `world_size`-th from `rank` (ranks see disjoint windows and the same number of batches),
    /// truncated to whole batches when `drop_last`.
    pub fn epoch(&self, n_windows: usize, epoch: u64) -> Vec<usize> {
        let mut ids: Vec<usize> = (0..n_windows).collect();
        if let Some(seed) = self.seed {
            shuffle(
                &mut ids,
                &mut Rng(seed.wrapping_mul(0x2545_F491_4F6C_DD1D)
                    ^ epoch.wrapping_add(1).wrapping_mul(0x9E37_79B9)),
            );
        }
        let world = self.world_size.max(1);
        let usable = n_windows / world * world;
        let mut mine: Vec<usize> = ids[..usable]
            .iter()
            .skip(self.rank.min(world - 1))
            .step_by(world)
            .copied()
            .collect();
        if self.drop_last {
            mine.truncate(mine.len() / self.batch_size.max(1) * self.batch_size.max(1));
        }
        mine
    }

    /// An endless sequence of batches of window ids, epoch after epoch.
    pub fn endless(self, n_windows: usize) -> impl Iterator<Item = (u64, Vec<usize>)> {
        let bs = self.batch_size.max(1);
        (0u64..).flat_map(move |epoch| {
            let ids = self.epoch(n_windows, epoch);
            let chunks: Vec<Vec<usize>> = ids.chunks(bs).map(|c| c.to_vec()).collect();
            chunks.into_iter().map(move |c| (epoch, c))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Ramp;
    impl Frames for Ramp {
        fn columns(&self) -> usize {
            2
        }
        fn dim(&self, c: usize) -> usize {
            c + 1
        }
        fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]) {
            for (k, &r) in rows.iter().enumerate() {
                for j in 0..=c {
                    out[k * (c + 1) + j] = r as f32 * 10.0 + j as f32;
                }
            }
        }
    }

    fn sampler(spec: WindowSpec, lens: &[usize]) -> Result<Sampler> {
        let mut from = 0;
        let eps = lens
            .iter()
            .enumerate()
            .map(|(i, &len)| {
                let e = EpisodeRef {
                    episode_index: i as u64,
                    from_row: from,
                    len,
                };
                from += len as u64;
                e
            })
            .collect();
        Sampler::new(spec, eps, Arc::new(Ramp), vec![0], 1)
    }

    #[test]
    fn batch_rows_masks_and_anchor() {
        let spec = WindowSpec {
            n_obs: 2,
            horizon: 4,
            subsample: 1,
            pad_before: 1,
            pad_after: 2,
        };
        let s = sampler(spec, &[5, 3]).unwrap();
        // episode 0: starts -1..=3, episode 1: -1..=1
        assert_eq!(s.len(), 5 + 3);
        let mut b = Batch::default();
        s.fill_batch(&[0, 7], &mut b);
        assert_eq!(b.obs_is_pad, [1, 0, 0, 0]);
        assert_eq!(b.action_is_pad, [1, 0, 0, 0, 0, 0, 1, 1]);
        assert_eq!(b.anchors, [(0, 0), (1, 2)]);
        // window 0 obs rows: 0 (replicated), 0; window 7 (ep 1 from row 5, start 1): rows 6, 7
        assert_eq!(b.obs[0], [0.0, 0.0, 60.0, 70.0]);
        assert_eq!(
            &b.actions[8 * 2 - 8..],
            &[60.0, 61.0, 70.0, 71.0, 70.0, 71.0, 70.0, 71.0]
        );
    }

    #[test]
    fn no_window_fits_names_the_longest_episode() {
        let spec = WindowSpec {
            n_obs: 4,
            horizon: 10,
            subsample: 1,
            pad_before: 0,
            pad_after: 0,
        };
        match sampler(spec, &[3, 7]) {
            Err(Error::NoWindows {
                needed: 10,
                longest: 7,
            }) => {}
            other => panic!("{:?}", other.err()),
        }
        let s = sampler(spec, &[3, 12]).unwrap();
        assert_eq!(s.skipped_episodes(), 1);
        assert_eq!(s.len(), 3);
    }

    #[test]
    fn prefetch_gives_the_single_threaded_stream_in_order() {
        let spec = WindowSpec {
            n_obs: 2,
            horizon: 4,
            subsample: 1,
            pad_before: 1,
            pad_after: 2,
        };
        let s = Arc::new(sampler(spec, &[9, 4, 13, 6]).unwrap());
        let order = Order {
            batch_size: 5,
            seed: Some(3),
            rank: 0,
            world_size: 1,
            drop_last: false,
        };
        let want: Vec<(u64, Vec<usize>)> = order.endless(s.len()).take(20).collect();
        let got: Vec<(u64, Batch)> = Prefetch::start(s.clone(), order, Some(2), 3, 2).collect();
        assert_eq!(got.len(), want.iter().filter(|(e, _)| *e < 2).count());
        for ((e, b), (we, ids)) in got.iter().zip(&want) {
            let mut expect = Batch::default();
            s.fill_batch(ids, &mut expect);
            assert_eq!(e, we);
            assert_eq!(
                (&b.actions, &b.obs, &b.anchors),
                (&expect.actions, &expect.obs, &expect.anchors)
            );
        }
        // an endless prefetch stops cleanly when dropped
        let mut endless = Prefetch::start(s, order, None, 2, 2);
        assert!(endless.next().is_some());
        drop(endless);
    }

    #[test]
    fn order_is_deterministic_disjoint_and_whole_batches() {
        let o = |rank| Order {
            batch_size: 4,
            seed: Some(7),
            rank,
            world_size: 3,
            drop_last: true,
        };
        let a = o(0).epoch(50, 0);
        assert_eq!(a, o(0).epoch(50, 0));
        assert_ne!(a, o(0).epoch(50, 1));
        let (b, c) = (o(1).epoch(50, 0), o(2).epoch(50, 0));
        assert_eq!((a.len(), b.len(), c.len()), (16, 16, 16));
        let mut all: Vec<usize> = a.iter().chain(&b).chain(&c).copied().collect();
        all.sort_unstable();
        all.dedup();
        assert_eq!(all.len(), 48, "ranks see disjoint windows");
        let mut it = o(0).endless(50);
        for _ in 0..4 {
            assert_eq!(it.next().unwrap().0, 0);
        }
        assert_eq!(it.next().unwrap().0, 1, "epoch 1 follows epoch 0");
    }
}
