//! DDPM noise schedule, training noise and DDPM / DDIM sampling steps (diffusers semantics, as
//! Diffusion Policy and ldp use them: 100 training steps, `squaredcos_cap_v2`, epsilon
//! prediction, `clip_sample` to `[-1, 1]`, DDPM variance "fixed_small").

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

/// Which sampler runs at inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Ancestral DDPM (stochastic).
    Ddpm,
    /// DDIM with eta = 0 (deterministic given the initial noise).
    Ddim,
}

impl SamplerKind {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell
    /// completions.
    pub const NAMES: &'static [&'static str] = &["ddpm", "ddim"];
}

impl std::str::FromStr for SamplerKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ddpm" => Ok(SamplerKind::Ddpm),
            "ddim" => Ok(SamplerKind::Ddim),
            _ => Err(format!("unknown sampler {s:?}; expected ddpm or ddim")),
        }
    }
}

/// The noise schedule.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// Training steps.
    pub steps: usize,
    /// `alpha_bar` per step.
    pub alphas_cumprod: Vec<f64>,
}

impl Schedule {
    /// `squaredcos_cap_v2` (Nichol & Dhariwal's cosine schedule, betas capped at 0.999).
    pub fn squaredcos_cap_v2(steps: usize) -> Schedule {
        let ab = |t: f64| {
            ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                .cos()
                .powi(2)
        };
        let mut acc = 1.0;
        let alphas_cumprod = (0..steps)
            .map(|i| {
                let (t1, t2) = (i as f64 / steps as f64, (i + 1) as f64 / steps as f64);
                let beta = (1.0 - ab(t2) / ab(t1)).min(0.999);
                acc *= 1.0 - beta;
                acc
            })
            .collect();
        Schedule {
            steps,
            alphas_cumprod,
        }
    }

    fn ac(&self, t: i64) -> f64 {
        if t < 0 {
            1.0
        } else {
            self.alphas_cumprod[t as usize]
        }
    }

    /// `sqrt(ac[t]) x0 + sqrt(1 - ac[t]) noise` for per-sample steps `t` (`[B]` int64).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, t: &Tensor) -> Tensor {
        let ac = Tensor::from_slice(&self.alphas_cumprod)
            .to_kind(Kind::Float)
            .to_device(x0.device())
            .index_select(0, t);
        let shape: Vec<i64> = std::iter::once(-1)
            .chain(std::iter::repeat_n(1, x0.dim() - 1))
            .collect();
        let ac = ac.view(shape.as_slice());
        x0 * ac.sqrt() + noise * (ac.ones_like() - &ac).sqrt()
    }

    /// The inference time steps for `k` steps (diffusers' "leading" spacing), high to low.
    pub fn timesteps(&self, k: usize) -> Vec<i64> {
        let k = k.clamp(1, self.steps);
        let ratio = self.steps / k;
        (0..k).rev().map(|i| (i * ratio) as i64).collect()
    }

    /// One reverse step from `x_t` at `t` to the previous step `prev` given the predicted noise;
    /// `noise` is the fresh Gaussian for DDPM (unused by DDIM).
    pub fn step(
        &self,
        kind: SamplerKind,
        eps: &Tensor,
        t: i64,
        prev: i64,
        x_t: &Tensor,
        noise: &Tensor,
    ) -> Tensor {
        let (ac_t, ac_prev) = (self.ac(t), self.ac(prev));
        let x0 = ((x_t - eps * (1.0 - ac_t).sqrt()) / ac_t.sqrt()).clamp(-1.0, 1.0);
        match kind {
            SamplerKind::Ddim => x0 * ac_prev.sqrt() + eps * (1.0 - ac_prev).sqrt(),
            SamplerKind::Ddpm => {
                let alpha = ac_t / ac_prev;
                let beta = 1.0 - alpha;
                let c0 = ac_prev.sqrt() * beta / (1.0 - ac_t);
                let ct = alpha.sqrt() * (1.0 - ac_prev) / (1.0 - ac_t);
                let mean = x0 * c0 + x_t * ct;
                if t > 0 {
                    let var = ((1.0 - ac_prev) / (1.0 - ac_t) * beta).max(1e-20);
                    mean + noise * var.sqrt()
                } else {
                    mean
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_matches_diffusers() {
        // diffusers' betas_for_alpha_bar(100, "cosine"), evaluated in Python
        let s = Schedule::squaredcos_cap_v2(100);
        let want = [
            (0, 0.999_368_718_4),
            (50, 0.478_264_632_9),
            (99, 2.428_572_279e-7),
        ];
        for (i, v) in want {
            assert!(
                (s.alphas_cumprod[i] - v).abs() < 1e-9,
                "{i}: {}",
                s.alphas_cumprod[i]
            );
        }
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]));
        assert_eq!(s.timesteps(10), vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
    }

    #[test]
    fn exact_noise_prediction_recovers_the_sample() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        // with the true noise as the prediction, DDIM from pure x_t lands on x0
        let s = Schedule::squaredcos_cap_v2(100);
        tch::manual_seed(1);
        let x0 = Tensor::rand([3, 4], (Kind::Float, tch::Device::Cpu)) * 1.6 - 0.8;
        let noise = Tensor::randn([3, 4], (Kind::Float, tch::Device::Cpu));
        let t = 60i64;
        let xt = s.add_noise(&x0, &noise, &Tensor::from_slice(&[t, t, t]));
        let back = s.step(SamplerKind::Ddim, &noise, t, -1, &xt, &noise);
        assert!(back.allclose(&x0, 1e-4, 1e-4, false));
    }
}
