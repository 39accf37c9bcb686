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
    // Fixed-length lists: every value present, a new row every `n` values.
    let n = f.elements();
    let total = rows * n;
    let (def, rep) = if f.shape.is_empty() {
        (None, None)
    } else {
        let def = vec![descr.max_def_level(); total];
        let rep: Vec<i16> = (0..total)
            .map(|i| if i % n == 0 { 0 } else { descr.max_rep_level() })
            .collect();
        (Some(def), Some(rep))
    };
    let (def, rep) = (def.as_deref(), rep.as_deref());
    macro_rules! cat {
        ($variant:ident, $conv:expr) => {{
            let mut out = Vec::with_capacity(total);
            for v in &vals {
                let Values::$variant(x) = v else {
                    unreachable!("dtype checked in write_episode")
                };
                out.extend(x.iter().map($conv));
            }
            out
        }};
    }
    // Parquet stores 8-32 bit integers as INT32 and unsigned 64-bit ones as INT64 bit patterns
    // (with the logical type saying how to read them back), as Arrow's own writer does.
    match f.dtype {
        crate::DType::Bool => write_leaf::<BoolType>(rg, &cat!(Bool, |&x| x), def, rep),
        crate::DType::Uint8 => {
            write_leaf::<Int32Type>(rg, &cat!(Uint8, |&x| i32::from(x)), def, rep)
        }
        crate::DType::Int8 => write_leaf::<Int32Type>(rg, &cat!(Int8, |&x| i32::from(x)), def, rep),
        crate::DType::Uint16 => {
            write_leaf::<Int32Type>(rg, &cat!(Uint16, |&x| i32::from(x)), def, rep)
        }
        crate::DType::Int16 => {
            write_leaf::<Int32Type>(rg, &cat!(Int16, |&x| i32::from(x)), def, rep)
        }
        crate::DType::Uint32 => write_leaf::<Int32Type>(rg, &cat!(Uint32, |&x| x as i32), def, rep),
        crate::DType::Int32 => write_leaf::<Int32Type>(rg, &cat!(Int32, |&x| x), def, rep),
        crate::DType::Uint64 => write_leaf::<Int64Type>(rg, &cat!(Uint64, |&x| x as i64), def, rep),
        crate::DType::Int64 => write_leaf::<Int64Type>(rg, &cat!(Int64, |&x| x), def, rep),
        crate::DType::Float32 => write_leaf::<FloatType>(rg, &cat!(Float32, |&x| x), def, rep),
        crate::DType::Float64 => write_leaf::<DoubleType>(rg, &cat!(Float64, |&x| x), def, rep),
    }
}
