//! `ptpdata predict RUN --store STORE --episode E --t T`: self-verified inference at one step of a
//! recorded episode — the observation history from the policy's cache, the executed past from
//! the store's actions — next to the action that was really taken.
//! The prediction itself is the trainer's ([`ptpdata_trainer::predict`]); this module parses the
//! arguments and prints it.

use crate::choices::choices;
use std::path::PathBuf;

use anyhow::Context;
use ptpdata_schemas::Store;
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::{Policy, SampleOptions};
use ptpdata_trainer::predict::predict_at;

use crate::util::print_json;

/// Arguments of `ptpdata predict`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Run directory (or its checkpoint/) of `ptpdata train decoder` (or of `train policy
    /// --end-to-end`, whose observations come from the store's cache of its own encoder export).
    pub run: PathBuf,
    /// The store the policy's cache belongs to.
    #[arg(long)]
    pub store: PathBuf,
    /// Read the observations from this cache entry of STORE instead (default: the policy's own
    /// cache key; for an end-to-end policy, the entry built from its encoder_ema.pt). Its
    /// embedding width must be the policy's observation width.
    #[arg(long, value_name = "KEY")]
    pub cache: Option<String>,
    /// Episode index.
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// Step inside the episode.
    #[arg(long, default_value_t = 20)]
    pub t: i64,
    /// Samples drawn in one batch once the executed past is known.
    #[arg(long, default_value_t = 8)]
    pub samples: usize,
    /// Actions returned.
    #[arg(long, default_value_t = 1)]
    pub action_steps: usize,
    /// Denoising steps.
    #[arg(long, default_value_t = 100)]
    pub steps: usize,
    /// ddpm or ddim.
    #[arg(long, default_value = "ddpm", value_parser = choices::<SamplerKind>(SamplerKind::NAMES))]
    pub sampler: SamplerKind,
    /// Seed of the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
    /// Also write what another implementation of the policy (the Python package's
    /// `ptpdata.torch.load_policy`) is checked against, as JSON: the observation history, the
    /// executed past, every sample drawn with the verification scores and choice, and the
    /// denoiser's output on fixed inputs at the first and last diffusion steps.
    #[arg(long, value_name = "FILE")]
    pub dump: Option<PathBuf>,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        ptpdata_trainer::tch::set_num_threads(crate::util::threads(None) as i32);
        let policy = Policy::load(&self.run, ptpdata_trainer::tch::Device::Cpu)?;
        let store = Store::open(&self.store)?;
        let opts = SampleOptions {
            samples: self.samples,
            action_steps: self.action_steps,
            steps: self.steps,
            kind: self.sampler,
            seed: self.seed,
        };
        let (out, dump) = predict_at(
            &policy,
            &self.run,
            &store,
            self.cache.as_deref(),
            (self.episode, self.t),
            &opts,
            self.dump.is_some(),
        )?;
        if let (Some(path), Some(dump)) = (&self.dump, dump) {
            let f = std::fs::File::create(path)
                .with_context(|| format!("cannot write {}", path.display()))?;
            serde_json::to_writer(std::io::BufWriter::new(f), &dump)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        if self.json {
            print_json(&out)?;
        } else {
            println!(
                "episode {} t {}: {} samples, chose {} (verification MSE {:.4}; all: {})",
                out.episode,
                out.t,
                out.prediction.samples,
                out.prediction.chosen,
                out.prediction
                    .scores
                    .get(out.prediction.chosen)
                    .copied()
                    .unwrap_or(0.0),
                out.prediction
                    .scores
                    .iter()
                    .map(|s| format!("{s:.4}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            for (k, (a, r)) in out.prediction.actions.iter().zip(&out.recorded).enumerate() {
                let f = |v: &[f32]| {
                    v.iter()
                        .map(|x| format!("{x:+.3}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                println!(
                    "  t+{k}: predicted [{}]\n        recorded  [{}]",
                    f(a),
                    f(r)
                );
            }
        }
        Ok(0)
    }
}
