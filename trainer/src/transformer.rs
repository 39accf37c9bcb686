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
//! Dropout in training draws its masks from [`MaskRng`], a counter-based generator in Rust seeded
//! from libtorch's generator at each forward pass (so a step stays a function of its seed, and
//! resume stays exact): libtorch's CPU `bernoulli_` draws its numbers one at a time through
//! mt19937 and took ~24 % of a training step (`perf`, 4 layers × 128, batch 64); the masks have
//! the same distribution (keep with probability `1 - p` to 2^-32, kept values scaled by
//! `1 / (1 - p)`), and attention dropout is applied to the attention weights as PyTorch's math
//! attention does. Evaluation uses libtorch's fused attention without dropout, unchanged.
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

static TORCH_DROPOUT: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Makes training forward passes use libtorch's dropout (`bernoulli_` masks, dropout inside
/// fused attention) instead of [`MaskRng`]'s — the reference of `ptpdata bench threads`.
pub fn use_torch_dropout(on: bool) {
    TORCH_DROPOUT.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// The dropout masks' generator (splitmix64; two 32-bit draws per step of the state).
#[derive(Debug)]
pub struct MaskRng(u64);

impl MaskRng {
    /// Seeded.
    pub fn new(seed: u64) -> MaskRng {
        MaskRng(seed ^ 0x6A09_E667_F3BC_C909)
    }

    /// Seeded from libtorch's generator (one draw).
    pub fn from_torch() -> MaskRng {
        let s = i64::try_from(Tensor::randint(
            i64::MAX,
            [1],
            (Kind::Int64, tch::Device::Cpu),
        ))
        .unwrap_or(0);
        MaskRng::new(s as u64)
    }

    fn next(&mut self) -> u64 {
        ptpdata_sampler::splitmix64(&mut self.0)
    }

    /// `x` with each element zeroed with probability `p`, the others scaled by `1 / (1 - p)`
    /// (PyTorch's `dropout` in training).
    pub fn dropout(&mut self, x: &Tensor, p: f64) -> Tensor {
        if p <= 0.0 {
            return x.shallow_clone();
        }
        if p >= 1.0 {
            return x.zeros_like();
        }
        let n = x.numel();
        let keep = ((1.0 - p) * 4_294_967_296.0) as u64;
        let scale = (1.0 / (1.0 - p)) as f32;
        let mut m = vec![0f32; n];
        let mut pairs = m.chunks_exact_mut(2);
        for pair in &mut pairs {
            let r = self.next();
            pair[0] = if (r & 0xFFFF_FFFF) < keep { scale } else { 0.0 };
            pair[1] = if (r >> 32) < keep { scale } else { 0.0 };
        }
        for v in pairs.into_remainder() {
            *v = if (self.next() & 0xFFFF_FFFF) < keep {
                scale
            } else {
                0.0
            };
        }
        let mask = Tensor::from_slice(&m)
            .view(x.size().as_slice())
            .to_device(x.device());
        x * mask
    }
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

    /// `x` `[B, T, d]` attends to `mem` `[B, S, d]`; `mask` `[T, S]` bool (true = allowed);
    /// attention dropout `p` with masks from `rng` in training.
    fn forward(
        &self,
        x: &Tensor,
        mem: &Tensor,
        mask: &Tensor,
        p: f64,
        rng: Option<&mut MaskRng>,
    ) -> Tensor {
        let (q, k, v) = self.heads_of(x, mem);
        let d = k.size()[3];
        let y = match rng.filter(|_| p > 0.0) {
            // PyTorch's math attention: softmax(q k^T / sqrt(dh) + mask), dropout, times v
            Some(rng) => {
                let scores = q.matmul(&k.transpose(-2, -1)) / (d as f64).sqrt();
                let scores = scores.masked_fill(&mask.logical_not(), f64::NEG_INFINITY);
                let att = scores.softmax(-1, Kind::Float);
                rng.dropout(&att, p).matmul(&v)
            }
            None => Tensor::scaled_dot_product_attention(
                &q,
                &k,
                &v,
                Some(mask),
                0.0,
                false,
                None::<f64>,
                false,
            ),
        };
        self.merge(&y)
    }

    /// Queries of `x` and keys, values of `mem`, split into heads: `[B, heads, T|S, d/heads]`.
    fn heads_of(&self, x: &Tensor, mem: &Tensor) -> (Tensor, Tensor, Tensor) {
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
        (q, k, v)
    }

    /// Heads `[B, heads, T, d/heads]` back to `[B, T, d]`, through the output projection.
    fn merge(&self, y: &Tensor) -> Tensor {
        let (b, h, t, dh) = y.size4().expect("[B, heads, T, d/heads]");
        y.transpose(1, 2)
            .contiguous()
            .view([b, t, h * dh])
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

    fn forward(
        &self,
        x: &Tensor,
        mem: &Tensor,
        causal: &Tensor,
        mem_mask: &Tensor,
        p: f64,
        mut rng: Option<&mut MaskRng>,
    ) -> Tensor {
        let drop = |y: Tensor, rng: &mut Option<&mut MaskRng>| match rng {
            Some(r) => r.dropout(&y, p),
            None => y,
        };
        let h = x.apply(&self.n1);
        let a = self.sa.forward(&h, &h, causal, p, rng.as_deref_mut());
        let x = x + drop(a, &mut rng);
        let h = x.apply(&self.n2);
        let a = self.ca.forward(&h, mem, mem_mask, p, rng.as_deref_mut());
        let x = &x + drop(a, &mut rng);
        let h = x.apply(&self.n3);
        let f = drop(h.apply(&self.f1).gelu("none"), &mut rng).apply(&self.f2);
        x + drop(f, &mut rng)
    }
}

impl Layer {
    /// [`Layer::forward`] in training with libtorch's dropout (the benchmark's reference).
    fn forward_torch_dropout(
        &self,
        x: &Tensor,
        mem: &Tensor,
        causal: &Tensor,
        mem_mask: &Tensor,
        p: f64,
    ) -> Tensor {
        let h = x.apply(&self.n1);
        let x = x + self.sa.forward_sdpa(&h, &h, causal, p).dropout(p, true);
        let h = x.apply(&self.n2);
        let x = &x + self.ca.forward_sdpa(&h, mem, mem_mask, p).dropout(p, true);
        let h = x.apply(&self.n3);
        let ff = h
            .apply(&self.f1)
            .gelu("none")
            .dropout(p, true)
            .apply(&self.f2);
        x + ff.dropout(p, true)
    }
}

impl Attention {
    /// Fused attention with its own dropout `p` (libtorch's).
    fn forward_sdpa(&self, x: &Tensor, mem: &Tensor, mask: &Tensor, p: f64) -> Tensor {
        let (q, k, v) = self.heads_of(x, mem);
        self.merge(&Tensor::scaled_dot_product_attention(
            &q,
            &k,
            &v,
            Some(mask),
            p,
            false,
            None::<f64>,
            false,
        ))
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
        if train && TORCH_DROPOUT.load(std::sync::atomic::Ordering::Relaxed) {
            // the reference: libtorch's own dropout (bernoulli_) and SDPA's attention dropout
            for l in &self.layers {
                x = l.forward_torch_dropout(&x, &mem, &causal, &mem_mask, self.cfg.dropout);
            }
            return self.head.forward(&x.apply(&self.ln_f));
        }
        let mut rng = (train && self.cfg.dropout > 0.0).then(MaskRng::from_torch);
        for l in &self.layers {
            x = l.forward(&x, &mem, &causal, &mem_mask, self.cfg.dropout, rng.as_mut());
        }
        self.head.forward(&x.apply(&self.ln_f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_masks_keep_1_minus_p_scaled_and_repeat_with_the_seed() {
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let x = Tensor::ones([1000, 101], (Kind::Float, tch::Device::Cpu));
        let y = MaskRng::new(5).dropout(&x, 0.3);
        let kept = f64::try_from(y.ne(0.0).to_kind(Kind::Float).mean(Kind::Float)).unwrap();
        assert!((kept - 0.7).abs() < 0.005, "kept {kept}");
        let mx = f64::try_from(y.max()).unwrap();
        assert!(
            (mx - 1.0 / 0.7).abs() < 1e-6,
            "kept values scaled by 1/(1-p): {mx}"
        );
        // the expectation is preserved, the same seed gives the same mask, another seed another
        assert!((f64::try_from(y.mean(Kind::Float)).unwrap() - 1.0).abs() < 0.01);
        assert!(y.equal(&MaskRng::new(5).dropout(&x, 0.3)));
        assert!(!y.equal(&MaskRng::new(6).dropout(&x, 0.3)));
        assert!(MaskRng::new(1).dropout(&x, 0.0).equal(&x));
        // in training the decoder's output depends on the seed of libtorch's generator only
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let dec = Decoder::new(
            &vs.root(),
            DecoderConfig {
                layers: 2,
                width: 32,
                ..DecoderConfig::paper(3, 4, 4, 8)
            },
        );
        let run = |seed: i64| {
            tch::manual_seed(seed);
            let s = Tensor::randn([2, 8, 3], (Kind::Float, tch::Device::Cpu));
            let o = Tensor::randn([2, 4, 4], (Kind::Float, tch::Device::Cpu));
            let t = Tensor::from_slice(&[3i64, 50]);
            dec.forward(&s, &t, &o, true)
        };
        assert!(run(9).equal(&run(9)));
        assert!(!run(9).equal(&run(10)));
    }

    #[test]
    fn initialisation_and_weight_decay_groups_are_dps() {
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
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
