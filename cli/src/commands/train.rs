//! `ptpdata train encoder|decoder|policy`: the paper's two stages and the end-to-end baseline.

use crate::choices::choices;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use ptpdata_sampler::WindowSpec;
use ptpdata_schemas::Store;
use ptpdata_trainer::models::Backbone;
use ptpdata_trainer::policy::ActionNorm;
use ptpdata_trainer::ptp::Ptp;
use ptpdata_trainer::setup::{ImageInputs, Prepared, Recipe};
use ptpdata_trainer::train::{train_model, StepLog, TrainOptions};

use crate::util::print_json;

/// `ptpdata train …`.
#[derive(clap::Subcommand, Debug)]
pub enum TrainCommand {
    /// Stage 1: a short-context policy trained end to end on images; its encoder is exported as
    /// TorchScript (RUN/checkpoint/encoder.pt + encoder.json) for `ptpdata cache --encoder`.
    ///
    /// Example: ptpdata train encoder stores/square --n-obs 2 --horizon 16 --out runs/stage1
    Encoder(ImageArgs),
    /// Stage 2: the long-context PTP decoder on cached embeddings (`ptpdata cache` first).
    ///
    /// Example: ptpdata train decoder stores/square --cache 3fa4 --n-obs 16 --horizon 32 --ptp full
    Decoder(DecoderArgs),
    /// The long-context policy with the image encoder in the loop (needs --end-to-end): the
    /// baseline that caching replaces.
    ///
    /// Example: ptpdata train policy stores/square --n-obs 16 --horizon 32 --end-to-end
    Policy(PolicyArgs),
}

/// `--ptp`'s parser: `none`, `full` or a number (clap's possible-values list would name only the
/// first two).
fn parse_ptp(s: &str) -> Result<Ptp, String> {
    s.parse()
}

/// Options every run shares.
#[derive(clap::Args, Debug, Clone)]
pub struct Common {
    /// The store directory.
    pub store: PathBuf,
    /// Run directory: checkpoint/, metrics.csv, loss.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Observation history length.
    #[arg(long)]
    pub n_obs: Option<usize>,
    /// Action tokens per window.
    #[arg(long)]
    pub horizon: Option<usize>,
    /// History stride (ldp's subsample): the n_obs observations and the past actions lie this
    /// many steps apart, ending at the current step, so the history spans (n_obs - 1) * subsample
    /// + 1 steps; the future stays dense. Recorded in the checkpoint; eval and predict follow it.
    #[arg(long, default_value_t = 1)]
    pub subsample: usize,
    /// Loss tokens: none (a_t and the future: no past-token prediction), full (every past token
    /// too: PTP), or a number K (the K past tokens nearest a_t, then a_t and the future).
    /// Default: full for a decoder, none for an encoder.
    #[arg(long, value_name = "none|full|K", value_parser = parse_ptp)]
    pub ptp: Option<Ptp>,
    /// Optimisation steps.
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Windows per step.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Peak learning rate (AdamW, cosine schedule).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// Warm-up steps (default: min(1000, steps / 10)).
    #[arg(long)]
    pub warmup: Option<u64>,
    /// Fraction of episodes held out for the validation loss.
    #[arg(long, default_value_t = 0.1)]
    pub val_ratio: f64,
    /// Validation loss every N steps.
    #[arg(long, default_value_t = 100)]
    pub val_every: u64,
    /// Checkpoint every N steps (and at the end).
    #[arg(long, default_value_t = 500)]
    pub ckpt_every: u64,
    /// Also keep a copy of the checkpoint at these steps as RUN/checkpoint-STEP/ (an
    /// under-trained policy of this very run; comma-separated).
    #[arg(long, value_delimiter = ',')]
    pub keep_checkpoint_at: Vec<u64>,
    /// Stop once the run has trained this many seconds (summed over resumes), checkpointing
    /// there: a budget in wall time, as the end-to-end baseline gets the time that stage 1, the
    /// cache and stage 2 took. The learning-rate schedule still spans --steps.
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// Keep a copy of the checkpoint at the lowest validation loss so far as
    /// RUN/checkpoint-best/ (chosen on the --val-ratio held-out episodes, never on evaluation
    /// seeds), for a run whose validation loss turns up before its last step.
    #[arg(long)]
    pub keep_best: bool,
    /// Seed of initialisation, windows, noise and dropout.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Continue the run in --out from its last checkpoint (bit-identical to not stopping).
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Train a new run in --out where one already is (its checkpoints, metrics and plot are
    /// removed first). Without this or --resume an existing run is refused, not trained over.
    #[arg(long)]
    pub overwrite: bool,
    /// Action feature (default: the store's first action feature).
    #[arg(long)]
    pub action: Option<String>,
    /// Decoder layers.
    #[arg(long, default_value_t = 8)]
    pub layers: usize,
    /// Attention heads.
    #[arg(long, default_value_t = 4)]
    pub heads: usize,
    /// Model width.
    #[arg(long, default_value_t = 256)]
    pub width: usize,
    /// Attention / residual dropout.
    #[arg(long, default_value_t = 0.3)]
    pub dropout: f64,
    /// Action normalisation: dp (Diffusion Policy's: absolute pose actions — position 3, rotation
    /// 6D 6, gripper 1 per arm — scale only the positions to [-1, 1]; other layouts min-max; a
    /// constant dimension maps to 0) or minmax (every dimension to [-1, 1]).
    #[arg(long, default_value = "dp", value_parser = choices::<ActionNorm>(ActionNorm::NAMES))]
    pub action_norm: ActionNorm,
    /// Clip the global gradient norm at this value (default: no clipping, as ldp).
    #[arg(long)]
    pub clip_grad: Option<f64>,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// libtorch threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the final report as JSON.
    #[arg(long)]
    pub json: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Image-model options.
#[derive(clap::Args, Debug)]
pub struct ImageArgs {
    #[command(flatten)]
    common: Common,
    /// Camera features (default: every image feature).
    #[arg(long, value_delimiter = ',')]
    image_keys: Option<Vec<String>>,
    /// Low-dim observations concatenated after the camera features (default: every `obs.*` or `observation.*`
    /// low-dim feature).
    #[arg(long, value_delimiter = ',')]
    lowdim_keys: Option<Vec<String>>,
    /// Encoder trunk: resnet18 (the paper's) or small-cnn (minutes on a CPU).
    #[arg(long, default_value = "resnet18", value_parser = choices::<Backbone>(Backbone::NAMES))]
    backbone: Backbone,
    /// Random crop at training, centre crop at eval (default: 90 % of the image, 84 → 76).
    #[arg(long, value_parser = crate::choices::parse_hw)]
    crop: Option<[usize; 2]>,
    /// Feature per camera.
    #[arg(long, default_value_t = 64)]
    feature_dim: usize,
    /// ldp's colour jitter on the training images (brightness 0.2, contrast and saturation
    /// 0.8–1.2, hue 0.05, one draw per window and camera): true or false.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    color_jitter: bool,
}

/// `train decoder` options.
#[derive(clap::Args, Debug)]
pub struct DecoderArgs {
    #[command(flatten)]
    common: Common,
    /// Cache entry (key or prefix; `ptpdata cache list`).
    #[arg(long)]
    cache: String,
    /// Observation normalisation, over every row of the entry: auto (maxabs for an identity
    /// cache — low-dim observations, as Diffusion Policy's low-dim workspaces scale them —
    /// none for an encoder's embeddings, which ldp uses as they are); maxabs (one global
    /// 1/max|x| for all dimensions, no offset: DP's low-dim `normalizer_from_stat`); hybrid
    /// (range to [-1, 1] for positions, quaternions unchanged, told apart by the feature names
    /// the entry records: DP's and ldp's image workspaces); minmax (every dimension to [-1, 1]
    /// by its own range — a dimension with a small range, a carried object's tilt, gets a large
    /// scale); none.
    #[arg(long, default_value = "auto", value_parser = clap::builder::PossibleValuesParser::new(OBS_NORMS))]
    obs_norm: String,
}

/// The observation normalisation rules `--obs-norm` takes (`train decoder`, `experiment`).
pub use ptpdata_trainer::setup::OBS_NORMS;

/// `train policy` options.
#[derive(clap::Args, Debug)]
pub struct PolicyArgs {
    #[command(flatten)]
    image: ImageArgs,
    /// Train the encoder in the loop (the only mode `train policy` has; stage 2 on a cache is
    /// `train decoder`).
    #[arg(long, required = true)]
    end_to_end: bool,
}

impl TrainCommand {
    pub fn run(self) -> anyhow::Result<i32> {
        match self {
            TrainCommand::Encoder(a) => a.run(2, 16, Ptp::None, "stage 1"),
            TrainCommand::Policy(a) => a.image.run(16, 32, Ptp::Full, "end-to-end"),
            TrainCommand::Decoder(a) => a.run(),
        }
    }
}

impl Common {
    /// The data and model options of this run, with the command's window defaults.
    fn recipe(&self, n_obs: usize, horizon: usize) -> Recipe {
        let (n_obs, horizon) = (self.n_obs.unwrap_or(n_obs), self.horizon.unwrap_or(horizon));
        Recipe {
            spec: WindowSpec::training(n_obs, horizon, self.subsample),
            val_ratio: self.val_ratio,
            seed: self.seed,
            action: self.action.clone(),
            action_norm: self.action_norm,
            layers: self.layers,
            heads: self.heads,
            width: self.width,
            dropout: self.dropout,
        }
    }

    fn options(&self, ptp: Ptp) -> TrainOptions {
        TrainOptions {
            ptp: self.ptp.unwrap_or(ptp),
            batch: self.batch,
            steps: self.steps,
            lr: self.lr,
            warmup: self.warmup.unwrap_or((self.steps / 10).min(1000)),
            val_every: self.val_every,
            ckpt_every: self.ckpt_every,
            seed: self.seed,
            grad_clip: self.clip_grad,
            keep_at: self.keep_checkpoint_at.clone(),
            time_limit: self.time_limit,
            keep_best: self.keep_best,
            ..TrainOptions::default()
        }
    }

    fn device(&self) -> anyhow::Result<ptpdata_trainer::tch::Device> {
        let threads = crate::util::threads(self.threads);
        ptpdata_trainer::tch::set_num_threads(threads as i32);
        Ok(ptpdata_cache_store::encoder::parse_device(&self.device)?)
    }

    /// Runs the loop with a progress bar, writes the plot, prints the report.
    fn train(
        &self,
        prepared: &Prepared,
        ptp: Ptp,
        what: &str,
        color_jitter: bool,
    ) -> anyhow::Result<i32> {
        ptpdata_trainer::setup::claim_run_dir(&self.out, self.resume, self.overwrite)?;
        let device = self.device()?;
        let mut opts = self.options(ptp);
        opts.color_jitter = color_jitter;
        let bar = if self.quiet || self.json {
            ProgressBar::hidden()
        } else {
            let b = ProgressBar::new(opts.steps);
            b.set_style(
                ProgressStyle::with_template(
                    "{prefix} [{bar:30}] {pos}/{len} {msg} {elapsed_precise} ETA {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            b.set_prefix(what.to_string());
            b
        };
        let mut last_val = None;
        let report = train_model(
            &prepared.data(),
            prepared.config.clone(),
            prepared.image.clone(),
            opts,
            device,
            &self.out,
            self.resume,
            &mut |s: &StepLog| {
                if s.val_loss.is_some() {
                    last_val = s.val_loss;
                }
                bar.set_position(s.step);
                bar.set_message(format!(
                    "loss {:.4}{} {:.2} steps/s",
                    s.loss,
                    last_val.map(|v| format!(" val {v:.4}")).unwrap_or_default(),
                    s.steps_per_s
                ));
            },
        );
        bar.finish_and_clear();
        let report = report.with_context(|| format!("training into {}", self.out.display()))?;
        let plot = self.out.join("loss.png");
        ptpdata_experiment::plot::loss_plot(&self.out.join("metrics.csv"), &plot)
            .with_context(|| format!("cannot draw {}", plot.display()))?;
        if self.json {
            print_json(&report)?;
        } else {
            println!(
                "{what}: {} steps ({} resumed{}) in {:.1} s, loss {:.4}{}; checkpoint {}, metrics {}, plot {}",
                report.step,
                report.resumed_from,
                if report.stopped_by_time_limit {
                    format!(
                        ", stopped at the time limit after {:.0} s of training",
                        report.train_seconds
                    )
                } else {
                    String::new()
                },
                report.seconds,
                report.last_loss,
                report
                    .last_val_loss
                    .map(|v| format!(", val {v:.4}"))
                    .unwrap_or_default(),
                self.out.join("checkpoint").display(),
                self.out.join("metrics.csv").display(),
                plot.display()
            );
        }
        Ok(0)
    }
}

impl DecoderArgs {
    fn run(&self) -> anyhow::Result<i32> {
        let c = &self.common;
        let store = Store::open(&c.store)?;
        let prepared = c
            .recipe(16, 32)
            .decoder(&store, &self.cache, &self.obs_norm)?;
        c.train(&prepared, Ptp::Full, "stage 2", false)
    }
}

impl ImageArgs {
    fn run(&self, n_obs: usize, horizon: usize, ptp: Ptp, what: &str) -> anyhow::Result<i32> {
        let c = &self.common;
        let store = Store::open(&c.store)?;
        let inputs = ImageInputs {
            image_keys: self.image_keys.clone(),
            lowdim_keys: self.lowdim_keys.clone(),
            skip: &[ptpdata_sim::OBJECT_KEY],
            backbone: self.backbone,
            crop: self.crop,
            feature_dim: self.feature_dim,
        };
        let prepared = c.recipe(n_obs, horizon).image(&store, &inputs)?;
        let code = c.train(&prepared, ptp, what, self.color_jitter)?;
        if what == "stage 1" && !c.json {
            eprintln!(
                "encode the store with it: ptpdata cache --encoder {} {}",
                c.out.join("checkpoint/encoder.pt").display(),
                c.store.display()
            );
        }
        Ok(code)
    }
}
