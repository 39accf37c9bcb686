//! AdamW, the learning-rate schedule, gradient clipping and EMA weights — written out on tensors
//! (rather than tch's `nn::Optimizer`) so that every piece of optimiser state is a named tensor
//! that a checkpoint saves and a resume restores exactly.

use tch::{nn, Tensor};

/// One parameter group: its tensors, by name, and its weight decay.
pub struct Group {
    /// `(name, parameter)`.
    pub params: Vec<(String, Tensor)>,
    /// Decoupled weight decay.
    pub weight_decay: f64,
}

/// AdamW (Loshchilov & Hutter; PyTorch's `torch.optim.AdamW` update).
pub struct AdamW {
    groups: Vec<Group>,
    m: Vec<Vec<Tensor>>,
    v: Vec<Vec<Tensor>>,
    /// Betas.
    pub betas: (f64, f64),
    /// Epsilon.
    pub eps: f64,
    /// Updates done.
    pub step: u64,
}

impl AdamW {
    /// An optimiser over `groups`.
    pub fn new(groups: Vec<Group>, betas: (f64, f64)) -> AdamW {
        let zeros =
            |g: &Group| -> Vec<Tensor> { g.params.iter().map(|(_, p)| p.zeros_like()).collect() };
        AdamW {
            m: groups.iter().map(zeros).collect(),
            v: groups.iter().map(zeros).collect(),
            groups,
            betas,
            eps: 1e-8,
            step: 0,
        }
    }

    /// Clears the gradients.
    pub fn zero_grad(&mut self) {
        for g in &mut self.groups {
            for (_, p) in &mut g.params {
                p.zero_grad();
            }
        }
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self) -> f64 {
        tch::no_grad(|| {
            let mut sq = 0.0;
            for g in &self.groups {
                for (_, p) in &g.params {
                    let gr = p.grad();
                    if gr.defined() {
                        sq += f64::try_from(gr.square().sum(tch::Kind::Double)).unwrap_or(0.0);
                    }
                }
            }
            sq.sqrt()
        })
    }

    /// Scales the gradients so that their global L2 norm is at most `max`; returns the norm
    /// before clipping.
    pub fn clip_grad_norm(&mut self, max: f64) -> f64 {
        let norm = self.grad_norm();
        tch::no_grad(|| {
            if norm > max {
                let s = max / (norm + 1e-6);
                for g in &self.groups {
                    for (_, p) in &g.params {
                        let mut gr = p.grad();
                        if gr.defined() {
                            let _ = gr.g_mul_scalar_(s);
                        }
                    }
                }
            }
            norm
        })
    }

    /// One update at learning rate `lr`.
    pub fn step(&mut self, lr: f64) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let (c1, c2) = (
            1.0 - b1.powi(self.step as i32),
            1.0 - b2.powi(self.step as i32),
        );
        tch::no_grad(|| {
            for (gi, g) in self.groups.iter_mut().enumerate() {
                for (pi, (_, p)) in g.params.iter_mut().enumerate() {
                    let gr = p.grad();
                    if !gr.defined() {
                        continue;
                    }
                    let (m, v) = (&mut self.m[gi][pi], &mut self.v[gi][pi]);
                    // m += (1 - b1)(g - m), v += (1 - b2)(g² - v): one kernel each
                    let _ = m.lerp_(&gr, 1.0 - b1);
                    let _ = v.lerp_(&gr.square(), 1.0 - b2);
                    if g.weight_decay != 0.0 {
                        let _ = p.g_mul_scalar_(1.0 - lr * g.weight_decay);
                    }
                    // p -= lr/c1 · m / (sqrt(v / c2) + eps)
                    let mut denom = v.sqrt();
                    let _ = denom.g_div_scalar_(c2.sqrt()).g_add_scalar_(self.eps);
                    let _ = p.addcdiv_(&(&*m * (-lr / c1)), &denom);
                }
            }
        });
    }

    /// The moment tensors, named `m/<param>` and `v/<param>`, for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (gi, g) in self.groups.iter().enumerate() {
            for (pi, (name, _)) in g.params.iter().enumerate() {
                out.push((format!("m/{name}"), self.m[gi][pi].shallow_clone()));
                out.push((format!("v/{name}"), self.v[gi][pi].shallow_clone()));
            }
        }
        out
    }

    /// Restores the moments saved by [`AdamW::state`]; fails on a missing or misshapen one.
    pub fn load_state(
        &mut self,
        state: &std::collections::HashMap<String, Tensor>,
    ) -> Result<(), String> {
        for (gi, g) in self.groups.iter().enumerate() {
            for (pi, (name, p)) in g.params.iter().enumerate() {
                for (kind, dst) in [("m", &mut self.m[gi][pi]), ("v", &mut self.v[gi][pi])] {
                    let src = state
                        .get(&format!("{kind}/{name}"))
                        .ok_or_else(|| format!("optimizer state has no {kind}/{name}"))?;
                    if src.size() != p.size() {
                        return Err(format!(
                            "optimizer state {kind}/{name} has shape {:?}, the parameter {:?}",
                            src.size(),
                            p.size()
                        ));
                    }
                    tch::no_grad(|| dst.copy_(src));
                }
            }
        }
        Ok(())
    }
}

/// Cosine decay to 0 after a linear warm-up (diffusers' `get_cosine_schedule_with_warmup`),
/// for the optimiser step `step` (0-based). As diffusers' `LambdaLR` has it, step 0 runs at
/// `lr_lambda(0) = 0` and step `k < warmup` at `base · k / warmup` (before 2026-12-22 this was
/// `(k + 1) / warmup`, one step ahead; found by the training-step parity test).
pub fn cosine_lr(base: f64, step: u64, warmup: u64, total: u64) -> f64 {
    if step < warmup {
        return base * step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// Exponential moving average of the weights (Diffusion Policy's `EMAModel`: decay
/// `1 - (1 + step)^-power`, at most `max_decay`).
pub struct Ema {
    /// Averaged copies, by parameter name.
    pub shadow: Vec<(String, Tensor)>,
    /// Power.
    pub power: f64,
    /// Largest decay.
    pub max_decay: f64,
}

impl Ema {
    /// Starts from the current weights of `vs`.
    pub fn new(vs: &nn::VarStore, power: f64, max_decay: f64) -> Ema {
        let mut shadow: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .map(|(n, t)| (n, t.detach().copy()))
            .collect();
        shadow.sort_by(|a, b| a.0.cmp(&b.0));
        Ema {
            shadow,
            power,
            max_decay,
        }
    }

    /// Decay of the update after optimisation step `step` (1-based: the trainer calls
    /// [`Ema::update`] after its step counter moved on). Diffusion Policy's `EMAModel.step`
    /// computes `get_decay(optimization_step)` with its own counter, which counts the calls
    /// *before* this one (0 at the first), as `max(0, optimization_step - update_after_step - 1)`:
    /// so the first two updates copy the weights (decay 0) and the third decays by
    /// `1 - 2^-power`. (Before 2026-12-22 the second update already decayed by that: one step
    /// ahead, found by the training-step parity test.)
    pub fn decay(&self, step: u64) -> f64 {
        let calls_before = step.saturating_sub(1);
        let step = calls_before.saturating_sub(1) as f64; // update_after_step = 0
        if step <= 0.0 {
            return 0.0;
        }
        (1.0 - (1.0 + step).powf(-self.power)).clamp(0.0, self.max_decay)
    }

    /// Moves the averages towards the current weights of `vs`.
    pub fn update(&mut self, vs: &nn::VarStore, step: u64) {
        let d = self.decay(step);
        let vars = vs.variables();
        tch::no_grad(|| {
            for (n, s) in &mut self.shadow {
                if let Some(p) = vars.get(n) {
                    // s = d·s + (1 - d)·p in one kernel
                    let _ = s.lerp_(p, 1.0 - d);
                }
            }
        });
    }

    /// Copies the averages into `vs` (for evaluation or export).
    pub fn copy_to(&self, vs: &nn::VarStore) {
        let vars = vs.variables();
        tch::no_grad(|| {
            for (n, s) in &self.shadow {
                if let Some(p) = vars.get(n) {
                    let mut p = p.shallow_clone();
                    p.copy_(s);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_shape() {
        // diffusers: the first step at lr_lambda(0) = 0, step k of the warm-up at k / warmup
        assert_eq!(cosine_lr(1.0, 0, 10, 100), 0.0);
        assert!((cosine_lr(1.0, 1, 10, 100) - 0.1).abs() < 1e-12);
        assert!((cosine_lr(1.0, 9, 10, 100) - 0.9).abs() < 1e-12);
        assert!((cosine_lr(1.0, 10, 10, 100) - 1.0).abs() < 1e-12);
        assert!(cosine_lr(1.0, 100, 10, 100).abs() < 1e-12);
        assert!((cosine_lr(1.0, 55, 10, 100) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn adamw_minimises_a_quadratic_like_pytorch() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        // one parameter, f = (p - 3)^2, lr 0.1: PyTorch's AdamW(lr=0.1, betas=(0.9, 0.95),
        // weight_decay=0) moves p by ~lr per step at first
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let p = vs.root().zeros("p", &[1]);
        let mut opt = AdamW::new(
            vec![Group {
                params: vec![("p".into(), p.shallow_clone())],
                weight_decay: 0.0,
            }],
            (0.9, 0.95),
        );
        opt.zero_grad();
        (&p - 3.0).square().sum(tch::Kind::Float).backward();
        opt.step(0.1);
        assert!((f64::try_from(&p).unwrap() - 0.1).abs() < 1e-6);
        for _ in 0..300 {
            opt.zero_grad();
            (&p - 3.0).square().sum(tch::Kind::Float).backward();
            opt.step(0.1);
        }
        assert!((f64::try_from(&p).unwrap() - 3.0).abs() < 0.05);
    }

    #[test]
    fn ema_decay_ramps_up() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let e = Ema::new(&vs, 0.75, 0.9999);
        assert_eq!(e.decay(0), 0.0);
        assert!(e.decay(10) > 0.5 && e.decay(10) < e.decay(1000));
        assert!(e.decay(u64::MAX / 2) <= 0.9999);
    }
}
