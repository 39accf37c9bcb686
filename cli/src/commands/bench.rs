//! `ptpdata bench …`: benchmarks that print ptpdata next to a named reference, in one run.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context};
use clap::Subcommand;
use ptpdata_ingest::synth::{write_robomimic, SynthSpec};
use serde::Serialize;

use crate::util::{human_bytes, print_json};

/// The Python reference, embedded so that the bench works from any directory.
const INGEST_REFERENCE_PY: &str = include_str!("../../../bench/ingest_reference.py");
/// The Python references of the sampler bench.
const SAMPLER_REFERENCE_PY: &str = include_str!("../../../bench/sampler_reference.py");

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Ingest of a ~1 GiB robomimic image file (two 84x84 cameras, gzip chunks): ptpdata (all
    /// cores and one core) vs h5py → pyarrow parquet zstd, frames/s, ratio and peak RSS.
    Ingest(IngestBench),
    /// Window sampling at n_obs 16 / horizon 32 (137-d f32 embeddings, 7-d actions, batch 64,
    /// random order, 64k frames): ptpdata on one thread and all cores vs the numpy Diffusion
    /// Policy sampler port, a vectorized numpy gather, and memcpy of the same bytes.
    Sampler(super::bench_sampler::SamplerBench),
    /// Embedding-cache build (ResNet-18 x 2 cameras, 76x76 crops, 137-d): full build vs the bare
    /// encoder forward on the same batches, the ratio, bytes on disk, and sampler reads of the
    /// cache (mmap vs decoded shards).
    Cache(super::bench_cache::CacheBench),
    /// Training step at history 16: the PTP decoder on cached embeddings vs the same decoder
    /// with the ResNet-18 encoder in the loop, same windows; step time, peak RSS, ratios.
    Train(super::bench_train::TrainBench),
    /// LeRobot v3.0 ingest (two AV1 96x96 cameras): ptpdata vs the ffmpeg command line decoding
    /// the same videos into raw RGB frames (the decode floor), frames/s and the ratio.
    Lerobot(super::bench_lerobot::LerobotBench),
    /// Diffusion Policy zarr ingest on a PushT-shaped replay buffer (float32 96x96 images holding
    /// 0..255, stored as uint8) vs the same data as robomimic HDF5, same run: seconds, peak RSS
    /// and the ratio (target: within 2x of the HDF5 path).
    Zarr(super::bench_zarr::ZarrBench),
    /// MCAP recordings larger than memory: `mcap info` and `ingest --mapping` on a generated
    /// ROS 2-shaped recording (raw 640x480 camera) at two sizes, several GiB; wall time and peak
    /// RSS, which should not grow with the file.
    Mcap(super::bench_mcap::McapBench),
    /// Scripted MuJoCo collection (aloha-return, square-long; one 84x84 camera): seconds per episode on one
    /// worker (target <= 5 s per 400 steps) and the speed-up on all cores.
    Collect(super::bench_collect::CollectBench),
    /// libtorch threads and OpenMP wait policy on a shared machine: the experiment's decoder
    /// step at 1 and 2 threads, default (spinning) vs passive waiting, idle and beside one busy
    /// process.
    Threads(super::bench_threads::ThreadsBench),
    /// A store on S3-compatible object storage vs the same store on local disk, in one run:
    /// windows/s streamed (ranged Parquet reads, bounded shuffle buffer) and cache-build frames/s
    /// with 1 vs 2 shards. Starts moto's server on loopback unless --endpoint is given.
    S3(super::bench_s3::S3Bench),
}

impl BenchCommand {
    pub fn run(self) -> anyhow::Result<i32> {
        match self {
            BenchCommand::Ingest(b) => b.run(),
            BenchCommand::Sampler(b) => b.run(SAMPLER_REFERENCE_PY),
            BenchCommand::S3(b) => b.run(),
            BenchCommand::Cache(b) => b.run(),
            BenchCommand::Train(b) => b.run(),
            BenchCommand::Lerobot(b) => b.run(),
            BenchCommand::Collect(b) => b.run(),
            BenchCommand::Zarr(b) => b.run(),
            BenchCommand::Mcap(b) => b.run(),
            BenchCommand::Threads(b) => b.run(),
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct IngestBench {
    /// Raw image bytes to generate, in MiB.
    #[arg(long, default_value_t = 1024)]
    pub mib: usize,
    /// Where the generated file and outputs go (the file is reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Python with h5py + pyarrow (default: .venv/bin/python, made by scripts/setup.sh).
    #[arg(long, env = "PTPDATA_PYTHON", default_value = ".venv/bin/python")]
    pub python: PathBuf,
    /// Runs of each contender; medians are reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

pub(crate) use ptpdata_bench::process::{median, pin_to_one_cpu, timed, Run};

#[derive(Serialize)]
struct IngestResult {
    file: String,
    file_bytes: u64,
    frames: u64,
    episodes: usize,
    runs: usize,
    cores: usize,
    ptpdata_all_cores: Run,
    ptpdata_one_core: Run,
    python_reference: Run,
    ptpdata_frames_per_second: f64,
    ptpdata_one_core_frames_per_second: f64,
    python_frames_per_second: f64,
    ratio_all_cores: f64,
    ratio_one_core: f64,
}

impl IngestBench {
    pub fn run(&self) -> anyhow::Result<i32> {
        if !self.python.exists() {
            bail!("{} not found: run scripts/setup.sh (it makes the project venv with h5py and pyarrow) or pass --python", self.python.display());
        }
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("cannot create {}", self.dir.display()))?;
        let spec = SynthSpec {
            episodes: 1 << 20,
            min_len: 120,
            max_len: 180,
            chunk_frames: 16,
            gzip: Some(4),
            seed: 7,
            target_file_bytes: Some((self.mib as u64) << 20),
            ..SynthSpec::default()
        };
        let src = self
            .dir
            .join(format!("robomimic-{}mib-gzip4-v3.hdf5", self.mib));
        let marker = src.with_extension("json");
        if !marker.exists() {
            eprintln!(
                "generating {} (~{} MiB on disk: two 84x84 cameras, gzip 4 chunks of 16 frames) …",
                src.display(),
                self.mib
            );
            let _ = std::fs::remove_file(&src);
            let (episodes, frames) = write_robomimic(&src, &spec)
                .with_context(|| format!("cannot write {}", src.display()))?;
            std::fs::write(
                &marker,
                serde_json::json!({"episodes": episodes, "frames": frames}).to_string(),
            )?;
        }
        let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&marker)?)?;
        let (episodes, frames) = (
            m["episodes"].as_u64().unwrap_or(0) as usize,
            m["frames"].as_u64().unwrap_or(0),
        );
        let file_bytes = std::fs::metadata(&src)?.len();
        let exe = std::env::current_exe()?;
        let store = self.dir.join("store");
        let ref_out = self.dir.join("reference.parquet");
        let script = self.dir.join("ingest_reference.py");
        std::fs::write(&script, INGEST_REFERENCE_PY)?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let ours = |threads: usize| -> anyhow::Result<Run> {
            let mut cmd = Command::new(&exe);
            if threads == 1 {
                pin_to_one_cpu(&mut cmd);
            }
            cmd.args([
                "ingest",
                "--overwrite",
                "--quiet",
                "--threads",
                &threads.to_string(),
                "--out",
            ])
            .arg(&store)
            .arg(&src);
            Ok(timed(&mut cmd)?.0)
        };
        let python = || -> anyhow::Result<Run> {
            let mut cmd = Command::new(&self.python);
            cmd.arg(&script).arg(&src).arg(&ref_out);
            let (run, out) = timed(&mut cmd)?;
            let v: serde_json::Value = serde_json::from_str(out.trim())
                .with_context(|| format!("reference printed {out:?}"))?;
            anyhow::ensure!(
                v["frames"].as_u64() == Some(frames),
                "reference converted {} frames, expected {frames}",
                v["frames"]
            );
            Ok(run)
        };
        let (mut all, mut one, mut py) = (Vec::new(), Vec::new(), Vec::new());
        for r in 0..self.runs.max(1) {
            eprintln!("run {}/{} …", r + 1, self.runs.max(1));
            all.push(ours(cores)?);
            one.push(ours(1)?);
            py.push(python()?);
        }
        let check = ptpdata_schemas::Store::open(&store)?;
        anyhow::ensure!(
            check.manifest().num_frames == frames,
            "store has {} frames, expected {frames}",
            check.manifest().num_frames
        );
        let (all, one, py) = (median(all), median(one), median(py));
        let fps = |r: &Run| frames as f64 / r.seconds;
        let res = IngestResult {
            file: src.display().to_string(),
            file_bytes,
            frames,
            episodes,
            runs: self.runs.max(1),
            cores,
            ptpdata_all_cores: all,
            ptpdata_one_core: one,
            python_reference: py,
            ptpdata_frames_per_second: fps(&all),
            ptpdata_one_core_frames_per_second: fps(&one),
            python_frames_per_second: fps(&py),
            ratio_all_cores: fps(&all) / fps(&py),
            ratio_one_core: fps(&one) / fps(&py),
        };
        if self.json {
            print_json(&res)?;
        } else {
            println!("bench ingest: {} ({}, {frames} frames, {episodes} demos), median of {} runs, {cores} cores, warm page cache", res.file, human_bytes(file_bytes), res.runs);
            println!(
                "  {:34} {:>10} {:>12} {:>12}",
                "", "seconds", "frames/s", "peak RSS"
            );
            for (name, r) in [
                (format!("ptpdata ({cores} threads)"), &all),
                ("ptpdata (1 core)".to_string(), &one),
                ("python h5py -> pyarrow zstd".to_string(), &py),
            ] {
                println!(
                    "  {name:34} {:>10.2} {:>12.0} {:>12}",
                    r.seconds,
                    fps(r),
                    human_bytes(r.peak_rss_bytes)
                );
            }
            println!("  ratio ptpdata/python: {:.2}x all cores, {:.2}x on one core (target >= 3x; peak RSS target < 1 GiB)", res.ratio_all_cores, res.ratio_one_core);
        }
        let _ = Path::new(&ref_out);
        Ok(0)
    }
}
