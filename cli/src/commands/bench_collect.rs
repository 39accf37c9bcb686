//! `ptpdata bench collect`: seconds per scripted aloha-return episode with one 84×84 camera, on
//! one worker and on all cores (target: ≤ 5 s per 400-step episode on one core, workers scaling
//! with cores), in one run.

use std::path::PathBuf;

use ptpdata_schemas::WriteMode;
use ptpdata_sim::aloha::STEPS;
use ptpdata_sim::collect::{collect_aloha, CollectOptions};
use serde::Serialize;

use crate::util::print_json;

#[derive(clap::Args, Debug)]
pub struct CollectBench {
    /// Episodes per run.
    #[arg(long, default_value_t = 6)]
    pub episodes: usize,
    /// Where the stores go (replaced each run).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Result {
    episodes: usize,
    steps_per_episode: usize,
    cores: usize,
    one_worker_seconds: f64,
    all_workers_seconds: f64,
    seconds_per_episode_one_worker: f64,
    seconds_per_400_steps_one_worker: f64,
    speedup_all_workers: f64,
    success_rate: f64,
}

impl CollectBench {
    pub fn run(&self) -> anyhow::Result<i32> {
        std::fs::create_dir_all(&self.dir)?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let run = |workers: usize| -> anyhow::Result<(f64, f64)> {
            let opts = CollectOptions {
                episodes: self.episodes,
                seed: 0,
                noise: 0.03,
                workers,
                only_success: false,
                cameras: vec!["top".into()],
                mode: WriteMode::Overwrite,
            };
            let r = collect_aloha(&self.dir.join("collect-bench.store"), &opts, &|_, _| {})?;
            Ok((r.seconds, r.success_rate))
        };
        eprintln!(
            "bench collect: {} aloha-return episodes, one worker …",
            self.episodes
        );
        let (one, rate) = run(1)?;
        eprintln!("… {cores} workers …");
        let (all, _) = run(cores)?;
        let per = one / self.episodes as f64;
        let res = Result {
            episodes: self.episodes,
            steps_per_episode: STEPS,
            cores,
            one_worker_seconds: one,
            all_workers_seconds: all,
            seconds_per_episode_one_worker: per,
            seconds_per_400_steps_one_worker: per * 400.0 / STEPS as f64,
            speedup_all_workers: one / all,
            success_rate: rate,
        };
        if self.json {
            print_json(&res)?;
        } else {
            println!("bench collect: aloha-return, one 84x84 camera (top), {} episodes of {STEPS} steps, {cores} cores", self.episodes);
            println!("  1 worker:   {one:.2} s  ({per:.2} s/episode, {:.2} s per 400 steps; target <= 5 s)", res.seconds_per_400_steps_one_worker);
            println!(
                "  {cores} workers:  {all:.2} s  ({:.2}x the one-worker rate)",
                res.speedup_all_workers
            );
            println!("  scripted success {:.0} %", 100.0 * rate);
        }
        Ok(0)
    }
}
