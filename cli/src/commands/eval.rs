//! `ptpdata eval --task aloha-return --policy scripted|replay:STORE --episodes 50`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use ptpdata_sim::aloha::AlohaEnv;
use ptpdata_sim::eval::{evaluate, Policy, Replay, Scripted};

use crate::util::print_json;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task.
    #[arg(long, default_value = "aloha-return", value_parser = ["aloha-return"])]
    pub task: String,
    /// The policy: `scripted` (the collector's, closed loop) or `replay:STORE` (the recorded
    /// actions of a collected store, episode by episode, open loop; pass the store's seed).
    #[arg(long)]
    pub policy: String,
    /// Episodes.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Seed of episode 0 (episode i uses seed + i).
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Waypoint noise of the scripted policy (metres).
    #[arg(long, default_value_t = 0.03)]
    pub noise: f64,
    /// Samples per step for self-verified trained policies (not used by scripted/replay).
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    /// Where per-episode JSON, summary.json and rollout.png go.
    #[arg(long, default_value = "eval")]
    pub out: PathBuf,
    /// Print the summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let mut env = AlohaEnv::new(&["top"]).context("cannot set up the aloha-return scene")?;
        let mut policy: Box<dyn Policy> = if self.policy == "scripted" {
            Box::new(Scripted::new(self.noise))
        } else if let Some(store) = self.policy.strip_prefix("replay:") {
            let s = ptpdata_schemas::Store::open(std::path::Path::new(store))
                .with_context(|| format!("cannot open the store {store}"))?;
            let (ai, f) = s
                .feature("action")
                .with_context(|| format!("{store}: no feature \"action\" to replay"))?;
            let dim = f.elements();
            let mut eps = Vec::new();
            for k in 0..s.episodes().len() {
                let mut v = Vec::new();
                s.read_episode_values(k, &[ai])?[0].extend_f32(&mut v);
                eps.push(v.chunks(dim).map(|c| c.to_vec()).collect::<Vec<_>>());
            }
            if eps.is_empty() {
                bail!("{store}: no episodes to replay");
            }
            Box::new(Replay::new(eps))
        } else {
            bail!(
                "--policy {:?}: expected `scripted` or `replay:STORE` (trained policies need an image-input inference path the trainer does not have yet)",
                self.policy
            );
        };
        let quiet = self.json;
        let rep = evaluate(
            &mut env,
            policy.as_mut(),
            &self.policy,
            self.episodes,
            self.seed,
            &self.out,
            50,
            &|done, ok| {
                if !quiet {
                    eprint!("\reval: {done}/{} episodes, {ok} successful", self.episodes);
                }
            },
        )?;
        if !quiet {
            eprintln!();
        }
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
