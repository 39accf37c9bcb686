//! `ptpdata commit STORE`: merges the shards of a sharded ingest (`ingest --shard I/N`) into one
//! new store version, or with `--status` says which shards are staged. Thin: the work is
//! `ptpdata_schemas::shard`.

use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;

use crate::util::print_json;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store the shards were ingested for (`ingest --out STORE --shard I/N`).
    pub store: PathBuf,
    /// Only report which shards are staged and which are missing (exit 1 while any is missing).
    #[arg(long)]
    pub status: bool,
    /// How long to wait for another writer of the store, in seconds.
    #[arg(long, default_value_t = 600.0, value_name = "SECONDS")]
    pub lock_wait: f64,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Summary<'a> {
    store: String,
    shards: usize,
    committed_now: bool,
    version: u64,
    episodes: u64,
    frames: u64,
    content_hash: &'a str,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        if self.status {
            let s = ptpdata_schemas::shard::shard_status(&self.store)
                .with_context(|| format!("no shard status for {}", self.store.display()))?;
            if self.json {
                print_json(&s)?;
            } else {
                eprintln!(
                    "{}: {} of {} shards staged{}",
                    s.staging.display(),
                    s.done.len(),
                    s.count,
                    if s.missing.is_empty() {
                        String::new()
                    } else {
                        format!(
                            "; missing {}",
                            ptpdata_schemas::shard::shard_list(&s.missing)
                        )
                    }
                );
            }
            return Ok(if s.missing.is_empty() && !s.done.is_empty() {
                0
            } else {
                1
            });
        }
        let opts = ptpdata_schemas::WriterOptions {
            lock_wait: std::time::Duration::from_secs_f64(self.lock_wait.clamp(0.0, 1e9)),
            ..Default::default()
        };
        let r = ptpdata_schemas::shard::commit_shards(&self.store, opts).with_context(|| {
            format!(
                "cannot commit the shards of {}; nothing was changed",
                self.store.display()
            )
        })?;
        let m = &r.manifest;
        if self.json {
            print_json(&Summary {
                store: self.store.display().to_string(),
                shards: r.shards,
                committed_now: r.committed_now,
                version: m.version,
                episodes: m.num_episodes,
                frames: m.num_frames,
                content_hash: &m.content_hash,
            })?;
        } else if r.committed_now {
            eprintln!(
                "committed {} shards: store v{} at {} has {} episodes, {} frames",
                r.shards,
                m.version,
                self.store.display(),
                m.num_episodes,
                m.num_frames
            );
        } else {
            eprintln!(
                "the shards of {} were already committed (v{}, {} episodes)",
                self.store.display(),
                m.version,
                m.num_episodes
            );
        }
        Ok(0)
    }
}
