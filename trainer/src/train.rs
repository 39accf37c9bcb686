//! Stage 2: the PTP decoder trained on cached embeddings.
//!
//! Everything that makes a step is a function of `(seed, step)`: the windows come from the
//! seeded epoch order (step `s` is batch `s mod batches_per_epoch` of epoch
//! `s / batches_per_epoch`), and libtorch's generator is re-seeded from `(seed, step)` before the
//! step draws its noise, time steps and dropout masks. So a checkpoint needs only the weights,
//! the optimiser moments, the EMA weights and the step number to resume exactly — provided the
//! CPU kernels are deterministic: MKL inside libtorch picks GEMM code paths by buffer alignment
//! unless `MKL_CBWR=AUTO,STRICT` is in the environment before libtorch starts (the `ptpdata`
//! binary and `.cargo/config.toml` set it).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use ptpdata_sampler::{Batch, Order, Sampler};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::diffusion::Schedule;
use crate::models::{EncoderConfig, ObsEncoder};
use crate::optim::{cosine_lr, AdamW, Ema, Group};
use crate::policy::{Normalizer, PolicyConfig, CONFIG, WEIGHTS};
use crate::ptp::Ptp;
use crate::transformer::{Decoder, DecoderConfig};
use crate::{Error, Result};

/// Hyper-parameters (defaults: REFERENCE §2).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Loss tokens.
    pub ptp: Ptp,
    /// Windows per step.
    pub batch: usize,
    /// Optimisation steps.
    pub steps: u64,
    /// Peak learning rate.
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup: u64,
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// AdamW betas.
    pub betas: (f64, f64),
    /// Global gradient-norm clip (None: no clipping, as ldp's workspace).
    #[serde(default)]
    pub grad_clip: Option<f64>,
    /// ldp's colour jitter on the training images of image models (brightness 0.2, contrast,
    /// saturation 0.8–1.2, hue 0.05; one draw per window and camera).
    #[serde(default)]
    pub color_jitter: bool,
    /// EMA power.
    pub ema_power: f64,
    /// EMA maximum decay.
    pub ema_max: f64,
    /// Diffusion training steps.
    pub diffusion_steps: usize,
    /// Validation every N steps (0: never).
    pub val_every: u64,
    /// Batches per validation.
    pub val_batches: usize,
    /// Checkpoint every N steps (and at the end).
    pub ckpt_every: u64,
    /// Seed of everything.
    pub seed: u64,
    /// Steps at which a copy of the checkpoint is kept as `RUN/checkpoint-STEP/` (an
    /// under-trained policy of the same run, same schedule).
    #[serde(default)]
    pub keep_at: Vec<u64>,
    /// Stop once the run's training time, summed over resumes (each checkpoint records it),
    /// reaches this many seconds, with a checkpoint there: the end-to-end baseline trained for
    /// the wall time of stage 1 + cache + stage 2. The learning-rate schedule still spans
    /// `steps`, so set `steps` to what fits (a stop by time is reported).
    #[serde(default)]
    pub time_limit: Option<f64>,
    /// Keep a copy of the checkpoint at the lowest validation loss so far as
    /// `RUN/checkpoint-best/` (chosen on the run's held-out episodes, never on evaluation seeds):
    /// for a run whose validation loss turns up before its last step.
    #[serde(default)]
    pub keep_best: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            ptp: Ptp::Full,
            batch: 64,
            steps: 1000,
            lr: 1e-4,
            warmup: 1000,
            weight_decay: 1e-3,
            betas: (0.9, 0.95),
            grad_clip: None,
            color_jitter: false,
            ema_power: 0.75,
            ema_max: 0.9999,
            diffusion_steps: 100,
            val_every: 100,
            val_batches: 4,
            ckpt_every: 500,
            seed: 42,
            keep_at: Vec::new(),
            time_limit: None,
            keep_best: false,
        }
    }
}

/// One logged step.
#[derive(Clone, Debug, Serialize)]
pub struct StepLog {
    /// Step (1-based, after the update).
    pub step: u64,
    /// Total steps.
    pub total: u64,
    /// Learning rate used.
    pub lr: f64,
    /// Training loss.
    pub loss: f64,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
    /// Validation loss, when computed at this step.
    pub val_loss: Option<f64>,
    /// Steps per second so far in this run.
    pub steps_per_s: f64,
}

/// What a run did.
#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    /// Step reached.
    pub step: u64,
    /// Step the run started from (non-zero after a resume).
    pub resumed_from: u64,
    /// Last training loss.
    pub last_loss: f64,
    /// Last validation loss.
    pub last_val_loss: Option<f64>,
    /// Wall seconds.
    pub seconds: f64,
    /// Training seconds summed over the run's resumes (up to the last checkpoint before this
    /// process, plus this process's).
    pub train_seconds: f64,
    /// Whether the run stopped at `time_limit` before `steps`.
    pub stopped_by_time_limit: bool,
    /// The lowest validation loss and its step (with `keep_best`: `RUN/checkpoint-best/`).
    pub best_val: Option<(f64, u64)>,
    /// The checkpoint directory.
    pub out: PathBuf,
}

/// The data of a stage-2 run.
pub struct DecoderData<'a> {
    /// Training windows (observation column 0 is the embedding).
    pub train: &'a Sampler,
    /// Held-out windows.
    pub val: Option<&'a Sampler>,
    /// Action normaliser (from the store's statistics).
    pub normalizer: Normalizer,
    /// Normaliser of the observation embeddings (None: used as they are).
    pub obs_normalizer: Option<Normalizer>,
    /// Recorded in the checkpoint.
    pub action_key: String,
    /// Recorded in the checkpoint.
    pub cache_key: Option<String>,
    /// Recorded in the checkpoint.
    pub store_content_hash: String,
}

/// The image side of a model trained with its encoder in the loop (stage 1, or the end-to-end
/// baseline): the sampler's observation columns are the cameras (`uint8` pixels as `f32`, the
/// store's `[H, W, C]`) followed by the low-dim features.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageModel {
    /// The encoder (its `image` is the crop `[C, h, w]`).
    pub encoder: EncoderConfig,
    /// `[H, W, C]` of the store's frames.
    pub store_image: [usize; 3],
    /// Camera features, in column order.
    pub image_keys: Vec<String>,
    /// Low-dim features, in column order after the cameras.
    pub lowdim_keys: Vec<String>,
    /// Their widths.
    pub lowdim_dims: Vec<usize>,
}

/// Random crop at training time (one offset per frame, robomimic's `CropRandomizer`), centre
/// crop at evaluation: `[N, C, H, W]` → `[N, C, h, w]`.
fn crop(x: &Tensor, h: i64, w: i64, train: bool) -> Tensor {
    let (n, _, hh, ww) = x.size4().expect("[N, C, H, W]");
    if hh == h && ww == w {
        return x.shallow_clone();
    }
    if !train {
        return x.narrow(2, (hh - h) / 2, h).narrow(3, (ww - w) / 2, w);
    }
    let oy = Vec::<i64>::try_from(Tensor::randint(hh - h + 1, [n], (Kind::Int64, Device::Cpu)))
        .unwrap_or_default();
    let ox = Vec::<i64>::try_from(Tensor::randint(ww - w + 1, [n], (Kind::Int64, Device::Cpu)))
        .unwrap_or_default();
    let crops: Vec<Tensor> = (0..n as usize)
        .map(|i| x.get(i as i64).narrow(1, oy[i], h).narrow(2, ox[i], w))
        .collect();
    Tensor::stack(&crops, 0)
}

/// Weight decay of an image encoder's parameters (DP's `obs_encoder_weight_decay`).
pub const ENCODER_WEIGHT_DECAY: f64 = 1e-6;

/// A decoder (and, for image models, its encoder) with optimiser state, as trained.
pub struct DecoderTrainer {
    /// Weights.
    pub vs: nn::VarStore,
    /// The model.
    pub decoder: Decoder,
    /// The encoder of an image model.
    pub encoder: Option<(ObsEncoder, ImageModel)>,
    opt: AdamW,
    ema: Ema,
    schedule: Schedule,
    opts: TrainOptions,
    first_token: usize,
    /// Steps done.
    pub step: u64,
    device: Device,
    /// Normaliser of cached observation embeddings.
    pub obs_normalizer: Option<Normalizer>,
    /// Training seconds so far, summed over resumes (saved in `train.json`).
    pub train_seconds: f64,
    /// The lowest validation loss so far and its step (saved in `train.json`).
    pub best_val: Option<(f64, u64)>,
}

fn tensor(v: &[f32], shape: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(v).view(shape).to_device(device)
}

impl DecoderTrainer {
    /// A fresh decoder of `cfg` (initialised from `opts.seed`).
    pub fn new(cfg: DecoderConfig, opts: TrainOptions, device: Device) -> Result<Self> {
        Self::with_encoder(cfg, None, opts, device)
    }

    /// A fresh decoder, with an image encoder in the loop when `image` is given (the decoder's
    /// `obs_dim` must then be the encoder's output width). The encoder's weight decay is 1e-6
    /// (REFERENCE §2).
    pub fn with_encoder(
        cfg: DecoderConfig,
        image: Option<ImageModel>,
        opts: TrainOptions,
        device: Device,
    ) -> Result<Self> {
        let first_token = opts.ptp.first_token(cfg.n_obs).map_err(Error::Input)?;
        if let Some(im) = &image {
            if im.encoder.output_dim() != cfg.obs_dim {
                return Err(Error::Input(format!(
                    "the encoder makes {}-d embeddings, the decoder takes {}",
                    im.encoder.output_dim(),
                    cfg.obs_dim
                )));
            }
        }
        tch::manual_seed(opts.seed as i64);
        let vs = nn::VarStore::new(device);
        let decoder = Decoder::new(&(vs.root() / "decoder"), cfg);
        let encoder = image.map(|im| {
            (
                ObsEncoder::new(&(vs.root() / "encoder"), im.encoder.clone()),
                im,
            )
        });
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let (enc, dec): (Vec<_>, Vec<_>) = params
            .into_iter()
            .partition(|(n, _)| n.starts_with("encoder."));
        // DP's get_optim_groups: no decay on biases, LayerNorm weights and the position embeddings
        let (no_decay, decay): (Vec<_>, Vec<_>) = dec
            .into_iter()
            .partition(|(n, _)| crate::transformer::no_weight_decay(n));
        let mut groups = vec![
            Group {
                params: decay,
                weight_decay: opts.weight_decay,
            },
            Group {
                params: no_decay,
                weight_decay: 0.0,
            },
        ];
        if !enc.is_empty() {
            groups.push(Group {
                params: enc,
                weight_decay: ENCODER_WEIGHT_DECAY,
            });
        }
        let opt = AdamW::new(groups, opts.betas);
        let ema = Ema::new(&vs, opts.ema_power, opts.ema_max);
        Ok(DecoderTrainer {
            schedule: Schedule::squaredcos_cap_v2(opts.diffusion_steps),
            vs,
            decoder,
            encoder,
            opt,
            ema,
            opts,
            first_token,
            step: 0,
            device,
            obs_normalizer: None,
            train_seconds: 0.0,
            best_val: None,
        })
    }

    /// The EMA weights (by parameter name), as the checkpoint saves them.
    pub fn ema_weights(&self) -> &[(String, Tensor)] {
        &self.ema.shadow
    }

    /// The observation tokens `[B, n_obs, obs_dim]` of a batch: the cached embeddings, or the
    /// encoder run on the cameras (cropped) and the low-dim features.
    pub fn obs_tokens(&self, batch: &Batch, train: bool) -> Tensor {
        let c = self.decoder.config();
        let (b, to) = (batch.size as i64, c.n_obs as i64);
        let Some((enc, im)) = &self.encoder else {
            if let Some(n) = &self.obs_normalizer {
                let mut o = batch.obs[0].clone();
                n.normalize(&mut o);
                return tensor(&o, &[b, to, c.obs_dim as i64], self.device);
            }
            return tensor(&batch.obs[0], &[b, to, c.obs_dim as i64], self.device);
        };
        let [h, w, ch] = im.store_image.map(|v| v as i64);
        let [_, ph, pw] = im.encoder.image.map(|v| v as i64);
        let n = b * to;
        let jitter = train && self.opts.color_jitter;
        let cams: Vec<Tensor> = (0..im.image_keys.len())
            .map(|i| {
                let mut x = tensor(&batch.obs[i], &[n, h, w, ch], self.device)
                    .permute([0, 3, 1, 2])
                    / 255.0;
                if jitter && ch == 3 {
                    x = crate::augment::color_jitter(&x.view([b, to, ch, h, w]))
                        .view([n, ch, h, w]);
                }
                crop(&x, ph, pw, train)
            })
            .collect();
        let low: Vec<Tensor> = im
            .lowdim_dims
            .iter()
            .enumerate()
            .map(|(j, &d)| {
                tensor(
                    &batch.obs[im.image_keys.len() + j],
                    &[n, d as i64],
                    self.device,
                )
            })
            .collect();
        let low = (!low.is_empty()).then(|| Tensor::cat(&low, 1));
        enc.forward(&cams, low.as_ref()).view([b, to, -1])
    }

    /// The PTP loss of one batch (normalised actions), in training or evaluation mode, with
    /// noise and timesteps drawn from libtorch's generator (after the observation tokens, whose
    /// crops and colour jitter draw first).
    pub fn loss(&self, batch: &Batch, normalizer: &Normalizer, train: bool) -> Tensor {
        let (x0, obs) = self.inputs(batch, normalizer, train);
        let noise = Tensor::randn(x0.size(), (Kind::Float, self.device));
        let t = Tensor::randint(
            self.opts.diffusion_steps as i64,
            [batch.size as i64],
            (Kind::Int64, self.device),
        );
        self.loss_of(&x0, &obs, &noise, &t, train)
    }

    /// [`DecoderTrainer::loss`] with the noise `[B, horizon, action_dim]` and timesteps `[B]`
    /// given: what the training-step parity test against PyTorch feeds both sides.
    pub fn loss_given(
        &self,
        batch: &Batch,
        normalizer: &Normalizer,
        train: bool,
        noise: &Tensor,
        t: &Tensor,
    ) -> Tensor {
        let (x0, obs) = self.inputs(batch, normalizer, train);
        self.loss_of(
            &x0,
            &obs,
            &noise.to_device(self.device),
            &t.to_device(self.device),
            train,
        )
    }

    /// The normalised actions `[B, horizon, action_dim]` and observation tokens of a batch.
    fn inputs(&self, batch: &Batch, normalizer: &Normalizer, train: bool) -> (Tensor, Tensor) {
        let c = self.decoder.config();
        let (b, h) = (batch.size as i64, c.horizon as i64);
        let mut acts = batch.actions.clone();
        normalizer.normalize(&mut acts);
        let x0 = tensor(&acts, &[b, h, c.action_dim as i64], self.device);
        (x0, self.obs_tokens(batch, train))
    }

    fn loss_of(
        &self,
        x0: &Tensor,
        obs: &Tensor,
        noise: &Tensor,
        t: &Tensor,
        train: bool,
    ) -> Tensor {
        let h = self.decoder.config().horizon as i64;
        let noisy = self.schedule.add_noise(x0, noise, t);
        let pred = self.decoder.forward(&noisy, t, obs, train);
        let n = h - self.first_token as i64;
        (pred.narrow(1, self.first_token as i64, n) - noise.narrow(1, self.first_token as i64, n))
            .square()
            .mean(Kind::Float)
    }

    /// One optimisation step on `batch`; returns (loss, grad norm, lr).
    pub fn train_step(&mut self, batch: &Batch, normalizer: &Normalizer) -> (f64, f64, f64) {
        tch::manual_seed(step_seed(self.opts.seed, self.step));
        self.opt.zero_grad();
        let loss = self.loss(batch, normalizer, true);
        self.finish_step(loss)
    }

    /// [`DecoderTrainer::train_step`] with the noise and timesteps given (see
    /// [`DecoderTrainer::loss_given`]).
    pub fn train_step_given(
        &mut self,
        batch: &Batch,
        normalizer: &Normalizer,
        noise: &Tensor,
        t: &Tensor,
    ) -> (f64, f64, f64) {
        tch::manual_seed(step_seed(self.opts.seed, self.step));
        self.opt.zero_grad();
        let loss = self.loss_given(batch, normalizer, true, noise, t);
        self.finish_step(loss)
    }

    /// Backward pass, gradient norm (clipped if asked), the AdamW step at this step's learning
    /// rate, EMA.
    fn finish_step(&mut self, loss: Tensor) -> (f64, f64, f64) {
        let lr = cosine_lr(self.opts.lr, self.step, self.opts.warmup, self.opts.steps);
        loss.backward();
        let norm = match self.opts.grad_clip {
            Some(max) => self.opt.clip_grad_norm(max),
            None => self.opt.grad_norm(),
        };
        let l = f64::try_from(&loss).unwrap_or(f64::NAN);
        if l.is_finite() {
            self.opt.step(lr);
            self.step += 1;
            self.ema.update(&self.vs, self.step);
        }
        (l, norm, lr)
    }

    /// Mean loss over the first `n` batches of `val` (fixed seed, evaluation mode).
    pub fn val_loss(&self, val: &Sampler, normalizer: &Normalizer, n: usize) -> f64 {
        let ids: Vec<usize> = (0..val.len()).collect();
        let mut batch = Batch::default();
        let mut sum = 0.0;
        let mut k = 0;
        tch::no_grad(|| {
            for (i, chunk) in ids
                .chunks(self.opts.batch.max(1))
                .take(n.max(1))
                .enumerate()
            {
                tch::manual_seed(step_seed(self.opts.seed ^ 0xA11, i as u64));
                val.fill_batch(chunk, &mut batch);
                sum += f64::try_from(self.loss(&batch, normalizer, false)).unwrap_or(f64::NAN);
                k += 1;
            }
        });
        sum / k.max(1) as f64
    }

    fn config(&self, data: &DecoderData) -> PolicyConfig {
        PolicyConfig {
            format: "ptpdata-policy".into(),
            format_version: 1,
            decoder: self.decoder.config().clone(),
            normalizer: data.normalizer.clone(),
            obs_normalizer: data.obs_normalizer.clone(),
            diffusion_steps: self.opts.diffusion_steps,
            ptp: self.opts.ptp,
            subsample: data.train.spec().subsample,
            action_key: data.action_key.clone(),
            cache_key: data.cache_key.clone(),
            store_content_hash: data.store_content_hash.clone(),
            step: self.step,
            image: self.encoder.as_ref().map(|(_, im)| im.clone()),
            recipe: serde_json::json!({
                "init": "dp: Linear N(0, 0.02), bias 0; LayerNorm 1/0; pos_emb, cond_pos_emb N(0, 0.02)",
                "weight_decay": {
                    "decoder": self.opts.weight_decay,
                    "no_decay": "biases, LayerNorm weights, pos_emb, cond_pos_emb",
                    "encoder": ENCODER_WEIGHT_DECAY,
                },
                "grad_clip": self.opts.grad_clip,
                "action_norm": data.normalizer.layout,
                "color_jitter": self.encoder.is_some() && self.opts.color_jitter,
                "image_range": self.encoder.as_ref().map(|(_, im)| {
                    if im.encoder.signed_images { "[-1, 1]" } else { "[0, 1]" }
                }),
                "encoder_export": self.encoder.as_ref().map(|_| {
                    "encoder.pt: live weights (ldp caches these); encoder_ema.pt: EMA"
                }),
            }),
        }
    }

    /// Traces the encoder of an image model into `dir`: its live weights as `encoder.pt` (what
    /// ldp's `rewrite_with_embeddings.py` caches, and what `ptpdata cache --encoder RUN` uses)
    /// and its EMA weights as `encoder_ema.pt`, each with its input spec (`encoder.json`,
    /// `encoder_ema.json`). Different bytes, so different cache keys.
    fn export_encoder(&self, dir: &Path) -> Result<()> {
        let Some((_, im)) = &self.encoder else {
            return Ok(());
        };
        let live: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, t.detach()))
            .collect();
        self.export_encoder_weights(dir, "encoder", im, &live)?;
        self.export_encoder_weights(dir, "encoder_ema", im, &self.ema.shadow)
    }

    fn export_encoder_weights(
        &self,
        dir: &Path,
        stem: &str,
        im: &ImageModel,
        weights: &[(String, Tensor)],
    ) -> Result<()> {
        let evs = nn::VarStore::new(self.device);
        let enc = ObsEncoder::new(&evs.root(), im.encoder.clone());
        let by_name: std::collections::HashMap<&str, &Tensor> =
            weights.iter().map(|(n, t)| (n.as_str(), t)).collect();
        tch::no_grad(|| {
            for (name, mut v) in evs.variables() {
                if let Some(src) = by_name.get(format!("encoder.{name}").as_str()) {
                    v.copy_(src);
                }
            }
        });
        let pt = dir.join(format!("{stem}.pt"));
        let ts = |e: tch::TchError| Error::Checkpoint {
            path: pt.clone(),
            why: e.to_string(),
        };
        enc.trace(&evs).map_err(ts)?.save(&pt).map_err(ts)?;
        let [_, ch, cw] = im.encoder.image;
        let spec = ptpdata_cache_store::EncoderSpec {
            images: im
                .image_keys
                .iter()
                .map(|k| ptpdata_cache_store::ImageInput {
                    feature: k.clone(),
                    resize: None,
                    crop: Some([ch, cw]),
                    mean: None,
                    std: None,
                })
                .collect(),
            lowdim: im.lowdim_keys.clone(),
            append: vec![],
            output_dim: Some(im.encoder.output_dim()),
        };
        write_json(&dir.join(format!("{stem}.json")), &spec)
    }

    /// Writes the checkpoint to `dir` atomically (a temp directory beside it, then a rename):
    /// `config.json`, `weights.safetensors` (EMA), and for resuming `train.safetensors` (live
    /// weights), `optimizer.safetensors` (moments) and `train.json` (options, step).
    pub fn save(&self, dir: &Path, data: &DecoderData) -> Result<()> {
        let tmp = ptpdata_schemas::fsutil::TempDir::beside(dir).map_err(|e| Error::io(dir, e))?;
        let t = tmp.path();
        let ser = |e: tch::TchError| Error::Checkpoint {
            path: dir.to_path_buf(),
            why: e.to_string(),
        };
        self.vs.save(t.join("train.safetensors")).map_err(ser)?;
        let ema: Vec<(String, Tensor)> = self
            .ema
            .shadow
            .iter()
            .map(|(n, s)| (n.clone(), s.shallow_clone()))
            .collect();
        Tensor::write_safetensors(&ema, t.join(WEIGHTS)).map_err(ser)?;
        let mut st = self.opt.state();
        st.push(("step".into(), Tensor::from_slice(&[self.opt.step as i64])));
        Tensor::write_safetensors(&st, t.join("optimizer.safetensors")).map_err(ser)?;
        let cfg = self.config(data);
        write_json(&t.join(CONFIG), &cfg)?;
        write_json(
            &t.join("train.json"),
            &serde_json::json!({
                "options": self.opts,
                "step": self.step,
                "train_seconds": self.train_seconds,
                "best_val": self.best_val,
            }),
        )?;
        self.export_encoder(t)?;
        for f in ["train.safetensors", WEIGHTS, "optimizer.safetensors"] {
            std::fs::File::open(t.join(f))
                .and_then(|f| f.sync_all())
                .map_err(|e| Error::io(&t.join(f), e))?;
        }
        let kept = tmp.keep();
        ptpdata_schemas::fsutil::swap_into_place(&kept, dir).map_err(|e| Error::io(dir, e))
    }

    /// Restores weights, moments, EMA and step from a checkpoint written by [`Self::save`].
    pub fn resume(&mut self, dir: &Path) -> Result<()> {
        let bad = |p: PathBuf, why: String| Error::Checkpoint {
            path: p,
            why: why.lines().next().unwrap_or_default().to_string(),
        };
        let tp = dir.join("train.safetensors");
        self.vs
            .load(&tp)
            .map_err(|e| bad(tp.clone(), e.to_string()))?;
        let op = dir.join("optimizer.safetensors");
        let st: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&op)
            .map_err(|e| bad(op.clone(), e.to_string()))?
            .into_iter()
            .collect();
        self.opt.load_state(&st).map_err(|e| bad(op.clone(), e))?;
        self.opt.step = st
            .get("step")
            .and_then(|t| i64::try_from(t.get(0)).ok())
            .ok_or_else(|| bad(op.clone(), "no step".into()))? as u64;
        let wp = dir.join(WEIGHTS);
        let ema: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(&wp)
            .map_err(|e| bad(wp.clone(), e.to_string()))?
            .into_iter()
            .collect();
        for (n, s) in &mut self.ema.shadow {
            let src = ema
                .get(n)
                .ok_or_else(|| bad(wp.clone(), format!("no tensor {n}")))?;
            tch::no_grad(|| s.copy_(src));
        }
        self.step = self.opt.step;
        // runs checkpointed before the time was recorded resume from 0 s
        let jp = dir.join("train.json");
        let j = std::fs::read(&jp)
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .unwrap_or_default();
        self.train_seconds = j["train_seconds"].as_f64().unwrap_or(0.0);
        self.best_val = serde_json::from_value(j["best_val"].clone()).unwrap_or(None);
        Ok(())
    }
}

fn step_seed(seed: u64, step: u64) -> i64 {
    (seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step.wrapping_mul(0xBF58_476D_1CE4_E5B9)) as i64
        & i64::MAX
}

fn write_json<T: Serialize>(p: &Path, v: &T) -> Result<()> {
    let b = serde_json::to_vec_pretty(v).map_err(|e| Error::Input(e.to_string()))?;
    ptpdata_schemas::fsutil::write_synced(p, &b).map_err(|e| Error::io(p, e))
}

/// The checkpoint inside a run directory (replaced atomically at every save).
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// Metrics of a run (in the run directory), one row per step: `step,lr,loss,grad_norm,val_loss,steps_per_s`.
pub const METRICS: &str = "metrics.csv";

/// Trains (or resumes, if `out` holds a checkpoint and `resume`) a decoder on `data`; calls
/// `log` after every step. Stops with [`Error::NonFinite`] on a NaN/Inf loss, keeping the last
/// checkpoint.
pub fn train_decoder(
    data: &DecoderData,
    cfg: DecoderConfig,
    opts: TrainOptions,
    device: Device,
    out: &Path,
    resume: bool,
    log: &mut dyn FnMut(&StepLog),
) -> Result<TrainReport> {
    train_model(data, cfg, None, opts, device, out, resume, log)
}

/// [`train_decoder`], with the image encoder in the loop when `image` is given (stage 1 and the
/// end-to-end baseline; `data`'s sampler then serves cameras and low-dim columns).
#[allow(clippy::too_many_arguments)]
pub fn train_model(
    data: &DecoderData,
    cfg: DecoderConfig,
    image: Option<ImageModel>,
    opts: TrainOptions,
    device: Device,
    out: &Path,
    resume: bool,
    log: &mut dyn FnMut(&StepLog),
) -> Result<TrainReport> {
    let started = Instant::now();
    let ckpt = out.join(CHECKPOINT_DIR);
    let spec = *data.train.spec();
    if (spec.n_obs, spec.horizon) != (cfg.n_obs, cfg.horizon) {
        return Err(Error::Input(format!(
            "the sampler's windows have n_obs {} horizon {}, the decoder takes n_obs {} horizon {}",
            spec.n_obs, spec.horizon, cfg.n_obs, cfg.horizon
        )));
    }
    if resume && ckpt.join(CONFIG).exists() {
        let p = ckpt.join(CONFIG);
        let bytes = std::fs::read(&p).map_err(|e| Error::io(&p, e))?;
        let old: PolicyConfig = serde_json::from_slice(&bytes).map_err(|e| Error::Checkpoint {
            path: p.clone(),
            why: e.to_string(),
        })?;
        let describe = |c: &DecoderConfig| {
            format!(
                "n_obs {} horizon {} obs_dim {} action_dim {} layers {} heads {} width {} dropout {}",
                c.n_obs, c.horizon, c.obs_dim, c.action_dim, c.layers, c.heads, c.width, c.dropout
            )
        };
        if old.subsample != spec.subsample {
            return Err(Error::Input(format!(
                "cannot resume {}: it was trained on windows with history stride (subsample) {}, \
                 this run's windows have {}",
                out.display(),
                old.subsample,
                spec.subsample
            )));
        }
        // The rule, not only its presence: `--obs-norm auto` chose minmax for identity caches
        // before 2026-12-22 and maxabs since, so a resumed run would otherwise switch what its
        // decoder sees half way.
        let same_obs_norm = match (&old.obs_normalizer, &data.obs_normalizer) {
            (None, None) => true,
            (Some(a), Some(b)) => a.scale == b.scale && a.offset == b.offset,
            _ => false,
        };
        if !same_obs_norm {
            let rule = |n: &Option<Normalizer>| match n {
                None => "none".to_string(),
                Some(n) => n.layout.trim_start_matches("dp-").to_string(),
            };
            return Err(Error::Input(format!(
                "cannot resume {}: it was trained with observation normalisation {}, this run \
                 asks for {} — resume with --obs-norm {} (runs trained before 2026-12-22 with \
                 --obs-norm auto on an identity cache used minmax)",
                out.display(),
                rule(&old.obs_normalizer),
                rule(&data.obs_normalizer),
                rule(&old.obs_normalizer),
            )));
        }
        if old.decoder != cfg || old.image != image {
            return Err(Error::Input(format!(
                "cannot resume {}: it was trained with [{}]{}, this run asks for [{}]{} — resume \
                 with the same model options and the same cache (an obs_dim change means another \
                 encoder's embeddings)",
                out.display(),
                describe(&old.decoder),
                if old.image.is_some() {
                    " with an image encoder"
                } else {
                    ""
                },
                describe(&cfg),
                if image.is_some() {
                    " with an image encoder"
                } else {
                    ""
                },
            )));
        }
    }
    let mut tr = DecoderTrainer::with_encoder(cfg, image, opts.clone(), device)?;
    tr.obs_normalizer = data.obs_normalizer.clone();
    if resume && ckpt.join("train.json").exists() {
        tr.resume(&ckpt)?;
    }
    let resumed_from = tr.step;
    let seconds_before = tr.train_seconds;
    let out_of_time = |tr: &DecoderTrainer| opts.time_limit.is_some_and(|l| tr.train_seconds >= l);
    let order = Order {
        batch_size: opts.batch,
        seed: Some(opts.seed),
        rank: 0,
        world_size: 1,
        drop_last: true,
    };
    let n = data.train.len();
    let per_epoch = (n / opts.batch.max(1)).max(1) as u64;
    let (mut epoch, mut ids) = (u64::MAX, Vec::new());
    let mut batch = Batch::default();
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(out.join(METRICS))
        .map_err(|e| Error::io(&out.join(METRICS), e))?;
    if resumed_from == 0 {
        metrics.set_len(0).ok();
        writeln!(metrics, "step,lr,loss,grad_norm,val_loss,steps_per_s").ok();
    }
    let (mut last_loss, mut last_val) = (f64::NAN, None);
    while tr.step < opts.steps && !out_of_time(&tr) {
        let e = tr.step / per_epoch;
        if e != epoch {
            epoch = e;
            ids = order.epoch(n, e);
            if ids.len() < opts.batch {
                ids = (0..opts.batch).map(|i| ids[i % ids.len().max(1)]).collect();
            }
        }
        let k = (tr.step % per_epoch) as usize * opts.batch;
        let chunk = &ids[k.min(ids.len() - opts.batch)..][..opts.batch];
        data.train.fill_batch(chunk, &mut batch);
        let (loss, grad_norm, lr) = tr.train_step(&batch, &data.normalizer);
        if !loss.is_finite() {
            return Err(Error::NonFinite {
                step: tr.step + 1,
                loss,
                checkpoint: ckpt.clone(),
            });
        }
        last_loss = loss;
        tr.train_seconds = seconds_before + started.elapsed().as_secs_f64();
        let last = tr.step == opts.steps || out_of_time(&tr);
        let val_loss = match data.val {
            Some(v) if opts.val_every > 0 && (tr.step % opts.val_every == 0 || last) => {
                Some(tr.val_loss(v, &data.normalizer, opts.val_batches))
            }
            _ => None,
        };
        if val_loss.is_some() {
            last_val = val_loss;
        }
        let best = opts.keep_best
            && val_loss.is_some_and(|v| v.is_finite() && tr.best_val.is_none_or(|b| v < b.0));
        if best {
            tr.best_val = val_loss.map(|v| (v, tr.step));
        }
        let sl = StepLog {
            step: tr.step,
            total: opts.steps,
            lr,
            loss,
            grad_norm,
            val_loss,
            steps_per_s: (tr.step - resumed_from) as f64 / started.elapsed().as_secs_f64(),
        };
        writeln!(
            metrics,
            "{},{:.6e},{:.6},{:.4},{},{:.3}",
            sl.step,
            sl.lr,
            sl.loss,
            sl.grad_norm,
            sl.val_loss.map(|v| format!("{v:.6}")).unwrap_or_default(),
            sl.steps_per_s
        )
        .ok();
        log(&sl);
        let keep = opts.keep_at.contains(&tr.step);
        if tr.step % opts.ckpt_every.max(1) == 0 || last || keep || best {
            metrics.flush().ok();
            tr.save(&ckpt, data)?;
            if keep {
                keep_copy(&ckpt, &out.join(format!("{CHECKPOINT_DIR}-{}", tr.step)))?;
            }
            if best {
                keep_copy(&ckpt, &out.join(format!("{CHECKPOINT_DIR}-best")))?;
            }
        }
    }
    Ok(TrainReport {
        step: tr.step,
        resumed_from,
        last_loss,
        last_val_loss: last_val,
        seconds: started.elapsed().as_secs_f64(),
        train_seconds: tr.train_seconds,
        stopped_by_time_limit: tr.step < opts.steps && out_of_time(&tr),
        best_val: tr.best_val,
        out: out.to_path_buf(),
    })
}

/// Copies the checkpoint `src` to `dst` atomically (temp directory beside it, fsync, swap).
fn keep_copy(src: &Path, dst: &Path) -> Result<()> {
    let tmp = ptpdata_schemas::fsutil::TempDir::beside(dst).map_err(|e| Error::io(dst, e))?;
    let rd = std::fs::read_dir(src).map_err(|e| Error::io(src, e))?;
    for e in rd {
        let e = e.map_err(|e| Error::io(src, e))?;
        let to = tmp.path().join(e.file_name());
        std::fs::copy(e.path(), &to).map_err(|er| Error::io(&e.path(), er))?;
        std::fs::File::open(&to)
            .and_then(|f| f.sync_all())
            .map_err(|er| Error::io(&to, er))?;
    }
    let kept = tmp.keep();
    ptpdata_schemas::fsutil::swap_into_place(&kept, dst).map_err(|e| Error::io(dst, e))
}

/// A [`crate::policy::Policy`] from a trainer's EMA weights (what a checkpoint would load).
pub fn policy_of(tr: &DecoderTrainer, data: &DecoderData) -> crate::policy::Policy {
    let vs = nn::VarStore::new(tr.device);
    let decoder = Decoder::new(&(vs.root() / "decoder"), tr.decoder.config().clone());
    tr.ema.copy_to(&vs);
    crate::policy::Policy::from_parts(tr.config(data), vs, decoder)
}
