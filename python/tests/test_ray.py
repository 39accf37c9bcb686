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
def cluster(s3):
    # after the S3 fixture: the workers inherit its AWS_* environment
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


def test_an_s3_store_from_two_shards_embedded_by_ray_trains_with_ptpdata_and_ray_train(
    cluster, tmp_path
):
    """The scale-out path end to end on the loopback S3 server: a store ingested by two shards
    (staged on the server, the second commits), embedded by a 2-worker Ray build (equal to one
    process's cache over the local store), trained from by `ptpdata train decoder`, and by Ray
    Train's TorchTrainer — 2 CPU workers on gloo, a few DDP steps on windows that read_windows
    streams from the store; every worker sees whole episodes and no episode reaches both."""
    import numpy as np
    from ray.train import RunConfig, ScalingConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    from conftest import BUCKET

    cli("demo", "--out", tmp_path / "demo", "--episodes", "12", "--no-train", "--json")
    h5 = tmp_path / "demo" / "demo.hdf5"
    url = f"s3://{BUCKET}/ray/demo"
    shards = [cli("ingest", h5, "--out", url, "-q", "--part-mib", "1", "--shard", f"{i}/2",
                  "--json", json_out=True) for i in (0, 1)]
    assert [s["committed"] for s in shards] == [False, True], shards
    local = tmp_path / "local"
    cli("ingest", h5, "--out", local, "-q", "--part-mib", "1")
    assert shards[1]["content_hash"] == json.loads((local / "manifest.json").read_text())["content_hash"]

    img = "obs.agentview_image"
    one = pt.build_cache(local, TinyNet(), images=[img], batch_size=5, threads=1, progress=False)
    r = pr.build_cache(url, TinyNet(), images=[img], num_workers=2, batch_size=5, threads=1)
    assert r["key"] == one["key"] and r["outcome"] in ("built", "hit"), r
    assert sum(s["encoded_frames"] for s in r["shards"]) == one["frames"]
    run = tmp_path / "run"
    tr = cli("train", "decoder", url, "--cache", r["key"], "--out", run, "--n-obs", "2",
             "--horizon", "4", "--steps", "5", "--batch", "8", "--layers", "1", "--width", "32",
             "--threads", "1", "--json", "--quiet", json_out=True)
    assert tr["step"] == 5 and np.isfinite(tr["last_loss"]), tr
    spec = dict(n_obs=2, horizon=4, obs=["obs.robot0_eef_pos"])
    ds = pr.read_windows(url, windows_per_block=10, **spec)
    out = tmp_path / "seen"
    out.mkdir()

    def loop(config):
        import json as _json

        import torch
        import ray.train as rt
        import ray.train.torch as rtt

        torch.manual_seed(0)
        ctx = rt.get_context()
        model = rtt.prepare_model(torch.nn.Linear(2 * 3, 4 * 7))
        opt = torch.optim.SGD(model.parameters(), lr=0.01)
        losses, episodes, windows = [], set(), 0
        for batch in rt.get_dataset_shard("train").iter_torch_batches(batch_size=8):
            episodes |= set(batch["episode_index"].tolist())
            windows += len(batch["episode_index"])
            if len(losses) < config["steps"]:  # same step count on both: DDP's all-reduce
                x = batch["obs.robot0_eef_pos"].reshape(-1, 6).float()
                y = batch["action"].reshape(-1, 28).float()
                loss = torch.nn.functional.mse_loss(model(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.item())
        w = model.module.weight.detach().sum().item()
        (config["out"] / f"rank{ctx.get_world_rank()}.json").write_text(
            _json.dumps({"losses": losses, "episodes": sorted(episodes), "windows": windows,
                         "weight_sum": w, "world": ctx.get_world_size()})
        )

    trainer = TorchTrainer(
        loop,
        train_loop_config={"steps": 3, "out": out},
        # half a CPU each: the other CPU of the 2-CPU cluster runs read_windows' tasks
        scaling_config=ScalingConfig(num_workers=2, resources_per_worker={"CPU": 0.5}),
        torch_config=TorchConfig(backend="gloo"),
        datasets={"train": ds},
        dataset_config=pr.EpisodeDataConfig(),
        run_config=RunConfig(storage_path=str(tmp_path / "ray"), name="ptp"),
    )
    trainer.fit()
    r = [json.loads((out / f"rank{k}.json").read_text()) for k in (0, 1)]
    assert all(x["world"] == 2 and len(x["losses"]) == 3 for x in r), r
    assert all(np.isfinite(x["losses"]).all() for x in r), r
    # DDP kept the replicas equal: the same weights after the same steps
    assert r[0]["weight_sum"] == pytest.approx(r[1]["weight_sum"], rel=1e-6, abs=1e-6)
    a, b = set(r[0]["episodes"]), set(r[1]["episodes"])
    assert a and b and not (a & b), (a, b)
    assert a | b == set(range(12))
    import ptpdata

    assert r[0]["windows"] + r[1]["windows"] == len(ptpdata.Windows(url, **spec))
