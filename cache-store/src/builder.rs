//! Building an entry: probe, key, reuse, encode, finalise.
//!
//! 1. **Probe** — the spec is checked against the store, and the encoder runs once on two real
//!    frames, so a wrong output shape is an error before anything is written; the probe also
//!    fixes the output width that enters the key.
//! 2. **Key and hit** — if `cache/<key>/manifest.json` exists nothing is done. Otherwise the key's
//!    lock is taken (`flock`, released by the kernel if the process dies).
//! 3. **Shards** — one per store row group, in `cache/.building-<key>/shards/`. A shard already
//!    there (an interrupted run) is kept; one that a complete entry of the same encoder and
//!    preprocessing has for the same part bytes and row group is hard-linked; the rest are encoded.
//! 4. **Encode** — a reader thread reads episodes (only the columns the spec names) and
//!    preprocesses frames on a rayon pool into full batches that may span episodes; the calling
//!    thread runs the forward passes back to back; a writer thread writes each finished shard
//!    (temp file, fsync, rename). The three overlap, so the build runs at the encoder's speed.
//! 5. **Finalise** — the raw copy is written from the shards, then the manifest, then the staging
//!    directory is renamed to `cache/<key>`.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::time::Instant;

use ptpdata_schemas::fsutil::{fsync_dir, hash_file, write_synced, HashingWriter};
use ptpdata_schemas::manifest::now_rfc3339;
use ptpdata_schemas::{Store, Values};
use serde::{Deserialize, Serialize};

use crate::encoder::{Encoder, EncoderInfo, PreparedBatch};
use crate::entry::*;
use crate::frames::{read_shard, write_shard, ShardValues};
use crate::prep::ImagePrep;
use crate::spec::{cache_key, EmbeddingDtype, Preprocessing};
use crate::{cache_dir, Error, Result};

/// How to build.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Frames per forward pass.
    pub batch: usize,
    /// Storage dtype.
    pub dtype: EmbeddingDtype,
    /// Threads for reading and preprocessing (the encoder's own threads are libtorch's, set with
    /// `tch::set_num_threads`).
    pub threads: usize,
    /// Name of the device, for the manifest.
    pub device: String,
    /// Encode only shard I of N of the store's row groups (contiguous, in order) into the
    /// shared staging directory; the shard that finds every row group staged finalises the
    /// entry. Several processes (machines sharing the store's file system, Ray tasks) build one
    /// entry this way.
    pub shard: Option<ptpdata_schemas::shard::ShardSpec>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            batch: 64,
            dtype: EmbeddingDtype::F32,
            threads: 1,
            device: "cpu".into(),
            shard: None,
        }
    }
}

/// Progress of the encoding step.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Frames encoded so far.
    pub done: u64,
    /// Frames to encode in this run.
    pub total: u64,
}

/// Whether anything was computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BuildOutcome {
    /// The entry existed.
    Hit,
    /// The entry was built (possibly reusing shards).
    Built,
    /// A sharded build's row groups were staged; other shards are still missing, and the one
    /// that completes the set finalises the entry.
    Staged,
}

/// What a build did.
#[derive(Clone, Debug, Serialize)]
pub struct BuildReport {
    /// The key.
    pub key: String,
    /// Hit or built.
    pub outcome: BuildOutcome,
    /// The entry directory.
    pub dir: PathBuf,
    /// Width of an embedding.
    pub embedding_dim: usize,
    /// Frames covered.
    pub frames: u64,
    /// Frames run through the encoder.
    pub encoded_frames: u64,
    /// Frames hard-linked from older entries.
    pub reused_frames: u64,
    /// Frames kept from an interrupted run.
    pub resumed_frames: u64,
    /// Wall seconds.
    pub seconds: f64,
    /// Seconds spent inside the encoder's forward passes.
    pub forward_seconds: f64,
    /// Bytes of the entry on disk.
    pub bytes: u64,
}

/// A row group of the store: the unit of a shard.
#[derive(Clone, Debug)]
pub(crate) struct RowGroup {
    pub part: u32,
    pub row_group: u32,
    pub part_blake3: String,
    pub first_episode: u64,
    pub episodes: u64,
    pub from_row: u64,
    pub rows: u64,
}

impl RowGroup {
    pub(crate) fn shard_path(&self) -> String {
        format!(
            "{SHARDS_DIR}/p{:05}-rg{:05}.parquet",
            self.part, self.row_group
        )
    }
}

/// The store's row groups in row order.
pub(crate) fn row_groups(store: &Store) -> Vec<RowGroup> {
    let hashes: HashMap<&str, &str> = store
        .manifest()
        .files
        .iter()
        .map(|f| (f.path.as_str(), f.blake3.as_str()))
        .collect();
    let mut out: Vec<RowGroup> = Vec::new();
    for e in store.episodes() {
        match out.last_mut() {
            Some(g) if (g.part, g.row_group) == (e.part, e.row_group) => {
                g.episodes += 1;
                g.rows += e.length;
            }
            _ => out.push(RowGroup {
                part: e.part,
                row_group: e.row_group,
                part_blake3: hashes
                    .get(ptpdata_schemas::manifest::part_path(e.part as usize).as_str())
                    .map(|s| s.to_string())
                    .unwrap_or_default(),
                first_episode: e.episode_index,
                episodes: 1,
                from_row: e.from_row,
                rows: e.length,
            }),
        }
    }
    out
}

/// `building.json` in a staging directory: enough for `cache list` to describe it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct StagingInfo {
    pub key: String,
    pub encoder: EncoderInfo,
    pub preprocessing: Preprocessing,
    pub embedding_dim: usize,
    pub started_at: String,
    /// Rows of each shard file name.
    pub shard_rows: BTreeMap<String, u64>,
}

/// Where each encoder input comes from in the columns read per episode.
struct Plan {
    /// Store feature positions read per episode.
    cols: Vec<usize>,
    /// Per image input: index into `cols`, the prep tables.
    images: Vec<(usize, ImagePrep)>,
    /// Per low-dim input: index into `cols`, width.
    lowdim: Vec<(usize, usize)>,
    /// Per appended feature: index into `cols`, width.
    append: Vec<(usize, usize)>,
}

impl Plan {
    fn new(store: &Store, spec: &crate::spec::EncoderSpec) -> Plan {
        let mut cols: Vec<usize> = Vec::new();
        let mut slot = |name: &str| -> (usize, &ptpdata_schemas::Feature) {
            let (pos, f) = store.feature(name).expect("checked by EncoderSpec::check");
            let k = cols.iter().position(|&c| c == pos).unwrap_or_else(|| {
                cols.push(pos);
                cols.len() - 1
            });
            (k, f)
        };
        let images = spec
            .images
            .iter()
            .map(|im| {
                let (k, f) = slot(&im.feature);
                (k, ImagePrep::new(im, [f.shape[0], f.shape[1], f.shape[2]]))
            })
            .collect();
        let lowdim = spec
            .lowdim
            .iter()
            .map(|n| {
                let (k, f) = slot(n);
                (k, f.elements().max(1))
            })
            .collect();
        let append = spec
            .append
            .iter()
            .map(|n| {
                let (k, f) = slot(n);
                (k, f.elements().max(1))
            })
            .collect();
        Plan {
            cols,
            images,
            lowdim,
            append,
        }
    }

    fn empty_batch(&self, cap: usize) -> PreparedBatch {
        PreparedBatch {
            rows: 0,
            images: self
                .images
                .iter()
                .map(|(_, p)| Vec::with_capacity(cap * p.out_len()))
                .collect(),
            image_shapes: self.images.iter().map(|(_, p)| p.out_shape()).collect(),
            lowdim: Vec::new(),
            append: Vec::new(),
        }
    }

    /// Appends frames `t0..t0+n` of an episode (its columns `vals`, low-dim ones pre-converted in
    /// `flat`) to `b`, preprocessing images on `pool`.
    fn fill(
        &self,
        b: &mut PreparedBatch,
        vals: &[Values],
        flat: &[Vec<f32>],
        t0: usize,
        n: usize,
        pool: &rayon::ThreadPool,
    ) {
        use rayon::prelude::*;
        for (i, (k, p)) in self.images.iter().enumerate() {
            let Values::Uint8(src) = &vals[*k] else {
                unreachable!("image features are uint8 (checked by EncoderSpec::check)")
            };
            let (sl, ol) = (p.src_len(), p.out_len());
            let dst = &mut b.images[i];
            let at = dst.len();
            dst.resize(at + n * ol, 0.0);
            let frames = &src[t0 * sl..(t0 + n) * sl];
            pool.install(|| {
                dst[at..]
                    .par_chunks_mut(ol)
                    .zip(frames.par_chunks(sl))
                    .for_each(|(o, f)| p.apply(f, o));
            });
        }
        for t in t0..t0 + n {
            for &(k, d) in &self.lowdim {
                b.lowdim.extend_from_slice(&flat[k][t * d..(t + 1) * d]);
            }
            for &(k, d) in &self.append {
                b.append.extend_from_slice(&flat[k][t * d..(t + 1) * d]);
            }
        }
        b.rows += n;
    }

    fn append_dim(&self) -> usize {
        self.append.iter().map(|a| a.1).sum()
    }

    /// Reads the episode's columns: values, and low-dim ones as `f32`.
    fn read(&self, store: &Store, episode: usize) -> Result<(Vec<Values>, Vec<Vec<f32>>)> {
        let vals = store.read_episode_values(episode, &self.cols)?;
        let lowdim: Vec<usize> = self
            .lowdim
            .iter()
            .chain(&self.append)
            .map(|a| a.0)
            .collect();
        let flat = vals
            .iter()
            .enumerate()
            .map(|(k, v)| {
                let mut out = Vec::new();
                if lowdim.contains(&k) {
                    v.extend_f32(&mut out);
                }
                out
            })
            .collect();
        Ok((vals, flat))
    }
}

/// Concatenates the encoder output `[rows, d]` and the appended features `[rows, a]`.
fn combine(out: &[f32], d: usize, append: &[f32], a: usize, rows: usize, dst: &mut Vec<f32>) {
    for r in 0..rows {
        dst.extend_from_slice(&out[r * d..(r + 1) * d]);
        dst.extend_from_slice(&append[r * a..(r + 1) * a]);
    }
}

/// Builds (or finds) the cache entry of `encoder` over `store`.
pub fn build(
    store: &Store,
    encoder: &mut dyn Encoder,
    opts: &BuildOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<BuildReport> {
    let report = build_here(store, encoder, opts, progress)?;
    if store.is_remote() && matches!(report.outcome, BuildOutcome::Built | BuildOutcome::Hit) {
        crate::remote::publish(store, &report.dir, &report.key)?;
        if opts.shard.is_some() {
            crate::remote::remove_shared(store, &report.key);
        }
    }
    Ok(report)
}

/// [`build`] into the store's cache root (its directory, or a remote store's local mirror).
fn build_here(
    store: &Store,
    encoder: &mut dyn Encoder,
    opts: &BuildOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<BuildReport> {
    let started = Instant::now();
    let mut spec = encoder.spec().clone();
    spec.check(store, None)?;
    let plan = Plan::new(store, &spec);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads.max(1))
        .thread_name(|i| format!("cache-prep-{i}"))
        .build()
        .map_err(|e| Error::Forward(format!("cannot start the preprocessing threads: {e}")))?;

    // 1. probe on real frames: output shape before anything is written
    let first = store
        .episodes()
        .iter()
        .position(|e| e.length > 0)
        .ok_or_else(|| Error::Spec {
            file: None,
            why: "the store has no frames to encode".into(),
        })?;
    let (vals, flat) = plan.read(store, first)?;
    let mut probe = plan.empty_batch(2);
    let n_probe = (store.episodes()[first].length as usize).min(2);
    plan.fill(&mut probe, &vals, &flat, 0, n_probe, &pool);
    drop((vals, flat));
    let (out, d) = encoder.encode(&probe)?;
    if out.len() != d * n_probe || spec.output_dim.is_some_and(|e| e != d) {
        return Err(Error::OutputShape {
            got: vec![n_probe as i64, d as i64],
            batch: n_probe,
            expected: spec.output_dim.unwrap_or(d),
            why: "output_dim of the input spec".into(),
        });
    }
    spec.output_dim = Some(d);
    let pre = Preprocessing {
        encoder_kind: encoder.info().kind.clone(),
        spec,
        dtype: opts.dtype,
    };
    let dim = d + plan.append_dim();
    if dim == 0 {
        return Err(Error::Spec {
            file: None,
            why: "the embedding would have width 0".into(),
        });
    }
    let info = encoder.info().clone();
    let key = cache_key(
        &info.checkpoint_blake3,
        &pre,
        &store.manifest().content_hash,
    );
    let root_dir = crate::cache_root(store)?;
    let root = root_dir.as_path();
    let final_dir = cache_dir(root).join(&key);
    let hit = |seconds: f64| -> Result<BuildReport> {
        let e = CacheEntry::read(&final_dir)?;
        Ok(BuildReport {
            key: key.clone(),
            outcome: BuildOutcome::Hit,
            dir: final_dir.clone(),
            embedding_dim: e.manifest.embedding_dim,
            frames: e.manifest.frames,
            encoded_frames: 0,
            reused_frames: 0,
            resumed_frames: 0,
            seconds,
            forward_seconds: 0.0,
            bytes: e.bytes(),
        })
    };
    if final_dir.join(MANIFEST).is_file() {
        return hit(started.elapsed().as_secs_f64());
    }

    // 2. locks, staging. The store's own lock, shared: a writer replacing the store (ingest
    // --append, --overwrite) waits for the build instead of moving the directory away under it;
    // and the store must still be the version that was opened.
    let _store_lock = store_lock(store)?;
    let lock_file = lock_path(root, &key);
    let lock = if opts.shard.is_some() {
        KeyLock::try_take_shared(&lock_file)?
    } else {
        KeyLock::try_take(&lock_file)?
    };
    let Some(lock) = lock else {
        return Err(Error::Busy {
            key,
            store: root.to_path_buf(),
            lock: lock_file,
        });
    };
    if final_dir.join(MANIFEST).is_file() {
        return hit(started.elapsed().as_secs_f64());
    }
    let staging = staging_dir(root, &key);
    // An error leaves nothing behind (no staging directory, no lock file, no "building" entry in
    // `cache list`); only a killed build leaves its staging directory, to be resumed.
    let res = build_staged(
        store,
        encoder,
        opts,
        progress,
        &plan,
        &pool,
        &spec_info(&key, &info, &pre, dim),
        d,
        &staging,
        &final_dir,
        &lock_file,
        lock,
        started,
    );
    // A shard's staging is shared with the other shards: a failed shard leaves it (and its
    // own finished row groups) for its rerun.
    if res.is_err() && opts.shard.is_none() {
        let _ = fs::remove_dir_all(&staging);
        let _ = fs::remove_file(&lock_file);
    }
    res
}

/// What the staged part of a build needs to know about the entry.
struct EntryInfo {
    key: String,
    info: EncoderInfo,
    pre: Preprocessing,
    dim: usize,
}

fn spec_info(key: &str, info: &EncoderInfo, pre: &Preprocessing, dim: usize) -> EntryInfo {
    EntryInfo {
        key: key.to_string(),
        info: info.clone(),
        pre: pre.clone(),
        dim,
    }
}

/// The store's shared lock, after checking that the store on disk is still the version `store`
/// was opened at.
fn store_lock(store: &Store) -> Result<ptpdata_schemas::fsutil::PathLock> {
    use ptpdata_schemas::fsutil::{resolve_target, PathLock};
    let root = if store.is_remote() {
        crate::cache_root(store)?
    } else {
        resolve_target(store.root()).map_err(|e| Error::io(store.root(), e))?
    };
    let lock = match PathLock::shared(&root, std::time::Duration::ZERO)
        .map_err(|e| Error::io(&PathLock::lock_path(&root), e))?
    {
        Ok(l) => l,
        Err(busy) => {
            return Err(Error::Store(ptpdata_schemas::Error::Busy {
                path: root,
                lock: busy.lock,
                holder: busy.holder,
                waited_s: 0.0,
            }))
        }
    };
    let now = Store::open(if store.is_remote() {
        store.root()
    } else {
        &root
    })?;
    if now.manifest().content_hash != store.manifest().content_hash {
        return Err(Error::Store(ptpdata_schemas::Error::Changed {
            path: root,
            what: "a new version of the store was committed".into(),
        }));
    }
    Ok(lock)
}

/// The build from the staging directory on, under the key's lock.
#[allow(clippy::too_many_arguments)]
fn build_staged(
    store: &Store,
    encoder: &mut dyn Encoder,
    opts: &BuildOptions,
    progress: &mut dyn FnMut(Progress),
    plan: &Plan,
    pool: &rayon::ThreadPool,
    entry: &EntryInfo,
    d: usize,
    staging: &Path,
    final_dir: &Path,
    lock_file: &Path,
    lock: KeyLock,
    started: Instant,
) -> Result<BuildReport> {
    let (key, info, pre, dim) = (
        entry.key.clone(),
        entry.info.clone(),
        entry.pre.clone(),
        entry.dim,
    );
    let root_dir = crate::cache_root(store)?;
    let root = root_dir.as_path();
    let shards_dir = staging.join(SHARDS_DIR);
    fs::create_dir_all(&shards_dir).map_err(|e| Error::io(&shards_dir, e))?;
    let groups = row_groups(store);
    let pre_hash = blake3::hash(pre.canonical_json().as_bytes())
        .to_hex()
        .to_string();
    let sinfo = StagingInfo {
        key: key.clone(),
        encoder: info.clone(),
        preprocessing: pre.clone(),
        embedding_dim: dim,
        started_at: now_rfc3339(),
        shard_rows: groups
            .iter()
            .map(|g| (g.shard_path()[SHARDS_DIR.len() + 1..].to_string(), g.rows))
            .collect(),
    };
    let sinfo_path = staging.join("building.json");
    if !sinfo_path.exists() {
        // temp + rename: the shards of a sharded build may all get here at once
        static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let tmp = staging.join(format!(".building.json.tmp-{}-{n}", std::process::id()));
        write_synced(&tmp, &serde_json::to_vec_pretty(&sinfo)?).map_err(|e| Error::io(&tmp, e))?;
        fs::rename(&tmp, &sinfo_path).map_err(|e| Error::io(&sinfo_path, e))?;
    }
    // A shard encodes its contiguous slice of the row groups; the finalisation below covers all.
    let mine: &[RowGroup] = match opts.shard {
        Some(sh) => &groups[sh.range(groups.len())],
        None => &groups,
    };

    // 3. resume / reuse / encode
    let donors: HashMap<(String, u32, u64, u64), (PathBuf, String)> = complete_entries(root)?
        .into_iter()
        .filter(|e| {
            e.manifest.encoder.checkpoint_blake3 == info.checkpoint_blake3
                && e.manifest.preprocessing_blake3 == pre_hash
                && e.manifest.embedding_dim == dim
        })
        .flat_map(|e| {
            e.manifest
                .shards
                .iter()
                .map(|s| {
                    (
                        (s.part_blake3.clone(), s.row_group, s.first_episode, s.rows),
                        (e.dir.join(&s.path), s.blake3.clone()),
                    )
                })
                .collect::<Vec<_>>()
        })
        .collect();
    let (mut resumed, mut reused) = (0u64, 0u64);
    let mut todo: Vec<RowGroup> = Vec::new();
    for g in mine {
        let dst = staging.join(g.shard_path());
        if dst.is_file() {
            if staged_shard_ok(store, staging, g, dim)? {
                resumed += g.rows;
                continue;
            }
            // Damaged or truncated: encode it again.
            fs::remove_file(&dst).map_err(|e| Error::io(&dst, e))?;
            let _ = fs::remove_file(staged_hash_path(staging, g));
        }
        let donor = donors.get(&(g.part_blake3.clone(), g.row_group, g.first_episode, g.rows));
        // A donor shard is linked only if it still has the bytes its entry recorded.
        let donor = donor
            .filter(|(src, want)| src.is_file() && hash_file(src).is_ok_and(|(h, _)| &h == want));
        if let Some((src, want)) = donor {
            if fs::hard_link(src, &dst).is_err() {
                let tmp = dst.with_extension("parquet.tmp");
                fs::copy(src, &tmp).map_err(|e| Error::io(src, e))?;
                fs::File::open(&tmp)
                    .and_then(|f| f.sync_all())
                    .map_err(|e| Error::io(&tmp, e))?;
                fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
            }
            record_staged_hash(staging, g, want)?;
            reused += g.rows;
            continue;
        }
        todo.push(g.clone());
    }
    fsync_dir(&shards_dir).map_err(|e| Error::io(&shards_dir, e))?;

    // 4. encode
    let total: u64 = todo.iter().map(|g| g.rows).sum();
    let forward_seconds = encode_groups(
        store, encoder, plan, pool, &todo, staging, dim, d, opts, total, progress,
    )?;

    // 4b. The shards of a remote store's build may run on machines that share no disk: their
    // staged row groups meet on the server.
    if opts.shard.is_some() && store.is_remote() {
        let rels = |gs: &[RowGroup]| -> Vec<(String, String)> {
            gs.iter()
                .map(|g| {
                    let h = staged_hash_path(Path::new(""), g);
                    (g.shard_path(), h.to_string_lossy().replace('\\', "/"))
                })
                .collect()
        };
        crate::remote::share_staged(store, &key, staging, &rels(mine), &rels(&groups))?;
    }

    // 5. finalise. A shard lets go of its shared lock and finalises only if every row group is
    // staged (then it waits for the other shards' locks: the last of them is finishing); two
    // shards that finish together finalise one after the other, the second finding the entry.
    let _lock = if opts.shard.is_some() {
        drop(lock);
        let all_staged = groups.iter().all(|g| {
            staged_hash_path(staging, g).is_file() && staging.join(g.shard_path()).is_file()
        });
        if !all_staged {
            return Ok(BuildReport {
                key,
                outcome: BuildOutcome::Staged,
                dir: staging.to_path_buf(),
                embedding_dim: dim,
                frames: mine.iter().map(|g| g.rows).sum(),
                encoded_frames: total,
                reused_frames: reused,
                resumed_frames: resumed,
                seconds: started.elapsed().as_secs_f64(),
                forward_seconds,
                bytes: 0,
            });
        }
        let l = KeyLock::take_blocking(lock_file)?;
        if final_dir.join(MANIFEST).is_file() {
            let e = CacheEntry::read(final_dir)?;
            return Ok(BuildReport {
                key,
                outcome: BuildOutcome::Built,
                dir: final_dir.to_path_buf(),
                embedding_dim: dim,
                frames: e.manifest.frames,
                encoded_frames: total,
                reused_frames: reused,
                resumed_frames: resumed,
                seconds: started.elapsed().as_secs_f64(),
                forward_seconds,
                bytes: e.bytes(),
            });
        }
        l
    } else {
        lock
    };
    let mut shards = Vec::with_capacity(groups.len());
    for g in &groups {
        let p = staging.join(g.shard_path());
        let (blake3, bytes) = hash_file(&p).map_err(|e| Error::io(&p, e))?;
        let staged = fs::read_to_string(staged_hash_path(staging, g)).unwrap_or_default();
        if staged.trim() != blake3 {
            return Err(Error::Corrupt {
                file: p,
                what: format!(
                    "changed on disk during the build (blake3 {blake3}, written as {})",
                    staged.trim()
                ),
            });
        }
        shards.push(ShardEntry {
            path: g.shard_path(),
            part: g.part,
            part_blake3: g.part_blake3.clone(),
            row_group: g.row_group,
            first_episode: g.first_episode,
            episodes: g.episodes,
            from_row: g.from_row,
            rows: g.rows,
            bytes,
            blake3,
        });
    }
    let raw = write_raw(staging, &shards, dim, opts.dtype)?;
    let m = store.manifest();
    let manifest = CacheManifest {
        format: CACHE_FORMAT.into(),
        format_version: CACHE_FORMAT_VERSION,
        key: key.clone(),
        status: "complete".into(),
        encoder: info,
        preprocessing: pre,
        preprocessing_blake3: pre_hash,
        embedding_dim: dim,
        dtype: opts.dtype,
        store: StoreRef {
            dataset_name: m.dataset_name.clone(),
            content_hash: m.content_hash.clone(),
            version: m.version,
            num_episodes: m.num_episodes,
            num_frames: m.num_frames,
        },
        episodes: m.num_episodes,
        frames: m.num_frames,
        shards,
        raw,
        build: BuildInfo {
            encoded_frames: total,
            reused_frames: reused,
            resumed_frames: resumed,
            seconds: started.elapsed().as_secs_f64(),
            device: opts.device.clone(),
            batch: opts.batch,
        },
        created_at: now_rfc3339(),
        ptpdata_version: env!("CARGO_PKG_VERSION").into(),
    };
    let _ = fs::remove_file(&sinfo_path);
    let sdir = staging.join(STAGED_HASHES_DIR);
    fs::remove_dir_all(&sdir).map_err(|e| Error::io(&sdir, e))?;
    let mpath = staging.join(MANIFEST);
    write_synced(&mpath, &serde_json::to_vec_pretty(&manifest)?)
        .map_err(|e| Error::io(&mpath, e))?;
    fsync_dir(staging).map_err(|e| Error::io(staging, e))?;
    fs::rename(staging, final_dir).map_err(|e| Error::io(final_dir, e))?;
    let cdir = cache_dir(root);
    fsync_dir(&cdir).map_err(|e| Error::io(&cdir, e))?;
    let _ = fs::remove_file(lock_file);
    let entry = CacheEntry::read(final_dir)?;
    Ok(BuildReport {
        key,
        outcome: BuildOutcome::Built,
        dir: final_dir.to_path_buf(),
        embedding_dim: dim,
        frames: manifest.frames,
        encoded_frames: total,
        reused_frames: reused,
        resumed_frames: resumed,
        seconds: started.elapsed().as_secs_f64(),
        forward_seconds,
        bytes: entry.bytes(),
    })
}

/// Runs the three-stage pipeline over `todo`; returns the seconds spent in forward passes.
#[allow(clippy::too_many_arguments)]
fn encode_groups(
    store: &Store,
    encoder: &mut dyn Encoder,
    plan: &Plan,
    pool: &rayon::ThreadPool,
    todo: &[RowGroup],
    staging: &Path,
    dim: usize,
    out_dim: usize,
    opts: &BuildOptions,
    total: u64,
    progress: &mut dyn FnMut(Progress),
) -> Result<f64> {
    if todo.is_empty() {
        return Ok(0.0);
    }
    let batch = opts.batch.max(1);
    let app = plan.append_dim();
    std::thread::scope(|s| -> Result<f64> {
        let (btx, brx) = sync_channel::<Result<PreparedBatch>>(2);
        let (wtx, wrx) = sync_channel::<(RowGroup, Vec<f32>)>(2);
        let reader = s.spawn(move || read_batches(store, plan, pool, todo, batch, btx));
        let writer = s.spawn(move || write_shards(store, staging, dim, opts.dtype, wrx));
        let mut forward = 0.0;
        let result = (|| -> Result<()> {
            let mut groups = todo.iter();
            let mut cur = groups.next().expect("todo is not empty").clone();
            let mut buf: Vec<f32> = Vec::with_capacity(cur.rows as usize * dim);
            let mut done = 0u64;
            let mut rows: Vec<f32> = Vec::with_capacity(batch * dim);
            for b in brx.iter() {
                let b = b?;
                let t = Instant::now();
                let (out, d) = encoder.encode(&b)?;
                forward += t.elapsed().as_secs_f64();
                if d != out_dim || out.len() != b.rows * d {
                    return Err(Error::OutputShape {
                        got: vec![(out.len() / d.max(1)) as i64, d as i64],
                        batch: b.rows,
                        expected: out_dim,
                        why: "the width of the probe batch".into(),
                    });
                }
                rows.clear();
                combine(&out, d, &b.append, app, b.rows, &mut rows);
                let mut at = 0;
                while at < rows.len() {
                    let need = cur.rows as usize * dim - buf.len();
                    let take = need.min(rows.len() - at);
                    buf.extend_from_slice(&rows[at..at + take]);
                    at += take;
                    if buf.len() == cur.rows as usize * dim {
                        let full = std::mem::take(&mut buf);
                        if wtx.send((cur.clone(), full)).is_err() {
                            return Ok(()); // the writer failed; its error is reported below
                        }
                        match groups.next() {
                            Some(g) => {
                                cur = g.clone();
                                buf = Vec::with_capacity(cur.rows as usize * dim);
                            }
                            None => break,
                        }
                    }
                }
                done += b.rows as u64;
                progress(Progress { done, total });
            }
            Ok(())
        })();
        drop(wtx);
        drop(brx);
        let r = reader.join().expect("reader thread panicked");
        let w = writer.join().expect("writer thread panicked");
        result?;
        r?;
        w?;
        Ok(forward)
    })
}

/// Reader thread: episodes of `todo` → full preprocessed batches, in row order.
fn read_batches(
    store: &Store,
    plan: &Plan,
    pool: &rayon::ThreadPool,
    todo: &[RowGroup],
    batch: usize,
    tx: SyncSender<Result<PreparedBatch>>,
) -> Result<()> {
    let episodes = todo
        .iter()
        .flat_map(|g| g.first_episode as usize..(g.first_episode + g.episodes) as usize);
    let r = batches(store, plan, pool, episodes, batch, &mut |b| {
        tx.send(Ok(b)).is_ok()
    });
    if let Err(e) = r {
        let _ = tx.send(Err(e));
    }
    Ok(())
}

/// Fills batches of `batch` frames (the last may be smaller) from `episodes`, in order, handing
/// each to `sink`, which returns false to stop.
fn batches(
    store: &Store,
    plan: &Plan,
    pool: &rayon::ThreadPool,
    episodes: impl Iterator<Item = usize>,
    batch: usize,
    sink: &mut dyn FnMut(PreparedBatch) -> bool,
) -> Result<()> {
    let mut cur = plan.empty_batch(batch);
    for e in episodes {
        let (vals, flat) = plan.read(store, e)?;
        let len = store.episodes()[e].length as usize;
        let mut t = 0;
        while t < len {
            let n = (batch - cur.rows).min(len - t);
            plan.fill(&mut cur, &vals, &flat, t, n, pool);
            t += n;
            if cur.rows == batch {
                let full = std::mem::replace(&mut cur, plan.empty_batch(batch));
                if !sink(full) {
                    return Ok(());
                }
            }
        }
    }
    if cur.rows > 0 {
        sink(cur);
    }
    Ok(())
}

/// Calls `f` on the batches a build of `spec` over `store` would encode — the same reads, the
/// same preprocessing, the same batch boundaries — without encoding them, up to about
/// `max_frames` frames. This is what `ptpdata bench cache` times the bare forward pass on.
pub fn for_each_batch(
    store: &Store,
    spec: &crate::spec::EncoderSpec,
    batch: usize,
    threads: usize,
    max_frames: u64,
    f: &mut dyn FnMut(&PreparedBatch) -> Result<()>,
) -> Result<()> {
    spec.check(store, None)?;
    let plan = Plan::new(store, spec);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build()
        .map_err(|e| Error::Forward(format!("cannot start the preprocessing threads: {e}")))?;
    let (mut done, mut err) = (0u64, None);
    batches(
        store,
        &plan,
        &pool,
        0..store.episodes().len(),
        batch.max(1),
        &mut |b| {
            done += b.rows as u64;
            match f(&b) {
                Ok(()) => done < max_frames,
                Err(e) => {
                    err = Some(e);
                    false
                }
            }
        },
    )?;
    err.map_or(Ok(()), Err)
}

/// Writer thread: finished shards → `staging/shards/…` (temp file, fsync, rename).
fn write_shards(
    store: &Store,
    staging: &Path,
    dim: usize,
    dtype: EmbeddingDtype,
    rx: Receiver<(RowGroup, Vec<f32>)>,
) -> Result<()> {
    for (g, values) in rx {
        let eps = &store.episodes()[g.first_episode as usize..][..g.episodes as usize];
        let mut episode_index = Vec::with_capacity(g.rows as usize);
        let mut frame_index = Vec::with_capacity(g.rows as usize);
        for e in eps {
            for t in 0..e.length as i64 {
                episode_index.push(e.episode_index as i64);
                frame_index.push(t);
            }
        }
        let values = match dtype {
            EmbeddingDtype::F32 => ShardValues::F32(values),
            EmbeddingDtype::F16 => {
                ShardValues::F16(values.into_iter().map(half::f16::from_f32).collect())
            }
        };
        let dst = staging.join(g.shard_path());
        let tmp = dst.with_extension("parquet.tmp");
        write_shard(&tmp, &episode_index, &frame_index, values, dim)?;
        let (h, _) = hash_file(&tmp).map_err(|e| Error::io(&tmp, e))?;
        fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
        record_staged_hash(staging, &g, &h)?;
    }
    let d = staging.join(SHARDS_DIR);
    fsync_dir(&d).map_err(|e| Error::io(&d, e))
}

/// Folder of a staging directory holding the blake3 of each shard as it was written
/// (`NAME.blake3`), so that a resumed build can tell a good staged shard from a damaged one.
const STAGED_HASHES_DIR: &str = "staged";

fn staged_hash_path(staging: &Path, g: &RowGroup) -> PathBuf {
    let name = g.shard_path();
    let name = &name[SHARDS_DIR.len() + 1..];
    staging
        .join(STAGED_HASHES_DIR)
        .join(format!("{name}.blake3"))
}

fn record_staged_hash(staging: &Path, g: &RowGroup, blake3: &str) -> Result<()> {
    let p = staged_hash_path(staging, g);
    let d = staging.join(STAGED_HASHES_DIR);
    fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    write_synced(&p, blake3.as_bytes()).map_err(|e| Error::io(&p, e))
}

/// Whether a shard an interrupted build left in `staging` can be reused: its bytes hash to what
/// was recorded when it was written, or (killed between the rename and that record) it decodes to
/// exactly the row group's episodes and frames at the entry's width.
fn staged_shard_ok(store: &Store, staging: &Path, g: &RowGroup, dim: usize) -> Result<bool> {
    let p = staging.join(g.shard_path());
    let (h, _) = hash_file(&p).map_err(|e| Error::io(&p, e))?;
    match fs::read_to_string(staged_hash_path(staging, g)) {
        Ok(want) => Ok(want.trim() == h),
        Err(_) => {
            let Ok(sh) = read_shard(&p, dim) else {
                return Ok(false);
            };
            let eps = &store.episodes()[g.first_episode as usize..][..g.episodes as usize];
            let mut want = Vec::with_capacity(g.rows as usize);
            for e in eps {
                want.extend((0..e.length as i64).map(|t| (e.episode_index as i64, t)));
            }
            let got: Vec<(i64, i64)> = sh
                .episode_index
                .iter()
                .copied()
                .zip(sh.frame_index.iter().copied())
                .collect();
            let n = match &sh.values {
                ShardValues::F32(v) => v.len(),
                ShardValues::F16(v) => v.len(),
            };
            if got != want || n != want.len() * dim {
                return Ok(false);
            }
            record_staged_hash(staging, g, &h)?;
            Ok(true)
        }
    }
}

/// Writes `embeddings.bin` from the shards, in row order.
fn write_raw(
    staging: &Path,
    shards: &[ShardEntry],
    dim: usize,
    dtype: EmbeddingDtype,
) -> Result<FileRef> {
    use std::io::Write;
    let dst = staging.join(RAW_FILE);
    let tmp = staging.join(format!("{RAW_FILE}.tmp"));
    let f = fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let mut w = HashingWriter::new(std::io::BufWriter::with_capacity(1 << 20, f));
    for s in shards {
        let sh = read_shard(&staging.join(&s.path), dim)?;
        let bytes: Vec<u8> = match (&sh.values, dtype) {
            (ShardValues::F32(v), EmbeddingDtype::F32) => {
                v.iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            (ShardValues::F16(v), EmbeddingDtype::F16) => {
                v.iter().flat_map(|x| x.to_le_bytes()).collect()
            }
            _ => {
                return Err(Error::Corrupt {
                    file: staging.join(&s.path),
                    what: format!("embedding dtype is not {}", dtype.name()),
                })
            }
        };
        w.write_all(&bytes).map_err(|e| Error::io(&tmp, e))?;
    }
    let (buf, blake3, bytes) = w.finish();
    let f = buf
        .into_inner()
        .map_err(|e| Error::io(&tmp, e.into_error()))?;
    f.sync_all().map_err(|e| Error::io(&tmp, e))?;
    fs::rename(&tmp, &dst).map_err(|e| Error::io(&dst, e))?;
    Ok(FileRef {
        path: RAW_FILE.into(),
        bytes,
        blake3,
    })
}
