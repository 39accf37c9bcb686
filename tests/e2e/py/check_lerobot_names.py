"""Runs in the LeRobot venv (Python 3.12, lerobot 0.6.1): loads a `ptpdata export --names lerobot`
dataset with the real `LeRobotDataset` and compares it with the store it came from.

Usage: python check_lerobot_names.py DATASET STORE

Checks: LeRobot's policy-feature detection sees STATE (`observation.state`), ACTION (`action`) and
VISUAL (`observation.images.*`) features; `observation.state` is the store's low-dim observation
columns concatenated (float32) in the order info.json's `names` gives; `action` equals the
store's actions; camera frames decode (within the codec's error); `delta_timestamps` windows give
the next actions with LeRobot's padding at the episode end. Prints a JSON report.
"""
import glob
import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main(root, store):
    import numpy as np
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    manifest = json.load(open(os.path.join(store, "manifest.json")))
    feats = manifest["features"]
    state_src = [f for f in feats if f["kind"] == "state" and f["dtype"] != "bool"
                 and f["name"].startswith(("obs.", "observation."))]
    action_src = [f for f in feats if f["kind"] == "action"]
    images = [f for f in feats if f["kind"] == "image"]
    table = pq.read_table(sorted(glob.glob(os.path.join(store, "frames", "*.parquet"))))

    def rows(name, width):
        col = table.column(name).combine_chunks()
        vals = col.flatten() if hasattr(col, "flatten") else col
        return np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(len(table), width)

    want_state = np.concatenate(
        [rows(f["name"], int(np.prod(f["shape"]) if f["shape"] else 1)) for f in state_src], axis=1)
    want_action = np.concatenate(
        [rows(f["name"], int(np.prod(f["shape"]) if f["shape"] else 1)) for f in action_src], axis=1)

    ds = LeRobotDataset(repo_id="ptpdata/names", root=root)
    pf = dataset_to_policy_features(ds.meta.features)
    kinds = {k: v.type.name for k, v in pf.items()}
    assert kinds.get("observation.state") == "STATE", kinds
    assert kinds.get("action") == "ACTION", kinds
    cams = sorted(k for k, v in kinds.items() if v == "VISUAL")
    assert len(cams) == len(images) and all(c.startswith("observation.images.") for c in cams), kinds
    names = ds.meta.features["observation.state"]["names"]
    assert len(names) == want_state.shape[1], (names, want_state.shape)
    assert len(ds) == len(table), (len(ds), len(table))

    worst_state = worst_action = worst_px = 0.0
    picks = sorted(set([0, 1, len(ds) // 2, len(ds) - 1]))
    for i in picks:
        item = ds[i]
        s = item["observation.state"].numpy()
        a = item["action"].numpy()
        assert s.dtype == np.float32 and a.dtype == np.float32
        worst_state = max(worst_state, float(np.abs(s - want_state[i].astype(np.float32)).max()))
        worst_action = max(worst_action, float(np.abs(a - want_action[i].astype(np.float32)).max()))
        for f, cam in zip(images, cams):
            img = item[cam].numpy()  # (C, H, W) in [0, 1]
            h, w, c = f["shape"]
            assert img.shape == (c, h, w), (cam, img.shape)
            raw = np.frombuffer(table.column(f["name"])[i].as_py(), dtype=np.uint8).reshape(h, w, c)
            diff = np.abs(img.transpose(1, 2, 0) * 255.0 - raw.astype(np.float64)).mean()
            worst_px = max(worst_px, float(diff))
    assert worst_state == 0.0, worst_state
    assert worst_action == 0.0, worst_action
    assert worst_px < 6.0, worst_px

    # delta_timestamps: the current and next two actions; past the episode's end LeRobot pads
    # with the last one and flags it.
    fps = ds.meta.fps
    ds2 = LeRobotDataset(repo_id="ptpdata/names", root=root,
                         delta_timestamps={"action": [0.0, 1 / fps, 2 / fps]})
    ep = ds2.meta.episodes
    first_len = int(ep["length"][0])
    item = ds2[first_len - 1]  # the first episode's last frame
    win = item["action"].numpy()
    assert win.shape == (3, want_action.shape[1]), win.shape
    assert np.array_equal(win[0], want_action[first_len - 1].astype(np.float32))
    assert item["action_is_pad"].tolist() == [False, True, True], item["action_is_pad"]
    item = ds2[0]
    assert np.array_equal(item["action"].numpy(), want_action[0:3].astype(np.float32))
    import lerobot
    print(json.dumps({"lerobot": lerobot.__version__, "policy_features": kinds, "state_names": names,
                      "frames": len(ds), "mean_abs_pixel_error_max": worst_px}))


if __name__ == "__main__":
    main(*sys.argv[1:])
