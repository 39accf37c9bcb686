//! Sharded writes to a store on object storage (`s3://bucket/prefix`).
//!
//! Why this shape: the shards of a Slurm array or a Ray job run on machines that share no file
//! system, so their staging has to live where all of them (and the commit) can see it: beside
//! the store's versions, in `_ptpdata/shards/PLAN/shard-00003-of-00008/` — the shard's frame
//! parts, then its `shard.json` last. A shard is staged exactly when its record exists; a shard
//! killed while uploading leaves parts without a record, which its re-run overwrites with the
//! same bytes (the parts are a function of the plan). Each shard is first written locally by
//! the same [`ShardWriter`] as a local store's (in `$PTPDATA_STAGING`), then uploaded.
//!
//! The commit never moves the frames through the committing machine: it reads the shard
//! records, reads only the low-dim columns of each staged part by range (the statistics'
//! quantile samples, as the local commit does), writes the episode table, statistics and
//! manifest locally as the local commit would, and publishes them as version 1 with the parts
//! *copied on the server* from staging — and, as every remote write, makes the version visible
//! by creating its record with put-if-absent. Then it leaves `COMMITTED` (the content hash) in
//! the plan's staging and removes the shard directories. A commit killed at any point loses
//! nothing: before the record nothing is visible and running it again redoes it; after it, the
//! re-run recognises the version as this commit's (the same frame files) and only cleans up.
//! Two shards finishing at once both commit; the loser of the record race finds the winner's
//! version and returns it.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::{
    check_complete, merged_outputs, same_frames, set_status, shard_err, CommitReport, ShardRecord,
    ShardSpec, ShardStart, ShardStatus, ShardWriter, COMMITTED_FILE, SHARD_FILE, SHARD_FORMAT,
};
use crate::feature::Feature;
use crate::manifest::{part_path, FileEntry, Manifest};
use crate::remote::{staging_root, Remote, Staging};
use crate::writer::{StoreWriter, WriteMode, WriterOptions};
use crate::{Error, Result};

/// Where a remote store's shards are staged, relative to its prefix.
pub const REMOTE_STAGING: &str = "_ptpdata/shards";

/// Where a finished shard goes: its directory in the remote staging.
pub(crate) struct Upload {
    remote: Arc<Remote>,
    prefix: String,
    /// The local staging the shard was written in, removed with this.
    _staging: Staging,
}

impl Upload {
    /// Uploads the shard written locally at `dir`: its parts, then its record.
    pub(crate) fn upload(&self, dir: &Path, rec: &ShardRecord) -> Result<()> {
        for p in &rec.parts {
            let rel = part_path(p.index);
            self.remote
                .upload_file(&dir.join(&rel), &format!("{}/{rel}", self.prefix), &|_| {})?;
        }
        let body = serde_json::to_vec_pretty(rec)?;
        self.remote
            .put(&format!("{}/{SHARD_FILE}", self.prefix), body.into(), false)
    }
}

fn plan_prefix(plan: &str) -> String {
    format!("{REMOTE_STAGING}/{plan}")
}

/// The plan's staging as messages name it.
fn location(remote: &Remote, plan: &str) -> PathBuf {
    PathBuf::from(format!("{}/{}", remote.url(), plan_prefix(plan)))
}

fn connect(store: &Path) -> Result<Arc<Remote>> {
    Remote::connect(store.to_str().unwrap_or_default())
}

fn parse_record(remote: &Remote, rel: &str, b: &[u8]) -> Result<ShardRecord> {
    let file = format!("{}/{rel}", remote.url());
    let r: ShardRecord = serde_json::from_slice(b).map_err(|e| Error::Corrupt {
        file: file.clone(),
        what: format!("not a shard record: {e}"),
    })?;
    if r.format != SHARD_FORMAT {
        return Err(Error::Corrupt {
            file,
            what: format!("format {:?}, expected {SHARD_FORMAT:?}", r.format),
        });
    }
    Ok(r)
}

/// Whether plan `plan`'s shards are committed: its `COMMITTED` names the content hash of the
/// store's latest version.
fn committed(remote: &Remote, plan: &str) -> Result<Option<Manifest>> {
    let Some(hash) = remote.get_opt(&format!("{}/{COMMITTED_FILE}", plan_prefix(plan)))? else {
        return Ok(None);
    };
    let hash = String::from_utf8_lossy(&hash).trim().to_string();
    Ok(remote
        .latest()?
        .map(|r| r.manifest)
        .filter(|m| m.content_hash == hash))
}

/// [`ShardWriter::start`] for a remote store.
pub(super) fn start(
    store: &Path,
    plan: &str,
    shard: ShardSpec,
    features: Vec<Feature>,
    options: WriterOptions,
) -> Result<ShardStart> {
    let remote = connect(store)?;
    if committed(&remote, plan)?.is_some() {
        return Ok(ShardStart::Committed);
    }
    let prefix = format!("{}/{}", plan_prefix(plan), shard.dir_name());
    let rec_rel = format!("{prefix}/{SHARD_FILE}");
    if let Some(b) = remote.get_opt(&rec_rel)? {
        return Ok(ShardStart::Done(Box::new(parse_record(
            &remote, &rec_rel, &b,
        )?)));
    }
    if let Some(r) = remote.latest()? {
        // a store that is not this plan's commit: sharded writes make new stores only
        return Err(Error::Exists(
            format!("{} (version {})", remote.url(), r.version).into(),
        ));
    }
    let staging = Staging::new(&staging_root())?;
    let local = staging.path().join("store");
    match ShardWriter::start_local(&local, plan, shard, features, options)? {
        ShardStart::Write(mut w) => {
            w.upload = Some(Upload {
                remote,
                prefix,
                _staging: staging,
            });
            Ok(ShardStart::Write(w))
        }
        other => Ok(other),
    }
}

/// What is staged for one plan.
struct Staged {
    plan: String,
    recs: Vec<ShardRecord>,
    status: ShardStatus,
    /// Every staged object (relative to the store prefix) and its size.
    sizes: Vec<(String, u64)>,
}

/// The finished shards of plan `plan` (or the single plan staged), with each staged object's
/// size.
fn staged(remote: &Remote, plan: Option<&str>) -> Result<Staged> {
    let plan = match plan {
        Some(p) => p.to_string(),
        None => only_plan(remote)?,
    };
    let objs = remote.list(&plan_prefix(&plan))?;
    let mut recs = Vec::new();
    for (rel, _) in &objs {
        let Some(dir) = rel.strip_suffix(&format!("/{SHARD_FILE}")) else {
            continue;
        };
        if !dir
            .rsplit('/')
            .next()
            .is_some_and(|d| d.starts_with("shard-"))
        {
            continue;
        }
        let b = remote.get(rel)?;
        recs.push(parse_record(remote, rel, &b)?);
    }
    let (recs, status) = set_status(&location(remote, &plan), &plan, recs)?;
    let sizes = objs.into_iter().map(|(r, m)| (r, m.size)).collect();
    Ok(Staged {
        plan,
        recs,
        status,
        sizes,
    })
}

/// The single plan staged for the store.
fn only_plan(remote: &Remote) -> Result<String> {
    let mut plans: Vec<String> = remote
        .list(REMOTE_STAGING)?
        .into_iter()
        .filter_map(|(rel, _)| {
            let rest = rel.strip_prefix(REMOTE_STAGING)?.trim_start_matches('/');
            let (plan, _) = rest.split_once('/')?;
            Some(plan.to_string())
        })
        .collect();
    plans.sort();
    plans.dedup();
    let root = PathBuf::from(format!("{}/{REMOTE_STAGING}", remote.url()));
    match plans.len() {
        0 => Err(shard_err(&root, "no shards are staged for this store")),
        1 => Ok(plans.remove(0)),
        n => Err(shard_err(
            &root,
            format!(
                "shards of {n} different plans are staged ({}): the shards were run with \
                 different sources, shard counts or settings; remove the plans that are not \
                 wanted",
                plans.join(", ")
            ),
        )),
    }
}

/// [`super::shard_status`] / [`super::plan_status`] of a remote store.
pub(super) fn status(store: &Path, plan: Option<&str>) -> Result<ShardStatus> {
    let remote = connect(store)?;
    staged(&remote, plan).map(|s| s.status)
}

/// Marks the plan committed, then removes its shard directories.
fn finish(remote: &Remote, plan: &str, manifest: &Manifest) -> Result<()> {
    remote.put(
        &format!("{}/{COMMITTED_FILE}", plan_prefix(plan)),
        manifest.content_hash.clone().into_bytes().into(),
        false,
    )?;
    let mut dirs: Vec<String> = remote
        .list(&plan_prefix(plan))?
        .into_iter()
        .filter_map(|(rel, _)| {
            let rest = rel
                .strip_prefix(&plan_prefix(plan))?
                .trim_start_matches('/');
            let (d, _) = rest.split_once('/')?;
            d.starts_with("shard-")
                .then(|| format!("{}/{d}", plan_prefix(plan)))
        })
        .collect();
    dirs.sort();
    dirs.dedup();
    for d in dirs {
        remote.remove_dir(&d)?;
    }
    Ok(())
}

/// [`super::commit_shards`] / [`super::commit_plan`] of a remote store (see the module docs).
pub(super) fn commit(
    store: &Path,
    plan: Option<&str>,
    options: WriterOptions,
) -> Result<CommitReport> {
    let remote = connect(store)?;
    let Staged {
        plan,
        recs,
        status,
        sizes,
    } = staged(&remote, plan)?;
    if let Some(manifest) = committed(&remote, &plan)? {
        return Ok(CommitReport {
            manifest,
            shards: 0,
            committed_now: false,
        });
    }
    let plan_dir = location(&remote, &plan);
    check_complete(&plan_dir, &recs, &status)?;
    let files: Vec<FileEntry> = recs
        .iter()
        .flat_map(|r| r.parts.iter().map(|p| p.file.clone()))
        .collect();
    // an earlier commit of these shards, killed before it cleaned up; or another store
    if let Some(r) = remote.latest()? {
        if same_frames(&r.manifest, &files) {
            finish(&remote, &plan, &r.manifest)?;
            return Ok(CommitReport {
                manifest: r.manifest,
                shards: recs.len(),
                committed_now: false,
            });
        }
        return Err(Error::Exists(
            format!("{} (version {})", remote.url(), r.version).into(),
        ));
    }

    let built = build(&remote, &plan, &plan_dir, &recs, &sizes, options);
    match built {
        Ok(record) => {
            finish(&remote, &plan, &record.manifest)?;
            Ok(CommitReport {
                manifest: record.manifest,
                shards: recs.len(),
                committed_now: true,
            })
        }
        // Another shard of the set committed first (the record race, or its clean-up removed
        // the staging this one was reading): its version is this commit.
        Err(e) => match remote.latest()? {
            Some(r) if same_frames(&r.manifest, &files) => {
                finish(&remote, &plan, &r.manifest)?;
                Ok(CommitReport {
                    manifest: r.manifest,
                    shards: recs.len(),
                    committed_now: false,
                })
            }
            _ => Err(e),
        },
    }
}

/// Writes the new version's tables locally and publishes it with the staged parts copied.
fn build(
    remote: &Remote,
    plan: &str,
    plan_dir: &Path,
    recs: &[ShardRecord],
    sizes: &[(String, u64)],
    options: WriterOptions,
) -> Result<crate::remote::VersionRecord> {
    let first = &recs[0];
    let staging = Staging::new(&staging_root())?;
    let local = staging.path().join("store");
    let writer = StoreWriter::create(
        &local,
        first.features.clone(),
        WriteMode::CreateNew,
        options,
    )?;
    let mut copies = Vec::new();
    let outputs = merged_outputs(plan_dir, recs, |r, p, lowdim, stats| {
        let rel = part_path(p.index);
        let obj = format!("{}/{}/{rel}", plan_prefix(plan), r.shard.dir_name());
        let size = sizes.iter().find(|(o, _)| *o == obj).map(|(_, n)| *n);
        if size != Some(p.file.bytes) {
            return Err(Error::Corrupt {
                file: format!("{}/{obj}", remote.url()),
                what: match size {
                    Some(n) => format!("{n} bytes, shard.json says {}", p.file.bytes),
                    None => "missing, though shard.json lists it".into(),
                },
            });
        }
        crate::reader::part_column_values_remote(
            remote,
            &obj,
            p.file.bytes,
            &first.features,
            lowdim,
            &mut |i, v| stats.feed_values(i, v),
        )?;
        copies.push((rel, obj));
        Ok(())
    })?;
    writer.commit(outputs, first.meta.clone())?;
    remote.publish_with(&local, 1, &copies, &|_| {})
}
