# python dropout_check.py EXPERIMENT_DIR OUT.json  (the venv of scripts/setup.sh: .venv/bin/python)
"""Eval-mode vs train-mode (dropout on) denoising loss of h16 PTP checkpoints, EMA vs live weights,
on the training store's training and validation windows (the trainer's 10 % split)."""
import sys, math, json, torch, numpy as np
import ptpdata
from ptpdata.policy import load_policy, read_safetensors

exp = sys.argv[1]
store = ptpdata.Store(f"{exp}/store")
key = json.load(open(f"{exp}/done/cache.json"))["report"]["key"]
res = {}
for name in ["checkpoint-best", "checkpoint-10000", "checkpoint"]:
    d = f"{exp}/runs/h16-ptp/{name}"
    for weights in ["ema", "live"]:
        pol = load_policy(d)
        if weights == "live":
            pol.model.load_ptpdata_weights(read_safetensors(f"{d}/train.safetensors"))
        cfg = pol.config["decoder"]
        sub = pol.config.get("subsample", 4)
        for split in ["train", "val"]:
            w = ptpdata.Windows(store, n_obs=cfg["n_obs"], horizon=cfg["horizon"], subsample=sub, cache=key,
                                val_ratio=0.1, val=(split == "val"))
            n = len(w)
            ids = [i * n // 1024 for i in range(1024)]
            for mode in ["eval", "train"]:
                pol.train(mode == "train")
                g = torch.Generator().manual_seed(0)
                torch.manual_seed(0)
                tot = torch.zeros(cfg["horizon"])
                with torch.no_grad():
                    for k in range(0, len(ids), 64):
                        b = w.get(ids[k:k + 64])
                        obs = torch.as_tensor(np.asarray(b["embedding"]), dtype=torch.float32)
                        act = torch.as_tensor(np.asarray(b["action"]), dtype=torch.float32)
                        x0 = pol.normalizer.normalize(act)
                        noise = torch.randn(x0.shape, generator=g)
                        t = torch.randint(0, 100, (x0.shape[0],), generator=g)
                        ac = torch.tensor([pol.schedule.ac(int(i)) for i in t]).view(-1, 1, 1)
                        noisy = ac.sqrt() * x0 + (1 - ac).sqrt() * noise
                        eps = pol(noisy, t, obs)
                        tot += ((eps - noise) ** 2).mean(dim=2).sum(dim=0)
                tot /= len(ids)
                now = cfg["n_obs"] - 1
                past, fut = tot[:now].mean().item(), tot[now:].mean().item()
                res[f"{name}/{weights}/{split}/{mode}"] = (round(past, 4), round(fut, 4))
                print(f"{name:17s} {weights:4s} {split:5s} dropout {'on ' if mode == 'train' else 'off'}: past {past:.4f} future {fut:.4f}", flush=True)
json.dump(res, open(sys.argv[2], "w"), indent=1)
