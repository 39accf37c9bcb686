//! Store → LeRobot v3.0 and store → robomimic HDF5: the way back out, for users whose training
//! code still reads those formats.
//!
//! Both write into a temporary directory beside the target and rename the finished result into
//! place, so an interrupted or failed export leaves nothing behind — the same rule as ingest.
//!
//! - **LeRobot v3.0** ([`export_lerobot`]): all episodes in `data/chunk-000/file-000.parquet`
//!   (low-dim features as fixed-size lists, or plain columns when a frame holds one value, plus
//!   LeRobot's `timestamp`/`frame_index`/`episode_index`/`index`/`task_index`); each image feature
//!   as one mp4 per camera (`videos/<key>/chunk-000/file-000.mp4`, AV1 or H.264, a keyframe every
//!   2 frames) with each episode's `from_timestamp`/`to_timestamp` in
//!   `meta/episodes/chunk-000/file-000.parquet`; `meta/tasks.parquet` (the episodes' `tasks`
//!   metadata when they came from LeRobot, else one task named after the dataset); `meta/stats.json`
//!   from the store's statistics (images per channel scaled to [0, 1] as LeRobot keeps them).
//! - **robomimic** ([`export_robomimic`]): `data/demo_N/<feature>` with `obs.X` → `obs/X`
//!   (`next_obs.X` → `next_obs/X`) and LeRobot names mapped to robomimic's (see
//!   `robomimic_paths`); `num_samples` and the
//!   episode's string metadata (robosuite's `model_file`) as demo attributes; `env_args` from the
//!   store's environment metadata; one `mask/<split>` per split. Images are stored exactly.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use ptpdata_schemas::feature::short_name;
use ptpdata_schemas::fsutil::{fsync_dir, swap_into_place, TempDir};
use ptpdata_schemas::{DType, Feature, FeatureKind, Store, Values};

use crate::video::{Codec, VideoWriter};
use crate::{Error, Result};

/// Options of [`export_lerobot`].
#[derive(Clone, Debug)]
pub struct LerobotExportOptions {
    /// Video codec of the image features.
    pub codec: Codec,
    /// Frame rate when the store has none.
    pub fps: Option<f64>,
    /// Replace an existing target.
    pub overwrite: bool,
    /// The feature names written.
    pub names: ExportNames,
}

/// The feature names of a LeRobot export.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ExportNames {
    /// The store's own (a robomimic store keeps `obs.agentview_image`, `actions`, …).
    #[default]
    Keep,
    /// The names LeRobot's policies look for: images → `observation.images.<camera>`, the
    /// numeric low-dim observations ([`Feature::in_lerobot_state`]) concatenated (float32) into
    /// `observation.state` with their element names in `info.json`, the actions into `action`,
    /// `rewards`/`dones` → `next.reward` / `next.done`; anything else (robomimic's simulator
    /// `states`, `next_obs.*`, boolean flags) keeps its name.
    Lerobot,
}

/// One column of the export: its feature and the store features it is made of (several,
/// concatenated per frame, for `observation.state` and `action` under [`ExportNames::Lerobot`]).
struct OutColumn {
    feature: Feature,
    sources: Vec<usize>,
    /// Element names, for `info.json`.
    names: Option<Vec<String>>,
}

/// The export's columns for `features` under `names`.
fn out_columns(features: &[Feature], names: ExportNames) -> Vec<OutColumn> {
    let one = |i: usize, name: String| OutColumn {
        feature: Feature {
            name,
            ..features[i].clone()
        },
        sources: vec![i],
        names: None,
    };
    if names == ExportNames::Keep {
        return (0..features.len())
            .map(|i| one(i, features[i].name.clone()))
            .collect();
    }
    let group = |name: &str, kind: FeatureKind, sources: Vec<usize>| {
        let names: Vec<String> = sources
            .iter()
            .flat_map(|&i| features[i].element_names())
            .collect();
        OutColumn {
            feature: Feature {
                name: name.into(),
                dtype: DType::Float32,
                shape: vec![names.len()],
                kind,
            },
            sources,
            names: Some(names),
        }
    };
    let numeric = |f: &Feature| f.dtype != DType::Bool && !f.is_image();
    // Observations only: robomimic's `states` (the simulator's state vector) is not one.
    let state: Vec<usize> = (0..features.len())
        .filter(|&i| features[i].in_lerobot_state())
        .collect();
    let action: Vec<usize> = (0..features.len())
        .filter(|&i| features[i].kind == FeatureKind::Action && numeric(&features[i]))
        .collect();
    let mut out = Vec::new();
    for (i, f) in features.iter().enumerate() {
        if f.is_image() {
            out.push(one(
                i,
                format!("observation.images.{}", short_name(&f.name)),
            ));
        } else if state.first() == Some(&i) {
            out.push(group(
                "observation.state",
                FeatureKind::State,
                state.clone(),
            ));
        } else if action.first() == Some(&i) {
            out.push(group("action", FeatureKind::Action, action.clone()));
        } else if !state.contains(&i) && !action.contains(&i) {
            let name = match f.name.as_str() {
                "rewards" => "next.reward".to_string(),
                "dones" => "next.done".to_string(),
                n => n.to_string(),
            };
            out.push(one(i, name));
        }
    }
    out
}

/// The values of column `c` for an episode of `n` frames, from the store features' values.
fn out_values(
    c: &OutColumn,
    features: &[Feature],
    vals: &mut [Option<Values>],
    n: usize,
) -> Values {
    if c.names.is_none() {
        return vals[c.sources[0]].take().expect("read once");
    }
    let width = c.feature.elements();
    let mut out = vec![0f32; n * width];
    let mut at = 0;
    for &i in &c.sources {
        let w = features[i].elements();
        let mut v = Vec::with_capacity(n * w);
        vals[i].as_ref().expect("read").extend_f32(&mut v);
        for t in 0..n {
            out[t * width + at..t * width + at + w].copy_from_slice(&v[t * w..(t + 1) * w]);
        }
        at += w;
    }
    Values::Float32(out)
}

/// The statistics of column `c`: its sources' per-element statistics, concatenated.
fn out_stats(
    c: &OutColumn,
    features: &[Feature],
    st: &ptpdata_schemas::StoreStats,
) -> Option<ptpdata_schemas::FeatureStats> {
    let parts: Vec<&ptpdata_schemas::FeatureStats> = c
        .sources
        .iter()
        .map(|&i| st.features.get(&features[i].name))
        .collect::<Option<_>>()?;
    let cat = |get: fn(&ptpdata_schemas::FeatureStats) -> &Vec<f64>| -> Vec<f64> {
        parts.iter().flat_map(|p| get(p).iter().copied()).collect()
    };
    Some(ptpdata_schemas::FeatureStats {
        count: parts[0].count,
        min: cat(|p| &p.min),
        max: cat(|p| &p.max),
        mean: cat(|p| &p.mean),
        std: cat(|p| &p.std),
        q01: cat(|p| &p.q01),
        q10: cat(|p| &p.q10),
        q50: cat(|p| &p.q50),
        q90: cat(|p| &p.q90),
        q99: cat(|p| &p.q99),
    })
}

/// What an export wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportReport {
    /// The target.
    pub path: String,
    /// Episodes written.
    pub episodes: u64,
    /// Frames written.
    pub frames: u64,
    /// Video files written.
    pub videos: u64,
    /// Bytes on disk.
    pub bytes: u64,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

fn check_target(out: &Path, overwrite: bool) -> Result<()> {
    // A dangling symbolic link: `exists()` says no, but nothing can be moved onto it.
    if let (Ok(m), false) = (std::fs::symlink_metadata(out), out.exists()) {
        if m.file_type().is_symlink() {
            let to = std::fs::read_link(out).unwrap_or_default();
            return Err(Error::Io {
                path: out.to_path_buf(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!(
                        "is a symbolic link to {}, which does not exist; remove the link or \
                         export to the path it names",
                        to.display()
                    ),
                ),
            });
        }
    }
    if out.exists() && !overwrite {
        return Err(Error::Io {
            path: out.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "already exists (pass --overwrite to replace it)",
            ),
        });
    }
    Ok(())
}

fn tree_bytes(p: &Path) -> u64 {
    if p.is_file() {
        return p.metadata().map(|m| m.len()).unwrap_or(0);
    }
    std::fs::read_dir(p)
        .map(|rd| rd.flatten().map(|e| tree_bytes(&e.path())).sum())
        .unwrap_or(0)
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("has a parent")).map_err(io(path))?;
    let f = std::fs::File::create(path).map_err(io(path))?;
    let mut w = ArrowWriter::try_new(f, batch.schema(), None).map_err(|e| pq(path, e))?;
    w.write(batch).map_err(|e| pq(path, e))?;
    let f = w.into_inner().map_err(|e| pq(path, e))?;
    f.sync_all().map_err(io(path))
}

fn pq(path: &Path, e: parquet::errors::ParquetError) -> Error {
    Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e.to_string()),
    }
}

/// The LeRobot column of a feature: plain when a frame holds one value (LeRobot's scalars),
/// a fixed-size list otherwise.
fn column(f: &Feature, v: Values) -> Result<ArrayRef> {
    if f.elements() == 1 {
        let scalar = Feature {
            shape: vec![],
            ..f.clone()
        };
        return Ok(v.into_arrow(&scalar)?);
    }
    Ok(v.into_arrow(f)?)
}

/// Appends `b` to `a` (same dtype: one feature's episodes).
fn append(a: &mut Values, b: Values) {
    match (a, b) {
        (Values::Bool(a), Values::Bool(b)) => a.extend(b),
        (Values::Uint8(a), Values::Uint8(b)) => a.extend(b),
        (Values::Int8(a), Values::Int8(b)) => a.extend(b),
        (Values::Uint16(a), Values::Uint16(b)) => a.extend(b),
        (Values::Int16(a), Values::Int16(b)) => a.extend(b),
        (Values::Uint32(a), Values::Uint32(b)) => a.extend(b),
        (Values::Int32(a), Values::Int32(b)) => a.extend(b),
        (Values::Uint64(a), Values::Uint64(b)) => a.extend(b),
        (Values::Int64(a), Values::Int64(b)) => a.extend(b),
        (Values::Float32(a), Values::Float32(b)) => a.extend(b),
        (Values::Float64(a), Values::Float64(b)) => a.extend(b),
        _ => unreachable!("one feature has one dtype"),
    }
}

/// Writes the store at `store` as a LeRobot v3.0 dataset at `out`.
pub fn export_lerobot(
    store: &Path,
    out: &Path,
    opts: &LerobotExportOptions,
    progress: &dyn crate::Progress,
) -> Result<ExportReport> {
    check_target(out, opts.overwrite)?;
    let s = Store::open(store)?;
    let m = s.manifest().clone();
    let eps = s.episodes().to_vec();
    let fps = m.fps.or(opts.fps).unwrap_or(30.0);
    // From here on `feats` are the export's columns (renamed and grouped under `--names
    // lerobot`); `m.features` are what the store holds.
    let cols_out = out_columns(&m.features, opts.names);
    let feats: Vec<Feature> = cols_out.iter().map(|c| c.feature.clone()).collect();
    let images: Vec<usize> = (0..feats.len()).filter(|&i| feats[i].is_image()).collect();
    if !images.is_empty() && (fps.fract() != 0.0 || fps < 1.0) {
        return Err(Error::Layout {
            file: store.to_path_buf(),
            object: "fps".into(),
            expected: format!(
                "an integer frame rate to write videos, the store has {fps}; pass --fps"
            ),
        });
    }
    let tmp = TempDir::beside(out).map_err(io(out))?;
    let root = tmp.path().to_path_buf();
    progress.start(eps.len() as u64, m.num_frames);

    // Tasks: the episodes' own (LeRobot origin) or one named after the dataset.
    let mut task_ids: BTreeMap<String, i64> = BTreeMap::new();
    let ep_tasks: Vec<Vec<String>> = eps
        .iter()
        .map(|e| {
            serde_json::from_str::<serde_json::Value>(&e.metadata)
                .ok()
                .and_then(|md| md.get("tasks").cloned())
                .and_then(|t| serde_json::from_value::<Vec<String>>(t).ok())
                .filter(|t| !t.is_empty())
                .unwrap_or_else(|| vec![m.dataset_name.clone()])
        })
        .collect();
    for t in &ep_tasks {
        let next = task_ids.len() as i64;
        task_ids.entry(t[0].clone()).or_insert(next);
    }

    let mut writers: Vec<VideoWriter> = Vec::new();
    let mut video_paths = Vec::new();
    for &i in &images {
        let f = &feats[i];
        // A camera's name becomes a folder of the export: a store written before names were
        // checked at ingest may hold one that would lead outside `out` (`../../x`).
        if let Some(why) = ptpdata_schemas::feature::name_problem(&f.name) {
            return Err(Error::Layout {
                file: store.to_path_buf(),
                object: format!("feature {:?}", f.name),
                expected: format!(
                    "a camera name that can name a folder of the export ({why}); rename the \
                     feature (re-ingest) before exporting"
                ),
            });
        }
        let rel = format!("videos/{}/chunk-000/file-000.mp4", f.name);
        let p = root.join(&rel);
        std::fs::create_dir_all(p.parent().expect("parent")).map_err(io(&p))?;
        writers.push(
            VideoWriter::create(
                &p,
                opts.codec,
                f.shape[1] as u32,
                f.shape[0] as u32,
                fps as u32,
            )
            .map_err(|e| Error::Video {
                episode: 0,
                source: e,
            })?,
        );
        video_paths.push(rel);
    }
    let lowdim: Vec<usize> = (0..feats.len()).filter(|&i| !feats[i].is_image()).collect();
    let mut cols: Vec<Option<Values>> = vec![None; lowdim.len()];
    let (mut ts, mut fi, mut ei, mut gi, mut ti) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut index = 0i64;
    let all: Vec<usize> = (0..m.features.len()).collect();
    for (k, e) in eps.iter().enumerate() {
        let n = e.length as usize;
        let vals = s.read_episode_values(k, &all)?;
        let mut vals: Vec<Option<Values>> = vals.into_iter().map(Some).collect();
        let mut vals: Vec<Option<Values>> = cols_out
            .iter()
            .map(|c| Some(out_values(c, &m.features, &mut vals, n)))
            .collect();
        for (slot, &i) in lowdim.iter().enumerate() {
            let v = vals[i].take().expect("read");
            match &mut cols[slot] {
                Some(c) => append(c, v),
                None => cols[slot] = Some(v),
            }
        }
        for (w, &i) in writers.iter_mut().zip(&images) {
            let Some(Values::Uint8(px)) = vals[i].take() else {
                unreachable!("images are uint8")
            };
            let frame = feats[i].frame_bytes();
            for t in 0..n {
                w.push(&px[t * frame..(t + 1) * frame])
                    .map_err(|err| Error::Video {
                        episode: e.episode_index,
                        source: err,
                    })?;
            }
        }
        // Frames are written at frame_index / fps, so that is what the timestamps say (LeRobot
        // matches video frames to these within 1e-4 s).
        for t in 0..n {
            ts.push((t as f64 / fps) as f32);
            fi.push(t as i64);
            ei.push(e.episode_index as i64);
            gi.push(index + t as i64);
            ti.push(task_ids[&ep_tasks[k][0]]);
        }
        index += n as i64;
        progress.episode_done(n as u64);
    }
    let nvideos = writers.len() as u64;
    for w in writers {
        w.finish().map_err(|e| Error::Video {
            episode: 0,
            source: e,
        })?;
    }

    // data/chunk-000/file-000.parquet
    let total = index as usize;
    let mut fields = Vec::new();
    let mut arrays: Vec<ArrayRef> = Vec::new();
    for (slot, &i) in lowdim.iter().enumerate() {
        let f = &feats[i];
        let a = match cols[slot].take() {
            Some(v) => column(f, v)?,
            None => continue,
        };
        fields.push(Field::new(&f.name, a.data_type().clone(), false));
        arrays.push(a);
    }
    for (name, a) in [
        ("timestamp", Arc::new(Float32Array::from(ts)) as ArrayRef),
        ("frame_index", Arc::new(Int64Array::from(fi))),
        ("episode_index", Arc::new(Int64Array::from(ei.clone()))),
        ("index", Arc::new(Int64Array::from(gi))),
        ("task_index", Arc::new(Int64Array::from(ti))),
    ] {
        fields.push(Field::new(name, a.data_type().clone(), false));
        arrays.push(a);
    }
    let batch =
        RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays).map_err(|e| Error::Io {
            path: out.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
    write_parquet(&root.join("data/chunk-000/file-000.parquet"), &batch)?;

    // meta/episodes/chunk-000/file-000.parquet
    {
        let mut fields = Vec::new();
        let mut arrays: Vec<ArrayRef> = Vec::new();
        let mut push = |name: String, a: ArrayRef| {
            fields.push(Field::new(name, a.data_type().clone(), true));
            arrays.push(a);
        };
        let starts: Vec<i64> = eps
            .iter()
            .scan(0i64, |acc, e| {
                let s = *acc;
                *acc += e.length as i64;
                Some(s)
            })
            .collect();
        push(
            "episode_index".into(),
            Arc::new(Int64Array::from(
                eps.iter()
                    .map(|e| e.episode_index as i64)
                    .collect::<Vec<_>>(),
            )),
        );
        let mut tb =
            arrow_array::builder::ListBuilder::new(arrow_array::builder::StringBuilder::new());
        for t in &ep_tasks {
            for x in t {
                tb.values().append_value(x);
            }
            tb.append(true);
        }
        push("tasks".into(), Arc::new(tb.finish()));
        push(
            "length".into(),
            Arc::new(Int64Array::from(
                eps.iter().map(|e| e.length as i64).collect::<Vec<_>>(),
            )),
        );
        push(
            "data/chunk_index".into(),
            Arc::new(Int64Array::from(vec![0i64; eps.len()])),
        );
        push(
            "data/file_index".into(),
            Arc::new(Int64Array::from(vec![0i64; eps.len()])),
        );
        push(
            "dataset_from_index".into(),
            Arc::new(Int64Array::from(starts.clone())),
        );
        push(
            "dataset_to_index".into(),
            Arc::new(Int64Array::from(
                starts
                    .iter()
                    .zip(&eps)
                    .map(|(s, e)| s + e.length as i64)
                    .collect::<Vec<_>>(),
            )),
        );
        for &i in &images {
            let k = &feats[i].name;
            push(
                format!("videos/{k}/chunk_index"),
                Arc::new(Int64Array::from(vec![0i64; eps.len()])),
            );
            push(
                format!("videos/{k}/file_index"),
                Arc::new(Int64Array::from(vec![0i64; eps.len()])),
            );
            push(
                format!("videos/{k}/from_timestamp"),
                Arc::new(arrow_array::Float64Array::from(
                    starts.iter().map(|&s| s as f64 / fps).collect::<Vec<_>>(),
                )),
            );
            push(
                format!("videos/{k}/to_timestamp"),
                Arc::new(arrow_array::Float64Array::from(
                    starts
                        .iter()
                        .zip(&eps)
                        .map(|(&s, e)| (s + e.length as i64) as f64 / fps)
                        .collect::<Vec<_>>(),
                )),
            );
        }
        push(
            "meta/episodes/chunk_index".into(),
            Arc::new(Int64Array::from(vec![0i64; eps.len()])),
        );
        push(
            "meta/episodes/file_index".into(),
            Arc::new(Int64Array::from(vec![0i64; eps.len()])),
        );
        let b =
            RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays).map_err(|e| Error::Io {
                path: out.to_path_buf(),
                source: std::io::Error::other(e.to_string()),
            })?;
        write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), &b)?;
    }

    // meta/tasks.parquet: task_index + the task text (LeRobot keeps it as the pandas index).
    {
        let mut by_id: Vec<(&String, &i64)> = task_ids.iter().collect();
        by_id.sort_by_key(|(_, i)| **i);
        let b = RecordBatch::try_new(
            Arc::new(Schema::new(vec![
                Field::new("task_index", arrow_schema::DataType::Int64, false),
                Field::new("task", arrow_schema::DataType::Utf8, false),
            ])),
            vec![
                Arc::new(Int64Array::from(
                    by_id.iter().map(|(_, i)| **i).collect::<Vec<_>>(),
                )),
                Arc::new(StringArray::from(
                    by_id.iter().map(|(t, _)| t.as_str()).collect::<Vec<_>>(),
                )),
            ],
        )
        .map_err(|e| Error::Io {
            path: out.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })?;
        write_parquet(&root.join("meta/tasks.parquet"), &b)?;
    }

    // meta/info.json and meta/stats.json
    let mut features = serde_json::Map::new();
    for (f, c) in feats.iter().zip(&cols_out) {
        let v = if f.is_image() {
            serde_json::json!({
                "dtype": "video",
                "shape": f.shape,
                "names": ["height", "width", "channels"],
                "info": {
                    "video.fps": fps, "video.height": f.shape[0], "video.width": f.shape[1],
                    "video.codec": opts.codec.lerobot_name(), "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false, "video.channels": f.shape[2], "has_audio": false,
                }
            })
        } else {
            serde_json::json!({
                "dtype": f.dtype.name(),
                "shape": if f.shape.is_empty() { vec![1] } else { f.shape.clone() },
                "names": c.names,
            })
        };
        features.insert(f.name.clone(), v);
    }
    for (k, dt) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        features.insert(
            k.into(),
            serde_json::json!({"dtype": dt, "shape": [1], "names": null}),
        );
    }
    let splits: serde_json::Map<String, serde_json::Value> = m
        .splits
        .keys()
        .filter_map(|name| {
            // LeRobot splits are index ranges: only contiguous ones can be said.
            let idx: Vec<u64> = eps
                .iter()
                .filter(|e| e.splits.contains(name))
                .map(|e| e.episode_index)
                .collect();
            let (a, b) = (*idx.first()?, *idx.last()? + 1);
            (b - a == idx.len() as u64)
                .then(|| (name.clone(), serde_json::json!(format!("{a}:{b}"))))
        })
        .collect();
    let info = serde_json::json!({
        "codebase_version": "v3.0",
        "robot_type": m.env.pointer("/lerobot/robot_type").cloned().unwrap_or(serde_json::Value::Null),
        "total_episodes": eps.len(),
        "total_frames": total,
        "total_tasks": task_ids.len(),
        "chunks_size": 1000,
        "fps": fps,
        "splits": if splits.is_empty() { serde_json::json!({"train": format!("0:{}", eps.len())}) } else { serde_json::Value::Object(splits) },
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": if images.is_empty() { serde_json::Value::Null } else { serde_json::json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") },
        "features": features,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
    });
    let meta = root.join("meta");
    std::fs::create_dir_all(&meta).map_err(io(&meta))?;
    let st = s.stats()?;
    let mut stats = serde_json::Map::new();
    for (f, c) in feats.iter().zip(&cols_out) {
        let Some(fs) = out_stats(c, &m.features, &st) else {
            continue;
        };
        let fs = &fs;
        let conv = |v: &Vec<f64>| -> serde_json::Value {
            if f.is_image() {
                // LeRobot: per channel, [0, 1], shape (C, 1, 1).
                serde_json::json!(v.iter().map(|x| vec![vec![x / 255.0]]).collect::<Vec<_>>())
            } else {
                serde_json::json!(v)
            }
        };
        stats.insert(f.name.clone(), serde_json::json!({
            "min": conv(&fs.min), "max": conv(&fs.max), "mean": conv(&fs.mean), "std": conv(&fs.std),
            "count": [fs.count],
            "q01": conv(&fs.q01), "q10": conv(&fs.q10), "q50": conv(&fs.q50), "q90": conv(&fs.q90), "q99": conv(&fs.q99),
        }));
    }
    ptpdata_schemas::fsutil::write_synced(
        &meta.join("stats.json"),
        serde_json::to_string_pretty(&stats)
            .expect("json")
            .as_bytes(),
    )
    .map_err(io(&meta))?;
    ptpdata_schemas::fsutil::write_synced(
        &meta.join("info.json"),
        serde_json::to_string_pretty(&info)
            .expect("json")
            .as_bytes(),
    )
    .map_err(io(&meta))?;
    fsync_dir(&root).map_err(io(&root))?;
    let done = tmp.keep();
    if let Err(e) = swap_into_place(&done, out) {
        let _ = std::fs::remove_dir_all(&done);
        return Err(io(out)(e));
    }
    Ok(ExportReport {
        path: out.display().to_string(),
        episodes: eps.len() as u64,
        frames: total as u64,
        videos: nvideos,
        bytes: tree_bytes(out),
    })
}

/// The HDF5 path below `data/demo_N` for each store feature: robomimic's own names come back
/// unchanged (`obs.X` → `obs/X`, `next_obs.X` → `next_obs/X`, `actions`), and LeRobot's are
/// mapped to what robomimic's loader looks for (the one action feature → `actions`,
/// `observation.images.X` / `observation.X` → `obs/X`, `next.reward` → `rewards`,
/// `next.done` → `dones`). Any other name is kept as a dataset name.
fn robomimic_paths(features: &[Feature]) -> Vec<String> {
    use ptpdata_schemas::FeatureKind;
    let has = |n: &str| features.iter().any(|f| f.name == n);
    let actions: Vec<&Feature> = features
        .iter()
        .filter(|f| f.kind == FeatureKind::Action)
        .collect();
    let mut out: Vec<String> = features
        .iter()
        .map(|f| {
            let n = f.name.as_str();
            for g in ["obs.", "next_obs."] {
                if let Some(rest) = n.strip_prefix(g) {
                    return format!("{}/{rest}", &g[..g.len() - 1]);
                }
            }
            if actions.len() == 1 && actions[0].name == n && !has("actions") {
                return "actions".into();
            }
            if let Some(rest) = n
                .strip_prefix("observation.images.")
                .or_else(|| n.strip_prefix("observation."))
            {
                return format!("obs/{rest}");
            }
            match n {
                "next.reward" if !has("rewards") => "rewards".into(),
                "next.done" if !has("dones") => "dones".into(),
                _ => n.to_string(),
            }
        })
        .collect();
    // Two features mapped onto one path keep their own names instead.
    for i in 0..out.len() {
        if out.iter().filter(|p| **p == out[i]).count() > 1 {
            out[i] = features[i].name.clone();
        }
    }
    out
}

/// Writes the store at `store` as a robomimic HDF5 file at `out`.
pub fn export_robomimic(
    store: &Path,
    out: &Path,
    overwrite: bool,
    progress: &dyn crate::Progress,
) -> Result<ExportReport> {
    use hdf5::types::{FixedAscii, VarLenUnicode};
    check_target(out, overwrite)?;
    let s = Store::open(store)?;
    let m = s.manifest().clone();
    let eps = s.episodes().to_vec();
    let tmp = TempDir::beside(out).map_err(io(out))?;
    let file_name = out.file_name().ok_or_else(|| Error::Io {
        path: out.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"),
    })?;
    let path = tmp.path().join(file_name);
    progress.start(eps.len() as u64, m.num_frames);
    let h5 = |object: &str, e: hdf5::Error| Error::Hdf5 {
        file: out.to_path_buf(),
        object: object.to_string(),
        message: e.to_string(),
    };
    hdf5::silence_errors(true);
    // demo names: the store's own when they are demo_N and unique, else demo_<i>.
    let keep = eps.iter().all(|e| {
        e.source_name
            .strip_prefix("demo_")
            .is_some_and(|n| n.parse::<u64>().is_ok())
    }) && {
        let mut n: Vec<&str> = eps.iter().map(|e| e.source_name.as_str()).collect();
        n.sort();
        n.windows(2).all(|w| w[0] != w[1])
    };
    let names: Vec<String> = eps
        .iter()
        .enumerate()
        .map(|(i, e)| {
            if keep {
                e.source_name.clone()
            } else {
                format!("demo_{i}")
            }
        })
        .collect();
    {
        let f = hdf5::File::create(&path).map_err(|e| h5("/", e))?;
        let data = f.create_group("data").map_err(|e| h5("/data", e))?;
        let env_args = m.env.get("env_args").cloned().unwrap_or_else(
            || serde_json::json!({"env_name": m.dataset_name, "type": 1, "env_kwargs": {}}),
        );
        let vs = |t: &str| {
            t.replace('\0', "")
                .parse::<VarLenUnicode>()
                .expect("no NUL")
        };
        data.new_attr::<VarLenUnicode>()
            .create("env_args")
            .and_then(|a| a.write_scalar(&vs(&env_args.to_string())))
            .map_err(|e| h5("/data@env_args", e))?;
        let all: Vec<usize> = (0..m.features.len()).collect();
        let paths = robomimic_paths(&m.features);
        let mut total = 0i64;
        for (k, e) in eps.iter().enumerate() {
            let gp = format!("/data/{}", names[k]);
            let g = data.create_group(&names[k]).map_err(|err| h5(&gp, err))?;
            g.new_attr::<i64>()
                .create("num_samples")
                .and_then(|a| a.write_scalar(&(e.length as i64)))
                .map_err(|err| h5(&gp, err))?;
            if let Ok(serde_json::Value::Object(md)) = serde_json::from_str(&e.metadata) {
                for (key, v) in md {
                    if let (Some(t), false) = (v.as_str(), key == "num_samples") {
                        g.new_attr::<VarLenUnicode>()
                            .create(key.as_str())
                            .and_then(|a| a.write_scalar(&vs(t)))
                            .map_err(|err| h5(&format!("{gp}@{key}"), err))?;
                    }
                }
            }
            let vals = s.read_episode_values(k, &all)?;
            for ((f, v), rel) in m.features.iter().zip(vals).zip(&paths) {
                let rel = rel.clone();
                let obj = format!("{gp}/{rel}");
                let (grp, leaf) = match rel.rsplit_once('/') {
                    Some((a, b)) => (
                        match g.group(a) {
                            Ok(x) => x,
                            Err(_) => g.create_group(a).map_err(|err| h5(&obj, err))?,
                        },
                        b.to_string(),
                    ),
                    None => (g.clone(), rel.clone()),
                };
                let mut shape = vec![e.length as usize];
                shape.extend(&f.shape);
                ptpdata_schemas::with_values!(v, vec => {
                    let arr = ndarray::ArrayD::from_shape_vec(ndarray::IxDyn(&shape), vec)
                        .expect("sized by the store");
                    let b = grp.new_dataset_builder().with_data(&arr);
                    if f.is_image() { b.chunk(chunk_of(&shape)).deflate(4).create(leaf.as_str()) } else { b.create(leaf.as_str()) }
                        .map_err(|err| h5(&obj, err))?;
                });
            }
            total += e.length as i64;
            progress.episode_done(e.length);
        }
        data.new_attr::<i64>()
            .create("total")
            .and_then(|a| a.write_scalar(&total))
            .map_err(|e| h5("/data@total", e))?;
        if !m.splits.is_empty() {
            let mask = f.create_group("mask").map_err(|e| h5("/mask", e))?;
            for split in m.splits.keys() {
                let members: Vec<FixedAscii<64>> = eps
                    .iter()
                    .zip(&names)
                    .filter(|(e, _)| e.splits.contains(split))
                    .filter_map(|(_, n)| FixedAscii::from_ascii(n.as_bytes()).ok())
                    .collect();
                mask.new_dataset_builder()
                    .with_data(&ndarray::Array1::from(members))
                    .create(split.as_str())
                    .map_err(|e| h5(&format!("/mask/{split}"), e))?;
            }
        }
        f.flush().map_err(|e| h5("/", e))?;
    }
    std::fs::File::open(&path)
        .and_then(|f| f.sync_all())
        .map_err(io(&path))?;
    if out.exists() {
        std::fs::remove_file(out).map_err(io(out))?;
    }
    std::fs::rename(&path, out).map_err(io(out))?;
    fsync_dir(&ptpdata_schemas::fsutil::parent_of(out)).map_err(io(out))?;
    drop(tmp);
    Ok(ExportReport {
        path: out.display().to_string(),
        episodes: eps.len() as u64,
        frames: m.num_frames,
        videos: 0,
        bytes: tree_bytes(out),
    })
}

/// Chunks of up to 16 frames for image datasets.
fn chunk_of(shape: &[usize]) -> Vec<usize> {
    let mut c = shape.to_vec();
    c[0] = c[0].clamp(1, 16);
    c
}
