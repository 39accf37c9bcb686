//! Stores on S3-compatible object storage: `s3://bucket/prefix`.
//!
//! Object storage has no rename, so the local commit protocol (build beside, fsync, rename the
//! directory in) cannot be used. A remote store is committed the way the table formats (Delta,
//! Iceberg) do it instead:
//!
//! ```text
//! s3://bucket/prefix/
//!   _ptpdata/versions/00000000000000000001.json   version record: {version, dir, manifest}
//!   _ptpdata/versions/00000000000000000002.json   created with put-if-absent, never rewritten
//!   v-00000000000000000001-<writer>/              one version's files: the local layout
//!     manifest.json, episodes.parquet, stats.json, frames/part-00000.parquet …
//! ```
//!
//! - Data files are immutable and uniquely named: each write uploads a complete local-layout
//!   store into a directory no other writer uses (`v-VERSION-WRITER`, the writer id random).
//! - A version becomes visible only when its record is created, with `If-None-Match: *`
//!   (object_store's `PutMode::Create`). Of two writers that both want version `n`, exactly one
//!   record is created; the other gets [`Error::Conflict`] and its directory is removed (or left
//!   to `gc` if it dies first). Readers take the highest record; a record is one PUT, so it is
//!   there whole or not at all.
//! - A writer killed at any point leaves at most a directory that no record names: invisible to
//!   readers, and removed by [`Remote::gc`] once it is older than the grace period (so that a
//!   write still uploading is never collected).
//!
//! Reads go through parquet's async reader on byte ranges ([`crate::Store`] keeps one
//! [`RemoteDir`] per open store): the footer and page index once per part, then only the column
//! chunks and pages of the rows asked for. The async work runs on a small tokio runtime owned by
//! the [`Remote`]; the crate's API stays blocking, like the local one.
//!
//! Credentials, region and endpoint come from the usual `AWS_*` environment (`AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_REGION`, `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP=true` for a local
//! server), as object_store's `AmazonS3Builder::from_env` reads them.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3Builder, S3ConditionalPut};
use object_store::path::Path as ObjPath;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload};
use serde::{Deserialize, Serialize};

pub use crate::is_remote;
use crate::manifest::{Manifest, MANIFEST_FILE};
use crate::{Error, Result};

/// Folder of the version records, relative to the store prefix.
pub const VERSIONS_DIR: &str = "_ptpdata/versions";
/// Value of [`VersionRecord::format`].
pub const VERSION_FORMAT: &str = "ptpdata.store-version";

/// The commit record of one version of a remote store.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VersionRecord {
    /// [`VERSION_FORMAT`].
    pub format: String,
    /// The version number (1, 2, …); equal to `manifest.version`.
    pub version: u64,
    /// The version's directory, relative to the store prefix.
    pub dir: String,
    /// The version's manifest (also at `dir/manifest.json`, for readers that list files).
    pub manifest: Manifest,
}

/// How long the S3 client waits and how often it tries again, from the environment:
///
/// | variable | default | what |
/// |---|---|---|
/// | `PTPDATA_S3_TIMEOUT` | 30 | seconds one request may take, sending and answer included |
/// | `PTPDATA_S3_CONNECT_TIMEOUT` | 5 | seconds to open a connection |
/// | `PTPDATA_S3_RETRIES` | 3 | tries after the first, with exponential backoff (0.2 s doubling to 5 s, jittered) |
/// | `PTPDATA_S3_RETRY_TIMEOUT` | 60 | seconds after the first try past which no retry starts |
///
/// object_store's own defaults (10 retries within 3 minutes) kept a client blocked for the whole
/// of a paused server's pause; with these, a server that stops answering fails a command within
/// about two minutes, naming the request and the object.
#[derive(Clone, Debug, PartialEq)]
pub struct NetConfig {
    /// Per request.
    pub timeout: Duration,
    /// Per connection.
    pub connect_timeout: Duration,
    /// Retries after the first try.
    pub retries: usize,
    /// No retry starts later than this after the first try.
    pub retry_timeout: Duration,
}

impl NetConfig {
    /// The settings in the environment (see the table above); a value that is not a number is
    /// an error naming the variable.
    pub fn from_env() -> std::result::Result<NetConfig, String> {
        fn secs(var: &str, default: f64) -> std::result::Result<Duration, String> {
            match std::env::var(var) {
                Err(_) => Ok(Duration::from_secs_f64(default)),
                Ok(v) => match v.trim().parse::<f64>() {
                    Ok(x) if x > 0.0 && x.is_finite() && x < 1e7 => Ok(Duration::from_secs_f64(x)),
                    _ => Err(format!(
                        "{var}={v:?}: expected a positive number of seconds"
                    )),
                },
            }
        }
        let retries = match std::env::var("PTPDATA_S3_RETRIES") {
            Err(_) => 3,
            Ok(v) => v.trim().parse::<usize>().map_err(|_| {
                format!("PTPDATA_S3_RETRIES={v:?}: expected a whole number of retries")
            })?,
        };
        Ok(NetConfig {
            timeout: secs("PTPDATA_S3_TIMEOUT", 30.0)?,
            connect_timeout: secs("PTPDATA_S3_CONNECT_TIMEOUT", 5.0)?,
            retries,
            retry_timeout: secs("PTPDATA_S3_RETRY_TIMEOUT", 60.0)?,
        })
    }
}

/// A connection to `s3://bucket/prefix`.
pub struct Remote {
    url: String,
    store: Arc<dyn ObjectStore>,
    /// The same client, typed: its credentials and its multipart calls (for `gc`).
    s3: object_store::aws::AmazonS3,
    /// Where requests go (`http(s)://host[:port]`, path-style) and the client options, for the
    /// one request built here (ListMultipartUploads).
    endpoint: String,
    bucket: String,
    region: String,
    allow_http: bool,
    prefix: ObjPath,
    rt: tokio::runtime::Runtime,
    /// Bytes fetched by the Parquet readers of this connection (ranged reads).
    pub fetched: Arc<std::sync::atomic::AtomicU64>,
    /// Column chunks fetched whole for the episode reads of this connection.
    pub chunks: Arc<ChunkCache>,
}

impl std::fmt::Debug for Remote {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Remote").field("url", &self.url).finish()
    }
}

/// One version's directory of a remote store, as a [`crate::Store`] reads it.
#[derive(Clone, Debug)]
pub struct RemoteDir {
    /// The connection.
    pub remote: Arc<Remote>,
    /// The version record.
    pub record: VersionRecord,
}

/// What [`Remote::gc`] found and removed.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GcReport {
    /// Directories named by a version record (kept).
    pub live_dirs: Vec<String>,
    /// Unreferenced directories older than the grace period (removed unless a dry run).
    pub removed_dirs: Vec<String>,
    /// Unreferenced directories younger than the grace period (kept: a write may be uploading).
    pub young_dirs: Vec<String>,
    /// Objects removed (by a dry run: that the real run would remove).
    pub removed_objects: usize,
    /// Bytes removed.
    pub removed_bytes: u64,
    /// Staging of sharded writes (`_ptpdata/shards/PLAN`) and sharded cache builds
    /// (`_ptpdata/cache-shards/KEY`) whose newest object is older than the grace period: an
    /// abandoned set, or a committed plan's marker. Removed only when asked (`gc --staging`): a
    /// shard set may be waiting for its last shards, and removing it loses their work.
    pub stale_staging: Vec<String>,
    /// Whether `stale_staging` was removed.
    pub staging_removed: bool,
    /// Multipart uploads under the prefix that were never completed and are older than the
    /// grace period (a client that died mid-upload): their keys. Aborted unless a dry run.
    pub incomplete_uploads: Vec<String>,
    /// How many of them were aborted (by a dry run: would be).
    pub aborted_uploads: usize,
}

impl Remote {
    /// Connects to `url` (`s3://bucket[/prefix]`) with credentials and endpoint from the
    /// environment.
    pub fn connect(url: &str) -> Result<Arc<Remote>> {
        Self::connect_with(url, &[])
    }

    /// [`Remote::connect`] with object_store configuration keys on top of the environment
    /// (`("aws_endpoint", "http://127.0.0.1:9000")`, `("aws_allow_http", "true")`, …).
    pub fn connect_with(url: &str, config: &[(&str, &str)]) -> Result<Arc<Remote>> {
        let bad = |what: String| Error::Remote {
            url: url.to_string(),
            what,
        };
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| bad("not an s3:// address".into()))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(bad("no bucket in the address (s3://BUCKET/PREFIX)".into()));
        }
        let prefix = prefix.trim_matches('/');
        let mut b = AmazonS3Builder::from_env()
            .with_bucket_name(bucket)
            .with_conditional_put(S3ConditionalPut::ETagMatch);
        // object_store reads AWS_ENDPOINT; the AWS CLI and SDKs use AWS_ENDPOINT_URL.
        if std::env::var_os("AWS_ENDPOINT").is_none() {
            if let Ok(e) = std::env::var("AWS_ENDPOINT_URL") {
                b = b.with_endpoint(e);
            }
        }
        if std::env::var_os("AWS_REGION").is_none() {
            if let Ok(r) = std::env::var("AWS_DEFAULT_REGION") {
                b = b.with_region(r);
            }
        }
        let net = NetConfig::from_env().map_err(bad)?;
        // As configuration keys, not a new `ClientOptions`: that would drop what `from_env` set
        // in the client options (AWS_ALLOW_HTTP, proxies).
        use object_store::aws::AmazonS3ConfigKey as Key;
        use object_store::ClientConfigKey as Client;
        let ms = |d: Duration| format!("{}ms", d.as_millis().max(1));
        b = b
            .with_config(Key::Client(Client::Timeout), ms(net.timeout))
            .with_config(Key::Client(Client::ConnectTimeout), ms(net.connect_timeout))
            .with_retry(object_store::RetryConfig {
                backoff: object_store::BackoffConfig {
                    init_backoff: Duration::from_millis(200),
                    max_backoff: Duration::from_secs(5),
                    base: 2.0,
                },
                max_retries: net.retries,
                retry_timeout: net.retry_timeout,
            });
        for (k, v) in config {
            let key: object_store::aws::AmazonS3ConfigKey = k
                .parse()
                .map_err(|e: object_store::Error| bad(e.to_string()))?;
            b = b.with_config(key, *v);
        }
        let cfg = |k: Key| b.get_config_value(&k);
        let region = cfg(Key::Region).unwrap_or_else(|| "us-east-1".into());
        let endpoint = cfg(Key::Endpoint)
            .unwrap_or_else(|| format!("https://s3.{region}.amazonaws.com"))
            .trim_end_matches('/')
            .to_string();
        let allow_http = cfg(Key::Client(Client::AllowHttp)).is_some_and(|v| v == "true");
        let store = b.build().map_err(|e| bad(e.to_string()))?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("ptpdata-s3")
            .enable_all()
            .build()
            .map_err(|e| bad(format!("cannot start the I/O runtime: {e}")))?;
        Ok(Arc::new(Remote {
            url: format!("s3://{bucket}/{prefix}")
                .trim_end_matches('/')
                .to_string(),
            s3: store.clone(),
            endpoint,
            bucket: bucket.to_string(),
            region,
            allow_http,
            store: Arc::new(store),
            prefix: ObjPath::from(prefix),
            rt,
            fetched: Default::default(),
            chunks: Default::default(),
        }))
    }

    /// The store's address, `s3://bucket/prefix`.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The object store client.
    pub fn object_store(&self) -> Arc<dyn ObjectStore> {
        self.store.clone()
    }

    /// Runs `f` on this connection's runtime, from blocking code.
    pub fn block_on<F: std::future::Future>(&self, f: F) -> F::Output {
        self.rt.block_on(f)
    }

    /// The object key of `rel` (a `/`-separated path relative to the prefix).
    pub fn key(&self, rel: &str) -> ObjPath {
        let mut p = self.prefix.clone();
        for part in rel.split('/').filter(|s| !s.is_empty()) {
            p = p.clone().join(part);
        }
        p
    }

    fn err(&self, rel: &str, e: object_store::Error) -> Error {
        Error::Remote {
            url: format!("{}/{rel}", self.url),
            what: e.to_string(),
        }
    }

    /// The whole object `rel`.
    pub fn get(&self, rel: &str) -> Result<Bytes> {
        let key = self.key(rel);
        self.block_on(async {
            self.store
                .get(&key)
                .await
                .map_err(|e| self.err(rel, e))?
                .bytes()
                .await
                .map_err(|e| self.err(rel, e))
        })
    }

    /// The whole object `rel`, or `None` if there is none.
    pub fn get_opt(&self, rel: &str) -> Result<Option<Bytes>> {
        let key = self.key(rel);
        self.block_on(async {
            match self.store.get(&key).await {
                Ok(r) => r.bytes().await.map(Some).map_err(|e| self.err(rel, e)),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(self.err(rel, e)),
            }
        })
    }

    /// blake3 (hex) and size of object `rel`, streamed.
    pub fn hash(&self, rel: &str) -> Result<(String, u64)> {
        let key = self.key(rel);
        self.block_on(async {
            let mut s = self
                .store
                .get(&key)
                .await
                .map_err(|e| self.err(rel, e))?
                .into_stream();
            let mut h = blake3::Hasher::new();
            let mut n = 0u64;
            while let Some(chunk) = s.next().await {
                let chunk = chunk.map_err(|e| self.err(rel, e))?;
                h.update(&chunk);
                n += chunk.len() as u64;
            }
            Ok((h.finalize().to_hex().to_string(), n))
        })
    }

    /// Paths (relative to the prefix) of the objects under `rel`.
    pub fn list(&self, rel: &str) -> Result<Vec<(String, object_store::ObjectMeta)>> {
        let key = self.key(rel);
        let strip = self.prefix.as_ref().len();
        self.block_on(async {
            let v: Vec<object_store::ObjectMeta> = self
                .store
                .list(Some(&key))
                .try_collect()
                .await
                .map_err(|e| self.err(rel, e))?;
            Ok(v.into_iter()
                .map(|m| {
                    let full = m.location.as_ref();
                    let r = full[strip.min(full.len())..].trim_start_matches('/');
                    (r.to_string(), m)
                })
                .collect())
        })
    }

    /// The version numbers that have a record, ascending.
    pub fn versions(&self) -> Result<Vec<u64>> {
        let mut v: Vec<u64> = self
            .list(VERSIONS_DIR)?
            .into_iter()
            .filter_map(|(rel, _)| {
                rel.rsplit('/')
                    .next()
                    .and_then(|n| n.strip_suffix(".json"))
                    .and_then(|n| n.parse().ok())
            })
            .collect();
        v.sort_unstable();
        Ok(v)
    }

    /// The record of version `v`.
    pub fn record(&self, v: u64) -> Result<VersionRecord> {
        let rel = record_path(v);
        let b = self.get(&rel)?;
        let r: VersionRecord = serde_json::from_slice(&b).map_err(|e| Error::Corrupt {
            file: format!("{}/{rel}", self.url),
            what: e.to_string(),
        })?;
        if r.format != VERSION_FORMAT || r.version != v || r.manifest.version != v {
            return Err(Error::Corrupt {
                file: format!("{}/{rel}", self.url),
                what: format!(
                    "not a ptpdata version record for version {v} (format {:?}, version {}, manifest version {})",
                    r.format, r.version, r.manifest.version
                ),
            });
        }
        Ok(r)
    }

    /// The highest committed version, or `None` for an empty prefix.
    pub fn latest(&self) -> Result<Option<VersionRecord>> {
        match self.versions()?.last() {
            Some(&v) => self.record(v).map(Some),
            None => Ok(None),
        }
    }

    /// Uploads the committed local store at `local` as version `version` (the next one: the
    /// caller read `version - 1` as the latest, or nothing for 1), then creates its record with
    /// put-if-absent. On a lost race the uploaded directory is removed and the error is
    /// [`Error::Conflict`]; nothing of this write is visible. `progress(bytes)` is called as
    /// bytes go out.
    pub fn publish(
        &self,
        local: &Path,
        version: u64,
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<VersionRecord> {
        self.publish_with(local, version, &[], progress)
    }

    /// [`Remote::publish`], where the files named in `copies` (`(path in the version, object
    /// relative to the prefix)`) are not local but copied on the server from objects already
    /// uploaded (a sharded commit's staged parts), so their bytes never pass through this
    /// machine.
    pub fn publish_with(
        &self,
        local: &Path,
        version: u64,
        copies: &[(String, String)],
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<VersionRecord> {
        let mbytes = std::fs::read(local.join(MANIFEST_FILE))
            .map_err(|e| Error::io(&local.join(MANIFEST_FILE), e))?;
        let mut manifest: Manifest =
            serde_json::from_slice(&mbytes).map_err(|e| Error::Corrupt {
                file: MANIFEST_FILE.into(),
                what: e.to_string(),
            })?;
        manifest.version = version;
        let dir = format!("v-{version:020}-{}", writer_id());
        let mut files: Vec<String> = manifest.files.iter().map(|f| f.path.clone()).collect();
        files.push(crate::manifest::STATS_FILE.to_string());
        files.sort();
        files.dedup();
        let upload = || -> Result<()> {
            for rel in &files {
                if let Some((_, from)) = copies.iter().find(|(r, _)| r == rel) {
                    self.copy(from, &format!("{dir}/{rel}"))?;
                    continue;
                }
                let src = local.join(rel);
                if !src.exists() {
                    continue;
                }
                self.upload_file(&src, &format!("{dir}/{rel}"), progress)?;
            }
            let mjson = serde_json::to_vec_pretty(&manifest)?;
            self.put(&format!("{dir}/{MANIFEST_FILE}"), mjson.into(), false)?;
            Ok(())
        };
        if let Err(e) = upload() {
            let _ = self.remove_dir(&dir);
            return Err(e);
        }
        let record = VersionRecord {
            format: VERSION_FORMAT.into(),
            version,
            dir: dir.clone(),
            manifest,
        };
        let body = serde_json::to_vec_pretty(&record)?;
        match self.put(&record_path(version), body.into(), true) {
            Ok(()) => Ok(record),
            Err(e) => {
                let _ = self.remove_dir(&dir);
                Err(e)
            }
        }
    }

    /// Writes `body` to `rel`; with `create_only`, fails with [`Error::Conflict`] if it exists.
    pub fn put(&self, rel: &str, body: Bytes, create_only: bool) -> Result<()> {
        let key = self.key(rel);
        let opts = PutOptions {
            mode: if create_only {
                PutMode::Create
            } else {
                PutMode::Overwrite
            },
            ..Default::default()
        };
        self.block_on(async {
            match self
                .store
                .put_opts(&key, PutPayload::from_bytes(body), opts)
                .await
            {
                Ok(_) => Ok(()),
                Err(object_store::Error::AlreadyExists { .. })
                | Err(object_store::Error::Precondition { .. }) => Err(Error::Conflict {
                    url: format!("{}/{rel}", self.url),
                }),
                Err(e) => Err(self.err(rel, e)),
            }
        })
    }

    /// Copies object `from` to `to` on the server (both relative to the prefix).
    pub fn copy(&self, from: &str, to: &str) -> Result<()> {
        let (a, b) = (self.key(from), self.key(to));
        self.block_on(async { self.store.copy(&a, &b).await })
            .map_err(|e| self.err(from, e))
    }

    /// Uploads a local file to `rel` (multipart in 16 MiB pieces when larger).
    pub fn upload_file(
        &self,
        src: &Path,
        rel: &str,
        progress: &(dyn Fn(u64) + Sync),
    ) -> Result<()> {
        use std::io::Read;
        const PIECE: usize = 16 << 20;
        let mut f = std::fs::File::open(src).map_err(|e| Error::io(src, e))?;
        let len = f.metadata().map_err(|e| Error::io(src, e))?.len();
        let key = self.key(rel);
        if len as usize <= PIECE {
            let mut buf = Vec::with_capacity(len as usize);
            f.read_to_end(&mut buf).map_err(|e| Error::io(src, e))?;
            self.put(rel, buf.into(), false)?;
            progress(len);
            return Ok(());
        }
        self.block_on(async {
            let up = self
                .store
                .put_multipart(&key)
                .await
                .map_err(|e| self.err(rel, e))?;
            let mut w = object_store::WriteMultipart::new_with_chunk_size(up, PIECE);
            let mut buf = vec![0u8; PIECE];
            let failed = |e: object_store::Error| Error::Remote {
                url: format!("{}/{rel}", self.url),
                what: format!("multipart upload of {} failed: {e}", src.display()),
            };
            let sent: Result<()> = async {
                loop {
                    let n = f.read(&mut buf).map_err(|e| Error::io(src, e))?;
                    if n == 0 {
                        break;
                    }
                    w.wait_for_capacity(4).await.map_err(failed)?;
                    w.write(&buf[..n]);
                    progress(n as u64);
                }
                Ok(())
            }
            .await;
            if let Err(e) = sent {
                // The parts already sent are dropped on the server, best effort (a server that
                // is gone cannot be told; `gc` reports what is left).
                let _ = w.abort().await;
                return Err(e);
            }
            w.finish().await.map_err(failed)?;
            Ok(())
        })
    }

    /// The multipart uploads under the store's prefix that were started and never completed
    /// or aborted (a client that died mid-upload): `(key relative to the prefix, upload id,
    /// started)`. S3's ListMultipartUploads, which object_store has no call for: built here,
    /// signed with object_store's SigV4 signer and the connection's credentials, paged.
    pub fn incomplete_uploads(
        &self,
    ) -> Result<Vec<(String, String, chrono::DateTime<chrono::Utc>)>> {
        use object_store::client::{HttpConnector, HttpRequestBody, ReqwestConnector};
        let what = |e: String| Error::Remote {
            url: format!("{}/ (ListMultipartUploads)", self.url),
            what: e,
        };
        let client = ReqwestConnector::default()
            .connect(
                &object_store::ClientOptions::new()
                    .with_allow_http(self.allow_http)
                    .with_timeout(NetConfig::from_env().map_err(what)?.timeout),
            )
            .map_err(|e| what(e.to_string()))?;
        let prefix = if self.prefix.as_ref().is_empty() {
            String::new()
        } else {
            format!("{}/", self.prefix.as_ref())
        };
        let strip = prefix.len();
        let mut out = Vec::new();
        let (mut key_marker, mut id_marker) = (String::new(), String::new());
        self.block_on(async {
            loop {
                let mut q = vec![("prefix", prefix.as_str()), ("uploads", "")];
                if !key_marker.is_empty() {
                    q.push(("key-marker", key_marker.as_str()));
                    q.push(("upload-id-marker", id_marker.as_str()));
                }
                q.sort();
                let query: Vec<String> = q
                    .iter()
                    .map(|(k, v)| format!("{k}={}", uri_encode(v)))
                    .collect();
                let uri = format!("{}/{}?{}", self.endpoint, self.bucket, query.join("&"));
                let mut req = http::Request::builder()
                    .method("GET")
                    .uri(&uri)
                    .body(HttpRequestBody::empty())
                    .map_err(|e| what(e.to_string()))?;
                let cred = self
                    .s3
                    .credentials()
                    .get_credential()
                    .await
                    .map_err(|e| what(e.to_string()))?;
                object_store::aws::AwsAuthorizer::new(&cred, "s3", &self.region)
                    .try_authorize(&mut req, None)
                    .map_err(|e| what(e.to_string()))?;
                let resp = client.execute(req).await.map_err(|e| what(e.to_string()))?;
                let status = resp.status();
                let body = resp
                    .into_body()
                    .bytes()
                    .await
                    .map_err(|e| what(e.to_string()))?;
                let text = String::from_utf8_lossy(&body);
                if !status.is_success() {
                    return Err(what(format!("HTTP {status}: {}", text.trim())));
                }
                for up in text.split("<Upload>").skip(1) {
                    let (Some(key), Some(id)) = (xml_field(up, "Key"), xml_field(up, "UploadId"))
                    else {
                        continue;
                    };
                    let started = xml_field(up, "Initiated")
                        .and_then(|t| chrono::DateTime::parse_from_rfc3339(&t).ok())
                        .map(|t| t.with_timezone(&chrono::Utc))
                        .unwrap_or_else(chrono::Utc::now);
                    if let Some(rel) = key.get(strip..) {
                        out.push((rel.to_string(), id, started));
                    }
                }
                if xml_field(&text, "IsTruncated").as_deref() != Some("true") {
                    break;
                }
                match (
                    xml_field(&text, "NextKeyMarker"),
                    xml_field(&text, "NextUploadIdMarker"),
                ) {
                    (Some(k), Some(i)) if !(k == key_marker && i == id_marker) => {
                        key_marker = k;
                        id_marker = i;
                    }
                    _ => break,
                }
            }
            Ok(())
        })?;
        Ok(out)
    }

    /// Aborts the multipart upload `id` of `rel` (its parts are dropped on the server).
    pub fn abort_upload(&self, rel: &str, id: &str) -> Result<()> {
        use object_store::multipart::MultipartStore;
        let key = self.key(rel);
        self.block_on(async {
            self.s3
                .abort_multipart(&key, &id.to_string())
                .await
                .map_err(|e| self.err(rel, e))
        })
    }

    /// Removes every object under `rel`; returns (objects, bytes).
    pub fn remove_dir(&self, rel: &str) -> Result<(usize, u64)> {
        let objs = self.list(rel)?;
        let (n, bytes) = (objs.len(), objs.iter().map(|(_, m)| m.size).sum());
        self.block_on(async {
            for (r, m) in &objs {
                self.store
                    .delete(&m.location)
                    .await
                    .map_err(|e| self.err(r, e))?;
            }
            Ok::<_, Error>(())
        })?;
        Ok((n, bytes))
    }

    /// Removes version directories that no version record names and that are older than
    /// `grace` (by their newest object), so that a write still uploading is never touched.
    /// With `dry_run`, only reports.
    pub fn gc(&self, grace: Duration, dry_run: bool) -> Result<GcReport> {
        self.gc_with(grace, dry_run, false)
    }

    /// [`Remote::gc`], also removing stale staging when `staging` (see
    /// [`GcReport::stale_staging`]).
    pub fn gc_with(&self, grace: Duration, dry_run: bool, staging: bool) -> Result<GcReport> {
        let mut live = std::collections::BTreeSet::new();
        for v in self.versions()? {
            live.insert(self.record(v)?.dir);
        }
        // Newest modification time per top-level directory.
        let mut dirs: std::collections::BTreeMap<String, chrono::DateTime<chrono::Utc>> =
            Default::default();
        let mut stage: std::collections::BTreeMap<String, chrono::DateTime<chrono::Utc>> =
            Default::default();
        // Objects and bytes under each directory, so that a dry run reports what the real run
        // removes.
        let mut held: std::collections::BTreeMap<String, (usize, u64)> = Default::default();
        let mut count = |dir: String, size: u64| {
            let c = held.entry(dir).or_default();
            c.0 += 1;
            c.1 += size;
        };
        for (rel, m) in self.list("")? {
            for root in ["_ptpdata/shards/", "_ptpdata/cache-shards/"] {
                if let Some((unit, _)) = rel.strip_prefix(root).and_then(|r| r.split_once('/')) {
                    let t = stage
                        .entry(format!("{root}{unit}"))
                        .or_insert(m.last_modified);
                    *t = (*t).max(m.last_modified);
                    count(format!("{root}{unit}"), m.size);
                }
            }
            if let Some((top, _)) = rel.split_once('/') {
                if top.starts_with("v-") {
                    count(top.to_string(), m.size);
                }
            }
            let Some((top, _)) = rel.split_once('/') else {
                continue;
            };
            if !top.starts_with("v-") {
                continue;
            }
            let t = dirs.entry(top.to_string()).or_insert(m.last_modified);
            *t = (*t).max(m.last_modified);
        }
        let now = chrono::Utc::now();
        let mut r = GcReport::default();
        // Removes `d` (a dry run: counts what it holds) into the report's totals.
        let remove = |d: &str, r: &mut GcReport| -> Result<()> {
            let (n, b) = if dry_run {
                held.get(d).copied().unwrap_or_default()
            } else {
                self.remove_dir(d)?
            };
            r.removed_objects += n;
            r.removed_bytes += b;
            Ok(())
        };
        for (d, t) in dirs {
            if live.contains(&d) {
                r.live_dirs.push(d);
            } else if now.signed_duration_since(t).to_std().unwrap_or_default() >= grace {
                remove(&d, &mut r)?;
                r.removed_dirs.push(d);
            } else {
                r.young_dirs.push(d);
            }
        }
        for (d, t) in stage {
            if now.signed_duration_since(t).to_std().unwrap_or_default() >= grace {
                if staging {
                    remove(&d, &mut r)?;
                }
                r.stale_staging.push(d);
            }
        }
        r.staging_removed = staging && !dry_run && !r.stale_staging.is_empty();
        // Parts of uploads that never completed are invisible to listings but kept (and billed)
        // until aborted; one still running is younger than the grace period.
        for (rel, id, started) in self.incomplete_uploads()? {
            if now
                .signed_duration_since(started)
                .to_std()
                .unwrap_or_default()
                >= grace
            {
                if !dry_run {
                    self.abort_upload(&rel, &id)?;
                }
                r.aborted_uploads += 1;
                r.incomplete_uploads.push(rel);
            }
        }
        Ok(r)
    }
}

/// RFC 3986 unreserved characters kept, everything else percent-encoded (SigV4's canonical
/// query encoding).
fn uri_encode(s: &str) -> String {
    let mut out = String::new();
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// The text of the first `<name>…</name>` in `xml`, entities decoded.
fn xml_field(xml: &str, name: &str) -> Option<String> {
    let open = format!("<{name}>");
    let close = format!("</{name}>");
    let start = xml.find(&open)? + open.len();
    let end = start + xml[start..].find(&close)?;
    Some(
        xml[start..end]
            .replace("&lt;", "<")
            .replace("&gt;", ">")
            .replace("&quot;", "\"")
            .replace("&apos;", "'")
            .replace("&amp;", "&"),
    )
}

/// The record file of version `v`, relative to the prefix.
pub fn record_path(v: u64) -> String {
    format!("{VERSIONS_DIR}/{v:020}.json")
}

/// A writer id unique across processes and hosts with overwhelming probability: the host name,
/// PID and time hashed.
fn writer_id() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let mut h = blake3::Hasher::new();
    h.update(host.as_bytes());
    h.update(&std::process::id().to_le_bytes());
    h.update(&nanos.to_le_bytes());
    h.finalize().to_hex()[..16].to_string()
}

impl RemoteDir {
    /// The latest version of the store at `url`.
    pub fn open_latest(url: &str) -> Result<RemoteDir> {
        let remote = Remote::connect(url)?;
        let record = remote.latest()?.ok_or_else(|| Error::NotAStore {
            path: url.into(),
            why: format!(
                "no version record under {}/{VERSIONS_DIR}/ (not a store, or a write that never committed)",
                remote.url()
            ),
        })?;
        Ok(RemoteDir { remote, record })
    }

    /// `rel` inside this version's directory, relative to the store prefix.
    pub fn rel(&self, rel: &str) -> String {
        format!("{}/{rel}", self.record.dir)
    }

    /// The object key of `rel` inside this version's directory.
    pub fn key(&self, rel: &str) -> ObjPath {
        self.remote.key(&self.rel(rel))
    }
}

/// A remote Parquet file for parquet's async reader: every read is a ranged GET (the footer
/// with the file size known from the manifest, then the column chunks or pages the reader
/// asks for). Counts the bytes it fetched, so that tests and benchmarks can see that a read
/// took only what it needed.
#[derive(Clone, Debug)]
pub struct RangeReader {
    store: Arc<dyn ObjectStore>,
    path: ObjPath,
    size: u64,
    fetched: Arc<std::sync::atomic::AtomicU64>,
    /// Column chunks (byte ranges, sorted) whose reads go through `cache` whole.
    chunks: Arc<Vec<std::ops::Range<u64>>>,
    cache: Option<Arc<ChunkCache>>,
}

/// Column chunks fetched whole and kept, shared by the readers of one connection, so that the
/// episodes of one row group (a few pages each of the same column chunks) cost one request per
/// column chunk instead of one per episode. Bounded: at most [`ChunkCache::BOUND`] bytes are
/// kept (first in, first out); chunks larger than [`ChunkCache::MAX_CHUNK`] (image columns of
/// big row groups) are never cached, their pages are read by range as before.
#[derive(Debug, Default)]
pub struct ChunkCache {
    inner: std::sync::Mutex<CacheInner>,
}

#[derive(Debug, Default)]
struct CacheInner {
    cells: std::collections::HashMap<(String, u64), Arc<tokio::sync::OnceCell<Bytes>>>,
    order: std::collections::VecDeque<((String, u64), u64)>,
    bytes: u64,
}

impl ChunkCache {
    /// Bytes of column chunks kept at most.
    pub const BOUND: u64 = 256 << 20;
    /// Largest column chunk that is fetched whole.
    pub const MAX_CHUNK: u64 = 32 << 20;

    fn cell(&self, key: &(String, u64), len: u64) -> Arc<tokio::sync::OnceCell<Bytes>> {
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = g.cells.get(key) {
            return c.clone();
        }
        let c = Arc::new(tokio::sync::OnceCell::new());
        g.cells.insert(key.clone(), c.clone());
        g.order.push_back((key.clone(), len));
        g.bytes += len;
        while g.bytes > Self::BOUND && g.order.len() > 1 {
            let (k, n) = g.order.pop_front().expect("not empty");
            g.cells.remove(&k);
            g.bytes -= n;
        }
        c
    }
}

impl RangeReader {
    /// The object `path` of `size` bytes; fetched bytes are added to `fetched`.
    pub fn new(
        store: Arc<dyn ObjectStore>,
        path: ObjPath,
        size: u64,
        fetched: Arc<std::sync::atomic::AtomicU64>,
    ) -> RangeReader {
        RangeReader {
            store,
            path,
            size,
            fetched,
            chunks: Default::default(),
            cache: None,
        }
    }

    /// Reads inside these column chunks (of at most [`ChunkCache::MAX_CHUNK`] bytes) fetch the
    /// whole chunk once into `cache` and are served from it.
    pub fn with_chunks(
        mut self,
        chunks: Vec<std::ops::Range<u64>>,
        cache: Arc<ChunkCache>,
    ) -> Self {
        let mut c: Vec<_> = chunks
            .into_iter()
            .filter(|r| r.end > r.start && r.end - r.start <= ChunkCache::MAX_CHUNK)
            .collect();
        c.sort_by_key(|r| r.start);
        self.chunks = Arc::new(c);
        self.cache = Some(cache);
        self
    }

    /// The bytes `range`, through the chunk cache when a cached chunk holds them.
    async fn read(&self, range: std::ops::Range<u64>) -> parquet::errors::Result<Bytes> {
        let i = self.chunks.partition_point(|c| c.start <= range.start);
        let chunk = i
            .checked_sub(1)
            .map(|k| self.chunks[k].clone())
            .filter(|c| range.end <= c.end);
        match (chunk, &self.cache) {
            (Some(c), Some(cache)) => {
                let key = (self.path.to_string(), c.start);
                let cell = cache.cell(&key, c.end - c.start);
                let b = cell
                    .get_or_try_init(|| async {
                        let b = self
                            .store
                            .get_range(&self.path, c.clone())
                            .await
                            .map_err(parquet_err)?;
                        self.count(b.len() as u64);
                        Ok::<_, parquet::errors::ParquetError>(b)
                    })
                    .await?;
                let (a, z) = (
                    (range.start - c.start) as usize,
                    (range.end - c.start) as usize,
                );
                Ok(b.slice(a..z))
            }
            _ => {
                let b = self
                    .store
                    .get_range(&self.path, range)
                    .await
                    .map_err(parquet_err)?;
                self.count(b.len() as u64);
                Ok(b)
            }
        }
    }

    fn count(&self, n: u64) {
        self.fetched
            .fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    }
}

fn parquet_err(e: object_store::Error) -> parquet::errors::ParquetError {
    parquet::errors::ParquetError::External(Box::new(e))
}

impl parquet::arrow::async_reader::AsyncFileReader for RangeReader {
    fn get_bytes(
        &mut self,
        range: std::ops::Range<u64>,
    ) -> futures::future::BoxFuture<'_, parquet::errors::Result<Bytes>> {
        use futures::FutureExt;
        async move { self.read(range).await }.boxed()
    }

    fn get_byte_ranges(
        &mut self,
        ranges: Vec<std::ops::Range<u64>>,
    ) -> futures::future::BoxFuture<'_, parquet::errors::Result<Vec<Bytes>>> {
        use futures::FutureExt;
        async move {
            if self.cache.is_none() {
                let v = self
                    .store
                    .get_ranges(&self.path, &ranges)
                    .await
                    .map_err(parquet_err)?;
                self.count(v.iter().map(|b| b.len() as u64).sum());
                return Ok(v);
            }
            let mut out = Vec::with_capacity(ranges.len());
            for r in ranges {
                out.push(self.read(r).await?);
            }
            Ok(out)
        }
        .boxed()
    }

    fn get_metadata<'a>(
        &'a mut self,
        options: Option<&'a parquet::arrow::arrow_reader::ArrowReaderOptions>,
    ) -> futures::future::BoxFuture<
        'a,
        parquet::errors::Result<Arc<parquet::file::metadata::ParquetMetaData>>,
    > {
        use futures::FutureExt;
        async move {
            let size = self.size;
            let m = parquet::file::metadata::ParquetMetaDataReader::new()
                .with_arrow_reader_options(options)
                .load_and_finish(self, size)
                .await?;
            Ok(Arc::new(m))
        }
        .boxed()
    }
}

/// What [`write_via_local`] did.
#[derive(Clone, Debug)]
pub struct RemoteWrite<T> {
    /// What the local write returned.
    pub local: T,
    /// The record of the new version.
    pub record: VersionRecord,
}

/// Writes a new version of the remote store at `url` by writing it locally first: `write` gets a
/// local store path under `staging` (a fresh directory, or for `Append` the latest version
/// downloaded) and the mode to write it with; the result is uploaded into a new version
/// directory and committed with put-if-absent as the version after the one read at the start,
/// so a concurrent writer that commits in between makes this one fail with [`Error::Conflict`]
/// instead of being lost or mixed. The staging directory is removed in every case.
pub fn write_via_local<T, E: From<Error>>(
    url: &str,
    mode: crate::WriteMode,
    staging: &Path,
    progress: &(dyn Fn(u64) + Sync),
    write: impl FnOnce(&Path, crate::WriteMode) -> std::result::Result<T, E>,
) -> std::result::Result<RemoteWrite<T>, E> {
    use crate::WriteMode;
    let remote = Remote::connect(url)?;
    let latest = remote.latest()?;
    let next = latest.as_ref().map_or(1, |r| r.version + 1);
    if mode == WriteMode::CreateNew {
        if let Some(r) = &latest {
            return Err(
                Error::Exists(format!("{} (version {})", remote.url(), r.version).into()).into(),
            );
        }
    }
    let tmp = Staging::new(staging)?;
    let local = tmp.0.join("store");
    let local_mode = match (&latest, mode) {
        (Some(r), WriteMode::Append) => {
            remote.download(r, &local)?;
            WriteMode::Append
        }
        _ => WriteMode::CreateNew,
    };
    let out = write(&local, local_mode)?;
    let record = remote.publish(&local, next, progress)?;
    Ok(RemoteWrite { local: out, record })
}

/// Removes the staging directories that writers killed before their clean-up left in `staging`
/// (`.ptpdata-s3-PID-ID` whose PID is gone).
fn remove_dead_staging(staging: &Path) {
    let Ok(rd) = std::fs::read_dir(staging) else {
        return;
    };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let pid = name
            .strip_prefix(".ptpdata-s3-")
            .and_then(|r| r.split('-').next())
            .and_then(|p| p.parse::<i32>().ok());
        if let Some(pid) = pid {
            if !crate::fsutil::process_alive(pid) {
                let _ = std::fs::remove_dir_all(e.path());
            }
        }
    }
}

/// Where writes to object storage stage their local files: `$PTPDATA_STAGING`, else the
/// system's temporary directory.
pub fn staging_root() -> std::path::PathBuf {
    std::env::var_os("PTPDATA_STAGING")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(std::env::temp_dir)
}

/// A local staging directory, removed on drop.
pub(crate) struct Staging(std::path::PathBuf);

impl Staging {
    /// A fresh `.ptpdata-s3-PID-ID` directory in `staging`, after removing those of dead
    /// writers.
    pub(crate) fn new(staging: &Path) -> Result<Staging> {
        remove_dead_staging(staging);
        let tmp = Staging(staging.join(format!(
            ".ptpdata-s3-{}-{}",
            std::process::id(),
            writer_id()
        )));
        std::fs::create_dir_all(&tmp.0).map_err(|e| Error::io(&tmp.0, e))?;
        Ok(tmp)
    }

    /// The directory.
    pub(crate) fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl Remote {
    /// Downloads version `r` into the local directory `dst` as a committed local store (data
    /// files, `stats.json`, then `manifest.json` last).
    pub fn download(&self, r: &VersionRecord, dst: &Path) -> Result<()> {
        let mut rels: Vec<String> = r.manifest.files.iter().map(|f| f.path.clone()).collect();
        rels.push(crate::manifest::STATS_FILE.into());
        rels.push(MANIFEST_FILE.into());
        for rel in rels {
            let b = self.get(&format!("{}/{rel}", r.dir))?;
            let p = dst.join(&rel);
            if let Some(parent) = p.parent() {
                std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
            }
            crate::fsutil::write_synced(&p, &b).map_err(|e| Error::io(&p, e))?;
        }
        Ok(())
    }
}
