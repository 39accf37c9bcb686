//! Stores on S3-compatible object storage, against a real S3 server on loopback (moto's
//! `moto_server`, from the project venv) that each test starts on a free port and stops: an
//! ingest to `s3://` reads back as the local store does (info, stats, validate, windows, through
//! ranged reads); version records are created with put-if-absent, so of two writers of one
//! version exactly one commits; a writer killed at any point leaves nothing visible, and `gc`
//! removes what it left once the grace period has passed; a store ingested by shards that share
//! no disk (staging on the server) is the store one process writes.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::util::*;

const BUCKET: &str = "ptpdata-test";

/// A moto S3 server on 127.0.0.1, with one bucket; killed on drop.
struct Moto {
    child: Child,
    endpoint: String,
}

impl Moto {
    fn start() -> Moto {
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let bin = python().with_file_name("moto_server");
        assert!(
            bin.exists(),
            "{} not found: run scripts/setup.sh --dev (it installs moto[server] into .venv)",
            bin.display()
        );
        let child = Command::new(&bin)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", bin.display()));
        let m = Moto {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
        };
        let t0 = Instant::now();
        loop {
            // Creating the bucket (moto does not check signatures) is also the readiness probe.
            if let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) {
                let req = format!(
                    "PUT /{BUCKET} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
                );
                let mut resp = String::new();
                if s.write_all(req.as_bytes()).is_ok() && s.read_to_string(&mut resp).is_ok() {
                    assert!(resp.starts_with("HTTP/1.1 200"), "create bucket: {resp}");
                    return m;
                }
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "moto_server did not come up on port {port}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// `ptpdata ARGS` with the S3 environment pointing at this server.
    fn cmd(&self, staging: &Path) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_ptpdata"));
        c.env("AWS_ENDPOINT_URL", &self.endpoint)
            .env_remove("AWS_ENDPOINT")
            .env("AWS_ALLOW_HTTP", "true")
            .env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test")
            .env("AWS_REGION", "us-east-1")
            .env("PTPDATA_STAGING", staging);
        c
    }

    fn run<S: AsRef<std::ffi::OsStr>>(&self, staging: &Path, args: &[S]) -> Out {
        run(self.cmd(staging).args(args))
    }

    /// A library connection to `url` on this server.
    fn remote(&self, url: &str) -> std::sync::Arc<ptpdata_schemas::remote::Remote> {
        ptpdata_schemas::remote::Remote::connect_with(
            url,
            &[
                ("aws_endpoint", self.endpoint.as_str()),
                ("aws_allow_http", "true"),
                ("aws_access_key_id", "test"),
                ("aws_secret_access_key", "test"),
                ("aws_region", "us-east-1"),
            ],
        )
        .unwrap()
    }

    /// Object keys under `prefix` (ListObjectsV2 on loopback, unsigned).
    fn keys(&self, prefix: &str) -> Vec<String> {
        let port = self.endpoint.rsplit(':').next().unwrap();
        let mut s = TcpStream::connect(("127.0.0.1", port.parse::<u16>().unwrap())).unwrap();
        let req = format!(
            "GET /{BUCKET}?list-type=2&prefix={prefix} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
        );
        s.write_all(req.as_bytes()).unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        resp.split("<Key>")
            .skip(1)
            .map(|k| k.split("</Key>").next().unwrap().to_string())
            .collect()
    }
}

impl Moto {
    /// A raw request on loopback (moto does not check signatures): (status line, body).
    fn raw(&self, method: &str, path_query: &str, body: &[u8]) -> (String, String) {
        let port: u16 = self.endpoint.rsplit(':').next().unwrap().parse().unwrap();
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        let head = format!(
            "{method} {path_query} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        );
        s.write_all(head.as_bytes()).unwrap();
        s.write_all(body).unwrap();
        let mut resp = Vec::new();
        s.read_to_end(&mut resp).unwrap();
        let resp = String::from_utf8_lossy(&resp).into_owned();
        let status = resp.lines().next().unwrap_or_default().to_string();
        let body = resp
            .split("\r\n\r\n")
            .nth(1)
            .unwrap_or_default()
            .to_string();
        (status, body)
    }

    /// Starts a multipart upload of `key` and sends one part, never completing it: what a
    /// client that dies mid-upload leaves.
    fn abandon_upload(&self, key: &str) {
        let (st, body) = self.raw("POST", &format!("/{BUCKET}/{key}?uploads"), b"");
        assert!(st.contains("200"), "{st} {body}");
        let id = body
            .split("<UploadId>")
            .nth(1)
            .and_then(|r| r.split("</UploadId>").next())
            .unwrap()
            .to_string();
        let (st, _) = self.raw(
            "PUT",
            &format!("/{BUCKET}/{key}?partNumber=1&uploadId={id}"),
            &vec![7u8; 1 << 16],
        );
        assert!(st.contains("200"), "{st}");
    }

    /// Keys of the multipart uploads in progress under `prefix`.
    fn uploads(&self, prefix: &str) -> Vec<String> {
        let (_, body) = self.raw("GET", &format!("/{BUCKET}?uploads&prefix={prefix}"), b"");
        body.split("<Key>")
            .skip(1)
            .map(|k| k.split("</Key>").next().unwrap().to_string())
            .collect()
    }
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn json(o: &Out) -> Value {
    serde_json::from_str(&o.stdout).unwrap_or_else(|e| panic!("{e}: {}\n{}", o.stdout, o.stderr))
}

fn ingest_s3(m: &Moto, staging: &Path, src: &Path, url: &str, extra: &[&str]) -> Out {
    let mut a: Vec<std::ffi::OsString> = vec![
        "ingest".into(),
        src.into(),
        "--out".into(),
        url.into(),
        "-q".into(),
        "--json".into(),
    ];
    a.extend(extra.iter().map(|s| s.into()));
    m.run(staging, &a)
}

/// `info --json` of store `s`, without what names its place or time.
fn info_here(m: &Moto, staging: &Path, s: &str) -> Value {
    let mut v = json(&m.run(staging, &["info", s, "--json"]).ok());
    for k in ["store", "size_on_disk", "created_at"] {
        v.as_object_mut().unwrap().remove(k);
    }
    v
}

/// Directories `v-*` under the store prefix.
fn version_dirs(m: &Moto, prefix: &str) -> Vec<String> {
    let mut d: Vec<String> = m
        .keys(prefix)
        .iter()
        .filter_map(|k| {
            k.strip_prefix(&format!("{prefix}/"))
                .and_then(|r| r.split('/').next())
                .filter(|t| t.starts_with("v-"))
                .map(str::to_string)
        })
        .collect();
    d.dedup();
    d
}

#[test]
fn an_s3_store_reads_back_as_the_local_one() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 24);
    let local = t.path().join("local");
    ingest(&src, &local, &["--part-mib", "1"]).ok();
    let url = format!("s3://{BUCKET}/stores/demo");
    let r = json(&ingest_s3(&m, &staging, &src, &url, &["--part-mib", "1"]).ok());
    assert_eq!(r["version"], 1);
    assert_eq!(r["content_hash"], manifest(&local)["content_hash"]);
    // nothing of the local staging is left
    assert_eq!(std::fs::read_dir(&staging).unwrap().count(), 0);

    // info and stats: the same as the local store's
    let info = |s: &str| info_here(&m, &staging, s);
    let (li, ri) = (info(local.to_str().unwrap()), info(&url));
    assert_eq!(li, ri);
    let stats = |s: &str| m.run(&staging, &["stats", s, "--json"]).ok().stdout;
    assert_eq!(stats(local.to_str().unwrap()), stats(&url));

    // validate re-reads and hashes every object
    let v = m.run(&staging, &["validate", &url, "--json"]);
    assert_eq!(v.code, 0, "{}\n{}", v.stdout, v.stderr);
    assert_eq!(json(&v)["problems"], serde_json::json!([]), "{}", v.stdout);
    assert_eq!(json(&v)["files_checked"], 26, "{}", v.stdout);

    // windows: every one equal, values included
    let sample = |s: &str, extra: &[&str]| {
        let mut a = vec!["sample", s, "--json", "--all", "--contents"];
        a.extend_from_slice(extra);
        json(&m.run(&staging, &a).ok())
    };
    let (mut lw, rw) = (sample(local.to_str().unwrap(), &[]), sample(&url, &[]));
    assert!(lw.get("bytes_fetched").is_none());
    lw["bytes_fetched"] = rw["bytes_fetched"].clone();
    assert_eq!(lw, rw);
    // ranged reads: the windows of 3 held-out episodes fetch a small part of the store (their
    // low-dim columns' pages, the footers), not its images
    let total: u64 = manifest(&local)["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["bytes"].as_u64().unwrap())
        .sum();
    let few = sample(&url, &["--val-ratio", "0.125", "--val"]);
    assert_eq!(few["episodes"], 3, "{few}");
    let fetched = few["bytes_fetched"].as_u64().unwrap();
    assert!(
        fetched > 0 && fetched * 10 < total,
        "fetched {fetched} of {total} bytes"
    );

    // the store's files are the local layout inside the version directory, readable as is
    let dirs = version_dirs(&m, "stores/demo");
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    let keys = m.keys(&format!("stores/demo/{}", dirs[0]));
    for f in ["manifest.json", "episodes.parquet", "stats.json"] {
        assert!(keys.iter().any(|k| k.ends_with(f)), "{f} in {keys:?}");
    }

    assert!(!Path::new("s3:").exists());

    // a second create is refused by name; --append makes version 2 with both sets
    let again = ingest_s3(&m, &staging, &src, &url, &[]);
    assert_ne!(again.code, 0);
    assert!(again.stderr.contains("already exists"), "{}", again.stderr);
    let a = json(&ingest_s3(&m, &staging, &src, &url, &["--append"]).ok());
    assert_eq!(a["version"], 2);
    assert_eq!(a["episodes"], 48);
    let v2 = json(&m.run(&staging, &["info", &url, "--json"]).ok());
    assert_eq!(v2["version"], 2, "{v2}");
    assert_eq!(v2["episodes"], 48);

    // an embedding cache of the remote store: built in the local mirror, published beside the
    // store (manifest last), found again from a fresh mirror on another "machine"
    let cache_home = t.path().join("cache-home");
    let cache = |home: &Path, args: &[&str]| {
        let mut c = m.cmd(&staging);
        c.env("PTPDATA_CACHE_HOME", home).args(args);
        run(&mut c)
    };
    let ident = [
        "--encoder",
        "identity",
        "--lowdim-keys",
        "obs.robot0_eef_pos,obs.robot0_gripper_qpos",
    ];
    let mut a = vec!["cache"];
    a.extend_from_slice(&ident);
    a.extend_from_slice(&["--json", &url]);
    let built = json(&cache(&cache_home, &a).ok());
    let key = built["key"].as_str().unwrap().to_string();
    assert_eq!(built["outcome"], "built", "{built}");
    assert!(!Path::new("s3:").exists());
    let published = m.keys(&format!("stores/demo/cache/{key}/"));
    assert!(
        published.iter().any(|k| k.ends_with("/manifest.json")),
        "{published:?}"
    );
    // the same cache over the local store of the same contents: the same embeddings
    let lv2 = t.path().join("local-v2");
    ingest(&src, &lv2, &["--part-mib", "1"]).ok();
    ingest(&src, &lv2, &["--append"]).ok();
    assert_eq!(manifest(&lv2)["content_hash"], v2["content_hash"]);
    let mut a = vec!["cache"];
    a.extend_from_slice(&ident);
    a.extend_from_slice(&["--json", lv2.to_str().unwrap()]);
    let lb = json(&cache(&cache_home, &a).ok());
    assert_eq!(
        lb["key"], built["key"],
        "the key names the contents, not the place"
    );
    let other_home = t.path().join("other-cache-home");
    let windows = |home: &Path, s: &str| {
        json(
            &cache(
                home,
                &[
                    "sample",
                    s,
                    "--cache",
                    &key[..12],
                    "--json",
                    "--all",
                    "--contents",
                ],
            )
            .ok(),
        )
    };
    let mut lw = windows(&cache_home, lv2.to_str().unwrap());
    let rw = windows(&other_home, &url);
    lw["bytes_fetched"] = rw["bytes_fetched"].clone();
    assert_eq!(lw, rw);
    let listed = json(&cache(&other_home, &["cache", "list", &url, "--json"]).ok());
    assert_eq!(listed[0]["key"], key.as_str(), "{listed}");
    assert_eq!(listed[0]["status"], "complete", "{listed}");

    // train decoder from the remote store (windows read from it, the cache mirrored): the
    // same run, loss for loss, as on the local store
    let train = |home: &Path, s: &str, out: &Path| {
        let o = cache(
            home,
            &[
                "train",
                "decoder",
                s,
                "--cache",
                &key,
                "--out",
                out.to_str().unwrap(),
                "--n-obs",
                "4",
                "--horizon",
                "8",
                "--steps",
                "20",
                "--batch",
                "8",
                "--layers",
                "1",
                "--width",
                "32",
                "--threads",
                "1",
                "--json",
                "--quiet",
            ],
        );
        json(&o.ok())
    };
    let tr = train(&other_home, &url, &t.path().join("run-s3"));
    let tl = train(
        &cache_home,
        lv2.to_str().unwrap(),
        &t.path().join("run-local"),
    );
    assert_eq!(tr["step"], 20, "{tr}");
    assert_eq!(tr["last_loss"], tl["last_loss"], "{tr} vs {tl}");
    assert_eq!(tr["last_val_loss"], tl["last_val_loss"], "{tr} vs {tl}");

    // export reads the remote store as the local one: the two robomimic files ingest back to
    // the same store
    let exported = |s: &str, name: &str| {
        let h5 = t.path().join(format!("{name}.hdf5"));
        m.run(
            &staging,
            &["export", s, "--to", "robomimic", h5.to_str().unwrap()],
        )
        .ok();
        let back = t.path().join(format!("{name}-back"));
        ingest(&h5, &back, &[]).ok();
        manifest(&back)["content_hash"].clone()
    };
    assert_eq!(
        exported(&url, "from-s3"),
        exported(lv2.to_str().unwrap(), "from-local")
    );

    // a damaged object is found by validate, named, and the exit code says so
    let dirs = version_dirs(&m, "stores/demo");
    let live = dirs
        .iter()
        .find(|d| d.starts_with("v-00000000000000000002"))
        .unwrap();
    m.remote(&url)
        .put(
            &format!("{live}/frames/part-00000.parquet"),
            "not parquet any more".into(),
            false,
        )
        .unwrap();
    let bad = m.run(&staging, &["validate", &url, "--json"]);
    assert_eq!(bad.code, 1, "{}\n{}", bad.stdout, bad.stderr);
    let problems = json(&bad)["problems"].to_string();
    assert!(problems.contains("frames/part-00000.parquet"), "{problems}");
}

#[test]
fn of_two_writers_of_one_version_exactly_one_commits() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 12);
    let url = format!("s3://{BUCKET}/race");
    ingest_s3(&m, &staging, &src, &url, &[]).ok();

    // Two appends started together: each reads version 1 and commits version 2 with
    // put-if-absent. Whatever the interleaving, no version is lost or mixed: either one wins and
    // the other fails by name, or they ran one after the other (versions 2 and 3).
    for round in 0..3 {
        let spawn = || {
            let mut c = m.cmd(&staging);
            c.args(["ingest".as_ref(), src.as_os_str(), "--out".as_ref()])
                .arg(&url)
                .args(["-q", "--append", "--json"])
                .stdout(Stdio::piped())
                .stderr(Stdio::piped());
            c.spawn().unwrap()
        };
        let (a, b) = (spawn(), spawn());
        let outs: Vec<_> = [a, b]
            .into_iter()
            .map(|c| c.wait_with_output().unwrap())
            .collect();
        let ok = outs.iter().filter(|o| o.status.success()).count();
        let info = json(&m.run(&staging, &["info", &url, "--json"]).ok());
        let v = info["version"].as_u64().unwrap();
        let eps = info["episodes"].as_u64().unwrap();
        assert_eq!(eps, 12 * v, "round {round}: version {v} has {eps} episodes");
        for o in outs.iter().filter(|o| !o.status.success()) {
            let e = String::from_utf8_lossy(&o.stderr);
            assert!(
                e.contains("another writer committed this version first"),
                "round {round}: {e}"
            );
        }
        assert!(ok >= 1, "round {round}: neither append committed");
        // every version directory is named by a record: the loser removed its upload
        let dirs = version_dirs(&m, "race");
        assert_eq!(dirs.len() as u64, v, "round {round}: {dirs:?}");
    }

    // The deterministic race, one step below the CLI: two complete uploads that both want the
    // next version; the server refuses the second record (If-None-Match: *), and the loser's
    // upload is removed. Then the same from two threads at once.
    let local = t.path().join("local");
    ingest(&src, &local, &[]).ok();
    let remote = m.remote(&url);
    let next = remote.versions().unwrap().last().unwrap() + 1;
    let first = remote.publish(&local, next, &|_| {});
    assert_eq!(first.unwrap().version, next);
    let second = remote.publish(&local, next, &|_| {});
    assert!(
        matches!(second, Err(ptpdata_schemas::Error::Conflict { .. })),
        "{second:?}"
    );
    let results: Vec<_> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..2)
            .map(|_| sc.spawn(|| remote.publish(&local, next + 1, &|_| {})))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(
        results.iter().filter(|r| r.is_ok()).count(),
        1,
        "{results:?}"
    );
    assert!(results
        .iter()
        .any(|r| matches!(r, Err(ptpdata_schemas::Error::Conflict { .. }))));
    assert_eq!(version_dirs(&m, "race").len() as u64, next + 1);
    let info = json(&m.run(&staging, &["info", &url, "--json"]).ok());
    assert_eq!(info["version"], next + 1);
}

#[test]
fn a_killed_writer_leaves_nothing_visible_and_gc_removes_it_after_the_grace_period() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 24);
    let url = format!("s3://{BUCKET}/killed");
    ingest_s3(&m, &staging, &src, &url, &["--part-mib", "1"]).ok();
    let full = {
        let t0 = Instant::now();
        ingest_s3(&m, &staging, &src, &url, &["--part-mib", "1", "--append"]).ok();
        t0.elapsed()
    };
    let v0 = 2u64;
    // kill -9 an append at points spread over a whole run's duration
    let mut committed = v0;
    for frac in [0.2, 0.4, 0.6, 0.8, 0.9, 0.95] {
        let mut c = m.cmd(&staging);
        let mut child = c
            .args(["ingest".as_ref(), src.as_os_str(), "--out".as_ref()])
            .arg(&url)
            .args(["-q", "--part-mib", "1", "--append"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(full.mul_f64(frac));
        let _ = child.kill();
        let status = child.wait().unwrap();
        let info = json(&m.run(&staging, &["info", &url, "--json"]).ok());
        let v = info["version"].as_u64().unwrap();
        let eps = info["episodes"].as_u64().unwrap();
        // either the kill came after the commit (a whole new version) or nothing is visible
        assert!(
            v == committed || v == committed + 1,
            "after a kill at {frac} ({status:?}): version {v}, was {committed}"
        );
        assert_eq!(eps, 24 * v, "version {v} has {eps} episodes");
        committed = v;
        let val = m.run(&staging, &["validate", &url, "--json"]);
        assert_eq!(val.code, 0, "{}\n{}", val.stdout, val.stderr);
    }
    // what the killed writers left: unreferenced version directories (and local staging)
    let dirs = version_dirs(&m, "killed");
    let orphans = dirs.len() as u64 - committed;
    // a young orphan survives a gc with the default grace period …
    let g = json(&m.run(&staging, &["gc", &url, "--json"]).ok());
    assert_eq!(g["removed_dirs"].as_array().unwrap().len(), 0, "{g}");
    assert_eq!(
        g["young_dirs"].as_array().unwrap().len() as u64,
        orphans,
        "{g}"
    );
    // … and goes with --grace 0; every live version stays readable
    let g = json(
        &m.run(&staging, &["gc", &url, "--grace", "0", "--json"])
            .ok(),
    );
    assert_eq!(
        g["removed_dirs"].as_array().unwrap().len() as u64,
        orphans,
        "{g}"
    );
    assert_eq!(
        g["live_dirs"].as_array().unwrap().len() as u64,
        committed,
        "{g}"
    );
    assert_eq!(version_dirs(&m, "killed").len() as u64, committed);
    let val = m.run(&staging, &["validate", &url, "--json"]);
    assert_eq!(val.code, 0, "{}\n{}", val.stdout, val.stderr);
    // the next writer removes the dead writers' local staging
    ingest_s3(&m, &staging, &src, &url, &["--part-mib", "1", "--append"]).ok();
    let left: Vec<PathBuf> = std::fs::read_dir(&staging)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn a_store_ingested_to_s3_by_two_shards_is_the_one_process_store() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 24);
    let local = t.path().join("local");
    ingest(&src, &local, &["--part-mib", "1"]).ok();
    let want = manifest(&local);
    let url = format!("s3://{BUCKET}/sharded");
    let shard = |spec: &str, extra: &[&str]| {
        let mut a = vec!["--part-mib", "1", "--shard", spec];
        a.extend_from_slice(extra);
        ingest_s3(&m, &staging, &src, &url, &a)
    };

    // the second half first: staged on the server, nothing visible, the set refused as partial
    let s1 = json(&shard("1/2", &[]).ok());
    assert_eq!(s1["outcome"], "written", "{s1}");
    assert_eq!(s1["missing_shards"], serde_json::json!([0]), "{s1}");
    assert_eq!(s1["committed"], false);
    let keys = m.keys("sharded/_ptpdata/shards/");
    assert!(
        keys.iter()
            .any(|k| k.ends_with("shard-00001-of-00002/shard.json")),
        "{keys:?}"
    );
    assert!(m.keys("sharded/_ptpdata/versions/").is_empty());
    let st = m.run(&staging, &["commit", &url, "--status"]);
    assert_eq!(st.code, 1, "{}", st.stderr);
    assert!(st.stderr.contains("missing 0"), "{}", st.stderr);
    let c = m.run(&staging, &["commit", &url]);
    assert_ne!(c.code, 0);
    assert!(c.stderr.contains("missing shard(s) 0"), "{}", c.stderr);
    assert_ne!(m.run(&staging, &["info", &url]).code, 0);
    // re-running a finished shard is a no-op
    assert_eq!(json(&shard("1/2", &[]).ok())["outcome"], "already staged");

    // shard 0 killed at points through its run leaves no version; run whole, it completes the
    // set and commits: the store one process writes, file for file
    let full = {
        let other = format!("s3://{BUCKET}/timing");
        let t0 = Instant::now();
        ingest_s3(
            &m,
            &staging,
            &src,
            &other,
            &["--part-mib", "1", "--shard", "0/2"],
        )
        .ok();
        t0.elapsed()
    };
    for frac in [0.3, 0.6, 0.9] {
        let mut c = m.cmd(&staging);
        let mut child = c
            .args(["ingest".as_ref(), src.as_os_str(), "--out".as_ref()])
            .arg(&url)
            .args(["-q", "--part-mib", "1", "--shard", "0/2", "--no-commit"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(full.mul_f64(frac));
        let _ = child.kill();
        child.wait().unwrap();
        assert!(m.keys("sharded/_ptpdata/versions/").is_empty(), "{frac}");
    }
    let s0 = json(&shard("0/2", &[]).ok());
    assert!(
        ["written", "already staged"].contains(&s0["outcome"].as_str().unwrap()),
        "{s0}"
    );
    assert_eq!(s0["committed"], true, "{s0}");
    assert_eq!(s0["content_hash"], want["content_hash"], "{s0}");
    let info = |s: &str| info_here(&m, &staging, s);
    assert_eq!(info(&url), info(local.to_str().unwrap()));
    // statistics equal to rounding (the commit merges per-episode moments in another order)
    let stats = |s: &str| json(&m.run(&staging, &["stats", s, "--json"]).ok());
    crate::shard::close(&stats(&url), &stats(local.to_str().unwrap()), "stats");
    // every object of the version hashes to the manifest (the parts were copied on the server)
    let v = m.run(&staging, &["validate", &url, "--json"]);
    assert_eq!(v.code, 0, "{}\n{}", v.stdout, v.stderr);
    // the staging is cleaned up: only the plan's COMMITTED remains; one version directory
    let left = m.keys("sharded/_ptpdata/shards/");
    assert!(
        left.len() == 1 && left[0].ends_with("/COMMITTED"),
        "{left:?}"
    );
    assert_eq!(version_dirs(&m, "sharded").len(), 1);
    // any shard re-run after the commit is a no-op; the local staging is gone
    assert_eq!(
        json(&shard("1/2", &[]).ok())["outcome"],
        "already committed"
    );
    assert_eq!(std::fs::read_dir(&staging).unwrap().count(), 0);

    // embedded by two cache shards on two "machines" (cache homes of their own, no shared
    // disk): the second takes the first's row groups from the server, finalises and publishes
    // the entry one process builds over the local store; a third machine finds it
    let cache = |home: &str, extra: &[&str], store: &str| {
        let mut a = vec![
            "cache",
            "--encoder",
            "identity",
            "--lowdim-keys",
            "obs.robot0_eef_pos,obs.robot0_gripper_qpos",
            "--json",
        ];
        a.extend_from_slice(extra);
        a.push(store);
        let mut c = m.cmd(&staging);
        c.env("PTPDATA_CACHE_HOME", t.path().join(home)).args(&a);
        json(&run(&mut c).ok())
    };
    let one = cache("home-local", &[], local.to_str().unwrap());
    let a = cache("home-a", &["--shard", "0/2"], &url);
    assert_eq!(a["outcome"], "staged", "{a}");
    let b = cache("home-b", &["--shard", "1/2"], &url);
    assert_eq!(b["outcome"], "built", "{b}");
    assert_eq!(b["key"], one["key"]);
    let entry_shards = |r: &Value| {
        let p = Path::new(r["dir"].as_str().unwrap()).join("manifest.json");
        let v: Value = serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap();
        v["shards"].clone()
    };
    assert_eq!(entry_shards(&b), entry_shards(&one));
    assert!(m.keys("sharded/_ptpdata/cache-shards/").is_empty());
    let key = one["key"].as_str().unwrap();
    assert!(m
        .keys(&format!("sharded/cache/{key}/"))
        .iter()
        .any(|k| k.ends_with("/manifest.json")));
    assert_eq!(cache("home-c", &["--shard", "0/2"], &url)["outcome"], "hit");

    // two commits of one staged set at once (both shards --no-commit): one version, both
    // succeed, one of them finding the other's
    let url2 = format!("s3://{BUCKET}/sharded2");
    for spec in ["0/2", "1/2"] {
        ingest_s3(
            &m,
            &staging,
            &src,
            &url2,
            &["--part-mib", "1", "--shard", spec, "--no-commit"],
        )
        .ok();
    }
    let spawn = || {
        m.cmd(&staging)
            .args(["commit", &url2, "--json"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (spawn(), spawn());
    let outs: Vec<_> = [a, b]
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    for o in &outs {
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let j: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(j["content_hash"], want["content_hash"], "{j}");
    }
    assert_eq!(version_dirs(&m, "sharded2").len(), 1);
    assert_eq!(info(&url2), info(local.to_str().unwrap()));

    // an abandoned shard set (the timing run's shard 0 of 2): gc lists its staging and keeps
    // it, unless asked with --staging
    let timing = format!("s3://{BUCKET}/timing");
    let gc = |extra: &[&str]| {
        let mut a = vec!["gc", timing.as_str(), "--grace", "0", "--json"];
        a.extend_from_slice(extra);
        json(&m.run(&staging, &a).ok())
    };
    let g = gc(&[]);
    assert_eq!(g["stale_staging"].as_array().unwrap().len(), 1, "{g}");
    assert_eq!(g["staging_removed"], false);
    assert!(!m.keys("timing/_ptpdata/shards/").is_empty());
    let g = gc(&["--staging"]);
    assert_eq!(g["staging_removed"], true, "{g}");
    assert!(m.keys("timing/_ptpdata/shards/").is_empty());
}

/// A TCP proxy on loopback in front of `upstream` that plays a server dying during an upload:
/// every connection on which a multipart part upload (`PUT …?partNumber=`) begins is cut after
/// 1 MiB more of it. Everything else passes through. Its threads end with the test process.
fn dying_proxy(upstream: &str) -> String {
    let up: String = upstream.trim_start_matches("http://").to_string();
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = l.local_addr().unwrap().port();
    std::thread::spawn(move || {
        for client in l.incoming().flatten() {
            let up = up.clone();
            std::thread::spawn(move || {
                let Ok(server) = TcpStream::connect(&up) else {
                    return;
                };
                let (mut c_read, mut s_write) =
                    (client.try_clone().unwrap(), server.try_clone().unwrap());
                let (mut s_read, mut c_write) = (server, client);
                std::thread::spawn(move || {
                    let _ = std::io::copy(&mut s_read, &mut c_write);
                    let _ = c_write.shutdown(std::net::Shutdown::Both);
                });
                let mut buf = vec![0u8; 64 << 10];
                let mut cut_after: Option<usize> = None;
                let mut tail: Vec<u8> = Vec::new();
                loop {
                    let n = match c_read.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => n,
                    };
                    if cut_after.is_none() {
                        tail.extend_from_slice(&buf[..n]);
                        if tail.windows(11).any(|w| w == b"partNumber=") {
                            cut_after = Some(1 << 20);
                        }
                        let keep = tail.len().saturating_sub(16);
                        tail.drain(..keep);
                    }
                    if s_write.write_all(&buf[..n]).is_err() {
                        break;
                    }
                    if let Some(left) = cut_after.as_mut() {
                        if *left <= n {
                            break; // the "server" dies here
                        }
                        *left -= n;
                    }
                }
                let _ = s_write.shutdown(std::net::Shutdown::Both);
                let _ = c_read.shutdown(std::net::Shutdown::Both);
            });
        }
    });
    format!("http://127.0.0.1:{port}")
}

/// Issue 34, item 5: a server that dies during a multipart upload is an error naming the object,
/// exit 2 — before, SIGPIPE (restored to its default for `| head`) killed the client with no
/// message.
#[test]
fn a_server_that_dies_during_an_upload_is_an_error_not_a_signal() {
    use std::os::unix::process::ExitStatusExt;
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = fixture(t.path(), "noise_images_big");
    let proxy = dying_proxy(&m.endpoint);
    let url = format!("s3://{BUCKET}/stores/dying");
    let o = m
        .cmd(&staging)
        .env("AWS_ENDPOINT_URL", &proxy)
        .env("PTPDATA_S3_RETRIES", "1")
        .args(["ingest", src.to_str().unwrap(), "--out", &url, "-q"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.signal(),
        None,
        "killed by a signal: {:?}\n{err}",
        o.status
    );
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("part-00000.parquet") && err.contains("multipart upload"),
        "the error names the object and the request: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // Nothing is visible: no version record was written.
    assert!(m.keys("stores/dying/_ptpdata/versions").is_empty());
}

/// Issue 34, item 6: with the server paused, a command fails after the configured timeout and
/// retries, naming the object — before, it blocked for the whole pause (object_store's default
/// of 10 retries within 3 minutes).
#[test]
fn a_paused_server_fails_a_command_after_the_timeout_not_the_pause() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 4);
    let url = format!("s3://{BUCKET}/stores/paused");
    ingest_s3(&m, &staging, &src, &url, &[]).ok();
    let pid = m.child.id() as i32;
    // SAFETY: signals to the child this test started.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let t0 = Instant::now();
    let o = run(m
        .cmd(&staging)
        .env("PTPDATA_S3_TIMEOUT", "2")
        .env("PTPDATA_S3_RETRIES", "1")
        .args(["info", &url, "--json"]));
    let took = t0.elapsed();
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert_eq!(o.code, 2, "{}\n{}", o.stdout, o.stderr);
    assert!(
        took < Duration::from_secs(30),
        "took {took:?}: {}",
        o.stderr
    );
    assert!(
        o.stderr.contains(&format!("s3://{BUCKET}/stores/paused")),
        "the error names the object: {}",
        o.stderr
    );
    assert!(
        o.stderr.to_lowercase().contains("timed out") || o.stderr.contains("timeout"),
        "{}",
        o.stderr
    );
    // A setting that is not a number is an error naming the variable.
    let o = run(m
        .cmd(&staging)
        .env("PTPDATA_S3_TIMEOUT", "soon")
        .args(["info", &url]));
    assert_eq!(o.code, 2);
    assert!(o.stderr.contains("PTPDATA_S3_TIMEOUT"), "{}", o.stderr);
    // After the pause the store reads as before.
    m.run(&staging, &["info", &url]).ok();
}

/// Issue 34, item 9: a bit flipped in a frame part on the server is an error of `sample` (as of
/// every local reader), not different windows.
#[test]
fn sample_over_s3_refuses_a_changed_part() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 4);
    let url = format!("s3://{BUCKET}/stores/flipped");
    ingest_s3(&m, &staging, &src, &url, &[]).ok();
    let part = m
        .keys("stores/flipped")
        .into_iter()
        .find(|k| k.ends_with("frames/part-00000.parquet"))
        .expect("a frame part");
    let rel = part.strip_prefix("stores/flipped/").unwrap().to_string();
    let r = m.remote(&url);
    let mut b = r.get(&rel).unwrap().to_vec();
    let at = b.len() / 2;
    b[at] ^= 0x10;
    r.put(&rel, b.into(), false).unwrap();
    let o = m.run(&staging, &["sample", &url, "--json", "--all", "--contents"]);
    assert_ne!(o.code, 0, "a changed part was served: {}", o.stdout);
    assert!(
        o.stderr.contains("part-00000.parquet") && o.stderr.contains("changed"),
        "{}",
        o.stderr
    );
}

/// Issue 34: `gc --dry-run` counts the objects the real run removes (it said 0), and `gc`
/// aborts the multipart uploads under the store that were never completed.
#[test]
fn gc_dry_run_counts_what_the_real_run_removes() {
    let m = Moto::start();
    let t = tmp();
    let staging = t.path().join("staging");
    let src = demo_hdf5(t.path(), 4);
    let url = format!("s3://{BUCKET}/stores/gc");
    ingest_s3(&m, &staging, &src, &url, &[]).ok();
    // A directory no record names: what a killed writer leaves.
    let r = m.remote(&url);
    for f in ["a", "b", "c"] {
        r.put(
            &format!("v-00000000000000000009-dead/{f}"),
            vec![1u8; 10].into(),
            false,
        )
        .unwrap();
    }
    let gc = |extra: &[&str]| {
        let mut a = vec!["gc", url.as_str(), "--grace", "0", "--json"];
        a.extend_from_slice(extra);
        json(&m.run(&staging, &a).ok())
    };
    // And an upload a client started and never completed (its parts are invisible to
    // listings, and kept until aborted).
    m.abandon_upload("stores/gc/v-00000000000000000009-dead/frames/part-00000.parquet");
    m.abandon_upload("elsewhere/not-this-store");
    assert_eq!(m.uploads("stores/gc/").len(), 1);
    let dry = gc(&["--dry-run"]);
    assert_eq!(dry["aborted_uploads"], 1, "{dry}");
    assert_eq!(m.uploads("stores/gc/").len(), 1, "a dry run aborts nothing");
    let real = gc(&[]);
    assert_eq!(dry["removed_objects"], 3, "{dry}");
    assert_eq!(dry["removed_objects"], real["removed_objects"]);
    assert_eq!(dry["removed_bytes"], real["removed_bytes"]);
    assert_eq!(
        real["incomplete_uploads"],
        serde_json::json!(["v-00000000000000000009-dead/frames/part-00000.parquet"])
    );
    assert!(m.uploads("stores/gc/").is_empty(), "the upload was aborted");
    assert_eq!(
        m.uploads("elsewhere/").len(),
        1,
        "another prefix's upload is kept"
    );
    assert_eq!(gc(&[])["aborted_uploads"], 0);
}
