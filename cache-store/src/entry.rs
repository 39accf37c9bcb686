//! The on-disk layout of cache entries, and the operations on them: open, list, verify, gc.
//!
//! An entry is complete exactly when `cache/<key>/manifest.json` exists: the builder assembles it
//! in `cache/.building-<key>/` and renames the whole directory into place after the manifest has
//! been fsynced. Everything else under `cache/` is either a staging directory (resumable; `list`
//! shows it, `gc` removes it when no process holds its lock) or a lock file.

use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};

use ptpdata_schemas::fsutil::{fsync_dir, hash_file};
use ptpdata_schemas::Store;
use serde::{Deserialize, Serialize};

use crate::encoder::EncoderInfo;
use crate::spec::{EmbeddingDtype, Preprocessing};
use crate::{cache_dir, Error, Result};

/// `format` of a cache manifest.
pub const CACHE_FORMAT: &str = "ptpdata-cache";
/// Current layout version.
pub const CACHE_FORMAT_VERSION: u32 = 1;
/// The manifest, written last.
pub const MANIFEST: &str = "manifest.json";
/// The raw, memory-mappable copy of all rows.
pub const RAW_FILE: &str = "embeddings.bin";
/// Folder of the Parquet shards.
pub const SHARDS_DIR: &str = "shards";

/// One shard: the embeddings of one row group of one store part.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// Path inside the entry.
    pub path: String,
    /// Store part number.
    pub part: u32,
    /// blake3 of that part file (what makes a shard reusable after `--append`).
    pub part_blake3: String,
    /// Row group inside the part.
    pub row_group: u32,
    /// First episode of the row group.
    pub first_episode: u64,
    /// Episodes in it.
    pub episodes: u64,
    /// First global row.
    pub from_row: u64,
    /// Frames (rows) in it.
    pub rows: u64,
    /// Size in bytes.
    pub bytes: u64,
    /// blake3 of the file.
    pub blake3: String,
}

/// A file with its size and hash.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileRef {
    /// Path inside the entry.
    pub path: String,
    /// Size in bytes.
    pub bytes: u64,
    /// blake3.
    pub blake3: String,
}

/// What the store looked like when the entry was built.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoreRef {
    /// Dataset name.
    pub dataset_name: String,
    /// Content hash.
    pub content_hash: String,
    /// Store version.
    pub version: u64,
    /// Episodes.
    pub num_episodes: u64,
    /// Frames.
    pub num_frames: u64,
}

/// How the entry came to be.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BuildInfo {
    /// Frames run through the encoder by the build that completed it.
    pub encoded_frames: u64,
    /// Frames taken from shards of older entries (hard links).
    pub reused_frames: u64,
    /// Frames from shards that an interrupted earlier run of the same build had written.
    pub resumed_frames: u64,
    /// Seconds of the completing run.
    pub seconds: f64,
    /// Device it ran on.
    pub device: String,
    /// Batch size.
    pub batch: usize,
}

/// `cache/<key>/manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// Always [`CACHE_FORMAT`].
    pub format: String,
    /// Layout version.
    pub format_version: u32,
    /// The key (also the directory name).
    pub key: String,
    /// `complete` (the only state a manifest is written in).
    pub status: String,
    /// The encoder.
    pub encoder: EncoderInfo,
    /// The preprocessing hashed into the key.
    pub preprocessing: Preprocessing,
    /// blake3 of the canonical preprocessing JSON (to find reusable shards quickly).
    pub preprocessing_blake3: String,
    /// Width of an embedding row.
    pub embedding_dim: usize,
    /// Storage dtype.
    pub dtype: EmbeddingDtype,
    /// The store it covers.
    pub store: StoreRef,
    /// Episodes covered.
    pub episodes: u64,
    /// Frames covered.
    pub frames: u64,
    /// Shards in row order.
    pub shards: Vec<ShardEntry>,
    /// The raw copy.
    pub raw: FileRef,
    /// The build.
    pub build: BuildInfo,
    /// RFC 3339.
    pub created_at: String,
    /// Version of ptpdata that wrote it.
    pub ptpdata_version: String,
}

/// A complete entry.
#[derive(Clone, Debug)]
pub struct CacheEntry {
    /// Its directory.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: CacheManifest,
}

impl CacheEntry {
    /// Reads the entry in `dir`.
    pub fn read(dir: &Path) -> Result<CacheEntry> {
        let p = dir.join(MANIFEST);
        let bytes = fs::read(&p).map_err(|e| Error::io(&p, e))?;
        let manifest: CacheManifest =
            serde_json::from_slice(&bytes).map_err(|e| Error::Corrupt {
                file: p.clone(),
                what: e.to_string(),
            })?;
        if manifest.format != CACHE_FORMAT || manifest.format_version > CACHE_FORMAT_VERSION {
            return Err(Error::Corrupt {
                file: p,
                what: format!(
                    "format {:?} version {} (this ptpdata reads {CACHE_FORMAT} ≤ {CACHE_FORMAT_VERSION})",
                    manifest.format, manifest.format_version
                ),
            });
        }
        Ok(CacheEntry {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    /// The entry of `store` whose key is `key` or starts with it.
    pub fn open(store: &Store, key: &str) -> Result<CacheEntry> {
        let entries = complete_entries(&crate::cache_root(store)?)?;
        let matches: Vec<&CacheEntry> = entries
            .iter()
            .filter(|e| e.manifest.key.starts_with(key) && !key.is_empty())
            .collect();
        match matches.len() {
            1 => Ok(matches[0].clone()),
            0 => Err(Error::NoEntry {
                key: key.to_string(),
                store: store.root().to_path_buf(),
                available: entries.iter().map(|e| e.manifest.key.clone()).collect(),
            }),
            _ => Err(Error::Ambiguous {
                key: key.to_string(),
                matches: matches.iter().map(|e| e.manifest.key.clone()).collect(),
            }),
        }
    }

    /// Fails with [`Error::Stale`] unless the entry was built from the store's current contents.
    pub fn check_current(&self, store: &Store) -> Result<()> {
        let now = &store.manifest().content_hash;
        if &self.manifest.store.content_hash != now {
            return Err(Error::Stale {
                key: self.manifest.key.clone(),
                entry_hash: self.manifest.store.content_hash.clone(),
                store_hash: now.clone(),
            });
        }
        Ok(())
    }

    /// Bytes on disk (shards + raw + manifest).
    pub fn bytes(&self) -> u64 {
        self.manifest.shards.iter().map(|s| s.bytes).sum::<u64>()
            + self.manifest.raw.bytes
            + fs::metadata(self.dir.join(MANIFEST))
                .map(|m| m.len())
                .unwrap_or(0)
    }
}

/// All complete entries under `STORE/cache/`, sorted by creation time.
pub fn complete_entries(store_root: &Path) -> Result<Vec<CacheEntry>> {
    local_only(store_root)?;
    let dir = cache_dir(store_root);
    let mut out = Vec::new();
    let rd = match fs::read_dir(&dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(Error::io(&dir, e)),
    };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || !e.path().join(MANIFEST).is_file() {
            continue;
        }
        out.push(CacheEntry::read(&e.path())?);
    }
    out.sort_by(|a, b| {
        (&a.manifest.created_at, &a.manifest.key).cmp(&(&b.manifest.created_at, &b.manifest.key))
    });
    Ok(out)
}

/// Entries are found under a local root: a store on object storage is read through its mirror
/// ([`crate::cache_root`]), never by making a local folder called `s3:`.
pub(crate) fn local_only(store_root: &Path) -> Result<()> {
    if ptpdata_schemas::is_remote(store_root) {
        return Err(Error::Store(ptpdata_schemas::Error::Remote {
            url: store_root.display().to_string(),
            what: "caches of a store on object storage live in its local mirror (ptpdata_cache_store::cache_root)".into(),
        }));
    }
    Ok(())
}

/// Staging directory of a key.
pub fn staging_dir(store_root: &Path, key: &str) -> PathBuf {
    cache_dir(store_root).join(format!(".building-{key}"))
}

/// Lock file of a key.
pub fn lock_path(store_root: &Path, key: &str) -> PathBuf {
    cache_dir(store_root).join(format!(".lock-{key}"))
}

/// An exclusive, non-blocking `flock` on a key's lock file, released when dropped (or when the
/// process dies — which is what makes a killed build resumable by the next run).
pub struct KeyLock {
    _file: fs::File,
}

impl KeyLock {
    /// Takes the lock, or `None` if another process holds it.
    pub fn try_take(path: &Path) -> Result<Option<KeyLock>> {
        Self::take(path, libc::LOCK_EX | libc::LOCK_NB)
    }

    /// Takes the lock shared (the builders of a sharded build hold it together, which keeps a
    /// whole build and `cache gc` out), or `None` if a process holds it exclusively.
    pub fn try_take_shared(path: &Path) -> Result<Option<KeyLock>> {
        Self::take(path, libc::LOCK_SH | libc::LOCK_NB)
    }

    /// Takes the lock exclusively, waiting for its holders.
    pub fn take_blocking(path: &Path) -> Result<KeyLock> {
        Self::take(path, libc::LOCK_EX)
            .and_then(|l| l.ok_or_else(|| Error::io(path, std::io::Error::other("flock failed"))))
    }

    fn take(path: &Path, op: i32) -> Result<Option<KeyLock>> {
        use std::os::fd::AsRawFd;
        if let Some(d) = path.parent() {
            fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
        }
        let f = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        // SAFETY: flock on a file descriptor we own.
        let rc = unsafe { libc::flock(f.as_raw_fd(), op) };
        Ok((rc == 0).then_some(KeyLock { _file: f }))
    }
}

/// Whether some process holds the `flock` on `path` (without creating the file).
fn lock_held(path: &Path) -> bool {
    use std::os::fd::AsRawFd;
    let Ok(f) = fs::OpenOptions::new().read(true).open(path) else {
        return false;
    };
    // SAFETY: flock on a file descriptor we own; a shared lock taken here is dropped with `f`.
    unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) != 0 }
}

/// One row of `cache list`.
#[derive(Clone, Debug, Serialize)]
pub struct EntryListing {
    /// The key.
    pub key: String,
    /// `complete`, `stale` (built for other store contents), `building` (a staging directory whose
    /// build is running) or `interrupted` (a killed build's staging directory, resumable).
    pub status: String,
    /// Encoder kind.
    pub encoder_kind: String,
    /// Checkpoint path, if any.
    pub encoder_path: Option<PathBuf>,
    /// What the encoder is, in a word: its checkpoint path, or where its spec came from for an
    /// encoder without a file (`python: mymodule.Encoder` for a `ptpdata.torch.build_cache`
    /// module, `command line` for `identity`), with the checkpoint hash's first 12 digits.
    pub encoder: String,
    /// Where the input spec came from (the encoder manifest's `spec_source`).
    pub spec_source: String,
    /// blake3 of the checkpoint (of the module's weights and architecture for a Python one).
    pub checkpoint_blake3: String,
    /// Embedding width.
    pub embedding_dim: usize,
    /// Storage dtype.
    pub dtype: Option<EmbeddingDtype>,
    /// Frames covered (for `building`: frames in finished shards).
    pub frames: u64,
    /// Bytes on disk.
    pub bytes: u64,
    /// When it was created.
    pub created_at: String,
}

/// [`EntryListing::encoder`]: the checkpoint's path, or for a file-less encoder where its spec came
/// from, then the checkpoint hash's first 12 digits.
fn describe_encoder(e: &crate::encoder::EncoderInfo) -> String {
    let what = match &e.path {
        Some(p) => p.display().to_string(),
        None => e.spec_source.clone(),
    };
    let hash: String = e.checkpoint_blake3.chars().take(12).collect();
    if hash.is_empty() {
        what
    } else {
        format!("{what} ({hash})")
    }
}

/// Lists the entries (and staging directories) of a store.
pub fn list(store: &Store) -> Result<Vec<EntryListing>> {
    let root = crate::cache_root(store)?;
    let mut out: Vec<EntryListing> = complete_entries(&root)?
        .into_iter()
        .map(|e| {
            let stale = e.check_current(store).is_err();
            EntryListing {
                key: e.manifest.key.clone(),
                status: if stale { "stale" } else { "complete" }.into(),
                encoder_kind: e.manifest.encoder.kind.clone(),
                encoder_path: e.manifest.encoder.path.clone(),
                encoder: describe_encoder(&e.manifest.encoder),
                spec_source: e.manifest.encoder.spec_source.clone(),
                checkpoint_blake3: e.manifest.encoder.checkpoint_blake3.clone(),
                embedding_dim: e.manifest.embedding_dim,
                dtype: Some(e.manifest.dtype),
                frames: e.manifest.frames,
                bytes: e.bytes(),
                created_at: e.manifest.created_at.clone(),
            }
        })
        .collect();
    for (key, dir) in staging_dirs(&root) {
        let (mut frames, mut bytes) = (0, 0);
        let info: Option<crate::builder::StagingInfo> = fs::read(dir.join("building.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        if let Ok(rd) = fs::read_dir(dir.join(SHARDS_DIR)) {
            for s in rd.flatten() {
                let n = s.file_name().to_string_lossy().into_owned();
                if let (Some(i), true) = (&info, n.ends_with(".parquet")) {
                    frames += i.shard_rows.get(&n).copied().unwrap_or(0);
                }
                bytes += s.metadata().map(|m| m.len()).unwrap_or(0);
            }
        }
        // A staging directory whose lock nobody holds is a killed build, resumable by the next
        // `ptpdata cache` with the same encoder.
        let building = lock_held(&lock_path(&root, &key));
        out.push(EntryListing {
            status: if building { "building" } else { "interrupted" }.into(),
            key,
            encoder_kind: info
                .as_ref()
                .map(|i| i.encoder.kind.clone())
                .unwrap_or_default(),
            encoder_path: info.as_ref().and_then(|i| i.encoder.path.clone()),
            encoder: info
                .as_ref()
                .map(|i| describe_encoder(&i.encoder))
                .unwrap_or_default(),
            spec_source: info
                .as_ref()
                .map(|i| i.encoder.spec_source.clone())
                .unwrap_or_default(),
            checkpoint_blake3: info
                .as_ref()
                .map(|i| i.encoder.checkpoint_blake3.clone())
                .unwrap_or_default(),
            embedding_dim: info.as_ref().map(|i| i.embedding_dim).unwrap_or(0),
            dtype: info.as_ref().map(|i| i.preprocessing.dtype),
            frames,
            bytes,
            created_at: info.map(|i| i.started_at).unwrap_or_default(),
        });
    }
    Ok(out)
}

fn staging_dirs(store_root: &Path) -> Vec<(String, PathBuf)> {
    let mut v: Vec<(String, PathBuf)> = fs::read_dir(cache_dir(store_root))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.strip_prefix(".building-")
                .map(|k| (k.to_string(), e.path()))
        })
        .collect();
    v.sort();
    v
}

/// What `cache verify` found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct VerifyReport {
    /// Key of the entry.
    pub key: String,
    /// Files hashed.
    pub files_checked: usize,
    /// Frames covered.
    pub frames: u64,
    /// Whether the store still has the contents the entry was built from.
    pub current: bool,
    /// Everything wrong, one line each.
    pub problems: Vec<String>,
}

impl VerifyReport {
    /// No problems.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Recomputes every hash of `entry` and checks that its shards cover the store's episodes and
/// frames, in order, with rows that match the episode table.
pub fn verify(store: &Store, entry: &CacheEntry) -> VerifyReport {
    verify_with_progress(store, entry, &ptpdata_schemas::NoProgress)
}

/// [`verify`], reporting the bytes hashed (every shard and the raw file, once).
pub fn verify_with_progress(
    store: &Store,
    entry: &CacheEntry,
    progress: &dyn ptpdata_schemas::ByteProgress,
) -> VerifyReport {
    let m = &entry.manifest;
    progress.start(m.shards.iter().map(|s| s.bytes).sum::<u64>() + m.raw.bytes);
    let mut r = VerifyReport {
        key: m.key.clone(),
        frames: m.frames,
        current: entry.check_current(store).is_ok(),
        ..Default::default()
    };
    let check = |path: &str, bytes: u64, blake3: &str, r: &mut VerifyReport| {
        let hashed = hash_file(&entry.dir.join(path));
        progress.advance(bytes);
        match hashed {
            Ok((h, n)) => {
                r.files_checked += 1;
                if n != bytes {
                    r.problems
                        .push(format!("{path}: size is {n} bytes, manifest says {bytes}"));
                } else if h != blake3 {
                    r.problems
                        .push(format!("{path}: blake3 is {h}, manifest says {blake3}"));
                }
            }
            Err(e) => r.problems.push(format!("{path}: cannot read: {e}")),
        }
    };
    for s in &m.shards {
        check(&s.path, s.bytes, &s.blake3, &mut r);
    }
    check(&m.raw.path, m.raw.bytes, &m.raw.blake3, &mut r);
    let want_raw = m.frames * (m.embedding_dim * m.dtype.size()) as u64;
    if m.raw.bytes != want_raw {
        r.problems.push(format!(
            "{}: {} bytes for {} frames of {} {} values (expected {want_raw})",
            m.raw.path,
            m.raw.bytes,
            m.frames,
            m.embedding_dim,
            m.dtype.name()
        ));
    }
    if !r.current {
        r.problems.push(format!(
            "stale: built for store content {}, the store now has {} (rebuild with `ptpdata cache`)",
            m.store.content_hash,
            store.manifest().content_hash
        ));
        return r;
    }
    // coverage: shards in row order, one per row group, rows and episodes as in the store
    let groups = crate::builder::row_groups(store);
    if groups.len() != m.shards.len() {
        r.problems.push(format!(
            "{} shards for the store's {} row groups",
            m.shards.len(),
            groups.len()
        ));
    }
    for (s, g) in m.shards.iter().zip(&groups) {
        if (
            s.part,
            s.row_group,
            s.first_episode,
            s.episodes,
            s.from_row,
            s.rows,
        ) != (
            g.part,
            g.row_group,
            g.first_episode,
            g.episodes,
            g.from_row,
            g.rows,
        ) {
            r.problems.push(format!(
                "{}: covers part {} row group {} episodes {}+{} rows {}+{}, the store has part {} row group {} episodes {}+{} rows {}+{}",
                s.path, s.part, s.row_group, s.first_episode, s.episodes, s.from_row, s.rows,
                g.part, g.row_group, g.first_episode, g.episodes, g.from_row, g.rows
            ));
        }
        match crate::frames::read_shard(&entry.dir.join(&s.path), m.embedding_dim) {
            Ok(sh) => {
                if sh.episode_index.len() as u64 != s.rows {
                    r.problems.push(format!(
                        "{}: {} rows, manifest says {}",
                        s.path,
                        sh.episode_index.len(),
                        s.rows
                    ));
                    continue;
                }
                let eps = &store.episodes()[s.first_episode as usize..][..s.episodes as usize];
                let mut k = 0usize;
                'ep: for e in eps {
                    for t in 0..e.length as i64 {
                        if sh.episode_index[k] != e.episode_index as i64 || sh.frame_index[k] != t {
                            r.problems.push(format!(
                                "{}: row {k} is (episode {}, frame {}), expected ({}, {t})",
                                s.path, sh.episode_index[k], sh.frame_index[k], e.episode_index
                            ));
                            break 'ep;
                        }
                        k += 1;
                    }
                }
            }
            Err(e) => r.problems.push(format!("{}: {e}", s.path)),
        }
    }
    let covered: u64 = m.shards.iter().map(|s| s.rows).sum();
    if covered != store.manifest().num_frames || m.frames != covered {
        r.problems.push(format!(
            "shards cover {covered} frames, the manifest says {}, the store has {}",
            m.frames,
            store.manifest().num_frames
        ));
    }
    r
}

/// What `cache gc` removed (or would remove).
#[derive(Clone, Debug, Default, Serialize)]
pub struct GcReport {
    /// Keys of the complete entries removed.
    pub removed: Vec<String>,
    /// Staging directories removed (interrupted builds).
    pub removed_staging: Vec<String>,
    /// Keys kept.
    pub kept: Vec<String>,
    /// Bytes freed (hard-linked shards shared with a kept entry count as not freed).
    pub bytes_freed: u64,
}

/// Removes entries: with `keep` empty, the stale ones (built for other store contents); with
/// `keep` given, every entry whose key does not start with one of them. Staging directories of
/// builds that no process is running are removed too. `dry_run` only reports.
pub fn gc(store: &Store, keep: &[String], dry_run: bool) -> Result<GcReport> {
    let mut r = GcReport::default();
    let root = crate::cache_root(store)?;
    let entries = complete_entries(&root)?;
    for k in keep {
        if !entries
            .iter()
            .any(|e| e.manifest.key.starts_with(k.as_str()))
        {
            return Err(Error::NoEntry {
                key: k.clone(),
                store: store.root().to_path_buf(),
                available: entries.iter().map(|e| e.manifest.key.clone()).collect(),
            });
        }
    }
    let (mut gone, mut kept): (Vec<&CacheEntry>, Vec<&CacheEntry>) = (Vec::new(), Vec::new());
    for e in &entries {
        let remove = if keep.is_empty() {
            e.check_current(store).is_err()
        } else {
            !keep.iter().any(|k| e.manifest.key.starts_with(k.as_str()))
        };
        if remove {
            gone.push(e)
        } else {
            kept.push(e)
        }
    }
    let kept_inodes: BTreeSet<(u64, u64)> = kept
        .iter()
        .flat_map(|e| entry_files(e))
        .filter_map(|p| inode(&p))
        .collect();
    for e in gone {
        r.bytes_freed += entry_files(e)
            .iter()
            .filter(|p| inode(p).is_some_and(|i| !kept_inodes.contains(&i)))
            .filter_map(|p| fs::metadata(p).ok())
            .map(|m| m.len())
            .sum::<u64>();
        if !dry_run {
            remove_entry_dir(&e.dir)?;
        }
        r.removed.push(e.manifest.key.clone());
    }
    r.kept = kept.iter().map(|e| e.manifest.key.clone()).collect();
    for (key, dir) in staging_dirs(&root) {
        let lock = lock_path(&root, &key);
        let Some(_held) = KeyLock::try_take(&lock)? else {
            continue; // a build is running
        };
        r.bytes_freed += dir_bytes(&dir);
        if !dry_run {
            fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            let _ = fs::remove_file(&lock);
        }
        r.removed_staging.push(key);
    }
    // directories a killed gc had renamed aside but not yet deleted
    for e in fs::read_dir(cache_dir(&root))
        .into_iter()
        .flatten()
        .flatten()
    {
        if e.file_name().to_string_lossy().starts_with(".removing-") {
            r.bytes_freed += dir_bytes(&e.path());
            if !dry_run {
                fs::remove_dir_all(e.path()).map_err(|err| Error::io(&e.path(), err))?;
            }
        }
    }
    if !dry_run {
        let d = cache_dir(&root);
        if d.is_dir() {
            fsync_dir(&d).map_err(|e| Error::io(&d, e))?;
        }
    }
    Ok(r)
}

/// Removes an entry so that no reader sees it half-deleted: first renamed aside (one step: the
/// entry is gone), then deleted.
fn remove_entry_dir(dir: &Path) -> Result<()> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let aside = dir.with_file_name(format!(".removing-{name}-{}", std::process::id()));
    fs::rename(dir, &aside).map_err(|e| Error::io(dir, e))?;
    fs::remove_dir_all(&aside).map_err(|e| Error::io(&aside, e))
}

fn entry_files(e: &CacheEntry) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = e
        .manifest
        .shards
        .iter()
        .map(|s| e.dir.join(&s.path))
        .collect();
    v.push(e.dir.join(&e.manifest.raw.path));
    v.push(e.dir.join(MANIFEST));
    v
}

fn inode(p: &Path) -> Option<(u64, u64)> {
    use std::os::unix::fs::MetadataExt;
    fs::metadata(p).ok().map(|m| (m.dev(), m.ino()))
}

fn dir_bytes(d: &Path) -> u64 {
    let mut n = 0;
    for e in fs::read_dir(d).into_iter().flatten().flatten() {
        match e.metadata() {
            Ok(m) if m.is_dir() => n += dir_bytes(&e.path()),
            Ok(m) => n += m.len(),
            Err(_) => {}
        }
    }
    n
}
