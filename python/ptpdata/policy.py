"""A trained ptpdata policy in PyTorch: the decoder as Diffusion Policy's
``TransformerForDiffusion`` (obs as condition, time as condition, causal attention,
``n_cond_layers = 0``), the noise schedule, the normalisers, sampling (DDPM / DDIM) and PTP's
self-verification — loaded from a run's ``checkpoint/weights.safetensors`` and ``config.json``.

It is the same computation as the Rust trainer's (``trainer/src/transformer.rs``,
``diffusion.rs``, ``policy.rs``), written with ``torch.nn.TransformerDecoderLayer`` as DP writes
it, so a DP user can drop it into their own code; ``python/tests/test_policy.py`` checks it
against ``ptpdata predict --dump``: the denoiser's output on the same inputs to ~1e-5, and the
same verified choice from the same candidates.
"""

from __future__ import annotations

import json
import math
import os
import struct
from typing import Dict, Optional, Sequence

import numpy as np

import ptpdata

torch = ptpdata._torch("ptpdata.policy")
nn = torch.nn

__all__ = ["TransformerForDiffusion", "Normalizer", "Schedule", "PTPPolicy", "load_policy",
           "read_safetensors", "FrameEncoder", "DeployedPolicy"]


def read_safetensors(path: "str | os.PathLike[str]") -> Dict[str, torch.Tensor]:
    """The tensors of a safetensors file (8-byte header length, JSON header, raw little-endian
    data), without the ``safetensors`` package."""
    dtypes = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64,
              "I32": np.int32, "U8": np.uint8, "BOOL": np.bool_}
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 8:
        raise ValueError(f"{path}: not a safetensors file (too short)")
    (n,) = struct.unpack("<Q", data[:8])
    try:
        header = json.loads(data[8 : 8 + n])
    except ValueError as e:
        raise ValueError(f"{path}: not a safetensors file ({e})") from None
    base = 8 + n
    out = {}
    for name, meta in header.items():
        if name == "__metadata__":
            continue
        if meta["dtype"] not in dtypes:
            raise ValueError(f"{path}: tensor {name!r} has dtype {meta['dtype']}, not supported here")
        a, b = meta["data_offsets"]
        arr = np.frombuffer(data, dtype=dtypes[meta["dtype"]], count=(b - a) // np.dtype(dtypes[meta["dtype"]]).itemsize,
                            offset=base + a).reshape(meta["shape"])
        out[name] = torch.from_numpy(arr.copy())
    return out


class SinusoidalPosEmb(nn.Module):
    """DP's time embedding: ``[sin(t f), cos(t f)]``, ``f = exp(-ln(10000) k / (half - 1))``."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=torch.float32) * -scale)
        args = x.float()[:, None] * freqs[None, :]
        return torch.cat((args.sin(), args.cos()), dim=-1)


class TransformerForDiffusion(nn.Module):
    """Diffusion Policy's ``TransformerForDiffusion`` in the configuration PTP uses."""

    def __init__(self, input_dim: int, output_dim: int, horizon: int, n_obs_steps: int,
                 cond_dim: int, n_layer: int = 8, n_head: int = 4, n_emb: int = 256,
                 p_drop_attn: float = 0.3):
        super().__init__()
        self.horizon, self.n_obs_steps = horizon, n_obs_steps
        t_cond = 1 + n_obs_steps
        self.input_emb = nn.Linear(input_dim, n_emb)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, n_emb))
        self.time_emb = SinusoidalPosEmb(n_emb)
        self.cond_obs_emb = nn.Linear(cond_dim, n_emb)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, t_cond, n_emb))
        self.encoder = nn.Sequential(nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb))
        layer = nn.TransformerDecoderLayer(d_model=n_emb, nhead=n_head, dim_feedforward=4 * n_emb,
                                           dropout=p_drop_attn, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.decoder = nn.TransformerDecoder(decoder_layer=layer, num_layers=n_layer)
        # causal self-attention; action token i sees the time token and observations s - 1 <= i
        causal = torch.tril(torch.ones(horizon, horizon, dtype=torch.bool))
        t, s = torch.meshgrid(torch.arange(horizon), torch.arange(t_cond), indexing="ij")
        memory = t >= (s - 1)
        neg = lambda m: torch.zeros(m.shape).masked_fill(~m, float("-inf"))
        self.register_buffer("mask", neg(causal), persistent=False)
        self.register_buffer("memory_mask", neg(memory), persistent=False)
        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, output_dim)

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``sample [B, horizon, action_dim]``, ``timestep [B]`` (or a scalar), ``cond
        [B, n_obs, obs_dim]`` → predicted noise ``[B, horizon, action_dim]``."""
        if not torch.is_tensor(timestep) or timestep.dim() == 0:
            timestep = torch.as_tensor(timestep, device=sample.device).expand(sample.shape[0])
        cond_emb = torch.cat([self.time_emb(timestep).unsqueeze(1), self.cond_obs_emb(cond.float())], dim=1)
        memory = self.encoder(cond_emb + self.cond_pos_emb[:, : cond_emb.shape[1]])
        x = self.input_emb(sample) + self.pos_emb[:, : sample.shape[1]]
        x = self.decoder(tgt=x, memory=memory, tgt_mask=self.mask, memory_mask=self.memory_mask)
        return self.head(self.ln_f(x))

    def load_ptpdata_weights(self, weights: Dict[str, torch.Tensor], prefix: str = "decoder.") -> None:
        """Loads the Rust trainer's tensors (``layerK.self_attn.q`` / ``.kv`` / ``.out``,
        ``ff1``/``ff2``, ``cond_mlp1``/``cond_mlp2``, …) into DP's module names."""
        w = {k[len(prefix):]: v for k, v in weights.items() if k.startswith(prefix)}
        sd = {}
        for a, b in [("input_emb", "input_emb"), ("cond_obs_emb", "cond_obs_emb"), ("encoder.0", "cond_mlp1"),
                     ("encoder.2", "cond_mlp2"), ("ln_f", "ln_f"), ("head", "head")]:
            sd[f"{a}.weight"], sd[f"{a}.bias"] = w.pop(f"{b}.weight"), w.pop(f"{b}.bias")
        sd["pos_emb"], sd["cond_pos_emb"] = w.pop("pos_emb"), w.pop("cond_pos_emb")
        for i in range(len(self.decoder.layers)):
            p, q = f"decoder.layers.{i}", f"layer{i}"
            for att, mine in (("self_attn", "self_attn"), ("multihead_attn", "cross_attn")):
                for kind in ("weight", "bias"):
                    sd[f"{p}.{att}.in_proj_{kind}"] = torch.cat(
                        [w.pop(f"{q}.{mine}.q.{kind}"), w.pop(f"{q}.{mine}.kv.{kind}")], 0)
                    sd[f"{p}.{att}.out_proj.{kind}"] = w.pop(f"{q}.{mine}.out.{kind}")
            for a, b in (("linear1", "ff1"), ("linear2", "ff2"), ("norm1", "norm1"), ("norm2", "norm2"),
                         ("norm3", "norm3")):
                sd[f"{p}.{a}.weight"], sd[f"{p}.{a}.bias"] = w.pop(f"{q}.{b}.weight"), w.pop(f"{q}.{b}.bias")
        if w:
            raise ValueError(f"tensors of the checkpoint this module has no place for: {sorted(w)}")
        self.load_state_dict(sd, strict=True)


class Normalizer(nn.Module):
    """``normalised = x * scale + offset`` per dimension (DP's ``SingleFieldLinearNormalizer``)."""

    def __init__(self, scale: Sequence[float], offset: Sequence[float], layout: str = "minmax"):
        super().__init__()
        self.register_buffer("scale", torch.tensor(scale, dtype=torch.float32))
        self.register_buffer("offset", torch.tensor(offset, dtype=torch.float32))
        self.layout = layout

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale


class Schedule:
    """``squaredcos_cap_v2`` (diffusers' cosine schedule, betas capped at 0.999), DDPM and DDIM
    (eta 0) steps with diffusers' "leading" spacing, ``x0`` clipped to [-1, 1]."""

    def __init__(self, steps: int = 100):
        ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
        acc, self.alphas_cumprod = 1.0, []
        for i in range(steps):
            beta = min(1 - ab((i + 1) / steps) / ab(i / steps), 0.999)
            acc *= 1 - beta
            self.alphas_cumprod.append(acc)
        self.steps = steps

    def ac(self, t: int) -> float:
        return 1.0 if t < 0 else self.alphas_cumprod[t]

    def timesteps(self, k: int) -> list:
        k = max(1, min(k, self.steps))
        ratio = self.steps // k
        return [i * ratio for i in reversed(range(k))]

    def step(self, kind: str, eps, t: int, prev: int, x_t, noise):
        ac_t, ac_prev = self.ac(t), self.ac(prev)
        x0 = ((x_t - eps * math.sqrt(1 - ac_t)) / math.sqrt(ac_t)).clamp(-1.0, 1.0)
        if kind == "ddim":
            return x0 * math.sqrt(ac_prev) + eps * math.sqrt(1 - ac_prev)
        alpha = ac_t / ac_prev
        beta = 1 - alpha
        c0 = math.sqrt(ac_prev) * beta / (1 - ac_t)
        ct = math.sqrt(alpha) * (1 - ac_prev) / (1 - ac_t)
        mean = x0 * c0 + x_t * ct
        if t > 0:
            var = max((1 - ac_prev) / (1 - ac_t) * beta, 1e-20)
            return mean + noise * math.sqrt(var)
        return mean


class PTPPolicy(nn.Module):
    """A trained PTP policy: decoder, normalisers, schedule, self-verified prediction."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        d = config["decoder"]
        self.n_obs, self.horizon, self.action_dim, self.obs_dim = d["n_obs"], d["horizon"], d["action_dim"], d["obs_dim"]
        self.model = TransformerForDiffusion(d["action_dim"], d["action_dim"], d["horizon"], d["n_obs"],
                                             d["obs_dim"], d["layers"], d["heads"], d["width"], d["dropout"])
        n = config["normalizer"]
        self.normalizer = Normalizer(n["scale"], n["offset"], n.get("layout", "minmax"))
        o = config.get("obs_normalizer")
        self.obs_normalizer = Normalizer(o["scale"], o["offset"], o.get("layout", "minmax")) if o else None
        self.schedule = Schedule(config["diffusion_steps"])
        self.eval()

    @property
    def device(self) -> torch.device:
        return self.model.head.weight.device

    def _obs(self, obs, obs_is_pad=None) -> torch.Tensor:
        """``obs`` (store units) as ``[B, n_obs, obs_dim]``, padded frames replaced as the trainer
        pads (the nearest real frame: the first one for frames before an episode's start),
        normalised; a single history ``[n_obs, obs_dim]`` becomes ``B = 1``."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        want = f"[n_obs={self.n_obs}, obs_dim={self.obs_dim}] or [B, {self.n_obs}, {self.obs_dim}]"
        if o.dim() == 2 and tuple(o.shape) == (self.n_obs, self.obs_dim):
            o = o.unsqueeze(0)
        elif o.dim() != 3 or tuple(o.shape[1:]) != (self.n_obs, self.obs_dim):
            raise ValueError(f"obs_history has shape {tuple(o.shape)}; expected {want} "
                             "(the last n_obs observations, oldest first, in store units)")
        if obs_is_pad is not None:
            pad = torch.as_tensor(obs_is_pad, dtype=torch.bool, device=self.device).reshape(-1, self.n_obs)
            if pad.shape[0] != o.shape[0]:
                raise ValueError(f"obs_is_pad has {pad.shape[0]} rows for {o.shape[0]} histories")
            real = ~pad
            if not bool(real.any(dim=1).all()):
                raise ValueError("obs_is_pad marks every frame of a history as padding")
            pos = torch.arange(self.n_obs, device=self.device).expand_as(pad)
            before = torch.where(real, pos, torch.full_like(pos, -1)).cummax(dim=1).values
            first = real.int().argmax(dim=1, keepdim=True).expand_as(pos)
            src = torch.where(real, pos, torch.where(before >= 0, before, first))
            o = o.gather(1, src.unsqueeze(-1).expand_as(o))
        return self.obs_normalizer.normalize(o) if self.obs_normalizer is not None else o

    def forward(self, sample, timestep, obs):
        """The denoiser on normalised actions, with ``obs [B, n_obs, obs_dim]`` as the trainer saw
        it (the observation normaliser applied here)."""
        o = obs.float()
        if self.obs_normalizer is not None:
            o = self.obs_normalizer.normalize(o)
        return self.model(sample, timestep, o)

    def _generator(self, seed: int, generator: Optional[torch.Generator]) -> torch.Generator:
        # A generator of its own: the caller's global RNG is never touched. On the CPU a fresh
        # generator seeded with ``seed`` draws what the Rust side draws from libtorch's seeded one.
        if generator is not None:
            return generator
        return torch.Generator(device=self.device).manual_seed(int(seed))

    @torch.no_grad()
    def sample(self, obs, n: int = 1, steps: int = 100, sampler: str = "ddpm", seed: int = 0,
               generator: Optional[torch.Generator] = None, obs_is_pad=None) -> torch.Tensor:
        """``n`` normalised action sequences per observation history: ``obs [n_obs, obs_dim]``
        → ``[n, horizon, action_dim]``, ``obs [B, n_obs, obs_dim]`` → ``[B, n, horizon,
        action_dim]`` (store units in; ``obs_is_pad [B, n_obs]`` marks frames before an episode's
        start). The noise comes from ``generator``, or from a generator seeded with ``seed``;
        the global RNG is left alone."""
        if sampler not in ("ddpm", "ddim"):
            raise ValueError(f"sampler={sampler!r}: expected 'ddpm' or 'ddim'")
        single = torch.as_tensor(obs).dim() == 2
        o = self._obs(obs, obs_is_pad)
        b = o.shape[0]
        g = self._generator(seed, generator)
        o = o.repeat_interleave(n, dim=0)
        shape = (b * n, self.horizon, self.action_dim)
        x = torch.randn(shape, device=self.device, generator=g)
        ts = self.schedule.timesteps(steps)
        for i, t in enumerate(ts):
            prev = ts[i + 1] if i + 1 < len(ts) else -1
            tt = torch.full((b * n,), t, dtype=torch.int64, device=self.device)
            eps = self.model(x, tt, o)
            noise = torch.randn(shape, device=self.device, generator=g)
            x = self.schedule.step(sampler, eps, t, prev, x, noise)
        x = x.reshape(b, n, self.horizon, self.action_dim)
        return x[0] if single else x

    def verify(self, samples: torch.Tensor, past_normalized: torch.Tensor, past_is_pad=None):
        """PTP's self-verification: the MSE of each sample's predicted past (the tokens just before
        the current one) against the executed past (normalised, oldest first). One history:
        ``samples [n, H, D]``, ``past [k, D]`` → ``(scores [n], chosen: int)``; a batch:
        ``samples [B, n, H, D]``, ``past [B, k, D]`` (``past_is_pad [B, k]`` where no action was
        executed yet) → ``(scores [B, n], chosen [B])``; with no executed past the scores are 0
        and the first sample is kept."""
        single = samples.dim() == 3
        s = samples.unsqueeze(0) if single else samples
        p = past_normalized.reshape(s.shape[0], -1, s.shape[-1]) if past_normalized.numel() else \
            past_normalized.reshape(s.shape[0], 0, s.shape[-1])
        k = p.shape[1]
        if k == 0:
            scores = torch.zeros(s.shape[:2], device=s.device)
        else:
            first = self.n_obs - 1 - k
            pred = s[:, :, first : first + k]
            real = torch.ones(s.shape[0], k, dtype=torch.bool, device=s.device) if past_is_pad is None else \
                ~torch.as_tensor(past_is_pad, dtype=torch.bool, device=s.device).reshape(s.shape[0], k)
            err = ((pred - p.unsqueeze(1)) ** 2).mean(dim=-1) * real.unsqueeze(1)
            scores = err.sum(dim=-1) / real.sum(dim=-1, keepdim=True).clamp(min=1)
        chosen = scores.argmin(dim=-1)
        if single:
            return scores[0], int(chosen[0])
        return scores, chosen

    @torch.no_grad()
    def predict(self, obs_history, executed_past=None, samples: int = 8, steps: int = 100,
                sampler: str = "ddpm", action_steps: int = 1, seed: int = 0,
                generator: Optional[torch.Generator] = None, obs_is_pad=None,
                past_is_pad=None) -> dict:
        """Self-verified inference (REFERENCE §3): ``samples`` sequences per history in one
        batch; the one whose predicted past best matches ``executed_past`` is kept, and its next
        ``action_steps`` actions are returned in store units.

        Shapes (store units, oldest first):

        - one history: ``obs_history [n_obs, obs_dim]``, ``executed_past [k, action_dim]`` with
          ``k <= n_obs - 1`` (the actions executed before the current step) → ``actions
          [action_steps, action_dim]``, ``chosen`` an int, ``scores [n]``, ``candidates [n,
          horizon, action_dim]`` (normalised);
        - a batch: ``obs_history [B, n_obs, obs_dim]`` with ``obs_is_pad [B, n_obs]`` (True for
          frames before an episode's start: they are replaced by its first frame, as in
          training), ``executed_past [B, k, action_dim]`` with ``past_is_pad [B, k]`` → ``actions
          [B, action_steps, action_dim]``, ``chosen [B]``, ``scores [B, n]``, ``candidates [B,
          n, horizon, action_dim]``.

        With no executed past anywhere one sample is drawn. The noise comes from ``generator``
        or from a generator of its own seeded with ``seed``: the global RNG is not touched."""
        single = torch.as_tensor(obs_history).dim() == 2
        b = 1 if single else torch.as_tensor(obs_history).shape[0]
        if executed_past is None:
            past = torch.zeros(b, 0, self.action_dim, device=self.device)
        else:
            past = torch.as_tensor(executed_past, dtype=torch.float32, device=self.device)
            past = past.reshape(1, -1, self.action_dim) if single else past.reshape(b, -1, self.action_dim)
        k = past.shape[1]
        if k > self.n_obs - 1:
            raise ValueError(f"the executed past has {k} actions; this policy compares at most {self.n_obs - 1}")
        if past_is_pad is not None:
            past_is_pad = torch.as_tensor(past_is_pad, dtype=torch.bool, device=self.device).reshape(b, k)
        any_past = k > 0 and (past_is_pad is None or bool((~past_is_pad).any()))
        n = max(1, samples) if any_past else 1
        xs = self.sample(obs_history if not single else torch.as_tensor(obs_history).unsqueeze(0), n, steps,
                         sampler, seed, generator, obs_is_pad)
        scores, chosen = self.verify(xs, self.normalizer.normalize(past), past_is_pad)
        start = self.n_obs - 1
        end = min(start + max(1, action_steps), self.horizon)
        picked = xs[torch.arange(b, device=xs.device), chosen, start:end]
        actions = self.normalizer.unnormalize(picked)
        if single:
            return {"actions": actions[0], "chosen": int(chosen[0]), "scores": scores[0], "samples": n,
                    "candidates": xs[0]}
        return {"actions": actions, "chosen": chosen, "scores": scores, "samples": n, "candidates": xs}


class FrameEncoder(nn.Module):
    """The frame encoder of a cache entry, as the cache was built: each image feature through
    :func:`ptpdata.preprocess` with the entry's settings (bit for bit the Rust side's), the
    module (a stage-1 TorchScript export, a Python module of ``pt.build_cache``, or nothing for an
    identity cache), then the ``append`` features concatenated. ``forward(observation)`` takes
    a dict of store features — images ``uint8 [..., H, W, C]``, low-dim ``[..., d]`` — and
    returns the embeddings ``[..., dim]`` the decoder was trained on."""

    def __init__(self, spec: dict, module: Optional[nn.Module], kind: str):
        super().__init__()
        self.spec, self.kind = spec, kind
        self.module = module
        self.images = list(spec.get("images") or [])
        self.lowdim = list(spec.get("lowdim") or [])
        self.append = list(spec.get("append") or [])

    def _features(self):
        return [im["feature"] for im in self.images] + self.lowdim + self.append

    @torch.no_grad()
    def forward(self, observation: Dict[str, "np.ndarray | torch.Tensor"]) -> torch.Tensor:
        import ptpdata

        missing = [k for k in self._features() if k not in observation]
        if missing:
            raise KeyError(f"the observation lacks {missing}; this encoder takes {self._features()}")
        device = next((p.device for p in self.module.parameters()), torch.device("cpu")) \
            if isinstance(self.module, nn.Module) else torch.device("cpu")
        lead = None
        inputs = []
        for im in self.images:
            x = torch.as_tensor(np.asarray(observation[im["feature"]]))
            lead = x.shape[:-3]
            x = x.reshape(-1, *x.shape[-3:])
            inputs.append(ptpdata.preprocess(x, resize=im.get("resize"), crop=im.get("crop"),
                                             mean=im.get("mean"), std=im.get("std")).to(device))
        flat = lambda k: torch.as_tensor(np.asarray(observation[k], dtype=np.float32))
        if self.lowdim:
            parts = [flat(k) for k in self.lowdim]
            lead = parts[0].shape[:-1] if lead is None else lead
            inputs.append(torch.cat([p.reshape(-1, p.shape[-1]) for p in parts], -1).to(device))
        outs = []
        if self.module is not None and inputs:
            y = self.module(*inputs)
            outs.append(y.reshape(y.shape[0], -1).float().cpu())
        for k in self.append:
            a = flat(k)
            lead = a.shape[:-1] if lead is None else lead
            outs.append(a.reshape(-1, a.shape[-1]))
        z = torch.cat(outs, -1)
        return z.reshape(*lead, z.shape[-1])


class DeployedPolicy(nn.Module):
    """A trained run and the frame encoder of its cache: raw camera frames and low-dim state in,
    actions out (see :func:`load_policy` with ``store=``)."""

    def __init__(self, policy: "PTPPolicy", encoder: FrameEncoder):
        super().__init__()
        self.policy, self.encoder = policy, encoder

    def encode(self, observation: Dict[str, "np.ndarray | torch.Tensor"]) -> torch.Tensor:
        """Embeddings ``[..., dim]`` of raw observations (images ``uint8 [..., H, W, C]``)."""
        return self.encoder(observation)

    @torch.no_grad()
    def predict(self, observation_history: Dict[str, "np.ndarray | torch.Tensor"], executed_past=None,
                **kwargs) -> dict:
        """:meth:`PTPPolicy.predict` on raw observations: each feature ``[n_obs, ...]`` (or ``[B,
        n_obs, ...]``), oldest first, at the run's history stride; the other arguments are
        ``predict``'s (``samples``, ``steps``, ``sampler``, ``obs_is_pad``, ``past_is_pad``, …)."""
        return self.policy.predict(self.encode(observation_history), executed_past, **kwargs)


def _cache_encoder(store, key: str, encoder) -> FrameEncoder:
    """The :class:`FrameEncoder` of cache entry ``key`` of ``store``."""
    path = os.path.join(os.fspath(store), "cache", key, "manifest.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: the run was trained on cache {key}, which {store} does not have "
                                "(pass the store the run was trained from)")
    with open(path) as f:
        m = json.load(f)
    info, spec = m["encoder"], m["preprocessing"]["spec"]
    kind = info["kind"]
    module = None
    if isinstance(encoder, nn.Module):
        module = encoder
        if kind == "pytorch":
            from ptpdata.torch import module_hash

            if module_hash(module) != info["checkpoint_blake3"]:
                raise ValueError(f"the module given is not the one cache {key} was built with "
                                 f"(module_hash differs from {info['checkpoint_blake3'][:12]}…)")
    elif kind == "torchscript":
        pt_path = os.fspath(encoder) if encoder is not None else info.get("path")
        if not pt_path or not os.path.isfile(pt_path):
            raise FileNotFoundError(f"cache {key}'s encoder {pt_path!r} is not there: pass encoder=PATH "
                                    "(the stage-1 run's checkpoint/encoder.pt)")
        module = torch.jit.load(pt_path, map_location="cpu").eval()
    elif kind == "pytorch":
        raise ValueError(f"cache {key} was built by a Python module ({info.get('spec_source')}): pass it "
                         "as encoder=module")
    elif kind != "identity":
        raise ValueError(f"cache {key} has an encoder of kind {kind!r}, which Python cannot run")
    if isinstance(module, nn.Module):
        module.eval()
    return FrameEncoder(spec, module, kind)


def load_policy(run: "str | os.PathLike[str]", device: "str | torch.device" = "cpu", store=None,
                encoder=None) -> "PTPPolicy | DeployedPolicy":
    """Loads a run of ``ptpdata train decoder`` (its directory or its ``checkpoint/``): the EMA
    weights, the normalisers and the schedule, as a :class:`PTPPolicy` in eval mode, which acts
    on embeddings.

    With ``store=`` (the store the run was trained from, which holds its cache entry) it returns a
    :class:`DeployedPolicy` that acts on raw observations: the entry's frame encoder — an
    identity cache's feature concatenation, the stage-1 TorchScript export the entry names (or
    ``encoder=PATH``), or for an entry ``pt.build_cache`` made the module itself
    (``encoder=module``, checked against the entry's hash) — with the entry's image
    preprocessing, bit for bit."""
    run = os.fspath(run)
    d = os.path.join(run, "checkpoint") if os.path.isfile(os.path.join(run, "checkpoint", "config.json")) else run
    cfg_path = os.path.join(d, "config.json")
    if not os.path.isfile(cfg_path):
        raise FileNotFoundError(f"{run}: no config.json (expected a run directory of `ptpdata train` or its checkpoint/)")
    with open(cfg_path) as f:
        config = json.load(f)
    if config.get("format") != "ptpdata-policy":
        raise ValueError(f"{cfg_path}: format {config.get('format')!r}, expected 'ptpdata-policy'")
    policy = PTPPolicy(config)
    policy.model.load_ptpdata_weights(read_safetensors(os.path.join(d, "weights.safetensors")))
    policy = policy.to(device).eval()
    if store is None:
        return policy
    key = config.get("cache_key")
    if not key:
        raise ValueError(f"{cfg_path} records no cache key: this run trains its own image encoder")
    return DeployedPolicy(policy, _cache_encoder(store, key, encoder)).eval()
