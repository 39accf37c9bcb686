//! `ptpdata bench threads`: how libtorch's thread count and OpenMP wait policy behave on a shared
//! machine — the experiment's decoder training step (4 layers × 128, batch 64, n_obs 16,
//! horizon 32) at 1 and 2 threads, with OpenMP's default spin-waiting and with passive waiting,
//! on an idle machine and beside one busy process.
//!
//! Why: with one other busy process on a 2-core machine, a 2-thread libtorch run slowed down 3–6×
//! (the cache build fell from ~180 to 27 frames/s): libgomp's threads spin at every barrier
//! (300,000 iterations by default) and the thread whose core is taken arrives late to each of
//! thousands of barriers per step. `OMP_WAIT_POLICY=PASSIVE` makes them sleep instead, and
//! `GOMP_SPINCOUNT` shortens the spin. libgomp reads both when it is loaded, before `main`, so
//! each configuration runs in a process of its own with its own environment. What was measured
//! (bench/runs/2026-12-15-rust-2core/threads.json): no policy keeps both the idle 2-thread
//! speed-up and a loaded 2-thread run as fast as one thread, so the defaults stay libgomp's and
//! the docs say when to pick which (docs/training.md, "Threads").

use std::process::{Child, Command, Stdio};
use std::time::Instant;

use crate::Context;
use ptpdata_sampler::Batch;
use ptpdata_trainer::policy::Normalizer;
use ptpdata_trainer::tch;
use ptpdata_trainer::train::{DecoderTrainer, TrainOptions};
use ptpdata_trainer::transformer::DecoderConfig;
use serde::Serialize;

use crate::output::print_json;

/// Arguments of `ptpdata bench threads`.
#[derive(clap::Args, Debug)]
pub struct ThreadsBench {
    /// Timed steps per configuration (after two warm-up steps); the median is reported.
    #[arg(long, default_value_t = 7)]
    pub steps: usize,
    /// Only the idle 1-thread step with libtorch's and with ptpdata's dropout masks.
    #[arg(long)]
    pub dropout_only: bool,
    /// Rounds over all configurations (interleaved, so that machine noise spreads evenly); the
    /// median over rounds is reported.
    #[arg(long, default_value_t = 2)]
    pub rounds: usize,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
    /// Internal: time steps at this many threads and print them.
    #[arg(long, hide = true)]
    pub worker: Option<usize>,
    /// Internal: spin forever (the competing load).
    #[arg(long, hide = true)]
    pub spin: bool,
    /// Internal: the worker uses libtorch's dropout (the reference of the dropout rows).
    #[arg(long, hide = true)]
    pub torch_dropout: bool,
}

#[derive(Serialize)]
struct Row {
    threads: usize,
    wait_policy: &'static str,
    load: &'static str,
    /// Median seconds per training step.
    step_seconds: f64,
    /// Every round's median.
    rounds: Vec<f64>,
}

#[derive(Serialize)]
struct Report {
    cores: usize,
    rows: Vec<Row>,
    /// Under load: 2-thread step time / 1-thread step time, per wait policy (> 1: two threads
    /// are slower than one).
    loaded_2_over_1: Vec<(&'static str, f64)>,
    /// Idle: passive / default wait at 2 threads (the price of sleeping instead of spinning).
    idle_passive_over_default_2t: f64,
    /// Idle, 1 thread: step time with libtorch's dropout / with ptpdata's masks.
    torch_dropout_over_ptpdata: f64,
}

/// The wait policies compared: libgomp's default (spin 300,000 times at a barrier), a short
/// spin, and passive (sleep at once).
const WAITS: [&str; 4] = ["default", "spin-30k", "spin-3k", "passive"];

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

impl ThreadsBench {
    fn worker(&self, threads: usize) -> crate::Result<i32> {
        tch::set_num_threads(threads as i32);
        ptpdata_trainer::transformer::use_torch_dropout(self.torch_dropout);
        let (b, n_obs, horizon, od, ad) = (64usize, 16usize, 32usize, 9usize, 10usize);
        let cfg = DecoderConfig {
            layers: 4,
            width: 128,
            ..DecoderConfig::paper(ad, od, n_obs, horizon)
        };
        let mut tr = DecoderTrainer::new(
            cfg,
            TrainOptions {
                batch: b,
                steps: 1000,
                warmup: 10,
                ..TrainOptions::default()
            },
            tch::Device::Cpu,
        )?;
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut rand = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    (rng >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
                })
                .collect()
        };
        let mut batch = Batch::default();
        batch.size = b;
        batch.obs = vec![rand(b * n_obs * od)];
        batch.actions = rand(b * horizon * ad);
        batch.obs_is_pad = vec![0; b * n_obs];
        batch.action_is_pad = vec![0; b * horizon];
        batch.anchors = vec![(0, 0); b];
        let norm = Normalizer::from_min_max(&vec![-1.0; ad], &vec![1.0; ad]);
        let mut times = Vec::new();
        for k in 0..self.steps + 2 {
            let t = Instant::now();
            tr.train_step(&batch, &norm);
            if k >= 2 {
                times.push(t.elapsed().as_secs_f64());
            }
        }
        println!("{}", median(&mut times));
        Ok(0)
    }

    fn spawn_spin() -> crate::Result<Child> {
        let exe = std::env::current_exe()?;
        Ok(Command::new(exe)
            .args(["bench", "threads", "--spin"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?)
    }

    fn run_worker(&self, threads: usize, policy: &str) -> crate::Result<f64> {
        let exe = std::env::current_exe()?;
        let mut cmd = Command::new(exe);
        cmd.args([
            "bench",
            "threads",
            "--worker",
            &threads.to_string(),
            "--steps",
            &self.steps.to_string(),
        ]);
        let policy = match policy.strip_suffix("+torch-dropout") {
            Some(p) => {
                cmd.arg("--torch-dropout");
                p
            }
            None => policy,
        };
        // "default": libgomp's own (an empty value is ignored by libgomp and stops main's
        // re-execution); "spin-Nk": spin N thousand times at a barrier, then sleep
        match policy {
            "passive" => {
                cmd.env("OMP_WAIT_POLICY", "PASSIVE");
            }
            "default" => {
                cmd.env("OMP_WAIT_POLICY", "");
            }
            p => {
                let k: u64 = p
                    .trim_start_matches("spin-")
                    .trim_end_matches('k')
                    .parse()
                    .unwrap_or(10);
                cmd.env("OMP_WAIT_POLICY", "")
                    .env("GOMP_SPINCOUNT", (k * 1000).to_string());
            }
        }
        let out = cmd.output().context("cannot start a bench worker")?;
        crate::ensure!(
            out.status.success(),
            "bench worker failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout)
            .trim()
            .parse::<f64>()
            .context("bench worker printed no step time")
    }

    pub fn run(&self) -> crate::Result<i32> {
        if self.spin {
            let mut x = 0u64;
            loop {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        }
        if let Some(t) = self.worker {
            return self.worker(t);
        }
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let configs: Vec<(usize, &'static str, &'static str)> = [1usize, 2]
            .into_iter()
            .flat_map(|t| {
                WAITS.into_iter().flat_map(move |p| {
                    ["idle", "one busy process"]
                        .into_iter()
                        .map(move |l| (t, p, l))
                })
            })
            .chain(
                // the dropout masks: libtorch's bernoulli_ (the reference) vs ptpdata's, 1 thread
                [(1, "default+torch-dropout", "idle")],
            )
            .collect();
        let configs: Vec<_> = if self.dropout_only {
            configs
                .into_iter()
                .filter(|c| c.0 == 1 && c.1.starts_with("default") && c.2 == "idle")
                .collect()
        } else {
            configs
        };
        let mut times: Vec<Vec<f64>> = vec![Vec::new(); configs.len()];
        for round in 0..self.rounds.max(1) {
            for (i, &(t, p, l)) in configs.iter().enumerate() {
                eprintln!(
                    "bench threads: round {}/{}: {t} thread(s), {p} wait, {l} …",
                    round + 1,
                    self.rounds.max(1)
                );
                let mut spin = if l == "idle" {
                    None
                } else {
                    Some(Self::spawn_spin()?)
                };
                let r = self.run_worker(t, p);
                if let Some(s) = spin.as_mut() {
                    let _ = s.kill();
                    let _ = s.wait();
                }
                times[i].push(r?);
            }
        }
        let rows: Vec<Row> = configs
            .iter()
            .zip(times)
            .map(|(&(threads, wait_policy, load), mut v)| Row {
                threads,
                wait_policy,
                load,
                step_seconds: median(&mut v.clone()),
                rounds: {
                    v.sort_by(f64::total_cmp);
                    v
                },
            })
            .collect();
        let get = |t: usize, p: &str, l: &str| {
            rows.iter()
                .find(|r| r.threads == t && r.wait_policy == p && r.load == l)
                .map_or(f64::NAN, |r| r.step_seconds)
        };
        let rep = Report {
            cores,
            loaded_2_over_1: WAITS
                .into_iter()
                .map(|p| {
                    (
                        p,
                        get(2, p, "one busy process") / get(1, p, "one busy process"),
                    )
                })
                .collect(),
            idle_passive_over_default_2t: get(2, "passive", "idle") / get(2, "default", "idle"),
            torch_dropout_over_ptpdata: get(1, "default+torch-dropout", "idle")
                / get(1, "default", "idle"),
            rows,
        };
        if self.json {
            print_json(&rep)?;
        } else {
            println!("decoder training step (4 x 128, batch 64, n_obs 16, horizon 32), {cores} cores; median s/step:");
            println!(
                "{:>8} {:>9} {:>18} {:>10}",
                "threads", "wait", "load", "s/step"
            );
            for r in &rep.rows {
                println!(
                    "{:>8} {:>9} {:>18} {:>10.3}",
                    r.threads, r.wait_policy, r.load, r.step_seconds
                );
            }
            for (p, x) in rep.loaded_2_over_1.iter().filter(|r| r.1.is_finite()) {
                println!("beside a busy process, 2 threads / 1 thread with {p} wait: {x:.2}x");
            }
            if rep.idle_passive_over_default_2t.is_finite() {
                println!(
                    "idle, 2 threads, passive / default wait: {:.2}x",
                    rep.idle_passive_over_default_2t
                );
            }
            println!(
                "idle, 1 thread, libtorch's dropout / ptpdata's dropout masks: {:.2}x",
                rep.torch_dropout_over_ptpdata
            );
        }
        Ok(0)
    }
}
