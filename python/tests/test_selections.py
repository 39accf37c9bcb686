"""What Diffusion Policy and LeRobot configs set first, in ptpdata's terms (issue 32): per-key
history (DP's n_obs_steps per key, LeRobot's delta_timestamps), a transform hook that runs in the
DataLoader worker, normalisers from the store's statistics, images as numpy arrays."""

import numpy as np
import pytest
import torch

import ptpdata
import ptpdata.torch as pt


def test_per_key_history_is_the_last_k_observations_with_its_own_mask(store_path):
    full = ptpdata.Windows(store_path, n_obs=4, horizon=6, obs=["obs.robot0_eef_pos", "obs.object"],
                           images=["obs.agentview_image"])
    w = ptpdata.Windows(store_path, horizon=6, obs=["obs.robot0_eef_pos", "obs.object"],
                        images=["obs.agentview_image"], history={"obs.agentview_image": 2, "obs.robot0_eef_pos": 4})
    assert w.spec["n_obs"] == 4 and len(w) == len(full)
    a, b = full.get([0, 3]), w.get([0, 3])
    assert b["obs.agentview_image"].shape[1] == 2 and b["obs.robot0_eef_pos"].shape[1] == 4
    np.testing.assert_array_equal(b["obs.agentview_image"], a["obs.agentview_image"][:, -2:])
    np.testing.assert_array_equal(b["obs.agentview_image_is_pad"], a["obs_is_pad"][:, -2:])
    np.testing.assert_array_equal(b["obs.object"], a["obs.object"])  # not named: n_obs
    batches = pt.WindowBatches(w, batch_size=4, seed=0)
    first = next(iter(batches))
    assert first["obs.agentview_image"].shape[1] == 2
    with pytest.raises(ValueError, match="not observation or image keys"):
        ptpdata.Windows(store_path, history={"obs.nope": 2})
    with pytest.raises(ValueError, match="pass n_obs=5"):
        ptpdata.Windows(store_path, n_obs=3, history={"obs.object": 5})


def test_delta_timestamps_as_lerobots_diffusion_config_writes_them(store_path):
    fps = ptpdata.Store(store_path).info()["fps"]
    n_obs, horizon = 2, 8
    delta = {  # LeRobot's DiffusionConfig: observation_delta_indices, action_delta_indices
        "observation.images.agentview": [i / fps for i in range(1 - n_obs, 1)],
        "observation.state": [i / fps for i in range(1 - n_obs, 1)],
        "action": [i / fps for i in range(1 - n_obs, 1 - n_obs + horizon)],
    }
    args = ptpdata.window_args_from_delta_timestamps(delta, fps)
    assert args == {"n_obs": 2, "subsample": 1, "horizon": 8, "history": None}
    w = ptpdata.Windows(store_path, names="lerobot", images=["obs.agentview_image"], delta_timestamps=delta)
    ref = ptpdata.Windows(store_path, names="lerobot", images=["obs.agentview_image"], n_obs=2, horizon=8)
    assert len(w) == len(ref)
    np.testing.assert_array_equal(w.get([5])["action"], ref.get([5])["action"])
    # a stride and a shorter image history
    d2 = {"img": [-4 / fps, 0.0], "state": [-12 / fps, -8 / fps, -4 / fps, 0.0],
          "action": [-12 / fps, -8 / fps, -4 / fps, 0.0, 1 / fps, 2 / fps]}
    assert ptpdata.window_args_from_delta_timestamps(d2, fps) == {
        "n_obs": 4, "subsample": 4, "horizon": 6, "history": {"img": 2}}
    with pytest.raises(ValueError, match="holds the actions at"):
        ptpdata.window_args_from_delta_timestamps({"s": [-1 / fps, 0.0], "action": [0.0, 1 / fps]}, fps)
    with pytest.raises(ValueError, match="fall between frames"):
        ptpdata.window_args_from_delta_timestamps({"s": [-0.013, 0.0]}, fps)
    with pytest.raises(ValueError, match="not both"):
        ptpdata.Windows(store_path, n_obs=2, delta_timestamps=delta)


def _bump(batch):
    batch = dict(batch)
    batch["action"] = batch["action"] + 1000.0
    batch["pid"] = torch.tensor(__import__("os").getpid())
    return batch


def test_transform_runs_in_the_worker_on_every_batch(store_path):
    spec = dict(n_obs=3, horizon=6)
    plain = list(pt.WindowBatches(store_path, batch_size=4, seed=1, **spec))
    ds = pt.WindowBatches(store_path, batch_size=4, seed=1, transform=_bump, **spec)
    got = list(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2))
    assert len(got) == len(plain)
    for a, b in zip(plain, got):
        torch.testing.assert_close(b["action"], a["action"] + 1000.0)
    assert {int(b["pid"]) for b in got} != {__import__("os").getpid()}
    md = pt.WindowDataset(store_path, transform=_bump, **spec)
    one = next(iter(torch.utils.data.DataLoader(md, batch_size=3, num_workers=1)))
    assert one["action"].min() > 900


def test_normalizers_from_the_stores_statistics(store_path):
    w = ptpdata.Windows(store_path, names="lerobot", n_obs=2, horizon=4)
    stats = ptpdata.Store(store_path).stats()["features"]
    b = pt.to_torch(w.get(range(len(w))))
    lim = pt.normalizer(w, "limits")
    assert set(lim.keys) == {"observation.state", "action"}
    n = lim.normalize(b)
    assert n["action"].min() >= -1 - 1e-6 and n["action"].max() <= 1 + 1e-6
    # every window together covers every frame: the extremes land on -1 and 1 exactly
    torch.testing.assert_close(n["action"].amin(dim=(0, 1)), -torch.ones(7), atol=1e-5, rtol=0)
    torch.testing.assert_close(n["action"].amax(dim=(0, 1)), torch.ones(7), atol=1e-5, rtol=0)
    torch.testing.assert_close(lim.unnormalize(n)["action"], b["action"], atol=1e-5, rtol=1e-5)
    assert n["obs_is_pad"] is b["obs_is_pad"]  # keys it does not know pass through
    g = pt.normalizer(w, "gaussian")
    mean = np.concatenate([np.atleast_1d(stats[f]["mean"]) for f in w.describe()["arrays"]["observation.state"]["features"]])
    scale, offset = g.params("observation.state")
    std = np.concatenate([np.atleast_1d(stats[f]["std"]) for f in w.describe()["arrays"]["observation.state"]["features"]])
    keep = std >= 1e-4
    np.testing.assert_allclose(-offset.numpy()[keep] / scale.numpy()[keep], mean[keep], rtol=1e-5)
    dp = pt.normalizer(w, "dp-lowdim")
    s, o = dp.params("observation.state")
    assert torch.all(s == s[0]) and torch.all(o == 0)
    assert dp.normalize(b)["observation.state"].abs().max() <= 1 + 1e-6
    assert torch.equal(dp.params("action")[0], torch.ones_like(dp.params("action")[0]))
    moved = lim.to("cpu")
    assert moved.state_dict().keys() == lim.state_dict().keys()
    with pytest.raises(ValueError, match="mode="):
        pt.normalizer(w, "minmax")
    with pytest.raises(ValueError, match="not among"):
        pt.normalizer(w, "limits", keys=["observation.nope"])


def test_images_as_a_numpy_view(store_path):
    st = ptpdata.Store(store_path)
    im = st.images("obs.agentview_image", episodes=[1])
    assert im.dtype == np.uint8 and im.shape[1:] == (32, 32, 3)
    col = st.frames(columns=["obs.agentview_image"], episodes=[1]).column(0)
    assert im.shape[0] == len(col)
    np.testing.assert_array_equal(im[2].reshape(-1), np.frombuffer(col[2].as_py(), dtype=np.uint8))
    with pytest.raises(ValueError, match="not an image feature"):
        st.images("actions")


def test_episodes_and_where_select_as_the_cli_does(store_path):
    from conftest import cli

    want = cli("sample", store_path, "--n-obs", "2", "--horizon", "4", "--episodes", "3,0", "--all",
               "--json", json_out=True)
    w = ptpdata.Windows(store_path, n_obs=2, horizon=4, episodes=[3, 0])
    assert len(w) == want["windows"]
    got = [(w.window_info(i)["episode_index"], w.window_info(i)["t"]) for i in range(len(w))]
    assert got == [(s["episode_index"], s["t"]) for s in want["shown"]]
    assert {e for e, _ in got} == {0, 3}
    lengths = {r["episode_index"]: r["length"] for r in ptpdata.Store(store_path).episodes().to_pylist()}
    long = ptpdata.Windows(store_path, n_obs=2, horizon=4, where=lambda r: r["length"] >= 8)
    assert {long.window_info(i)["episode_index"] for i in range(len(long))} == {e for e, n in lengths.items() if n >= 8}
    # a held-out split drawn among the chosen episodes
    tr = ptpdata.Windows(store_path, n_obs=2, horizon=4, episodes=[0, 1, 2, 3], val_ratio=0.25)
    va = ptpdata.Windows(store_path, n_obs=2, horizon=4, episodes=[0, 1, 2, 3], val_ratio=0.25, val=True)
    e_tr = {tr.window_info(i)["episode_index"] for i in range(len(tr))}
    e_va = {va.window_info(i)["episode_index"] for i in range(len(va))}
    assert e_tr | e_va == {0, 1, 2, 3} and not e_tr & e_va and len(e_va) == 1
    with pytest.raises(ptpdata.PtpdataError, match="episode 9 is not in the store"):
        ptpdata.Windows(store_path, episodes=[9])
    with pytest.raises(ValueError, match="keeps no episode"):
        ptpdata.Windows(store_path, where=lambda r: False)


def test_timestamps_and_tasks_in_batches(store_path):
    w = ptpdata.Windows(store_path, n_obs=2, horizon=4, timestamps=True, tasks=True)
    b = w.get(range(len(w)))
    t = ptpdata.Store(store_path).frames(columns=["episode_index", "frame_index", "timestamp"]).to_pylist()
    stamp = {(r["episode_index"], r["frame_index"]): r["timestamp"] for r in t}
    assert b["timestamp"].dtype == np.float64
    for e, step, ts in zip(b["episode_index"], b["t"], b["timestamp"]):
        assert ts == stamp[(int(e), int(step))]
    name = ptpdata.Store(store_path).info()["dataset_name"]
    assert w.tasks == [name] and set(b["task_index"].tolist()) == {0}  # no task recorded: the dataset's name
    batch = next(iter(pt.WindowBatches(w, batch_size=4, seed=0)))
    assert batch["timestamp"].dtype == torch.float64 and batch["task_index"].dtype == torch.int64
    assert "timestamp" not in ptpdata.Windows(store_path, n_obs=2, horizon=4).get([0])


def test_lerobot_tasks_reach_the_batches(tmp_path):
    from conftest import REPO, cli

    store = tmp_path / "g1"
    cli("ingest", REPO.parent / "shared/testdata/lerobot/v21-g1", "--out", store, "--no-video", "-q")
    w = ptpdata.Windows(store, n_obs=2, horizon=4, tasks=True)
    assert w.tasks == ["Pick up the yellow bottle on the table."]
    assert set(w.get([0, len(w) - 1])["task_index"].tolist()) == {0}
