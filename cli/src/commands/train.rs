//! `ptpdata train encoder|decoder|policy`: the paper's two stages and the end-to-end baseline.

use crate::choices::choices;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use ptpdata_cache_store::{cached_sampler, Access, CacheEntry};
use ptpdata_sampler::{
    select_episodes, Frames, ImageFrames, InMemoryFrames, Sampler, Selection, StackedFrames,
    WindowSpec,
};
use ptpdata_schemas::{FeatureKind, Store};
use ptpdata_trainer::models::{Backbone, EncoderConfig};
use ptpdata_trainer::policy::{ActionNorm, Normalizer};
use ptpdata_trainer::ptp::Ptp;
use ptpdata_trainer::train::{train_model, DecoderData, ImageModel, StepLog, TrainOptions};
use ptpdata_trainer::transformer::DecoderConfig;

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
    #[arg(long, value_parser = parse_hw)]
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
pub const OBS_NORMS: [&str; 5] = ["auto", "none", "maxabs", "hybrid", "minmax"];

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

fn parse_hw(s: &str) -> Result<[usize; 2], String> {
    let (h, w) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?} is not HxW"))?;
    Ok([
        h.parse().map_err(|e| format!("{s:?}: {e}"))?,
        w.parse().map_err(|e| format!("{s:?}: {e}"))?,
    ])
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

/// The store's default action feature.
pub fn action_key(store: &Store, given: &Option<String>) -> anyhow::Result<String> {
    match given {
        Some(a) => Ok(a.clone()),
        None => store
            .manifest()
            .features
            .iter()
            .find(|f| f.kind == FeatureKind::Action)
            .map(|f| f.name.clone())
            .context("the store has no action feature; name one with --action"),
    }
}

impl Common {
    fn spec(&self, n_obs: usize, horizon: usize) -> WindowSpec {
        let (n_obs, horizon) = (self.n_obs.unwrap_or(n_obs), self.horizon.unwrap_or(horizon));
        WindowSpec::training(n_obs, horizon, self.subsample)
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

    fn selections(&self) -> (Selection, Selection) {
        (
            Selection::Train {
                val_ratio: self.val_ratio,
                seed: self.seed,
            },
            Selection::Val {
                val_ratio: self.val_ratio,
                seed: self.seed,
            },
        )
    }

    fn device(&self) -> anyhow::Result<ptpdata_trainer::tch::Device> {
        let threads = self
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        ptpdata_trainer::tch::set_num_threads(threads as i32);
        Ok(ptpdata_cache_store::encoder::parse_device(&self.device)?)
    }

    /// Refuses to train over a run in `--out` unless `--resume` continues it or `--overwrite`
    /// replaces it (then its checkpoints, metrics and plot go first, so that nothing of the old
    /// run is mistaken for the new one's).
    fn check_out(&self) -> anyhow::Result<()> {
        if self.resume {
            return Ok(());
        }
        let ours = |n: &str| {
            n == "checkpoint"
                || n.starts_with("checkpoint-")
                || n == "metrics.csv"
                || n == "loss.png"
        };
        let found: Vec<PathBuf> = std::fs::read_dir(&self.out)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| ours(&e.file_name().to_string_lossy()))
            .map(|e| e.path())
            .collect();
        if found.is_empty() {
            return Ok(());
        }
        if !self.overwrite {
            let step = std::fs::read(self.out.join("checkpoint").join("train.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()));
            anyhow::bail!(
                "{} already holds a run ({}): pass --resume to continue it or --overwrite to train \
                 a new one in its place",
                self.out.display(),
                match step {
                    Some(s) => format!("checkpoint at step {s}"),
                    None => "metrics.csv or checkpoints".into(),
                }
            );
        }
        for p in found {
            let r = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            r.with_context(|| format!("--overwrite: cannot remove {}", p.display()))?;
        }
        Ok(())
    }

    /// Runs the loop with a progress bar, writes the plot, prints the report.
    fn train(
        &self,
        data: &DecoderData,
        cfg: DecoderConfig,
        image: Option<ImageModel>,
        ptp: Ptp,
        what: &str,
        color_jitter: bool,
    ) -> anyhow::Result<i32> {
        self.check_out()?;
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
            data,
            cfg,
            image,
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
        crate::plot::loss_plot(&self.out.join("metrics.csv"), &plot)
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

fn normalizer(store: &Store, action: &str, rule: ActionNorm) -> anyhow::Result<Normalizer> {
    let st = store.stats()?;
    let a = st
        .features
        .get(action)
        .with_context(|| format!("stats.json has no {action:?}"))?;
    Ok(Normalizer::from_stats(rule, &a.min, &a.max))
}

impl DecoderArgs {
    fn run(&self) -> anyhow::Result<i32> {
        let c = &self.common;
        let store = Store::open(&c.store)?;
        let action = action_key(&store, &c.action)?;
        let entry = CacheEntry::open(&store, &self.cache)?;
        let spec = c.spec(16, 32);
        let (tr, va) = c.selections();
        let train = cached_sampler(&store, &entry, spec, &action, &tr, Access::Mmap)?;
        let val = if c.val_ratio > 0.0 {
            Some(cached_sampler(
                &store,
                &entry,
                spec,
                &action,
                &va,
                Access::Mmap,
            )?)
        } else {
            None
        };
        let (dims, action_dim) = train.dims();
        let cfg = DecoderConfig {
            layers: c.layers,
            heads: c.heads,
            width: c.width,
            dropout: c.dropout,
            ..DecoderConfig::paper(action_dim, dims[0], spec.n_obs, spec.horizon)
        };
        let rule = match self.obs_norm.as_str() {
            "auto" if entry.manifest.encoder.kind == "identity" => "maxabs",
            "auto" => "none",
            m => m,
        };
        let obs_normalizer = match rule {
            "none" => None,
            r => Some(obs_normalizer(&entry, &store, r)?),
        };
        let data = DecoderData {
            train: &train,
            val: val.as_ref(),
            normalizer: normalizer(&store, &action, c.action_norm)?,
            obs_normalizer,
            action_key: action,
            cache_key: Some(entry.manifest.key.clone()),
            store_content_hash: store.manifest().content_hash.clone(),
        };
        c.train(&data, cfg, None, Ptp::Full, "stage 2", false)
    }
}

/// The observation normaliser `rule` (`maxabs`, `hybrid`, `minmax`) over every embedding of a
/// cache entry of `store`.
fn obs_normalizer(entry: &CacheEntry, store: &Store, rule: &str) -> anyhow::Result<Normalizer> {
    let (lo, hi) = obs_range(entry)?;
    Ok(match rule {
        "maxabs" => Normalizer::from_max_abs(&lo, &hi),
        "minmax" => Normalizer::from_range(&lo, &hi),
        "hybrid" => {
            // The entry's rows: the module's output (unchanged: an encoder's features), then
            // the appended store features by name.
            let spec = &entry.manifest.preprocessing.spec;
            let mut dims = vec![true; spec.output_dim.unwrap_or(0)];
            let mut feats = Vec::new();
            for name in &spec.append {
                let (_, f) = store.feature(name).ok_or_else(|| {
                    anyhow::anyhow!(
                        "cache entry {} appends feature {name:?}, which the store lacks",
                        entry.manifest.key
                    )
                })?;
                feats.push((name.clone(), f.elements()));
            }
            dims.extend(ptpdata_trainer::policy::quaternion_dims(&feats));
            anyhow::ensure!(
                dims.len() == lo.len(),
                "cache entry {}: its spec describes {} dimensions, its rows have {}",
                entry.manifest.key,
                dims.len(),
                lo.len()
            );
            Normalizer::hybrid(&lo, &hi, &dims)
        }
        other => anyhow::bail!("unknown observation normalisation {other:?}"),
    })
}

/// Per-dimension minima and maxima over every embedding of a cache entry.
fn obs_range(entry: &CacheEntry) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    use ptpdata_sampler::Frames;
    let frames = ptpdata_cache_store::CachedFrames::open(entry, Access::Mmap)?;
    let d = frames.embedding_dim();
    let (mut lo, mut hi) = (vec![f64::INFINITY; d], vec![f64::NEG_INFINITY; d]);
    let n = entry.manifest.frames;
    let mut buf = Vec::new();
    for start in (0..n).step_by(4096) {
        let rows: Vec<u64> = (start..(start + 4096).min(n)).collect();
        buf.resize(rows.len() * d, 0.0);
        frames.gather(0, &rows, &mut buf);
        for row in buf.chunks_exact(d) {
            for (k, &v) in row.iter().enumerate() {
                lo[k] = lo[k].min(f64::from(v));
                hi[k] = hi[k].max(f64::from(v));
            }
        }
    }
    anyhow::ensure!(n > 0, "cache entry {} has no frames", entry.manifest.key);
    Ok((lo, hi))
}

/// The image model of a store and the frames it samples from: the cameras (`uint8` in memory)
/// then the low-dim observations, then the action column last.
pub fn image_model(
    store: &Store,
    image_keys: Option<Vec<String>>,
    lowdim_keys: Option<Vec<String>>,
    backbone: Backbone,
    crop: Option<[usize; 2]>,
    feature_dim: usize,
    action: &str,
) -> anyhow::Result<(ImageModel, std::sync::Arc<dyn Frames>, Vec<usize>)> {
    let feats = &store.manifest().features;
    let image_keys = image_keys.unwrap_or_else(|| {
        feats
            .iter()
            .filter(|f| f.is_image())
            .map(|f| f.name.clone())
            .collect()
    });
    anyhow::ensure!(!image_keys.is_empty(), "the store has no image features");
    let lowdim_keys = lowdim_keys.unwrap_or_else(|| {
        feats
            .iter()
            .filter(|f| {
                // robomimic's `obs.*`, LeRobot's and the collectors' `observation.*` (not the
                // raw simulator `states`, nor the collectors' object pose: robomimic's and
                // Diffusion Policy's image configs observe the robot and the cameras only)
                !f.is_image()
                    && f.kind == FeatureKind::State
                    && (f.name.starts_with("obs.") || f.name.starts_with("observation."))
                    && f.name != ptpdata_sim::OBJECT_KEY
            })
            .map(|f| f.name.clone())
            .collect()
    });
    let shape = store
        .feature(&image_keys[0])
        .map(|(_, f)| f.shape.clone())
        .with_context(|| format!("no image feature {:?}", image_keys[0]))?;
    anyhow::ensure!(shape.len() == 3, "{} is not [H, W, C]", image_keys[0]);
    let crop = crop.unwrap_or([
        (shape[0] as f64 * 0.9).round() as usize,
        (shape[1] as f64 * 0.9).round() as usize,
    ]);
    let cams: std::sync::Arc<dyn Frames> =
        std::sync::Arc::new(ImageFrames::load(store, &image_keys)?);
    let mut cols = lowdim_keys.clone();
    cols.push(action.to_string());
    let low = InMemoryFrames::load(store, &cols)?;
    let lowdim_dims: Vec<usize> = (0..lowdim_keys.len()).map(|i| low.dim(i)).collect();
    let frames: std::sync::Arc<dyn Frames> =
        std::sync::Arc::new(StackedFrames::new(vec![cams, std::sync::Arc::new(low)]));
    // the low-dim observations are normalised to [-1, 1] from the store's statistics (DP)
    let stats = store.stats()?;
    let (mut lo, mut hi) = (Vec::new(), Vec::new());
    for k in &lowdim_keys {
        let f = stats
            .features
            .get(k)
            .with_context(|| format!("stats.json has no {k:?}"))?;
        lo.extend_from_slice(&f.min);
        hi.extend_from_slice(&f.max);
    }
    let norm = ptpdata_trainer::policy::Normalizer::from_min_max(&lo, &hi);
    let encoder = EncoderConfig {
        backbone,
        cameras: image_keys.len(),
        image: [shape[2], crop[0], crop[1]],
        keypoints: 32,
        feature_dim,
        lowdim_dim: lowdim_dims.iter().sum(),
        lowdim_scale: norm.scale,
        lowdim_offset: norm.offset,
        signed_images: true,
    };
    let obs_cols: Vec<usize> = (0..image_keys.len() + lowdim_keys.len()).collect();
    Ok((
        ImageModel {
            encoder,
            store_image: [shape[0], shape[1], shape[2]],
            image_keys,
            lowdim_keys,
            lowdim_dims,
        },
        frames,
        obs_cols,
    ))
}

impl ImageArgs {
    fn run(&self, n_obs: usize, horizon: usize, ptp: Ptp, what: &str) -> anyhow::Result<i32> {
        let c = &self.common;
        let store = Store::open(&c.store)?;
        let action = action_key(&store, &c.action)?;
        let spec = c.spec(n_obs, horizon);
        let (model, frames, obs_cols) = image_model(
            &store,
            self.image_keys.clone(),
            self.lowdim_keys.clone(),
            self.backbone,
            self.crop,
            self.feature_dim,
            &action,
        )?;
        let action_col = obs_cols.len();
        let (tr, va) = c.selections();
        let train = Sampler::new(
            spec,
            select_episodes(&store, &tr)?,
            frames.clone(),
            obs_cols.clone(),
            action_col,
        )?;
        let val = if c.val_ratio > 0.0 {
            Some(Sampler::new(
                spec,
                select_episodes(&store, &va)?,
                frames,
                obs_cols,
                action_col,
            )?)
        } else {
            None
        };
        let action_dim = train.dims().1;
        let cfg = DecoderConfig {
            layers: c.layers,
            heads: c.heads,
            width: c.width,
            dropout: c.dropout,
            ..DecoderConfig::paper(
                action_dim,
                model.encoder.output_dim(),
                spec.n_obs,
                spec.horizon,
            )
        };
        let data = DecoderData {
            train: &train,
            val: val.as_ref(),
            normalizer: normalizer(&store, &action, c.action_norm)?,
            obs_normalizer: None,
            action_key: action,
            cache_key: None,
            store_content_hash: store.manifest().content_hash.clone(),
        };
        let code = c.train(&data, cfg, Some(model), ptp, what, self.color_jitter)?;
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

/// End-to-end windows over a store (all cameras, `obs.*` low-dim), for `ptpdata bench train`.
pub fn image_sampler(
    store: &Store,
    spec: WindowSpec,
    backbone: Backbone,
) -> anyhow::Result<(ImageModel, Sampler)> {
    let action = action_key(store, &None)?;
    let (model, frames, obs_cols) = image_model(store, None, None, backbone, None, 64, &action)?;
    let n = obs_cols.len();
    let s = Sampler::new(
        spec,
        select_episodes(store, &Selection::All)?,
        frames,
        obs_cols,
        n,
    )?;
    Ok((model, s))
}
