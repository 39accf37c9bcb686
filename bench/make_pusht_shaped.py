"""Writes a replay buffer shaped like Diffusion Policy's real PushT one (pusht_cchi_v7_replay.zarr:
206 episodes, 25,650 frames, img float32 (N, 96, 96, 3) holding 0..255, state (N, 5),
keypoint (N, 9, 2), action (N, 2), n_contacts (N, 1); zarr's default Blosc lz4 + shuffle, img in
chunks of 161 frames as DP's ReplayBuffer writes it) and the same data as a robomimic HDF5 file
(img as uint8, gzip-1 chunks of 16 frames), for `ptpdata bench zarr`:

    make_pusht_shaped.py OUT_DIR [EPISODES]
Prints {"episodes": E, "frames": N} as JSON.
"""
import json
import os
import shutil
import sys

import h5py
import numpy as np
import zarr
from numcodecs import Blosc

out, episodes = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 206
rng = np.random.default_rng(3)
lens = rng.integers(49, 200, size=episodes)
lens = (lens * (25650 * episodes / 206) / lens.sum()).astype(int).clip(10)
n = int(lens.sum())
ends = np.cumsum(lens).astype(np.int64)
os.makedirs(out, exist_ok=True)
zp, hp = os.path.join(out, "pusht.zarr"), os.path.join(out, "pusht.hdf5")
shutil.rmtree(zp, ignore_errors=True)
root = zarr.group(zarr.DirectoryStore(zp))
data, meta = root.create_group("data"), root.create_group("meta")
img = data.zeros("img", shape=(n, 96, 96, 3), chunks=(161, 96, 96, 3), dtype=np.float32)
yy, xx = np.mgrid[0:96, 0:96]


def frames(a, b):
    """A light background, a grey T and a blue disc that move over time (like PushT renders)."""
    t = np.arange(a, b)[:, None, None]
    f = np.full((b - a, 96, 96, 3), 235.0, np.float32)
    cx, cy = 48 + 20 * np.sin(t * 0.05), 48 + 20 * np.cos(t * 0.03)
    tee = (np.abs(yy - cy) < 4) & (np.abs(xx - cx) < 14) | (np.abs(xx - cx) < 4) & (yy - cy > 0) & (yy - cy < 20)
    disc = (yy - (96 - cy)) ** 2 + (xx - (96 - cx)) ** 2 < 30
    f[tee] = [119, 136, 153]
    f[disc] = [65, 105, 225]
    return f


with h5py.File(hp, "w") as h:
    g = h.create_group("data")
    g.attrs["env_args"] = json.dumps({"env_name": "PushT", "env_kwargs": {"control_freq": 10}})
    start = 0
    for e, ln in enumerate(lens):
        f = frames(start, start + ln)
        d = g.create_group(f"demo_{e}")
        state = rng.uniform(0, 512, (ln, 5)).astype(np.float32)
        action = rng.uniform(0, 512, (ln, 2)).astype(np.float32)
        kp = rng.uniform(0, 512, (ln, 9, 2)).astype(np.float32)
        nc = rng.integers(0, 3, (ln, 1)).astype(np.float32)
        d.create_dataset("obs/img", data=f.astype(np.uint8), chunks=(min(16, ln), 96, 96, 3),
                         compression="gzip", compression_opts=1)
        d.create_dataset("obs/state", data=state)
        d.create_dataset("obs/keypoint", data=kp)
        d.create_dataset("obs/n_contacts", data=nc)
        d.create_dataset("actions", data=action)
        d.attrs["num_samples"] = ln
        for k, v in [("state", state), ("keypoint", kp), ("n_contacts", nc), ("action", action)]:
            if e == 0:
                data.zeros(k, shape=(n,) + v.shape[1:], chunks=(min(n, 8192),) + v.shape[1:], dtype=np.float32)
            data[k][start:start + ln] = v
        start += ln
for a in range(0, n, 161):
    img[a:min(a + 161, n)] = frames(a, min(a + 161, n))
meta.array("episode_ends", ends)
print(json.dumps({"episodes": episodes, "frames": n}))
