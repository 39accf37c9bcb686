//! `Windows`: the training windows of a store exactly as the CLI's sampler makes them (same
//! `WindowSpec`, same episode selection, same order before shuffling), read into numpy arrays
//! whose buffers Rust filled — `torch.from_numpy` wraps them without a copy.
//!
//! Observation features are `f32` as the sampler gives them; image features stay `uint8`
//! (`[B, n_obs, H, W, C]`, the store's layout) until the model converts them. A [`BatchIter`]
//! fills whole batches on worker threads while Python waits with the GIL released.

use std::sync::Arc;

use numpy::{PyArray1, PyArrayMethods};
use ptpdata_sampler::{frame_at, Batch, Order, Sampler, Selection, WindowSpec};
use ptpdata_schemas::{DType, FeatureKind};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::{err, err_ctx, value_err};
use crate::pool::{lend, Pool};
use crate::prefetch::Prefetcher;
use crate::store::Store;

/// One image feature held as `uint8`, addressed by global row.
struct ImageColumn {
    name: String,
    shape: Vec<usize>,
    frame_bytes: usize,
    data: Vec<u8>,
}

/// The windows of a store.
#[pyclass(module = "ptpdata._native", frozen)]
pub struct Windows {
    sampler: Arc<Sampler>,
    obs_keys: Vec<String>,
    action_key: String,
    images: Arc<Vec<ImageColumn>>,
    spec: WindowSpec,
    /// Dict keys of the observation columns (feature names, or `embedding` for a cache).
    obs_names: Vec<String>,
    /// Buffers of batches Python has freed, for the next ones.
    pool: Arc<Pool>,
}

/// One filled batch: the sampler's buffers plus the image bytes.
struct Filled {
    batch: Batch,
    images: Vec<Vec<u8>>,
    index: usize,
}

#[pymethods]
impl Windows {
    #[new]
    #[pyo3(signature = (store, n_obs=16, horizon=32, subsample=1, pad_before=None, pad_after=None,
                        obs=None, cache=None, action=None, images=None, split=None,
                        val_ratio=None, split_seed=42, val=false))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        store: &Store,
        n_obs: usize,
        horizon: usize,
        subsample: usize,
        pad_before: Option<usize>,
        pad_after: Option<usize>,
        obs: Option<Vec<String>>,
        cache: Option<String>,
        action: Option<String>,
        images: Option<Vec<String>>,
        split: Option<String>,
        val_ratio: Option<f64>,
        split_seed: u64,
        val: bool,
    ) -> PyResult<Self> {
        let st = &store.inner;
        let feats = &st.manifest().features;
        if obs.is_some() && cache.is_some() {
            return Err(value_err(
                "give observation features (obs=…) or a cache entry (cache=…), not both",
            ));
        }
        if split.is_some() && val_ratio.is_some() {
            return Err(value_err(
                "give a split (split=…) or a held-out ratio (val_ratio=…), not both",
            ));
        }
        if val && val_ratio.is_none() {
            return Err(value_err("val=True needs val_ratio"));
        }
        let images = images.unwrap_or_default();
        // The CLI's defaults (`ptpdata sample`): every low-dim state feature, the first action.
        let obs_keys: Vec<String> = match (&obs, &cache) {
            (Some(k), _) => k.clone(),
            (None, Some(key)) => vec![format!("cache:{key}")],
            (None, None) if !images.is_empty() => Vec::new(),
            (None, None) => feats
                .iter()
                .filter(|f| f.kind == FeatureKind::State && !f.is_image())
                .map(|f| f.name.clone())
                .collect(),
        };
        if obs_keys.is_empty() && images.is_empty() {
            return Err(err(format!(
                "store {} has no low-dim state features; name some with obs=[…]",
                st.root().display()
            )));
        }
        let action_key = match &action {
            Some(a) => a.clone(),
            None => feats
                .iter()
                .find(|f| f.kind == FeatureKind::Action)
                .map(|f| f.name.clone())
                .ok_or_else(|| {
                    err(format!(
                        "store {} has no action feature; name one with action=…",
                        st.root().display()
                    ))
                })?,
        };
        let train = WindowSpec::training(n_obs, horizon, subsample);
        let spec = WindowSpec {
            pad_before: pad_before.unwrap_or(train.pad_before),
            pad_after: pad_after.unwrap_or(train.pad_after),
            ..train
        };
        let selection = match (&split, val_ratio) {
            (Some(s), _) => Selection::Split(s.clone()),
            (None, Some(r)) if val => Selection::Val {
                val_ratio: r,
                seed: split_seed,
            },
            (None, Some(r)) => Selection::Train {
                val_ratio: r,
                seed: split_seed,
            },
            (None, None) => Selection::All,
        };
        for name in &images {
            match st.feature(name) {
                Some((_, f)) if f.is_image() && f.dtype == DType::Uint8 => {}
                Some((_, f)) => {
                    return Err(value_err(format!(
                        "feature {name:?} of store {} is {} {:?}, not a uint8 image",
                        st.root().display(),
                        f.dtype,
                        f.shape
                    )))
                }
                None => {
                    return Err(value_err(format!(
                        "no image feature {name:?} in store {}; images: {}",
                        st.root().display(),
                        feats
                            .iter()
                            .filter(|f| f.is_image())
                            .map(|f| f.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )))
                }
            }
        }
        let (sampler, image_cols) = py.detach(|| -> PyResult<_> {
            // With images only, the sampler still needs an observation column to gather; the
            // action itself serves (its values are not returned as observations).
            let sampler_obs: Vec<String> = if obs_keys.is_empty() {
                vec![action_key.clone()]
            } else {
                obs_keys.clone()
            };
            let sampler = match &cache {
                Some(key) => ptpdata_cache_store::CacheEntry::open(st, key)
                    .and_then(|entry| {
                        ptpdata_cache_store::cached_sampler(
                            st,
                            &entry,
                            spec,
                            &action_key,
                            &selection,
                            ptpdata_cache_store::Access::Mmap,
                        )
                    })
                    .map_err(err)?,
                None => Sampler::from_store(st, spec, &sampler_obs, &action_key, &selection)
                    .map_err(|e| err_ctx(format!("cannot sample {}", st.root().display()), e))?,
            };
            let mut cols: Vec<ImageColumn> = Vec::new();
            let mut idx = Vec::new();
            for name in &images {
                let (i, f) = st.feature(name).expect("checked above");
                idx.push(i);
                cols.push(ImageColumn {
                    name: name.clone(),
                    shape: f.shape.clone(),
                    frame_bytes: f.elements(),
                    data: Vec::with_capacity(f.elements() * st.manifest().num_frames as usize),
                });
            }
            if !idx.is_empty() {
                st.for_each_column_values(&idx, |fi, v| {
                    if let ptpdata_schemas::Values::Uint8(px) = v {
                        if let Some(k) = idx.iter().position(|&i| i == fi) {
                            cols[k].data.extend_from_slice(px);
                        }
                    }
                })
                .map_err(err)?;
            }
            Ok((sampler, cols))
        })?;
        let obs_names = if cache.is_some() {
            vec!["embedding".to_string()]
        } else {
            obs_keys.clone()
        };
        for n in obs_names.iter().chain(images.iter()) {
            if RESERVED.contains(&n.as_str()) {
                return Err(value_err(format!(
                    "feature name {n:?} collides with a key of the batch dict ({})",
                    RESERVED.join(", ")
                )));
            }
        }
        Ok(Windows {
            sampler: Arc::new(sampler),
            obs_keys,
            action_key,
            images: Arc::new(image_cols),
            spec,
            obs_names,
            pool: Arc::new(Pool::default()),
        })
    }

    fn __len__(&self) -> usize {
        self.sampler.len()
    }

    /// The observation features (`cache:KEY` for a cache), the action feature, the image
    /// features, and the dict keys observations come under.
    fn keys(&self) -> (Vec<String>, String, Vec<String>, Vec<String>) {
        (
            self.obs_keys.clone(),
            self.action_key.clone(),
            self.images.iter().map(|c| c.name.clone()).collect(),
            self.obs_names.clone(),
        )
    }

    /// The window spec and the selection's sizes, as JSON text.
    fn describe_json(&self) -> PyResult<String> {
        let (obs_dims, action_dim) = self.sampler.dims();
        serde_json::to_string(&serde_json::json!({
            "spec": self.spec,
            "sequence_length": self.spec.sequence_length(),
            "obs_keys": self.obs_keys,
            "action_key": self.action_key,
            "images": self.images.iter().map(|c| &c.name).collect::<Vec<_>>(),
            "obs_dims": if self.images.is_empty() || !self.obs_keys.is_empty() { obs_dims } else { vec![] },
            "action_dim": action_dim,
            "episodes": self.sampler.episodes().len(),
            "skipped_episodes": self.sampler.skipped_episodes(),
            "windows": self.sampler.len(),
        }))
        .map_err(err)
    }

    /// Everything about window `i` (as `ptpdata sample --json` shows it), as JSON text.
    fn window_info_json(&self, i: usize) -> PyResult<String> {
        self.check(i)?;
        serde_json::to_string(&self.sampler.window_info(i)).map_err(err)
    }

    /// Windows `ids` as one batch: a dict of numpy arrays.
    fn get<'py>(&self, py: Python<'py>, ids: Vec<usize>) -> PyResult<Bound<'py, PyDict>> {
        for &i in &ids {
            self.check(i)?;
        }
        let sampler = self.sampler.clone();
        let images = self.images.clone();
        let spec = self.spec;
        let pool = self.pool.clone();
        let f = py.detach(move || fill(&sampler, &images, &spec, &pool, &ids, 0));
        self.to_dict(py, f, None)
    }

    /// The window ids of `epoch` for shard `rank` of `world` (torch's DistributedSampler
    /// semantics: one seeded permutation per epoch — the trainer's — then, when `world` does not
    /// divide the windows, the first ones repeated so that every shard has the same number;
    /// shard `r` takes every `world`-th from `r`). `seed=None` keeps DP's unshuffled order.
    #[pyo3(signature = (epoch, seed, rank=0, world=1))]
    fn epoch_ids(&self, epoch: u64, seed: Option<u64>, rank: usize, world: usize) -> Vec<usize> {
        epoch_ids(self.sampler.len(), epoch, seed, rank, world)
    }

    /// Batches of `epoch` for shard `rank`/`world`, from batch `start` on, of which this iterator
    /// yields every `stride`-th from `start + offset` (a DataLoader worker's share), filled by
    /// `threads` threads, at most `depth` batches ahead each.
    #[pyo3(signature = (epoch, batch_size, seed, rank=0, world=1, drop_last=false, start=0,
                        stride=1, offset=0, threads=2, depth=4))]
    #[allow(clippy::too_many_arguments)]
    fn batches(
        slf: Bound<'_, Self>,
        epoch: u64,
        batch_size: usize,
        seed: Option<u64>,
        rank: usize,
        world: usize,
        drop_last: bool,
        start: usize,
        stride: usize,
        offset: usize,
        threads: usize,
        depth: usize,
    ) -> PyResult<BatchIter> {
        if batch_size == 0 {
            return Err(value_err("batch_size must be at least 1"));
        }
        if world == 0 || rank >= world {
            return Err(value_err(format!(
                "rank {rank} is not in a world of {world}"
            )));
        }
        if stride == 0 || offset >= stride {
            return Err(value_err(format!(
                "worker {offset} is not one of {stride} workers"
            )));
        }
        let me = slf.get();
        let ids = epoch_ids(me.sampler.len(), epoch, seed, rank, world);
        let mut chunks: Vec<Vec<usize>> = ids.chunks(batch_size).map(|c| c.to_vec()).collect();
        if drop_last && chunks.last().is_some_and(|c| c.len() < batch_size) {
            chunks.pop();
        }
        let total = chunks.len();
        let mine: Vec<(usize, Vec<usize>)> = chunks
            .into_iter()
            .enumerate()
            .skip(start)
            .filter(|(j, _)| (j - start) % stride == offset)
            .collect();
        let mine = Arc::new(mine);
        let jobs = mine.len();
        let (sampler, images, spec) = (me.sampler.clone(), me.images.clone(), me.spec);
        let pool = me.pool.clone();
        let job_list = mine.clone();
        let prefetch = Prefetcher::start(
            jobs,
            threads,
            depth,
            Arc::new(move |k: usize| {
                let (j, ids) = &job_list[k];
                fill(&sampler, &images, &spec, &pool, ids, *j)
            }),
        );
        Ok(BatchIter {
            windows: slf.unbind(),
            prefetch: std::sync::Mutex::new(prefetch),
            epoch,
            batches_in_epoch: total,
        })
    }
}

/// Keys of the batch dict besides the observation and image features.
const RESERVED: [&str; 7] = [
    "action",
    "obs_is_pad",
    "action_is_pad",
    "episode_index",
    "t",
    "epoch",
    "batch_index",
];

impl Windows {
    fn check(&self, i: usize) -> PyResult<()> {
        if i >= self.sampler.len() {
            return Err(pyo3::exceptions::PyIndexError::new_err(format!(
                "window {i} out of range: there are {}",
                self.sampler.len()
            )));
        }
        Ok(())
    }

    fn to_dict<'py>(
        &self,
        py: Python<'py>,
        f: Filled,
        epoch: Option<u64>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let Filled {
            batch,
            images,
            index,
        } = f;
        let b = batch.size;
        let (n_obs, h) = (self.spec.n_obs, self.spec.horizon);
        let d = PyDict::new(py);
        let (obs_dims, a_dim) = self.sampler.dims();
        let pool = &self.pool;
        if !self.obs_keys.is_empty() {
            for ((name, buf), dim) in self.obs_names.iter().zip(batch.obs).zip(obs_dims) {
                d.set_item(name, lend(py, pool, buf, &[b, n_obs, dim])?)?;
            }
        }
        for (col, px) in self.images.iter().zip(images) {
            let mut shape = vec![b, n_obs];
            shape.extend_from_slice(&col.shape);
            d.set_item(&col.name, lend(py, pool, px, &shape)?)?;
        }
        d.set_item("action", lend(py, pool, batch.actions, &[b, h, a_dim])?)?;
        let as_bool = |v: Vec<u8>| -> Vec<bool> { v.into_iter().map(|x| x != 0).collect() };
        d.set_item(
            "obs_is_pad",
            PyArray1::from_vec(py, as_bool(batch.obs_is_pad)).reshape(vec![b, n_obs])?,
        )?;
        d.set_item(
            "action_is_pad",
            PyArray1::from_vec(py, as_bool(batch.action_is_pad)).reshape(vec![b, h])?,
        )?;
        let (ep, t): (Vec<i64>, Vec<i64>) =
            batch.anchors.iter().map(|&(e, t)| (e as i64, t)).unzip();
        d.set_item("episode_index", PyArray1::from_vec(py, ep))?;
        d.set_item("t", PyArray1::from_vec(py, t))?;
        if let Some(e) = epoch {
            d.set_item("epoch", e)?;
            d.set_item("batch_index", index)?;
        }
        Ok(d)
    }
}

fn epoch_ids(n: usize, epoch: u64, seed: Option<u64>, rank: usize, world: usize) -> Vec<usize> {
    let order = Order {
        batch_size: 1,
        seed,
        rank: 0,
        world_size: 1,
        drop_last: false,
    };
    let perm = order.epoch(n, epoch);
    let world = world.max(1);
    if world == 1 {
        return perm;
    }
    let per = n.div_ceil(world);
    let total = per * world;
    let padded: Vec<usize> = perm
        .iter()
        .chain(perm.iter().cycle().take(total - n))
        .copied()
        .collect();
    padded.into_iter().skip(rank).step_by(world).collect()
}

fn fill(
    sampler: &Sampler,
    images: &[ImageColumn],
    spec: &WindowSpec,
    pool: &Pool,
    ids: &[usize],
    index: usize,
) -> Filled {
    let (obs_dims, a_dim) = sampler.dims();
    let b = ids.len();
    let mut batch = Batch::default();
    // buffers of exactly the sizes fill_batch gives them, so that it neither zeroes nor grows
    batch.obs = obs_dims
        .iter()
        .map(|d| pool.take(b * spec.n_obs * d))
        .collect();
    batch.actions = pool.take(b * spec.horizon * a_dim);
    sampler.fill_batch(ids, &mut batch);
    let mut out: Vec<Vec<u8>> = Vec::with_capacity(images.len());
    if !images.is_empty() {
        let positions = spec.obs_positions();
        let windows = sampler.windows();
        let episodes = sampler.episodes();
        for col in images {
            let fb = col.frame_bytes;
            let mut buf: Vec<u8> = pool.take(ids.len() * positions.len() * fb);
            let mut k = 0;
            for &i in ids {
                let w = windows[i];
                let e = episodes[w.episode as usize];
                for &p in &positions {
                    let (f, _) = frame_at(w.start, p, e.len);
                    let row = (e.from_row + f as u64) as usize;
                    buf[k * fb..(k + 1) * fb].copy_from_slice(&col.data[row * fb..(row + 1) * fb]);
                    k += 1;
                }
            }
            out.push(buf);
        }
    }
    Filled {
        batch,
        images: out,
        index,
    }
}

/// Batches of one epoch, in order, filled ahead on threads.
#[pyclass(module = "ptpdata._native")]
pub struct BatchIter {
    windows: Py<Windows>,
    prefetch: std::sync::Mutex<Prefetcher<Filled>>,
    epoch: u64,
    batches_in_epoch: usize,
}

#[pymethods]
impl BatchIter {
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let item = py.detach(|| {
            self.prefetch
                .lock()
                .map(|mut p| p.next_item())
                .map_err(|_| "the batch iterator's lock is poisoned")
        });
        match item.map_err(err)? {
            None => Ok(None),
            Some(f) => self
                .windows
                .get()
                .to_dict(py, f, Some(self.epoch))
                .map(Some),
        }
    }

    /// Batches this iterator has yet to yield.
    fn __len__(&self) -> usize {
        self.prefetch.lock().map(|p| p.remaining()).unwrap_or(0)
    }

    /// Batches in the whole epoch of this shard (all workers together).
    #[getter]
    fn batches_in_epoch(&self) -> usize {
        self.batches_in_epoch
    }
}
