//! `ptpdata bench zarr`: the Diffusion Policy zarr path against the robomimic HDF5 path on the
//! same PushT-shaped data, in one run.
//!
//! The real PushT replay buffer keeps its images as float32 0..255 (2.8 GB raw for 25,650
//! frames); ingest used to treat them as a 27,648-wide state feature and keep every value for
//! exact quantiles (15.8 GB peak). Now they are recognised as images and stored as uint8, so
//! the two paths write the same store and should cost about the same.

use std::path::PathBuf;
use std::process::Command;

use crate::{bail, Context};
use serde::Serialize;

use crate::output::print_json;
use crate::process::{median, timed, Run};

const MAKE_PY: &str = include_str!("../make_pusht_shaped.py");

#[derive(clap::Args, Debug)]
pub struct ZarrBench {
    /// Episodes to generate (206 is the real PushT's count, 25,650 frames).
    #[arg(long, default_value_t = 206)]
    pub episodes: usize,
    /// Where the generated data and the stores go (the data is reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Python with zarr + h5py (default: .venv/bin/python, made by scripts/setup.sh --dev).
    #[arg(long, env = "PTPDATA_PYTHON", default_value = ".venv/bin/python")]
    pub python: PathBuf,
    /// Runs of each; medians are reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct ZarrResult {
    episodes: u64,
    frames: u64,
    runs: usize,
    zarr: Run,
    hdf5: Run,
    ratio_seconds: f64,
    ratio_peak_rss: f64,
    zarr_store_bytes: u64,
    hdf5_store_bytes: u64,
}

impl ZarrBench {
    pub fn run(&self) -> crate::Result<i32> {
        if !self.python.exists() {
            bail!(
                "{} not found: run scripts/setup.sh --dev (it makes the project venv with zarr and h5py) or pass --python",
                self.python.display()
            );
        }
        let dir = self.dir.join(format!("pusht-shaped-{}", self.episodes));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let marker = dir.join("made.json");
        if !marker.exists() {
            eprintln!(
                "generating a PushT-shaped replay buffer and HDF5 file in {} …",
                dir.display()
            );
            let script = dir.join("make_pusht_shaped.py");
            std::fs::write(&script, MAKE_PY)?;
            let o = Command::new(&self.python)
                .arg(&script)
                .arg(&dir)
                .arg(self.episodes.to_string())
                .output()
                .with_context(|| format!("cannot run {}", self.python.display()))?;
            if !o.status.success() {
                bail!(
                    "{} failed: {}",
                    script.display(),
                    String::from_utf8_lossy(&o.stderr)
                );
            }
            std::fs::write(&marker, &o.stdout)?;
        }
        let m: serde_json::Value = serde_json::from_slice(&std::fs::read(&marker)?)?;
        let exe = std::env::current_exe()?;
        let ingest = |src: &str, out: &str| -> crate::Result<Run> {
            let mut cmd = Command::new(&exe);
            cmd.args(["ingest", "--overwrite", "--quiet", "--out"])
                .arg(dir.join(out))
                .arg(dir.join(src));
            Ok(timed(&mut cmd)?.0)
        };
        let (mut z, mut h) = (Vec::new(), Vec::new());
        for _ in 0..self.runs.max(1) {
            // alternate, so that drift on a noisy machine hits both
            z.push(ingest("pusht.zarr", "store-zarr")?);
            h.push(ingest("pusht.hdf5", "store-hdf5")?);
        }
        let (z, h) = (median(z), median(h));
        let size = |s: &str| -> u64 {
            ptpdata_schemas::Store::open(&dir.join(s)).map_or(0, |st| st.size_on_disk())
        };
        let r = ZarrResult {
            episodes: m["episodes"].as_u64().unwrap_or(0),
            frames: m["frames"].as_u64().unwrap_or(0),
            runs: self.runs.max(1),
            ratio_seconds: z.seconds / h.seconds.max(1e-9),
            ratio_peak_rss: z.peak_rss_bytes as f64 / h.peak_rss_bytes.max(1) as f64,
            zarr: z,
            hdf5: h,
            zarr_store_bytes: size("store-zarr"),
            hdf5_store_bytes: size("store-hdf5"),
        };
        if self.json {
            print_json(&r)?;
        } else {
            let mib = |b: u64| b as f64 / (1 << 20) as f64;
            println!(
                "PushT-shaped data: {} episodes, {} frames (images float32 0..255 in zarr, uint8 in HDF5); medians of {}",
                r.episodes, r.frames, r.runs
            );
            println!(
                "{:28} {:>9} {:>13} {:>12}",
                "", "seconds", "peak RSS MiB", "store MiB"
            );
            println!(
                "{:28} {:>9.2} {:>13.0} {:>12.1}",
                "ptpdata ingest pusht.zarr",
                r.zarr.seconds,
                mib(r.zarr.peak_rss_bytes),
                mib(r.zarr_store_bytes)
            );
            println!(
                "{:28} {:>9.2} {:>13.0} {:>12.1}",
                "ptpdata ingest pusht.hdf5",
                r.hdf5.seconds,
                mib(r.hdf5.peak_rss_bytes),
                mib(r.hdf5_store_bytes)
            );
            println!(
                "zarr / hdf5: {:.2}x the time, {:.2}x the peak RSS (target: within 2x)",
                r.ratio_seconds, r.ratio_peak_rss
            );
        }
        Ok(0)
    }
}
