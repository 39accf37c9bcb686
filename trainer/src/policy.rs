//! A trained policy: decoder weights, action normaliser and noise schedule; sampling, and
//! inference with self-verification (REFERENCE §3).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::diffusion::{SamplerKind, Schedule};
use crate::ptp::{verification_scores, Ptp};
use crate::transformer::{Decoder, DecoderConfig};
use crate::{Error, Result};

/// Per-dimension min-max normalisation of actions to `[-1, 1]` (Diffusion Policy's
/// `SingleFieldLinearNormalizer`, `range_eps = 1e-4`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Multiplier per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension: `normalised = x * scale + offset`.
    pub offset: Vec<f32>,
}

impl Normalizer {
    /// From per-dimension minima and maxima.
    pub fn from_min_max(min: &[f64], max: &[f64]) -> Normalizer {
        let (mut scale, mut offset) = (Vec::new(), Vec::new());
        for (&lo, &hi) in min.iter().zip(max) {
            let range = if hi - lo < 1e-4 { 2.0 } else { hi - lo };
            let s = 2.0 / range;
            scale.push(s as f32);
            offset.push((-1.0 - s * lo) as f32);
        }
        Normalizer { scale, offset }
    }

    /// Normalises `[_, d]` rows in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.scale.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = *v * s + o;
            }
        }
    }

    /// Inverse of [`Normalizer::normalize`].
    pub fn unnormalize(&self, x: &mut [f32]) {
        let d = self.scale.len();
        for row in x.chunks_exact_mut(d) {
            for ((v, s), o) in row.iter_mut().zip(&self.scale).zip(&self.offset) {
                *v = (*v - o) / s;
            }
        }
    }
}

/// `config.json` of a checkpoint directory.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Always `ptpdata-policy`.
    pub format: String,
    /// Layout version.
    pub format_version: u32,
    /// The decoder.
    pub decoder: DecoderConfig,
    /// Action normalisation.
    pub normalizer: Normalizer,
    /// Diffusion training steps.
    pub diffusion_steps: usize,
    /// Loss tokens it was trained with.
    pub ptp: Ptp,
    /// History stride of the windows it was trained on (ldp's `subsample`): its observation
    /// tokens and past actions lie `subsample` steps apart, ending at the current step; the
    /// future is dense. Checkpoints written before the stride was recorded were dense.
    #[serde(default = "dense")]
    pub subsample: usize,
    /// Action feature of the store.
    pub action_key: String,
    /// Cache entry whose embeddings it reads (stage 2).
    pub cache_key: Option<String>,
    /// Content hash of the store it was trained on.
    pub store_content_hash: String,
    /// Optimisation steps done.
    pub step: u64,
    /// The encoder of a policy trained with images in the loop (stage 1 / end-to-end).
    #[serde(default)]
    pub image: Option<crate::train::ImageModel>,
}

fn dense() -> usize {
    1
}

/// Weights (the EMA average) in a checkpoint directory.
pub const WEIGHTS: &str = "weights.safetensors";
/// Configuration in a checkpoint directory.
pub const CONFIG: &str = "config.json";

/// A policy loaded for inference.
pub struct Policy {
    /// Its configuration.
    pub config: PolicyConfig,
    _vs: nn::VarStore,
    decoder: Decoder,
    schedule: Schedule,
    device: Device,
}

/// How [`Policy::predict`] samples.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct SampleOptions {
    /// Samples drawn in one batch once the executed past is known (ldp: N).
    pub samples: usize,
    /// Actions returned (ldp re-plans every step: 1).
    pub action_steps: usize,
    /// Denoising steps.
    pub steps: usize,
    /// DDPM or DDIM.
    pub kind: SamplerKind,
    /// Seed of the initial noise.
    pub seed: u64,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions {
            samples: 8,
            action_steps: 1,
            steps: 100,
            kind: SamplerKind::Ddpm,
            seed: 0,
        }
    }
}

/// What [`Policy::predict`] chose.
#[derive(Clone, Debug, Serialize)]
pub struct Prediction {
    /// Actions to execute, `[action_steps, action_dim]`, in the store's units.
    pub actions: Vec<Vec<f32>>,
    /// Index of the chosen sample.
    pub chosen: usize,
    /// Verification score of every sample (MSE of its predicted past against the executed one,
    /// normalised units); all zero when there was no past to compare.
    pub scores: Vec<f32>,
    /// Samples drawn.
    pub samples: usize,
}

impl Policy {
    /// Loads `dir` (a run directory of the trainer, or its `checkpoint/`) onto `device`.
    pub fn load(dir: &Path, device: Device) -> Result<Policy> {
        let inner = dir.join(crate::train::CHECKPOINT_DIR);
        let dir = if inner.join(CONFIG).is_file() {
            inner.as_path()
        } else {
            dir
        };
        let cp = dir.join(CONFIG);
        let bytes = std::fs::read(&cp).map_err(|e| Error::io(&cp, e))?;
        let config: PolicyConfig =
            serde_json::from_slice(&bytes).map_err(|e| Error::Checkpoint {
                path: cp.clone(),
                why: e.to_string(),
            })?;
        let mut vs = nn::VarStore::new(device);
        let decoder = Decoder::new(&(vs.root() / "decoder"), config.decoder.clone());
        if let Some(im) = &config.image {
            // present so that the weights file loads; inference from images goes through the
            // exported encoder.pt and the cache
            let _ = crate::models::ObsEncoder::new(&(vs.root() / "encoder"), im.encoder.clone());
        }
        let wp = dir.join(WEIGHTS);
        vs.load(&wp).map_err(|e| Error::Checkpoint {
            path: wp,
            why: e.to_string(),
        })?;
        Ok(Policy {
            schedule: Schedule::squaredcos_cap_v2(config.diffusion_steps),
            config,
            _vs: vs,
            decoder,
            device,
        })
    }

    /// Wraps a decoder being trained (weights as they are in its var store).
    pub(crate) fn from_parts(config: PolicyConfig, vs: nn::VarStore, decoder: Decoder) -> Policy {
        Policy {
            schedule: Schedule::squaredcos_cap_v2(config.diffusion_steps),
            device: vs.device(),
            config,
            _vs: vs,
            decoder,
        }
    }

    /// Draws `n` normalised action sequences `[n, horizon, action_dim]` for one observation
    /// history `obs` (`[n_obs, obs_dim]`) with `steps` denoising steps of `kind`, from `seed`.
    pub fn sample(
        &self,
        obs: &[f32],
        n: usize,
        steps: usize,
        kind: SamplerKind,
        seed: u64,
    ) -> Result<Vec<f32>> {
        let c = &self.config.decoder;
        if obs.len() != c.n_obs * c.obs_dim {
            return Err(Error::Input(format!(
                "the observation history has {} values, the policy takes {} x {} (n_obs x obs_dim)",
                obs.len(),
                c.n_obs,
                c.obs_dim
            )));
        }
        tch::manual_seed(seed as i64);
        let obs = Tensor::from_slice(obs)
            .view([1, c.n_obs as i64, c.obs_dim as i64])
            .to_device(self.device)
            .repeat([n as i64, 1, 1]);
        let shape = [n as i64, c.horizon as i64, c.action_dim as i64];
        let opts = (Kind::Float, self.device);
        let mut x = Tensor::randn(shape, opts);
        let ts = self.schedule.timesteps(steps);
        tch::no_grad(|| {
            for (i, &t) in ts.iter().enumerate() {
                let prev = ts.get(i + 1).copied().unwrap_or(-1);
                let tt = Tensor::full([n as i64], t, (Kind::Int64, self.device));
                let eps = self.decoder.forward(&x, &tt, &obs, false);
                let noise = Tensor::randn(shape, opts);
                x = self.schedule.step(kind, &eps, t, prev, &x, &noise);
            }
        });
        let x = x.to_device(Device::Cpu).contiguous();
        let len = n * c.horizon * c.action_dim;
        let mut out = vec![0f32; len];
        x.f_copy_data(&mut out, len)
            .map_err(|e| Error::Input(e.to_string()))?;
        Ok(out)
    }

    /// Self-verified inference: `n` samples in one batch, each scored by the MSE of its first
    /// `past.len()` tokens against the executed past actions (store units, `[k, action_dim]`,
    /// oldest first, at most `n_obs - 1`); returns the best sample's actions
    /// `[n_obs - 1, n_obs - 1 + action_steps)`. With no past yet one sample is drawn.
    pub fn predict(&self, obs: &[f32], past: &[f32], o: &SampleOptions) -> Result<Prediction> {
        let (n, action_steps) = (o.samples, o.action_steps);
        let c = &self.config.decoder;
        let d = c.action_dim;
        if !past.len().is_multiple_of(d) || past.len() / d > c.n_obs.saturating_sub(1) {
            return Err(Error::Input(format!(
                "the executed past has {} values; expected up to {} actions of {d}",
                past.len(),
                c.n_obs.saturating_sub(1)
            )));
        }
        let k = past.len() / d;
        let n = if k == 0 { 1 } else { n.max(1) };
        let samples = self.sample(obs, n, o.steps, o.kind, o.seed)?;
        let mut past_n = past.to_vec();
        self.config.normalizer.normalize(&mut past_n);
        // the executed past lines up with the tokens just before the current one
        let first = c.n_obs - 1 - k;
        let shifted: Vec<f32> = (0..n)
            .flat_map(|i| {
                samples[(i * c.horizon + first) * d..][..(c.horizon - first) * d].to_vec()
            })
            .collect();
        let scores = verification_scores(&shifted, n, c.horizon - first, d, &past_n);
        let chosen = scores
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .map_or(0, |(i, _)| i);
        let from = c.n_obs - 1;
        let to = (from + action_steps.max(1)).min(c.horizon);
        let mut acts =
            samples[(chosen * c.horizon + from) * d..(chosen * c.horizon + to) * d].to_vec();
        self.config.normalizer.unnormalize(&mut acts);
        Ok(Prediction {
            actions: acts.chunks(d).map(|r| r.to_vec()).collect(),
            chosen,
            scores,
            samples: n,
        })
    }
}
