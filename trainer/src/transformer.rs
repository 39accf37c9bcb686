//! The diffusion-transformer denoiser (Diffusion Policy's `TransformerForDiffusion` with
//! `obs_as_cond`, `time_as_cond`, `causal_attn`, `n_cond_layers = 0`; REFERENCE §2).
//!
//! The condition sequence is `[time token, obs_0 … obs_{n_obs-1}]` (learned positions), passed
//! through a small MLP; the `horizon` noisy action tokens (learned positions) run through
//! pre-norm decoder layers — causal self-attention, cross-attention to the condition where action
//! token `i` may see the time token and observations `s ≤ i` (DP's memory mask), GELU FFN — then
//! LayerNorm and a linear head predict the noise of every token. Attention dropout is the
//! paper's 0.3.
//!
//! Initialisation is DP's `_init_weights`: every Linear weight N(0, 0.02) and bias 0, LayerNorm
//! 1 / 0, `pos_emb` and `cond_pos_emb` N(0, 0.02) (libtorch's default Kaiming-uniform Linear
//! init trains differently at this depth).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Shape of the decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    /// Width of an action.
    pub action_dim: usize,
    /// Width of an observation embedding.
    pub obs_dim: usize,
    /// Observation tokens (history length).
    pub n_obs: usize,
    /// Action tokens.
    pub horizon: usize,
    /// Decoder layers.
    pub layers: usize,
    /// Attention heads.
    pub heads: usize,
    /// Model width.
    pub width: usize,
    /// Attention / residual dropout.
    pub dropout: f64,
}

impl DecoderConfig {
    /// The paper's decoder (8 layers, 4 heads, width 256, dropout 0.3).
    pub fn paper(action_dim: usize, obs_dim: usize, n_obs: usize, horizon: usize) -> Self {
        DecoderConfig {
            action_dim,
            obs_dim,
            n_obs,
            horizon,
            layers: 8,
            heads: 4,
            width: 256,
            dropout: 0.3,
        }
    }
}

/// DP's Linear initialisation: weights N(0, 0.02), biases 0.
fn lin_cfg() -> nn::LinearConfig {
    nn::LinearConfig {
        ws_init: nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    }
}

fn linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    nn::linear(p, i, o, lin_cfg())
}

/// Whether the parameter `name` (a path in the decoder) is exempt from weight decay, as in DP's
/// `get_optim_groups`: biases, LayerNorm weights, `pos_emb` and `cond_pos_emb`.
pub fn no_weight_decay(name: &str) -> bool {
    let last = name.rsplit('.').next().unwrap_or(name);
    let module = name.rsplit('.').nth(1).unwrap_or("");
    last == "bias"
        || last == "pos_emb"
        || last == "cond_pos_emb"
        || (last == "weight" && (module.starts_with("norm") || module == "ln_f"))
}

#[derive(Debug)]
struct Attention {
    q: nn::Linear,
    kv: nn::Linear,
    out: nn::Linear,
    heads: i64,
}

impl Attention {
    fn new(p: nn::Path, d: i64, heads: i64) -> Attention {
        Attention {
            q: linear(&p / "q", d, d),
            kv: linear(&p / "kv", d, 2 * d),
            out: linear(&p / "out", d, d),
            heads,
        }
    }

    /// `x` `[B, T, d]` attends to `mem` `[B, S, d]`; `mask` `[T, S]` bool (true = allowed).
    fn forward(
        &self,
        x: &Tensor,
        mem: &Tensor,
        mask: &Tensor,
        dropout: f64,
        train: bool,
    ) -> Tensor {
        let (b, t, d) = x.size3().expect("[B, T, d]");
        let s = mem.size()[1];
        let h = self.heads;
        let split = |y: Tensor, n: i64| y.view([b, n, h, d / h]).transpose(1, 2);
        let q = split(x.apply(&self.q), t);
        let kv = mem.apply(&self.kv).chunk(2, -1);
        let (k, v) = (
            split(kv[0].shallow_clone(), s),
            split(kv[1].shallow_clone(), s),
        );
        let y = Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            Some(mask),
            if train { dropout } else { 0.0 },
            false,
            None::<f64>,
            false,
        );
        y.transpose(1, 2)
            .contiguous()
            .view([b, t, d])
            .apply(&self.out)
    }
}

#[derive(Debug)]
struct Layer {
    n1: nn::LayerNorm,
    sa: Attention,
    n2: nn::LayerNorm,
    ca: Attention,
    n3: nn::LayerNorm,
    f1: nn::Linear,
    f2: nn::Linear,
}

impl Layer {
    fn new(p: nn::Path, d: i64, heads: i64) -> Layer {
        let ln = |n: &str| nn::layer_norm(&p / n, vec![d], Default::default());
        Layer {
            n1: ln("norm1"),
            sa: Attention::new(&p / "self_attn", d, heads),
            n2: ln("norm2"),
            ca: Attention::new(&p / "cross_attn", d, heads),
            n3: ln("norm3"),
            f1: linear(&p / "ff1", d, 4 * d),
            f2: linear(&p / "ff2", 4 * d, d),
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        x: &Tensor,
        mem: &Tensor,
        causal: &Tensor,
        mem_mask: &Tensor,
        p: f64,
        train: bool,
    ) -> Tensor {
        let h = x.apply(&self.n1);
        let x = x + self.sa.forward(&h, &h, causal, p, train).dropout(p, train);
        let h = x.apply(&self.n2);
        let x = &x
            + self
                .ca
                .forward(&h, mem, mem_mask, p, train)
                .dropout(p, train);
        let h = x.apply(&self.n3);
        let ff = h
            .apply(&self.f1)
            .gelu("none")
            .dropout(p, train)
            .apply(&self.f2);
        x + ff.dropout(p, train)
    }
}

/// The denoiser.
#[derive(Debug)]
pub struct Decoder {
    cfg: DecoderConfig,
    input: nn::Linear,
    pos: Tensor,
    cond_obs: nn::Linear,
    cond_pos: Tensor,
    cond_mlp: (nn::Linear, nn::Linear),
    layers: Vec<Layer>,
    ln_f: nn::LayerNorm,
    head: nn::Linear,
}

/// `[B]` steps → `[B, d]` sinusoidal embedding (DP's `SinusoidalPosEmb`).
fn time_embedding(t: &Tensor, d: i64) -> Tensor {
    let half = d / 2;
    let scale = (10000f64).ln() / (half - 1) as f64;
    let freqs = (Tensor::arange(half, (Kind::Float, t.device())) * -scale).exp();
    let args = t.to_kind(Kind::Float).unsqueeze(1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], -1)
}

impl Decoder {
    /// A freshly initialised decoder under `p`.
    pub fn new(p: &nn::Path, cfg: DecoderConfig) -> Decoder {
        let d = cfg.width as i64;
        let init = nn::Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        Decoder {
            input: linear(p / "input_emb", cfg.action_dim as i64, d),
            pos: p.var("pos_emb", &[1, cfg.horizon as i64, d], init),
            cond_obs: linear(p / "cond_obs_emb", cfg.obs_dim as i64, d),
            cond_pos: p.var("cond_pos_emb", &[1, cfg.n_obs as i64 + 1, d], init),
            cond_mlp: (
                linear(p / "cond_mlp1", d, 4 * d),
                linear(p / "cond_mlp2", 4 * d, d),
            ),
            layers: (0..cfg.layers)
                .map(|i| Layer::new(p / format!("layer{i}"), d, cfg.heads as i64))
                .collect(),
            ln_f: nn::layer_norm(p / "ln_f", vec![d], Default::default()),
            head: linear(p / "head", d, cfg.action_dim as i64),
            cfg,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &DecoderConfig {
        &self.cfg
    }

    /// Predicted noise `[B, horizon, action_dim]` for noisy actions `sample`, steps `t` `[B]`
    /// and observation embeddings `obs` `[B, n_obs, obs_dim]`.
    pub fn forward(&self, sample: &Tensor, t: &Tensor, obs: &Tensor, train: bool) -> Tensor {
        let dev = sample.device();
        let (h, to) = (self.cfg.horizon as i64, self.cfg.n_obs as i64);
        let d = self.cfg.width as i64;
        let cond = Tensor::cat(
            &[
                time_embedding(t, d).unsqueeze(1),
                obs.to_kind(Kind::Float).apply(&self.cond_obs),
            ],
            1,
        ) + &self.cond_pos;
        let mem = cond.apply(&self.cond_mlp.0).mish().apply(&self.cond_mlp.1);
        let mut x = sample.apply(&self.input) + &self.pos;
        // causal self-attention; action i sees the time token and observations s - 1 <= i
        let ti = Tensor::arange(h, (Kind::Int64, dev));
        let si = Tensor::arange(to + 1, (Kind::Int64, dev));
        let causal = ti.unsqueeze(1).ge_tensor(&ti.unsqueeze(0));
        let mem_mask = ti.unsqueeze(1).ge_tensor(&(si.unsqueeze(0) - 1));
        for l in &self.layers {
            x = l.forward(&x, &mem, &causal, &mem_mask, self.cfg.dropout, train);
        }
        self.head.forward(&x.apply(&self.ln_f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn initialisation_and_weight_decay_groups_are_dps() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _d = Decoder::new(
            &(vs.root() / "decoder"),
            DecoderConfig::paper(10, 137, 16, 32),
        );
        let mut decayed = 0;
        for (name, t) in vs.variables() {
            let std = f64::try_from(t.std(true)).unwrap();
            let mean = f64::try_from(t.mean(Kind::Float)).unwrap();
            let last = name.rsplit('.').next().unwrap();
            let module = name.rsplit('.').nth(1).unwrap();
            let is_norm = module.starts_with("norm") || module == "ln_f";
            if last == "bias" {
                assert_eq!(
                    f64::try_from(t.abs().max()).unwrap(),
                    0.0,
                    "{name} starts at 0"
                );
            } else if is_norm {
                assert_eq!((mean, std), (1.0, 0.0), "{name} starts at 1");
            } else {
                // Linear weights and the position embeddings: N(0, 0.02)
                assert!(
                    (std - 0.02).abs() < 0.002 && mean.abs() < 0.002,
                    "{name}: mean {mean} std {std}"
                );
            }
            let exempt = last == "bias" || is_norm || last == "pos_emb" || last == "cond_pos_emb";
            assert_eq!(no_weight_decay(&name), exempt, "{name}");
            decayed += usize::from(!exempt);
        }
        // every Linear weight decays: input, cond_obs, 2 cond MLP, head + 8 layers x (q, kv, out) x 2 + ff1, ff2
        assert_eq!(decayed, 5 + 8 * 8);
    }
}
