//! [`PartWriter`]: one `frames/part-NNNNN.parquet`, written with Parquet's column writers.
//!
//! Why not `ArrowWriter`: for a `FixedSizeBinary` column it first copies every value into a
//! zero-filled arena and then encodes from there, so each image byte is touched four times
//! before zstd sees it. Ingest of image datasets is bound by exactly those passes (plus inflate
//! and zstd), so frames are encoded here straight from the episode buffers: image values are
//! zero-copy slices of the episode's `Vec<u8>`, low-dim columns are written with their levels
//! computed directly (every value present, lists of fixed length). The file is byte-for-byte a
//! normal Arrow-annotated Parquet file: the Parquet schema comes from `ArrowSchemaConverter` and
//! the Arrow schema is embedded under `ARROW:schema`, so every reader sees the types of
//! [`crate::feature`].
//!
//! Episodes are buffered until the row group is full (whole episodes, at most `row_group_bytes`
//! of raw data unless one episode alone is larger), then written column by column.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use bytes::Bytes;
use parquet::arrow::{add_encoded_arrow_schema_to_metadata, ArrowSchemaConverter};
use parquet::data_type::{
    BoolType, ByteArray, DataType as PqType, DoubleType, FixedLenByteArray, FixedLenByteArrayType,
    FloatType, Int32Type, Int64Type,
};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::{SerializedFileWriter, SerializedRowGroupWriter};
use parquet::schema::types::ColumnDescPtr;

use crate::episodes::EpisodeRecord;
use crate::feature::Feature;
use crate::fsutil::HashingWriter;
use crate::manifest::{part_path, FileEntry, STORE_FORMAT_VERSION};
use crate::stats::StatsBuilder;
use crate::values::{EpisodeData, Values};
use crate::writer::{
    frames_schema, writer_properties, EpisodeInfo, PartOutput, WriterOptions, META_FORMAT_VERSION,
};
use crate::{Error, Result};

type Sink = HashingWriter<BufWriter<File>>;

/// Writes whole episodes into one frame part, closing a row group before it would exceed
/// `row_group_bytes` of raw data.
pub struct PartWriter {
    index: usize,
    path: PathBuf,
    rel: String,
    features: Vec<Feature>,
    writer: SerializedFileWriter<Sink>,
    columns: Vec<ColumnDescPtr>,
    row_group_bytes: usize,
    pending: Vec<(u64, EpisodeData)>,
    pending_bytes: usize,
    row_group: u32,
    episodes: Vec<EpisodeRecord>,
}

impl PartWriter {
    pub(crate) fn create(
        root: &Path,
        index: usize,
        features: &[Feature],
        opts: &WriterOptions,
    ) -> Result<Self> {
        let rel = part_path(index);
        let path = root.join(&rel);
        let file = File::create(&path).map_err(|e| Error::io(&path, e))?;
        let schema = frames_schema(features);
        let descr = ArrowSchemaConverter::new().convert(&schema)?;
        let mut props =
            WriterProperties::into_builder(writer_properties(features, opts.zstd_level))
                .set_key_value_metadata(Some(vec![KeyValue::new(
                    META_FORMAT_VERSION.into(),
                    STORE_FORMAT_VERSION.to_string(),
                )]))
                .build();
        add_encoded_arrow_schema_to_metadata(&schema, &mut props);
        let columns = descr.columns().to_vec();
        let writer = SerializedFileWriter::new(
            HashingWriter::new(BufWriter::with_capacity(1 << 20, file)),
            descr.root_schema_ptr(),
            Arc::new(props),
        )?;
        if columns.len() != 3 + features.len() {
            return Err(Error::Schema(format!(
                "{} parquet leaves for {} features",
                columns.len(),
                features.len()
            )));
        }
        Ok(PartWriter {
            index,
            path,
            rel,
            features: features.to_vec(),
            writer,
            columns,
            row_group_bytes: opts.row_group_bytes,
            pending: Vec::new(),
            pending_bytes: 0,
            row_group: 0,
            episodes: Vec::new(),
        })
    }

    /// Appends one episode's frames (statistics are the caller's: see [`PartWriter::finish`]).
    pub fn write_episode(&mut self, info: EpisodeInfo, data: EpisodeData) -> Result<()> {
        if data.columns.len() != self.features.len() {
            return Err(Error::Schema(format!(
                "{} columns for {} features",
                data.columns.len(),
                self.features.len()
            )));
        }
        for (f, c) in self.features.iter().zip(&data.columns) {
            if c.dtype() != f.dtype || c.len() != data.len * f.elements() {
                return Err(Error::Schema(format!(
                    "episode {}: feature {:?} has {} {} values, expected {} frames x {} {}",
                    info.source_name,
                    f.name,
                    c.len(),
                    c.dtype(),
                    data.len,
                    f.elements(),
                    f.dtype
                )));
            }
        }
        if data
            .timestamps
            .as_ref()
            .is_some_and(|t| t.len() != data.len)
        {
            return Err(Error::Schema(format!(
                "episode {}: timestamps do not match its {} frames",
                info.source_name, data.len
            )));
        }
        let raw = self.features.iter().map(|f| f.frame_bytes()).sum::<usize>() * data.len;
        if !self.pending.is_empty() && self.pending_bytes + raw > self.row_group_bytes {
            self.flush_row_group()?;
        }
        self.episodes.push(EpisodeRecord {
            episode_index: info.episode_index,
            source_name: info.source_name,
            length: data.len as u64,
            from_row: 0,
            to_row: 0,
            part: self.index as u32,
            row_group: self.row_group,
            splits: info.splits,
            metadata: info.metadata,
        });
        self.pending.push((info.episode_index, data));
        self.pending_bytes += raw;
        // A full row group is written now rather than when the next episode arrives (the same
        // row groups either way), so an episode larger than the bound is not held while the next
        // one is read.
        if self.pending_bytes >= self.row_group_bytes {
            self.flush_row_group()?;
        }
        Ok(())
    }

    /// Writes the buffered episodes as one row group, column by column.
    fn flush_row_group(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let pending = std::mem::take(&mut self.pending);
        self.pending_bytes = 0;
        let rows: usize = pending.iter().map(|(_, d)| d.len).sum();
        let mut rg = self.writer.next_row_group()?;
        let mut ep = Vec::with_capacity(rows);
        let mut fr = Vec::with_capacity(rows);
        for (i, d) in &pending {
            ep.extend(std::iter::repeat_n(*i as i64, d.len));
            fr.extend(0..d.len as i64);
        }
        write_leaf::<Int64Type>(&mut rg, &ep, None, None)?;
        write_leaf::<Int64Type>(&mut rg, &fr, None, None)?;
        let known: Vec<f64> = pending
            .iter()
            .filter_map(|(_, d)| d.timestamps.as_ref())
            .flatten()
            .copied()
            .collect();
        let def: Vec<i16> = pending
            .iter()
            .flat_map(|(_, d)| std::iter::repeat_n(i16::from(d.timestamps.is_some()), d.len))
            .collect();
        write_leaf::<DoubleType>(&mut rg, &known, Some(&def), None)?;
        let mut per_feature: Vec<Vec<Values>> = self
            .features
            .iter()
            .map(|_| Vec::with_capacity(pending.len()))
            .collect();
        for (_, d) in pending {
            for (slot, v) in per_feature.iter_mut().zip(d.columns) {
                slot.push(v);
            }
        }
        for ((f, descr), vals) in self
            .features
            .iter()
            .zip(&self.columns[3..])
            .zip(per_feature)
        {
            write_feature(&mut rg, f, descr, vals, rows)?;
        }
        rg.close()?;
        self.row_group += 1;
        Ok(())
    }

    /// Closes the file (footer, fsync) and hands over what the commit needs, with `stats`
    /// holding the statistics of exactly the episodes written (computed by the caller, which
    /// may do so on another thread while this one encodes).
    pub fn finish(mut self, stats: StatsBuilder) -> Result<PartOutput> {
        self.flush_row_group()?;
        let (buf, blake3, bytes) = self.writer.into_inner()?.finish();
        let file = buf
            .into_inner()
            .map_err(|e| Error::io(&self.path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&self.path, e))?;
        Ok(PartOutput {
            index: self.index,
            file: FileEntry {
                path: self.rel,
                bytes,
                blake3,
            },
            episodes: self.episodes,
            stats,
        })
    }
}

/// Writes the next leaf column of the row group.
fn write_leaf<T: PqType>(
    rg: &mut SerializedRowGroupWriter<'_, Sink>,
    values: &[T::T],
    def: Option<&[i16]>,
    rep: Option<&[i16]>,
) -> Result<()> {
    let mut col = rg
        .next_column()?
        .ok_or_else(|| Error::Schema("fewer parquet leaves than columns".into()))?;
    col.typed::<T>().write_batch(values, def, rep)?;
    col.close()?;
    Ok(())
}

/// Writes one feature's values for all episodes of the row group.
fn write_feature(
    rg: &mut SerializedRowGroupWriter<'_, Sink>,
    f: &Feature,
    descr: &ColumnDescPtr,
    vals: Vec<Values>,
    rows: usize,
) -> Result<()> {
    if f.is_image() {
        let width = f.elements();
        let mut items = Vec::with_capacity(rows);
        for v in vals {
            let Values::Uint8(px) = v else {
                unreachable!("dtype checked in write_episode")
            };
            let b = Bytes::from(px);
            for k in 0..b.len() / width {
                items.push(FixedLenByteArray::from(ByteArray::from(
                    b.slice(k * width..(k + 1) * width),
                )));
            }
        }
        return write_leaf::<FixedLenByteArrayType>(rg, &items, None, None);
    }
    // Fixed-length lists: every value present, a new row every `n` values. Written in blocks of
    // whole rows (about a million values), so that the levels and any converted copy stay small
    // however wide the feature: a 100,000-wide float feature used to take two i16 levels and a
    // copy of every value of the row group at once.
    let n = f.elements().max(1);
    let _ = rows;
    let block = (WRITE_BLOCK_VALUES / n).max(1) * n;
    let levels = !f.shape.is_empty();
    let (def, rep) = if levels {
        let def = vec![descr.max_def_level(); block];
        let rep: Vec<i16> = (0..block)
            .map(|i| if i % n == 0 { 0 } else { descr.max_rep_level() })
            .collect();
        (def, rep)
    } else {
        (Vec::new(), Vec::new())
    };
    let mut col = rg
        .next_column()?
        .ok_or_else(|| Error::Schema("fewer parquet leaves than columns".into()))?;
    macro_rules! blocks {
        ($pq:ty, $variant:ident, $conv:expr) => {{
            let w = col.typed::<$pq>();
            for v in &vals {
                let Values::$variant(x) = v else {
                    unreachable!("dtype checked in write_episode")
                };
                for c in x.chunks(block) {
                    let (d, r) = if levels {
                        (Some(&def[..c.len()]), Some(&rep[..c.len()]))
                    } else {
                        (None, None)
                    };
                    let conv = $conv;
                    match conv(c) {
                        std::borrow::Cow::Borrowed(b) => w.write_batch(b, d, r)?,
                        std::borrow::Cow::Owned(o) => w.write_batch(&o, d, r)?,
                    };
                }
            }
        }};
    }
    fn same<T: Clone>(c: &[T]) -> std::borrow::Cow<'_, [T]> {
        std::borrow::Cow::Borrowed(c)
    }
    fn widen<T: Copy, U: Clone>(f: impl Fn(T) -> U) -> impl Fn(&[T]) -> std::borrow::Cow<'_, [U]> {
        move |c| std::borrow::Cow::Owned(c.iter().map(|&x| f(x)).collect())
    }
    // Parquet stores 8-32 bit integers as INT32 and unsigned 64-bit ones as INT64 bit patterns
    // (with the logical type saying how to read them back), as Arrow's own writer does.
    match f.dtype {
        crate::DType::Bool => blocks!(BoolType, Bool, same),
        crate::DType::Uint8 => blocks!(Int32Type, Uint8, widen(i32::from)),
        crate::DType::Int8 => blocks!(Int32Type, Int8, widen(i32::from)),
        crate::DType::Uint16 => blocks!(Int32Type, Uint16, widen(i32::from)),
        crate::DType::Int16 => blocks!(Int32Type, Int16, widen(i32::from)),
        crate::DType::Uint32 => blocks!(Int32Type, Uint32, widen(|x: u32| x as i32)),
        crate::DType::Int32 => blocks!(Int32Type, Int32, same),
        crate::DType::Uint64 => blocks!(Int64Type, Uint64, widen(|x: u64| x as i64)),
        crate::DType::Int64 => blocks!(Int64Type, Int64, same),
        crate::DType::Float32 => blocks!(FloatType, Float32, same),
        crate::DType::Float64 => blocks!(DoubleType, Float64, same),
    }
    col.close()?;
    Ok(())
}

/// Values a non-image feature is written in at a time (see [`write_feature`]).
const WRITE_BLOCK_VALUES: usize = 1 << 20;
