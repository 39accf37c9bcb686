//! `ptpdata info STORE`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use ptpdata_schemas::{Feature, SourceInfo, Store};
use serde::Serialize;

use crate::util::{human_bytes, print_json};

/// Arguments of `ptpdata info`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store directory.
    pub store: PathBuf,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

/// Everything `info` reports.
#[derive(Serialize)]
pub struct Info<'a> {
    pub store: String,
    pub dataset_name: &'a str,
    pub version: u64,
    pub format_version: u32,
    pub fps: Option<f64>,
    pub episodes: u64,
    pub frames: u64,
    pub episode_length: LengthSummary,
    pub size_on_disk: u64,
    pub content_hash: &'a str,
    pub created_at: &'a str,
    pub features: &'a [Feature],
    pub splits: &'a BTreeMap<String, u64>,
    pub sources: &'a [SourceInfo],
    pub env: &'a serde_json::Value,
}

#[derive(Serialize)]
pub struct LengthSummary {
    pub min: u64,
    pub max: u64,
    pub mean: f64,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let store = Store::open(&self.store)
            .with_context(|| format!("cannot open store {}", self.store.display()))?;
        print_info(&store, self.json)?;
        Ok(0)
    }
}

/// Prints `info` for an open store (also used by `ptpdata demo`).
pub fn print_info(store: &Store, json: bool) -> anyhow::Result<()> {
    let m = store.manifest();
    let lens: Vec<u64> = store.episodes().iter().map(|e| e.length).collect();
    let info = Info {
        store: store.root().display().to_string(),
        dataset_name: &m.dataset_name,
        version: m.version,
        format_version: m.format_version,
        fps: m.fps,
        episodes: m.num_episodes,
        frames: m.num_frames,
        episode_length: LengthSummary {
            min: lens.iter().copied().min().unwrap_or(0),
            max: lens.iter().copied().max().unwrap_or(0),
            mean: if lens.is_empty() {
                0.0
            } else {
                lens.iter().sum::<u64>() as f64 / lens.len() as f64
            },
        },
        size_on_disk: store.size_on_disk(),
        content_hash: &m.content_hash,
        created_at: &m.created_at,
        features: &m.features,
        splits: &m.splits,
        sources: &m.sources,
        env: &m.env,
    };
    if json {
        return Ok(print_json(&info)?);
    }
    use std::io::Write;
    let mut o = std::io::stdout().lock();
    writeln!(
        o,
        "store        {} (version {}, format {})",
        info.store, info.version, info.format_version
    )?;
    writeln!(
        o,
        "dataset      {}{}",
        info.dataset_name,
        info.fps.map(|f| format!("  ({f} fps)")).unwrap_or_default()
    )?;
    writeln!(
        o,
        "episodes     {}   frames {}   length min/mean/max {}/{:.1}/{}",
        info.episodes,
        info.frames,
        info.episode_length.min,
        info.episode_length.mean,
        info.episode_length.max
    )?;
    writeln!(o, "size         {} on disk", human_bytes(info.size_on_disk))?;
    writeln!(o, "content      {}", info.content_hash)?;
    writeln!(o, "created      {}", info.created_at)?;
    let splits: Vec<String> = info
        .splits
        .iter()
        .map(|(k, v)| format!("{k} ({v})"))
        .collect();
    writeln!(
        o,
        "splits       {}",
        if splits.is_empty() {
            "none".into()
        } else {
            splits.join(", ")
        }
    )?;
    for s in info.sources {
        writeln!(
            o,
            "source       {} {}  ({} episodes, {}, blake3 {})",
            s.format,
            s.path,
            s.episodes,
            human_bytes(s.bytes),
            &s.blake3[..16]
        )?;
    }
    writeln!(o, "features")?;
    let w = info
        .features
        .iter()
        .map(|f| f.name.len())
        .max()
        .unwrap_or(4)
        .max(4);
    writeln!(o, "  {:w$}  {:7} {:8} shape", "name", "kind", "dtype")?;
    for f in info.features {
        writeln!(
            o,
            "  {:w$}  {:7} {:8} {:?}",
            f.name,
            f.kind.to_string(),
            f.dtype.name(),
            f.shape
        )?;
    }
    Ok(())
}
