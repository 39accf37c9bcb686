"""Python references for `ptpdata bench sampler`.

Reads the bench store's columns with pyarrow (not timed), then times, on windows of n_obs 16 /
horizon 32 in random order, batches of 64:
  (i)  dp_port: Diffusion Policy's SequenceSampler (create_indices + sample_sequence, with
       key_first_k so only the 16 history rows of the embedding are read), one window at a time,
       then np.stack into a batch as a DataLoader's collate does;
  (ii) numpy_gather: whole batches by fancy indexing with clamped indices and pad masks, the
       fastest thing a Python user can write.
  (iii) pyarrow_read: reading the store's zstd parquet shards (the two columns) into numpy.
Prints one JSON line with windows/s for (i) and (ii) and the seconds of (iii).

Usage: python sampler_reference.py STORE OBS_KEY ACTION_KEY N_OBS HORIZON PAD_BEFORE PAD_AFTER SECONDS
"""
import glob
import json
import os
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def create_indices(episode_ends, sequence_length, pad_before=0, pad_after=0):
    pad_before = min(max(pad_before, 0), sequence_length - 1)
    pad_after = min(max(pad_after, 0), sequence_length - 1)
    indices = []
    for i in range(len(episode_ends)):
        start_idx = 0 if i == 0 else episode_ends[i - 1]
        episode_length = episode_ends[i] - start_idx
        for idx in range(-pad_before, episode_length - sequence_length + pad_after + 1):
            buffer_start_idx = max(idx, 0) + start_idx
            buffer_end_idx = min(idx + sequence_length, episode_length) + start_idx
            start_offset = buffer_start_idx - (idx + start_idx)
            end_offset = (idx + sequence_length + start_idx) - buffer_end_idx
            indices.append([buffer_start_idx, buffer_end_idx, start_offset, sequence_length - end_offset])
    return np.array(indices, dtype=np.int64)


class SequenceSampler:
    """diffusion_policy/common/sampler.py, with key_first_k."""

    def __init__(self, arrays, indices, sequence_length, key_first_k):
        self.arrays, self.indices, self.sequence_length, self.key_first_k = arrays, indices, sequence_length, key_first_k

    def sample_sequence(self, idx):
        buffer_start_idx, buffer_end_idx, sample_start_idx, sample_end_idx = self.indices[idx]
        result = {}
        for key, input_arr in self.arrays.items():
            if key not in self.key_first_k:
                sample = input_arr[buffer_start_idx:buffer_end_idx]
            else:
                n_data = buffer_end_idx - buffer_start_idx
                k_data = min(self.key_first_k[key], n_data)
                sample = np.full((n_data,) + input_arr.shape[1:], fill_value=np.nan, dtype=input_arr.dtype)
                sample[:k_data] = input_arr[buffer_start_idx:buffer_start_idx + k_data]
            data = sample
            if (sample_start_idx > 0) or (sample_end_idx < self.sequence_length):
                data = np.zeros((self.sequence_length,) + input_arr.shape[1:], dtype=input_arr.dtype)
                if sample_start_idx > 0:
                    data[:sample_start_idx] = sample[0]
                if sample_end_idx < self.sequence_length:
                    data[sample_end_idx:] = sample[-1]
                data[sample_start_idx:sample_end_idx] = sample
            result[key] = data
        return result


def column(table, name):
    arr = table.column(name).combine_chunks()
    return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), -1)


def timed(fn, seconds):
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += fn()
    return n / (time.perf_counter() - t0)


def main(store, obs_key, action_key, n_obs, horizon, pad_before, pad_after, seconds):
    n_obs, horizon, pad_before, pad_after, seconds = int(n_obs), int(horizon), int(pad_before), int(pad_after), float(seconds)
    frames = pa.concat_tables([pq.read_table(p, columns=[obs_key, action_key]) for p in sorted(glob.glob(os.path.join(store, "frames", "*.parquet")))])
    lengths = pq.read_table(os.path.join(store, "episodes.parquet")).column("length").to_numpy()
    obs, act = column(frames, obs_key).astype(np.float32), column(frames, action_key).astype(np.float32)
    ends = np.cumsum(lengths)
    seq = horizon
    indices = create_indices(ends, seq, pad_before, pad_after)
    rng = np.random.default_rng(0)
    batch = 64

    sampler = SequenceSampler({"obs": obs, "action": act}, indices, seq, {"obs": n_obs})

    def dp_batch():
        ids = rng.integers(0, len(indices), batch)
        items = [sampler.sample_sequence(i) for i in ids]
        o = np.stack([it["obs"][:n_obs] for it in items])
        a = np.stack([it["action"] for it in items])
        assert o.shape == (batch, n_obs, obs.shape[1]) and a.shape == (batch, horizon, act.shape[1])
        return batch

    # For the gather: each window's episode bounds and its start in episode-local terms.
    ep_of = np.searchsorted(ends, indices[:, 0], side="right")
    lo = np.where(ep_of == 0, 0, ends[np.maximum(ep_of - 1, 0)])
    hi = ends[ep_of] - 1
    start = indices[:, 0] - indices[:, 2]  # global row of window position 0 (may precede lo)
    pos_obs, pos_act = np.arange(n_obs), np.arange(horizon)

    def gather_batch():
        ids = rng.integers(0, len(indices), batch)
        s, l, h = start[ids][:, None], lo[ids][:, None], hi[ids][:, None]
        ro, ra = s + pos_obs, s + pos_act
        o = obs[np.clip(ro, l, h)]
        a = act[np.clip(ra, l, h)]
        obs_is_pad = (ro < l) | (ro > h)
        action_is_pad = (ra < l) | (ra > h)
        assert o.shape == (batch, n_obs, obs.shape[1]) and obs_is_pad.shape == (batch, n_obs)
        return batch

    # (iii) pyarrow reading the same zstd parquet shards into numpy (what a streaming loader pays
    # before it can cut a single window)
    t0 = time.perf_counter()
    reps = 0
    while reps < 3 or time.perf_counter() - t0 < seconds:
        for p in sorted(glob.glob(os.path.join(store, "frames", "*.parquet"))):
            t = pq.read_table(p, columns=[obs_key, action_key])
            column(t, obs_key), column(t, action_key)
        reps += 1
    read_seconds = (time.perf_counter() - t0) / reps

    print(json.dumps({"windows": int(len(indices)), "dp_port_windows_per_second": timed(dp_batch, seconds),
                      "numpy_gather_windows_per_second": timed(gather_batch, seconds),
                      "pyarrow_read_seconds": read_seconds}))


if __name__ == "__main__":
    main(*sys.argv[1:9])
