//! Sharded writes: n processes (a Slurm array, shell jobs, Ray tasks) each write a deterministic,
//! episode-aligned 1/n of a store's frame parts into staging, and one commit makes the whole a
//! single new store version.
//!
//! Why this shape: the single-process ingest already plans the store as a list of frame parts of
//! whole episodes, numbered in episode order, and that plan is a function of the source's episode
//! lengths alone. Every shard computes the same plan and writes its contiguous slice of it under
//! the parts' *final* numbers and episode indices, so the committed store is the one a single
//! process would have written (the same part files, byte for byte) and the commit moves files
//! instead of rewriting them.
//!
//! Staging lives beside the store, in `<store>.shards/<plan>/` (`plan`: a hash of what every
//! shard must agree on: source, features, episodes, part plan, shard count, writer settings), one
//! directory per finished shard, `shard-00003-of-00008/`, holding its parts and `shard.json`
//! (written last; the directory is renamed into place only after everything in it is synced).
//! A killed shard leaves only a `.…tmp-PID-…` directory, which the next writer of that shard
//! removes; re-running a finished shard finds its `shard.json` and does nothing. The commit
//! refuses a partial set, naming the missing shards, goes through [`StoreWriter`] (temporary
//! directory, fsync, manifest last, rename) and then leaves `COMMITTED` in the plan directory,
//! so re-runs of any shard after the commit are no-ops as well.
//!
//! Parts are hard-linked into the new version (copied across file systems), and the shard
//! directories removed only after the store is in place: a commit killed at any point loses
//! nothing, and running it again finishes it (a store already holding exactly these parts is
//! recognised as this commit's).

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episodes::EpisodeRecord;
use crate::feature::Feature;
use crate::fsutil::{fsync_dir, rename_noreplace, write_synced, TempDir};
use crate::manifest::{part_path, FileEntry, Manifest, FRAMES_DIR};
use crate::part::PartWriter;
use crate::stats::{StatsBuilder, StoreStats};
use crate::writer::{DatasetMeta, PartOutput, StoreWriter, WriteMode, WriterOptions};
use crate::{Error, Result, Store};

#[cfg(feature = "object-store")]
mod remote;
#[cfg(feature = "object-store")]
pub use remote::REMOTE_STAGING;

/// Format name of `shard.json`.
pub const SHARD_FORMAT: &str = "ptpdata.store-shard";
/// The record a finished shard leaves, written last.
pub const SHARD_FILE: &str = "shard.json";
/// Left in the plan directory once its shards are committed.
pub const COMMITTED_FILE: &str = "COMMITTED";

/// Shard `index` of `count` (`--shard 3/8`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    /// 0-based.
    pub index: usize,
    /// How many shards share the work.
    pub count: usize,
}

impl std::str::FromStr for ShardSpec {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?}: expected I/N, e.g. 0/4 (shard I of N, from 0)"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| format!("{s:?}: shard number {i:?} is not a whole number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("{s:?}: shard count {n:?} is not a whole number"))?;
        if count == 0 || index >= count {
            return Err(format!(
                "{s:?}: the shard number must be below the count (0/{c} .. {}/{c})",
                count.max(1) - 1,
                c = count.max(1)
            ));
        }
        Ok(ShardSpec { index, count })
    }
}

impl std::fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl ShardSpec {
    /// This shard's slice `lo..hi` of `n` planned items: contiguous, in order, every item in
    /// exactly one shard, sizes differing by at most one.
    pub fn range(&self, n: usize) -> std::ops::Range<usize> {
        let lo = n * self.index / self.count;
        let hi = n * (self.index + 1) / self.count;
        lo..hi
    }

    fn dir_name(&self) -> String {
        format!("shard-{:05}-of-{:05}", self.index, self.count)
    }
}

/// Shard numbers as people read them in a message: `0, 3, 7`.
pub fn shard_list(shards: &[usize]) -> String {
    shards
        .iter()
        .map(|i| i.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// `<store>.shards`: where the shards of `store` are staged.
pub fn staging_dir(store: &Path) -> PathBuf {
    let name = store
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "store".into());
    crate::fsutil::parent_of(store).join(format!("{name}.shards"))
}

/// One staged part.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ShardPart {
    /// Its final part number.
    pub index: usize,
    /// Size and hash (the path is the final `frames/part-…`).
    pub file: FileEntry,
    /// Its episodes, with global indices.
    pub episodes: Vec<EpisodeRecord>,
}

/// `shard.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ShardRecord {
    /// [`SHARD_FORMAT`].
    pub format: String,
    /// The plan every shard of the set shares.
    pub plan: String,
    /// Which shard.
    pub shard: ShardSpec,
    /// The store's features.
    pub features: Vec<Feature>,
    /// Dataset-level facts (name, fps, env, sources).
    pub meta: DatasetMeta,
    /// Its parts, in order.
    pub parts: Vec<ShardPart>,
    /// Statistics of its episodes (per episode exact; merged at commit).
    pub stats: StoreStats,
    /// When it finished.
    pub created_at: String,
}

/// What [`ShardWriter::start`] found.
// One per shard run, never in a collection: the writer's size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum ShardStart {
    /// Write the shard.
    Write(ShardWriter),
    /// The shard is already staged: nothing to do.
    Done(Box<ShardRecord>),
    /// The plan's shards are already committed into the store.
    Committed,
}

/// Writes one shard's parts into staging.
pub struct ShardWriter {
    plan_dir: PathBuf,
    final_dir: PathBuf,
    tmp: TempDir,
    plan: String,
    shard: ShardSpec,
    features: Vec<Feature>,
    options: WriterOptions,
    /// For a store on object storage: where the finished shard is uploaded.
    #[cfg(feature = "object-store")]
    upload: Option<remote::Upload>,
}

fn shard_err(staging: &Path, why: impl Into<String>) -> Error {
    Error::Shards {
        staging: staging.to_path_buf(),
        why: why.into(),
    }
}

impl ShardWriter {
    /// Prepares shard `shard` of the plan `plan` of `store`.
    pub fn start(
        store: &Path,
        plan: &str,
        shard: ShardSpec,
        features: Vec<Feature>,
        options: WriterOptions,
    ) -> Result<ShardStart> {
        crate::writer::check_features(&features)?;
        if crate::is_remote(store) {
            #[cfg(feature = "object-store")]
            return remote::start(store, plan, shard, features, options);
            #[cfg(not(feature = "object-store"))]
            return Err(Error::Remote {
                url: store.display().to_string(),
                what: "this build of ptpdata has no object-store support (feature `object-store`)"
                    .into(),
            });
        }
        Self::start_local(store, plan, shard, features, options)
    }

    /// [`ShardWriter::start`] for a store on a file system.
    fn start_local(
        store: &Path,
        plan: &str,
        shard: ShardSpec,
        features: Vec<Feature>,
        options: WriterOptions,
    ) -> Result<ShardStart> {
        let plan_dir = staging_dir(store).join(plan);
        if committed(store, &plan_dir)? {
            return Ok(ShardStart::Committed);
        }
        let final_dir = plan_dir.join(shard.dir_name());
        if final_dir.join(SHARD_FILE).is_file() {
            return Ok(ShardStart::Done(Box::new(read_record(&final_dir)?)));
        }
        fs::create_dir_all(&plan_dir).map_err(|e| Error::io(&plan_dir, e))?;
        let tmp = TempDir::beside(&final_dir).map_err(|e| Error::io(&final_dir, e))?;
        fs::create_dir(tmp.path().join(FRAMES_DIR)).map_err(|e| Error::io(tmp.path(), e))?;
        Ok(ShardStart::Write(ShardWriter {
            plan_dir,
            final_dir,
            tmp,
            plan: plan.to_string(),
            shard,
            features,
            options,
            #[cfg(feature = "object-store")]
            upload: None,
        }))
    }

    /// A writer for frame part `index` (its final number).
    pub fn part_writer(&self, index: usize) -> Result<PartWriter> {
        PartWriter::create(self.tmp.path(), index, &self.features, &self.options)
    }

    /// Records the shard (parts synced, `shard.json` last) and moves it into place. A second
    /// writer of the same shard that finished first wins; this one's copy is dropped.
    pub fn finish(
        #[allow(unused_mut)] mut self,
        parts: Vec<PartOutput>,
        meta: DatasetMeta,
    ) -> Result<ShardRecord> {
        #[cfg(feature = "object-store")]
        if let Some(up) = self.upload.take() {
            let dir = self.final_dir.clone();
            let rec = self.finish_local(parts, meta)?;
            up.upload(&dir, &rec)?;
            return Ok(rec);
        }
        self.finish_local(parts, meta)
    }

    fn finish_local(self, mut parts: Vec<PartOutput>, meta: DatasetMeta) -> Result<ShardRecord> {
        parts.sort_by_key(|p| p.index);
        let mut stats = StatsBuilder::new(&self.features);
        let mut out = Vec::new();
        for p in parts {
            stats.merge(p.stats);
            out.push(ShardPart {
                index: p.index,
                file: p.file,
                episodes: p.episodes,
            });
        }
        let rec = ShardRecord {
            format: SHARD_FORMAT.into(),
            plan: self.plan.clone(),
            shard: self.shard,
            features: self.features.clone(),
            meta,
            parts: out,
            stats: stats.finish(),
            created_at: crate::manifest::now_rfc3339(),
        };
        let root = self.tmp.path();
        fsync_dir(&root.join(FRAMES_DIR)).map_err(|e| Error::io(root, e))?;
        let p = root.join(SHARD_FILE);
        write_synced(&p, &serde_json::to_vec_pretty(&rec)?).map_err(|e| Error::io(&p, e))?;
        fsync_dir(root).map_err(|e| Error::io(root, e))?;
        let tmp = self.tmp.keep();
        match rename_noreplace(&tmp, &self.final_dir) {
            Ok(()) => {}
            Err(e) if self.final_dir.join(SHARD_FILE).is_file() => {
                // the same shard, finished by another run meanwhile: keep that one
                let _ = e;
                let _ = fs::remove_dir_all(&tmp);
                return read_record(&self.final_dir);
            }
            Err(e) => {
                let _ = fs::remove_dir_all(&tmp);
                return Err(Error::io(&self.final_dir, e));
            }
        }
        fsync_dir(&self.plan_dir).map_err(|e| Error::io(&self.plan_dir, e))?;
        Ok(rec)
    }
}

fn read_record(dir: &Path) -> Result<ShardRecord> {
    let p = dir.join(SHARD_FILE);
    let b = fs::read(&p).map_err(|e| Error::io(&p, e))?;
    let r: ShardRecord = serde_json::from_slice(&b).map_err(|e| Error::Corrupt {
        file: p.display().to_string(),
        what: format!("not a shard record: {e}"),
    })?;
    if r.format != SHARD_FORMAT {
        return Err(Error::Corrupt {
            file: p.display().to_string(),
            what: format!("format {:?}, expected {SHARD_FORMAT:?}", r.format),
        });
    }
    Ok(r)
}

/// Whether `plan_dir`'s shards are committed: its `COMMITTED` names the content hash of a
/// store that is still at `store`.
fn committed(store: &Path, plan_dir: &Path) -> Result<bool> {
    let Ok(hash) = fs::read_to_string(plan_dir.join(COMMITTED_FILE)) else {
        return Ok(false);
    };
    Ok(Store::open(store).is_ok_and(|s| s.manifest().content_hash == hash.trim()))
}

/// Which shards of a plan are staged.
#[derive(Clone, Debug, Serialize)]
pub struct ShardStatus {
    /// The plan directory.
    pub staging: PathBuf,
    /// Shard count of the plan.
    pub count: usize,
    /// Finished shard numbers.
    pub done: Vec<usize>,
    /// Missing shard numbers.
    pub missing: Vec<usize>,
}

/// The single plan staged for `store`.
fn only_plan(store: &Path) -> Result<PathBuf> {
    let root = staging_dir(store);
    let mut plans = Vec::new();
    if let Ok(rd) = fs::read_dir(&root) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if e.path().is_dir() && !name.starts_with('.') {
                plans.push(e.path());
            }
        }
    }
    plans.sort();
    match plans.len() {
        0 => Err(shard_err(&root, "no shards are staged for this store")),
        1 => Ok(plans.remove(0)),
        _ => Err(shard_err(
            &root,
            format!(
                "shards of {} different plans are staged ({}): the shards were run with \
                 different sources, shard counts or settings; remove the plans that are not \
                 wanted",
                plans.len(),
                plans
                    .iter()
                    .map(|p| p
                        .file_name()
                        .unwrap_or_default()
                        .to_string_lossy()
                        .into_owned())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// The finished shards of the plan at `plan_dir`.
fn staged(plan_dir: PathBuf) -> Result<(PathBuf, Vec<ShardRecord>, ShardStatus)> {
    let mut recs: Vec<ShardRecord> = Vec::new();
    let mut dirs: Vec<PathBuf> = fs::read_dir(&plan_dir)
        .map_err(|e| Error::io(&plan_dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("shard-"))
                && p.join(SHARD_FILE).is_file()
        })
        .collect();
    dirs.sort();
    for d in dirs {
        recs.push(read_record(&d)?);
    }
    let plan = plan_dir
        .file_name()
        .unwrap_or_default()
        .to_string_lossy()
        .into_owned();
    let (recs, status) = set_status(&plan_dir, &plan, recs)?;
    Ok((plan_dir, recs, status))
}

/// Checks that the finished shards `recs` of plan `plan` (staged at `staging`) belong to it and
/// to one shard count; sorts them and says which are missing.
fn set_status(
    staging: &Path,
    plan: &str,
    mut recs: Vec<ShardRecord>,
) -> Result<(Vec<ShardRecord>, ShardStatus)> {
    let plan_dir = staging;
    let count = recs.first().map_or(0, |r| r.shard.count);
    for r in &recs {
        if r.plan != plan || r.shard.count != count {
            return Err(shard_err(
                plan_dir,
                format!(
                    "shard {} belongs to plan {} of {} shards, not {plan} of {count}",
                    r.shard, r.plan, r.shard.count
                ),
            ));
        }
    }
    recs.sort_by_key(|r| r.shard.index);
    let done: Vec<usize> = recs.iter().map(|r| r.shard.index).collect();
    let missing = (0..count).filter(|i| !done.contains(i)).collect();
    let status = ShardStatus {
        staging: plan_dir.to_path_buf(),
        count,
        done,
        missing,
    };
    Ok((recs, status))
}

/// The staged shards of `store`'s single plan (`ptpdata commit --status`).
pub fn shard_status(store: &Path) -> Result<ShardStatus> {
    #[cfg(feature = "object-store")]
    if crate::is_remote(store) {
        return remote::status(store, None);
    }
    staged(only_plan(store)?).map(|(_, _, s)| s)
}

/// The staged shards of plan `plan` of `store` (a shard's own set, whatever else is staged).
pub fn plan_status(store: &Path, plan: &str) -> Result<ShardStatus> {
    #[cfg(feature = "object-store")]
    if crate::is_remote(store) {
        return remote::status(store, Some(plan));
    }
    staged(staging_dir(store).join(plan)).map(|(_, _, s)| s)
}

/// What [`commit_shards`] did.
#[derive(Debug)]
pub struct CommitReport {
    /// The store's manifest.
    pub manifest: Manifest,
    /// Shards merged.
    pub shards: usize,
    /// False when an earlier commit of the same shards had already put the store in place.
    pub committed_now: bool,
}

/// Merges the staged shards of `store` into one new store version (a new store: sharded
/// appends are not supported), in episode order; refuses a partial set, naming what is missing.
pub fn commit_shards(store: &Path, options: WriterOptions) -> Result<CommitReport> {
    #[cfg(feature = "object-store")]
    if crate::is_remote(store) {
        return remote::commit(store, None, options);
    }
    commit_staged(store, only_plan(store)?, options)
}

/// [`commit_shards`] of plan `plan` (the shard that completes its set commits it).
pub fn commit_plan(store: &Path, plan: &str, options: WriterOptions) -> Result<CommitReport> {
    #[cfg(feature = "object-store")]
    if crate::is_remote(store) {
        return remote::commit(store, Some(plan), options);
    }
    commit_staged(store, staging_dir(store).join(plan), options)
}

/// Refuses a partial or inconsistent set of shards, naming what is missing or differs.
fn check_complete(plan_dir: &Path, recs: &[ShardRecord], status: &ShardStatus) -> Result<()> {
    if recs.is_empty() {
        return Err(shard_err(plan_dir, "no shard has finished yet"));
    }
    if !status.missing.is_empty() {
        return Err(shard_err(
            plan_dir,
            format!(
                "{} of {} shards are staged; missing shard(s) {} — run them (`--shard I/{}`), \
                 then commit again",
                status.done.len(),
                status.count,
                shard_list(&status.missing),
                status.count
            ),
        ));
    }
    let first = &recs[0];
    for r in &recs[1..] {
        if r.features != first.features {
            return Err(shard_err(
                plan_dir,
                format!("shard {} has other features than shard 0", r.shard),
            ));
        }
        if r.meta.sources != first.meta.sources {
            return Err(shard_err(
                plan_dir,
                format!(
                    "shard {} read other source files (or the same files with other contents) \
                     than shard 0: the source changed while the shards ran; remove {} and run \
                     them again",
                    r.shard,
                    plan_dir.display()
                ),
            ));
        }
    }
    Ok(())
}

/// Whether the store `manifest` holds exactly the frame parts `files` (an earlier commit of
/// these shards).
fn same_frames(manifest: &Manifest, files: &[FileEntry]) -> bool {
    let mut have: Vec<&FileEntry> = manifest
        .files
        .iter()
        .filter(|f| f.path.starts_with(FRAMES_DIR))
        .collect();
    have.sort_by(|a, b| a.path.cmp(&b.path));
    let mut want: Vec<&FileEntry> = files.iter().collect();
    want.sort_by(|a, b| a.path.cmp(&b.path));
    have == want
}

fn commit_staged(store: &Path, plan_dir: PathBuf, options: WriterOptions) -> Result<CommitReport> {
    let (plan_dir, recs, status) = staged(plan_dir)?;
    if committed(store, &plan_dir)? {
        return Ok(CommitReport {
            manifest: Store::open(store)?.manifest().clone(),
            shards: 0,
            committed_now: false,
        });
    }
    check_complete(&plan_dir, &recs, &status)?;
    let first = &recs[0];
    let files: Vec<FileEntry> = recs
        .iter()
        .flat_map(|r| r.parts.iter().map(|p| p.file.clone()))
        .collect();
    // An earlier commit of these shards that was killed before it cleaned up.
    if let Ok(s) = Store::open(store) {
        if same_frames(s.manifest(), &files) {
            let manifest = s.manifest().clone();
            finish_commit(&plan_dir, &manifest)?;
            return Ok(CommitReport {
                manifest,
                shards: recs.len(),
                committed_now: false,
            });
        }
    }

    let writer = StoreWriter::create(store, first.features.clone(), WriteMode::CreateNew, options)?;
    let outputs = merged_outputs(&plan_dir, &recs, |r, p, lowdim, stats| {
        let rel = part_path(p.index);
        let src = plan_dir.join(r.shard.dir_name()).join(&rel);
        let len = fs::metadata(&src).map_err(|e| Error::io(&src, e))?.len();
        if len != p.file.bytes {
            return Err(Error::Corrupt {
                file: src.display().to_string(),
                what: format!("{len} bytes, shard.json says {}", p.file.bytes),
            });
        }
        crate::reader::part_column_values(&src, &rel, &first.features, lowdim, &mut |i, v| {
            stats.feed_values(i, v)
        })?;
        writer.adopt_part(&src, p.index)
    })?;
    let manifest = writer.commit(outputs, first.meta.clone())?;
    finish_commit(&plan_dir, &manifest)?;
    Ok(CommitReport {
        manifest,
        shards: recs.len(),
        committed_now: true,
    })
}

/// The parts of `recs` as the store writer's outputs, in order, with every shard's statistics
/// merged into the first: `visit(record, part, low-dim features, stats)` checks a part, feeds
/// the quantile samples of its low-dim columns (the per-episode moments and image histograms
/// come with the records) and, for a local commit, adopts it.
fn merged_outputs(
    plan_dir: &Path,
    recs: &[ShardRecord],
    mut visit: impl FnMut(&ShardRecord, &ShardPart, &[usize], &mut StatsBuilder) -> Result<()>,
) -> Result<Vec<PartOutput>> {
    let features = &recs[0].features;
    let lowdim: Vec<usize> = (0..features.len())
        .filter(|&i| !features[i].is_image())
        .collect();
    let mut stats = StatsBuilder::new(features);
    let mut outputs = Vec::new();
    for r in recs {
        stats.seed_from(&r.stats);
        for p in &r.parts {
            visit(r, p, &lowdim, &mut stats)?;
            outputs.push(PartOutput {
                index: p.index,
                file: p.file.clone(),
                episodes: p.episodes.clone(),
                stats: StatsBuilder::new(features),
            });
        }
    }
    // the merged statistics go in once (commit merges every part's builder)
    match outputs.first_mut() {
        Some(o) => o.stats = stats,
        None => return Err(shard_err(plan_dir, "the shards hold no episodes")),
    }
    Ok(outputs)
}

/// Marks the plan committed, then removes its shard directories.
fn finish_commit(plan_dir: &Path, manifest: &Manifest) -> Result<()> {
    let p = plan_dir.join(COMMITTED_FILE);
    write_synced(&p, manifest.content_hash.as_bytes()).map_err(|e| Error::io(&p, e))?;
    fsync_dir(plan_dir).map_err(|e| Error::io(plan_dir, e))?;
    if let Ok(rd) = fs::read_dir(plan_dir) {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with("shard-") {
                let _ = fs::remove_dir_all(e.path());
            }
        }
    }
    Ok(())
}
