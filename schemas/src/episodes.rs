//! `episodes.parquet`: one row per episode, the index that makes single-episode reads cheap.
//!
//! Besides the global row range, each record names the frame part and row group that hold the
//! episode, so a reader opens one file and decodes one row group; the frames of an episode never
//! straddle a row group.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, Int32Array, Int64Array, ListArray, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;

use crate::fsutil::HashingWriter;
use crate::manifest::{FileEntry, EPISODES_FILE};
use crate::{Error, Result};

/// One episode of the store.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeRecord {
    /// 0-based, contiguous, in source order.
    pub episode_index: u64,
    /// The episode's name in its source (`demo_10`).
    pub source_name: String,
    /// Frames.
    pub length: u64,
    /// First global row (inclusive).
    pub from_row: u64,
    /// Last global row (exclusive).
    pub to_row: u64,
    /// Frame part holding it (`frames/part-{part:05}.parquet`).
    pub part: u32,
    /// Row group inside that part.
    pub row_group: u32,
    /// Splits / filter keys it belongs to (robomimic `mask/<key>`).
    pub splits: Vec<String>,
    /// Per-episode source metadata as a JSON object (robomimic demo attributes such as
    /// `model_file`).
    pub metadata: String,
}

/// Arrow schema of `episodes.parquet`.
pub fn episodes_schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("source_name", DataType::Utf8, false),
        Field::new("length", DataType::Int64, false),
        Field::new("from_row", DataType::Int64, false),
        Field::new("to_row", DataType::Int64, false),
        Field::new("part", DataType::Int32, false),
        Field::new("row_group", DataType::Int32, false),
        Field::new(
            "splits",
            DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
            false,
        ),
        Field::new("metadata", DataType::Utf8, false),
    ]))
}

/// The episode table as one Arrow batch ([`episodes_schema`]): what `episodes.parquet` holds, and
/// what the Python package hands to pyarrow.
pub fn episodes_batch(eps: &[EpisodeRecord]) -> Result<RecordBatch> {
    let i64s = |f: &dyn Fn(&EpisodeRecord) -> u64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            eps.iter().map(|e| f(e) as i64),
        ))
    };
    let mut splits = ListBuilder::new(StringBuilder::new());
    for e in eps {
        for s in &e.splits {
            splits.values().append_value(s);
        }
        splits.append(true);
    }
    Ok(RecordBatch::try_new(
        episodes_schema(),
        vec![
            i64s(&|e| e.episode_index),
            Arc::new(StringArray::from_iter_values(
                eps.iter().map(|e| e.source_name.as_str()),
            )),
            i64s(&|e| e.length),
            i64s(&|e| e.from_row),
            i64s(&|e| e.to_row),
            Arc::new(Int32Array::from_iter_values(
                eps.iter().map(|e| e.part as i32),
            )),
            Arc::new(Int32Array::from_iter_values(
                eps.iter().map(|e| e.row_group as i32),
            )),
            Arc::new(splits.finish()),
            Arc::new(StringArray::from_iter_values(
                eps.iter().map(|e| e.metadata.as_str()),
            )),
        ],
    )?)
}

/// Writes the episode table to `root/episodes.parquet` (fsynced) and returns its file entry.
pub fn write_episodes(root: &Path, eps: &[EpisodeRecord]) -> Result<FileEntry> {
    let batch = episodes_batch(eps)?;
    let path = root.join(EPISODES_FILE);
    let file = File::create(&path).map_err(|e| Error::io(&path, e))?;
    let mut w = ArrowWriter::try_new(
        HashingWriter::new(file),
        batch.schema(),
        Some(crate::writer::writer_properties(&[], 3)),
    )?;
    w.write(&batch)?;
    let (file, blake3, bytes) = w.into_inner()?.finish();
    file.sync_all().map_err(|e| Error::io(&path, e))?;
    Ok(FileEntry {
        path: EPISODES_FILE.into(),
        bytes,
        blake3,
    })
}

/// Reads `root/episodes.parquet`.
pub fn read_episodes(root: &Path) -> Result<Vec<EpisodeRecord>> {
    let path = root.join(EPISODES_FILE);
    let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
    read_episodes_from(file)
}

/// Reads an episode table from `r` (a file, or the bytes of a remote store's table).
pub fn read_episodes_from<R: parquet::file::reader::ChunkReader + 'static>(
    r: R,
) -> Result<Vec<EpisodeRecord>> {
    crate::pq::guard(|| read_episodes_unguarded(r)).unwrap_or_else(|what| {
        Err(Error::Corrupt {
            file: EPISODES_FILE.into(),
            what,
        })
    })
}

fn read_episodes_unguarded<R: parquet::file::reader::ChunkReader + 'static>(
    file: R,
) -> Result<Vec<EpisodeRecord>> {
    let bad = |what: &str| Error::Corrupt {
        file: EPISODES_FILE.into(),
        what: what.to_string(),
    };
    let pq = |e: parquet::errors::ParquetError| Error::Corrupt {
        file: EPISODES_FILE.into(),
        what: e.to_string(),
    };
    let reader = crate::pq::open_reader(file)
        .map_err(|what| Error::Corrupt {
            file: EPISODES_FILE.into(),
            what,
        })?
        .build()
        .map_err(pq)?;
    let mut out = Vec::new();
    for batch in reader {
        let b = batch.map_err(|e| Error::Corrupt {
            file: EPISODES_FILE.into(),
            what: e.to_string(),
        })?;
        let col = |name: &str| {
            b.column_by_name(name)
                .ok_or_else(|| bad(&format!("no column {name:?}")))
        };
        let i64c = |name: &str| -> Result<Int64Array> {
            col(name)?
                .as_any()
                .downcast_ref::<Int64Array>()
                .cloned()
                .ok_or_else(|| bad(&format!("{name} is not int64")))
        };
        let i32c = |name: &str| -> Result<Int32Array> {
            col(name)?
                .as_any()
                .downcast_ref::<Int32Array>()
                .cloned()
                .ok_or_else(|| bad(&format!("{name} is not int32")))
        };
        let strc = |name: &str| -> Result<StringArray> {
            col(name)?
                .as_any()
                .downcast_ref::<StringArray>()
                .cloned()
                .ok_or_else(|| bad(&format!("{name} is not utf8")))
        };
        let (idx, len, from, to) = (
            i64c("episode_index")?,
            i64c("length")?,
            i64c("from_row")?,
            i64c("to_row")?,
        );
        let (part, rg) = (i32c("part")?, i32c("row_group")?);
        let (name, meta) = (strc("source_name")?, strc("metadata")?);
        let splits = col("splits")?
            .as_any()
            .downcast_ref::<ListArray>()
            .cloned()
            .ok_or_else(|| bad("splits is not a list"))?;
        for r in 0..b.num_rows() {
            let sv = splits.value(r);
            let sv = sv
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| bad("splits items are not utf8"))?;
            out.push(EpisodeRecord {
                episode_index: idx.value(r) as u64,
                source_name: name.value(r).to_string(),
                length: len.value(r) as u64,
                from_row: from.value(r) as u64,
                to_row: to.value(r) as u64,
                part: part.value(r) as u32,
                row_group: rg.value(r) as u32,
                splits: (0..sv.len()).map(|i| sv.value(i).to_string()).collect(),
                metadata: meta.value(r).to_string(),
            });
        }
    }
    Ok(out)
}
