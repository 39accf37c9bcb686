//! LeRobot v2.1 and v3.0 datasets → store episodes.
//!
//! Layout read (REFERENCE §5): `meta/info.json` (codebase_version, fps, features, path
//! templates, splits); episodes from `meta/episodes.jsonl` (v2.x) or
//! `meta/episodes/chunk-*/file-*.parquet` (v3.x); tasks from `meta/tasks.jsonl` or
//! `meta/tasks.parquet`; frame data from one Parquet file per episode (v2.x) or many episodes per
//! file (v3.x, rows selected by `episode_index`); cameras from mp4 files (one per episode in
//! v2.x; concatenated in v3.x, the episode starting at `videos/<key>/from_timestamp`).
//!
//! Decisions:
//! - feature names are kept (`observation.state`, `observation.images.top`); LeRobot's bookkeeping
//!   columns (`timestamp`, `frame_index`, `episode_index`, `index`, `task_index`) are not
//!   features — timestamps become the episode's timestamps and tasks its metadata;
//! - `video` and `image` features become uint8 HWC image features (shape given as HWC or CHW,
//!   told apart by `names` or by where the 3 is); a video frame is found by its timestamp within
//!   LeRobot's 1e-4 s, and a video that is shorter than its episode is an error;
//! - everything that can be checked without decoding is checked at open: the features against the
//!   first data file's Parquet schema, every data file and video exists (missing videos are an
//!   error naming the first, or, with `--skip-missing-video`, those episodes are dropped with a
//!   warning), so a bad dataset fails before anything is written.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::*;
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use ptpdata_schemas::{DType, EpisodeData, Feature, FeatureKind, SourceInfo, Values};
use rayon::prelude::*;
use serde_json::Value as Json;

use crate::source::{DatasetPlan, EpisodePlan, OpenedSource, Source, SourceSettings};
use crate::{layout, Error, Result};

/// LeRobot's timestamp tolerance when matching video frames to data rows.
pub const VIDEO_TOLERANCE_S: f64 = 1e-4;

/// Columns LeRobot adds to every frame that are bookkeeping, not features.
const BOOKKEEPING: &[&str] = &[
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// The LeRobot source.
pub struct LerobotSource;

impl Source for LerobotSource {
    fn name(&self) -> &'static str {
        "lerobot"
    }

    fn expects(&self) -> &'static str {
        "a LeRobot v2.1 or v3.0 dataset directory (meta/info.json, data/, videos/)"
    }

    fn can_read(&self, path: &Path) -> bool {
        path.is_dir() && path.join("meta/info.json").is_file()
    }

    fn open(&self, path: &Path, settings: &SourceSettings) -> Result<Box<dyn OpenedSource>> {
        Ok(Box::new(Lerobot::open(path, settings)?))
    }
}

/// The on-disk layout generation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Version {
    /// v2.0 / v2.1: one file per episode.
    V2,
    /// v3.0: many episodes per file.
    V3,
}

/// Where a store feature comes from.
#[derive(Clone, Debug)]
enum Col {
    /// A data column (primitive or list).
    Data,
    /// A PNG-bytes `image` column (struct {bytes, path}).
    Png,
    /// An mp4 per episode / file.
    Video,
}

#[derive(Clone, Debug)]
struct LFeature {
    key: String,
    feature: Feature,
    col: Col,
}

#[derive(Clone, Debug)]
struct LEpisode {
    /// LeRobot's episode_index.
    index: u64,
    len: usize,
    data_file: PathBuf,
    /// Per video feature (in feature order): the file and the episode's start in it.
    videos: Vec<(PathBuf, f64)>,
}

/// An opened LeRobot dataset.
pub struct Lerobot {
    root: PathBuf,
    version: Version,
    plan: DatasetPlan,
    features: Vec<LFeature>,
    episodes: Vec<LEpisode>,
    /// Whether the data files have LeRobot's `timestamp` column (checked on the first at open).
    has_ts: bool,
    allow_nonfinite: bool,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

fn pq_err(file: &Path) -> impl FnOnce(parquet::errors::ParquetError) -> Error + '_ {
    move |e| layout(file, "parquet", format!("a readable Parquet file ({e})"))
}

/// Opens a data or meta Parquet file, its footer checked (see `ptpdata_schemas::pq`).
fn open_parquet(
    f: std::fs::File,
    file: &Path,
) -> Result<parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder<std::fs::File>> {
    ptpdata_schemas::pq::open(f)
        .map_err(|e| layout(file, "parquet", format!("a readable Parquet file ({e})")))
}

/// Metadata files larger than this are refused rather than read (a `meta/episodes.jsonl` of a
/// million episodes is ~100 MB).
const MAX_META_BYTES: u64 = 1 << 30;

fn read_json(path: &Path, what: &str) -> Result<Json> {
    let text =
        ptpdata_schemas::fsutil::read_regular_text(path, MAX_META_BYTES).map_err(io_err(path))?;
    if text.trim().is_empty() {
        return Err(layout(path, "file", format!("{what}; the file is empty")));
    }
    serde_json::from_str(&text).map_err(|e| layout(path, "file", format!("{what} ({e})")))
}

fn read_jsonl(path: &Path, what: &str) -> Result<Vec<Json>> {
    let text =
        ptpdata_schemas::fsutil::read_regular_text(path, MAX_META_BYTES).map_err(io_err(path))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        out.push(
            serde_json::from_str(line)
                .map_err(|e| layout(path, format!("line {}", n + 1), format!("{what} ({e})")))?,
        );
    }
    if out.is_empty() {
        return Err(layout(
            path,
            "file",
            format!("{what}; the file has no records"),
        ));
    }
    Ok(out)
}

/// Fills a LeRobot path template (`data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`).
fn fill_template(template: &str, vars: &[(&str, &str)], nums: &[(&str, u64)]) -> Option<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..].find('}')? + open;
        let spec = &rest[open + 1..close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        if let Some((_, v)) = vars.iter().find(|(n, _)| *n == name) {
            out.push_str(v);
        } else if let Some((_, v)) = nums.iter().find(|(n, _)| *n == name) {
            let width: usize = fmt
                .trim_start_matches('0')
                .trim_end_matches('d')
                .parse()
                .unwrap_or(0);
            if width > 32 {
                return None; // `{episode_index:0999999999d}` would be a gigabyte of zeros
            }
            out.push_str(&format!("{v:0width$}"));
        } else {
            return None;
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Some(out)
}

/// `root/rel` for a path that a filled `key` template of `info` names, refused unless it stays
/// inside the dataset: relative, with no `..` (and no root or drive prefix). Symbolic links
/// inside the dataset are followed as they are (the Hugging Face hub's cache links every file
/// to a blob outside the snapshot folder).
fn inside(root: &Path, rel: &str, info: &Path, key: &str) -> Result<PathBuf> {
    use std::path::Component;
    let p = Path::new(rel);
    if rel.contains('\0')
        || !p
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(layout(
            info,
            key,
            format!(
                "a relative path inside the dataset folder, without '..'; the template gives {rel:?}"
            ),
        ));
    }
    Ok(root.join(p))
}

fn dtype_from(name: &str) -> Option<DType> {
    Some(match name {
        "float32" => DType::Float32,
        "float64" => DType::Float64,
        "int64" => DType::Int64,
        "int32" => DType::Int32,
        "int16" => DType::Int16,
        "int8" => DType::Int8,
        "uint8" => DType::Uint8,
        "uint16" => DType::Uint16,
        "uint32" => DType::Uint32,
        "uint64" => DType::Uint64,
        "bool" => DType::Bool,
        _ => return None,
    })
}

fn kind_of(key: &str) -> FeatureKind {
    if key == "action" || key.starts_with("action.") {
        FeatureKind::Action
    } else if key.contains("reward") {
        FeatureKind::Reward
    } else if key.starts_with("observation.") {
        FeatureKind::State
    } else {
        FeatureKind::Other
    }
}

/// HWC shape and whether the dataset stores CHW.
fn image_shape(info: &Path, key: &str, f: &Json) -> Result<(Vec<usize>, bool)> {
    let shape: Vec<usize> = f
        .get("shape")
        .and_then(|s| serde_json::from_value(s.clone()).ok())
        .ok_or_else(|| {
            layout(
                info,
                format!("features.{key}.shape"),
                "a list of 3 integers",
            )
        })?;
    if shape.len() != 3 {
        return Err(layout(
            info,
            format!("features.{key}.shape"),
            format!("3 dimensions for an image, found {shape:?}"),
        ));
    }
    let names: Vec<String> = f
        .get("names")
        .and_then(|n| serde_json::from_value(n.clone()).ok())
        .unwrap_or_default();
    let chw = match names.first().map(|s| s.as_str()) {
        Some("channel") | Some("channels") => true,
        Some("height") => false,
        _ => shape[0] <= 4 && shape[2] > 4,
    };
    let hwc = if chw {
        vec![shape[1], shape[2], shape[0]]
    } else {
        shape
    };
    if hwc[2] != 3 {
        return Err(layout(
            info,
            format!("features.{key}.shape"),
            format!("3 (RGB) channels, found {}", hwc[2]),
        ));
    }
    Ok((hwc, chw))
}

fn parse_split(range: &str) -> Option<(u64, u64)> {
    let (a, b) = range.split_once(':')?;
    Some((a.trim().parse().ok()?, b.trim().parse().ok()?))
}

/// The files of `dir` ending in `ext`, recursively, sorted.
fn files_under(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().and_then(|x| x.to_str()) == Some(ext) {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// Reads the record batches of `file` with only `columns` (names; missing ones are an error).
/// With `episode`, only the row groups whose `episode_index` statistics may hold it are read: a
/// v3.0 data file holds many episodes, and reading it whole for each one would read it once per
/// episode.
fn read_parquet(file: &Path, columns: &[&str], episode: Option<u64>) -> Result<Vec<RecordBatch>> {
    let f = File::open(file).map_err(io_err(file))?;
    let mut b = open_parquet(f, file)?;
    if let Some(e) = episode {
        let col = b
            .parquet_schema()
            .columns()
            .iter()
            .position(|c| c.path().string() == "episode_index");
        if let Some(col) = col {
            let groups: Vec<usize> = b
                .metadata()
                .row_groups()
                .iter()
                .enumerate()
                .filter(|(_, rg)| match rg.column(col).statistics() {
                    Some(parquet::file::statistics::Statistics::Int64(st)) => {
                        match (st.min_opt(), st.max_opt()) {
                            (Some(&lo), Some(&hi)) => lo <= e as i64 && e as i64 <= hi,
                            _ => true,
                        }
                    }
                    _ => true,
                })
                .map(|(i, _)| i)
                .collect();
            b = b.with_row_groups(groups);
        }
    }
    let schema = b.schema().clone();
    let mut idx = Vec::new();
    for c in columns {
        match schema.index_of(c) {
            Ok(i) => idx.push(i),
            Err(_) => {
                return Err(layout(
                    file,
                    format!("column {c:?}"),
                    format!(
                        "the column (the file has {:?})",
                        schema
                            .fields()
                            .iter()
                            .map(|f| f.name().as_str())
                            .collect::<Vec<_>>()
                    ),
                ))
            }
        }
    }
    let mask = ProjectionMask::roots(b.parquet_schema(), idx);
    let reader = b
        .with_projection(mask)
        .with_batch_size(8192)
        .build()
        .map_err(pq_err(file))?;
    let mut out = Vec::new();
    for batch in reader {
        out.push(batch.map_err(|e| layout(file, "data", format!("readable rows ({e})")))?);
    }
    Ok(out)
}

/// The Arrow type a LeRobot feature is allowed to have in Parquet.
fn check_type(file: &Path, lf: &LFeature, dt: &DataType) -> Result<()> {
    let f = &lf.feature;
    let prim_ok = |t: &DataType| t == &f.dtype.arrow();
    let ok = match lf.col {
        Col::Video => true,
        Col::Png => {
            matches!(dt, DataType::Struct(fields) if fields.iter().any(|x| x.name() == "bytes"))
        }
        Col::Data => match dt {
            DataType::FixedSizeList(c, n) => prim_ok(c.data_type()) && *n as usize == f.elements(),
            DataType::List(c) | DataType::LargeList(c) => prim_ok(c.data_type()),
            t => f.elements() == 1 && prim_ok(t),
        },
    };
    if ok {
        Ok(())
    } else {
        Err(layout(
            file,
            format!("column {:?}", lf.key),
            format!(
                "{} values of {} per frame, as meta/info.json's features say; the Parquet column is {dt}",
                f.elements(),
                f.dtype.name()
            ),
        ))
    }
}

impl Lerobot {
    /// Opens the dataset at `root`.
    pub fn open(root: &Path, settings: &SourceSettings) -> Result<Lerobot> {
        let info_path = root.join("meta/info.json");
        let info = read_json(&info_path, "LeRobot's info.json")?;
        let cv = info
            .get("codebase_version")
            .and_then(|v| v.as_str())
            .ok_or_else(|| {
                layout(
                    &info_path,
                    "codebase_version",
                    "a string such as \"v2.1\" or \"v3.0\"",
                )
            })?
            .to_string();
        let version = if cv.starts_with("v2.") {
            Version::V2
        } else if cv.starts_with("v3.") {
            Version::V3
        } else {
            return Err(layout(
                &info_path,
                "codebase_version",
                format!("v2.0, v2.1 or v3.0, found {cv:?}"),
            ));
        };
        let fps = match info.get("fps") {
            None | Some(Json::Null) => None,
            Some(v) => match v.as_f64() {
                Some(f) if f > 0.0 && f.is_finite() => Some(f),
                _ => {
                    return Err(layout(
                        &info_path,
                        "fps",
                        format!("a positive frame rate, found {v}"),
                    ))
                }
            },
        };
        let chunks_size = info
            .get("chunks_size")
            .and_then(|v| v.as_u64())
            .unwrap_or(1000)
            .max(1);
        let data_tpl = info
            .get("data_path")
            .and_then(|v| v.as_str())
            .ok_or_else(|| layout(&info_path, "data_path", "a path template"))?
            .to_string();
        let video_tpl = info
            .get("video_path")
            .and_then(|v| v.as_str())
            .map(String::from);
        let feats = info
            .get("features")
            .and_then(|v| v.as_object())
            .ok_or_else(|| {
                layout(
                    &info_path,
                    "features",
                    "an object of feature name → {dtype, shape, names}",
                )
            })?;

        let mut warnings = Vec::new();
        let mut features = Vec::new();
        for (key, f) in feats {
            if BOOKKEEPING.contains(&key.as_str()) {
                continue;
            }
            if let Some(keys) = &settings.obs_keys {
                if key.starts_with("observation") && !keys.iter().any(|k| k == key) {
                    continue;
                }
            }
            let dtype = f.get("dtype").and_then(|v| v.as_str()).unwrap_or("");
            match dtype {
                "video" | "image" => {
                    if dtype == "video" && settings.no_video {
                        continue;
                    }
                    // Decoders hand out HWC whatever the dataset says its layout is.
                    let (shape, _chw) = image_shape(&info_path, key, f)?;
                    features.push(LFeature {
                        key: key.clone(),
                        feature: Feature {
                            name: key.clone(),
                            dtype: DType::Uint8,
                            shape,
                            kind: FeatureKind::Image,
                        },
                        col: if dtype == "video" {
                            Col::Video
                        } else {
                            Col::Png
                        },
                    });
                }
                other => {
                    let Some(dt) = dtype_from(other) else {
                        warnings.push(format!("feature {key:?} has dtype {other:?}, which a store cannot hold; skipped"));
                        continue;
                    };
                    let shape: Vec<usize> = f
                        .get("shape")
                        .and_then(|s| serde_json::from_value(s.clone()).ok())
                        .ok_or_else(|| {
                            layout(
                                &info_path,
                                format!("features.{key}.shape"),
                                "a list of integers",
                            )
                        })?;
                    features.push(LFeature {
                        key: key.clone(),
                        feature: Feature {
                            name: key.clone(),
                            dtype: dt,
                            shape,
                            kind: kind_of(key),
                        },
                        col: Col::Data,
                    });
                }
            }
        }
        if features.is_empty() {
            return Err(layout(
                &info_path,
                "features",
                "at least one feature besides LeRobot's bookkeeping columns",
            ));
        }
        if video_tpl.is_none() && features.iter().any(|f| matches!(f.col, Col::Video)) {
            return Err(layout(
                &info_path,
                "video_path",
                "a path template (the dataset has video features)",
            ));
        }
        let video_keys: Vec<&str> = features
            .iter()
            .filter(|f| matches!(f.col, Col::Video))
            .map(|f| f.key.as_str())
            .collect();

        // Tasks: index → text.
        let tasks = read_tasks(root, version)?;

        // Episodes.
        struct Raw {
            index: u64,
            len: usize,
            tasks: Vec<String>,
            data_file: PathBuf,
            videos: Vec<(PathBuf, f64)>,
        }
        let mut raw: Vec<Raw> = Vec::new();
        match version {
            Version::V2 => {
                let p = root.join("meta/episodes.jsonl");
                for (n, e) in read_jsonl(&p, "LeRobot's episodes.jsonl")?
                    .into_iter()
                    .enumerate()
                {
                    let index =
                        e.get("episode_index")
                            .and_then(|v| v.as_u64())
                            .ok_or_else(|| {
                                layout(&p, format!("line {}", n + 1), "an integer episode_index")
                            })?;
                    let len = e.get("length").and_then(|v| v.as_u64()).ok_or_else(|| {
                        layout(
                            &p,
                            format!("line {}", n + 1),
                            format!(
                                "a non-negative integer length, found {}",
                                e.get("length").unwrap_or(&Json::Null)
                            ),
                        )
                    })? as usize;
                    let etasks: Vec<String> = e
                        .get("tasks")
                        .and_then(|t| serde_json::from_value(t.clone()).ok())
                        .unwrap_or_default();
                    let chunk = index / chunks_size;
                    let data = fill_template(&data_tpl, &[], &[("episode_chunk", chunk), ("episode_index", index), ("chunk_index", chunk)])
                        .ok_or_else(|| layout(&info_path, "data_path", format!("a template with {{episode_chunk}} and {{episode_index}}, found {data_tpl:?}")))?;
                    let mut videos = Vec::new();
                    for k in &video_keys {
                        let tpl = video_tpl.as_deref().expect("checked above");
                        let v = fill_template(tpl, &[("video_key", k)], &[("episode_chunk", chunk), ("episode_index", index), ("chunk_index", chunk)])
                            .ok_or_else(|| layout(&info_path, "video_path", format!("a template with {{video_key}}, {{episode_chunk}} and {{episode_index}}, found {tpl:?}")))?;
                        videos.push((inside(root, &v, &info_path, "video_path")?, 0.0));
                    }
                    raw.push(Raw {
                        index,
                        len,
                        tasks: etasks,
                        data_file: inside(root, &data, &info_path, "data_path")?,
                        videos,
                    });
                }
            }
            Version::V3 => {
                let dir = root.join("meta/episodes");
                let files = files_under(&dir, "parquet");
                if files.is_empty() {
                    return Err(layout(
                        &dir,
                        "meta/episodes",
                        "chunk-XXX/file-XXX.parquet files (LeRobot v3.0 episode table); none found",
                    ));
                }
                for file in &files {
                    read_v3_episodes(
                        file,
                        &info_path,
                        &data_tpl,
                        video_tpl.as_deref(),
                        &video_keys,
                        root,
                        &mut |index, len, etasks, data_file, videos| {
                            raw.push(Raw {
                                index,
                                len,
                                tasks: etasks,
                                data_file,
                                videos,
                            });
                        },
                    )?;
                }
            }
        }
        if raw.is_empty() {
            return Err(layout(root, "episodes", "at least one episode"));
        }
        raw.sort_by_key(|r| r.index);
        if let Some(w) = raw.windows(2).find(|w| w[0].index == w[1].index) {
            return Err(layout(
                root,
                "episodes",
                format!("unique episode_index values; {} appears twice", w[0].index),
            ));
        }

        // Data files must exist; videos too (or their episodes are dropped, when asked).
        let mut missing_video: Vec<(u64, PathBuf)> = Vec::new();
        raw.retain(|r| match r.videos.iter().find(|(p, _)| !p.is_file()) {
            Some((p, _)) => {
                missing_video.push((r.index, p.clone()));
                false
            }
            None => true,
        });
        if !missing_video.is_empty() {
            if settings.skip_missing_video {
                warnings.push(format!(
                    "{} episode(s) skipped because a video file is missing (first: episode {} → {})",
                    missing_video.len(),
                    missing_video[0].0,
                    missing_video[0].1.display()
                ));
            } else {
                let (ep, p) = &missing_video[0];
                return Err(Error::MissingVideo {
                    file: p.clone(),
                    episode: *ep,
                    missing: missing_video.len(),
                });
            }
        }
        if raw.is_empty() {
            return Err(layout(
                root,
                "videos",
                "at least one episode whose videos are all present",
            ));
        }
        for r in &raw {
            if !r.data_file.is_file() {
                return Err(layout(
                    &r.data_file,
                    format!("episode {}", r.index),
                    "the episode's Parquet data file (it does not exist)",
                ));
            }
        }

        // Every episode's length against the rows its data file really has (its footer's row
        // count), before anything is sized by it: a length of 5.6e13 in the episode table would
        // otherwise be an allocation that aborts the process.
        {
            let mut claimed: BTreeMap<&Path, (u64, u64)> = BTreeMap::new();
            for r in &raw {
                let c = claimed.entry(r.data_file.as_path()).or_insert((0, r.index));
                c.0 = c.0.saturating_add(r.len as u64);
            }
            for (file, (sum, first)) in claimed {
                let f = File::open(file).map_err(io_err(file))?;
                let rows = open_parquet(f, file)?.metadata().file_metadata().num_rows();
                let rows = u64::try_from(rows).unwrap_or(0);
                if sum > rows {
                    let (what, source) = match version {
                        Version::V2 => ("meta/episodes.jsonl", format!("episode {first}'s length")),
                        Version::V3 => (
                            "meta/episodes/",
                            "the lengths of the episodes it holds".to_string(),
                        ),
                    };
                    return Err(layout(
                        file,
                        format!("episode {first}"),
                        format!(
                            "at least {sum} rows, as {source} in {what} says; the file has {rows}"
                        ),
                    ));
                }
            }
        }

        // The features against the first data file's schema.
        let has_ts = {
            let file = &raw[0].data_file;
            let f = File::open(file).map_err(io_err(file))?;
            let b = open_parquet(f, file)?;
            let schema = b.schema();
            for lf in &features {
                if matches!(lf.col, Col::Video) {
                    continue;
                }
                let field = schema.field_with_name(&lf.key).map_err(|_| {
                    layout(
                        file,
                        format!("column {:?}", lf.key),
                        "the column meta/info.json's features name (it is not in the file)",
                    )
                })?;
                check_type(file, lf, field.data_type())?;
            }
            let has_ts = schema.field_with_name("timestamp").is_ok();
            if !has_ts && !video_keys.is_empty() {
                return Err(layout(
                    file,
                    "column \"timestamp\"",
                    "the timestamp column (needed to find video frames)",
                ));
            }
            has_ts
        };

        let splits: Vec<(String, (u64, u64))> = info
            .get("splits")
            .and_then(|v| v.as_object())
            .map(|o| {
                o.iter()
                    .filter_map(|(k, v)| Some((k.clone(), parse_split(v.as_str()?)?)))
                    .collect()
            })
            .unwrap_or_default();
        let episodes_plan = raw
            .iter()
            .map(|r| EpisodePlan {
                source_name: format!("episode_{:06}", r.index),
                len: r.len,
                splits: splits
                    .iter()
                    .filter(|(_, (a, b))| r.index >= *a && r.index < *b)
                    .map(|(k, _)| k.clone())
                    .collect(),
                metadata: serde_json::json!({
                    "episode_index": r.index,
                    "tasks": if r.tasks.is_empty() { Json::Null } else { serde_json::json!(r.tasks) },
                }),
            })
            .collect();
        let _ = &tasks;
        let plan = DatasetPlan {
            dataset_name: root
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "lerobot".into()),
            fps,
            env: serde_json::json!({
                "lerobot": {
                    "codebase_version": cv,
                    "robot_type": info.get("robot_type").cloned().unwrap_or(Json::Null),
                    "tasks": tasks,
                }
            }),
            features: features.iter().map(|f| f.feature.clone()).collect(),
            episodes: episodes_plan,
            sources: vec![SourceInfo {
                path: std::fs::canonicalize(root)
                    .unwrap_or_else(|_| root.to_path_buf())
                    .display()
                    .to_string(),
                format: "lerobot".into(),
                blake3: String::new(),
                bytes: 0,
                episodes: raw.len() as u64,
            }],
            warnings,
        };
        let episodes = raw
            .into_iter()
            .map(|r| LEpisode {
                index: r.index,
                len: r.len,
                data_file: r.data_file,
                videos: r.videos,
            })
            .collect();
        Ok(Lerobot {
            root: root.to_path_buf(),
            version,
            plan,
            features,
            episodes,
            has_ts,
            allow_nonfinite: settings.allow_nonfinite,
        })
    }
}

/// `meta/tasks.jsonl` (v2) or `meta/tasks.parquet` (v3) as index → task; missing is not an error.
fn read_tasks(root: &Path, version: Version) -> Result<BTreeMap<u64, String>> {
    let mut out = BTreeMap::new();
    match version {
        Version::V2 => {
            let p = root.join("meta/tasks.jsonl");
            if p.is_file() {
                for (n, t) in read_jsonl(&p, "LeRobot's tasks.jsonl")?
                    .into_iter()
                    .enumerate()
                {
                    let i = t.get("task_index").and_then(|v| v.as_u64());
                    let s = t.get("task").and_then(|v| v.as_str());
                    match (i, s) {
                        (Some(i), Some(s)) => {
                            out.insert(i, s.to_string());
                        }
                        _ => {
                            return Err(layout(
                                &p,
                                format!("line {}", n + 1),
                                "{\"task_index\": int, \"task\": str}",
                            ))
                        }
                    }
                }
            }
        }
        Version::V3 => {
            let p = root.join("meta/tasks.parquet");
            if p.is_file() {
                let f = File::open(&p).map_err(io_err(&p))?;
                let b = open_parquet(f, &p)?;
                let schema = b.schema().clone();
                let ti = schema
                    .index_of("task_index")
                    .map_err(|_| layout(&p, "column \"task_index\"", "the task_index column"))?;
                let si = ["task", "__index_level_0__"]
                    .iter()
                    .find_map(|n| schema.index_of(n).ok())
                    .or_else(|| {
                        schema.fields().iter().position(|f| {
                            matches!(f.data_type(), DataType::Utf8 | DataType::LargeUtf8)
                        })
                    })
                    .ok_or_else(|| {
                        layout(
                            &p,
                            "columns",
                            "a task string column (task or the pandas index)",
                        )
                    })?;
                for batch in b.build().map_err(pq_err(&p))? {
                    let batch =
                        batch.map_err(|e| layout(&p, "rows", format!("readable rows ({e})")))?;
                    let idx = int_column(&p, "task_index", batch.column(ti))?;
                    let strs = string_column(&p, "task", batch.column(si))?;
                    for (i, s) in idx.into_iter().zip(strs) {
                        out.insert(i, s);
                    }
                }
            }
        }
    }
    Ok(out)
}

fn int_column(file: &Path, name: &str, a: &ArrayRef) -> Result<Vec<u64>> {
    let bad = || {
        layout(
            file,
            format!("column {name:?}"),
            format!("integers, found {}", a.data_type()),
        )
    };
    // A negative value (a length of -1) is an error here, not a huge unsigned number that a
    // later allocation aborts on.
    let negative = |at: usize, v: i64| {
        layout(
            file,
            format!("column {name:?} row {at}"),
            format!("a non-negative integer, found {v}"),
        )
    };
    if a.null_count() > 0 {
        return Err(layout(
            file,
            format!("column {name:?}"),
            "integers without nulls",
        ));
    }
    Ok(match a.data_type() {
        DataType::Int64 => {
            let v = a.as_primitive::<Int64Type>().values();
            if let Some(at) = v.iter().position(|&x| x < 0) {
                return Err(negative(at, v[at]));
            }
            v.iter().map(|&v| v as u64).collect()
        }
        DataType::Int32 => {
            let v = a.as_primitive::<Int32Type>().values();
            if let Some(at) = v.iter().position(|&x| x < 0) {
                return Err(negative(at, v[at] as i64));
            }
            v.iter().map(|&v| v as u64).collect()
        }
        DataType::UInt64 => a.as_primitive::<UInt64Type>().values().to_vec(),
        DataType::UInt32 => a
            .as_primitive::<UInt32Type>()
            .values()
            .iter()
            .map(|&v| v as u64)
            .collect(),
        _ => return Err(bad()),
    })
}

fn float_column(file: &Path, name: &str, a: &ArrayRef) -> Result<Vec<f64>> {
    Ok(match a.data_type() {
        DataType::Float64 => a.as_primitive::<Float64Type>().values().to_vec(),
        DataType::Float32 => a
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect(),
        _ => {
            return Err(layout(
                file,
                format!("column {name:?}"),
                format!("floats, found {}", a.data_type()),
            ))
        }
    })
}

fn string_column(file: &Path, name: &str, a: &ArrayRef) -> Result<Vec<String>> {
    Ok(match a.data_type() {
        DataType::Utf8 => a
            .as_string::<i32>()
            .iter()
            .map(|s| s.unwrap_or("").to_string())
            .collect(),
        DataType::LargeUtf8 => a
            .as_string::<i64>()
            .iter()
            .map(|s| s.unwrap_or("").to_string())
            .collect(),
        _ => {
            return Err(layout(
                file,
                format!("column {name:?}"),
                format!("strings, found {}", a.data_type()),
            ))
        }
    })
}

type EpisodeSink<'a> = dyn FnMut(u64, usize, Vec<String>, PathBuf, Vec<(PathBuf, f64)>) + 'a;

/// One `meta/episodes/chunk-*/file-*.parquet` of a v3.0 dataset.
fn read_v3_episodes(
    file: &Path,
    info_path: &Path,
    data_tpl: &str,
    video_tpl: Option<&str>,
    video_keys: &[&str],
    root: &Path,
    sink: &mut EpisodeSink<'_>,
) -> Result<()> {
    let f = File::open(file).map_err(io_err(file))?;
    let b = open_parquet(f, file)?;
    let schema = b.schema().clone();
    let col = |name: &str| {
        schema.index_of(name).map_err(|_| {
            layout(
                file,
                format!("column {name:?}"),
                "the column (LeRobot v3.0 episode table)",
            )
        })
    };
    let ei = col("episode_index")?;
    let li = col("length")?;
    let dci = col("data/chunk_index")?;
    let dfi = col("data/file_index")?;
    let ti = schema.index_of("tasks").ok();
    let mut vcols = Vec::new();
    for k in video_keys {
        vcols.push((
            col(&format!("videos/{k}/chunk_index"))?,
            col(&format!("videos/{k}/file_index"))?,
            col(&format!("videos/{k}/from_timestamp"))?,
        ));
    }
    for batch in b.build().map_err(pq_err(file))? {
        let batch = batch.map_err(|e| layout(file, "rows", format!("readable rows ({e})")))?;
        let idx = int_column(file, "episode_index", batch.column(ei))?;
        let len = int_column(file, "length", batch.column(li))?;
        let dc = int_column(file, "data/chunk_index", batch.column(dci))?;
        let df = int_column(file, "data/file_index", batch.column(dfi))?;
        let mut vs = Vec::new();
        for (c, fi, from) in &vcols {
            vs.push((
                int_column(file, "videos/*/chunk_index", batch.column(*c))?,
                int_column(file, "videos/*/file_index", batch.column(*fi))?,
                float_column(file, "videos/*/from_timestamp", batch.column(*from))?,
            ));
        }
        let tasks_col = ti.map(|t| batch.column(t).clone());
        for r in 0..batch.num_rows() {
            let data = fill_template(
                data_tpl,
                &[],
                &[("chunk_index", dc[r]), ("file_index", df[r])],
            )
            .ok_or_else(|| {
                layout(
                    info_path,
                    "data_path",
                    format!(
                        "a template with {{chunk_index}} and {{file_index}}, found {data_tpl:?}"
                    ),
                )
            })?;
            let mut videos = Vec::new();
            for (k, (c, fi, from)) in video_keys.iter().zip(&vs) {
                let tpl = video_tpl.expect("checked by the caller");
                let v = fill_template(tpl, &[("video_key", k)], &[("chunk_index", c[r]), ("file_index", fi[r])])
                    .ok_or_else(|| layout(info_path, "video_path", format!("a template with {{video_key}}, {{chunk_index}} and {{file_index}}, found {tpl:?}")))?;
                videos.push((inside(root, &v, info_path, "video_path")?, from[r]));
            }
            let tasks = match &tasks_col {
                Some(a) => match a.data_type() {
                    DataType::List(_) => {
                        let l = a.as_list::<i32>();
                        string_column(file, "tasks", &l.value(r)).unwrap_or_default()
                    }
                    DataType::LargeList(_) => {
                        let l = a.as_list::<i64>();
                        string_column(file, "tasks", &l.value(r)).unwrap_or_default()
                    }
                    _ => Vec::new(),
                },
                None => Vec::new(),
            };
            let data_file = inside(root, &data, info_path, "data_path")?;
            sink(idx[r], len[r] as usize, tasks, data_file, videos);
        }
    }
    Ok(())
}

/// The child values of rows `start..start+len` of a (large) list column, checking that each row
/// holds `n` values: (child array, first child index, child count).
fn list_rows<O: arrow_array::OffsetSizeTrait>(
    l: &arrow_array::GenericListArray<O>,
    start: usize,
    len: usize,
    n: usize,
) -> std::result::Result<(ArrayRef, usize, usize), String> {
    let off = l.value_offsets();
    for r in start..start + len {
        let k = (off[r + 1] - off[r]).as_usize();
        if k != n {
            return Err(format!("{n} values per frame, row {r} has {k}"));
        }
    }
    Ok((l.values().clone(), off[start].as_usize(), len * n))
}

/// Appends rows `start..start+len` of a data column to `out`, checking the per-frame size.
fn append_rows(
    file: &Path,
    lf: &LFeature,
    a: &dyn Array,
    start: usize,
    len: usize,
    out: &mut Values,
) -> Result<()> {
    let n = lf.feature.elements();
    let bad = |what: String| layout(file, format!("column {:?}", lf.key), what);
    if a.slice(start, len).null_count() > 0 {
        return Err(bad("no null values".into()));
    }
    let (child, cstart, clen): (ArrayRef, usize, usize) = match a.data_type() {
        DataType::FixedSizeList(_, _) => {
            let l = a.as_fixed_size_list();
            (l.values().clone(), l.value_offset_at(start), len * n)
        }
        DataType::List(_) => list_rows(a.as_list::<i32>(), start, len, n).map_err(bad)?,
        DataType::LargeList(_) => list_rows(a.as_list::<i64>(), start, len, n).map_err(bad)?,
        _ => (arrow_array::make_array(a.to_data()), start, len),
    };
    macro_rules! ext {
        ($v:ident, $t:ty) => {
            $v.extend_from_slice(&child.as_primitive::<$t>().values()[cstart..cstart + clen])
        };
    }
    match (out, child.data_type()) {
        (Values::Float32(v), DataType::Float32) => ext!(v, Float32Type),
        (Values::Float64(v), DataType::Float64) => ext!(v, Float64Type),
        (Values::Int64(v), DataType::Int64) => ext!(v, Int64Type),
        (Values::Int32(v), DataType::Int32) => ext!(v, Int32Type),
        (Values::Int16(v), DataType::Int16) => ext!(v, Int16Type),
        (Values::Int8(v), DataType::Int8) => ext!(v, Int8Type),
        (Values::Uint8(v), DataType::UInt8) => ext!(v, UInt8Type),
        (Values::Uint16(v), DataType::UInt16) => ext!(v, UInt16Type),
        (Values::Uint32(v), DataType::UInt32) => ext!(v, UInt32Type),
        (Values::Uint64(v), DataType::UInt64) => ext!(v, UInt64Type),
        (Values::Bool(v), DataType::Boolean) => {
            let b = child.as_boolean();
            v.extend((cstart..cstart + clen).map(|i| b.value(i)));
        }
        (_, t) => {
            return Err(bad(format!(
                "{} values, as meta/info.json says; the data are {t}",
                lf.feature.dtype.name()
            )))
        }
    }
    Ok(())
}

fn empty_values(dtype: DType, cap: usize) -> Values {
    match dtype {
        DType::Bool => Values::Bool(Vec::with_capacity(cap)),
        DType::Uint8 => Values::Uint8(Vec::with_capacity(cap)),
        DType::Int8 => Values::Int8(Vec::with_capacity(cap)),
        DType::Uint16 => Values::Uint16(Vec::with_capacity(cap)),
        DType::Int16 => Values::Int16(Vec::with_capacity(cap)),
        DType::Uint32 => Values::Uint32(Vec::with_capacity(cap)),
        DType::Int32 => Values::Int32(Vec::with_capacity(cap)),
        DType::Uint64 => Values::Uint64(Vec::with_capacity(cap)),
        DType::Int64 => Values::Int64(Vec::with_capacity(cap)),
        DType::Float32 => Values::Float32(Vec::with_capacity(cap)),
        DType::Float64 => Values::Float64(Vec::with_capacity(cap)),
    }
}

/// Decodes PNG bytes into RGB8 HWC of the given shape.
fn decode_png(
    file: &Path,
    key: &str,
    row: usize,
    bytes: &[u8],
    shape: &[usize],
    out: &mut Vec<u8>,
) -> Result<()> {
    let bad = |what: String| layout(file, format!("column {key:?}, row {row}"), what);
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec
        .read_info()
        .map_err(|e| bad(format!("a PNG image ({e})")))?;
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| bad(format!("a PNG image ({e})")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    if h != shape[0] || w != shape[1] {
        return Err(bad(format!(
            "a {}×{} image, as meta/info.json says; the PNG is {w}×{h}",
            shape[1], shape[0]
        )));
    }
    let ch = info.color_type.samples();
    let px = &buf[..info.buffer_size()];
    for p in px.chunks_exact(ch) {
        match ch {
            1 | 2 => out.extend_from_slice(&[p[0], p[0], p[0]]),
            _ => out.extend_from_slice(&p[..3]),
        }
    }
    Ok(())
}

impl OpenedSource for Lerobot {
    fn plan(&self) -> &DatasetPlan {
        &self.plan
    }

    fn provenance(&self) -> Result<Vec<SourceInfo>> {
        // blake3 over (relative path, bytes) of every metadata, data and video file read.
        let mut files = files_under(&self.root.join("meta"), "json");
        files.extend(files_under(&self.root.join("meta"), "jsonl"));
        files.extend(files_under(&self.root.join("meta"), "parquet"));
        let mut seen = std::collections::BTreeSet::new();
        for e in &self.episodes {
            seen.insert(e.data_file.clone());
            for (v, _) in &e.videos {
                seen.insert(v.clone());
            }
        }
        files.extend(seen);
        files.sort();
        files.dedup();
        let hashes: Vec<Result<(String, u64, String)>> = files
            .par_iter()
            .map(|p| {
                let bytes = std::fs::read(p).map_err(io_err(p))?;
                let rel = p
                    .strip_prefix(&self.root)
                    .unwrap_or(p)
                    .display()
                    .to_string();
                Ok((
                    rel,
                    bytes.len() as u64,
                    blake3::hash(&bytes).to_hex().to_string(),
                ))
            })
            .collect();
        let mut h = blake3::Hasher::new();
        let mut total = 0u64;
        for r in hashes {
            let (rel, n, hex) = r?;
            total += n;
            h.update(rel.as_bytes());
            h.update(b"\0");
            h.update(hex.as_bytes());
            h.update(b"\n");
        }
        let mut s = self.plan.sources.clone();
        s[0].blake3 = h.finalize().to_hex().to_string();
        s[0].bytes = total;
        Ok(s)
    }

    fn read_episode(&self, index: usize) -> Result<EpisodeData> {
        let ep = &self.episodes[index];
        let file = &ep.data_file;
        let mut names: Vec<&str> = self
            .features
            .iter()
            .filter(|f| !matches!(f.col, Col::Video))
            .map(|f| f.key.as_str())
            .collect();
        let has_ts = self.has_ts;
        if has_ts {
            names.push("timestamp");
        }
        if self.version == Version::V3 {
            names.push("episode_index");
        }
        let only = (self.version == Version::V3).then_some(ep.index);
        let batches = read_parquet(file, &names, only)?;
        let mut columns: Vec<Values> = self
            .features
            .iter()
            .map(|f| empty_values(f.feature.dtype, ep.len * f.feature.elements()))
            .collect();
        let mut timestamps: Vec<f64> = Vec::with_capacity(ep.len);
        let mut rows = 0usize;
        for batch in &batches {
            // Rows of this episode in the batch: all of them (v2) or those with its index (v3),
            // taken as contiguous runs.
            let runs: Vec<(usize, usize)> = if self.version == Version::V3 {
                let ei = batch.schema().index_of("episode_index").expect("projected");
                let idx = int_column(file, "episode_index", batch.column(ei))?;
                let mut runs = Vec::new();
                let mut r = 0;
                while r < idx.len() {
                    if idx[r] == ep.index {
                        let s = r;
                        while r < idx.len() && idx[r] == ep.index {
                            r += 1;
                        }
                        runs.push((s, r - s));
                    } else {
                        r += 1;
                    }
                }
                runs
            } else {
                vec![(0, batch.num_rows())]
            };
            for &(start, len) in &runs {
                for (lf, out) in self.features.iter().zip(columns.iter_mut()) {
                    match lf.col {
                        Col::Video => {}
                        Col::Data => {
                            let ci = batch.schema().index_of(&lf.key).expect("projected");
                            append_rows(file, lf, batch.column(ci).as_ref(), start, len, out)?;
                        }
                        Col::Png => {
                            let ci = batch.schema().index_of(&lf.key).expect("projected");
                            let s = batch.column(ci).as_struct();
                            let bytes = s.column_by_name("bytes").expect("checked at open");
                            let Values::Uint8(v) = out else {
                                unreachable!("images are uint8")
                            };
                            for r in start..start + len {
                                let b: &[u8] = match bytes.data_type() {
                                    DataType::Binary => bytes.as_binary::<i32>().value(r),
                                    DataType::LargeBinary => bytes.as_binary::<i64>().value(r),
                                    t => {
                                        return Err(layout(
                                            file,
                                            format!("column {:?}", lf.key),
                                            format!("PNG bytes, found {t}"),
                                        ))
                                    }
                                };
                                decode_png(
                                    file,
                                    &lf.key,
                                    rows + r - start,
                                    b,
                                    &lf.feature.shape,
                                    v,
                                )?;
                            }
                        }
                    }
                }
                if has_ts {
                    let ti = batch.schema().index_of("timestamp").expect("projected");
                    let ts = float_column(file, "timestamp", batch.column(ti))?;
                    timestamps.extend_from_slice(&ts[start..start + len]);
                }
                rows += len;
            }
        }
        if rows != ep.len {
            return Err(layout(
                file,
                format!("episode {}", ep.index),
                format!(
                    "{} rows, as the episode table says; the data file has {rows}",
                    ep.len
                ),
            ));
        }
        if !has_ts {
            let fps = self.plan.fps.unwrap_or(30.0);
            timestamps = (0..rows).map(|i| i as f64 / fps).collect();
        }
        if let Some(at) = timestamps.iter().position(|t| !t.is_finite() || *t < 0.0) {
            return Err(layout(
                file,
                format!("episode {} row {at}: timestamp", ep.index),
                format!(
                    "a finite timestamp of at least 0 s, found {}",
                    timestamps[at]
                ),
            ));
        }

        // Videos, one decoder per camera in parallel.
        let video_feats: Vec<(usize, &LFeature)> = self
            .features
            .iter()
            .enumerate()
            .filter(|(_, f)| matches!(f.col, Col::Video))
            .collect();
        let decoded: Vec<Result<(usize, Vec<u8>)>> = video_feats
            .par_iter()
            .zip(ep.videos.par_iter())
            .map(|(&(ci, lf), (path, from))| {
                let times: Vec<f64> = timestamps.iter().map(|t| from + t).collect();
                let (h, w) = (lf.feature.shape[0] as u32, lf.feature.shape[1] as u32);
                decode_video(path, &times, w, h, ep.index).map(|v| (ci, v))
            })
            .collect();
        for d in decoded {
            let (ci, v) = d?;
            columns[ci] = Values::Uint8(v);
        }
        if !self.allow_nonfinite {
            for (lf, col) in self.features.iter().zip(&columns) {
                if let Some(at) = col.first_nonfinite() {
                    let n = lf.feature.elements().max(1);
                    return Err(Error::NonFinite {
                        file: file.clone(),
                        object: lf.key.clone(),
                        frame: at / n,
                        element: at % n,
                    });
                }
            }
        }
        Ok(EpisodeData {
            len: ep.len,
            columns,
            timestamps: Some(timestamps),
        })
    }
}

#[cfg(feature = "video")]
fn decode_video(path: &Path, times: &[f64], w: u32, h: u32, episode: u64) -> Result<Vec<u8>> {
    crate::video::decode_at(path, times, VIDEO_TOLERANCE_S, w, h)
        .map_err(|e| Error::Video { episode, source: e })
}

#[cfg(not(feature = "video"))]
fn decode_video(path: &Path, _times: &[f64], _w: u32, _h: u32, episode: u64) -> Result<Vec<u8>> {
    Err(layout(
        path,
        format!("episode {episode}"),
        "a build with the `video` feature to decode video (or ingest with --no-video)",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates() {
        assert_eq!(
            fill_template(
                "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                &[],
                &[("episode_chunk", 0), ("episode_index", 42)]
            )
            .unwrap(),
            "data/chunk-000/episode_000042.parquet"
        );
        assert_eq!(
            fill_template(
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                &[("video_key", "observation.images.top")],
                &[("chunk_index", 1), ("file_index", 12)]
            )
            .unwrap(),
            "videos/observation.images.top/chunk-001/file-012.mp4"
        );
        assert!(fill_template("{nope}", &[], &[]).is_none());
    }
}
