//! `ptpdata bench s3`: a store on S3-compatible object storage against the same store on local
//! disk, in one run: windows per second streamed (the streaming sampler, ranged Parquet reads)
//! and embedding-cache builds with one and two shards. Without `--endpoint` it starts moto's
//! server on loopback (`.venv/bin/moto_server`, installed by scripts/setup.sh --dev), as the tests do.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::{bail, Context};
use ptpdata_sampler::{Selection, StreamingSampler, WindowSpec};
use ptpdata_schemas::Store;
use serde::Serialize;

use crate::output::print_json;
use crate::process::peak_rss_mib;

#[derive(clap::Args, Debug)]
pub struct S3Bench {
    /// Seconds (at least two epochs) each streaming contender runs.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Where the generated store and the cache mirrors go (the store is reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// An S3 endpoint to use (with the AWS_* environment) instead of starting moto_server.
    #[arg(long)]
    pub endpoint: Option<String>,
    /// moto's server (started on a free loopback port when no --endpoint is given).
    #[arg(long, default_value = ".venv/bin/moto_server")]
    pub moto: PathBuf,
    /// Bucket (created on the moto server).
    #[arg(long, default_value = "ptpdata-bench")]
    pub bucket: String,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Streamed {
    /// The first epoch alone: every byte read from the store (for S3: fetched).
    first_epoch_windows_per_second: f64,
    windows_per_second: f64,
    epochs: u64,
    seconds: f64,
    /// Bytes the Parquet readers fetched from the server (remote only).
    bytes_fetched: Option<u64>,
}

#[derive(Serialize)]
struct CacheRun {
    shards: usize,
    frames: u64,
    seconds: f64,
    frames_per_second: f64,
}

#[derive(Serialize)]
struct Results {
    endpoint: String,
    store: String,
    store_bytes: u64,
    frames: u64,
    spec: WindowSpec,
    shuffle_buffer_mib: u64,
    local: Streamed,
    s3: Streamed,
    ratio_s3_vs_local: f64,
    ratio_s3_vs_local_first_epoch: f64,
    /// Column chunks the S3 connection keeps (first in, first out), MiB.
    chunk_cache_bound_mib: u64,
    upload_seconds: f64,
    cache_build: Vec<CacheRun>,
    ratio_two_shards_vs_one: f64,
    /// This process's peak resident memory after both streaming runs (VmHWM), MiB.
    peak_rss_mib: Option<f64>,
}

/// A moto server on a free loopback port; killed on drop.
struct Moto(Child);

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start_moto(bin: &Path, bucket: &str) -> crate::Result<(Moto, String)> {
    if !bin.exists() {
        bail!(
            "{} not found: run scripts/setup.sh --dev (it installs moto[server] into .venv), or pass --endpoint",
            bin.display()
        );
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let child = Command::new(bin)
        .args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("cannot start {}", bin.display()))?;
    let moto = Moto(child);
    let t0 = Instant::now();
    loop {
        if let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            let req = format!(
                "PUT /{bucket} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
            );
            let mut resp = String::new();
            if s.write_all(req.as_bytes()).is_ok() && s.read_to_string(&mut resp).is_ok() {
                if !resp.starts_with("HTTP/1.1 200") {
                    bail!("moto_server refused to create bucket {bucket}: {resp}");
                }
                return Ok((moto, format!("http://127.0.0.1:{port}")));
            }
        }
        if t0.elapsed() > Duration::from_secs(60) {
            bail!("moto_server did not come up on port {port}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn stream(store: &Store, seconds: f64) -> crate::Result<Streamed> {
    let s = StreamingSampler::new(
        store,
        WindowSpec::PTP_LONG,
        &["obs.embedding".into()],
        "actions",
        &Selection::All,
        64 << 20,
        1,
    )?;
    let (t0, mut n, mut epochs, mut first) = (Instant::now(), 0u64, 0u64, 0.0);
    while epochs < 2 || t0.elapsed().as_secs_f64() < seconds {
        n += s
            .epoch(epochs, 64, |b| {
                std::hint::black_box(b);
            })?
            .windows;
        if epochs == 0 {
            first = n as f64 / t0.elapsed().as_secs_f64();
        }
        epochs += 1;
    }
    let secs = t0.elapsed().as_secs_f64();
    Ok(Streamed {
        first_epoch_windows_per_second: first,
        windows_per_second: n as f64 / secs,
        epochs,
        seconds: secs,
        bytes_fetched: store
            .remote()
            .map(|d| d.remote.fetched.load(std::sync::atomic::Ordering::Relaxed)),
    })
}

impl S3Bench {
    pub fn run(&self) -> crate::Result<i32> {
        std::fs::create_dir_all(&self.dir)?;
        let store_dir = self.dir.join("sampler-store");
        use crate::sampler::{make_store, EPISODES, LEN};
        if Store::open(&store_dir)
            .map(|s| s.manifest().num_frames as usize != EPISODES * LEN)
            .unwrap_or(true)
        {
            eprintln!("generating {} …", store_dir.display());
            make_store(&store_dir)?;
        }
        let (_moto, endpoint) = match &self.endpoint {
            Some(e) => (None, e.clone()),
            None => {
                let (m, e) = start_moto(&self.moto, &self.bucket)?;
                // Before any other thread exists: the object-store client and the cache-build
                // children read the S3 configuration from the environment.
                for (k, v) in [
                    ("AWS_ENDPOINT_URL", e.as_str()),
                    ("AWS_ALLOW_HTTP", "true"),
                    ("AWS_ACCESS_KEY_ID", "test"),
                    ("AWS_SECRET_ACCESS_KEY", "test"),
                    ("AWS_REGION", "us-east-1"),
                ] {
                    std::env::set_var(k, v);
                }
                std::env::remove_var("AWS_ENDPOINT");
                (Some(m), e)
            }
        };
        let url = format!("s3://{}/bench/sampler-store", self.bucket);
        let local = Store::open(&store_dir)?;
        eprintln!("uploading to {url} …");
        let remote = ptpdata_schemas::remote::Remote::connect(&url)?;
        let next = remote.versions()?.last().map_or(1, |v| v + 1);
        let t0 = Instant::now();
        remote.publish(&store_dir, next, &|_| {})?;
        let upload_seconds = t0.elapsed().as_secs_f64();
        let s3 = Store::open(Path::new(&url))?;
        if s3.manifest().content_hash != local.manifest().content_hash {
            bail!("the uploaded store differs from {}", store_dir.display());
        }

        eprintln!("streaming windows from local disk …");
        let l = stream(&local, self.seconds)?;
        eprintln!("streaming windows from {url} …");
        let r = stream(&s3, self.seconds)?;
        let rss = peak_rss_mib();

        let exe = std::env::current_exe()?;
        let mut cache_build = Vec::new();
        for shards in [1usize, 2] {
            let home = self.dir.join(format!("s3-cache-home-{shards}"));
            let _ = std::fs::remove_dir_all(&home);
            eprintln!("cache build from {url}, {shards} shard(s) …");
            let t0 = Instant::now();
            let children: Vec<Child> = (0..shards)
                .map(|i| {
                    let mut c = Command::new(&exe);
                    c.args([
                        "cache",
                        "--encoder",
                        "identity",
                        "--lowdim-keys",
                        "obs.embedding",
                    ])
                    .args(["--threads", "1", "--json", &url])
                    .env("PTPDATA_CACHE_HOME", &home)
                    .env("OMP_NUM_THREADS", "1")
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped());
                    if shards > 1 {
                        c.args(["--shard", &format!("{i}/{shards}")]);
                    }
                    c.spawn().context("cannot start a cache build")
                })
                .collect::<crate::Result<_>>()?;
            for c in children {
                let o = c.wait_with_output()?;
                if !o.status.success() {
                    bail!("cache build failed: {}", String::from_utf8_lossy(&o.stderr));
                }
            }
            let secs = t0.elapsed().as_secs_f64();
            let frames = local.manifest().num_frames;
            cache_build.push(CacheRun {
                shards,
                frames,
                seconds: secs,
                frames_per_second: frames as f64 / secs,
            });
        }
        let res = Results {
            endpoint,
            store: url,
            store_bytes: local.size_on_disk(),
            frames: local.manifest().num_frames,
            spec: WindowSpec::PTP_LONG,
            shuffle_buffer_mib: 64,
            ratio_s3_vs_local: r.windows_per_second / l.windows_per_second,
            ratio_s3_vs_local_first_epoch: r.first_epoch_windows_per_second
                / l.first_epoch_windows_per_second,
            chunk_cache_bound_mib: ptpdata_schemas::remote::ChunkCache::BOUND >> 20,
            local: l,
            s3: r,
            upload_seconds,
            ratio_two_shards_vs_one: cache_build[1].frames_per_second
                / cache_build[0].frames_per_second,
            cache_build,
            peak_rss_mib: rss,
        };
        if self.json {
            print_json(&res)?;
        } else {
            println!(
                "streaming windows (n_obs {}, horizon {}, 64 MiB shuffle buffer, 1 thread):",
                res.spec.n_obs, res.spec.horizon
            );
            println!(
                "  local disk   {:>10.0} windows/s",
                res.local.windows_per_second
            );
            println!(
                "  s3 loopback  {:>10.0} windows/s  ({:.2}x local; {} fetched, store {})",
                res.s3.windows_per_second,
                res.ratio_s3_vs_local,
                crate::output::human_bytes(res.s3.bytes_fetched.unwrap_or(0)),
                crate::output::human_bytes(res.store_bytes)
            );
            for c in &res.cache_build {
                println!(
                    "cache build from s3, {} shard(s): {:.0} frames/s ({:.2} s)",
                    c.shards, c.frames_per_second, c.seconds
                );
            }
            println!(
                "  2 shards vs 1: {:.2}x; peak RSS of the streaming process {:.0} MiB",
                res.ratio_two_shards_vs_one,
                res.peak_rss_mib.unwrap_or(0.0)
            );
        }
        Ok(0)
    }
}
