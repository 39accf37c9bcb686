//! `ptpdata bench ingest`: robomimic HDF5 ingest of a ~1 GiB image file, ptpdata on all cores
//! and on one core against h5py → pyarrow parquet zstd, in one run.

use std::path::{Path, PathBuf};
use std::process::Command;

use ptpdata_ingest::synth::{write_robomimic, SynthSpec};
use serde::Serialize;

use crate::output::{human_bytes, print_json};
use crate::process::{median, pin_to_one_cpu, timed, Run};
use crate::{bail, Context};

/// The Python reference, embedded so that the bench works from any directory.
const INGEST_REFERENCE_PY: &str = include_str!("../ingest_reference.py");

#[derive(clap::Args, Debug)]
pub struct IngestBench {
    /// Raw image bytes to generate, in MiB.
    #[arg(long, default_value_t = 1024)]
    pub mib: usize,
    /// Where the generated file and outputs go (the file is reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Python with h5py + pyarrow (default: .venv/bin/python, made by scripts/setup.sh --dev).
    #[arg(long, env = "PTPDATA_PYTHON", default_value = ".venv/bin/python")]
    pub python: PathBuf,
    /// Runs of each contender; medians are reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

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
    pub fn run(&self) -> crate::Result<i32> {
        if !self.python.exists() {
            bail!("{} not found: run scripts/setup.sh --dev (it makes the project venv with h5py and pyarrow) or pass --python", self.python.display());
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
        let ours = |threads: usize| timed_ingest(&exe, &src, &store, threads);
        let python = || -> crate::Result<Run> {
            let mut cmd = Command::new(&self.python);
            cmd.arg(&script).arg(&src).arg(&ref_out);
            let (run, out) = timed(&mut cmd)?;
            let v: serde_json::Value = serde_json::from_str(out.trim())
                .with_context(|| format!("reference printed {out:?}"))?;
            crate::ensure!(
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
        crate::ensure!(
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

/// `ptpdata ingest SRC --out STORE --threads N` (pinned to one core when N is 1), timed.
pub(crate) fn timed_ingest(
    exe: &Path,
    src: &Path,
    store: &Path,
    threads: usize,
) -> crate::Result<Run> {
    let mut cmd = Command::new(exe);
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
    .arg(store)
    .arg(src);
    Ok(timed(&mut cmd)?.0)
}
