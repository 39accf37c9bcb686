//! Reading a store: [`Store`] opens the manifest and the episode table, then reads frames by
//! episode (one row group of one part) or column by column over all parts.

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
}

impl Store {
    /// Opens the store at `root`. Fails with [`Error::NotAStore`] when there is no committed
    /// manifest.
    pub fn open(root: &Path) -> Result<Store> {
        if !root.is_dir() {
            return Err(Error::NotAStore {
                path: root.to_path_buf(),
                why: "no such directory".into(),
            });
        }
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
        let episodes = read_episodes(root)?;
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
        })
    }

    /// The store directory.
    pub fn root(&self) -> &Path {
        &self.root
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

    /// Reads `stats.json`.
    pub fn stats(&self) -> Result<StoreStats> {
        let p = self.root.join(STATS_FILE);
        let b = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
        serde_json::from_slice(&b).map_err(|e| Error::Corrupt {
            file: STATS_FILE.into(),
            what: e.to_string(),
        })
    }

    /// Bytes of all files listed in the manifest, plus the manifest.
    pub fn size_on_disk(&self) -> u64 {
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

    fn read_episode_projected(
        &self,
        index: usize,
        features: Option<&[usize]>,
    ) -> Result<RecordBatch> {
        let e = self
            .episodes
            .get(index)
            .ok_or(Error::NoSuchEpisode(index as u64))?;
        let rel = part_path(e.part as usize);
        let path = self.root.join(&rel);
        let file = File::open(&path).map_err(|err| Error::io(&path, err))?;
        let meta = self.part_metadata(e.part, &file)?;
        let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(file, meta);
        let builder = match features {
            // By root position, as in for_each_column_values.
            Some(f) => {
                let mask =
                    ProjectionMask::roots(builder.parquet_schema(), f.iter().map(|&i| 3 + i));
                builder.with_projection(mask)
            }
            None => builder,
        };
        // Only the episode's rows of its row group: with the offset index, pages outside the
        // selection are not even decompressed.
        let off = self.offset_in_group[index];
        let len = e.length as usize;
        let selection = RowSelection::from(vec![RowSelector::skip(off), RowSelector::select(len)]);
        let reader = builder
            .with_row_groups(vec![e.row_group as usize])
            .with_row_selection(selection)
            .with_batch_size(len.max(1))
            .build()?;
        let batches: Vec<RecordBatch> = reader.collect::<std::result::Result<_, _>>()?;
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

    /// The footer and page index of a part, read once and cached.
    fn part_metadata(&self, part: u32, file: &File) -> Result<ArrowReaderMetadata> {
        if let Some(m) = self
            .part_meta
            .lock()
            .ok()
            .and_then(|c| c.get(&part).cloned())
        {
            return Ok(m);
        }
        let opts = ArrowReaderOptions::new().with_page_index_policy(PageIndexPolicy::Optional);
        let m = ArrowReaderMetadata::load(file, opts)?;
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
        if features.is_empty() {
            return Ok(());
        }
        let mut parts: Vec<u32> = self.episodes.iter().map(|e| e.part).collect();
        parts.dedup();
        for p in parts {
            let path = self.root.join(part_path(p as usize));
            let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
            let b = ParquetRecordBatchReaderBuilder::try_new(file)?;
            // By root position (the three index columns, then the features): feature names
            // contain dots, which ProjectionMask::columns would read as path separators.
            let mask = ProjectionMask::roots(b.parquet_schema(), features.iter().map(|&i| 3 + i));
            for batch in b.with_projection(mask).build()? {
                let batch = batch?;
                for &i in features {
                    let feat = &self.manifest.features[i];
                    let col = batch
                        .column_by_name(&feat.name)
                        .ok_or_else(|| Error::Corrupt {
                            file: part_path(p as usize),
                            what: format!("no column {:?}", feat.name),
                        })?;
                    f(i, &values_from_arrow(feat, col)?);
                }
            }
        }
        Ok(())
    }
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
