"""`ptpdata` from PyTorch against the Rust-only sampler, the Python references and LeRobot's
loader, in one run (issue: "within 20 % of the Rust-only figure and ≥ 1000× LeRobot's loader").

Windows of n_obs 16 / horizon 32, batch 64, random order, on `ptpdata bench sampler`'s store
(64k frames of 137-d f32 embeddings, 7-d actions; made by that command and reused):
  - rust: `ptpdata bench sampler --json` — ptpdata with its prefetch workers (no Python), and
    the Python references it runs itself (Diffusion Policy's SequenceSampler port, a vectorized
    numpy gather);
  - ptpdata.torch.WindowBatches through `DataLoader(batch_size=None)`, num_workers 0 (the Rust
    threads prefetch) and 2 (worker processes: every batch pickled through shared memory);
  - LeRobotDataset (the `lerobot` package in its own venv, Python 3.12: scripts in
    bench/lerobot_loader.py) on the same store exported with `ptpdata export --to lerobot-v3`,
    with the equivalent `delta_timestamps`, through a shuffling DataLoader with 2 workers.
Prints a table (and --json). The LeRobot venv: `bench/python_loader.py --make-lerobot-venv`
creates .cache/venv-lerobot (Python 3.12, lerobot[dataset] 0.6.1 and its PyTorch from PyPI, 5.4 GB).

Usage: .venv/bin/python bench/python_loader.py [--seconds 5] [--json] [--out FILE]
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
N_OBS, HORIZON, BATCH = 16, 32, 64


def ptpdata_bin():
    for p in (os.environ.get("PTPDATA_BIN"), REPO / "target/release/ptpdata"):
        if p and Path(p).exists():
            return str(p)
    sys.exit("no target/release/ptpdata: run `cargo build --release` (or set PTPDATA_BIN)")


def time_loader(loader, seconds, key="action"):
    """Windows/s of ``loader`` over ``seconds`` after its first batch (worker start-up is not
    counted), epochs restarted as needed; also returns the first batch."""
    it = iter(loader)
    first = next(it)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        n += b[key].shape[0]
    return n / (time.perf_counter() - t0), first


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--dir", default=str(REPO / ".cache/bench"))
    ap.add_argument("--lerobot-python", default=str(REPO / ".cache/venv-lerobot/bin/python"))
    ap.add_argument("--make-lerobot-venv", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.make_lerobot_venv:
        venv = REPO / ".cache/venv-lerobot"
        import shutil

        # scripts/setup.sh makes this venv too; the pyenv path first (a pyenv shim may not run)
        py312 = str(Path.home() / ".pyenv/versions/3.12.1/bin/python")
        if not Path(py312).exists():
            py312 = shutil.which("python3.12")
        subprocess.run([py312, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(venv / "bin/pip"), "install", "-q", "--no-cache-dir", "lerobot[dataset]==0.6.1"],
                       check=True)
    import torch

    import ptpdata.torch as pt

    torch.set_num_threads(1)
    # 1. the Rust-only figures (and the store)
    rust = json.loads(subprocess.run([ptpdata_bin(), "bench", "sampler", "--json", "--dir", a.dir,
                                      "--seconds", str(a.seconds)], check=True, capture_output=True,
                                     text=True).stdout)
    store = Path(a.dir) / "sampler-store"
    spec = dict(n_obs=N_OBS, horizon=HORIZON, pad_before=1, pad_after=16, obs=["obs.embedding"])
    # 2. ptpdata from PyTorch
    res = {"rust": rust}
    for workers, bs in ((0, BATCH), (2, BATCH), (0, 4 * BATCH)):
        ds = pt.WindowBatches(store, batch_size=bs, seed=0, drop_last=True, threads=2, **spec)
        loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers,
                                             persistent_workers=workers > 0)
        rate, first = time_loader(loader, a.seconds)
        assert tuple(first["obs.embedding"].shape) == (bs, N_OBS, 137)
        res[f"ptpdata_torch_workers{workers}" + ("" if bs == BATCH else f"_batch{bs}")] = rate
    # where the consumer's time goes: CPU of the main thread per batch, for the iterator alone
    # and through the DataLoader (the fill threads run beside it on the same cores)
    ds = pt.WindowBatches(store, batch_size=BATCH, seed=0, drop_last=True, threads=2, **spec)
    for name, make in (("iterator", lambda: iter(ds)),
                       ("dataloader", lambda: iter(torch.utils.data.DataLoader(ds, batch_size=None)))):
        n, t0, c0 = 0, time.perf_counter(), time.thread_time()
        while time.perf_counter() - t0 < a.seconds / 2:
            for _ in make():
                n += 1
        res[f"main_thread_cpu_us_per_batch_{name}"] = (time.thread_time() - c0) / n * 1e6
    # 3. LeRobot on the same data
    lr = None
    if Path(a.lerobot_python).exists():
        export = Path(a.dir) / "lerobot-v3-export"
        if not (export / "meta" / "info.json").exists():
            subprocess.run([ptpdata_bin(), "export", str(store), "--to", "lerobot-v3", str(export),
                            "--fps", "10", "--overwrite", "-q"], check=True)
        p = subprocess.run([a.lerobot_python, str(REPO / "bench/lerobot_loader.py"), str(export), "obs.embedding",
                            "actions", "10", str(N_OBS), str(HORIZON), str(BATCH), "2", str(a.seconds)],
                           capture_output=True, text=True, env=dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1"))
        if p.returncode == 0:
            lr = json.loads(p.stdout.strip().splitlines()[-1])
        else:
            lr = {"error": p.stderr[-2000:]}
    res["lerobot"] = lr
    best_rust = rust["ptpdata_all_cores"]["windows_per_second"]
    mine = res["ptpdata_torch_workers0"]
    res["ratio_torch_vs_rust_all_cores"] = mine / best_rust
    if lr and "windows_per_second" in lr:
        res["ratio_torch_vs_lerobot"] = mine / lr["windows_per_second"]
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2))
    if a.json:
        print(json.dumps(res, indent=2))
        return
    rows = [
        ("ptpdata, Rust only, 1 thread", rust["ptpdata_one_thread"]["windows_per_second"]),
        ("ptpdata, Rust only, prefetch workers", best_rust),
        ("ptpdata.torch.WindowBatches, DataLoader num_workers=0", res["ptpdata_torch_workers0"]),
        ("ptpdata.torch.WindowBatches, DataLoader num_workers=2", res["ptpdata_torch_workers2"]),
        (f"ptpdata.torch.WindowBatches, batch {4 * BATCH}, num_workers=0", res[f"ptpdata_torch_workers0_batch{4 * BATCH}"]),
        ("python: Diffusion Policy SequenceSampler port", rust["dp_port_python"]["windows_per_second"]),
        ("python: vectorized numpy gather", rust["numpy_gather_python"]["windows_per_second"]),
    ]
    if lr and "windows_per_second" in lr:
        rows.append((f"LeRobotDataset {lr['lerobot_version']}, DataLoader num_workers=2", lr["windows_per_second"]))
    print(f"{'':58} {'windows/s':>12}")
    for name, v in rows:
        print(f"{name:58} {v:12,.0f}")
    print(f"ptpdata.torch / Rust-only (prefetch): {res['ratio_torch_vs_rust_all_cores']:.2f}")
    print(f"main-thread CPU per batch: iterator {res['main_thread_cpu_us_per_batch_iterator']:.0f} us, "
          f"through DataLoader {res['main_thread_cpu_us_per_batch_dataloader']:.0f} us")
    if "ratio_torch_vs_lerobot" in res:
        print(f"ptpdata.torch / LeRobotDataset: {res['ratio_torch_vs_lerobot']:,.0f}x")
    elif lr:
        print("LeRobot failed:", lr.get("error", "")[-500:])
    else:
        print(f"LeRobot not measured: no {a.lerobot_python} (run with --make-lerobot-venv)")


if __name__ == "__main__":
    main()
