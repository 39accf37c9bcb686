//! `ptpdata bench train`: one training step of the PTP decoder at history 16 on cached
//! embeddings, against the same decoder trained end to end with the image encoder in the loop,
//! on the same windows — step time and peak memory, each in its own child process (so that peak
//! RSS is that configuration's alone), in one run; and, as the side-by-side reference, PyTorch
//! eager on the same decoder and batch (`bench/train_reference.py`, embedded, run with the project
//! venv's Python and the ptpdata package's `TransformerForDiffusion`).

use clap::builder::TypedValueParser as _;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use crate::Context;
use ptpdata_cache_store::tch::{self, nn};
use ptpdata_cache_store::{build, cached_sampler, Access, BuildOptions, CacheEntry};
use ptpdata_sampler::{Batch, Order, Sampler, Selection, WindowSpec};
use ptpdata_schemas::Store;
use ptpdata_trainer::models::{Backbone, EncoderConfig, ObsEncoder};
use ptpdata_trainer::policy::Normalizer;
use ptpdata_trainer::train::{DecoderTrainer, TrainOptions};
use ptpdata_trainer::transformer::DecoderConfig;
use serde::{Deserialize, Serialize};

use crate::output::{human_bytes, print_json};

/// Arguments of `ptpdata bench train`.
#[derive(clap::Args, Debug)]
pub struct TrainBench {
    /// Frames of the generated store (two 84x84 cameras + low-dim).
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// Windows per step (the paper: 64).
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Timed steps per configuration (after one warm-up step); the median is reported.
    #[arg(long, default_value_t = 3)]
    pub steps: usize,
    /// Encoder trunk of the end-to-end run.
    #[arg(long, default_value = "resnet18", value_parser = clap::builder::PossibleValuesParser::new(Backbone::NAMES).try_map(|s| s.parse::<Backbone>()))]
    pub backbone: Backbone,
    /// libtorch threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Working directory.
    #[arg(long, default_value = ".cache/bench-cache")]
    pub dir: PathBuf,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
    /// Python with torch and the ptpdata package for the PyTorch eager reference (default:
    /// .venv/bin/python, made by scripts/setup.sh --dev); skipped, with a note, when it cannot run.
    #[arg(long, env = "PTPDATA_PYTHON", default_value = ".venv/bin/python")]
    pub python: PathBuf,
    /// Internal: run one configuration (`cached` or `end-to-end`) and print its step times.
    #[arg(long, hide = true)]
    pub worker: Option<String>,
    /// Internal: the cache key for the `cached` worker.
    #[arg(long, hide = true)]
    pub key: Option<String>,
}

#[derive(Serialize, Deserialize)]
struct WorkerOut {
    step_seconds: Vec<f64>,
    loss: f64,
}

#[derive(Serialize)]
struct Side {
    median_step_seconds: f64,
    steps_per_s: f64,
    peak_rss_bytes: u64,
    loss: f64,
}

#[derive(Serialize)]
struct Results {
    n_obs: usize,
    horizon: usize,
    batch: usize,
    threads: usize,
    decoder: &'static str,
    encoder: String,
    cached: Side,
    end_to_end: Side,
    speedup: f64,
    memory_ratio: f64,
    /// PyTorch eager, same decoder and batch (none when the venv's Python could not run it).
    pytorch_eager: Option<Side>,
    /// PyTorch's step time over ptpdata's cached step (above 1: ptpdata is faster).
    pytorch_over_ptpdata: Option<f64>,
    /// Why there is no PyTorch figure.
    #[serde(skip_serializing_if = "Option::is_none")]
    pytorch_note: Option<String>,
}

/// The PyTorch eager reference (see the module docs).
const TRAIN_REFERENCE: &str = include_str!("../train_reference.py");

fn median_side(w: &WorkerOut, peak_rss_bytes: u64) -> Side {
    let mut t = w.step_seconds.clone();
    t.sort_by(f64::total_cmp);
    let med = t.get(t.len() / 2).copied().unwrap_or(f64::NAN);
    Side {
        median_step_seconds: med,
        steps_per_s: 1.0 / med,
        peak_rss_bytes,
        loss: w.loss,
    }
}

const SPEC: WindowSpec = WindowSpec::PTP_LONG;

fn decoder_config(obs_dim: usize, action_dim: usize) -> DecoderConfig {
    DecoderConfig::paper(action_dim, obs_dim, SPEC.n_obs, SPEC.horizon)
}

fn encoder_config(backbone: Backbone) -> EncoderConfig {
    EncoderConfig {
        backbone,
        ..EncoderConfig::paper(2, 9)
    }
}

impl TrainBench {
    fn threads(&self) -> usize {
        self.threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    }

    /// Times `steps + 1` steps of `tr` on the first windows of the seeded order.
    fn time_steps(
        &self,
        tr: &mut DecoderTrainer,
        s: &Sampler,
        store: &Store,
    ) -> crate::Result<WorkerOut> {
        let st = store.stats()?;
        let a = &st.features["actions"];
        let norm = Normalizer::from_min_max(&a.min, &a.max);
        let order = Order {
            batch_size: self.batch,
            seed: Some(7),
            rank: 0,
            world_size: 1,
            drop_last: true,
        };
        let ids = order.epoch(s.len(), 0);
        crate::ensure!(
            ids.len() >= self.batch,
            "the store has fewer windows than one batch"
        );
        let mut batch = Batch::default();
        let mut times = Vec::new();
        let mut loss = 0.0;
        for k in 0..=self.steps {
            let chunk = &ids[(k * self.batch) % (ids.len() - self.batch + 1)..][..self.batch];
            let t = Instant::now();
            s.fill_batch(chunk, &mut batch);
            let (l, _, _) = tr.train_step(&batch, &norm);
            if k > 0 {
                times.push(t.elapsed().as_secs_f64());
            }
            loss = l;
        }
        Ok(WorkerOut {
            step_seconds: times,
            loss,
        })
    }

    fn worker(&self, which: &str) -> crate::Result<i32> {
        tch::set_num_threads(self.threads() as i32);
        let store = Store::open(&self.dir.join("store"))?;
        let opts = TrainOptions {
            batch: self.batch,
            steps: 1000,
            warmup: 10,
            ..TrainOptions::default()
        };
        let out = match which {
            "cached" => {
                let entry = CacheEntry::open(&store, self.key.as_deref().context("--key")?)?;
                let s = cached_sampler(
                    &store,
                    &entry,
                    SPEC,
                    "actions",
                    &Selection::All,
                    Access::Mmap,
                )?;
                let (dims, ad) = s.dims();
                let mut tr =
                    DecoderTrainer::new(decoder_config(dims[0], ad), opts, tch::Device::Cpu)?;
                self.time_steps(&mut tr, &s, &store)?
            }
            "end-to-end" => {
                // the same encoder as the cache's (2 cameras, 76x76, 64-d, + 9 low-dim)
                let inputs = ptpdata_trainer::setup::ImageInputs {
                    image_keys: None,
                    lowdim_keys: None,
                    skip: &[ptpdata_sim::OBJECT_KEY],
                    backbone: self.backbone,
                    crop: None,
                    feature_dim: 64,
                };
                let (model, s) = ptpdata_trainer::setup::image_sampler(&store, SPEC, &inputs)?;
                let ad = s.dims().1;
                let cfg = decoder_config(model.encoder.output_dim(), ad);
                let mut tr =
                    DecoderTrainer::with_encoder(cfg, Some(model), opts, tch::Device::Cpu)?;
                self.time_steps(&mut tr, &s, &store)?
            }
            other => crate::bail!("unknown worker {other:?}"),
        };
        print_json(&out)?;
        Ok(0)
    }

    pub fn run(&self) -> crate::Result<i32> {
        if let Some(w) = &self.worker {
            return self.worker(w);
        }
        let threads = self.threads();
        tch::set_num_threads(threads as i32);
        let store = crate::cache::bench_store(&self.dir, self.frames)?;
        // the cache of the same encoder that the end-to-end run trains (random weights: the
        // step cost does not depend on them)
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let enc = ObsEncoder::new(&vs.root(), encoder_config(self.backbone));
        let ckpt = self.dir.join("train-bench-encoder.pt");
        enc.trace(&vs)?.save(&ckpt)?;
        let spec = crate::cache::paper_spec(Some(137), true);
        let mut e = ptpdata_cache_store::open_encoder(
            ckpt.to_str().context("non-UTF-8 path")?,
            Some(spec),
            tch::Device::Cpu,
            &[],
        )?;
        eprintln!(
            "encoding the store once ({} frames) …",
            store.manifest().num_frames
        );
        let r = build(
            &store,
            e.as_mut(),
            &BuildOptions {
                threads,
                ..BuildOptions::default()
            },
            &mut |_| {},
        )?;
        let exe = std::env::current_exe()?;
        let side = |which: &str| -> crate::Result<Side> {
            eprintln!(
                "{which}: {} timed steps at batch {} …",
                self.steps, self.batch
            );
            let mut cmd = Command::new(&exe);
            cmd.args(["bench", "train", "--worker", which, "--key", &r.key])
                .arg("--dir")
                .arg(&self.dir)
                .args([
                    "--batch",
                    &self.batch.to_string(),
                    "--steps",
                    &self.steps.to_string(),
                ])
                .args(["--threads", &threads.to_string(), "--backbone"])
                .arg(
                    format!("{:?}", self.backbone)
                        .to_lowercase()
                        .replace("smallcnn", "small-cnn"),
                );
            let (run, out) = crate::process::timed(&mut cmd)?;
            let w: WorkerOut =
                serde_json::from_str(&out).with_context(|| format!("worker output: {out}"))?;
            Ok(median_side(&w, run.peak_rss_bytes))
        };
        let cached = side("cached")?;
        let end_to_end = side("end-to-end")?;
        let pytorch = || -> crate::Result<Side> {
            crate::ensure!(
                self.python.exists(),
                "{} not found: run scripts/setup.sh --dev (it installs PyTorch into .venv) or pass --python",
                self.python.display()
            );
            eprintln!(
                "pytorch eager: {} timed steps at batch {} …",
                self.steps, self.batch
            );
            let script = self.dir.join("train_reference.py");
            std::fs::write(&script, TRAIN_REFERENCE)
                .with_context(|| format!("cannot write {}", script.display()))?;
            let mut cmd = Command::new(&self.python);
            cmd.arg(&script)
                .arg(self.dir.join("store"))
                .args([
                    r.key.as_str(),
                    &self.batch.to_string(),
                    &self.steps.to_string(),
                    &threads.to_string(),
                ])
                .env("OMP_NUM_THREADS", threads.to_string());
            let (run, out) = crate::process::timed(&mut cmd)?;
            let line = out.lines().last().unwrap_or("");
            let w: WorkerOut = serde_json::from_str(line)
                .with_context(|| format!("pytorch reference output: {out}"))?;
            Ok(median_side(&w, run.peak_rss_bytes))
        };
        let (pytorch_eager, pytorch_note) = match pytorch() {
            Ok(s) => (Some(s), None),
            Err(e) => (None, Some(format!("{e:#}"))),
        };
        let res = Results {
            n_obs: SPEC.n_obs,
            horizon: SPEC.horizon,
            batch: self.batch,
            threads,
            decoder: "8 layers, 4 heads, width 256, dropout 0.3 (paper)",
            encoder: format!(
                "{:?} x 2 cameras, 76x76 crops, 64-d each + 9 low-dim = 137-d",
                self.backbone
            ),
            speedup: end_to_end.median_step_seconds / cached.median_step_seconds,
            memory_ratio: end_to_end.peak_rss_bytes as f64 / cached.peak_rss_bytes as f64,
            pytorch_over_ptpdata: pytorch_eager
                .as_ref()
                .map(|p| p.median_step_seconds / cached.median_step_seconds),
            cached,
            end_to_end,
            pytorch_eager,
            pytorch_note,
        };
        if self.json {
            print_json(&res)?;
        } else {
            println!(
                "training step at n_obs {} / horizon {}, batch {}, {} threads; decoder {}; encoder {}",
                res.n_obs, res.horizon, res.batch, res.threads, res.decoder, res.encoder
            );
            let mut rows = vec![
                ("decoder on cached embeddings", &res.cached),
                ("end to end (encoder in the loop)", &res.end_to_end),
            ];
            if let Some(p) = &res.pytorch_eager {
                rows.push(("PyTorch eager, same decoder + batch", p));
            }
            for (name, s) in rows {
                println!(
                    "  {name:<34} {:>9.3} s/step  ({:>7.2} steps/s)  peak RSS {:>10}",
                    s.median_step_seconds,
                    s.steps_per_s,
                    human_bytes(s.peak_rss_bytes)
                );
            }
            println!("  speed-up per step {:.1}x (target >= 50x); peak memory {:.1}x lower (target >= 10x)", res.speedup, res.memory_ratio);
            match (res.pytorch_over_ptpdata, &res.pytorch_note) {
                (Some(r), _) => println!(
                    "  PyTorch eager step / ptpdata's: {r:.2} (target >= 1: at least as fast)"
                ),
                (None, Some(n)) => println!("  PyTorch eager reference not run: {n}"),
                _ => {}
            }
        }
        Ok(0)
    }
}
