//! Cached embeddings as sampler input: shard files, and the three ways to serve them.
//!
//! - [`Access::Mmap`] maps `embeddings.bin` (raw `[frames, dim]`): nothing is read up front, the
//!   page cache is shared by every process training on the same cache, and data larger than RAM
//!   works. This is why the raw copy exists beside the shards; `ptpdata bench cache` measures it
//!   against loading the shards.
//! - [`Access::InMemory`] decodes the Parquet shards into one array (what a user without the raw
//!   file — or on a file system without mmap — gets).
//! - [`CacheEpisodes`] streams whole episodes out of the shards for
//!   [`ptpdata_sampler::StreamingSampler`].
//!
//! All three implement the sampler's backend traits, so [`cached_sampler`] gives an ordinary
//! [`ptpdata_sampler::Sampler`] whose observation column is the embedding and whose action column
//! comes from the store.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, FixedSizeListArray, Float16Array, Float32Array, Int64Array, RecordBatch,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::{RowSelection, RowSelector};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use ptpdata_sampler::{
    select_episodes, EpisodeColumns, EpisodeRef, Frames, InMemoryFrames, Sampler, Selection,
    StackedFrames, StreamingSampler, WindowSpec,
};
use ptpdata_schemas::Store;

use crate::entry::CacheEntry;
use crate::spec::EmbeddingDtype;
use crate::{Error, Result};

/// Embedding values of a shard.
#[derive(Clone, Debug)]
pub enum ShardValues {
    /// `f32`.
    F32(Vec<f32>),
    /// `f16`.
    F16(Vec<half::f16>),
}

/// A decoded shard.
#[derive(Clone, Debug)]
pub struct ShardData {
    /// Per row.
    pub episode_index: Vec<i64>,
    /// Per row.
    pub frame_index: Vec<i64>,
    /// `[rows, dim]`.
    pub values: ShardValues,
}

fn shard_schema(dim: usize, dtype: EmbeddingDtype) -> Schema {
    let item = match dtype {
        EmbeddingDtype::F32 => DataType::Float32,
        EmbeddingDtype::F16 => DataType::Float16,
    };
    Schema::new(vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new(
            "embedding",
            DataType::FixedSizeList(Arc::new(Field::new("item", item, false)), dim as i32),
            false,
        ),
    ])
}

/// Writes one shard (zstd Parquet, one row group) and fsyncs it.
pub fn write_shard(
    path: &Path,
    episode_index: &[i64],
    frame_index: &[i64],
    values: ShardValues,
    dim: usize,
) -> Result<()> {
    let (dtype, items): (EmbeddingDtype, ArrayRef) = match values {
        ShardValues::F32(v) => (EmbeddingDtype::F32, Arc::new(Float32Array::from(v))),
        ShardValues::F16(v) => (EmbeddingDtype::F16, Arc::new(Float16Array::from(v))),
    };
    let schema = Arc::new(shard_schema(dim, dtype));
    let DataType::FixedSizeList(item, _) = schema.field(2).data_type().clone() else {
        unreachable!()
    };
    let list = FixedSizeListArray::try_new(item, dim as i32, items, None)?;
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from(episode_index.to_vec())),
            Arc::new(Int64Array::from(frame_index.to_vec())),
            Arc::new(list),
        ],
    )?;
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1)?))
        .set_dictionary_enabled(false)
        .set_max_row_group_row_count(None)
        .build();
    let f = File::create(path).map_err(|e| Error::io(path, e))?;
    let mut w = ArrowWriter::try_new(f, schema, Some(props))?;
    w.write(&batch)?;
    let f = w.into_inner()?;
    f.sync_all().map_err(|e| Error::io(path, e))
}

/// Reads rows `rows` (all when `None`) of a shard.
fn read_shard_rows(path: &Path, dim: usize, rows: Option<(usize, usize)>) -> Result<ShardData> {
    ptpdata_schemas::pq::guard(|| read_shard_rows_unguarded(path, dim, rows)).unwrap_or_else(
        |what| {
            Err(Error::Corrupt {
                file: path.to_path_buf(),
                what,
            })
        },
    )
}

fn read_shard_rows_unguarded(
    path: &Path,
    dim: usize,
    rows: Option<(usize, usize)>,
) -> Result<ShardData> {
    let corrupt = |what: String| Error::Corrupt {
        file: path.to_path_buf(),
        what,
    };
    let f = File::open(path).map_err(|e| Error::io(path, e))?;
    let mut b = ptpdata_schemas::pq::open(f)
        .map_err(corrupt)?
        .with_batch_size(1 << 16);
    if let Some((skip, take)) = rows {
        b = b.with_row_selection(RowSelection::from(vec![
            RowSelector::skip(skip),
            RowSelector::select(take),
        ]));
    }
    let (mut ep, mut fr) = (Vec::new(), Vec::new());
    let mut values: Option<ShardValues> = None;
    for batch in b.build()? {
        let batch = batch?;
        if batch.num_columns() != 3 {
            return Err(corrupt(format!(
                "{} columns, expected 3",
                batch.num_columns()
            )));
        }
        let i64col = |i: usize| {
            batch
                .column(i)
                .as_any()
                .downcast_ref::<Int64Array>()
                .map(|a| a.values().to_vec())
                .ok_or_else(|| corrupt(format!("column {i} is not int64")))
        };
        ep.extend(i64col(0)?);
        fr.extend(i64col(1)?);
        let list = batch
            .column(2)
            .as_any()
            .downcast_ref::<FixedSizeListArray>()
            .filter(|l| l.value_length() as usize == dim)
            .ok_or_else(|| corrupt(format!("embedding is not a list of {dim} values")))?;
        let items = list.values();
        let off = list.offset() * dim;
        let n = list.len() * dim;
        if let Some(a) = items.as_any().downcast_ref::<Float32Array>() {
            let src = &a.values()[off..off + n];
            match values.get_or_insert_with(|| ShardValues::F32(Vec::new())) {
                ShardValues::F32(v) => v.extend_from_slice(src),
                ShardValues::F16(_) => return Err(corrupt("mixed dtypes".into())),
            }
        } else if let Some(a) = items.as_any().downcast_ref::<Float16Array>() {
            let src = &a.values()[off..off + n];
            match values.get_or_insert_with(|| ShardValues::F16(Vec::new())) {
                ShardValues::F16(v) => v.extend_from_slice(src),
                ShardValues::F32(_) => return Err(corrupt("mixed dtypes".into())),
            }
        } else {
            return Err(corrupt(
                "embedding items are neither float32 nor float16".into(),
            ));
        }
    }
    Ok(ShardData {
        episode_index: ep,
        frame_index: fr,
        values: values.unwrap_or(ShardValues::F32(Vec::new())),
    })
}

/// Reads a whole shard.
pub fn read_shard(path: &Path, dim: usize) -> Result<ShardData> {
    read_shard_rows(path, dim, None)
}

/// How a sampler reads the cache.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Access {
    /// Map `embeddings.bin`.
    #[default]
    Mmap,
    /// Decode the shards into memory.
    InMemory,
}

enum Data {
    Mmap(memmap2::Mmap),
    F32(Vec<f32>),
    F16(Vec<half::f16>),
}

/// The embeddings of one entry as a one-column [`Frames`] backend (global store rows).
pub struct CachedFrames {
    dim: usize,
    dtype: EmbeddingDtype,
    data: Data,
}

#[cfg(not(target_endian = "little"))]
compile_error!("embeddings.bin is little-endian and is mapped as-is");

impl CachedFrames {
    /// Opens the entry's embeddings with `access`.
    pub fn open(entry: &CacheEntry, access: Access) -> Result<CachedFrames> {
        let m = &entry.manifest;
        let (dim, dtype) = (m.embedding_dim, m.dtype);
        let data = match access {
            Access::Mmap => {
                let p = entry.dir.join(&m.raw.path);
                let f = File::open(&p).map_err(|e| Error::io(&p, e))?;
                let want = m.frames * (dim * dtype.size()) as u64;
                let len = f.metadata().map_err(|e| Error::io(&p, e))?.len();
                if len != want {
                    return Err(Error::Corrupt {
                        file: p,
                        what: format!("{len} bytes, expected {want} (run `ptpdata cache verify`)"),
                    });
                }
                // SAFETY: the entry is immutable once complete (nothing writes to it; gc renames
                // the directory away before deleting), so the mapping does not change under us.
                let map = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| Error::io(&p, e))?;
                // Checked once per open: a flipped bit would otherwise be served as a changed
                // embedding. blake3 over the mapped bytes runs at several GB/s on the pool.
                let mut h = blake3::Hasher::new();
                h.update_rayon(&map);
                let got = h.finalize().to_hex().to_string();
                if got != m.raw.blake3 {
                    return Err(Error::Corrupt {
                        file: p,
                        what: format!(
                            "blake3 {}… differs from the manifest's {}…: the file was damaged after the build (rebuild it: `ptpdata cache gc --keep` the others, then `ptpdata cache` again)",
                            &got[..12],
                            m.raw.blake3.get(..12).unwrap_or(&m.raw.blake3)
                        ),
                    });
                }
                Data::Mmap(map)
            }
            Access::InMemory => {
                let mut f32s = Vec::new();
                let mut f16s = Vec::new();
                for s in &m.shards {
                    let p = entry.dir.join(&s.path);
                    let (got, _) =
                        ptpdata_schemas::fsutil::hash_file(&p).map_err(|e| Error::io(&p, e))?;
                    if got != s.blake3 {
                        return Err(Error::Corrupt {
                            file: p,
                            what: format!(
                                "blake3 {}… differs from the manifest's {}…: the shard was damaged after the build",
                                &got[..12],
                                s.blake3.get(..12).unwrap_or(&s.blake3)
                            ),
                        });
                    }
                    match read_shard(&p, dim)?.values {
                        ShardValues::F32(v) => f32s.extend_from_slice(&v),
                        ShardValues::F16(v) => f16s.extend_from_slice(&v),
                    }
                }
                match dtype {
                    EmbeddingDtype::F32 => Data::F32(f32s),
                    EmbeddingDtype::F16 => Data::F16(f16s),
                }
            }
        };
        let cf = CachedFrames { dim, dtype, data };
        if cf.rows() != m.frames as usize {
            return Err(Error::Corrupt {
                file: entry.dir.clone(),
                what: format!("{} embedding rows for {} frames", cf.rows(), m.frames),
            });
        }
        Ok(cf)
    }

    fn rows(&self) -> usize {
        match &self.data {
            Data::Mmap(m) => m.len() / (self.dim * self.dtype.size()),
            Data::F32(v) => v.len() / self.dim,
            Data::F16(v) => v.len() / self.dim,
        }
    }

    /// Embedding width.
    pub fn embedding_dim(&self) -> usize {
        self.dim
    }
}

impl Frames for CachedFrames {
    fn columns(&self) -> usize {
        1
    }

    fn dim(&self, _c: usize) -> usize {
        self.dim
    }

    fn gather(&self, _c: usize, rows: &[u64], out: &mut [f32]) {
        use half::slice::HalfFloatSliceExt;
        let d = self.dim;
        let (f32s, f16s): (&[f32], &[half::f16]) = match &self.data {
            // SAFETY: the map is page-aligned, its length is a multiple of the element size
            // (checked in `open`), and any bit pattern is a valid float.
            Data::Mmap(m) => match self.dtype {
                EmbeddingDtype::F32 => (
                    unsafe { std::slice::from_raw_parts(m.as_ptr().cast(), m.len() / 4) },
                    &[],
                ),
                EmbeddingDtype::F16 => (&[], unsafe {
                    std::slice::from_raw_parts(m.as_ptr().cast(), m.len() / 2)
                }),
            },
            Data::F32(v) => (v, &[]),
            Data::F16(v) => (&[], v),
        };
        for (dst, &r) in out.chunks_exact_mut(d).zip(rows) {
            let r = r as usize * d;
            if f16s.is_empty() {
                dst.copy_from_slice(&f32s[r..r + d]);
            } else {
                f16s[r..r + d].convert_to_f32_slice(dst);
            }
        }
    }
}

/// A sampler whose observation column is the entry's embedding and whose actions are the store's
/// `action_key` (held in memory as `f32`). Fails if the entry is stale.
pub fn cached_sampler(
    store: &Store,
    entry: &CacheEntry,
    spec: WindowSpec,
    action_key: &str,
    selection: &Selection,
    access: Access,
) -> Result<Sampler> {
    entry.check_current(store)?;
    let emb: Arc<dyn Frames> = Arc::new(CachedFrames::open(entry, access)?);
    let act: Arc<dyn Frames> = Arc::new(InMemoryFrames::load(store, &[action_key.to_string()])?);
    let frames = Arc::new(StackedFrames::new(vec![emb, act]));
    let episodes = select_episodes(store, selection)?;
    Ok(Sampler::new(spec, episodes, frames, vec![0], 1)?)
}

/// Whole episodes out of the shards (embedding) and the store (actions), for streaming.
pub struct CacheEpisodes<'s> {
    store: &'s Store,
    entry: CacheEntry,
    action: usize,
    dims: Vec<usize>,
}

impl<'s> CacheEpisodes<'s> {
    /// Episodes of `entry` with the store's `action_key`.
    pub fn new(store: &'s Store, entry: &CacheEntry, action_key: &str) -> Result<Self> {
        entry.check_current(store)?;
        let (action, f) = store.feature(action_key).ok_or_else(|| Error::Feature {
            why: format!("no action feature {action_key:?} in the store"),
            available: crate::spec::describe_features(store),
        })?;
        Ok(CacheEpisodes {
            store,
            entry: entry.clone(),
            action,
            dims: vec![entry.manifest.embedding_dim, f.elements().max(1)],
        })
    }

    fn read_embedding(&self, e: &EpisodeRef) -> Result<Vec<f32>> {
        let m = &self.entry.manifest;
        let k = m
            .shards
            .partition_point(|s| s.first_episode + s.episodes <= e.episode_index);
        let s = m.shards.get(k).ok_or_else(|| Error::Corrupt {
            file: self.entry.dir.clone(),
            what: format!("no shard holds episode {}", e.episode_index),
        })?;
        let rec = &self.store.episodes()[e.episode_index as usize];
        let skip = (rec.from_row - s.from_row) as usize;
        let sh = read_shard_rows(
            &self.entry.dir.join(&s.path),
            m.embedding_dim,
            Some((skip, e.len)),
        )?;
        if sh.episode_index.first().copied() != Some(e.episode_index as i64) {
            return Err(Error::Corrupt {
                file: self.entry.dir.join(&s.path),
                what: format!("row {skip} is not the start of episode {}", e.episode_index),
            });
        }
        Ok(match sh.values {
            ShardValues::F32(v) => v,
            ShardValues::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
        })
    }
}

impl EpisodeColumns for CacheEpisodes<'_> {
    fn dims(&self) -> &[usize] {
        &self.dims
    }

    fn read(&self, e: &EpisodeRef) -> ptpdata_sampler::Result<Vec<Vec<f32>>> {
        let emb = self
            .read_embedding(e)
            .map_err(|err| ptpdata_sampler::Error::Backend(Box::new(err)))?;
        let act = self
            .store
            .read_episode_values(e.episode_index as usize, &[self.action])?;
        let mut a = Vec::with_capacity(e.len * self.dims[1]);
        act[0].extend_f32(&mut a);
        Ok(vec![emb, a])
    }
}

/// A streaming sampler over the entry's shards (see [`CacheEpisodes`]).
pub fn cached_streaming_sampler<'s>(
    store: &'s Store,
    entry: &CacheEntry,
    spec: WindowSpec,
    action_key: &str,
    selection: &Selection,
    buffer_bytes: usize,
    seed: u64,
) -> Result<StreamingSampler<'s>> {
    let cols = CacheEpisodes::new(store, entry, action_key)?;
    let episodes = select_episodes(store, selection)?;
    Ok(StreamingSampler::with_columns(
        Box::new(cols),
        spec,
        episodes,
        buffer_bytes,
        seed,
    )?)
}
