"""Windows from Python equal the CLI's `ptpdata sample --json` on the same store, spec and
selection: anchors, rows, pad masks and values."""

import numpy as np
import pytest

import ptpdata
from conftest import cli

SPECS = [
    dict(n_obs=4, horizon=8, subsample=1),
    dict(n_obs=3, horizon=6, subsample=2, pad_before=2, pad_after=3),
]


def sample_json(store, spec, extra=()):
    args = ["sample", store, "--json", "--all", "--contents"]
    for k, v in spec.items():
        args += [f"--{k.replace('_', '-')}", v]
    return cli(*args, *extra, json_out=True)


@pytest.mark.parametrize("spec", SPECS)
def test_every_window_equals_the_cli(store_path, spec):
    want = sample_json(store_path, spec)
    w = ptpdata.Windows(store_path, **spec)
    assert len(w) == want["windows"]
    d = w.describe()
    assert d["obs_keys"] == want["obs_keys"] and d["action_key"] == want["action_key"]
    assert d["sequence_length"] == want["sequence_length"]
    b = w.get(range(len(w)))
    n_obs, h = spec["n_obs"], spec["horizon"]
    for i, s in enumerate(want["shown"]):
        info = w.window_info(i)
        for k in ("episode_index", "t", "start", "dp_index", "obs_rows", "action_rows",
                  "obs_is_pad", "action_is_pad"):
            assert info[k] == s[k], (i, k)
        assert b["episode_index"][i] == s["episode_index"] and b["t"][i] == s["t"]
        assert list(b["obs_is_pad"][i]) == s["obs_is_pad"]
        assert list(b["action_is_pad"][i]) == s["action_is_pad"]
        np.testing.assert_array_equal(b["action"][i].reshape(-1), np.float32(s["actions"]))
        for k, key in enumerate(w.obs_keys):
            np.testing.assert_array_equal(b[key][i].reshape(-1), np.float32(s["obs"][k]))
        assert b["action"].shape[1:] == (h, len(s["actions"]) // h)
        assert b[w.obs_keys[0]].shape[1] == n_obs


def test_selection_and_features_as_the_cli(store_path):
    spec = dict(n_obs=2, horizon=4)
    for extra, kw in [
        (["--val-ratio", "0.4"], dict(val_ratio=0.4)),
        (["--val-ratio", "0.4", "--val", "--split-seed", "7"], dict(val_ratio=0.4, val=True, split_seed=7)),
        (["--obs", "obs.robot0_eef_pos"], dict(obs=["obs.robot0_eef_pos"])),
    ]:
        want = sample_json(store_path, spec, extra)
        w = ptpdata.Windows(store_path, **spec, **kw)
        assert len(w) == want["windows"], extra
        got = [(w.window_info(i)["episode_index"], w.window_info(i)["t"]) for i in range(len(w))]
        assert got == [(s["episode_index"], s["t"]) for s in want["shown"]], extra


def test_images_stay_uint8_in_the_store_layout(store_path):
    s = ptpdata.Store(store_path)
    img = next(f for f in s.info()["features"] if f["name"].endswith("agentview_image"))
    w = s.windows(n_obs=3, horizon=4, images=[img["name"]])
    b = w.get([0, 7])
    x = b[img["name"]]
    assert x.dtype == np.uint8 and x.shape == (2, 3, *img["shape"])
    # frame by frame equal to the store's pixels at the window's rows
    frames = s.frames(columns=[img["name"]])
    pix = frames[img["name"]]
    for j, i in enumerate([0, 7]):
        for k, row in enumerate(w.window_info(i)["obs_rows"]):
            v = pix[row].as_py()
            want = np.frombuffer(v, np.uint8) if isinstance(v, bytes) else np.asarray(v, np.uint8)
            np.testing.assert_array_equal(x[j, k].reshape(-1), want.reshape(-1))


def test_bad_specs_raise_clear_errors(store_path):
    with pytest.raises(ptpdata.PtpdataError, match="no episode can hold a window"):
        ptpdata.Windows(store_path, n_obs=400, horizon=800, pad_after=0, pad_before=0)
    with pytest.raises(ptpdata.PtpdataError, match='no feature "nope"'):
        ptpdata.Windows(store_path, obs=["nope"])
    with pytest.raises(ValueError, match="not both"):
        ptpdata.Windows(store_path, obs=["obs.robot0_eef_pos"], cache="abc")
    with pytest.raises(ptpdata.PtpdataError, match="no cache entry"):
        ptpdata.Windows(store_path, cache="0123")
    with pytest.raises(ValueError, match="not a uint8 image"):
        ptpdata.Windows(store_path, images=["obs.robot0_eef_pos"])
    with pytest.raises(IndexError):
        ptpdata.Windows(store_path, n_obs=2, horizon=4).get([10**6])
