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
