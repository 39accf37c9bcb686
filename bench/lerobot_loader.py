"""LeRobot's loader on a ptpdata export, for bench/python_loader.py (runs in the LeRobot venv).

Usage: python lerobot_loader.py DATASET_ROOT OBS_KEY ACTION_KEY FPS N_OBS HORIZON BATCH WORKERS SECONDS

`LeRobotDataset` with `delta_timestamps` giving the same window as ptpdata's (n_obs past
observations ending at the current step, n_obs - 1 past actions, the current one and the future up
to horizon tokens), through a shuffling `DataLoader` as LeRobot's train script builds it. Prints
one JSON line: windows/s after the first batch (worker start-up not counted).
"""
import json
import os
import sys


def main(root, obs_key, action_key, fps, n_obs, horizon, batch, workers, seconds):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    fps, n_obs, horizon, batch, workers, seconds = float(fps), int(n_obs), int(horizon), int(batch), int(workers), float(seconds)
    delta = {
        obs_key: [(i - (n_obs - 1)) / fps for i in range(n_obs)],
        action_key: [(i - (n_obs - 1)) / fps for i in range(horizon)],
    }
    ds = LeRobotDataset(repo_id="ptpdata/bench", root=root, delta_timestamps=delta)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers,
                                         drop_last=True, persistent_workers=workers > 0)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from python_loader import time_loader  # the same timing loop as ptpdata's side

    rate, first = time_loader(loader, seconds, key=action_key)
    shapes = {k: list(first[k].shape) for k in (obs_key, action_key)}
    import lerobot

    print(json.dumps({"windows_per_second": rate, "shapes": shapes,
                      "lerobot_version": getattr(lerobot, "__version__", "?"), "workers": workers}))


if __name__ == "__main__":
    main(*sys.argv[1:])
