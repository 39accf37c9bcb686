//! `ptpdata bench collect`: seconds per scripted episode with one 84×84 camera, on one worker and
//! on all cores, for both tasks (target: ≤ 5 s per 400-step episode on one core, workers scaling
//! with cores), in one run.

use std::path::PathBuf;

use clap::ValueEnum;
use ptpdata_schemas::WriteMode;
use ptpdata_sim::aloha::AlohaEnv;
use ptpdata_sim::collect::{collect, CollectOptions, CollectReport, Task};
use ptpdata_sim::square::SquareEnv;
use serde::Serialize;

use crate::output::print_json;

/// Which tasks to time.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub enum BenchTask {
    /// ALOHA pick-centre-return (camera top).
    AlohaReturn,
    /// Long-horizon Square (camera agentview).
    SquareLong,
}

#[derive(clap::Args, Debug)]
pub struct CollectBench {
    /// Episodes per run.
    #[arg(long, default_value_t = 6)]
    pub episodes: usize,
    /// Tasks to time, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [BenchTask::AlohaReturn, BenchTask::SquareLong])]
    pub tasks: Vec<BenchTask>,
    /// Where the stores go (replaced each run).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Result {
    task: &'static str,
    camera: &'static str,
    episodes: usize,
    mean_steps_per_episode: f64,
    cores: usize,
    one_worker_seconds: f64,
    all_workers_seconds: f64,
    seconds_per_episode_one_worker: f64,
    seconds_per_400_steps_one_worker: f64,
    speedup_all_workers: f64,
    success_rate: f64,
}

impl CollectBench {
    fn bench<E: Task>(&self, camera: &'static str, cores: usize) -> crate::Result<Result> {
        let run = |workers: usize| -> crate::Result<CollectReport> {
            let opts = CollectOptions {
                episodes: self.episodes,
                seed: 0,
                noise: 0.03,
                workers,
                only_success: false,
                cameras: vec![camera.into()],
                mode: WriteMode::Overwrite,
                scene: Default::default(),
            };
            Ok(collect::<E>(
                &self.dir.join("collect-bench.store"),
                &opts,
                &|_, _| {},
            )?)
        };
        eprintln!(
            "bench collect: {} {} episodes, one worker …",
            self.episodes,
            E::NAME
        );
        let one = run(1)?;
        eprintln!("… {cores} workers …");
        let all = run(cores)?;
        let steps = one.frames as f64 / self.episodes.max(1) as f64;
        let per = one.seconds / self.episodes.max(1) as f64;
        Ok(Result {
            task: E::NAME,
            camera,
            episodes: self.episodes,
            mean_steps_per_episode: steps,
            cores,
            one_worker_seconds: one.seconds,
            all_workers_seconds: all.seconds,
            seconds_per_episode_one_worker: per,
            seconds_per_400_steps_one_worker: per * 400.0 / steps.max(1.0),
            speedup_all_workers: one.seconds / all.seconds,
            success_rate: one.success_rate,
        })
    }

    pub fn run(&self) -> crate::Result<i32> {
        std::fs::create_dir_all(&self.dir)?;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut results = Vec::new();
        for t in &self.tasks {
            results.push(match t {
                BenchTask::AlohaReturn => self.bench::<AlohaEnv>("top", cores)?,
                BenchTask::SquareLong => self.bench::<SquareEnv>("agentview", cores)?,
            });
        }
        if self.json {
            print_json(&results)?;
        } else {
            for r in &results {
                println!(
                    "bench collect: {}, one 84x84 camera ({}), {} episodes of {:.0} steps on average, {} cores",
                    r.task, r.camera, r.episodes, r.mean_steps_per_episode, r.cores
                );
                println!(
                    "  1 worker:   {:.2} s  ({:.2} s/episode, {:.2} s per 400 steps; target <= 5 s)",
                    r.one_worker_seconds, r.seconds_per_episode_one_worker, r.seconds_per_400_steps_one_worker
                );
                println!(
                    "  {} workers:  {:.2} s  ({:.2}x the one-worker rate)",
                    r.cores, r.all_workers_seconds, r.speedup_all_workers
                );
                println!("  scripted success {:.0} %", 100.0 * r.success_rate);
            }
        }
        Ok(0)
    }
}
