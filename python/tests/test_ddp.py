"""`torchrun --nproc-per-node 2` (gloo): the two ranks get disjoint windows covering the epoch
(DistributedSampler's padding aside), the same number of batches, and a tiny model trains a few
DDP steps on them with the ranks' parameters in sync."""

import json
import os
import subprocess
import sys
from pathlib import Path

import ptpdata


def test_torchrun_two_ranks_split_the_epoch_and_train(store_path, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run(
        [str(torchrun), "--nproc-per-node", "2", "--standalone",
         str(Path(__file__).with_name("ddp_worker.py")), str(store_path), str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert p.returncode == 0, p.stderr[-4000:]
    r = [json.load(open(tmp_path / f"rank-{k}.json")) for k in (0, 1)]
    assert [x["world"] for x in r] == [2, 2]
    a0, a1 = (list(map(tuple, x["anchors"])) for x in r)
    w = ptpdata.Windows(store_path, n_obs=3, horizon=6)
    everything = {(int(e), int(t)) for e, t in zip(*(w.get(range(len(w)))[k] for k in ("episode_index", "t")))}
    n = len(w)
    pad = (-n) % 2
    assert len(a0) == len(a1) == (n + pad) // 2
    assert set(a0) | set(a1) == everything
    assert len(set(a0) & set(a1)) == pad  # only DistributedSampler's repeated windows overlap
    assert r[0]["batches"] == r[1]["batches"] == r[0]["len"]
    assert all(l == l and l < 1e6 for x in r for l in x["losses"])
    assert r[0]["params"] == r[1]["params"]  # DDP kept the replicas equal
