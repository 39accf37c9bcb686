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

/// One observation array of the batch dict: the sampler's columns `parts` (indices into its
/// observation features), concatenated per frame when there are several (LeRobot's
/// `observation.state`).
struct Group {
    key: String,
    parts: Vec<usize>,
}

/// The windows of a store.
#[pyclass(module = "ptpdata._native", frozen)]
pub struct Windows {
    sampler: Arc<Sampler>,
    obs_keys: Vec<String>,
    action_key: String,
    images: Arc<Vec<ImageColumn>>,
    spec: WindowSpec,
    /// The observation arrays of the batch dict, in order.
    groups: Arc<Vec<Group>>,
    /// Dict keys of the image arrays (feature names, or LeRobot's `observation.images.<camera>`).
    image_names: Vec<String>,
    /// Element names of each observation array made of several features.
    element_names: Vec<Option<Vec<String>>>,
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
                        val_ratio=None, split_seed=42, val=false, names=None, rename=None,
                        episodes=None))]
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
        names: Option<String>,
        rename: Option<std::collections::BTreeMap<String, String>>,
        episodes: Option<Vec<u64>>,
    ) -> PyResult<Self> {
        let st = &store.inner;
        let feats = &st.manifest().features;
        let lerobot = match names.as_deref() {
            None | Some("store") => false,
            Some("lerobot") => true,
            Some(other) => {
                return Err(value_err(format!(
                    "names={other:?}: expected \"store\" (the store's own feature names) or \
                     \"lerobot\" (observation.state, observation.images.<camera>, action)"
                )))
            }
        };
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
        // The CLI's defaults (`ptpdata sample`): every low-dim state feature but a simulator's
        // full state (robomimic's `states`, privileged), the first action. LeRobot's names
        // concatenate the numeric ones into `observation.state`.
        let obs_keys: Vec<String> = match (&obs, &cache) {
            (Some(k), _) => k.clone(),
            (None, Some(key)) => vec![format!("cache:{key}")],
            (None, None) if !images.is_empty() && !lerobot => Vec::new(),
            (None, None) => feats
                .iter()
                .filter(|f| {
                    if lerobot {
                        f.in_lerobot_state()
                    } else {
                        f.observed_by_default()
                    }
                })
                .map(|f| f.name.clone())
                .collect(),
        };
        if obs_keys.is_empty() && images.is_empty() {
            return Err(err(format!(
                "store {} has no low-dim observation features (a simulator's state such as \
                 `states` is observed only when named); name some with obs=[…]",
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
        let selection = match episodes {
            Some(e) => Selection::Episodes {
                episodes: e,
                within: Box::new(selection),
            },
            None => selection,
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
        // The batch dict's keys: one array per observation feature (or `embedding`), or under
        // LeRobot's names the features concatenated into `observation.state`; then `rename`.
        let mut groups: Vec<Group> = if cache.is_some() {
            vec![Group {
                key: "embedding".into(),
                parts: vec![0],
            }]
        } else if lerobot && !obs_keys.is_empty() {
            vec![Group {
                key: "observation.state".into(),
                parts: (0..obs_keys.len()).collect(),
            }]
        } else {
            obs_keys
                .iter()
                .enumerate()
                .map(|(i, k)| Group {
                    key: k.clone(),
                    parts: vec![i],
                })
                .collect()
        };
        let element_names: Vec<Option<Vec<String>>> = groups
            .iter()
            .map(|g| {
                (g.parts.len() > 1 || lerobot && cache.is_none()).then(|| {
                    g.parts
                        .iter()
                        .flat_map(|&i| {
                            st.feature(&obs_keys[i])
                                .map(|(_, f)| f.element_names())
                                .unwrap_or_default()
                        })
                        .collect()
                })
            })
            .collect();
        let mut image_names: Vec<String> = images
            .iter()
            .map(|n| {
                if lerobot {
                    format!(
                        "observation.images.{}",
                        ptpdata_schemas::feature::short_name(n)
                    )
                } else {
                    n.clone()
                }
            })
            .collect();
        if let Some(rename) = &rename {
            for (from, to) in rename {
                let mut hit = false;
                for g in groups.iter_mut() {
                    let own =
                        g.parts.len() == 1 && cache.is_none() && obs_keys[g.parts[0]] == *from;
                    if g.key == *from || own {
                        g.key = to.clone();
                        hit = true;
                    }
                }
                for (n, orig) in image_names.iter_mut().zip(&images) {
                    if n == from || orig == from {
                        *n = to.clone();
                        hit = true;
                    }
                }
                if !hit {
                    let keys: Vec<&str> = groups
                        .iter()
                        .map(|g| g.key.as_str())
                        .chain(image_names.iter().map(|s| s.as_str()))
                        .collect();
                    return Err(value_err(format!(
                        "rename: no observation or image {from:?} in this batch dict (its keys: {})",
                        keys.join(", ")
                    )));
                }
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for n in groups.iter().map(|g| &g.key).chain(image_names.iter()) {
            if RESERVED.contains(&n.as_str()) {
                return Err(value_err(format!(
                    "feature name {n:?} collides with a key of the batch dict ({}); pass \
                     rename={{{n:?}: …}}",
                    RESERVED.join(", ")
                )));
            }
            if !seen.insert(n.clone()) {
                return Err(value_err(format!(
                    "two arrays of the batch dict would both be called {n:?}"
                )));
            }
        }
        Ok(Windows {
            sampler: Arc::new(sampler),
            obs_keys,
            action_key,
            images: Arc::new(image_cols),
            spec,
            groups: Arc::new(groups),
            image_names,
            element_names,
            pool: Arc::new(Pool::default()),
        })
    }

    fn __len__(&self) -> usize {
        self.sampler.len()
    }

    /// The observation features (`cache:KEY` for a cache), the action feature, the dict keys
    /// of the image arrays, and the dict keys of the observation arrays.
    fn keys(&self) -> (Vec<String>, String, Vec<String>, Vec<String>) {
        (
            self.obs_keys.clone(),
            self.action_key.clone(),
            self.image_names.clone(),
            self.groups.iter().map(|g| g.key.clone()).collect(),
        )
    }

    /// The window spec and the selection's sizes, as JSON text.
    fn describe_json(&self) -> PyResult<String> {
        let (obs_dims, action_dim) = self.sampler.dims();
        let arrays: serde_json::Map<String, serde_json::Value> = self
            .groups
            .iter()
            .zip(&self.element_names)
            .map(|(g, names)| {
                let dim: usize = g.parts.iter().map(|&i| obs_dims[i]).sum();
                let features: Vec<&str> =
                    g.parts.iter().map(|&i| self.obs_keys[i].as_str()).collect();
                (
                    g.key.clone(),
                    serde_json::json!({"dim": dim, "features": features, "names": names}),
                )
            })
            .chain(
                self.image_names
                    .iter()
                    .zip(self.images.iter())
                    .map(|(k, c)| {
                        (
                            k.clone(),
                            serde_json::json!({"shape": c.shape, "features": [c.name]}),
                        )
                    }),
            )
            .collect();
        let state_names = self
            .groups
            .iter()
            .zip(&self.element_names)
            .find(|(g, _)| g.key == "observation.state")
            .and_then(|(_, n)| n.clone());
        serde_json::to_string(&serde_json::json!({
            "arrays": arrays,
            "state_names": state_names,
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
    fn window_info_json(&self, i: i64) -> PyResult<String> {
        let i = self.check(i)?;
        serde_json::to_string(&self.sampler.window_info(i)).map_err(err)
    }

    /// Windows `ids` as one batch: a dict of numpy arrays.
    fn get<'py>(&self, py: Python<'py>, ids: Vec<i64>) -> PyResult<Bound<'py, PyDict>> {
        let ids = ids
            .into_iter()
            .map(|i| self.check(i))
            .collect::<PyResult<Vec<usize>>>()?;
        let sampler = self.sampler.clone();
        let images = self.images.clone();
        let spec = self.spec;
        let pool = self.pool.clone();
        let groups = self.groups.clone();
        let f = py.detach(move || fill(&sampler, &images, &groups, &spec, &pool, &ids, 0));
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
        let (pool, groups) = (me.pool.clone(), me.groups.clone());
        let job_list = mine.clone();
        let prefetch = Prefetcher::start(
            jobs,
            threads,
            depth,
            Arc::new(move |k: usize| {
                let (j, ids) = &job_list[k];
                fill(&sampler, &images, &groups, &spec, &pool, ids, *j)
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
    /// Window id `i` as an index, or an `IndexError` (negative ids are refused rather than
    /// counted from the end: a batch of ids is a selection, not a Python slice).
    fn check(&self, i: i64) -> PyResult<usize> {
        let n = self.sampler.len();
        if i < 0 || i as u64 >= n as u64 {
            return Err(pyo3::exceptions::PyIndexError::new_err(format!(
                "window {i} out of range: there are {n} (ids 0..{n})"
            )));
        }
        Ok(i as usize)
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
            // `fill` left one buffer per group
            for (g, buf) in self.groups.iter().zip(batch.obs) {
                let dim: usize = g.parts.iter().map(|&i| obs_dims[i]).sum();
                d.set_item(&g.key, lend(py, pool, buf, &[b, n_obs, dim])?)?;
            }
        }
        for ((col, name), px) in self.images.iter().zip(&self.image_names).zip(images) {
            let mut shape = vec![b, n_obs];
            shape.extend_from_slice(&col.shape);
            d.set_item(name, lend(py, pool, px, &shape)?)?;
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
            // 0-dim int64 arrays: `torch.from_numpy` makes them tensors in a microsecond, so a
            // batch holds only tensors (`.to(device)` over the dict) at no cost to the loader
            let scalar = |v: i64| PyArray1::from_vec(py, vec![v]).reshape(Vec::<usize>::new());
            d.set_item("epoch", scalar(e as i64)?)?;
            d.set_item("batch_index", scalar(index as i64)?)?;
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
    groups: &[Group],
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
    if groups.iter().any(|g| g.parts.len() > 1) {
        batch.obs = concat_groups(std::mem::take(&mut batch.obs), &obs_dims, groups, pool);
    }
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

/// The sampler's per-feature observation buffers `[B, n_obs, d_i]` → one buffer per group,
/// its features concatenated per frame (the parts go back to the pool).
fn concat_groups(
    parts: Vec<Vec<f32>>,
    dims: &[usize],
    groups: &[Group],
    pool: &Pool,
) -> Vec<Vec<f32>> {
    let frames = parts
        .first()
        .zip(dims.first())
        .and_then(|(p, &d)| p.len().checked_div(d))
        .unwrap_or(0);
    let out = groups
        .iter()
        .map(|g| {
            let width: usize = g.parts.iter().map(|&i| dims[i]).sum();
            let mut buf: Vec<f32> = pool.take(frames * width);
            let mut at = 0;
            for &i in &g.parts {
                let (src, w) = (&parts[i], dims[i]);
                for f in 0..frames {
                    buf[f * width + at..f * width + at + w]
                        .copy_from_slice(&src[f * w..(f + 1) * w]);
                }
                at += w;
            }
            buf
        })
        .collect();
    for p in parts {
        pool.put(p);
    }
    out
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
