"""Caches built by PyTorch modules: the entry equals encoding the frames by hand, a second call is
a hit, a changed weight is a new key, the CLI lists, verifies and trains from it, and an exception
in the module comes back as itself with nothing left visible."""

import numpy as np
import pytest
import torch

import ptpdata
import ptpdata.torch as pt
from conftest import cli


class TinyNet(torch.nn.Module):
    """A torchvision-style convnet: conv, ReLU, global average pool, linear."""

    def __init__(self, out=8):
        super().__init__()
        torch.manual_seed(0)
        self.conv = torch.nn.Conv2d(3, 4, 3, stride=2)
        self.fc = torch.nn.Linear(4, out)

    def forward(self, x):
        return self.fc(torch.relu(self.conv(x)).mean(dim=(2, 3)))


def image_feature(store):
    return next(f["name"] for f in ptpdata.Store(store).info()["features"] if f["name"].endswith("agentview_image"))


def test_build_cache_equals_encoding_by_hand_and_the_cli_uses_it(fresh_store):
    img = image_feature(fresh_store)
    net = TinyNet()
    mean, std = [0.5, 0.4, 0.3], [0.2, 0.25, 0.3]
    r = pt.build_cache(fresh_store, net, images=[img], preprocess=dict(crop=[28, 28], mean=mean, std=std),
                       append=["obs.robot0_eef_pos"], batch_size=7, progress=False)
    assert r["outcome"] == "built" and r["embedding_dim"] == 8 + 3
    # by hand: pixels / 255, centre crop (offsets (32 - 28) / 2), normalise, the module, append
    s = ptpdata.Store(fresh_store)
    t = s.frames(columns=[img, "obs.robot0_eef_pos"])
    px = np.stack([np.frombuffer(v, np.uint8).reshape(32, 32, 3) for v in t[img].to_pylist()])
    x = torch.from_numpy(px).permute(0, 3, 1, 2).float() / 255
    x = x[:, :, 2:30, 2:30]
    x = (x - torch.tensor(mean)[:, None, None]) / torch.tensor(std)[:, None, None]
    with torch.no_grad():
        want = torch.cat([net(x), torch.tensor(np.asarray(t["obs.robot0_eef_pos"].to_pylist(), np.float32))], 1)
    w = s.windows(cache=r["key"][:8], n_obs=1, horizon=1, pad_before=0, pad_after=0)
    got = w.get(range(len(w)))["embedding"][:, 0, :]
    rows = [w.window_info(i)["obs_rows"][0] for i in range(len(w))]
    np.testing.assert_allclose(got, want.numpy()[rows], rtol=1e-5, atol=1e-6)
    # the same windows over it as the CLI's sampler
    want = cli("sample", fresh_store, "--cache", r["key"], "--n-obs", "3", "--horizon", "4", "--json", "--all",
               "--contents", json_out=True)
    w3 = s.windows(cache=r["key"], n_obs=3, horizon=4)
    b3 = w3.get(range(len(w3)))
    assert len(w3) == want["windows"]
    for i, sh in enumerate(want["shown"]):
        assert (int(b3["episode_index"][i]), int(b3["t"][i])) == (sh["episode_index"], sh["t"])
        np.testing.assert_array_equal(b3["embedding"][i].reshape(-1), np.float32(sh["obs"][0]))
        np.testing.assert_array_equal(b3["action"][i].reshape(-1), np.float32(sh["actions"]))
    # listed, verified and trained from by the CLI
    listed = {e["key"]: e for e in cli("cache", "list", fresh_store, "--json", json_out=True)}
    assert listed[r["key"]]["encoder_kind"] == "pytorch" and listed[r["key"]]["status"] == "complete"
    cli("cache", "verify", fresh_store, r["key"])
    run = fresh_store.parent / "run"
    cli("train", "decoder", fresh_store, "--cache", r["key"], "--out", run, "--steps", "3",
        "--n-obs", "2", "--horizon", "4", "--layers", "1", "--width", "16", "--heads", "2",
        "--batch", "4", "--threads", "1", "--val-ratio", "0", "--json")
    assert (run / "checkpoint").exists()
    # the same module again: a hit; one weight changed: another key
    again = pt.build_cache(fresh_store, net, images=[img], preprocess=dict(crop=[28, 28], mean=mean, std=std),
                           append=["obs.robot0_eef_pos"], progress=False)
    assert again["outcome"] == "hit" and again["key"] == r["key"]
    with torch.no_grad():
        net.fc.bias[0] += 1e-3
    other = pt.build_cache(fresh_store, net, images=[img], preprocess=dict(crop=[28, 28], mean=mean, std=std),
                           append=["obs.robot0_eef_pos"], progress=False)
    assert other["outcome"] == "built" and other["key"] != r["key"]
    # other preprocessing: another key
    third = pt.build_cache(fresh_store, net, images=[img], preprocess=dict(crop=[26, 26]), progress=False)
    assert third["key"] not in (r["key"], other["key"]) and third["embedding_dim"] == 8
    # the entries are told apart: by class and weights' hash, in `cache list` and caches()
    mine = {e["key"]: e for e in ptpdata.Store(fresh_store).caches()}
    for k in (r["key"], other["key"]):
        assert mine[k]["spec_source"].startswith("python: ") and "TinyNet" in mine[k]["spec_source"]
    assert mine[r["key"]]["checkpoint_blake3"] != mine[other["key"]]["checkpoint_blake3"]
    table = cli("cache", "list", fresh_store).stdout
    for k in (r["key"], other["key"]):
        row = next(line for line in table.splitlines() if line.startswith(k))
        assert "TinyNet (" + mine[k]["checkpoint_blake3"][:12] + ")" in row, row


class Boom(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        if self.calls == 2:
            raise RuntimeError("boom in forward")
        return x.mean(dim=(2, 3))


def test_an_exception_in_the_module_is_raised_as_itself_and_leaves_no_entry(fresh_store):
    img = image_feature(fresh_store)
    before = ptpdata.Store(fresh_store).caches()
    with pytest.raises(RuntimeError, match="boom in forward"):
        pt.build_cache(fresh_store, Boom(), images=[img], batch_size=4, progress=False)
    after = [e for e in ptpdata.Store(fresh_store).caches() if e["status"] == "complete"]
    assert len(after) == len([e for e in before if e["status"] == "complete"])
    # a module returning the wrong thing is named
    class Bad(torch.nn.Module):
        def forward(self, x):
            return (x,)

    with pytest.raises(TypeError, match="Bad.forward returned tuple"):
        pt.build_cache(fresh_store, Bad(), images=[img], progress=False)
    with pytest.raises(ptpdata.PtpdataError, match="nope"):
        pt.build_cache(fresh_store, TinyNet(), images=["nope"], progress=False)


def test_module_hash_sees_class_architecture_and_weights():
    a, b = TinyNet(), TinyNet()
    assert pt.module_hash(a) == pt.module_hash(b)
    assert pt.module_hash(TinyNet(out=9)) != pt.module_hash(a)
    with torch.no_grad():
        b.conv.weight[0, 0, 0, 0] += 1
    assert pt.module_hash(b) != pt.module_hash(a)



KILLABLE = r"""
import json, os, sys, time, torch
import ptpdata.torch as pt

class Slow(torch.nn.Module):
    # slows down (outside its hash) once the first part is encoded, so the test can kill it
    def __init__(self):
        super().__init__()
        torch.manual_seed(1)
        self.lin = torch.nn.Linear(3, 4)
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        if os.environ.get("SLOW") and self.calls > 20:
            time.sleep(0.5)
        return self.lin(x.mean(dim=(2, 3)))

r = pt.build_cache(sys.argv[1], Slow(), images=[sys.argv[2]], batch_size=2, progress=False)
print(json.dumps(r))
"""


def test_a_killed_build_resumes_from_its_finished_shards(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    from conftest import REPO

    h5 = tmp_path / "good.hdf5"
    subprocess.run([sys.executable, str(REPO / "tests/e2e/py/make_robomimic.py"), str(h5), "good"], check=True)
    store = tmp_path / "two-parts"
    cli("ingest", h5, "--out", store, "-q")
    cli("ingest", h5, "--out", store, "--append", "-q")  # a second part: two row groups, two shards
    img = image_feature(store)
    frames = ptpdata.Store(store).info()["num_frames"]
    script = tmp_path / "build.py"
    script.write_text(KILLABLE)
    child = subprocess.Popen([sys.executable, str(script), str(store), img], env=dict(os.environ, SLOW="1"))
    t0 = time.monotonic()
    staged = []
    while time.monotonic() - t0 < 120 and not staged:
        staged = list((store / "cache").glob(".building-*/shards/*.parquet"))
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert staged, "no shard was staged before the kill"
    listed = ptpdata.Store(store).caches()
    assert [e["status"] for e in listed] == ["interrupted"]
    p = subprocess.run([sys.executable, str(script), str(store), img], capture_output=True, text=True, check=True)
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["outcome"] == "built" and r["key"] == listed[0]["key"]
    assert r["resumed_frames"] == frames // 2 and r["encoded_frames"] == frames - frames // 2
    cli("cache", "verify", store, r["key"])


def test_build_cache_by_shards_equals_one_build(tmp_path):
    """``shard=(i, n)``: the first shard stages, the last finalises, and the entry is the one a
    single call builds (same key, same shard files)."""
    import json

    cli("demo", "--out", tmp_path / "demo", "--episodes", "12", "--no-train", "--json")
    a, b = tmp_path / "a", tmp_path / "b"
    for st in (a, b):  # 1 MiB parts of 84x84 frames: several row groups, work for both shards
        cli("ingest", tmp_path / "demo" / "demo.hdf5", "--out", st, "-q", "--part-mib", "1")
    img = image_feature(a)
    one = pt.build_cache(a, TinyNet(), images=[img], batch_size=5, progress=False)
    s0 = pt.build_cache(b, TinyNet(), images=[img], batch_size=5, progress=False, shard=(0, 2))
    assert s0["outcome"] == "staged" and 0 < s0["encoded_frames"] < one["frames"], s0
    s1 = pt.build_cache(b, TinyNet(), images=[img], batch_size=5, progress=False, shard=(1, 2))
    assert s1["outcome"] == "built" and s1["key"] == one["key"]
    assert s0["encoded_frames"] + s1["encoded_frames"] == one["frames"]
    shards = lambda st: json.loads((st / "cache" / one["key"] / "manifest.json").read_text())["shards"]
    assert shards(b) == shards(a)
    with pytest.raises(ValueError, match="below the count"):
        pt.build_cache(b, TinyNet(), images=[img], progress=False, shard=(2, 2))


@pytest.mark.parametrize("prep", [dict(resize=[40, 36], crop=[34, 30], mean=[0.485, 0.456, 0.406],
                                       std=[0.229, 0.224, 0.225]),
                                  dict(resize=[21, 27]), dict(crop=[28, 28], mean=[0.5, 0.4, 0.3], std=[0.2, 0.25, 0.3]),
                                  dict()])
def test_preprocess_in_python_equals_the_caches_inputs_bit_for_bit(fresh_store, prep):
    # an encoder that returns its input: the cache holds the Rust-preprocessed pixels
    img = image_feature(fresh_store)
    r = pt.build_cache(fresh_store, torch.nn.Flatten(), images=[img], preprocess=prep, progress=False)
    s = ptpdata.Store(fresh_store)
    w = s.windows(cache=r["key"], n_obs=1, horizon=1, pad_before=0, pad_after=0)
    got = w.get(range(len(w)))["embedding"][:, 0, :]
    rows = [w.window_info(i)["obs_rows"][0] for i in range(len(w))]
    frames = s.images(img)
    want = ptpdata.preprocess(frames, **prep)
    assert want.dtype == np.float32 and want.shape[1] == 3
    np.testing.assert_array_equal(got, want.reshape(len(frames), -1)[rows])
    t = ptpdata.preprocess(torch.from_numpy(frames[:2]), **prep)
    assert isinstance(t, torch.Tensor) and torch.equal(t, torch.from_numpy(want[:2]))
