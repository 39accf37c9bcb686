//! `manifest.json`: the commit record of a store.
//!
//! The manifest is written last. Its presence means every file it lists was fully written and
//! fsynced, and its `files` list (path, size, blake3) is what `validate` checks the directory
//! against. `content_hash` condenses the data files into one key that downstream caches (the
//! embedding cache-store) use to notice that a store changed.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::feature::Feature;

/// Value of [`Manifest::format`].
pub const STORE_FORMAT: &str = "ptpdata.episode-store";
/// The on-disk format version this crate writes and reads.
pub const STORE_FORMAT_VERSION: u32 = 1;
/// File name of the manifest.
pub const MANIFEST_FILE: &str = "manifest.json";
/// File name of the episode table.
pub const EPISODES_FILE: &str = "episodes.parquet";
/// File name of the statistics.
pub const STATS_FILE: &str = "stats.json";
/// Directory of the frame tables.
pub const FRAMES_DIR: &str = "frames";

/// Folder of the embedding caches (`ptpdata-cache-store`); not part of the store's file list.
pub const CACHE_DIR: &str = "cache";

/// Name of frame part `i` relative to the store root.
pub fn part_path(i: usize) -> String {
    format!("{FRAMES_DIR}/part-{i:05}.parquet")
}

/// One input file the store was made from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceInfo {
    /// Path as given to `ingest` (made absolute).
    pub path: String,
    /// Source format name (`robomimic`).
    pub format: String,
    /// blake3 of the file's bytes, hex.
    pub blake3: String,
    /// Size in bytes.
    pub bytes: u64,
    /// Episodes taken from this file.
    pub episodes: u64,
}

/// One data file of the store.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Path relative to the store root, `/`-separated.
    pub path: String,
    /// Size in bytes.
    pub bytes: u64,
    /// blake3 of the bytes, hex.
    pub blake3: String,
}

/// The manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Always [`STORE_FORMAT`].
    pub format: String,
    /// [`STORE_FORMAT_VERSION`] at write time.
    pub format_version: u32,
    /// Store version: 1 when created, +1 for every append.
    pub version: u64,
    /// Dataset name (defaults to the source file's stem).
    pub dataset_name: String,
    /// Frames per second, when the source says.
    pub fps: Option<f64>,
    /// Environment and robot metadata from the source (robomimic `env_args`, robosuite `env`).
    pub env: serde_json::Value,
    /// Per-frame features, in column order.
    pub features: Vec<Feature>,
    /// Split / filter-key name → number of member episodes.
    pub splits: BTreeMap<String, u64>,
    /// Provenance.
    pub sources: Vec<SourceInfo>,
    /// Episodes in the store.
    pub num_episodes: u64,
    /// Frames in the store.
    pub num_frames: u64,
    /// Whether NaN/Inf were allowed into float features at ingest (`--allow-nonfinite`).
    pub allow_nonfinite: bool,
    /// The data files (episode table, frame parts, stats) with sizes and hashes.
    pub files: Vec<FileEntry>,
    /// blake3 over the sorted `(path, blake3)` of the episode table and frame parts.
    pub content_hash: String,
    /// RFC 3339 UTC time of creation of this version.
    pub created_at: String,
    /// ptpdata version that wrote it.
    pub ptpdata_version: String,
}

/// The content hash of a set of data files: blake3 over `path\0hash\n` lines sorted by path.
/// `stats.json` is excluded: it is derived from the data.
pub fn content_hash(files: &[FileEntry]) -> String {
    let mut v: Vec<&FileEntry> = files.iter().filter(|f| f.path != STATS_FILE).collect();
    v.sort_by(|a, b| a.path.cmp(&b.path));
    let mut h = blake3::Hasher::new();
    for f in v {
        h.update(f.path.as_bytes());
        h.update(b"\0");
        h.update(f.blake3.as_bytes());
        h.update(b"\n");
    }
    h.finalize().to_hex().to_string()
}

/// The current UTC time as RFC 3339 (`2026-12-13T03:41:49Z`), without a date-time dependency.
pub fn now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    rfc3339_from_unix(secs)
}

fn rfc3339_from_unix(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_known_instants() {
        assert_eq!(rfc3339_from_unix(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339_from_unix(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339_from_unix(1_796_960_509), "2026-12-11T03:41:49Z");
    }

    #[test]
    fn content_hash_ignores_order_and_stats() {
        let f = |p: &str, h: &str| FileEntry {
            path: p.into(),
            bytes: 1,
            blake3: h.into(),
        };
        let a = content_hash(&[f("b", "2"), f("a", "1"), f(STATS_FILE, "x")]);
        let b = content_hash(&[f("a", "1"), f("b", "2")]);
        assert_eq!(a, b);
        assert_ne!(a, content_hash(&[f("a", "1"), f("b", "3")]));
    }
}
