//! robomimic HDF5 (and robosuite's raw demo files) → store episodes. Thin adapter over libhdf5.
//!
//! Layout read (REFERENCE §5): `data` (attrs `env_args` JSON, or robosuite's `env`/`env_info`) /
//! `demo_N` (attrs such as `num_samples`, `model_file`) holding `actions`, `rewards`, `dones`,
//! `states`, `obs/<key>`, `next_obs/<key>`, plus any other per-step dataset (robosuite's
//! `joint_torques`); `mask/<key>` lists demo names per filter key.
//!
//! Decisions:
//! - demos are ordered by the integer after `demo_` (robomimic sorts by `int(name[5:])`), gaps and
//!   0- or 1-based numbering allowed;
//! - feature names are the HDF5 path below the demo with `/` → `.` (`obs.agentview_image`);
//! - a dataset is an image when it is uint8 of rank 4 (`N, H, W, C` with C ∈ {1, 3, 4}); a key
//!   *named* like an image (`*_image`, `*rgb*`) that is not is an error rather than a silent
//!   low-dim feature;
//! - every demo must have the same keys with the same dtypes and per-frame shapes, and every
//!   per-step dataset of a demo must have as many rows as `actions`;
//! - everything is validated at open time from metadata alone; frame data is read per episode.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use hdf5::{Dataset, File, Group, LocationType};
use ptpdata_schemas::{DType, EpisodeData, Feature, FeatureKind, SourceInfo, Values};

use crate::h5util::{attrs_json, dtype_of, read_strings, read_values};
use crate::source::{DatasetPlan, EpisodePlan, OpenedSource, Source, SourceSettings};
use crate::{Error, Result};

/// The robomimic / robosuite HDF5 source.
pub struct RobomimicSource;

/// HDF5's superblock signature; it may sit at offset 0, 512, 1024, 2048, … (after a user block).
const HDF5_MAGIC: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// True when `path` starts (or has a user block followed by) the HDF5 signature.
pub fn is_hdf5(path: &Path) -> bool {
    let Ok(mut f) = std::fs::File::open(path) else {
        return false;
    };
    let mut head = vec![0u8; 8192];
    let n = f.read(&mut head).unwrap_or(0);
    let mut off = 0usize;
    while off + 8 <= n {
        if &head[off..off + 8] == HDF5_MAGIC {
            return true;
        }
        off = if off == 0 { 512 } else { off * 2 };
    }
    false
}

impl Source for RobomimicSource {
    fn name(&self) -> &'static str {
        "robomimic"
    }

    fn expects(&self) -> &'static str {
        "an HDF5 file in robomimic or robosuite layout (data/demo_N/...)"
    }

    fn can_read(&self, path: &Path) -> bool {
        path.is_file() && is_hdf5(path)
    }

    fn open(&self, path: &Path, settings: &SourceSettings) -> Result<Box<dyn OpenedSource>> {
        Ok(Box::new(Robomimic::open(path, settings)?))
    }
}

/// One feature and where it lives below each demo group.
#[derive(Clone, Debug)]
struct Column {
    feature: Feature,
    /// Path below `data/demo_N` (`obs/agentview_image`).
    rel: String,
}

/// A background blake3 of a source file: (hex hash, bytes).
type HashJob = std::thread::JoinHandle<std::io::Result<(String, u64)>>;

struct Robomimic {
    path: PathBuf,
    file: File,
    plan: DatasetPlan,
    columns: Vec<Column>,
    allow_nonfinite: bool,
    /// The source file's blake3, being computed in the background.
    hashing: std::sync::Mutex<Option<HashJob>>,
}

/// A libhdf5 failure on `object` of `path`.
fn hdf5_error(path: &Path, object: &str, e: hdf5::Error) -> Error {
    Error::Hdf5 {
        file: path.to_path_buf(),
        object: object.to_string(),
        message: e.to_string(),
    }
}

/// `object` of `path` does not have the expected layout.
fn layout_error(path: &Path, object: &str, expected: String) -> Error {
    Error::Layout {
        file: path.to_path_buf(),
        object: object.to_string(),
        expected,
    }
}

fn demo_number(name: &str) -> Option<u64> {
    name.strip_prefix("demo_").and_then(|n| n.parse().ok())
}

fn looks_like_image(key: &str) -> bool {
    let k = key.to_ascii_lowercase();
    k.ends_with("_image") || k == "image" || k.contains("rgb")
}

impl Robomimic {
    fn open(path: &Path, settings: &SourceSettings) -> Result<Self> {
        let file_err = |object: &str, e: hdf5::Error| hdf5_error(path, object, e);
        let layout = |object: &str, expected: String| layout_error(path, object, expected);
        if !path.exists() {
            return Err(Error::Io {
                path: path.to_path_buf(),
                source: std::io::Error::from(std::io::ErrorKind::NotFound),
            });
        }
        if !is_hdf5(path) {
            return Err(Error::NotHdf5 {
                path: path.to_path_buf(),
            });
        }
        if path.to_str().is_none() {
            // hdf5-metno hands libhdf5 a UTF-8 path; a lossy copy names another file, which
            // libhdf5 reported as damage.
            return Err(layout(
                "/",
                "a path that is valid UTF-8 (libhdf5 is opened through a UTF-8 path); rename the file or a directory above it".into(),
            ));
        }
        hdf5::silence_errors(true);
        let file = File::open(path).map_err(|e| file_err("/", e))?;
        let root_members = file.member_names().map_err(|e| file_err("/", e))?;
        let data = file.group("data").map_err(|_| {
            layout("/data", format!("a group `data` holding demo_N groups (robomimic layout); the file's top level has {root_members:?}"))
        })?;

        // Demos in numeric order.
        let mut demos: Vec<(u64, String)> = Vec::new();
        let mut warnings = Vec::new();
        for name in data.member_names().map_err(|e| file_err("/data", e))? {
            match demo_number(&name) {
                Some(n) if data.loc_type_by_name(&name).ok() == Some(LocationType::Group) => {
                    demos.push((n, name))
                }
                _ => warnings.push(format!("/data/{name}: not a demo_N group, skipped")),
            }
        }
        demos.sort();
        if demos.is_empty() {
            return Err(layout("/data", "at least one demo_N group".into()));
        }
        if let Some(w) = demos.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(layout(
                "/data",
                format!(
                    "one group per demo number, but {:?} and {:?} are both demo {} (the order of episodes would be ambiguous)",
                    w[0].1, w[1].1, w[0].0
                ),
            ));
        }

        // Masks / filter keys.
        let mut masks: BTreeMap<String, Vec<String>> = BTreeMap::new();
        if let Ok(mask) = file.group("mask") {
            for key in mask.member_names().map_err(|e| file_err("/mask", e))? {
                let obj = format!("/mask/{key}");
                let ds = mask.dataset(&key).map_err(|e| file_err(&obj, e))?;
                let names = read_strings(&ds)
                    .map_err(|e| layout(&obj, format!("a list of demo names ({e})")))?;
                masks.insert(key, names);
            }
        }
        for (key, names) in &masks {
            let missing: Vec<&String> = names
                .iter()
                .filter(|m| !demos.iter().any(|(_, d)| d == *m))
                .collect();
            if !missing.is_empty() && settings.filter_key.as_deref() != Some(key.as_str()) {
                warnings.push(format!(
                    "/mask/{key}: names {} demo(s) not under /data ({:?}{}); they are left out of split {key:?}",
                    missing.len(),
                    missing[0],
                    if missing.len() > 1 { ", …" } else { "" }
                ));
            }
        }
        if let Some(fk) = &settings.filter_key {
            let Some(members) = masks.get(fk) else {
                return Err(Error::UnknownFilterKey {
                    file: path.to_path_buf(),
                    key: fk.clone(),
                    available: masks.keys().cloned().collect(),
                });
            };
            for m in members {
                if !demos.iter().any(|(_, d)| d == m) {
                    return Err(layout(
                        &format!("/mask/{fk}"),
                        format!("names of demos under /data, but {m:?} is not one"),
                    ));
                }
            }
            demos.retain(|(_, d)| members.contains(d));
            if demos.is_empty() {
                return Err(layout(&format!("/mask/{fk}"), "at least one demo".into()));
            }
        }

        // Features from the first demo, checked against all.
        let first = &demos[0].1;
        let g0 = data
            .group(first)
            .map_err(|e| file_err(&format!("/data/{first}"), e))?;
        let columns = discover_columns(path, &g0, &format!("/data/{first}"), settings)?;

        let mut episodes = Vec::with_capacity(demos.len());
        for (_, name) in &demos {
            let gp = format!("/data/{name}");
            let g = data.group(name).map_err(|e| file_err(&gp, e))?;
            let actions = g
                .dataset("actions")
                .map_err(|_| layout(&gp, "an `actions` dataset".into()))?;
            let len = actions.shape().first().copied().unwrap_or(0);
            if len == 0 {
                return Err(Error::EmptyDemo {
                    file: path.to_path_buf(),
                    demo: gp,
                });
            }
            for c in &columns {
                let obj = format!("{gp}/{}", c.rel);
                let ds = g.dataset(&c.rel).map_err(|_| {
                    layout(
                        &obj,
                        format!("a dataset (the first demo, {first}, has {})", c.rel),
                    )
                })?;
                let shape = ds.shape();
                let td = ds
                    .dtype()
                    .and_then(|t| t.to_descriptor())
                    .map_err(|e| file_err(&obj, e))?;
                let dt = dtype_of(&td);
                if shape.first().copied() != Some(len) {
                    return Err(layout(
                        &obj,
                        format!("{len} rows like {gp}/actions, found shape {shape:?}"),
                    ));
                }
                if dt != Some(c.feature.dtype) || shape[1..] != c.feature.shape[..] {
                    return Err(layout(&obj, format!("{} with per-frame shape {:?} as in {first}, found {td} with shape {shape:?}", c.feature.dtype, c.feature.shape)));
                }
            }
            let splits = masks
                .iter()
                .filter(|(_, m)| m.contains(name))
                .map(|(k, _)| k.clone())
                .collect();
            let (metadata, escaped) = attrs_json(&g).map_err(|e| file_err(&gp, e))?;
            for a in escaped {
                warnings.push(escaped_warning(&gp, &a));
            }
            if let Some(n) = metadata.get("num_samples").and_then(|v| v.as_u64()) {
                if n != len as u64 {
                    warnings.push(format!(
                        "{gp}: attribute num_samples is {n} but the demo has {len} frames; ingested {len}"
                    ));
                }
            }
            episodes.push(EpisodePlan {
                source_name: name.clone(),
                len,
                splits,
                metadata: serde_json::Value::Object(metadata),
            });
        }

        let (env_attrs, escaped) = attrs_json(&data).map_err(|e| file_err("/data", e))?;
        for a in escaped {
            warnings.push(escaped_warning("/data", &a));
        }
        for k in ["env_args", "env_info"] {
            if let Some(serde_json::Value::String(s)) = env_attrs.get(k) {
                let why = serde_json::from_str::<serde_json::Value>(s)
                    .err()
                    .map_or_else(|| "not a JSON object".to_string(), |e| e.to_string());
                warnings.push(format!(
                    "/data/@{k}: expected a JSON object ({why}); kept as a string, so fps and the environment are unknown"
                ));
            }
        }
        let fps = ["env_args", "env_info"].iter().find_map(|k| {
            let v = env_attrs.get(*k)?;
            v.pointer("/env_kwargs/control_freq")
                .or_else(|| v.get("control_freq"))
                .and_then(|x| x.as_f64())
        });
        // Hashing reads the whole file: do it beside the ingest instead of before it.
        let hash_path = path.to_path_buf();
        let hashing = std::thread::spawn(move || ptpdata_schemas::fsutil::hash_file(&hash_path));
        let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
        let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        let plan = DatasetPlan {
            dataset_name: path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "dataset".into()),
            fps,
            env: serde_json::Value::Object(env_attrs),
            features: columns.iter().map(|c| c.feature.clone()).collect(),
            sources: vec![SourceInfo {
                path: abs.display().to_string(),
                format: "robomimic".into(),
                blake3: String::new(),
                bytes,
                episodes: episodes.len() as u64,
            }],
            episodes,
            warnings,
        };
        Ok(Robomimic {
            path: path.to_path_buf(),
            file,
            plan,
            columns,
            allow_nonfinite: settings.allow_nonfinite,
            hashing: std::sync::Mutex::new(Some(hashing)),
        })
    }
}

fn escaped_warning(group: &str, attr: &str) -> String {
    format!(
        "{group}/@{attr}: text is not valid UTF-8; stored with the invalid bytes escaped as \\xNN (and backslashes doubled)"
    )
}

/// Decides the features from one demo group.
fn discover_columns(
    path: &Path,
    g: &Group,
    gp: &str,
    settings: &SourceSettings,
) -> Result<Vec<Column>> {
    let file_err = |object: &str, e: hdf5::Error| hdf5_error(path, object, e);
    let layout = |object: &str, expected: String| layout_error(path, object, expected);
    let mut cols = Vec::new();
    let mut add = |rel: String, ds: &Dataset, kind_hint: Option<FeatureKind>| -> Result<()> {
        let obj = format!("{gp}/{rel}");
        let td = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| file_err(&obj, e))?;
        let shape = ds.shape();
        let key = rel.rsplit('/').next().unwrap_or(&rel);
        let is_obs = rel.starts_with("obs/") || rel.starts_with("next_obs/");
        let dtype = dtype_of(&td);
        let image = dtype == Some(DType::Uint8) && shape.len() == 4;
        if is_obs && looks_like_image(key) && !image {
            return Err(layout(
                &obj,
                format!("an image: uint8 of shape (N, H, W, C), found {td} with shape {shape:?}"),
            ));
        }
        if image && is_obs && !matches!(shape[3], 1 | 3 | 4) {
            return Err(layout(&obj, format!("an HWC image with 1, 3 or 4 channels last, found shape {shape:?} (channels-first images are not supported)")));
        }
        let Some(dtype) = dtype else {
            return Err(layout(
                &obj,
                format!("a numeric or boolean dataset, found {td}"),
            ));
        };
        if shape.is_empty() {
            return Err(layout(
                &obj,
                "a per-step dataset with a leading time axis, found a scalar".into(),
            ));
        }
        let kind = if image && is_obs {
            FeatureKind::Image
        } else {
            kind_hint.unwrap_or(FeatureKind::State)
        };
        cols.push(Column {
            feature: Feature {
                name: rel.replace('/', "."),
                dtype,
                shape: shape[1..].to_vec(),
                kind,
            },
            rel,
        });
        Ok(())
    };
    let members = g.member_names().map_err(|e| file_err(gp, e))?;
    if !members.iter().any(|m| m == "actions") {
        return Err(layout(
            gp,
            format!("an `actions` dataset; the demo has {members:?}"),
        ));
    }
    // Fixed order first, then anything else per-step at the top level, then obs groups.
    let fixed = [
        ("actions", FeatureKind::Action),
        ("rewards", FeatureKind::Reward),
        ("dones", FeatureKind::Other),
        ("states", FeatureKind::State),
    ];
    for (name, kind) in fixed {
        if let Ok(ds) = g.dataset(name) {
            add(name.to_string(), &ds, Some(kind))?;
        }
    }
    for m in &members {
        if fixed.iter().any(|(n, _)| n == m) || m == "obs" || m == "next_obs" {
            continue;
        }
        if g.loc_type_by_name(m).ok() == Some(LocationType::Dataset) {
            let ds = g
                .dataset(m)
                .map_err(|e| file_err(&format!("{gp}/{m}"), e))?;
            add(m.clone(), &ds, Some(FeatureKind::Other))?;
        }
    }
    let groups: &[&str] = if settings.next_obs {
        &["obs", "next_obs"]
    } else {
        &["obs"]
    };
    for grp in groups {
        let Ok(og) = g.group(grp) else {
            if *grp == "next_obs" {
                return Err(layout(
                    &format!("{gp}/next_obs"),
                    "a next_obs group (asked for by --next-obs)".into(),
                ));
            }
            if settings.obs_keys.is_some() {
                return Err(layout(
                    &format!("{gp}/obs"),
                    "an obs group (asked for by --obs-keys)".into(),
                ));
            }
            continue;
        };
        let mut keys = og
            .member_names()
            .map_err(|e| file_err(&format!("{gp}/{grp}"), e))?;
        if let Some(want) = &settings.obs_keys {
            for k in want {
                if !keys.contains(k) {
                    return Err(Error::UnknownObsKey {
                        file: path.to_path_buf(),
                        key: k.clone(),
                        group: format!("{gp}/{grp}"),
                        available: keys.clone(),
                    });
                }
            }
            keys.retain(|k| want.contains(k));
        }
        for k in keys {
            let ds = og
                .dataset(&k)
                .map_err(|e| file_err(&format!("{gp}/{grp}/{k}"), e))?;
            add(format!("{grp}/{k}"), &ds, None)?;
        }
    }
    Ok(cols)
}

impl OpenedSource for Robomimic {
    fn plan(&self) -> &DatasetPlan {
        &self.plan
    }

    fn provenance(&self) -> Result<Vec<SourceInfo>> {
        let io = |e: std::io::Error| Error::Io {
            path: self.path.clone(),
            source: e,
        };
        let handle = self
            .hashing
            .lock()
            .map_err(|_| io(std::io::Error::other("hash thread poisoned")))?
            .take();
        let mut sources = self.plan.sources.clone();
        if let Some(h) = handle {
            let (hash, bytes) = h
                .join()
                .map_err(|_| io(std::io::Error::other("hash thread panicked")))?
                .map_err(io)?;
            sources[0].blake3 = hash;
            sources[0].bytes = bytes;
        }
        Ok(sources)
    }

    fn read_episode(&self, index: usize) -> Result<EpisodeData> {
        let ep = &self.plan.episodes[index];
        let gp = format!("/data/{}", ep.source_name);
        let err = |object: &str, e: hdf5::Error| hdf5_error(&self.path, object, e);
        let g = self.file.group(&gp).map_err(|e| err(&gp, e))?;
        let mut columns = Vec::with_capacity(self.columns.len());
        for c in &self.columns {
            let obj = format!("{gp}/{}", c.rel);
            let ds = g.dataset(&c.rel).map_err(|e| err(&obj, e))?;
            let v: Values = read_values(&ds, c.feature.dtype).map_err(|e| err(&obj, e))?;
            if v.len() != ep.len * c.feature.elements() {
                return Err(Error::Layout {
                    file: self.path.clone(),
                    object: obj,
                    expected: format!("{} values, read {}", ep.len * c.feature.elements(), v.len()),
                });
            }
            if !self.allow_nonfinite {
                if let Some(at) = v.first_nonfinite() {
                    let per = c.feature.elements().max(1);
                    return Err(Error::NonFinite {
                        file: self.path.clone(),
                        object: obj,
                        frame: at / per,
                        element: at % per,
                    });
                }
            }
            columns.push(v);
        }
        Ok(EpisodeData {
            len: ep.len,
            columns,
            timestamps: self
                .plan
                .fps
                .map(|fps| (0..ep.len).map(|t| t as f64 / fps).collect()),
        })
    }
}
