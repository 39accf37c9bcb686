"""Parity oracle for `ptpdata sample`: a numpy port of Diffusion Policy's sampler.

`create_indices` and `sample_sequence` follow diffusion_policy/common/sampler.py line by line;
the history subsampling follows ldp (`past[subsample-1::subsample]`, future dense). For every
point of a grid of (n_obs, horizon, subsample, pad_before, pad_after) it runs
`ptpdata sample STORE --all --contents --json` and compares the index set (order included), the
anchors, the pad masks and every observation and action value exactly (float32).

Usage: python dp_sampler.py PTPDATA_BIN STORE OBS_KEYS ACTION_KEY
"""
import glob
import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def create_indices(episode_ends, sequence_length, episode_mask, pad_before=0, pad_after=0):
    pad_before = min(max(pad_before, 0), sequence_length - 1)
    pad_after = min(max(pad_after, 0), sequence_length - 1)
    indices = list()
    for i in range(len(episode_ends)):
        if not episode_mask[i]:
            continue
        start_idx = 0
        if i > 0:
            start_idx = episode_ends[i - 1]
        end_idx = episode_ends[i]
        episode_length = end_idx - start_idx
        min_start = -pad_before
        max_start = episode_length - sequence_length + pad_after
        for idx in range(min_start, max_start + 1):
            buffer_start_idx = max(idx, 0) + start_idx
            buffer_end_idx = min(idx + sequence_length, episode_length) + start_idx
            start_offset = buffer_start_idx - (idx + start_idx)
            end_offset = (idx + sequence_length + start_idx) - buffer_end_idx
            sample_start_idx = 0 + start_offset
            sample_end_idx = sequence_length - end_offset
            indices.append([buffer_start_idx, buffer_end_idx, sample_start_idx, sample_end_idx])
    return np.array(indices, dtype=np.int64).reshape(-1, 4)


def sample_sequence(arr, index, sequence_length):
    buffer_start_idx, buffer_end_idx, sample_start_idx, sample_end_idx = index
    sample = arr[buffer_start_idx:buffer_end_idx]
    data = sample
    if (sample_start_idx > 0) or (sample_end_idx < sequence_length):
        data = np.zeros(shape=(sequence_length,) + arr.shape[1:], dtype=arr.dtype)
        if sample_start_idx > 0:
            data[:sample_start_idx] = sample[0]
        if sample_end_idx < sequence_length:
            data[sample_end_idx:] = sample[-1]
        data[sample_start_idx:sample_end_idx] = sample
    return data


def ldp_split(seq, n_obs, subsample):
    """History subsampled (ending at the current step), future dense."""
    past = seq[: n_obs * subsample][subsample - 1 :: subsample]
    return past, np.concatenate([past, seq[n_obs * subsample :]])


def column(table, name):
    arr = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), -1)
    return arr.to_numpy(zero_copy_only=False).reshape(len(arr), -1)


def main(binary, store, obs_keys, action_key):
    obs_keys = obs_keys.split(",")
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames", "*.parquet")))])
    lengths = pq.read_table(os.path.join(store, "episodes.parquet")).column("length").to_numpy()
    episode_ends = np.cumsum(lengths)
    arrays = {k: column(frames, k).astype(np.float32) for k in obs_keys + [action_key]}
    points = 0
    for n_obs, extra, subsample, pad_before, pad_after in itertools.product([1, 2, 4], [0, 3, 9], [1, 3], [0, 1, 100], [0, 2, 100]):
        horizon = n_obs + extra
        seq_len = (horizon - n_obs) + n_obs * subsample
        indices = create_indices(episode_ends, seq_len, np.ones(len(lengths), bool), pad_before, pad_after)
        cmd = [binary, "sample", store, "--all", "--contents", "--json", "--n-obs", str(n_obs), "--horizon", str(horizon),
               "--subsample", str(subsample), "--pad-before", str(pad_before), "--pad-after", str(pad_after),
               "--obs", ",".join(obs_keys), "--action", action_key]
        out = subprocess.run(cmd, capture_output=True, text=True)
        where = dict(n_obs=n_obs, horizon=horizon, subsample=subsample, pad_before=pad_before, pad_after=pad_after)
        if len(indices) == 0:
            assert out.returncode == 2 and "no episode can hold" in out.stderr, (where, out.stderr)
            points += 1
            continue
        assert out.returncode == 0, (where, out.stderr)
        rep = json.loads(out.stdout)
        got = np.array([w["dp_index"] for w in rep["shown"]], dtype=np.int64).reshape(-1, 4)
        assert rep["windows"] == len(indices) and np.array_equal(got, indices), (where, got[:5], indices[:5])
        pad_all = None
        for w, index in zip(rep["shown"], indices):
            ep = int(np.searchsorted(episode_ends, index[0], side="right"))
            start_idx = 0 if ep == 0 else int(episode_ends[ep - 1])
            idx = int(index[0]) - start_idx - int(index[2])  # the window's episode-local start
            assert w["episode_index"] == ep and w["start"] == idx, (where, w["episode_index"], ep, w["start"], idx)
            assert w["t"] == idx + n_obs * subsample - 1, where
            pos = np.arange(seq_len)
            pad_all = (pos < index[2]) | (pos >= index[3])
            obs_pad, act_pad = ldp_split(pad_all, n_obs, subsample)
            assert w["obs_is_pad"] == obs_pad.tolist() and w["action_is_pad"] == act_pad.tolist(), where
            for c, k in enumerate(obs_keys):
                want, _ = ldp_split(sample_sequence(arrays[k], index, seq_len), n_obs, subsample)
                have = np.array(w["obs"][c], dtype=np.float32).reshape(want.shape)
                assert np.array_equal(have, want), (where, k)
            _, want = ldp_split(sample_sequence(arrays[action_key], index, seq_len), n_obs, subsample)
            have = np.array(w["actions"], dtype=np.float32).reshape(want.shape)
            assert np.array_equal(have, want), (where, action_key)
        points += 1
    print("OK", points, "grid points")


if __name__ == "__main__":
    main(*sys.argv[1:5])
