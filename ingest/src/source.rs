//! The [`Source`] trait: one implementation per input format.
//!
//! A source is opened once ([`Source::open`]), which reads only metadata and validates the layout
//! up front, so that a malformed file fails before anything is written. The opened source then
//! hands out episodes by index ([`OpenedSource::read_episode`]); random access (rather than one
//! iterator) is what lets the pipeline read several episodes at once while keeping memory bounded
//! by the episodes in flight.

use std::path::Path;

use ptpdata_schemas::{EpisodeData, Feature, SourceInfo};

use crate::Result;

/// Format-independent ingest settings (each source documents which it honours).
#[derive(Clone, Debug, Default)]
pub struct SourceSettings {
    /// Only these observation keys (robomimic: names under `obs/`); `None` = all.
    pub obs_keys: Option<Vec<String>>,
    /// Only the episodes of this filter key / split.
    pub filter_key: Option<String>,
    /// Also ingest `next_obs/*` (robomimic).
    pub next_obs: bool,
    /// Let NaN/Inf through instead of refusing the input.
    pub allow_nonfinite: bool,
    /// Skip video features (LeRobot).
    pub no_video: bool,
    /// Drop episodes whose video files are missing instead of refusing the input (LeRobot).
    pub skip_missing_video: bool,
    /// The mapping file that turns topics into features (MCAP).
    pub mapping: Option<std::path::PathBuf>,
}

/// One episode as planned from metadata.
#[derive(Clone, Debug)]
pub struct EpisodePlan {
    /// Name in the source (`demo_10`).
    pub source_name: String,
    /// Frames.
    pub len: usize,
    /// Splits / filter keys the episode belongs to.
    pub splits: Vec<String>,
    /// Per-episode metadata (a JSON object).
    pub metadata: serde_json::Value,
}

/// What a source found in its input, before reading any frame data.
#[derive(Clone, Debug)]
pub struct DatasetPlan {
    /// Dataset name.
    pub dataset_name: String,
    /// Frames per second, if the source knows.
    pub fps: Option<f64>,
    /// Environment / robot metadata.
    pub env: serde_json::Value,
    /// The store features, in column order.
    pub features: Vec<Feature>,
    /// Episodes, in store order.
    pub episodes: Vec<EpisodePlan>,
    /// Provenance of the input files (hashes may still be empty here: the complete record comes
    /// from [`OpenedSource::provenance`]).
    pub sources: Vec<SourceInfo>,
    /// Things worth telling the user that are not errors (skipped groups, …).
    pub warnings: Vec<String>,
}

/// An input format.
pub trait Source: Send + Sync {
    /// Stable name, as accepted by `--format`.
    fn name(&self) -> &'static str;

    /// What this source reads, for error messages ("an HDF5 file in robomimic layout").
    fn expects(&self) -> &'static str;

    /// A cheap check (magic bytes, a marker file) that this source could read `path`.
    fn can_read(&self, path: &Path) -> bool;

    /// Opens `path`, reads its metadata and validates the layout.
    fn open(&self, path: &Path, settings: &SourceSettings) -> Result<Box<dyn OpenedSource>>;
}

/// An opened input.
pub trait OpenedSource: Send + Sync {
    /// The plan made at open time.
    fn plan(&self) -> &DatasetPlan;

    /// Reads episode `index` of the plan. May be called from several threads at once.
    fn read_episode(&self, index: usize) -> Result<EpisodeData>;

    /// The provenance of the inputs, with content hashes; called once, after the last episode
    /// (so that a source can hash its files while episodes are being read).
    fn provenance(&self) -> Result<Vec<SourceInfo>> {
        Ok(self.plan().sources.clone())
    }
}

/// The built-in sources, in auto-detection order.
pub fn iter_sources() -> impl Iterator<Item = &'static dyn Source> {
    BUILTIN_SOURCES.iter().copied()
}

static BUILTIN_SOURCES: &[&dyn Source] = &[
    #[cfg(feature = "robomimic")]
    &crate::source_robomimic::RobomimicSource,
    #[cfg(feature = "lerobot")]
    &crate::source_lerobot::LerobotSource,
    #[cfg(feature = "mcap")]
    &crate::source_mcap::McapSource,
    #[cfg(feature = "zarr")]
    &crate::source_zarr::ZarrSource,
];

/// What to say about an input path that does not exist; a path shaped like a Hugging Face Hub
/// id (`lerobot/pusht`: relative, two plain parts, no extension) gets a hint, since LeRobot users
/// pass those to `LeRobotDataset`, which downloads them.
fn missing_input(path: &Path) -> String {
    let s = path.to_string_lossy();
    let parts: Vec<&str> = s.split('/').collect();
    let plain = |p: &str| {
        !p.is_empty()
            && !p.starts_with('.')
            && !p.contains('.')
            && p.chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_".contains(c))
    };
    if path.is_relative() && parts.len() == 2 && parts.iter().all(|p| plain(p)) {
        format!(
            "the input does not exist here; {s:?} looks like a Hugging Face Hub id, and ptpdata \
             reads local files only (it downloads nothing): fetch the dataset first, e.g. \
             `huggingface-cli download {s} --repo-type dataset --local-dir {}`, then ingest \
             that folder",
            parts[1]
        )
    } else {
        "the input does not exist".into()
    }
}

/// The source named `name`, or the first that can read `path` when `name` is `None`/`"auto"`.
pub fn find_source(name: Option<&str>, path: &Path) -> Result<&'static dyn Source> {
    // Say what is wrong with the input itself before asking every source whether it reads it.
    match std::fs::metadata(path) {
        Err(e) => {
            return Err(crate::Error::Io {
                path: path.to_path_buf(),
                source: if e.kind() == std::io::ErrorKind::NotFound {
                    std::io::Error::new(e.kind(), missing_input(path))
                } else {
                    e
                },
            })
        }
        Ok(m) if m.is_file() && m.len() == 0 => {
            return Err(crate::Error::Unreadable {
                file: path.to_path_buf(),
                why: "the input is an empty file (0 bytes)".into(),
            })
        }
        Ok(_) => {
            // A FIFO or a device would block the sniffing (or read without end).
            ptpdata_schemas::fsutil::check_input_kind(path).map_err(|e| crate::Error::Io {
                path: path.to_path_buf(),
                source: e,
            })?;
        }
    }
    match name {
        Some(n) if n != "auto" => {
            iter_sources()
                .find(|s| s.name() == n)
                .ok_or_else(|| crate::Error::UnknownFormat {
                    name: n.to_string(),
                    known: iter_sources()
                        .map(|s| s.name())
                        .collect::<Vec<_>>()
                        .join(", "),
                })
        }
        _ => iter_sources()
            .find(|s| s.can_read(path))
            .ok_or_else(|| crate::Error::NoSource {
                path: path.to_path_buf(),
                tried: iter_sources()
                    .map(|s| format!("{}, which expects {}", s.name(), s.expects()))
                    .collect::<Vec<_>>()
                    .join("; "),
            }),
    }
}
