//! `ptpdata bench mcap`: reading MCAP recordings larger than memory should cost memory for an
//! episode, not for the file.
//!
//! The bench writes ROS 2-shaped recordings (a raw 640x480 `rgb8` camera as CDR
//! `sensor_msgs/msg/Image`, JSON joint states and commands at 30 Hz, an `/episode` marker every
//! few seconds) at two sizes, the larger several GiB, and runs `ptpdata mcap info` and `ptpdata
//! ingest --mapping` on each in a child process, reporting wall time and peak RSS (`wait4`). The
//! claim it checks: peak RSS stays flat as the file grows (the reader maps the file and hands
//! passed pages back; an episode's frames are what is held), while `mcap info` reads only the
//! summary section. `--reference BIN` runs another ptpdata binary (an older build) on the same
//! files beside it.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use crate::{bail, Context};
use serde::Serialize;

use crate::output::{human_bytes, print_json};
use crate::process::{timed, Run};

const H: usize = 480;
const W: usize = 640;
const FPS: u64 = 30;

/// `sensor_msgs/msg/Image` as rosbag2 writes its ros2msg schema.
const IMAGE_SCHEMA: &str = "std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
";

const MAPPING: &str = r#"fps = 30
time = "log"
max_age = 0.1
[episodes]
split = "topic"
topic = "/episode"
[[features]]
name = "observation.state"
topic = "/joint_states"
field = "position"
[[features]]
name = "action"
topic = "/cmd"
field = "data"
kind = "action"
[[features]]
name = "observation.images.camera"
topic = "/camera"
"#;

#[derive(clap::Args, Debug)]
pub struct McapBench {
    /// Size of the larger recording, GiB (the smaller is a quarter of it).
    #[arg(long, default_value_t = 4.0)]
    pub gib: f64,
    /// Seconds per episode (the `/episode` marker's period).
    #[arg(long, default_value_t = 4)]
    pub episode_seconds: u64,
    /// Where the recordings and stores go (recordings are reused between runs).
    #[arg(long, default_value = ".cache/bench/mcap")]
    pub dir: PathBuf,
    /// Another ptpdata binary to run on the same files (e.g. a build from before the reader
    /// mapped files).
    #[arg(long)]
    pub reference: Option<PathBuf>,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Measured {
    binary: String,
    info: Run,
    ingest: Run,
}

#[derive(Serialize)]
struct SizeResult {
    file_bytes: u64,
    frames: u64,
    episodes: u64,
    episode_frame_bytes: u64,
    runs: Vec<Measured>,
}

#[derive(Serialize)]
struct McapResult {
    image: String,
    sizes: Vec<SizeResult>,
    /// Peak RSS of ingest on the larger file over the smaller, per binary.
    ingest_rss_growth: Vec<(String, f64)>,
}

/// Little-endian CDR of a `sensor_msgs/msg/Image` (encapsulation header, then the fields with
/// CDR's alignment relative to the end of the header).
fn image_cdr(t_ns: u64, px: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(px.len() + 64);
    b.extend_from_slice(&[0, 1, 0, 0]);
    let align = |b: &mut Vec<u8>, n: usize| {
        while !(b.len() - 4).is_multiple_of(n) {
            b.push(0);
        }
    };
    let string = |b: &mut Vec<u8>, s: &str| {
        b.extend_from_slice(&(s.len() as u32 + 1).to_le_bytes());
        b.extend_from_slice(s.as_bytes());
        b.push(0);
    };
    b.extend_from_slice(&((t_ns / 1_000_000_000) as i32).to_le_bytes());
    b.extend_from_slice(&((t_ns % 1_000_000_000) as u32).to_le_bytes());
    string(&mut b, "camera");
    align(&mut b, 4);
    b.extend_from_slice(&(H as u32).to_le_bytes());
    b.extend_from_slice(&(W as u32).to_le_bytes());
    string(&mut b, "rgb8");
    b.push(0); // is_bigendian
    align(&mut b, 4);
    b.extend_from_slice(&((W * 3) as u32).to_le_bytes());
    b.extend_from_slice(&(px.len() as u32).to_le_bytes());
    b.extend_from_slice(px);
    b
}

/// Writes a recording of `frames` camera frames (and the low-dim topics beside them).
fn write_recording(path: &Path, frames: u64, episode_seconds: u64) -> crate::Result<()> {
    let tmp = path.with_extension("tmp");
    let f = std::io::BufWriter::with_capacity(
        8 << 20,
        std::fs::File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?,
    );
    let mut w = mcap::WriteOptions::new()
        .profile("ros2")
        .compression(None)
        .chunk_size(Some(8 << 20))
        .create(f)?;
    let none = BTreeMap::new();
    let image = w.add_schema("sensor_msgs/msg/Image", "ros2msg", IMAGE_SCHEMA.as_bytes())?;
    let camera = w.add_channel(image, "/camera", "cdr", &none)?;
    let joints = w.add_channel(0, "/joint_states", "json", &none)?;
    let cmd = w.add_channel(0, "/cmd", "json", &none)?;
    let marker = w.add_channel(0, "/episode", "json", &none)?;
    // Frames of noise (a xorshift stream): incompressible, like the raw camera bytes they stand
    // for, so the file is as big as its pixels.
    let mut px = vec![0u8; H * W * 3];
    let mut x = 0x9E3779B97F4A7C15u64;
    let t0 = 1_700_000_000_000_000_000u64;
    let step = 1_000_000_000 / FPS;
    let mut seq = 0u32;
    let mut put = |w: &mut mcap::Writer<_>, ch: u16, t: u64, data: &[u8]| {
        seq += 1;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: seq,
                log_time: t,
                publish_time: t,
            },
            data,
        )
    };
    for k in 0..frames {
        let t = t0 + k * step;
        if k % (episode_seconds * FPS) == 0 {
            put(&mut w, marker, t, br#"{"data":"start"}"#)?;
        }
        let q: Vec<f64> = (0..7)
            .map(|j| ((k as f64) * 0.01 + j as f64).sin())
            .collect();
        put(
            &mut w,
            joints,
            t,
            serde_json::json!({ "position": q }).to_string().as_bytes(),
        )?;
        put(
            &mut w,
            cmd,
            t,
            serde_json::json!({ "data": q }).to_string().as_bytes(),
        )?;
        for c in px.chunks_exact_mut(8) {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            c.copy_from_slice(&x.to_le_bytes());
        }
        put(&mut w, camera, t, &image_cdr(t, &px))?;
    }
    w.finish()?;
    let mut f = w.into_inner();
    f.flush()?;
    f.get_ref().sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)?;
    Ok(())
}

impl McapBench {
    pub fn run(&self) -> crate::Result<i32> {
        if self.gib.is_nan() || self.gib <= 0.0 || self.episode_seconds == 0 {
            bail!("--gib must be positive and --episode-seconds at least 1");
        }
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("cannot create {}", self.dir.display()))?;
        let mapping = self.dir.join("mapping.toml");
        std::fs::write(&mapping, MAPPING)?;
        let frame_bytes = (H * W * 3) as f64;
        let big = (self.gib * (1u64 << 30) as f64 / frame_bytes).ceil() as u64;
        let mut binaries = vec![std::env::current_exe()?];
        binaries.extend(self.reference.clone());
        let mut sizes = Vec::new();
        for frames in [big / 4, big] {
            let rec = self.dir.join(format!("robot-{frames}.mcap"));
            if !rec.exists() {
                eprintln!("writing {} ({frames} frames) …", rec.display());
                write_recording(&rec, frames, self.episode_seconds)?;
            }
            let file_bytes = std::fs::metadata(&rec)?.len();
            let mut runs = Vec::new();
            for bin in &binaries {
                let (info, _) =
                    timed(Command::new(bin).args(["mcap", "info", "--json"]).arg(&rec))?;
                let store = self.dir.join("store");
                let _ = std::fs::remove_dir_all(&store);
                let (ingest, _) = timed(
                    Command::new(bin)
                        .arg("ingest")
                        .arg(&rec)
                        .arg("--out")
                        .arg(&store)
                        .arg("--mapping")
                        .arg(&mapping)
                        .args(["--quiet", "--json"]),
                )?;
                let _ = std::fs::remove_dir_all(&store);
                runs.push(Measured {
                    binary: bin.display().to_string(),
                    info,
                    ingest,
                });
            }
            let per_episode = self.episode_seconds * FPS;
            sizes.push(SizeResult {
                file_bytes,
                frames,
                episodes: frames.div_ceil(per_episode),
                episode_frame_bytes: per_episode * (H * W * 3) as u64,
                runs,
            });
        }
        let growth = (0..binaries.len())
            .map(|b| {
                (
                    binaries[b].display().to_string(),
                    sizes[1].runs[b].ingest.peak_rss_bytes as f64
                        / sizes[0].runs[b].ingest.peak_rss_bytes.max(1) as f64,
                )
            })
            .collect();
        let r = McapResult {
            image: format!("{W}x{H} rgb8, raw CDR sensor_msgs/msg/Image, uncompressed chunks"),
            sizes,
            ingest_rss_growth: growth,
        };
        if self.json {
            print_json(&r)?;
            return Ok(0);
        }
        println!(
            "bench mcap: {}; episodes of {} s at {FPS} Hz",
            r.image, self.episode_seconds
        );
        for s in &r.sizes {
            println!(
                "{} ({} frames, {} episodes; one episode's frames {}):",
                human_bytes(s.file_bytes),
                s.frames,
                s.episodes,
                human_bytes(s.episode_frame_bytes)
            );
            for m in &s.runs {
                println!(
                    "  {:<40} mcap info {:>7.3} s, peak RSS {:>10}   ingest {:>7.1} s, peak RSS {:>10}",
                    m.binary,
                    m.info.seconds,
                    human_bytes(m.info.peak_rss_bytes),
                    m.ingest.seconds,
                    human_bytes(m.ingest.peak_rss_bytes)
                );
            }
        }
        for (b, g) in &r.ingest_rss_growth {
            println!("ingest peak RSS, large file / small file: {g:.2}x  ({b})");
        }
        Ok(0)
    }
}
