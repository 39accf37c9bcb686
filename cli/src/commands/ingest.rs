//! `ptpdata ingest SRC --out STORE`.

use std::path::PathBuf;

use anyhow::Context;
use clap::ValueEnum;
use ptpdata_ingest::{IngestOptions, SourceSettings};
use ptpdata_schemas::{WriteMode, WriterOptions};
use serde::Serialize;

use crate::util::{human_bytes, print_json, EpisodeBar};

/// Input formats (`auto` detects from the file's contents).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Format {
    /// Detect from the file's contents.
    Auto,
    /// robomimic HDF5, or robosuite's raw demo.hdf5.
    Robomimic,
    /// A LeRobot v2.1 / v3.0 dataset directory (meta/info.json).
    Lerobot,
    /// An MCAP recording (or a directory of them), with --mapping.
    Mcap,
    /// A Diffusion Policy zarr replay buffer directory (data/<key>, meta/episode_ends).
    Zarr,
}

/// Arguments of `ptpdata ingest`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The input: a robomimic .hdf5 file, a LeRobot dataset directory, or an MCAP file (or a
    /// directory of .mcap files) with --mapping.
    pub src: PathBuf,
    /// The store directory to create.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Input format.
    #[arg(long, value_enum, default_value = "auto")]
    pub format: Format,
    /// Only these observation keys (names under obs/), comma-separated or repeated.
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub obs_keys: Option<Vec<String>>,
    /// Only the demos listed in mask/<KEY> (e.g. train, valid).
    #[arg(long)]
    pub filter_key: Option<String>,
    /// Also ingest next_obs/* as next_obs.<key> features.
    #[arg(long)]
    pub next_obs: bool,
    /// Ingest NaN/Inf values instead of refusing the file.
    #[arg(long)]
    pub allow_nonfinite: bool,
    /// MCAP: the mapping file (TOML or JSON) saying which topic and field make each feature, the
    /// target fps, the clock, max_age and what an episode is (see docs/formats.md).
    #[arg(long)]
    pub mapping: Option<PathBuf>,
    /// LeRobot: leave out video features (cameras).
    #[arg(long)]
    pub no_video: bool,
    /// LeRobot: drop episodes whose video files are missing (and say how many) instead of failing.
    #[arg(long)]
    pub skip_missing_video: bool,
    /// Replace an existing store (atomically).
    #[arg(long, conflicts_with = "append")]
    pub overwrite: bool,
    /// Add the episodes to an existing store with the same features (new store version).
    #[arg(long)]
    pub append: bool,
    /// Seconds to wait for another writer of the same store (a concurrent ingest or append, or a
    /// cache build on it) before giving up; writers of one store run one after the other.
    #[arg(long, default_value_t = 600.0, value_name = "SECONDS")]
    pub lock_wait: f64,
    /// Dataset name recorded in the manifest (default: the input file's stem; an append keeps
    /// the store's name).
    #[arg(long)]
    pub name: Option<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Raw bytes per frame part, in MiB.
    #[arg(long, default_value_t = 256)]
    pub part_mib: usize,
    /// zstd level of the Parquet files.
    #[arg(long, default_value_t = ptpdata_schemas::writer::DEFAULT_ZSTD_LEVEL)]
    pub zstd_level: i32,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// Ingest only shard I of N (from 0): a deterministic, episode-aligned 1/N of the store's
    /// frame parts, staged in OUT.shards/ (for an s3:// store beside its versions, in
    /// OUT/_ptpdata/shards/, so shards on machines that share no disk can stage and commit
    /// together); the shard that completes the set commits the store
    /// (or run `ptpdata commit OUT`). Re-running a finished shard does nothing; a failed one can
    /// be re-run alone. For a Slurm array: `--shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`.
    #[arg(long, value_name = "I/N", conflicts_with_all = ["append", "overwrite"])]
    pub shard: Option<ptpdata_ingest::ShardSpec>,
    /// With --shard: leave the commit to `ptpdata commit OUT`, even when this shard completes
    /// the set.
    #[arg(long, requires = "shard")]
    pub no_commit: bool,
}

#[derive(Serialize)]
struct ShardSummary<'a> {
    store: String,
    shard: String,
    plan: &'a str,
    outcome: &'a str,
    source_format: &'a str,
    parts: [usize; 2],
    episodes_written: u64,
    frames_written: u64,
    missing_shards: &'a [usize],
    committed: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    version: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    content_hash: Option<&'a str>,
    seconds: f64,
    warnings: &'a [String],
}

#[derive(Serialize)]
struct Summary<'a> {
    store: String,
    source_format: &'a str,
    version: u64,
    episodes_added: u64,
    frames_added: u64,
    episodes: u64,
    frames: u64,
    seconds: f64,
    frames_per_second: f64,
    content_hash: &'a str,
    warnings: &'a [String],
    /// This process's peak resident memory (VmHWM), MiB.
    peak_rss_mib: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sync_report: Option<&'a serde_json::Value>,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let mode = if self.overwrite {
            WriteMode::Overwrite
        } else if self.append {
            WriteMode::Append
        } else {
            WriteMode::CreateNew
        };
        let opts = IngestOptions {
            format: match self.format {
                Format::Auto => None,
                Format::Robomimic => Some("robomimic".into()),
                Format::Lerobot => Some("lerobot".into()),
                Format::Mcap => Some("mcap".into()),
                Format::Zarr => Some("zarr".into()),
            },
            settings: SourceSettings {
                obs_keys: self.obs_keys.clone(),
                filter_key: self.filter_key.clone(),
                next_obs: self.next_obs,
                allow_nonfinite: self.allow_nonfinite,
                no_video: self.no_video,
                skip_missing_video: self.skip_missing_video,
                mapping: self.mapping.clone(),
            },
            mode,
            writer: WriterOptions {
                part_bytes: self.part_mib.max(1) << 20,
                zstd_level: self.zstd_level,
                lock_wait: std::time::Duration::from_secs_f64(self.lock_wait.clamp(0.0, 1e9)),
                ..WriterOptions::default()
            },
            threads: crate::util::threads(self.threads),
            dataset_name: self.name.clone(),
        };
        let bar = EpisodeBar::new(self.quiet || self.json, "ingest");
        let t0 = std::time::Instant::now();
        if let Some(shard) = self.shard {
            let res = ptpdata_ingest::ingest_shard(
                &self.src,
                &self.out,
                shard,
                !self.no_commit,
                &opts,
                &bar,
            );
            bar.finish();
            let r = res.with_context(|| {
                format!(
                    "shard {shard} of the ingest of {} for {} failed; what it had not staged is \
                     not visible (run the same command again)",
                    self.src.display(),
                    self.out.display()
                )
            })?;
            let secs = t0.elapsed().as_secs_f64();
            if self.json {
                print_json(&ShardSummary {
                    store: self.out.display().to_string(),
                    shard: shard.to_string(),
                    plan: &r.plan,
                    outcome: r.outcome,
                    source_format: r.source,
                    parts: [r.parts.start, r.parts.end],
                    episodes_written: r.episodes_written,
                    frames_written: r.frames_written,
                    missing_shards: &r.missing,
                    committed: r.committed.is_some(),
                    version: r.committed.as_ref().map(|m| m.version),
                    content_hash: r.committed.as_ref().map(|m| m.content_hash.as_str()),
                    seconds: secs,
                    warnings: &r.warnings,
                })?;
            } else {
                for w in &r.warnings {
                    eprintln!("warning: {w}");
                }
                eprintln!(
                    "shard {shard} ({}): parts {}..{}, {} episodes / {} frames written in {secs:.2} s",
                    r.outcome,
                    r.parts.start,
                    r.parts.end,
                    r.episodes_written,
                    r.frames_written
                );
                match (&r.committed, r.missing.is_empty()) {
                    (Some(m), _) => eprintln!(
                        "all {} shards are in: store v{} at {} has {} episodes, {} frames",
                        shard.count,
                        m.version,
                        self.out.display(),
                        m.num_episodes,
                        m.num_frames
                    ),
                    (None, true) => eprintln!(
                        "all {} shards are staged; commit with `ptpdata commit {}`",
                        shard.count,
                        self.out.display()
                    ),
                    (None, false) => eprintln!(
                        "waiting for shard(s) {}",
                        ptpdata_schemas::shard::shard_list(&r.missing)
                    ),
                }
            }
            return Ok(0);
        }
        let res = ptpdata_ingest::ingest(&self.src, &self.out, &opts, &bar);
        bar.finish();
        let report = res.with_context(|| {
            format!(
                "ingest of {} failed; nothing was written to {}",
                self.src.display(),
                self.out.display()
            )
        })?;
        let secs = t0.elapsed().as_secs_f64();
        let m = &report.manifest;
        if self.json {
            print_json(&Summary {
                store: self.out.display().to_string(),
                source_format: report.source,
                version: m.version,
                episodes_added: report.episodes_added,
                frames_added: report.frames_added,
                episodes: m.num_episodes,
                frames: m.num_frames,
                seconds: secs,
                frames_per_second: report.frames_added as f64 / secs.max(1e-9),
                content_hash: &m.content_hash,
                warnings: &report.warnings,
                peak_rss_mib: ptpdata_bench::process::peak_rss_mib(),
                sync_report: m.env.pointer("/mcap/sync_report"),
            })?;
        } else {
            for w in &report.warnings {
                eprintln!("warning: {w}");
            }
            let size: u64 = m.files.iter().map(|f| f.bytes).sum();
            eprintln!(
                "ingested {} episodes / {} frames from {} ({}) into {} in {secs:.2} s ({:.0} frames/s); store v{} has {} episodes, {} frames, {}",
                report.episodes_added,
                report.frames_added,
                self.src.display(),
                report.source,
                self.out.display(),
                report.frames_added as f64 / secs.max(1e-9),
                m.version,
                m.num_episodes,
                m.num_frames,
                human_bytes(size)
            );
            if let Some(r) = m.env.pointer("/mcap/sync_report") {
                eprint!("{}", ptpdata_ingest::source_mcap::sync_report_table(r));
            }
        }
        Ok(0)
    }
}
