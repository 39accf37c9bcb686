"""Writes robomimic-layout HDF5 fixtures with h5py (the tool robomimic itself uses).

Usage: python make_robomimic.py OUT.hdf5 VARIANT

VARIANT `good` exercises: demo numbering with gaps and numbers past 9 (demo_0, demo_2, demo_10,
demo_11, demo_100, stored in h5py's alphabetical order), two uint8 HWC cameras with gzip and
h5py's automatic chunking (which splits every axis), one camera with explicit odd chunks and
shuffle+gzip, float32 and float64 low-dim obs, a bool obs (h5py enum), next_obs, masks as
fixed-length byte strings, env_args JSON, and one obs per integer width at its extremes. The other variants are each one bad input.
"""
import json
import sys

import h5py
import numpy as np

NUMBERS = [0, 2, 10, 11, 100]


def demo(g, rng, n, variant, num):
    img = lambda: (np.linspace(0, 200, 32 * 32 * 3, dtype=np.float64).reshape(32, 32, 3)[None]
                   + rng.integers(0, 40, size=(n, 1, 1, 3))).astype(np.uint8)
    actions = rng.uniform(-1, 1, size=(n, 7))
    if variant == "nan_actions" and num == 10:
        actions[3, 2] = np.nan
    g.create_dataset("actions", data=actions)
    g.create_dataset("rewards", data=(np.arange(n) == n - 1).astype(np.float64))
    g.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.int64))
    g.create_dataset("states", data=rng.normal(size=(n, 12)))
    g.attrs["num_samples"] = n
    g.attrs["model_file"] = f"<mujoco model='fixture_{num}'/>"
    for grp in ("obs", "next_obs"):
        o = g.create_group(grp)
        o.create_dataset("agentview_image", data=img(), compression="gzip")
        o.create_dataset("robot0_eye_in_hand_image", data=img(), compression="gzip", compression_opts=6,
                         shuffle=True, chunks=(3, 7, 5, 3))
        o.create_dataset("robot0_eef_pos", data=rng.normal(size=(n, 3)).astype(np.float32))
        o.create_dataset("object", data=rng.normal(size=(n, 10)))
        o.create_dataset("flag", data=rng.integers(0, 2, size=n).astype(bool))
        # every other integer width, signed and unsigned, at the extremes of their ranges
        for dt in (np.int8, np.uint16, np.int16, np.uint32, np.int32, np.uint64):
            info = np.iinfo(dt)
            v = rng.integers(0, 3, size=(n, 2)).astype(np.float64)
            o.create_dataset(f"ints_{np.dtype(dt).name}", data=np.where(v == 0, info.min, np.where(v == 1, info.max, 7)).astype(dt))
    if variant == "len_mismatch" and num == 10:
        del g["obs/robot0_eef_pos"]
        g["obs"].create_dataset("robot0_eef_pos", data=np.zeros((n - 1, 3), dtype=np.float32))
    if variant == "float_image" and num == 0:
        del g["obs/agentview_image"]
        g["obs"].create_dataset("agentview_image", data=np.zeros((n, 32, 32, 3), dtype=np.float32))
    if variant == "rank3_image" and num == 0:
        del g["obs/agentview_image"]
        g["obs"].create_dataset("agentview_image", data=np.zeros((n, 32, 96), dtype=np.uint8))
    if variant == "chw_image" and num == 0:
        del g["obs/agentview_image"]
        g["obs"].create_dataset("agentview_image", data=np.zeros((n, 3, 32, 32), dtype=np.uint8))


def lowdim_random(f, rng):
    """Low-dim demos of random lengths, some shorter than any window (sampler parity)."""
    data = f.create_group("data")
    lens = [1, 2] + list(rng.integers(3, 40, size=6))
    for i, n in enumerate(lens):
        g = data.create_group(f"demo_{i}")
        g.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 3)))
        g.create_dataset("obs/pos", data=rng.normal(size=(n, 2)).astype(np.float32))
        g.create_dataset("obs/vel", data=rng.normal(size=(n, 4)))


def noise_images(f, rng, demos=12, n=40, side=64):
    """12 demos of 40 frames with a 64x64 camera of uniform noise (~5.9 MB that zstd cannot
    shrink) and low-dim obs: big enough that a small file system fills inside a frame part."""
    data = f.create_group("data")
    for i in range(demos):
        g = data.create_group(f"demo_{i}")
        g.create_dataset("actions", data=rng.uniform(-1, 1, size=(n, 7)))
        g.create_dataset("obs/agentview_image", data=rng.integers(0, 256, size=(n, side, side, 3), dtype=np.uint8))
        g.create_dataset("obs/robot0_eef_pos", data=rng.normal(size=(n, 3)).astype(np.float32))


def main(out, variant):
    rng = np.random.default_rng(1234)
    with h5py.File(out, "w") as f:
        if variant == "noise_images":
            noise_images(f, rng)
            return
        if variant == "noise_images_big":  # ~20 MB: one frame part that is uploaded in pieces
            noise_images(f, rng, demos=40)
            return
        if variant == "noise_images_huge":  # ~94 MB: more than one 64 MiB row group in a part
            noise_images(f, rng, demos=12, n=160, side=128)
            return
        if variant == "lowdim_random":
            lowdim_random(f, rng)
            return
        if variant == "no_data":
            f.create_group("demos")
            return
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "FixtureEnv", "type": 1,
                                             "env_kwargs": {"control_freq": 20}})
        total = 0
        for num in NUMBERS:
            n = 0 if (variant == "empty_demo" and num == 2) else 5 + (num % 7)
            g = data.create_group(f"demo_{num}")
            if n == 0:
                g.create_dataset("actions", data=np.zeros((0, 7)))
                g.create_group("obs")
                continue
            demo(g, rng, n, variant, num)
            total += n
        data.attrs["total"] = total
        if variant == "odd_text":
            # non-UTF-8 bytes in variable-length string attributes (as a C writer can leave them),
            # non-JSON env_args, a wrong num_samples, and a mask naming a missing demo
            data.attrs.create("env_name", b"Lift\xff\xfe-\\v2", dtype=h5py.string_dtype("ascii"))
            data["demo_0"].attrs.create("model_file", b"<xml>\xc3\x28", dtype=h5py.string_dtype("utf-8"))
            data.attrs["env_args"] = "{not json"
            data["demo_2"].attrs["num_samples"] = 999
        if variant == "dup_demo":
            data.copy(data["demo_10"], "demo_010")
        mask = f.create_group("mask")
        mask.create_dataset("train", data=np.array([f"demo_{n}" for n in NUMBERS[:4]], dtype="S"))
        mask.create_dataset("valid", data=np.array([f"demo_{n}" for n in NUMBERS[4:]], dtype="S"))
        mask.create_dataset("odd", data=np.array(["demo_11"], dtype="S"))
        if variant == "odd_text":
            mask.create_dataset("stale", data=np.array(["demo_0", "demo_404"], dtype="S"))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
