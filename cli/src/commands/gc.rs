//! `ptpdata gc s3://BUCKET/PREFIX`: removes the version directories of a store on object storage
//! that no version record names (left by a writer that was killed, or that lost a commit race
//! and could not clean up), once they are older than the grace period, and aborts the multipart
//! uploads under the prefix that were never completed (a client that died mid-upload). Thin:
//! the work is `ptpdata_schemas::remote::Remote::gc`.

use std::path::PathBuf;

use anyhow::Context;

use crate::util::{human_bytes, print_json};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store, `s3://bucket/prefix` (local stores need no gc: their writers clean up).
    pub store: PathBuf,
    /// Keep unreferenced directories younger than this many seconds: a write may still be
    /// uploading into one (its record comes last).
    #[arg(long, default_value_t = 3600.0, value_name = "SECONDS")]
    pub grace: f64,
    /// Also remove the stale staging of sharded ingests and sharded cache builds (older than
    /// the grace period; listed in the report either way). Off by default: a shard set may still
    /// be waiting for its last shards, and removing it loses the finished shards' work.
    #[arg(long)]
    pub staging: bool,
    /// Only report what would be removed.
    #[arg(long)]
    pub dry_run: bool,
    /// Print a JSON report on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let url = self.store.to_str().unwrap_or_default();
        if !ptpdata_schemas::is_remote(&self.store) {
            anyhow::bail!(
                "{}: gc is for stores on object storage (s3://bucket/prefix); a local store's \
                 writers remove what they leave behind themselves",
                self.store.display()
            );
        }
        let grace = std::time::Duration::from_secs_f64(self.grace.clamp(0.0, 1e12));
        let remote = ptpdata_schemas::remote::Remote::connect(url)?;
        let r = remote
            .gc_with(grace, self.dry_run, self.staging)
            .with_context(|| format!("gc of {url} failed part way; run it again"))?;
        if self.json {
            print_json(&r)?;
        } else {
            eprintln!(
                "{url}: {} live version director{}, {} {} ({} objects, {}), {} younger than {:.0} s kept",
                r.live_dirs.len(),
                if r.live_dirs.len() == 1 { "y" } else { "ies" },
                r.removed_dirs.len(),
                if self.dry_run { "would be removed" } else { "removed" },
                r.removed_objects,
                human_bytes(r.removed_bytes),
                r.young_dirs.len(),
                self.grace
            );
            if !r.stale_staging.is_empty() {
                eprintln!(
                    "{} stale shard staging director{} ({}){}",
                    r.stale_staging.len(),
                    if r.stale_staging.len() == 1 {
                        "y"
                    } else {
                        "ies"
                    },
                    r.stale_staging.join(", "),
                    if r.staging_removed {
                        " removed"
                    } else {
                        ": kept (remove with --staging)"
                    }
                );
            }
            if r.aborted_uploads > 0 {
                eprintln!(
                    "{} incomplete multipart upload{} {} ({})",
                    r.aborted_uploads,
                    if r.aborted_uploads == 1 { "" } else { "s" },
                    if self.dry_run {
                        "would be aborted"
                    } else {
                        "aborted"
                    },
                    r.incomplete_uploads.join(", ")
                );
            }
        }
        Ok(0)
    }
}
