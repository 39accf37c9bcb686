"""The reference training loop for trainer/tests/parity.rs: from the Rust trainer's initial weights,
batch, noise and timesteps (dropout off), trains the Python package's PyTorch decoder (Diffusion
Policy's TransformerForDiffusion) with the references' own parts, and compares every step's loss
and every parameter (and its EMA) after 1 and after the last step with what the Rust trainer
wrote:

- optimiser: ``torch.optim.AdamW`` with Diffusion Policy's weight-decay groups
  (``TransformerForDiffusion.get_optim_groups``: decay on Linear / MultiheadAttention weights,
  none on biases, LayerNorm weights, ``pos_emb`` and ``cond_pos_emb``);
- learning rate: diffusers' ``get_cosine_schedule_with_warmup``, stepped after every optimiser
  step (so the first step runs at ``lr_lambda(0)``);
- noising: diffusers' ``DDPMScheduler(100, squaredcos_cap_v2).add_noise``;
- loss: MSE on the predicted noise over the tokens PTP selects (REFERENCE §2);
- EMA: Diffusion Policy's ``EMAModel`` (``get_decay``: ``step = max(0, optimization_step -
  update_after_step - 1)``, ``1 - (1 + step / inv_gamma) ** -power``, 0 while ``step <= 0``,
  clipped to [min_value, max_value]; the counter counts calls, from 0).

Every tensor agrees to 1e-5 relative to its largest value after 1 and after 20 steps, and every
step's loss to 1e-5 — except the attention layers' key biases, compared on the bound of what Adam
can do with rounding noise (see ``split_key_bias``).

Usage: python train_parity.py DIR  — prints ``OK …`` or raises with the first difference.
"""
import json
import os
import sys

import torch
import torch.nn as nn
from diffusers import DDPMScheduler
from diffusers.optimization import get_cosine_schedule_with_warmup

from ptpdata.policy import TransformerForDiffusion, read_safetensors

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)


def optim_groups(model, weight_decay):
    """Diffusion Policy's ``TransformerForDiffusion.get_optim_groups``, verbatim in its rules."""
    decay, no_decay = set(), set()
    whitelist = (torch.nn.Linear, torch.nn.MultiheadAttention)
    blacklist = (torch.nn.LayerNorm, torch.nn.Embedding)
    for mn, m in model.named_modules():
        for pn, _ in m.named_parameters():
            fpn = f"{mn}.{pn}" if mn else pn
            if pn.endswith("bias"):
                no_decay.add(fpn)
            elif pn.startswith("bias"):
                no_decay.add(fpn)  # MultiheadAttention's bias_k / bias_v
            elif pn.endswith("weight") and isinstance(m, whitelist):
                decay.add(fpn)
            elif pn.endswith("weight") and isinstance(m, blacklist):
                no_decay.add(fpn)
    no_decay.add("pos_emb")
    if model.cond_pos_emb is not None:
        no_decay.add("cond_pos_emb")
    params = dict(model.named_parameters())
    assert not (decay & no_decay), decay & no_decay
    assert decay | no_decay == set(params), set(params) - (decay | no_decay)
    return [
        {"params": [params[n] for n in sorted(decay)], "weight_decay": weight_decay},
        {"params": [params[n] for n in sorted(no_decay)], "weight_decay": 0.0},
    ]


class EMA:
    """Diffusion Policy's ``EMAModel`` (update_after_step 0, inv_gamma 1, min_value 0)."""

    def __init__(self, model, power, max_value):
        self.averaged = {n: p.detach().clone() for n, p in model.state_dict().items()}
        self.power, self.max_value, self.optimization_step = power, max_value, 0

    def get_decay(self, optimization_step):
        step = max(0, optimization_step - 0 - 1)
        value = 1 - (1 + step / 1.0) ** -self.power
        if step <= 0:
            return 0.0
        return max(0.0, min(value, self.max_value))

    @torch.no_grad()
    def step(self, model):
        decay = self.get_decay(self.optimization_step)
        for n, p in model.state_dict().items():
            a = self.averaged[n]
            a.mul_(decay)
            a.add_(p.detach(), alpha=1 - decay)
        self.optimization_step += 1


def state(model_args, weights):
    m = TransformerForDiffusion(**model_args)
    m.load_ptpdata_weights(weights)
    return m.state_dict()


def split_key_bias(sd, width):
    """``in_proj_bias`` as its query/value part and its key part (``…key_bias``): the key bias
    has no gradient in exact arithmetic (softmax does not change when the same ``q·b_k`` is
    added to every logit of a row), so what reaches it is rounding — and Adam, which divides by
    ``sqrt(v)``, turns even that into updates of up to ``lr`` per step whose signs differ between
    two exact-to-rounding implementations. It is compared on that bound instead."""
    out = {}
    for n, t in sd.items():
        if n.endswith("in_proj_bias"):
            out[n] = torch.cat([t[:width], t[2 * width:]])
            out[n[: -len("in_proj_bias")] + "key_bias"] = t[width:2 * width]
        else:
            out[n] = t
    return out


def compare(what, got, want, tol, width, key_bias_atol):
    got, want = split_key_bias(got, width), split_key_bias(want, width)
    worst = (0.0, None)
    for n, w in want.items():
        g = got[n]
        if n.endswith("key_bias"):
            err = (g - w).abs().max().item()
            if err > key_bias_atol:
                raise AssertionError(f"{what}: {n} differs by {err:.3g}, more than {key_bias_atol:.3g}")
            continue
        scale = w.abs().max().item()
        err = (g - w).abs().max().item() / max(scale, 1e-12)
        if err > worst[0]:
            worst = (err, n)
        if err > tol:
            raise AssertionError(f"{what}: {n} differs by {err:.3g} (relative to its largest value)")
    return worst


def main(d):
    cfg = json.load(open(os.path.join(d, "parity.json")))
    steps, first = cfg["steps"], cfg["first_token"]
    args = dict(input_dim=cfg["action_dim"], output_dim=cfg["action_dim"], horizon=cfg["horizon"],
                n_obs_steps=cfg["n_obs"], cond_dim=cfg["obs_dim"], n_layer=cfg["layers"],
                n_head=cfg["heads"], n_emb=cfg["width"], p_drop_attn=0.0)
    model = TransformerForDiffusion(**args)
    model.load_ptpdata_weights(read_safetensors(os.path.join(d, "weights-0.safetensors")))
    model.train()
    data = read_safetensors(os.path.join(d, "batch.safetensors"))
    obs, x0 = data["obs"], data["actions_normalized"]
    opt = torch.optim.AdamW(optim_groups(model, cfg["weight_decay"]), lr=cfg["lr"],
                            betas=tuple(cfg["betas"]), eps=1e-8)
    sched = get_cosine_schedule_with_warmup(opt, num_warmup_steps=cfg["warmup"],
                                            num_training_steps=cfg["total_steps"])
    noise_sched = DDPMScheduler(num_train_timesteps=cfg["diffusion_steps"],
                                beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                prediction_type="epsilon")
    ema = EMA(model, cfg["ema_power"], cfg["ema_max"])
    losses, lrs = [], []
    report = []
    for k in range(steps):
        noise, t = data[f"noise-{k}"], data[f"t-{k}"].long()
        lrs.append(opt.param_groups[0]["lr"])
        opt.zero_grad()
        noisy = noise_sched.add_noise(x0, noise, t)
        pred = model(noisy, t, obs)
        loss = ((pred[:, first:] - noise[:, first:]) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
        ema.step(model)
        losses.append(loss.item())
        if k + 1 in cfg["saved"]:
            rust = state(args, read_safetensors(os.path.join(d, f"weights-{k + 1}.safetensors")))
            rust_ema = state(args, read_safetensors(os.path.join(d, f"ema-{k + 1}.safetensors")))
            tol = 1e-5 if k + 1 == 1 else cfg["tol_last"]
            kb = 2 * cfg["lr"] * (k + 1)
            w = compare(f"weights after {k + 1} steps", rust, model.state_dict(), tol, cfg["width"], kb)
            e = compare(f"EMA after {k + 1} steps", rust_ema, ema.averaged, tol, cfg["width"], kb)
            report.append(f"after {k + 1}: weights {w[0]:.2g} ({w[1]}), EMA {e[0]:.2g}")
    for k, (a, b) in enumerate(zip(cfg["rust_lr"], lrs)):
        if abs(a - b) > 1e-12 * max(abs(b), 1e-12) and abs(a - b) > 1e-15:
            raise AssertionError(f"step {k}: learning rate {a} (Rust) vs {b} (diffusers)")
    for k, (a, b) in enumerate(zip(cfg["rust_loss"], losses)):
        if abs(a - b) > 1e-5 * abs(b):
            raise AssertionError(f"step {k}: loss {a} (Rust) vs {b} (PyTorch)")
    worst_loss = max(abs(a - b) / abs(b) for a, b in zip(cfg["rust_loss"], losses))
    print(f"OK {steps} steps, loss within {worst_loss:.2g}; " + "; ".join(report))


if __name__ == "__main__":
    main(sys.argv[1])
