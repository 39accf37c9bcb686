//! `ptpdata eval --task aloha-return|square-long --policy scripted|replay:STORE|RUN --episodes 50`:
//! closed-loop evaluation in MuJoCo; a trained stage-2 policy (`RUN`, with `--store`) acts through
//! the trainer's `Agent` (its cache entry's encoder, self-verified sampling).

use crate::choices::choices;
use ptpdata_sim::{NoiseMode, NutYaw};
use std::path::PathBuf;

use anyhow::Context;
use ptpdata_experiment::closed_loop;
use ptpdata_sim::aloha::AlohaEnv;
use ptpdata_sim::collect::Task;
use ptpdata_sim::eval::{evaluate, EvalOptions, EvalReport};
use ptpdata_sim::square::SquareEnv;
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::SampleOptions;

use crate::util::print_json;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task.
    #[arg(long, default_value = "aloha-return", value_parser = ["aloha-return", "square-long"])]
    pub task: String,
    /// The policy: `scripted` (the collector's, closed loop), `replay:STORE` (the recorded
    /// actions of a collected store, episode by episode, open loop; pass the store's seed), or a
    /// run directory of `ptpdata train decoder` (with --store: the store whose cache entry it was
    /// trained on).
    #[arg(long)]
    pub policy: String,
    /// The store a trained policy's cache entry (and so its encoder) belongs to.
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Episodes.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Seed of episode 0 (episode i uses seed + i).
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Steps per episode at most (default: the task's limit, 500).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Noise of the scripted policy (metres).
    #[arg(long, default_value_t = 0.03)]
    pub noise: f64,
    /// square-long's nut orientation at reset, fixed (ldp's) or random (default: what the
    /// store given with --store or replay: was collected with, else fixed).
    #[arg(long, value_parser = choices::<NutYaw>(NutYaw::NAMES))]
    pub nut_yaw: Option<NutYaw>,
    /// aloha-return's scripted noise, per-waypoint or per-step (default: as the store was
    /// collected, else per-waypoint).
    #[arg(long, value_parser = choices::<NoiseMode>(NoiseMode::NAMES))]
    pub noise_mode: Option<NoiseMode>,
    /// libtorch threads of a trained policy (default: all cores; 1 when evaluations run side by
    /// side).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Samples drawn per plan by a trained policy once it has executed actions (self-verification
    /// keeps the one whose predicted past matches them best).
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    /// Denoising steps per plan of a trained policy.
    #[arg(long, default_value_t = 100)]
    pub denoise_steps: usize,
    /// ddpm or ddim (a trained policy's sampler).
    #[arg(long, default_value = "ddpm", value_parser = choices::<SamplerKind>(SamplerKind::NAMES))]
    pub sampler: SamplerKind,
    /// Actions a trained policy executes per plan (ldp: 1, re-planning every step).
    #[arg(long, default_value_t = 1)]
    pub action_steps: usize,
    /// Where per-episode JSON, summary.json and rollout.png go.
    #[arg(long, default_value = "eval")]
    pub out: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    fn evaluate<E: Task + 'static>(&self) -> anyhow::Result<EvalReport> {
        let trained = self.policy != "scripted" && !self.policy.starts_with("replay:");
        let threads = crate::util::threads(self.threads);
        let opts = SampleOptions {
            samples: self.samples,
            action_steps: self.action_steps,
            steps: self.denoise_steps,
            kind: self.sampler,
            seed: self.seed,
        };
        let mut policy = closed_loop::policy::<E>(
            &self.policy,
            self.store.as_deref(),
            self.noise,
            opts,
            threads,
        )?;
        // Scripted and replayed policies need only the strip's camera; a trained one sees all.
        let cameras = if trained {
            E::CAMERAS
        } else {
            &E::CAMERAS[..1]
        };
        let mut env =
            E::open(cameras).with_context(|| format!("cannot set up the {} scene", E::NAME))?;
        env.set_scene(self.scene()?);
        let quiet = self.json;
        let opts = EvalOptions {
            episodes: self.episodes,
            seed: self.seed,
            max_steps: self.max_steps,
            out: self.out.clone(),
            strip_every: if E::FPS > 20.0 { 50 } else { 15 },
        };
        // The bar ingest and collect draw (only on a terminal: logs and scripts see no `\r`).
        let bar = crate::util::EpisodeBar::new(quiet, "eval");
        bar.set_length(self.episodes as u64);
        let rep = evaluate(
            &mut env,
            policy.as_mut(),
            &self.policy,
            &opts,
            &|done, ok| bar.set(done as u64, format!("{ok} successful")),
        );
        bar.finish();
        Ok(rep?)
    }

    pub fn run(&self) -> anyhow::Result<i32> {
        let rep = match self.task.as_str() {
            "square-long" => self.evaluate::<SquareEnv>()?,
            _ => self.evaluate::<AlohaEnv>()?,
        };
        if self.json {
            print_json(&rep)?;
        } else {
            println!(
                "{} / {}: success {}/{} = {:.1} % (95 % CI {:.1}–{:.1} %) in {:.1} s; per-episode results in {}, one rollout in {}",
                rep.task,
                rep.policy,
                rep.successes,
                rep.episodes,
                100.0 * rep.success_rate,
                100.0 * rep.ci95.0,
                100.0 * rep.ci95.1,
                rep.seconds,
                self.out.join("episodes.jsonl").display(),
                self.out.join("rollout.png").display()
            );
        }
        Ok(0)
    }
}

impl Args {
    /// The scene options: given ones, else the store's (`env.sim.scene`; a store collected
    /// before they were recorded: the first collector's random yaw and per-waypoint noise),
    /// else ldp's.
    fn scene(&self) -> anyhow::Result<ptpdata_sim::SceneOptions> {
        let store = self
            .store
            .clone()
            .or_else(|| self.policy.strip_prefix("replay:").map(PathBuf::from));
        let mut scene = match store {
            Some(p) => closed_loop::scene_of(&p)?,
            None => ptpdata_sim::SceneOptions::default(),
        };
        if let Some(y) = self.nut_yaw {
            scene.nut_yaw = y;
        }
        if let Some(n) = self.noise_mode {
            scene.noise = n;
        }
        Ok(scene)
    }
}
