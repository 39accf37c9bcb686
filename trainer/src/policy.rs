//! A trained policy: decoder weights, action normaliser and noise schedule; sampling, and
//! inference with self-verification (REFERENCE §3).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::diffusion::{SamplerKind, Schedule};
use crate::ptp::{verification_scores, Ptp};
use crate::transformer::{Decoder, DecoderConfig};
use crate::{Error, Result};

/// How actions are normalised (`train --action-norm`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActionNorm {
    /// Diffusion Policy's: for absolute pose actions (per arm: position 3, rotation 6D 6,
    /// gripper 1 — `robomimic_abs_action_only_normalizer_from_stat`) only the positions are
    /// scaled to `[-1, 1]` and the rest passes unchanged; other layouts per-dimension min-max.
    /// A constant dimension maps to 0 (DP's `range_eps` branch).
    #[default]
    Dp,
    /// Every dimension min-max to `[-1, 1]`, a constant one to -1 (ptpdata's first recipe).
    Minmax,
}

impl ActionNorm {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell
    /// completions.
    pub const NAMES: &'static [&'static str] = &["dp", "minmax"];
}

impl std::str::FromStr for ActionNorm {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "dp" => Ok(ActionNorm::Dp),
            "minmax" => Ok(ActionNorm::Minmax),
            _ => Err(format!(
                "unknown action normalisation {s:?}; expected dp (Diffusion Policy's) or minmax"
            )),
        }
    }
}

/// Per-dimension affine normalisation of actions, `normalised = x * scale + offset` (Diffusion
/// Policy's `SingleFieldLinearNormalizer`, `range_eps = 1e-4`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Multiplier per dimension.
    pub scale: Vec<f32>,
    /// Offset per dimension: `normalised = x * scale + offset`.
    pub offset: Vec<f32>,
    /// Which rule made it: `minmax`, `dp-minmax` or `dp-abs-pose` (checkpoints written before
    /// this was recorded: `minmax`).
    #[serde(default = "minmax_layout")]
    pub layout: String,
}

fn minmax_layout() -> String {
    "minmax".into()
}

/// Which dimensions of rows made of `features` (name, width; concatenated in this order) are
/// quaternion parts, for [`Normalizer::hybrid`], told apart by name as Diffusion Policy's image
/// workspaces tell them (`*quat` keys pass unchanged): a feature whose name ends in `quat` is a
/// quaternion; one ending in `object` is an object pose as robomimic and ptpdata's simulator
/// lay it out — width 7: position 3 + quaternion 4 (ptpdata's `observation.object`), width 14:
/// robomimic's square `object` (position, quaternion, position and quaternion relative to the
/// end effector); everything else is a position-like range dimension.
pub fn quaternion_dims(features: &[(String, usize)]) -> Vec<bool> {
    let mut out = Vec::new();
    for (name, n) in features {
        let n = *n;
        if name.ends_with("quat") {
            out.extend(std::iter::repeat_n(true, n));
        } else if name.ends_with("object") && (n == 7 || n == 14) {
            for k in 0..n {
                out.push(k % 7 >= 3);
            }
        } else {
            out.extend(std::iter::repeat_n(false, n));
        }
    }
    out
}

/// Whether statistics describe absolute pose actions in DP's layout: per arm 10 values —
/// position (3), rotation 6D (6, each value within [-1, 1]), gripper (1).
pub fn is_abs_pose(min: &[f64], max: &[f64]) -> bool {
    let n = min.len();
    n > 0
        && n.is_multiple_of(10)
        && n <= 20
        && (0..n / 10).all(|arm| {
            (3..9).all(|k| {
                let i = arm * 10 + k;
                min[i] >= -1.0 - 1e-3 && max[i] <= 1.0 + 1e-3
            })
        })
}

impl Normalizer {
    /// Per-dimension min-max to `[-1, 1]` (a constant dimension: scale 1, maps to -1).
    pub fn from_min_max(min: &[f64], max: &[f64]) -> Normalizer {
        let (mut scale, mut offset) = (Vec::new(), Vec::new());
        for (&lo, &hi) in min.iter().zip(max) {
            let range = if hi - lo < 1e-4 { 2.0 } else { hi - lo };
            let s = 2.0 / range;
            scale.push(s as f32);
            offset.push((-1.0 - s * lo) as f32);
        }
        Normalizer {
            scale,
            offset,
            layout: minmax_layout(),
        }
    }

    /// Diffusion Policy's range normaliser: per-dimension min-max to `[-1, 1]`, a constant
    /// dimension (range < 1e-4) to 0.
    pub fn from_range(min: &[f64], max: &[f64]) -> Normalizer {
        let mut n = Normalizer::from_min_max(min, max);
        for (i, (&lo, &hi)) in min.iter().zip(max).enumerate() {
            if hi - lo < 1e-4 {
                n.scale[i] = 1.0;
                n.offset[i] = -lo as f32;
            }
        }
        n.layout = "dp-minmax".into();
        n
    }

    /// Diffusion Policy's low-dim observation normaliser (`normalizer_from_stat` in
    /// `robomimic_replay_lowdim_dataset.py`): every dimension scaled by one global
    /// `1 / max|x|`, no offset — so the dimensions keep their relative sizes, and a dimension
    /// with a small training range (a quaternion's tilt) is not blown up by its own range.
    pub fn from_max_abs(min: &[f64], max: &[f64]) -> Normalizer {
        let m = min
            .iter()
            .chain(max)
            .map(|v| v.abs())
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        let s = if m > 0.0 { 1.0 / m } else { 1.0 };
        Normalizer {
            scale: vec![s as f32; min.len()],
            offset: vec![0.0; min.len()],
            layout: "dp-maxabs".into(),
        }
    }

    /// Diffusion Policy's hybrid image workspace rule (`robomimic_replay_image_dataset.py`,
    /// which ldp follows): positions (and anything else) by [`Normalizer::from_range`],
    /// quaternions unchanged — `identity[i]` says which dimensions are quaternion parts (see
    /// [`quaternion_dims`]).
    pub fn hybrid(min: &[f64], max: &[f64], identity: &[bool]) -> Normalizer {
        let mut n = Normalizer::from_range(min, max);
        for (i, &id) in identity.iter().enumerate().take(min.len()) {
            if id {
                n.scale[i] = 1.0;
                n.offset[i] = 0.0;
            }
        }
        n.layout = "dp-hybrid".into();
        n
    }

    /// By `rule` from per-dimension minima and maxima.
    pub fn from_stats(rule: ActionNorm, min: &[f64], max: &[f64]) -> Normalizer {
        match rule {
            ActionNorm::Minmax => Normalizer::from_min_max(min, max),
            ActionNorm::Dp => {
                let mut n = Normalizer::from_range(min, max);
                if is_abs_pose(min, max) {
                    for i in 0..min.len() {
                        if i % 10 >= 3 {
                            n.scale[i] = 1.0;
                            n.offset[i] = 0.0;
                        }
                    }
                    n.layout = "dp-abs-pose".into();
                }
                n
            }
        }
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
    /// The normaliser of the observation embeddings (`train decoder --obs-norm`; DP's low-dim
    /// policies min-max their observations, ldp uses cached image embeddings as they are):
    /// applied by [`Policy::sample`] to the history it is given.
    #[serde(default)]
    pub obs_normalizer: Option<Normalizer>,
    /// The recipe's choices where ldp / DP and other defaults differ (REFERENCE §2b): weight
    /// init, weight-decay groups, gradient clipping, action normalisation, colour jitter, image
    /// range, which encoder weights were exported for the cache. `null` in older checkpoints.
    #[serde(default)]
    pub recipe: serde_json::Value,
}

fn dense() -> usize {
    1
}

impl PolicyConfig {
    /// The windows this policy was trained on, anchored at every step of an episode from its
    /// first on (the training CLI's windows; what `predict` and the offline measures read).
    pub fn window_spec(&self) -> ptpdata_sampler::WindowSpec {
        let d = &self.decoder;
        ptpdata_sampler::WindowSpec {
            n_obs: d.n_obs,
            horizon: d.horizon,
            subsample: self.subsample,
            pad_before: (d.n_obs * self.subsample).saturating_sub(1),
            pad_after: d.horizon.saturating_sub(d.n_obs),
        }
    }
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
            // exported encoder (encoder_ema.pt, agent::policy_encoder) or a cache built with it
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
        let obs = self.normalized_obs(obs);
        let obs = Tensor::from_slice(&obs)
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

    /// The denoiser's noise prediction for `n` noisy action sequences `x` (`[n, horizon,
    /// action_dim]`, normalised units) at diffusion step `t` given one observation history `obs`
    /// (as [`Policy::sample`] takes it): one forward pass in evaluation mode. What another
    /// implementation of the decoder (the Python package's) is checked against.
    pub fn denoise(&self, x: &[f32], n: usize, t: i64, obs: &[f32]) -> Result<Vec<f32>> {
        let c = &self.config.decoder;
        let len = n * c.horizon * c.action_dim;
        if x.len() != len || obs.len() != c.n_obs * c.obs_dim {
            return Err(Error::Input(format!(
                "denoise: {} action and {} observation values; the policy takes {n} x {} x {} and {} x {}",
                x.len(),
                obs.len(),
                c.horizon,
                c.action_dim,
                c.n_obs,
                c.obs_dim
            )));
        }
        let o = Tensor::from_slice(&self.normalized_obs(obs))
            .view([1, c.n_obs as i64, c.obs_dim as i64])
            .to_device(self.device)
            .repeat([n as i64, 1, 1]);
        let xt = Tensor::from_slice(x)
            .view([n as i64, c.horizon as i64, c.action_dim as i64])
            .to_device(self.device);
        let tt = Tensor::full([n as i64], t, (Kind::Int64, self.device));
        let eps = tch::no_grad(|| self.decoder.forward(&xt, &tt, &o, false))
            .to_device(Device::Cpu)
            .contiguous();
        let mut out = vec![0f32; len];
        eps.f_copy_data(&mut out, len)
            .map_err(|e| Error::Input(e.to_string()))?;
        Ok(out)
    }

    /// `obs` through the policy's observation normaliser (a copy; as given without one).
    pub fn normalized_obs(&self, obs: &[f32]) -> Vec<f32> {
        let mut o = obs.to_vec();
        if let Some(n) = &self.config.obs_normalizer {
            n.normalize(&mut o);
        }
        o
    }

    /// The denoising loss per action token, averaged over `b` windows (evaluation mode, noise
    /// and diffusion steps drawn from `seed`): `obs` `[b, n_obs, obs_dim]`, `actions`
    /// `[b, horizon, action_dim]` in the store's units. Tokens before `n_obs - 1` are the past,
    /// the rest the current action and the future — what PTP's loss adds and what it keeps.
    pub fn token_losses(
        &self,
        obs: &[f32],
        actions: &[f32],
        b: usize,
        seed: u64,
    ) -> Result<Vec<f64>> {
        let c = &self.config.decoder;
        let (h, d) = (c.horizon, c.action_dim);
        if obs.len() != b * c.n_obs * c.obs_dim || actions.len() != b * h * d {
            return Err(Error::Input(format!(
                "token_losses: {} observation and {} action values for {b} windows of the policy's {} x {} and {h} x {d}",
                obs.len(),
                actions.len(),
                c.n_obs,
                c.obs_dim
            )));
        }
        let mut acts = actions.to_vec();
        self.config.normalizer.normalize(&mut acts);
        let per_token = tch::no_grad(|| {
            tch::manual_seed(seed as i64 & i64::MAX);
            let x0 = Tensor::from_slice(&acts)
                .view([b as i64, h as i64, d as i64])
                .to_device(self.device);
            let o = Tensor::from_slice(&self.normalized_obs(obs))
                .view([b as i64, c.n_obs as i64, c.obs_dim as i64])
                .to_device(self.device);
            let noise = Tensor::randn(x0.size(), (Kind::Float, self.device));
            let t = Tensor::randint(
                self.config.diffusion_steps as i64,
                [b as i64],
                (Kind::Int64, self.device),
            );
            let noisy = self.schedule.add_noise(&x0, &noise, &t);
            let pred = self.decoder.forward(&noisy, &t, &o, false);
            (pred - noise)
                .square()
                .mean_dim(&[0i64, 2][..], false, Kind::Float)
                .to_device(Device::Cpu)
        });
        Vec::<f32>::try_from(per_token)
            .map(|v| v.into_iter().map(f64::from).collect())
            .map_err(|e| Error::Input(e.to_string()))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Observation normalisers on rows whose dimensions have very different ranges (issue 28):
    /// a position (0.5 wide), a quaternion part that barely moves (0.01 wide, as a carried
    /// object's tilt) and a large one (0..10).
    #[test]
    fn observation_normalisers_follow_the_references() {
        let (min, max) = (vec![-0.2, 0.99, 0.0], vec![0.3, 1.0, 10.0]);
        // Per-dimension range: the quaternion part gets a scale of 200 — a closed-loop tilt of
        // 0.05 lands 10 units outside anything trained on.
        let r = Normalizer::from_range(&min, &max);
        assert!((r.scale[1] - 200.0).abs() < 1e-3, "{r:?}");
        // DP low-dim: one global 1/max|x|, no offset.
        let m = Normalizer::from_max_abs(&min, &max);
        assert_eq!(m.scale, vec![0.1; 3]);
        assert_eq!(m.offset, vec![0.0; 3]);
        assert_eq!(m.layout, "dp-maxabs");
        let mut x = vec![0.3f32, -1.0, 10.0];
        m.normalize(&mut x);
        assert!(
            (x[0] - 0.03).abs() < 1e-6 && (x[1] + 0.1).abs() < 1e-6 && (x[2] - 1.0).abs() < 1e-6
        );
        // A negative extreme counts by its size.
        assert_eq!(Normalizer::from_max_abs(&[-4.0], &[2.0]).scale, vec![0.25]);
        // DP/ldp hybrid: range for positions, quaternions unchanged.
        let h = Normalizer::hybrid(&min, &max, &[false, true, false]);
        assert!(
            (h.scale[0] - 4.0).abs() < 1e-6 && (h.offset[0] + 0.2).abs() < 1e-6,
            "{h:?}"
        );
        assert_eq!((h.scale[1], h.offset[1]), (1.0, 0.0));
        assert!((h.scale[2] - 0.2).abs() < 1e-6 && (h.offset[2] + 1.0).abs() < 1e-6);
        assert_eq!(h.layout, "dp-hybrid");
    }

    #[test]
    fn quaternion_dimensions_are_told_apart_by_name() {
        let f = |v: &[(&str, usize)]| {
            quaternion_dims(
                &v.iter()
                    .map(|(n, k)| (n.to_string(), *k))
                    .collect::<Vec<_>>(),
            )
        };
        assert_eq!(
            f(&[
                ("observation.eef_pos", 3),
                ("observation.eef_quat", 4),
                ("observation.gripper_qpos", 2)
            ]),
            [false, false, false, true, true, true, true, false, false]
        );
        // ptpdata's object pose: position 3 + quaternion 4; robomimic's 14-d object key.
        assert_eq!(
            f(&[("observation.object", 7)]),
            [false, false, false, true, true, true, true]
        );
        let o14 = f(&[("obs.object", 14)]);
        assert_eq!(o14.iter().filter(|&&q| q).count(), 8);
        assert!(!o14[7] && o14[10]);
        // Anything else is a range dimension.
        assert_eq!(
            f(&[("observation.state", 2), ("obs.object", 10)]),
            vec![false; 12]
        );
    }

    #[test]
    fn dp_normaliser_scales_only_positions_of_absolute_pose_actions() {
        // square-long's layout: position 3, rotation 6D 6, gripper 1
        let mut min = vec![-0.2, -0.3, 0.8, -1.0, -0.5, -1.0, -1.0, -0.9, -0.2, -1.0];
        let mut max = vec![0.2, 0.1, 1.0, 1.0, 0.5, 1.0, 0.3, 0.9, 1.0, 1.0];
        let n = Normalizer::from_stats(ActionNorm::Dp, &min, &max);
        assert_eq!(n.layout, "dp-abs-pose");
        let mut lo = min.iter().map(|&v| v as f32).collect::<Vec<_>>();
        let mut hi = max.iter().map(|&v| v as f32).collect::<Vec<_>>();
        n.normalize(&mut lo);
        n.normalize(&mut hi);
        for i in 0..3 {
            assert!(
                (lo[i] + 1.0).abs() < 1e-6 && (hi[i] - 1.0).abs() < 1e-6,
                "position {i}"
            );
        }
        for i in 3..10 {
            assert_eq!(
                (lo[i], hi[i]),
                (min[i] as f32, max[i] as f32),
                "dim {i} passes unchanged"
            );
        }
        // a constant position maps to 0 (DP), not -1 (the minmax rule)
        min[2] = 0.9;
        max[2] = 0.9;
        let mut x = vec![0.0f32; 10];
        x[2] = 0.9;
        let mut y = x.clone();
        Normalizer::from_stats(ActionNorm::Dp, &min, &max).normalize(&mut x);
        Normalizer::from_stats(ActionNorm::Minmax, &min, &max).normalize(&mut y);
        assert!(
            x[2].abs() < 1e-6 && (y[2] + 1.0).abs() < 1e-6,
            "{} {}",
            x[2],
            y[2]
        );
        // a rotation value out of [-1, 1] means it is not rotation 6D: per-dimension min-max
        max[5] = 3.0;
        let n = Normalizer::from_stats(ActionNorm::Dp, &min, &max);
        assert_eq!(n.layout, "dp-minmax");
        // aloha-return's 7 joint targets: min-max per dimension; round trip exact
        let (a, b) = (vec![-1.0; 7], vec![2.0; 7]);
        let n = Normalizer::from_stats(ActionNorm::Dp, &a, &b);
        assert_eq!(n.layout, "dp-minmax");
        let mut v = vec![0.5f32; 7];
        n.normalize(&mut v);
        assert!(v.iter().all(|x| x.abs() < 1e-6));
        n.unnormalize(&mut v);
        assert!(v.iter().all(|x| (x - 0.5).abs() < 1e-6));
    }

    #[test]
    fn old_checkpoints_normaliser_reads_as_minmax() {
        let n: Normalizer = serde_json::from_str(r#"{"scale":[1.0],"offset":[0.0]}"#).unwrap();
        assert_eq!(n.layout, "minmax");
    }
}
