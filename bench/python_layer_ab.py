"""`ptpdata.torch` against an earlier commit's, in one run (issue 32: "no loss of speed:
bench/python_loader.py numbers within 5 % of today's in the same run").

`WindowBatches` through `DataLoader(batch_size=None)`, num_workers 0, batch 64, n_obs 16 /
horizon 32 on `ptpdata bench sampler`'s store (made by bench/python_loader.py or `ptpdata bench
sampler`), rounds alternating A/B so that both see the same machine; prints each round and the
medians. By default the earlier commit's `torch.py` drives this checkout's extension (what the
Python layer adds per batch); with `--old-package DIR` (that commit's whole package — its
`ptpdata/` with its own `_native` extension, e.g. unpacked from `maturin build` of a worktree)
each round runs in a process of its own with that package first on the path, so that the
extension's changes are measured too.

Usage: .venv/bin/python bench/python_layer_ab.py [--against 51d63e2] [--old-package DIR] [--rounds 7] [--seconds 3]
"""
import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
from python_loader import BATCH, HORIZON, N_OBS, ptpdata_bin, time_loader  # noqa: E402


def old_layer(rev: str):
    src = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:python/ptpdata/torch.py"], check=True,
                         capture_output=True, text=True).stdout
    f = Path(tempfile.mkdtemp()) / f"ptpdata_torch_{rev}.py"
    f.write_text(src)
    spec = importlib.util.spec_from_file_location(f"ptpdata_torch_{rev}", f)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", default="51d63e2")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--dir", default=str(REPO / ".cache/bench"))
    ap.add_argument("--old-package", help="a directory holding the earlier commit's ptpdata/ package")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import torch

    import ptpdata.torch as new

    torch.set_num_threads(1)
    store = Path(a.dir) / "sampler-store"
    if not (store / "manifest.json").exists():
        subprocess.run([ptpdata_bin(), "bench", "sampler", "--json", "--dir", a.dir, "--seconds", "0.5"],
                       check=True, capture_output=True)
    spec = dict(n_obs=N_OBS, horizon=HORIZON, pad_before=1, pad_after=16, obs=["obs.embedding"])
    rates = {"new": [], "old": []}

    def in_process(mod):
        ds = mod.WindowBatches(store, batch_size=BATCH, seed=0, drop_last=True, threads=2, **spec)
        return time_loader(torch.utils.data.DataLoader(ds, batch_size=None), a.seconds)[0]

    def in_child(pythonpath):
        code = (f"import sys, json, torch; sys.path.insert(0, {str(REPO / 'bench')!r}); "
                "torch.set_num_threads(1); import ptpdata.torch as pt; from python_loader import time_loader; "
                f"ds = pt.WindowBatches({str(store)!r}, batch_size={BATCH}, seed=0, drop_last=True, threads=2, "
                f"**{spec!r}); print(json.dumps(time_loader(torch.utils.data.DataLoader(ds, batch_size=None), "
                f"{a.seconds})[0]))")
        env = dict(os.environ)
        if pythonpath:
            env["PYTHONPATH"] = pythonpath
        out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, env=env)
        return json.loads(out.stdout.strip().splitlines()[-1])

    if a.old_package:
        run = {"new": lambda: in_child(None), "old": lambda: in_child(a.old_package)}
    else:
        old = old_layer(a.against)
        run = {"new": lambda: in_process(new), "old": lambda: in_process(old)}
    for r in range(a.rounds):
        for name in ("new", "old") if r % 2 == 0 else ("old", "new"):
            rate = run[name]()
            rates[name].append(rate)
            if not a.json:
                print(f"round {r} {name}: {rate:,.0f} windows/s", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    res = {"against": a.against, "old_package": a.old_package, "rounds": a.rounds, "seconds": a.seconds, "windows_per_second": rates,
           "median": med, "ratio_new_over_old": med["new"] / med["old"]}
    if a.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"median: this checkout {med['new']:,.0f}, {a.against} {med['old']:,.0f} windows/s; "
              f"ratio {res['ratio_new_over_old']:.3f}")


if __name__ == "__main__":
    main()
