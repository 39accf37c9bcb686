//! Streaming: windows from data larger than RAM, through a bounded shuffle buffer of episodes.
//!
//! An epoch visits the selected episodes in a seeded random order, reading each whole episode
//! (only the sampled columns of its one row group) into a buffer that never holds more than
//! `buffer_bytes` of decoded `f32` data — or one episode, if a single episode is larger. Windows
//! are drawn at random from the buffered episodes; an episode leaves the buffer once all its
//! windows are drawn, and the next one is read. Every window of the selection is produced exactly
//! once per epoch, with the same contents as the in-memory [`crate::Sampler`]; only the order
//! differs (it is as random as the buffer is large, the usual shuffle-buffer trade-off).

use ptpdata_schemas::Store;

use crate::backend::{lowdim_feature, Columns};
use crate::{
    select_episodes, shuffle, Batch, EpisodeRef, Error, Result, Rng, Selection, Slot, WindowSpec,
};

/// What an epoch of streaming did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Windows produced.
    pub windows: u64,
    /// Episodes read.
    pub episodes_read: u64,
    /// Largest amount of decoded data the buffer held, in bytes.
    pub max_buffered_bytes: usize,
}

/// One episode's columns as read.
type Read = Result<Vec<Vec<f32>>>;

/// One episode held in the buffer: its columns as `f32`, local rows.
struct Held {
    episode: EpisodeRef,
    cols: Columns,
    starts: Vec<i64>,
    bytes: usize,
}

/// Where a streaming sampler reads whole episodes from: the store's Parquet parts
/// ([`StreamingSampler::new`]) or anything else that can produce an episode's columns as `f32`
/// — the embedding cache's shards, for one.
pub trait EpisodeColumns: Send + Sync {
    /// Widths of the columns: the observation columns, then the action column last.
    fn dims(&self) -> &[usize];

    /// Reads episode `e` (its store episode index and length): one `[e.len, dims[c]]` row-major
    /// vector per column.
    fn read(&self, e: &EpisodeRef) -> Result<Vec<Vec<f32>>>;
}

/// Low-dim features of a store, read one row group at a time.
struct StoreColumns<'s> {
    store: &'s Store,
    features: Vec<usize>,
    dims: Vec<usize>,
}

impl EpisodeColumns for StoreColumns<'_> {
    fn dims(&self) -> &[usize] {
        &self.dims
    }

    fn read(&self, e: &EpisodeRef) -> Result<Vec<Vec<f32>>> {
        let values = self
            .store
            .read_episode_values(e.episode_index as usize, &self.features)?;
        Ok(values
            .iter()
            .map(|v| {
                let mut out = Vec::with_capacity(v.len());
                v.extend_f32(&mut out);
                out
            })
            .collect())
    }
}

/// Windows streamed from a store's Parquet parts (or another [`EpisodeColumns`]).
pub struct StreamingSampler<'s> {
    columns: Box<dyn EpisodeColumns + 's>,
    spec: WindowSpec,
    dims: Vec<usize>,
    episodes: Vec<EpisodeRef>,
    buffer_bytes: usize,
    seed: u64,
    readers: usize,
}

impl<'s> StreamingSampler<'s> {
    /// A streaming sampler over `store`: observations `obs_keys`, actions `action_key`, at most
    /// `buffer_bytes` of decoded data buffered.
    pub fn new(
        store: &'s Store,
        spec: WindowSpec,
        obs_keys: &[String],
        action_key: &str,
        selection: &Selection,
        buffer_bytes: usize,
        seed: u64,
    ) -> Result<Self> {
        let mut features = Vec::new();
        let mut dims = Vec::new();
        for n in obs_keys
            .iter()
            .map(String::as_str)
            .chain(std::iter::once(action_key))
        {
            let (i, f) = lowdim_feature(store, n)?;
            features.push(i);
            dims.push(f.elements().max(1));
        }
        let episodes = select_episodes(store, selection)?;
        let columns = StoreColumns {
            store,
            features,
            dims,
        };
        let s = Self::with_columns(Box::new(columns), spec, episodes, buffer_bytes, seed)?;
        // A store on object storage answers each ranged read after a round trip: read the
        // episodes that enter the buffer together, several at a time, to overlap those waits.
        Ok(s.with_readers(if store.is_remote() { 8 } else { 1 }))
    }

    /// Reads up to `n` episodes at a time when several enter the buffer together (each on a
    /// thread of its own). The windows and their order are the same for every `n`; only the
    /// reading overlaps. Default: 1 for a local store, 8 for one on object storage.
    pub fn with_readers(mut self, n: usize) -> Self {
        self.readers = n.max(1);
        self
    }

    /// A streaming sampler over `episodes`, reading them through `columns` (observation columns
    /// first, the action column last).
    pub fn with_columns(
        columns: Box<dyn EpisodeColumns + 's>,
        spec: WindowSpec,
        episodes: Vec<EpisodeRef>,
        buffer_bytes: usize,
        seed: u64,
    ) -> Result<Self> {
        spec.validate()?;
        if episodes.iter().all(|e| spec.starts(e.len).is_empty()) {
            return Err(Error::NoWindows {
                needed: (spec.sequence_length() - spec.pad_after_clamped())
                    .saturating_sub(spec.pad_before_clamped())
                    .max(1),
                longest: episodes.iter().map(|e| e.len as u64).max().unwrap_or(0),
            });
        }
        if columns.dims().len() < 2 {
            return Err(Error::Spec(
                "a streaming sampler needs at least one observation column and the action column"
                    .into(),
            ));
        }
        Ok(StreamingSampler {
            dims: columns.dims().to_vec(),
            columns,
            spec,
            episodes,
            buffer_bytes,
            seed,
            readers: 1,
        })
    }

    fn bytes_of(&self, e: &EpisodeRef) -> usize {
        e.len * self.dims.iter().sum::<usize>() * 4
    }

    /// Reads the columns of `eps`, up to `self.readers` at a time, in order.
    fn fetch(&self, eps: &[EpisodeRef]) -> Vec<Read> {
        if self.readers <= 1 || eps.len() <= 1 {
            return eps.iter().map(|e| self.columns.read(e)).collect();
        }
        let next = std::sync::atomic::AtomicUsize::new(0);
        let out: Vec<std::sync::Mutex<Option<Read>>> =
            eps.iter().map(|_| std::sync::Mutex::new(None)).collect();
        std::thread::scope(|sc| {
            for _ in 0..self.readers.min(eps.len()) {
                sc.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some(e) = eps.get(i) else { return };
                    let r = self.columns.read(e);
                    *out[i].lock().unwrap_or_else(|p| p.into_inner()) = Some(r);
                });
            }
        });
        out.into_iter()
            .map(|m| {
                m.into_inner()
                    .unwrap_or_else(|p| p.into_inner())
                    .unwrap_or_else(|| Err(Error::Spec("an episode read did not finish".into())))
            })
            .collect()
    }

    fn hold(&self, e: EpisodeRef, data: Vec<Vec<f32>>, rng: &mut Rng) -> Result<Held> {
        if data.len() != self.dims.len()
            || data
                .iter()
                .zip(&self.dims)
                .any(|(v, d)| v.len() != e.len * d)
        {
            return Err(Error::Spec(format!(
                "episode {}: the backend returned columns of {:?} values for {} frames of widths {:?}",
                e.episode_index,
                data.iter().map(Vec::len).collect::<Vec<_>>(),
                e.len,
                self.dims
            )));
        }
        let mut starts: Vec<i64> = self.spec.starts(e.len).collect();
        shuffle(&mut starts, rng);
        Ok(Held {
            episode: EpisodeRef { from_row: 0, ..e },
            cols: Columns {
                dims: self.dims.clone(),
                data,
            },
            starts,
            bytes: self.bytes_of(&e),
        })
    }

    /// Streams one epoch in batches of `batch_size` (the last may be smaller), calling `f` on
    /// each; the batch's anchors carry the store's episode indices.
    pub fn epoch(
        &self,
        epoch: u64,
        batch_size: usize,
        mut f: impl FnMut(&Batch),
    ) -> Result<StreamStats> {
        let mut rng = Rng(self.seed.wrapping_mul(0x2545_F491_4F6C_DD1D)
            ^ epoch.wrapping_add(1).wrapping_mul(0x9E37_79B9));
        let mut order = self.episodes.clone();
        shuffle(&mut order, &mut rng);
        let n_obs_cols = self.dims.len() - 1;
        let obs_cols: Vec<usize> = (0..n_obs_cols).collect();
        let (obs_pos, act_pos) = (self.spec.obs_positions(), self.spec.action_positions());
        let mut slot = Slot::new(&self.spec, &obs_pos, &act_pos, &obs_cols, n_obs_cols);
        let bs = batch_size.max(1);
        let mut batch = Batch::default();
        batch.shape_for(
            &self.spec,
            bs,
            &self.dims[..n_obs_cols],
            self.dims[n_obs_cols],
        );
        let mut stats = StreamStats::default();
        let (mut held, mut buffered, mut next, mut k) =
            (Vec::<Held>::new(), 0usize, 0usize, 0usize);
        loop {
            // The episodes that enter the buffer now (the same rule as reading them one by
            // one), read together, then held in order (the window shuffles use the RNG in order).
            let mut enter = Vec::new();
            let mut pending = 0usize;
            while next < order.len()
                && ((held.is_empty() && enter.is_empty())
                    || buffered + pending + self.bytes_of(&order[next]) <= self.buffer_bytes)
            {
                let e = order[next];
                next += 1;
                if self.spec.starts(e.len).is_empty() {
                    continue;
                }
                pending += self.bytes_of(&e);
                enter.push(e);
            }
            for (e, data) in enter.iter().zip(self.fetch(&enter)) {
                let h = self.hold(*e, data?, &mut rng)?;
                buffered += h.bytes;
                stats.episodes_read += 1;
                held.push(h);
            }
            stats.max_buffered_bytes = stats.max_buffered_bytes.max(buffered);
            if held.is_empty() {
                break;
            }
            let r = rng.below(held.len());
            let start = held[r]
                .starts
                .pop()
                .expect("held episodes have windows left");
            slot.fill(&mut batch, k, &held[r].cols, held[r].episode, start);
            k += 1;
            stats.windows += 1;
            if held[r].starts.is_empty() {
                buffered -= held.swap_remove(r).bytes;
            }
            if k == bs {
                f(&batch);
                batch.shape_for(
                    &self.spec,
                    bs,
                    &self.dims[..n_obs_cols],
                    self.dims[n_obs_cols],
                );
                k = 0;
            }
        }
        if k > 0 {
            truncate(&mut batch, &self.spec, k, &self.dims);
            f(&batch);
        }
        Ok(stats)
    }
}

/// Shrinks a batch to its first `k` windows.
fn truncate(batch: &mut Batch, spec: &WindowSpec, k: usize, dims: &[usize]) {
    let n = dims.len() - 1;
    batch.size = k;
    for (buf, d) in batch.obs.iter_mut().zip(&dims[..n]) {
        buf.truncate(k * spec.n_obs * d);
    }
    batch.actions.truncate(k * spec.horizon * dims[n]);
    batch.obs_is_pad.truncate(k * spec.n_obs);
    batch.action_is_pad.truncate(k * spec.horizon);
}
