//! Caches of stores on object storage (`s3://bucket/prefix`).
//!
//! An entry is built, verified and read exactly as beside a local store, in a local mirror of the
//! store's `cache/` folder (`$PTPDATA_CACHE_HOME/s3/ID/cache/`, else `$XDG_CACHE_HOME/ptpdata` or
//! `~/.cache/ptpdata`; `ID` is a hash of the store's address), because the sampler memory-maps
//! embeddings and object storage cannot be mapped. Beside the store it is published as
//! `s3://bucket/prefix/cache/KEY/…`, its files first and `manifest.json` last with put-if-absent:
//! an entry there is complete exactly when its manifest is, and of two builders of one key the
//! second finds the first's (the key names the encoder, its preprocessing and the store's
//! content, so both built the same thing). Entries are immutable, so the mirror never goes
//! stale: opening a remote store's caches downloads the entries the mirror lacks (files first,
//! then the manifest, into a hidden folder renamed into place) and reuses the rest.
//!
//! A *sharded* build of a remote store may run on machines that share no disk (Ray tasks on
//! several nodes, a Slurm array): each shard encodes into its own mirror's staging as beside a
//! local store, then shares its row groups through the server
//! (`_ptpdata/cache-shards/KEY/`, each file before its staged hash) and takes the others' that
//! its staging lacks (checked against their hash), so the shard that completes the set finalises
//! and publishes the entry wherever it runs. The shared row groups are removed once the entry is
//! published.

use std::fs;
use std::path::{Path, PathBuf};

use ptpdata_schemas::remote::Remote;
use ptpdata_schemas::Store;

use crate::entry::MANIFEST;
use crate::{cache_dir, Error, Result};

/// The remote folder of the caches, relative to the store prefix.
const REMOTE_CACHE: &str = "cache";

/// The local mirror root of the remote store `store` (a folder standing in for the store root:
/// its `cache/` holds the entries), brought up to date with the entries published beside it.
pub fn mirror_root(store: &Store) -> Result<PathBuf> {
    let d = store
        .remote()
        .expect("mirror_root is only called for remote stores");
    let url = d.remote.url().to_string();
    let id = blake3::hash(url.as_bytes()).to_hex()[..16].to_string();
    let root = cache_home().join("s3").join(id);
    let cdir = cache_dir(&root);
    fs::create_dir_all(&cdir).map_err(|e| Error::io(&cdir, e))?;
    let note = root.join("STORE");
    if !note.exists() {
        let _ = fs::write(&note, format!("{url}\n"));
    }
    sync_down(&d.remote, &cdir)?;
    Ok(root)
}

fn cache_home() -> PathBuf {
    if let Some(p) = std::env::var_os("PTPDATA_CACHE_HOME") {
        return PathBuf::from(p);
    }
    if let Some(p) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(p).join("ptpdata");
    }
    std::env::var_os("HOME")
        .map(|h| PathBuf::from(h).join(".cache/ptpdata"))
        .unwrap_or_else(|| std::env::temp_dir().join("ptpdata-cache"))
}

/// Downloads the published entries that the mirror `cdir` lacks.
fn sync_down(remote: &Remote, cdir: &Path) -> Result<()> {
    let objs = remote.list(REMOTE_CACHE)?;
    let mut keys: Vec<&str> = objs
        .iter()
        .filter_map(|(rel, _)| {
            let rest = rel.strip_prefix("cache/")?;
            let (key, file) = rest.split_once('/')?;
            (file == MANIFEST).then_some(key)
        })
        .collect();
    keys.sort_unstable();
    keys.dedup();
    for key in keys {
        let dst = cdir.join(key);
        if dst.join(MANIFEST).is_file() {
            continue;
        }
        let tmp = cdir.join(format!(".download-{key}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&tmp);
        let prefix = format!("cache/{key}/");
        let mut files: Vec<&str> = objs
            .iter()
            .filter_map(|(rel, _)| rel.strip_prefix(&prefix))
            .filter(|f| *f != MANIFEST)
            .collect();
        files.push(MANIFEST); // last: the mirror's entry is complete when its manifest is
        for f in files {
            let b = remote.get(&format!("{prefix}{f}"))?;
            let p = tmp.join(f);
            if let Some(parent) = p.parent() {
                fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
            ptpdata_schemas::fsutil::write_synced(&p, &b).map_err(|e| Error::io(&p, e))?;
        }
        if fs::rename(&tmp, &dst).is_err() {
            // another process mirrored it first
            let _ = fs::remove_dir_all(&tmp);
        }
    }
    Ok(())
}

/// Publishes the local entry `dir` (complete, with its manifest) beside the remote store as
/// `cache/KEY/`, manifest last with put-if-absent; a no-op if that key is already published.
pub fn publish(store: &Store, dir: &Path, key: &str) -> Result<()> {
    let d = store
        .remote()
        .expect("publish is only called for remote stores");
    let r = &d.remote;
    let mrel = format!("{REMOTE_CACHE}/{key}/{MANIFEST}");
    if r.list(&mrel)?.iter().any(|(rel, _)| rel == &mrel) {
        return Ok(());
    }
    let mut files = Vec::new();
    walk(dir, dir, &mut files)?;
    for f in files.iter().filter(|f| f.as_str() != MANIFEST) {
        let p = dir.join(f);
        let b = fs::read(&p).map_err(|e| Error::io(&p, e))?;
        r.put(&format!("{REMOTE_CACHE}/{key}/{f}"), b.into(), false)?;
    }
    let p = dir.join(MANIFEST);
    let b = fs::read(&p).map_err(|e| Error::io(&p, e))?;
    match r.put(&mrel, b.into(), true) {
        Ok(()) | Err(ptpdata_schemas::Error::Conflict { .. }) => Ok(()),
        Err(e) => Err(e.into()),
    }
}

/// Files under `dir`, relative to `base`, `/`-separated.
fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
    for e in fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.flatten() {
        let p = e.path();
        if p.is_dir() {
            walk(base, &p, out)?;
        } else if let Ok(rel) = p.strip_prefix(base) {
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

/// Where the sharded builds of entry `key` share their staged row groups, relative to the store
/// prefix (outside `cache/`, which holds only published entries).
fn shared_prefix(key: &str) -> String {
    format!("_ptpdata/cache-shards/{key}")
}

/// Shares a sharded build's staged row groups through the server (see the module docs): uploads
/// this shard's (`mine`), then downloads those of `all` that `staging` lacks and the server has.
/// Each item is (row-group file, its staged-hash file), relative to `staging`.
pub(crate) fn share_staged(
    store: &Store,
    key: &str,
    staging: &Path,
    mine: &[(String, String)],
    all: &[(String, String)],
) -> Result<()> {
    let d = store
        .remote()
        .expect("share_staged is only called for remote stores");
    let r = &d.remote;
    let prefix = shared_prefix(key);
    for (f, h) in mine {
        r.upload_file(&staging.join(f), &format!("{prefix}/{f}"), &|_| {})?;
        let p = staging.join(h);
        let b = fs::read(&p).map_err(|e| Error::io(&p, e))?;
        r.put(&format!("{prefix}/{h}"), b.into(), false)?;
    }
    let shared: std::collections::HashSet<String> =
        r.list(&prefix)?.into_iter().map(|(rel, _)| rel).collect();
    for (f, h) in all {
        let (fp, hp) = (staging.join(f), staging.join(h));
        let (fr, hr) = (format!("{prefix}/{f}"), format!("{prefix}/{h}"));
        if (fp.is_file() && hp.is_file()) || !shared.contains(&hr) {
            continue;
        }
        let want = String::from_utf8_lossy(&r.get(&hr)?).trim().to_string();
        let b = r.get(&fr)?;
        if blake3::hash(&b).to_hex().as_str() != want {
            return Err(Error::Corrupt {
                file: PathBuf::from(format!("{}/{fr}", r.url())),
                what: format!("does not hash to its staged blake3 {want}"),
            });
        }
        // the row group, then its hash, as a shard writes them locally
        let tmp = fp.with_extension("parquet.download");
        ptpdata_schemas::fsutil::write_synced(&tmp, &b).map_err(|e| Error::io(&tmp, e))?;
        fs::rename(&tmp, &fp).map_err(|e| Error::io(&fp, e))?;
        if let Some(parent) = hp.parent() {
            fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        ptpdata_schemas::fsutil::write_synced(&hp, want.as_bytes())
            .map_err(|e| Error::io(&hp, e))?;
    }
    Ok(())
}

/// Removes what the sharded builds of `key` shared, once the entry is published (best effort:
/// an entry is complete without it).
pub(crate) fn remove_shared(store: &Store, key: &str) {
    if let Some(d) = store.remote() {
        let _ = d.remote.remove_dir(&shared_prefix(key));
    }
}
