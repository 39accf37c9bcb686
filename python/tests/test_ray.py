"""ptpdata.ray on a local Ray cluster (2 CPUs): a cache built by two Ray workers equals the cache
one process builds, key and shard files alike."""

import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

import ptpdata.ray as pr  # noqa: E402
import ptpdata.torch as pt  # noqa: E402
from conftest import cli  # noqa: E402
from test_cache import TinyNet  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    # the workers unpickle TinyNet by reference: they need this directory on their path
    here = str(Path(__file__).resolve().parent)
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH", "")) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield
    ray.shutdown()


def test_a_two_worker_ray_build_equals_one_process(cluster, tmp_path):
    cli("demo", "--out", tmp_path / "demo", "--episodes", "12", "--no-train", "--json")
    a, b = tmp_path / "a", tmp_path / "b"
    for st in (a, b):  # 1 MiB parts of 84x84 frames: several row groups, work for both workers
        cli("ingest", tmp_path / "demo" / "demo.hdf5", "--out", st, "-q", "--part-mib", "1")
    img = "obs.agentview_image"
    one = pt.build_cache(a, TinyNet(), images=[img], batch_size=5, threads=1, progress=False)
    r = pr.build_cache(b, TinyNet(), images=[img], num_workers=2, batch_size=5, threads=1)
    assert r["key"] == one["key"] and r["outcome"] == "built"
    assert [s["outcome"] for s in r["shards"]].count("staged") <= 1
    assert sum(s["encoded_frames"] for s in r["shards"]) == one["frames"]
    shards = lambda st: json.loads((st / "cache" / one["key"] / "manifest.json").read_text())["shards"]
    assert shards(b) == shards(a)
    cli("cache", "verify", b, r["key"])
    # again: every worker finds the entry
    again = pr.build_cache(b, TinyNet(), images=[img], num_workers=2, batch_size=5, threads=1)
    assert {s["outcome"] for s in again["shards"]} == {"hit"}


def test_read_windows_is_the_windows_and_splits_by_episode(cluster, store_path):
    import numpy as np

    import ptpdata

    spec = dict(n_obs=2, horizon=4)
    w = ptpdata.Windows(store_path, **spec)
    want = w.get(range(len(w)))
    ds = pr.read_windows(store_path, windows_per_block=10, **spec)
    rows = ds.take_all()
    assert len(rows) == len(w)
    for k in ("action", "obs_is_pad", "action_is_pad", "episode_index", "t"):
        np.testing.assert_array_equal(np.stack([r[k] for r in rows]), want[k])
    # two consumers of whole blocks (as Ray Train's workers; they must read at the same time)
    # see disjoint episodes, together all of them
    import threading

    its = ds.streaming_split(2, equal=False)
    seen = [set(), set()]

    def consume(k):
        for batch in its[k].iter_batches(batch_size=None):
            seen[k] |= set(np.asarray(batch["episode_index"]).tolist())

    ts = [threading.Thread(target=consume, args=(k,)) for k in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(120)
    assert not any(t.is_alive() for t in ts), "a consumer hung"
    assert not (seen[0] & seen[1]), seen
    assert seen[0] | seen[1] == set(want["episode_index"].tolist())
