//! `ptpdata bench lerobot`: ingest of a LeRobot v3.0 dataset with two AV1 96×96 cameras against
//! the decode floor — the `ffmpeg` command line decoding the same videos into raw RGB frames.
//!
//! Ingest does strictly more than that floor (it also reads the Parquet data, matches every frame
//! to its row's timestamp, writes zstd Parquet and computes statistics), so the ratio says how
//! close to "just decoding" the whole conversion gets. The dataset is made once by ptpdata itself
//! (synthetic robomimic cameras → store → `export --to lerobot-v3`, libsvtav1) and reused.

use std::path::PathBuf;
use std::process::Command;

use crate::{bail, Context};
use ptpdata_ingest::synth::{write_robomimic, SynthSpec};
use serde::Serialize;

use crate::output::{human_bytes, print_json};
use crate::process::{median, pin_to_one_cpu, timed, Run};

#[derive(clap::Args, Debug)]
pub struct LerobotBench {
    /// Episodes in the generated dataset (120–180 frames each).
    #[arg(long, default_value_t = 40)]
    pub episodes: usize,
    /// Where the generated dataset and outputs go (the dataset is reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// The ffmpeg command line used as the decode floor.
    #[arg(long, default_value = "ffmpeg")]
    pub ffmpeg: PathBuf,
    /// Runs of each contender; medians are reported.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct LerobotResult {
    dataset: String,
    frames: u64,
    episodes: u64,
    cameras: usize,
    video_bytes: u64,
    runs: usize,
    cores: usize,
    ptpdata_all_cores: Run,
    ptpdata_one_core: Run,
    ffmpeg_all_cores: Run,
    ffmpeg_one_core: Run,
    ptpdata_frames_per_second: f64,
    ptpdata_one_core_frames_per_second: f64,
    ffmpeg_frames_per_second: f64,
    ffmpeg_one_core_frames_per_second: f64,
    ratio_all_cores: f64,
    ratio_one_core: f64,
}

impl LerobotBench {
    /// `ffmpeg` decoding `video` to raw RGB frames that are thrown away (one decoder thread when
    /// `one_thread`, FFmpeg's own choice otherwise); same pixel conversion as ptpdata's.
    fn decode_cmd(&self, video: &std::path::Path, one_thread: bool) -> Command {
        let mut cmd = Command::new(&self.ffmpeg);
        cmd.args(["-v", "error"]);
        if one_thread {
            cmd.args(["-threads", "1"]);
        }
        cmd.arg("-i").arg(video).args([
            "-sws_flags",
            "bilinear+accurate_rnd",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-y",
            "/dev/null",
        ]);
        cmd
    }

    pub fn run(&self) -> crate::Result<i32> {
        if Command::new(&self.ffmpeg).arg("-version").output().is_err() {
            bail!(
                "{} not found: run scripts/setup.sh --dev (it installs Debian's ffmpeg) or pass --ffmpeg",
                self.ffmpeg.display()
            );
        }
        std::fs::create_dir_all(&self.dir)
            .with_context(|| format!("cannot create {}", self.dir.display()))?;
        let exe = std::env::current_exe()?;
        let dataset = self
            .dir
            .join(format!("lerobot-v30-av1-96-{}ep", self.episodes));
        if !dataset.join("meta/info.json").exists() {
            eprintln!(
                "generating {} ({} episodes, two AV1 96x96 cameras) …",
                dataset.display(),
                self.episodes
            );
            let h5 = self.dir.join("lerobot-bench-src.hdf5");
            let spec = SynthSpec {
                episodes: self.episodes,
                min_len: 120,
                max_len: 180,
                image_size: 96,
                gzip: None,
                seed: 11,
                ..SynthSpec::default()
            };
            write_robomimic(&h5, &spec)
                .with_context(|| format!("cannot write {}", h5.display()))?;
            let store = self.dir.join("lerobot-bench-src.store");
            for args in [
                vec![
                    "ingest".into(),
                    h5.clone().into_os_string(),
                    "--out".into(),
                    store.clone().into_os_string(),
                    "--overwrite".into(),
                    "-q".into(),
                ],
                vec![
                    "export".into(),
                    store.clone().into_os_string(),
                    "--to".into(),
                    "lerobot-v3".into(),
                    dataset.clone().into_os_string(),
                    "--codec".into(),
                    "av1".into(),
                    "--overwrite".into(),
                    "-q".into(),
                ],
            ] {
                let st = Command::new(&exe).args(&args).status()?;
                crate::ensure!(st.success(), "{args:?} failed");
            }
            let _ = std::fs::remove_file(&h5);
            let _ = std::fs::remove_dir_all(&store);
        }
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dataset.join("meta/info.json"))?)?;
        let frames = info["total_frames"].as_u64().unwrap_or(0);
        let episodes = info["total_episodes"].as_u64().unwrap_or(0);
        let mut videos: Vec<PathBuf> = Vec::new();
        for e in std::fs::read_dir(dataset.join("videos"))? {
            let p = e?.path().join("chunk-000/file-000.mp4");
            if p.is_file() {
                videos.push(p);
            }
        }
        videos.sort();
        let video_bytes: u64 = videos
            .iter()
            .filter_map(|v| v.metadata().ok())
            .map(|m| m.len())
            .sum();
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let store = self.dir.join("lerobot-bench.store");
        let ours = |threads: usize| crate::ingest::timed_ingest(&exe, &dataset, &store, threads);
        // The floor: every camera decoded to raw RGB and thrown away — all cameras at once with
        // FFmpeg's own threading, or one after another on one pinned core with one thread.
        let floor = |one_core: bool| -> crate::Result<Run> {
            let t0 = std::time::Instant::now();
            let mut peak = 0;
            if one_core {
                for v in &videos {
                    let mut cmd = self.decode_cmd(v, true);
                    pin_to_one_cpu(&mut cmd);
                    peak = peak.max(timed(&mut cmd)?.0.peak_rss_bytes);
                }
            } else {
                let runs: Vec<crate::Result<Run>> = std::thread::scope(|s| {
                    let hs: Vec<_> = videos
                        .iter()
                        .map(|v| {
                            s.spawn(move || timed(&mut self.decode_cmd(v, false)).map(|r| r.0))
                        })
                        .collect();
                    hs.into_iter()
                        .map(|h| h.join().expect("no panic"))
                        .collect()
                });
                for r in runs {
                    peak = peak.max(r?.peak_rss_bytes);
                }
            }
            Ok(Run {
                seconds: t0.elapsed().as_secs_f64(),
                peak_rss_bytes: peak,
            })
        };
        let (mut all, mut one, mut fa, mut fo) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for r in 0..self.runs.max(1) {
            eprintln!("run {}/{} …", r + 1, self.runs.max(1));
            all.push(ours(cores)?);
            one.push(ours(1)?);
            fa.push(floor(false)?);
            fo.push(floor(true)?);
        }
        let check = ptpdata_schemas::Store::open(&store)?;
        crate::ensure!(
            check.manifest().num_frames == frames,
            "store has {} frames, expected {frames}",
            check.manifest().num_frames
        );
        let (all, one, fa, fo) = (median(all), median(one), median(fa), median(fo));
        let fps = |r: &Run| frames as f64 / r.seconds;
        let res = LerobotResult {
            dataset: dataset.display().to_string(),
            frames,
            episodes,
            cameras: videos.len(),
            video_bytes,
            runs: self.runs.max(1),
            cores,
            ptpdata_all_cores: all,
            ptpdata_one_core: one,
            ffmpeg_all_cores: fa,
            ffmpeg_one_core: fo,
            ptpdata_frames_per_second: fps(&all),
            ptpdata_one_core_frames_per_second: fps(&one),
            ffmpeg_frames_per_second: fps(&fa),
            ffmpeg_one_core_frames_per_second: fps(&fo),
            ratio_all_cores: fps(&all) / fps(&fa),
            ratio_one_core: fps(&one) / fps(&fo),
        };
        if self.json {
            print_json(&res)?;
        } else {
            println!("bench lerobot: {} ({frames} frames x {} AV1 96x96 cameras, {} of video, {episodes} episodes), median of {} runs, {cores} cores", res.dataset, res.cameras, human_bytes(video_bytes), res.runs);
            println!(
                "  {:44} {:>10} {:>12} {:>12}",
                "", "seconds", "frames/s", "peak RSS"
            );
            for (name, r) in [
                (format!("ptpdata ingest ({cores} threads)"), &all),
                ("ptpdata ingest (1 core)".to_string(), &one),
                (
                    "ffmpeg CLI decode to raw RGB (all cameras)".to_string(),
                    &fa,
                ),
                ("ffmpeg CLI decode, 1 core, 1 thread".to_string(), &fo),
            ] {
                println!(
                    "  {name:44} {:>10.2} {:>12.0} {:>12}",
                    r.seconds,
                    fps(r),
                    human_bytes(r.peak_rss_bytes)
                );
            }
            println!("  ratio ptpdata ingest / ffmpeg decode floor: {:.2}x all cores, {:.2}x on one core (1.0 = as fast as only decoding)", res.ratio_all_cores, res.ratio_one_core);
        }
        Ok(0)
    }
}
