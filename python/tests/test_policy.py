"""`load_policy`: a run of `ptpdata train decoder` in PyTorch (DP's TransformerForDiffusion on
torch.nn.TransformerDecoderLayer) against the Rust side's `ptpdata predict --dump`: the denoiser's
output on the same inputs, the verified choice from the same candidates, and — both drawing from
the same seeded generator — the same samples."""

import json

import numpy as np
import pytest
import torch

import ptpdata
import ptpdata.torch as pt
from conftest import cli


@pytest.fixture(scope="module")
def run(store_path, tmp_path_factory):
    d = tmp_path_factory.mktemp("policy")
    store = d / "store"
    import shutil

    shutil.copytree(store_path, store)
    r = cli("cache", "--encoder", "identity", "--lowdim-keys", "obs.robot0_eef_pos,obs.object", store,
            "--json", json_out=True)
    cli("train", "decoder", store, "--cache", r["key"], "--out", d / "run", "--steps", "30",
        "--n-obs", "3", "--horizon", "6", "--layers", "2", "--width", "32", "--heads", "4",
        "--batch", "8", "--threads", "1", "--val-ratio", "0", "--json")
    return store, d / "run"


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_the_pytorch_policy_matches_the_rust_one(run, tmp_path, sampler):
    store, rundir = run
    dump = tmp_path / "dump.json"
    cli("predict", rundir, "--store", store, "--episode", "1", "--t", "4", "--samples", "8",
        "--steps", "10", "--sampler", sampler, "--seed", "3", "--dump", dump, "--json")
    d = json.loads(dump.read_text())
    p = pt.load_policy(rundir)
    assert isinstance(p, torch.nn.Module) and isinstance(p.model.decoder, torch.nn.TransformerDecoder)
    H, D = p.horizon, p.action_dim
    obs = torch.tensor(d["obs"]).reshape(p.n_obs, p.obs_dim)
    for pr in d["probes"]:
        x = torch.tensor(pr["x"]).reshape(pr["n"], H, D)
        with torch.no_grad():
            eps = p(x, torch.full((pr["n"],), pr["t"]), obs.expand(pr["n"], -1, -1))
        np.testing.assert_allclose(eps.reshape(-1).numpy(), np.float32(pr["eps"]), atol=1e-5, rtol=1e-5)
    cand = torch.tensor(d["samples"]).reshape(-1, H, D)
    past = torch.tensor(d["past"]).reshape(-1, D)
    assert past.shape[0] == 2  # t = 4: two executed actions before the current one
    scores, chosen = p.verify(cand, p.normalizer.normalize(past))
    assert chosen == d["chosen"]
    np.testing.assert_allclose(scores.numpy(), np.float32(d["scores"]), atol=1e-6, rtol=1e-5)
    o = d["options"]
    r = p.predict(obs, past, samples=o["samples"], steps=o["steps"], sampler=o["kind"], seed=o["seed"])
    np.testing.assert_allclose(r["candidates"].reshape(-1).numpy(), np.float32(d["samples"]), atol=1e-5)
    assert r["chosen"] == d["chosen"]
    np.testing.assert_allclose(r["actions"].numpy(), np.float32(d["actions"]), atol=1e-5)


def test_load_policy_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no config.json"):
        pt.load_policy(tmp_path)
    (tmp_path / "config.json").write_text('{"format": "something-else"}')
    with pytest.raises(ValueError, match="expected 'ptpdata-policy'"):
        pt.load_policy(tmp_path)


def test_predict_leaves_the_global_rng_alone(run):
    _, rundir = run
    p = pt.load_policy(rundir)
    obs = torch.zeros(p.n_obs, p.obs_dim)
    torch.manual_seed(123)
    want = torch.rand(4)
    torch.manual_seed(123)
    p.predict(obs, torch.zeros(2, p.action_dim), samples=4, steps=3, seed=9)
    assert torch.equal(torch.rand(4), want), "predict reseeded the caller's global generator"
    g = torch.Generator().manual_seed(9)
    a = p.predict(obs, torch.zeros(2, p.action_dim), samples=4, steps=3, generator=g)
    b = p.predict(obs, torch.zeros(2, p.action_dim), samples=4, steps=3, seed=9)
    assert torch.equal(a["actions"], b["actions"])


def test_predict_takes_batches_with_pad_masks(run, store_path):
    store, rundir = run
    p = pt.load_policy(rundir)
    w = ptpdata.Windows(store, cache=p.config["cache_key"], n_obs=p.n_obs, horizon=p.horizon)
    b = pt.to_torch(w.get([0, 5, 9]))
    obs, pad = b["embedding"], b["obs_is_pad"]
    assert pad[0].any(), "window 0 starts its episode: its history is padded"
    # a caller's history with zeros where there was no frame yet: the mask makes it the trainer's
    zeroed = obs.masked_fill(pad[..., None], 0.0)
    past = torch.randn(3, p.n_obs - 1, p.action_dim)
    past_pad = torch.tensor([[True, True], [False, False], [True, False]])
    out = p.predict(zeroed, past, samples=4, steps=3, seed=1, obs_is_pad=pad, past_is_pad=past_pad)
    assert out["actions"].shape == (3, 1, p.action_dim) and out["chosen"].shape == (3,)
    assert out["scores"].shape == (3, 4)
    assert torch.all(out["scores"][0] == 0), "no executed past: nothing to verify"
    # the zeros under the mask were replaced by the episode's first frame, as the trainer pads
    ref = p.predict(obs, past, samples=4, steps=3, seed=1, past_is_pad=past_pad)
    assert torch.equal(out["candidates"], ref["candidates"]) and torch.equal(out["chosen"], ref["chosen"])
    unmasked = p.predict(zeroed, past, samples=4, steps=3, seed=1, past_is_pad=past_pad)
    assert not torch.equal(unmasked["candidates"][0], ref["candidates"][0])
    # masked scores: row 2 compares its one executed action only
    sc, _ = p.verify(ref["candidates"], p.normalizer.normalize(past), past_pad)
    last = p.normalizer.normalize(past[2, 1])
    want = ((ref["candidates"][2, :, p.n_obs - 2] - last) ** 2).mean(-1)
    torch.testing.assert_close(sc[2], want)
    one = p.predict(obs[1], past[1], samples=4, steps=3, seed=1)
    assert one["actions"].shape == (1, p.action_dim)
    with pytest.raises(ValueError, match=r"obs_history has shape \(7,\); expected \[n_obs=3, obs_dim=13\] or \[B, 3, 13\]"):
        p.predict(torch.zeros(7))


def test_a_deployed_policy_takes_raw_observations(run):
    store, rundir = run
    p = pt.load_policy(rundir, store=store)
    assert isinstance(p, ptpdata.policy.DeployedPolicy)
    s = ptpdata.Store(store)
    w = s.windows(cache=p.policy.config["cache_key"], n_obs=p.policy.n_obs, horizon=p.policy.horizon)
    b = w.get([4])
    rows = w.window_info(4)["obs_rows"]
    t = s.frames(columns=["obs.robot0_eef_pos", "obs.object"])
    raw = {k: np.asarray(t[k].to_pylist(), np.float32)[rows] for k in ("obs.robot0_eef_pos", "obs.object")}
    emb = p.encode(raw)
    np.testing.assert_array_equal(emb.numpy(), b["embedding"][0])
    past = torch.zeros(2, p.policy.action_dim)
    a = p.predict(raw, past, samples=3, steps=3, seed=4)
    e = p.policy.predict(torch.from_numpy(b["embedding"][0]), past, samples=3, steps=3, seed=4)
    assert torch.equal(a["actions"], e["actions"])
    with pytest.raises(KeyError, match="lacks"):
        p.encode({"obs.object": raw["obs.object"]})


def test_a_deployed_policy_runs_the_python_encoder_its_cache_was_built_with(fresh_store, tmp_path):
    from test_cache import TinyNet, image_feature

    img = image_feature(fresh_store)
    prep = dict(resize=[36, 36], crop=[30, 30], mean=[0.5, 0.4, 0.3], std=[0.2, 0.25, 0.3])
    r = pt.build_cache(fresh_store, TinyNet(), images=[img], preprocess=prep, append=["obs.robot0_eef_pos"],
                       progress=False)
    rundir = tmp_path / "run"
    cli("train", "decoder", fresh_store, "--cache", r["key"], "--out", rundir, "--steps", "3", "--n-obs", "2",
        "--horizon", "4", "--layers", "1", "--width", "16", "--heads", "2", "--batch", "4", "--threads", "1",
        "--val-ratio", "0", "--json")
    with pytest.raises(ValueError, match="pass it as encoder=module"):
        pt.load_policy(rundir, store=fresh_store)
    other = TinyNet()
    with torch.no_grad():
        other.fc.bias[0] += 1.0
    with pytest.raises(ValueError, match="not the one cache"):
        pt.load_policy(rundir, store=fresh_store, encoder=other)
    p = pt.load_policy(rundir, store=fresh_store, encoder=TinyNet())
    s = ptpdata.Store(fresh_store)
    w = s.windows(cache=r["key"], n_obs=2, horizon=4)
    rows = w.window_info(3)["obs_rows"]
    raw = {img: s.images(img)[rows],
           "obs.robot0_eef_pos": np.asarray(s.frames(columns=["obs.robot0_eef_pos"]).column(0).to_pylist(), np.float32)[rows]}
    np.testing.assert_allclose(p.encode(raw).numpy(), w.get([3])["embedding"][0], rtol=1e-5, atol=1e-6)
    out = p.predict({k: v[None] for k, v in raw.items()}, None, samples=2, steps=2)
    assert out["actions"].shape == (1, 1, p.policy.action_dim)


def test_a_deployed_image_policy_runs_its_stage1_torchscript_encoder(tmp_path):
    # the demo: stage 1 (a TorchScript export), its cache, stage 2
    demo = tmp_path / "demo"
    cli("demo", "--out", demo, "--episodes", "6", "--encoder-steps", "4", "--decoder-steps", "4")
    store = demo / "store"
    p = pt.load_policy(demo / "runs" / "ptp", store=store)
    assert p.encoder.kind == "torchscript" and p.encoder.images
    s = ptpdata.Store(store)
    key = p.policy.config["cache_key"]
    w = s.windows(cache=key, n_obs=p.policy.n_obs, horizon=p.policy.horizon)
    rows = w.window_info(7)["obs_rows"]
    feats = [im["feature"] for im in p.encoder.images] + p.encoder.lowdim + p.encoder.append
    t = s.frames(columns=[f for f in feats if f not in [im["feature"] for im in p.encoder.images]])
    raw = {im["feature"]: s.images(im["feature"])[rows] for im in p.encoder.images}
    raw.update({k: np.asarray(t[k].to_pylist(), np.float32)[rows] for k in t.column_names})
    np.testing.assert_allclose(p.encode(raw).numpy(), w.get([7])["embedding"][0], rtol=1e-4, atol=1e-5)
