"""The ways a Diffusion Policy or LeRobot user ordinarily calls the package, each of which once
changed what a model sees or how it trains without a word (issue 32): persistent DataLoader
workers that kept epoch 0's order, a `predict` that reseeded the caller's global RNG, batches
that `.to(device)` could not move, simulator state observed by default, negative ids that were
not an IndexError."""

import pickle

import numpy as np
import pytest
import torch

import ptpdata
import ptpdata.torch as pt

SPEC = dict(n_obs=3, horizon=6, subsample=1)


def anchors(batch):
    return list(zip(batch["episode_index"].tolist(), batch["t"].tolist()))


def order(ds, epoch):
    """Epoch ``epoch``'s anchors as a fresh process without workers sees them."""
    ref = pt.WindowBatches(ds.windows, batch_size=ds.batch_size, seed=ds.seed)
    ref.set_epoch(epoch)
    return [a for b in ref for a in anchors(b)]


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_set_epoch_reaches_persistent_workers(store_path, context):
    ds = pt.WindowBatches(store_path, batch_size=4, seed=5, **SPEC)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, persistent_workers=True,
                                         multiprocessing_context=context)
    seen = []
    for epoch in range(3):
        ds.set_epoch(epoch)
        got, epochs = [], set()
        for b in loader:
            got += anchors(b)
            epochs.add(int(b["epoch"]))
        assert epochs == {epoch}, f"the workers yielded epoch {epochs} after set_epoch({epoch})"
        assert got == order(ds, epoch)
        seen.append(got)
    assert seen[0] != seen[1] != seen[2] and sorted(seen[0]) == sorted(seen[2])


def test_resume_reaches_persistent_workers(store_path):
    ds = pt.WindowBatches(store_path, batch_size=3, seed=2, **SPEC)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2, persistent_workers=True)
    ds.set_epoch(0)
    first = next(iter(loader))  # the workers exist now, with the state of that moment
    want = order(ds, 4)
    ds.load_state_dict({"epoch": 4, "batch": 2, "seed": 2, "batch_size": 3, "windows": len(ds.windows)})
    ds.set_epoch(4)  # the usual loop calls it again with the epoch it resumes: a no-op
    got = [a for b in loader for a in anchors(b)]
    assert got == want[2 * 3:]
    ds.set_epoch(5)  # the next epoch is whole again
    assert [a for b in loader for a in anchors(b)] == order(ds, 5)
    assert int(first["epoch"]) == 0


def test_batches_hold_only_tensors_and_move_as_a_dict(store_path):
    ds = pt.WindowBatches(store_path, batch_size=4, seed=0, **SPEC)
    for workers in (0, 2):
        loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers)
        for b in loader:
            assert all(isinstance(v, torch.Tensor) for v in b.values()), {k: type(v) for k, v in b.items()}
            moved = {k: v.to("cpu", non_blocking=True) for k, v in b.items()}
            assert ds.state_after(moved)["batch"] == int(b["batch_index"]) + 1
    # the map-style dataset and the default collate
    md = pt.WindowDataset(store_path, **SPEC)
    b = next(iter(torch.utils.data.DataLoader(md, batch_size=3)))
    assert all(isinstance(v, torch.Tensor) for v in b.values())


def test_negative_and_out_of_range_ids_are_index_errors(store_path):
    w = ptpdata.Windows(store_path, **SPEC)
    with pytest.raises(IndexError, match="-1"):
        w.get([-1])
    with pytest.raises(IndexError, match="out of range"):
        w.get([len(w)])
    with pytest.raises(IndexError):
        w.window_info(-1)
    md = pt.WindowDataset(store_path, **SPEC)
    with pytest.raises(IndexError):
        md[len(md)]


def test_default_observations_leave_out_simulator_state(store_path):
    w = ptpdata.Windows(store_path, **SPEC)
    assert "states" not in w.obs_keys  # robomimic's MuJoCo state vector: privileged
    assert "obs.robot0_eef_pos" in w.obs_keys
    named = ptpdata.Windows(store_path, obs=["states"], **SPEC)
    assert named.obs_keys == ["states"]


def test_lerobot_names_are_the_same_whatever_made_the_store(store_path):
    w = ptpdata.Windows(store_path, names="lerobot", images=["obs.agentview_image"], **SPEC)
    b = w.get([0, 1])
    assert {"observation.state", "observation.images.agentview", "action"} <= set(b)
    assert "obs.robot0_eef_pos" not in b and "states" not in b
    # the numeric observations in store order (the boolean flag keeps its own name, as on disk)
    numeric = [k for k in ptpdata.Windows(store_path, **SPEC).obs_keys if k != "obs.flag"]
    assert w.describe()["arrays"]["observation.state"]["features"] == numeric
    plain = ptpdata.Windows(store_path, obs=numeric, images=["obs.agentview_image"], **SPEC).get([0, 1])
    np.testing.assert_array_equal(b["observation.state"], np.concatenate([plain[k] for k in numeric], -1))
    np.testing.assert_array_equal(b["observation.images.agentview"], plain["obs.agentview_image"])
    names = w.describe()["state_names"]
    assert len(names) == b["observation.state"].shape[-1] and names[:2] == ["ints_int16_0", "ints_int16_1"]
    r = ptpdata.Windows(store_path, rename={"obs.robot0_eef_pos": "eef"}, obs=["obs.robot0_eef_pos"], **SPEC)
    assert set(r.get([0])) >= {"eef", "action"}
    with pytest.raises(ValueError, match="names"):
        ptpdata.Windows(store_path, names="robomimic", **SPEC)


def test_windows_pickle_with_their_names(store_path):
    w = ptpdata.Windows(store_path, names="lerobot", **SPEC)
    w2 = pickle.loads(pickle.dumps(w))
    assert sorted(w2.get([0])) == sorted(w.get([0]))


def test_the_stubs_name_what_the_extension_has_and_signatures_show_every_argument():
    import ast
    import inspect
    import os

    from ptpdata import _native

    pkg = os.path.dirname(ptpdata.__file__)
    assert os.path.isfile(os.path.join(pkg, "py.typed"))
    tree = ast.parse(open(os.path.join(pkg, "_native.pyi")).read())
    stubbed = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            stubbed[node.name] = {n.name for n in node.body if isinstance(n, ast.FunctionDef)}
        elif isinstance(node, ast.FunctionDef):
            stubbed[node.name] = None
    public = {n for n in dir(_native) if not n.startswith("_")}
    assert set(stubbed) == public, (set(stubbed) ^ public)
    for cls, methods in stubbed.items():
        if methods:
            have = set(dir(getattr(_native, cls)))
            assert methods <= have, (cls, methods - have)
    # the native Windows' keyword arguments are the stub's
    stub_args = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == "Windows")
    init = next(n for n in stub_args.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    names = [a.arg for a in init.args.args][2:]
    sig = _native.Windows.__text_signature__ or ""
    for a in names:
        assert a in sig, (a, sig)
    for cls in (pt.WindowBatches, pt.WindowDataset):
        params = inspect.signature(cls.__init__).parameters
        assert {"n_obs", "horizon", "names", "history", "delta_timestamps", "transform"} <= set(params), cls
        assert cls.__init__.__doc__
