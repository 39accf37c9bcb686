//! Writing a store: [`StoreWriter`] owns the temporary directory and the commit; [`PartWriter`]
//! writes one `frames/part-NNNNN.parquet`.
//!
//! Parts are independent files, so several threads can each fill their own part at full speed
//! (Parquet encoding and zstd are single-threaded per file); the commit then stitches the episode
//! records into global row ranges, merges statistics in episode order, hashes, and writes the
//! manifest last.
//!
//! Lifecycle:
//! 1. [`StoreWriter::create`] checks the target against the [`WriteMode`] and prepares the
//!    temporary directory (for `Append`, hard-links the existing parts into it);
//! 2. [`StoreWriter::part_writer`] → [`PartWriter::write_episode`]… → [`PartWriter::finish`];
//! 3. [`StoreWriter::commit`] with every [`PartOutput`] → the [`Manifest`] of the new version.
//!
//! Dropping the writer before `commit` removes the temporary directory.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::episodes::{write_episodes, EpisodeRecord};
use crate::feature::Feature;
use crate::fsutil::{
    fsync_dir, rename_noreplace, resolve_target, swap_into_place, write_synced, PathLock, TempDir,
};
use crate::manifest::*;
use crate::reader::Store;
use crate::stats::StatsBuilder;
use crate::{Error, Result};

/// Default bound on the raw (uncompressed) bytes of one row group. Row groups hold whole
/// episodes; one episode larger than this gets a row group of its own.
pub const DEFAULT_ROW_GROUP_BYTES: usize = 64 << 20;
/// Default bound on the raw bytes of one frame part.
pub const DEFAULT_PART_BYTES: usize = 256 << 20;
/// Default zstd level (pyarrow's default for zstd is 1 as well).
pub const DEFAULT_ZSTD_LEVEL: i32 = 1;
/// Schema-metadata key of the frame parts holding the store format version.
pub const META_FORMAT_VERSION: &str = "ptpdata.format_version";
/// Schema-metadata key of the frame parts holding the feature list as JSON.
pub const META_FEATURES: &str = "ptpdata.features";

/// What to do when the target already exists.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WriteMode {
    /// Refuse if the target exists.
    CreateNew,
    /// Replace the target atomically.
    Overwrite,
    /// Add episodes to the existing store (new version, same features required).
    Append,
}

/// Knobs of the writer.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// See [`DEFAULT_ROW_GROUP_BYTES`].
    pub row_group_bytes: usize,
    /// See [`DEFAULT_PART_BYTES`]; used by callers that plan parts.
    pub part_bytes: usize,
    /// zstd level of all Parquet files.
    pub zstd_level: i32,
    /// How long to wait for another writer of the same target to finish before giving up with
    /// [`Error::Busy`].
    pub lock_wait: std::time::Duration,
}

/// Default of [`WriterOptions::lock_wait`]: long enough for a concurrent append to finish.
pub const DEFAULT_LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(600);

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            row_group_bytes: DEFAULT_ROW_GROUP_BYTES,
            part_bytes: DEFAULT_PART_BYTES,
            zstd_level: DEFAULT_ZSTD_LEVEL,
            lock_wait: DEFAULT_LOCK_WAIT,
        }
    }
}

/// Dataset-level facts the source supplies at commit.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct DatasetMeta {
    /// Dataset name.
    pub dataset_name: String,
    /// Frames per second, if known.
    pub fps: Option<f64>,
    /// Environment metadata.
    pub env: serde_json::Value,
    /// The source files of this write (appended to the existing provenance on `Append`).
    pub sources: Vec<SourceInfo>,
    /// Whether non-finite floats were let through.
    pub allow_nonfinite: bool,
}

/// Writer properties shared by all store files: zstd, page-level statistics and page index,
/// dictionary encoding only where it pays (the index columns).
pub(crate) fn writer_properties(features: &[Feature], zstd_level: i32) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(zstd_level).unwrap_or_default(),
        ))
        .set_statistics_enabled(EnabledStatistics::Page)
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None)
        // Images are ~20-40 KB a value: check the page size often so pages stay near 1 MiB.
        .set_write_batch_size(64)
        // Small pages for low-dim columns, so that reading one episode out of a row group
        // decompresses little more than that episode (images reach the 1 MiB byte limit first).
        .set_data_page_row_count_limit(128)
        .set_dictionary_enabled(false)
        .set_column_dictionary_enabled(ColumnPath::from("episode_index"), true);
    for f in features {
        if f.is_image() {
            // Min/max of whole images are meaningless; keep the page index (offsets) only.
            b = b.set_column_statistics_enabled(
                ColumnPath::from(f.name.as_str()),
                EnabledStatistics::None,
            );
        }
    }
    b.build()
}

/// Arrow schema of a frame part for these features.
pub fn frames_schema(features: &[Feature]) -> SchemaRef {
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("timestamp", DataType::Float64, true),
    ];
    fields.extend(features.iter().map(Feature::arrow_field));
    let meta = std::collections::HashMap::from([
        (
            META_FORMAT_VERSION.to_string(),
            STORE_FORMAT_VERSION.to_string(),
        ),
        (
            META_FEATURES.to_string(),
            serde_json::to_string(features).expect("features serialize"),
        ),
    ]);
    Arc::new(Schema::new(fields).with_metadata(meta))
}

/// An existing store being appended to.
struct Base {
    manifest: Manifest,
    episodes: Vec<EpisodeRecord>,
    stats: StatsBuilder,
}

/// What was at the target when a write started; compared again at commit (compare-and-swap).
#[derive(Clone, Debug, PartialEq, Eq)]
enum TargetState {
    Absent,
    EmptyDir,
    /// A store, by the blake3 of its manifest's bytes.
    Store(String),
    /// Anything else (a non-empty directory without a manifest, a file).
    Other,
}

impl TargetState {
    fn observe(target: &Path) -> TargetState {
        match fs::symlink_metadata(target) {
            Err(_) => TargetState::Absent,
            Ok(m) if !m.is_dir() => TargetState::Other,
            Ok(_) => match fs::read(target.join(MANIFEST_FILE)) {
                Ok(b) => TargetState::Store(blake3::hash(&b).to_hex().to_string()),
                Err(_) => match fs::read_dir(target).map(|mut d| d.next().is_none()) {
                    Ok(true) => TargetState::EmptyDir,
                    _ => TargetState::Other,
                },
            },
        }
    }

    fn describe(&self) -> &'static str {
        match self {
            TargetState::Absent => "nothing",
            TargetState::EmptyDir => "an empty directory",
            TargetState::Store(_) => "a store",
            TargetState::Other => "a directory that is not a store",
        }
    }
}

/// Builds a new store version in a temporary directory and commits it atomically.
///
/// Holds the target's exclusive [`PathLock`] from [`StoreWriter::create`] to the end of
/// [`StoreWriter::commit`], so two writers of one store run one after the other (the second one
/// appends to the first one's version); the commit also checks that the target is still what the
/// writer read, so a writer that does not lock (or a directory made by hand) is never overwritten.
pub struct StoreWriter {
    target: PathBuf,
    tmp: TempDir,
    mode: WriteMode,
    features: Vec<Feature>,
    options: WriterOptions,
    base: Option<Base>,
    seen: TargetState,
    /// The version of the store an `--overwrite` replaces: the new one is the next (as on object
    /// storage), so versions only ever grow at one path.
    replaced_version: Option<u64>,
    _lock: PathLock,
}

impl StoreWriter {
    /// Prepares a write of `features` to `target` (a symlink is followed: the store it points to
    /// is written, the link stays).
    pub fn create(
        target: &Path,
        features: Vec<Feature>,
        mode: WriteMode,
        options: WriterOptions,
    ) -> Result<Self> {
        check_features(&features)?;
        let target = &resolve_target(target).map_err(|e| Error::io(target, e))?;
        let lock = match PathLock::exclusive(target, options.lock_wait)
            .map_err(|e| Error::io(&PathLock::lock_path(target), e))?
        {
            Ok(l) => l,
            Err(busy) => {
                return Err(Error::Busy {
                    path: target.to_path_buf(),
                    lock: busy.lock,
                    holder: busy.holder,
                    waited_s: busy.waited.as_secs_f64(),
                })
            }
        };
        let seen = TargetState::observe(target);
        let exists = seen != TargetState::Absent;
        if exists && mode == WriteMode::CreateNew {
            return Err(Error::Exists(target.to_path_buf()));
        }
        if seen == TargetState::Other {
            return Err(Error::NotAStore {
                path: target.to_path_buf(),
                why: "it exists, is not empty, and has no manifest.json; refusing to replace it"
                    .into(),
            });
        }
        if exists && is_mount_point(target) {
            // A new version is a new directory swapped into the store's place: the kernel
            // refuses to move a mount point (EBUSY), so say so before any work is done.
            return Err(Error::Unwritable {
                path: target.to_path_buf(),
                why: "is a mount point: a store is replaced by moving a new directory into its \
                      place, which cannot be done to a mount point; keep the store in a folder \
                      inside the mount"
                    .into(),
            });
        }
        let tmp = TempDir::beside(target).map_err(|e| Error::io(target, e))?;
        fs::create_dir(tmp.path().join(FRAMES_DIR)).map_err(|e| Error::io(tmp.path(), e))?;
        if exists {
            carry_caches(target, tmp.path())?;
        }
        let mut base = None;
        if mode == WriteMode::Append && matches!(seen, TargetState::Store(_)) {
            let old = Store::open(target)?;
            if old.manifest().features != features {
                return Err(Error::FeatureMismatch {
                    store: describe(&old.manifest().features),
                    new: describe(&features),
                });
            }
            for f in &old.manifest().files {
                if f.path.starts_with(FRAMES_DIR) {
                    let (src, dst) = (target.join(&f.path), tmp.path().join(&f.path));
                    if fs::hard_link(&src, &dst).is_err() {
                        fs::copy(&src, &dst).map_err(|e| Error::io(&src, e))?;
                    }
                }
            }
            let mut stats = StatsBuilder::new(&features);
            stats.seed_from(&old.stats()?);
            let lowdim: Vec<usize> = (0..features.len())
                .filter(|&i| !features[i].is_image())
                .collect();
            old.for_each_column_values(&lowdim, |i, v| stats.feed_values(i, v))?;
            base = Some(Base {
                manifest: old.manifest().clone(),
                episodes: old.episodes().to_vec(),
                stats,
            });
        }
        let replaced_version = match (&seen, mode) {
            (TargetState::Store(_), WriteMode::Overwrite) => fs::read(target.join(MANIFEST_FILE))
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .and_then(|m| m.get("version").and_then(|v| v.as_u64())),
            _ => None,
        };
        Ok(StoreWriter {
            target: target.to_path_buf(),
            tmp,
            mode,
            features,
            options,
            base,
            seen,
            replaced_version,
            _lock: lock,
        })
    }

    /// The dataset name of the store being appended to, if any: an append keeps it unless a new
    /// name is asked for.
    pub fn base_dataset_name(&self) -> Option<&str> {
        self.base.as_ref().map(|b| b.manifest.dataset_name.as_str())
    }

    /// The features being written.
    pub fn features(&self) -> &[Feature] {
        &self.features
    }

    /// Options in force.
    pub fn options(&self) -> &WriterOptions {
        &self.options
    }

    /// Index of the first new episode (non-zero when appending).
    pub fn first_episode_index(&self) -> u64 {
        self.base.as_ref().map_or(0, |b| b.manifest.num_episodes)
    }

    /// Index of the first new frame part (after the existing ones when appending).
    pub fn first_part_index(&self) -> usize {
        self.base.as_ref().map_or(0, |b| {
            b.episodes
                .iter()
                .map(|e| e.part as usize + 1)
                .max()
                .unwrap_or(0)
        })
    }

    /// A writer for frame part `index` (see [`StoreWriter::first_part_index`]).
    pub fn part_writer(&self, index: usize) -> Result<crate::part::PartWriter> {
        crate::part::PartWriter::create(self.tmp.path(), index, &self.features, &self.options)
    }

    /// Takes the finished frame part at `src` (a staged shard's) as part `index` of this
    /// version: hard-linked (copied across file systems), never modified.
    pub fn adopt_part(&self, src: &Path, index: usize) -> Result<()> {
        let dst = self.tmp.path().join(part_path(index));
        if fs::hard_link(src, &dst).is_err() {
            fs::copy(src, &dst).map_err(|e| Error::io(src, e))?;
            let f = fs::File::open(&dst).map_err(|e| Error::io(&dst, e))?;
            f.sync_all().map_err(|e| Error::io(&dst, e))?;
        }
        Ok(())
    }

    /// Stitches the parts into a store version, writes the episode table, statistics and the
    /// manifest (last), fsyncs, and moves it into place.
    pub fn commit(self, mut parts: Vec<PartOutput>, meta: DatasetMeta) -> Result<Manifest> {
        parts.sort_by_key(|p| p.index);
        let root = self.tmp.path().to_path_buf();
        let (mut episodes, mut stats, mut files, mut sources, version) = match self.base {
            Some(b) => {
                let files: Vec<FileEntry> = b
                    .manifest
                    .files
                    .iter()
                    .filter(|f| f.path.starts_with(FRAMES_DIR))
                    .cloned()
                    .collect();
                (
                    b.episodes,
                    b.stats,
                    files,
                    b.manifest.sources,
                    b.manifest.version + 1,
                )
            }
            None => (
                Vec::new(),
                StatsBuilder::new(&self.features),
                Vec::new(),
                Vec::new(),
                self.replaced_version.map_or(1, |v| v.saturating_add(1)),
            ),
        };
        for p in parts {
            episodes.extend(p.episodes);
            stats.merge(p.stats);
            files.push(p.file);
        }
        episodes.sort_by_key(|e| e.episode_index);
        let mut row = 0u64;
        for (i, e) in episodes.iter_mut().enumerate() {
            if e.episode_index != i as u64 {
                return Err(Error::Schema(format!(
                    "episode indices are not contiguous: expected {i}, got {}",
                    e.episode_index
                )));
            }
            e.from_row = row;
            row += e.length;
            e.to_row = row;
        }
        files.push(write_episodes(&root, &episodes)?);
        let stats = stats.finish();
        let stats_bytes = serde_json::to_vec_pretty(&stats)?;
        let stats_path = root.join(STATS_FILE);
        write_synced(&stats_path, &stats_bytes).map_err(|e| Error::io(&stats_path, e))?;
        files.push(FileEntry {
            path: STATS_FILE.into(),
            bytes: stats_bytes.len() as u64,
            blake3: blake3::hash(&stats_bytes).to_hex().to_string(),
        });
        files.sort_by(|a, b| a.path.cmp(&b.path));
        sources.extend(meta.sources);
        let mut splits = BTreeMap::new();
        for e in &episodes {
            for s in &e.splits {
                *splits.entry(s.clone()).or_insert(0u64) += 1;
            }
        }
        let manifest = Manifest {
            format: STORE_FORMAT.into(),
            format_version: STORE_FORMAT_VERSION,
            version,
            dataset_name: meta.dataset_name,
            fps: meta.fps,
            env: meta.env,
            features: self.features.clone(),
            splits,
            sources,
            num_episodes: episodes.len() as u64,
            num_frames: row,
            allow_nonfinite: meta.allow_nonfinite,
            content_hash: content_hash(&files),
            files,
            created_at: now_rfc3339(),
            ptpdata_version: env!("CARGO_PKG_VERSION").into(),
        };
        fsync_dir(&root.join(FRAMES_DIR)).map_err(|e| Error::io(&root, e))?;
        let mpath = root.join(MANIFEST_FILE);
        write_synced(&mpath, &serde_json::to_vec_pretty(&manifest)?)
            .map_err(|e| Error::io(&mpath, e))?;
        fsync_dir(&root).map_err(|e| Error::io(&root, e))?;
        let _ = self.mode;
        // Compare-and-swap: the lock keeps other ptpdata writers out, but not a writer that does
        // not lock or a directory made by hand; replace only what was read at the start.
        let now = TargetState::observe(&self.target);
        if now != self.seen {
            return Err(Error::Changed {
                path: self.target.clone(),
                what: if matches!(
                    (&now, &self.seen),
                    (TargetState::Store(_), TargetState::Store(_))
                ) {
                    "another version of the store was committed".into()
                } else {
                    format!(
                        "{} appeared where {} was",
                        now.describe(),
                        self.seen.describe()
                    )
                },
            });
        }
        let tmp = self.tmp.keep();
        let moved = if self.seen == TargetState::Absent {
            rename_noreplace(&tmp, &self.target)
        } else {
            swap_into_place(&tmp, &self.target)
        };
        if let Err(e) = moved {
            let _ = fs::remove_dir_all(&tmp);
            if e.kind() == std::io::ErrorKind::AlreadyExists {
                return Err(Error::Changed {
                    path: self.target.clone(),
                    what: "something appeared at the target".into(),
                });
            }
            return Err(Error::io(&self.target, e));
        }
        Ok(manifest)
    }
}

/// Whether `p` is a mount point (its device differs from its parent's, or it is its parent's
/// inode: a bind mount of a directory onto itself).
fn is_mount_point(p: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let (Ok(m), Ok(up)) = (fs::metadata(p), fs::metadata(p.join(".."))) else {
            return false;
        };
        if m.dev() != up.dev() {
            return true;
        }
        // A bind mount on the same device: /proc/self/mountinfo lists it.
        let Ok(canon) = fs::canonicalize(p) else {
            return false;
        };
        let Ok(info) = fs::read_to_string("/proc/self/mountinfo") else {
            return false;
        };
        let want = canon.to_string_lossy().replace(' ', "\\040");
        info.lines()
            .any(|l| l.split(' ').nth(4).is_some_and(|mp| mp == want))
    }
    #[cfg(not(unix))]
    {
        let _ = p;
        false
    }
}

/// Writes in-memory episodes `(episode_index, data)` (named `demo_{index}`, no splits) as one
/// new part of the store at `target` and opens the result: for generators and tests whose data
/// is already in memory.
pub fn write_store(
    target: &Path,
    features: Vec<Feature>,
    mode: WriteMode,
    options: WriterOptions,
    episodes: impl IntoIterator<Item = (u64, crate::EpisodeData)>,
) -> Result<Store> {
    let w = StoreWriter::create(target, features.clone(), mode, options)?;
    let mut pw = w.part_writer(w.first_part_index())?;
    let mut stats = StatsBuilder::new(&features);
    for (e, data) in episodes {
        stats.add_episode(e, &data);
        pw.write_episode(
            EpisodeInfo {
                episode_index: e,
                source_name: format!("demo_{e}"),
                splits: vec![],
                metadata: "{}".into(),
            },
            data,
        )?;
    }
    w.commit(vec![pw.finish(stats)?], DatasetMeta::default())?;
    Store::open(target)
}

/// Hard-links the complete embedding-cache entries of the store being replaced into the new one.
///
/// The caches are keyed by the store's content hash, so after `--append` they are stale — but
/// their shards are what the next `ptpdata cache` reuses to encode only the new episodes, and
/// `ptpdata cache gc` removes them when they are no longer wanted. Staging directories and locks
/// of builds in progress are not carried.
fn carry_caches(target: &Path, tmp: &Path) -> Result<()> {
    let src = target.join(CACHE_DIR);
    let Ok(rd) = fs::read_dir(&src) else {
        return Ok(());
    };
    for e in rd.flatten() {
        let name = e.file_name();
        if name.to_string_lossy().starts_with('.') || !e.path().join(MANIFEST_FILE).is_file() {
            continue;
        }
        let dst = tmp.join(CACHE_DIR).join(&name);
        crate::fsutil::link_tree(&e.path(), &dst).map_err(|err| Error::io(&e.path(), err))?;
    }
    Ok(())
}

/// Feature names must be non-empty, unique and not those of the index columns; every feature
/// must have at least one element per frame.
pub(crate) fn check_features(features: &[Feature]) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    for f in features {
        if f.name.trim().is_empty() {
            return Err(Error::Schema(format!(
                "a feature has the empty name {:?}; every feature needs a name",
                f.name
            )));
        }
        crate::feature::check_name("feature", &f.name)?;
        if ["episode_index", "frame_index", "timestamp"].contains(&f.name.as_str()) {
            return Err(Error::Schema(format!(
                "a feature may not be named {:?} (an index column of every frame part)",
                f.name
            )));
        }
        if !seen.insert(f.name.as_str()) {
            return Err(Error::Schema(format!(
                "two features are named {:?}",
                f.name
            )));
        }
        if f.elements() == 0 {
            return Err(Error::Schema(format!(
                "feature {:?} has shape {:?}: no values per frame",
                f.name, f.shape
            )));
        }
    }
    Ok(())
}

fn describe(f: &[Feature]) -> String {
    f.iter()
        .map(|f| format!("{} {}{:?}", f.name, f.dtype, f.shape))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What a finished part contributes to the commit.
pub struct PartOutput {
    /// Part number.
    pub index: usize,
    /// Its file entry (size, hash).
    pub file: FileEntry,
    /// Its episodes (global row ranges filled in at commit).
    pub episodes: Vec<EpisodeRecord>,
    /// Statistics of its episodes.
    pub stats: StatsBuilder,
}

/// Per-episode facts that go into `episodes.parquet`.
#[derive(Clone, Debug, Default)]
pub struct EpisodeInfo {
    /// Global episode index.
    pub episode_index: u64,
    /// Name in the source.
    pub source_name: String,
    /// Split membership.
    pub splits: Vec<String>,
    /// JSON object of source metadata.
    pub metadata: String,
}
