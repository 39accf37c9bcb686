//! Reading a store: [`Store`] opens the manifest and the episode table, then reads frames by
//! episode (one row group of one part) or column by column over all parts.
//!
//! What a reader verifies, and when (docs/reliability.md has the table):
//! - at [`Store::open`]: the manifest parses and names this format; `episodes.parquet` has the
//!   blake3 the manifest lists, and its rows form a consistent index (episode `i` at row `i`,
//!   contiguous row ranges of the stated lengths, parts and row groups in order, totals equal to
//!   the manifest's); anything else is [`Error::Corrupt`] naming the file;
//! - at the first read of each frame part through this `Store` (and its clones): the part's
//!   blake3 against the manifest, once — hashing is a few percent of decoding the same bytes, and
//!   a bit flip in a part otherwise decodes to silently different values;
//! - at [`Store::stats`]: `stats.json`'s blake3.
//!
//! Row ranges always come from the checked episode index, never from the frame parts' own
//! `episode_index` column.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{Array, ArrayRef, FixedSizeBinaryArray, FixedSizeListArray, RecordBatch};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder, RowSelection,
    RowSelector,
};
use parquet::arrow::ProjectionMask;
use parquet::file::metadata::PageIndexPolicy;

use crate::episodes::{read_episodes, EpisodeRecord};
use crate::feature::{DType, Feature};
use crate::manifest::*;
use crate::pq::Blob;
use crate::stats::StoreStats;
use crate::values::Values;
use crate::{Error, Result};

/// An open, committed store.
#[derive(Clone, Debug)]
pub struct Store {
    root: PathBuf,
    manifest: Manifest,
    episodes: Vec<EpisodeRecord>,
    /// Row offset of each episode inside its row group.
    offset_in_group: Vec<usize>,
    /// Parsed footers (with page index) of the frame parts, by part number.
    part_meta:
        std::sync::Arc<std::sync::Mutex<std::collections::HashMap<u32, ArrowReaderMetadata>>>,
    /// Frame parts whose blake3 was checked against the manifest.
    verified: std::sync::Arc<std::sync::Mutex<std::collections::HashSet<u32>>>,
    /// Where the files are.
    backend: Backend,
    /// The identity (device, inode) of the local store directory that was opened. A store is
    /// replaced by swapping a new directory into its place (`--overwrite`, `--append`), so a
    /// directory of another identity is another version: every file this reader opens is
    /// checked against it after opening, and a replaced store is [`Error::Replaced`], never new
    /// frames read under the old manifest.
    pin: Option<(u64, u64)>,
}

/// (device, inode) of the directory `p` (a symbolic link followed).
fn dir_identity(p: &Path) -> Option<(u64, u64)> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(p).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = p;
        None
    }
}

/// Where a store's files are: a local directory, or one version's directory on object storage.
#[derive(Clone, Debug)]
enum Backend {
    Local,
    #[cfg(feature = "object-store")]
    Remote(Box<crate::remote::RemoteDir>),
}

impl Store {
    /// Opens the store at `root`. Fails with [`Error::NotAStore`] when there is no committed
    /// manifest.
    pub fn open(root: &Path) -> Result<Store> {
        Self::open_with(root, true)
    }

    /// Opens the store without checking `episodes.parquet` against the manifest or the episode
    /// index for consistency: for `validate`, which checks both itself and reports every problem
    /// instead of stopping at the first. Frame parts and `stats.json` are still checked on read.
    pub fn open_unverified(root: &Path) -> Result<Store> {
        Self::open_with(root, false)
    }

    fn open_with(root: &Path, verify: bool) -> Result<Store> {
        if crate::is_remote(root) {
            return Self::open_remote(root, verify);
        }
        if !root.is_dir() {
            return Err(Error::NotAStore {
                path: root.to_path_buf(),
                why: "no such directory".into(),
            });
        }
        let pin = dir_identity(root);
        let mpath = root.join(MANIFEST_FILE);
        let bytes = std::fs::read(&mpath).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Error::NotAStore {
                path: root.to_path_buf(),
                why: "no manifest.json (not a store, or a write that never committed)".into(),
            },
            _ => Error::io(&mpath, e),
        })?;
        let manifest: Manifest = serde_json::from_slice(&bytes).map_err(|e| Error::Corrupt {
            file: MANIFEST_FILE.into(),
            what: e.to_string(),
        })?;
        if manifest.format != STORE_FORMAT {
            return Err(Error::NotAStore {
                path: root.to_path_buf(),
                why: format!("manifest format is {:?}", manifest.format),
            });
        }
        if manifest.format_version > STORE_FORMAT_VERSION {
            return Err(Error::Corrupt {
                file: MANIFEST_FILE.into(),
                what: format!(
                    "format version {} is newer than this ptpdata reads ({STORE_FORMAT_VERSION})",
                    manifest.format_version
                ),
            });
        }
        if verify {
            check_file(root, &manifest, EPISODES_FILE)?;
        }
        let episodes = read_episodes(root)?;
        if dir_identity(root) != pin {
            return Err(Error::Replaced {
                path: root.to_path_buf(),
                what: "it was replaced while its manifest and episode table were read".into(),
            });
        }
        let mut store = Self::assemble(root, manifest, episodes, verify, Backend::Local)?;
        store.pin = pin;
        Ok(store)
    }

    /// Fails with [`Error::Replaced`] when the local store directory is no longer the one this
    /// reader opened. Called after each file is opened: a file opened before a replacement is
    /// the old version's and stays readable (its data are what the manifest describes).
    fn check_pinned(&self) -> Result<()> {
        match self.pin {
            Some(pin) if dir_identity(&self.root) != Some(pin) => Err(Error::Replaced {
                path: self.root.clone(),
                what: "its directory is not the one that was opened".into(),
            }),
            _ => Ok(()),
        }
    }

    #[cfg(not(feature = "object-store"))]
    fn open_remote(root: &Path, _verify: bool) -> Result<Store> {
        Err(Error::Remote {
            url: root.display().to_string(),
            what: "this build of ptpdata has no object-store support (feature `object-store`)"
                .into(),
        })
    }

    /// Opens the latest version of a store on object storage (`s3://bucket/prefix`).
    #[cfg(feature = "object-store")]
    fn open_remote(root: &Path, verify: bool) -> Result<Store> {
        let url = root.to_str().unwrap_or_default();
        let dir = crate::remote::RemoteDir::open_latest(url)?;
        let manifest = dir.record.manifest.clone();
        if manifest.format != STORE_FORMAT || manifest.format_version > STORE_FORMAT_VERSION {
            return Err(Error::NotAStore {
                path: root.to_path_buf(),
                why: format!(
                    "version {} is a {:?} of format version {} (this ptpdata reads {STORE_FORMAT} up to {STORE_FORMAT_VERSION})",
                    dir.record.version, manifest.format, manifest.format_version
                ),
            });
        }
        let eb = dir.remote.get(&dir.rel(EPISODES_FILE))?;
        if verify {
            check_bytes(&manifest, EPISODES_FILE, &eb)?;
        }
        let episodes = crate::episodes::read_episodes_from(eb)?;
        Self::assemble(
            root,
            manifest,
            episodes,
            verify,
            Backend::Remote(Box::new(dir)),
        )
    }

    fn assemble(
        root: &Path,
        manifest: Manifest,
        episodes: Vec<EpisodeRecord>,
        verify: bool,
        backend: Backend,
    ) -> Result<Store> {
        if verify {
            check_index(&manifest, &episodes)?;
        }
        let mut offset_in_group = Vec::with_capacity(episodes.len());
        let mut last = (u32::MAX, u32::MAX);
        let mut off = 0usize;
        for e in &episodes {
            if (e.part, e.row_group) != last {
                last = (e.part, e.row_group);
                off = 0;
            }
            offset_in_group.push(off);
            off += e.length as usize;
        }
        Ok(Store {
            root: root.to_path_buf(),
            manifest,
            episodes,
            offset_in_group,
            part_meta: Default::default(),
            verified: Default::default(),
            backend,
            pin: None,
        })
    }

    /// The store directory (for a store on object storage: its `s3://` address, which names it
    /// in messages but is not a local path; see [`Store::is_remote`]).
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Whether the store is on object storage rather than in a local directory.
    pub fn is_remote(&self) -> bool {
        !matches!(self.backend, Backend::Local)
    }

    /// The remote version directory this store reads, for a store on object storage.
    #[cfg(feature = "object-store")]
    pub fn remote(&self) -> Option<&crate::remote::RemoteDir> {
        match &self.backend {
            Backend::Remote(d) => Some(d),
            Backend::Local => None,
        }
    }

    /// The bytes of the store file `rel` (unchecked).
    pub fn read_file(&self, rel: &str) -> Result<bytes::Bytes> {
        match &self.backend {
            Backend::Local => {
                let p = self.root.join(rel);
                let b = std::fs::read(&p)
                    .map(bytes::Bytes::from)
                    .map_err(|e| Error::io(&p, e));
                self.check_pinned()?;
                b
            }
            #[cfg(feature = "object-store")]
            Backend::Remote(d) => d.remote.get(&d.rel(rel)),
        }
    }

    /// blake3 (hex) and size of the store file `rel`, read whole.
    pub fn hash_file(&self, rel: &str) -> Result<(String, u64)> {
        match &self.backend {
            Backend::Local => {
                let p = self.root.join(rel);
                let h = crate::fsutil::hash_file(&p).map_err(|e| Error::io(&p, e));
                self.check_pinned()?;
                h
            }
            #[cfg(feature = "object-store")]
            Backend::Remote(d) => d.remote.hash(&d.rel(rel)),
        }
    }

    /// Names (relative to the store root) of the files in the store's folder `dir`, listed or
    /// not in the manifest.
    pub fn list_dir(&self, dir: &str) -> Result<Vec<String>> {
        match &self.backend {
            Backend::Local => Ok(std::fs::read_dir(self.root.join(dir))
                .map(|rd| {
                    rd.flatten()
                        .map(|e| format!("{dir}/{}", e.file_name().to_string_lossy()))
                        .collect()
                })
                .unwrap_or_default()),
            #[cfg(feature = "object-store")]
            Backend::Remote(d) => {
                let base = format!("{}/", d.record.dir);
                Ok(d.remote
                    .list(&d.rel(dir))?
                    .into_iter()
                    .filter_map(|(r, _)| r.strip_prefix(&base).map(str::to_string))
                    .collect())
            }
        }
    }

    /// A readable handle on the store file `rel` for the blocking Parquet reader: the file
    /// itself, or for a remote store its bytes fetched whole.
    pub(crate) fn open_blob(&self, rel: &str) -> Result<Blob> {
        match &self.backend {
            Backend::Local => {
                let p = self.root.join(rel);
                let f = File::open(&p).map(Blob::File).map_err(|e| Error::io(&p, e));
                self.check_pinned()?;
                f
            }
            #[cfg(feature = "object-store")]
            Backend::Remote(_) => self.read_file(rel).map(Blob::Mem),
        }
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// All episodes, by index.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// The feature named `name`, with its column position among the features.
    pub fn feature(&self, name: &str) -> Option<(usize, &Feature)> {
        self.manifest
            .features
            .iter()
            .enumerate()
            .find(|(_, f)| f.name == name)
    }

    /// Reads `stats.json` (checked against its blake3 in the manifest).
    pub fn stats(&self) -> Result<StoreStats> {
        let b = self.read_file(STATS_FILE)?;
        check_bytes(&self.manifest, STATS_FILE, &b)?;
        serde_json::from_slice(&b).map_err(|e| Error::Corrupt {
            file: STATS_FILE.into(),
            what: e.to_string(),
        })
    }

    /// Bytes of all files listed in the manifest, plus the manifest.
    pub fn size_on_disk(&self) -> u64 {
        if self.is_remote() {
            return self.manifest.files.iter().map(|f| f.bytes).sum();
        }
        let m = std::fs::metadata(self.root.join(MANIFEST_FILE))
            .map(|m| m.len())
            .unwrap_or(0);
        self.manifest.files.iter().map(|f| f.bytes).sum::<u64>() + m
    }

    /// Reads all frames of episode `index` (columns `episode_index, frame_index, timestamp`,
    /// then the features). Touches one row group of one part.
    pub fn read_episode(&self, index: usize) -> Result<RecordBatch> {
        self.read_episode_projected(index, None)
    }

    /// Reads the given features (positions in the manifest's feature list) of episode `index`
    /// as flat [`Values`], one per feature. Touches those columns of one row group only.
    pub fn read_episode_values(&self, index: usize, features: &[usize]) -> Result<Vec<Values>> {
        let b = self.read_episode_projected(index, Some(features))?;
        features
            .iter()
            .map(|&i| {
                let f = &self.manifest.features[i];
                let col = b.column_by_name(&f.name).ok_or_else(|| Error::Corrupt {
                    file: part_path(self.episodes[index].part as usize),
                    what: format!("no column {:?}", f.name),
                })?;
                values_from_arrow(f, col)
            })
            .collect()
    }

    /// Reads the columns at root positions `columns` of the frame parts' schema (0
    /// `episode_index`, 1 `frame_index`, 2 `timestamp`, then `3 + feature position`) of episode
    /// `index`, in that schema's order; `None`: every column.
    pub fn read_episode_columns(
        &self,
        index: usize,
        columns: Option<&[usize]>,
    ) -> Result<RecordBatch> {
        crate::pq::guard(|| self.read_episode_unguarded(index, columns)).unwrap_or_else(|what| {
            Err(Error::Corrupt {
                file: self
                    .episodes
                    .get(index)
                    .map_or_else(String::new, |e| part_path(e.part as usize)),
                what,
            })
        })
    }

    fn read_episode_projected(
        &self,
        index: usize,
        features: Option<&[usize]>,
    ) -> Result<RecordBatch> {
        let roots: Option<Vec<usize>> = features.map(|f| f.iter().map(|&i| 3 + i).collect());
        self.read_episode_columns(index, roots.as_deref())
    }

    fn read_episode_unguarded(
        &self,
        index: usize,
        columns: Option<&[usize]>,
    ) -> Result<RecordBatch> {
        let e = self
            .episodes
            .get(index)
            .ok_or(Error::NoSuchEpisode(index as u64))?;
        let rel = part_path(e.part as usize);
        #[cfg(feature = "object-store")]
        if let Backend::Remote(d) = &self.backend {
            let batches = self.read_rows_remote(d, index, columns)?;
            return finish_episode(&rel, index, e, batches);
        }
        let path = self.root.join(&rel);
        let file = File::open(&path).map_err(|err| Error::io(&path, err));
        self.check_pinned()?;
        let file = file?;
        let meta = self.part_metadata(e.part, &file)?;
        let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, meta);
        let builder = match columns {
            Some(c) => {
                let mask = ProjectionMask::roots(builder.parquet_schema(), c.iter().copied());
                builder.with_projection(mask)
            }
            None => builder,
        };
        // Only the episode's rows of its row group: with the offset index, pages outside the
        // selection are not even decompressed.
        let off = self.offset_in_group[index];
        let len = e.length as usize;
        let selection = RowSelection::from(vec![RowSelector::skip(off), RowSelector::select(len)]);
        let corrupt = |what: String| Error::Corrupt {
            file: rel.clone(),
            what,
        };
        if e.row_group as usize >= builder.metadata().num_row_groups() {
            return Err(corrupt(format!(
                "episode {index} is recorded in row group {}, but the part has {}",
                e.row_group,
                builder.metadata().num_row_groups()
            )));
        }
        let reader = builder
            .with_row_groups(vec![e.row_group as usize])
            .with_row_selection(selection)
            .with_batch_size(len.max(1))
            .build()
            .map_err(|err| corrupt(err.to_string()))?;
        let batches: Vec<RecordBatch> = reader
            .collect::<std::result::Result<_, _>>()
            .map_err(|err| corrupt(err.to_string()))?;
        finish_episode(&rel, index, e, batches)
    }

    /// A remote frame part: its size (from the manifest), a ranged reader on it, and the
    /// error for what is wrong inside it (naming its address).
    #[cfg(feature = "object-store")]
    fn remote_part(
        &self,
        d: &crate::remote::RemoteDir,
        part: u32,
    ) -> Result<(u64, crate::remote::RangeReader, impl Fn(String) -> Error)> {
        let rel = part_path(part as usize);
        let size = listed(&self.manifest, &rel)?.bytes;
        let reader = crate::remote::RangeReader::new(
            d.remote.object_store(),
            d.key(&rel),
            size,
            d.remote.fetched.clone(),
        );
        let file = format!("{}/{rel}", d.remote.url());
        Ok((size, reader, move |what| Error::Corrupt {
            file: file.clone(),
            what,
        }))
    }

    /// The rows of episode `index` of a remote store, through parquet's async reader: the
    /// footer and page index once per part (cached), then byte ranges of only the selected
    /// columns' pages that hold the episode's rows.
    #[cfg(feature = "object-store")]
    fn read_rows_remote(
        &self,
        d: &crate::remote::RemoteDir,
        index: usize,
        columns: Option<&[usize]>,
    ) -> Result<Vec<RecordBatch>> {
        use futures::TryStreamExt;
        use parquet::arrow::async_reader::ParquetRecordBatchStreamBuilder;
        let e = &self.episodes[index];
        // As a local reader does: the part's blake3 against the manifest before its first
        // read through this store (one streamed GET of the whole part), so a changed object is
        // an error, never different windows.
        self.verify_part(e.part)?;
        let (size, reader, corrupt) = self.remote_part(d, e.part)?;
        let cached = self
            .part_meta
            .lock()
            .ok()
            .and_then(|c| c.get(&e.part).cloned());
        d.remote.block_on(async {
            let mut reader = reader;
            let meta = match cached {
                Some(m) => m,
                None => {
                    let opts =
                        ArrowReaderOptions::new().with_page_index_policy(PageIndexPolicy::Optional);
                    let m = ArrowReaderMetadata::load_async(&mut reader, opts)
                        .await
                        .map_err(|err| corrupt(err.to_string()))?;
                    crate::pq::check_metadata(m.metadata(), size).map_err(&corrupt)?;
                    if let Ok(mut c) = self.part_meta.lock() {
                        c.insert(e.part, m.clone());
                    }
                    m
                }
            };
            // The episode's row group's column chunks go through the connection's chunk
            // cache: the next episodes of the same row group are then served without a request.
            let chunks = meta
                .metadata()
                .row_groups()
                .get(e.row_group as usize)
                .map(|rg| {
                    rg.columns()
                        .iter()
                        .map(|c| {
                            let (s, n) = c.byte_range();
                            s..s + n
                        })
                        .collect()
                })
                .unwrap_or_default();
            let reader = reader.with_chunks(chunks, d.remote.chunks.clone());
            let b = ParquetRecordBatchStreamBuilder::new_with_metadata(reader, meta);
            if e.row_group as usize >= b.metadata().num_row_groups() {
                return Err(corrupt(format!(
                    "episode {index} is recorded in row group {}, but the part has {}",
                    e.row_group,
                    b.metadata().num_row_groups()
                )));
            }
            let b = match columns {
                Some(c) => {
                    let mask = ProjectionMask::roots(b.parquet_schema(), c.iter().copied());
                    b.with_projection(mask)
                }
                None => b,
            };
            let off = self.offset_in_group[index];
            let len = e.length as usize;
            let selection =
                RowSelection::from(vec![RowSelector::skip(off), RowSelector::select(len)]);
            b.with_row_groups(vec![e.row_group as usize])
                .with_row_selection(selection)
                .with_batch_size(len.max(1))
                .build()
                .map_err(|err| corrupt(err.to_string()))?
                .try_collect::<Vec<_>>()
                .await
                .map_err(|err| corrupt(err.to_string()))
        })
    }

    /// Checks part `part` against the manifest's blake3, once per `Store` (and its clones).
    pub fn verify_part(&self, part: u32) -> Result<()> {
        if self.verified.lock().is_ok_and(|v| v.contains(&part)) {
            return Ok(());
        }
        let rel = part_path(part as usize);
        check_hash(&self.manifest, &rel, self.hash_file(&rel)?)?;
        if let Ok(mut v) = self.verified.lock() {
            v.insert(part);
        }
        Ok(())
    }

    /// The footer and page index of a part, read once and cached (after the part's hash check).
    fn part_metadata(&self, part: u32, file: &File) -> Result<ArrowReaderMetadata> {
        if let Some(m) = self
            .part_meta
            .lock()
            .ok()
            .and_then(|c| c.get(&part).cloned())
        {
            return Ok(m);
        }
        self.verify_part(part)?;
        let opts = ArrowReaderOptions::new().with_page_index_policy(PageIndexPolicy::Optional);
        let corrupt = |what: String| Error::Corrupt {
            file: part_path(part as usize),
            what,
        };
        let m = ArrowReaderMetadata::load(file, opts).map_err(|e| corrupt(e.to_string()))?;
        let len = file.metadata().map_err(|e| corrupt(e.to_string()))?.len();
        crate::pq::check_metadata(m.metadata(), len).map_err(corrupt)?;
        if let Ok(mut c) = self.part_meta.lock() {
            c.insert(part, m.clone());
        }
        Ok(m)
    }

    /// Calls `f(feature_position, values)` for every batch of the selected features over the
    /// whole store, in row order. Reads only those columns.
    pub fn for_each_column_values(
        &self,
        features: &[usize],
        mut f: impl FnMut(usize, &Values),
    ) -> Result<()> {
        crate::pq::guard(|| self.for_each_column_values_unguarded(features, &mut f)).unwrap_or_else(
            |what| {
                Err(Error::Corrupt {
                    file: FRAMES_DIR.into(),
                    what,
                })
            },
        )
    }

    fn for_each_column_values_unguarded(
        &self,
        features: &[usize],
        f: &mut impl FnMut(usize, &Values),
    ) -> Result<()> {
        if features.is_empty() {
            return Ok(());
        }
        let mut parts: Vec<u32> = self.episodes.iter().map(|e| e.part).collect();
        parts.dedup();
        for p in parts {
            #[cfg(feature = "object-store")]
            if let Backend::Remote(d) = &self.backend {
                self.part_columns_remote(d, p, features, f)?;
                continue;
            }
            self.verify_part(p)?;
            let read = part_column_values(
                &self.root.join(part_path(p as usize)),
                &part_path(p as usize),
                &self.manifest.features,
                features,
                f,
            );
            self.check_pinned()?;
            read?;
        }
        Ok(())
    }
}

/// Concatenates the batches read for episode `index` and checks that they hold its rows.
fn finish_episode(
    rel: &str,
    index: usize,
    e: &EpisodeRecord,
    batches: Vec<RecordBatch>,
) -> Result<RecordBatch> {
    let rel = rel.to_string();
    let len = e.length as usize;
    let schema = batches
        .first()
        .map(|b| b.schema())
        .ok_or_else(|| Error::Corrupt {
            file: rel.clone(),
            what: format!("row group {} has no rows for episode {index}", e.row_group),
        })?;
    let all = arrow_select_concat(&schema, &batches)?;
    if all.num_rows() != len {
        return Err(Error::Corrupt {
            file: rel,
            what: format!(
                "row group {} holds {} rows of episode {index}, expected {len}",
                e.row_group,
                all.num_rows()
            ),
        });
    }
    Ok(all)
}

impl Store {
    /// [`part_column_values`] for a remote part: only the selected columns' byte ranges.
    #[cfg(feature = "object-store")]
    fn part_columns_remote(
        &self,
        d: &crate::remote::RemoteDir,
        part: u32,
        features: &[usize],
        f: &mut impl FnMut(usize, &Values),
    ) -> Result<()> {
        self.verify_part(part)?;
        let rel = part_path(part as usize);
        let size = listed(&self.manifest, &rel)?.bytes;
        part_column_values_remote(
            &d.remote,
            &d.rel(&rel),
            size,
            &self.manifest.features,
            features,
            f,
        )
    }
}

/// Calls `f(i, values)` for every row batch of features `features` (indices into `all`) of the
/// frame part at `path` (`rel` names it in errors). The caller checks the part's hash first; the
/// shard commit uses this on staged parts, which have no store around them yet.
pub(crate) fn part_column_values(
    path: &Path,
    rel: &str,
    all: &[Feature],
    features: &[usize],
    f: &mut impl FnMut(usize, &Values),
) -> Result<()> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let corrupt = |what: String| Error::Corrupt {
        file: rel.into(),
        what,
    };
    let b = crate::pq::open(file).map_err(corrupt)?;
    // By root position (the three index columns, then the features): feature names contain
    // dots, which ProjectionMask::columns would read as path separators.
    let mask = ProjectionMask::roots(b.parquet_schema(), features.iter().map(|&i| 3 + i));
    for batch in b
        .with_projection(mask)
        .build()
        .map_err(|e| corrupt(e.to_string()))?
    {
        let batch = batch.map_err(|e| corrupt(e.to_string()))?;
        for &i in features {
            let feat = &all[i];
            let col = batch
                .column_by_name(&feat.name)
                .ok_or_else(|| corrupt(format!("no column {:?}", feat.name)))?;
            f(i, &values_from_arrow(feat, col)?);
        }
    }
    Ok(())
}

/// [`part_column_values`] of a remote part (`rel`: the object relative to the store prefix, of
/// `size` bytes): parquet's async reader on ranged GETs, so only the footer and the selected
/// columns' chunks are fetched. A store's own parts and a sharded commit's staged ones.
#[cfg(feature = "object-store")]
pub(crate) fn part_column_values_remote(
    remote: &crate::remote::Remote,
    rel: &str,
    size: u64,
    all: &[Feature],
    features: &[usize],
    f: &mut impl FnMut(usize, &Values),
) -> Result<()> {
    use futures::StreamExt;
    use parquet::arrow::async_reader::ParquetRecordBatchStreamBuilder;
    let file = format!("{}/{rel}", remote.url());
    let corrupt = |what: String| Error::Corrupt {
        file: file.clone(),
        what,
    };
    let reader = crate::remote::RangeReader::new(
        remote.object_store(),
        remote.key(rel),
        size,
        remote.fetched.clone(),
    );
    remote.block_on(async {
        let b = ParquetRecordBatchStreamBuilder::new(reader)
            .await
            .map_err(|e| corrupt(e.to_string()))?;
        crate::pq::check_metadata(b.metadata(), size).map_err(&corrupt)?;
        let mask = ProjectionMask::roots(b.parquet_schema(), features.iter().map(|&i| 3 + i));
        let mut stream = b
            .with_projection(mask)
            .build()
            .map_err(|e| corrupt(e.to_string()))?;
        while let Some(batch) = stream.next().await {
            let batch = batch.map_err(|e| corrupt(e.to_string()))?;
            for &i in features {
                let feat = &all[i];
                let col = batch
                    .column_by_name(&feat.name)
                    .ok_or_else(|| corrupt(format!("no column {:?}", feat.name)))?;
                f(i, &values_from_arrow(feat, col)?);
            }
        }
        Ok(())
    })
}

/// The manifest's entry for `rel`, or [`Error::Corrupt`].
fn listed<'a>(manifest: &'a Manifest, rel: &str) -> Result<&'a FileEntry> {
    manifest
        .files
        .iter()
        .find(|f| f.path == rel)
        .ok_or_else(|| Error::Corrupt {
            file: MANIFEST_FILE.into(),
            what: format!("does not list {rel}"),
        })
}

/// Checks the file `rel` of the store at `root` against its size and blake3 in the manifest.
fn check_file(root: &Path, manifest: &Manifest, rel: &str) -> Result<()> {
    let path = root.join(rel);
    let got = crate::fsutil::hash_file(&path).map_err(|e| Error::io(&path, e))?;
    check_hash(manifest, rel, got)
}

/// Checks `(blake3, size)` of the file `rel` against the manifest.
fn check_hash(manifest: &Manifest, rel: &str, (h, n): (String, u64)) -> Result<()> {
    let want = listed(manifest, rel)?;
    if n != want.bytes || h != want.blake3 {
        return Err(Error::Corrupt {
            file: rel.into(),
            what: format!(
                "contents changed since the store was written ({n} bytes, blake3 {}…; the manifest says {} bytes, {}…); the store is damaged — re-ingest it, or run `ptpdata validate` for the whole picture",
                &h[..12],
                want.bytes,
                want.blake3.get(..12).unwrap_or(&want.blake3)
            ),
        });
    }
    Ok(())
}

/// [`check_file`] for bytes already read.
fn check_bytes(manifest: &Manifest, rel: &str, bytes: &[u8]) -> Result<()> {
    let want = listed(manifest, rel)?;
    let h = blake3::hash(bytes).to_hex().to_string();
    if bytes.len() as u64 != want.bytes || h != want.blake3 {
        return Err(Error::Corrupt {
            file: rel.into(),
            what: format!(
                "contents changed since the store was written ({} bytes, blake3 {}…; the manifest says {} bytes, {}…)",
                bytes.len(),
                &h[..12],
                want.bytes,
                want.blake3.get(..12).unwrap_or(&want.blake3)
            ),
        });
    }
    Ok(())
}

/// The episode table must be an index the readers can trust: episode `i` in row `i`, row ranges
/// contiguous from 0 with `to - from == length`, parts and row groups non-decreasing, and totals
/// equal to the manifest's.
fn check_index(manifest: &Manifest, episodes: &[EpisodeRecord]) -> Result<()> {
    let bad = |what: String| Error::Corrupt {
        file: EPISODES_FILE.into(),
        what,
    };
    let mut row = 0u64;
    let mut last = (0u32, 0u32);
    for (i, e) in episodes.iter().enumerate() {
        if e.episode_index != i as u64 {
            return Err(bad(format!(
                "row {i} holds episode_index {}, expected {i}",
                e.episode_index
            )));
        }
        if e.from_row != row || e.to_row.checked_sub(e.from_row) != Some(e.length) {
            return Err(bad(format!(
                "episode {i}: rows [{}, {}) with length {}, expected [{row}, {})",
                e.from_row,
                e.to_row,
                e.length,
                row.saturating_add(e.length)
            )));
        }
        if (e.part, e.row_group) < last {
            return Err(bad(format!(
                "episode {i}: part {} row group {} comes before the previous episode's ({}, {})",
                e.part, e.row_group, last.0, last.1
            )));
        }
        last = (e.part, e.row_group);
        row = e.to_row;
    }
    if episodes.len() as u64 != manifest.num_episodes || row != manifest.num_frames {
        return Err(bad(format!(
            "{} episodes / {row} frames, but the manifest says {} / {}",
            episodes.len(),
            manifest.num_episodes,
            manifest.num_frames
        )));
    }
    Ok(())
}

fn arrow_select_concat(
    schema: &arrow_schema::SchemaRef,
    batches: &[RecordBatch],
) -> Result<RecordBatch> {
    if batches.len() == 1 {
        return Ok(batches[0].clone());
    }
    Ok(arrow_select::concat::concat_batches(schema, batches)?)
}

/// Converts a feature column back into flat [`Values`] (copies).
pub fn values_from_arrow(feature: &Feature, col: &ArrayRef) -> Result<Values> {
    use arrow_array::cast::AsArray;
    use arrow_array::types::*;
    let wrong = || {
        Error::Schema(format!(
            "column {:?} is {}, expected {}",
            feature.name,
            col.data_type(),
            feature.arrow_type()
        ))
    };
    if col.data_type() != &feature.arrow_type() {
        return Err(wrong());
    }
    if feature.is_image() {
        let a = col
            .as_any()
            .downcast_ref::<FixedSizeBinaryArray>()
            .ok_or_else(wrong)?;
        let start = a.offset() * a.value_length() as usize;
        let bytes = &a.value_data()[start..start + a.len() * a.value_length() as usize];
        return Ok(Values::Uint8(bytes.to_vec()));
    }
    let flat: ArrayRef = if feature.shape.is_empty() {
        col.clone()
    } else {
        let l = col
            .as_any()
            .downcast_ref::<FixedSizeListArray>()
            .ok_or_else(wrong)?;
        let n = l.value_length() as usize;
        l.values().slice(l.offset() * n, l.len() * n)
    };
    Ok(match feature.dtype {
        DType::Bool => Values::Bool(
            flat.as_boolean()
                .iter()
                .map(|v| v.unwrap_or(false))
                .collect(),
        ),
        DType::Uint8 => Values::Uint8(flat.as_primitive::<UInt8Type>().values().to_vec()),
        DType::Int8 => Values::Int8(flat.as_primitive::<Int8Type>().values().to_vec()),
        DType::Uint16 => Values::Uint16(flat.as_primitive::<UInt16Type>().values().to_vec()),
        DType::Int16 => Values::Int16(flat.as_primitive::<Int16Type>().values().to_vec()),
        DType::Uint32 => Values::Uint32(flat.as_primitive::<UInt32Type>().values().to_vec()),
        DType::Int32 => Values::Int32(flat.as_primitive::<Int32Type>().values().to_vec()),
        DType::Uint64 => Values::Uint64(flat.as_primitive::<UInt64Type>().values().to_vec()),
        DType::Int64 => Values::Int64(flat.as_primitive::<Int64Type>().values().to_vec()),
        DType::Float32 => Values::Float32(flat.as_primitive::<Float32Type>().values().to_vec()),
        DType::Float64 => Values::Float64(flat.as_primitive::<Float64Type>().values().to_vec()),
    })
}
