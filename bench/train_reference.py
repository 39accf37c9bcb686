"""PyTorch eager reference of `ptpdata bench train` (embedded in the binary, run with .venv's
Python): the same decoder (Diffusion Policy's TransformerForDiffusion in the paper's size, from
the ptpdata package), the same batch (the first windows of the same seeded order over the same
cache entry, through ptpdata.Windows) and the same step — normalise, noise, random diffusion
steps, forward in training mode, MSE over the PTP tokens, backward, gradient norm, AdamW with DP's
weight-decay groups, EMA — timed on THREADS threads.

Usage: python train_reference.py STORE CACHE_KEY BATCH STEPS THREADS
Prints one JSON line: {"step_seconds": [...], "loss": ...}.
"""
import json
import sys
import time

import numpy as np
import torch

import ptpdata
from ptpdata.policy import Normalizer, Schedule, TransformerForDiffusion


def main(store, key, batch, steps, threads):
    batch, steps, threads = int(batch), int(steps), int(threads)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    w = ptpdata.Windows(store, cache=key, n_obs=16, horizon=32, pad_before=1, pad_after=16)
    ids = w.epoch_ids(0, seed=7)
    st = ptpdata.Store(store).stats()["features"]["actions"]
    lo, hi = np.asarray(st["min"]), np.asarray(st["max"])
    rng = np.where(hi - lo < 1e-4, 2.0, hi - lo)
    norm = Normalizer(2.0 / rng, -1.0 - 2.0 / rng * lo)
    d = w.describe()
    model = TransformerForDiffusion(d["action_dim"], d["action_dim"], 32, 16, d["obs_dims"][0],
                                    n_layer=8, n_head=4, n_emb=256, p_drop_attn=0.3)
    model.train()
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        last = name.rsplit(".", 1)[-1]
        (no_decay if last == "bias" or "norm" in name or "ln_f" in name or "pos_emb" in name else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 1e-3}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=1e-4, betas=(0.9, 0.95))
    ema = [p.detach().clone() for p in model.parameters()]
    params = list(model.parameters())
    sched = Schedule(100)
    ac = torch.tensor(sched.alphas_cumprod, dtype=torch.float32)
    first = 0  # PTP full: every token
    times, loss_v = [], 0.0
    for k in range(steps + 1):
        lo_i = (k * batch) % (len(ids) - batch + 1)
        chunk = ids[lo_i : lo_i + batch]
        t0 = time.perf_counter()
        b = w.get(chunk)
        x0 = norm.normalize(torch.from_numpy(b["action"]))
        obs = torch.from_numpy(b["embedding"])
        noise = torch.randn_like(x0)
        t = torch.randint(0, 100, (batch,))
        a = ac[t].view(-1, 1, 1)
        noisy = x0 * a.sqrt() + noise * (1 - a).sqrt()
        pred = model(noisy, t, obs)
        loss = ((pred[:, first:] - noise[:, first:]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, float("inf"))  # the norm, as the Rust step computes it
        opt.step()
        decay_rate = min(0.9999, 1 - (1 + k) ** -0.75)
        with torch.no_grad():
            torch._foreach_lerp_(ema, [p.detach() for p in params], 1 - decay_rate)
        loss_v = loss.item()
        if k > 0:
            times.append(time.perf_counter() - t0)
    print(json.dumps({"step_seconds": times, "loss": loss_v, "torch": torch.__version__}))


if __name__ == "__main__":
    main(*sys.argv[1:])
