"""Diffusion Policy replay buffers written with zarr-python 2 (what DP itself uses), and an oracle.

  zarr_buffer.py make OUT.zarr VARIANT   VARIANT: good | bad_ends | short_array | filters
  zarr_buffer.py check OUT.zarr STORE

`good`: data/img uint8 (N, 32, 40, 3) with DP's image compressor (Blosc zstd, no shuffle) in
chunks of 7 frames, data/state float32 (N, 5) with zarr's default Blosc (lz4, byte shuffle),
data/action float32 (N, 2) zstd, data/keypoint float64 (N, 9, 2) zlib chunked on two axes,
data/stamp int64 (N,) bit-shuffled Blosc, big-endian data/force >f4 (N, 3) uncompressed, with one
chunk file deleted (read as the fill value), and meta/episode_ends for 4 episodes.
`check` compares every value of the store with zarr-python's reading of the same arrays.
"""
import glob
import json
import os
import shutil
import sys

import numpy as np
import zarr
from numcodecs import Blosc, Zlib, Zstd


def make_wide(out):
    """12 episodes, 2000 frames of a 100,000-wide float32 feature (800 MB raw) plus actions."""
    shutil.rmtree(out, ignore_errors=True)
    root = zarr.group(zarr.DirectoryStore(out))
    data, meta = root.create_group("data"), root.create_group("meta")
    n, w = 2000, 100_000
    wide = data.zeros("wide", shape=(n, w), chunks=(50, w), dtype=np.float32,
                      compressor=Blosc(cname="lz4", clevel=1, shuffle=Blosc.SHUFFLE))
    cols = np.arange(w, dtype=np.float32) * np.float32(0.001)
    for a in range(0, n, 50):
        t = np.arange(a, a + 50)
        wide[a:a + 50] = (t % 97).astype(np.float32)[:, None] + cols[None, :]
    data.array("action", np.stack([np.arange(n), -np.arange(n)], 1).astype(np.float32))
    lens = [167] * 11 + [n - 167 * 11]
    meta.array("episode_ends", np.cumsum(lens).astype(np.int64))


def make(out, variant):
    if variant == "wide":
        return make_wide(out)
    if variant in ("zip", "jpeg2k"):
        # DP's real-robot layout: the replay buffer copied into a zarr ZipStore (entries stored).
        tmp = out + ".dir"
        make(tmp, "good")
        if variant == "jpeg2k":
            # DP's real datasets compress camera images with imagecodecs' JPEG 2000 codec.
            meta = os.path.join(tmp, "data/img/.zarray")
            z = json.load(open(meta))
            z["compressor"] = {"id": "imagecodecs_jpeg2k", "level": 50}
            json.dump(z, open(meta, "w"))
        if os.path.exists(out):
            os.remove(out)
        zs = zarr.ZipStore(out, mode="w")
        zarr.copy_store(zarr.DirectoryStore(tmp), zs)
        zs.close()
        if variant == "zip":
            shutil.rmtree(tmp)
        return
    rng = np.random.default_rng(5)
    lens = [23, 17, 31, 12]
    n = sum(lens)
    shutil.rmtree(out, ignore_errors=True)
    root = zarr.group(zarr.DirectoryStore(out))
    data, meta = root.create_group("data"), root.create_group("meta")
    img = rng.integers(0, 256, size=(n, 32, 40, 3), dtype=np.uint8)
    data.array("img", img, chunks=(7, 32, 40, 3), compressor=Blosc(cname="zstd", clevel=5, shuffle=Blosc.NOSHUFFLE))
    data.array("state", rng.standard_normal((n, 5)).astype(np.float32), chunks=(10, 5))
    data.array("action", rng.standard_normal((n, 2)).astype(np.float32), chunks=(n, 2), compressor=Zstd(level=3))
    data.array("keypoint", rng.standard_normal((n, 9, 2)), chunks=(16, 4, 2), compressor=Zlib(level=1))
    data.array("stamp", np.arange(n, dtype=np.int64) * 100, chunks=(20,),
               compressor=Blosc(cname="lz4", clevel=3, shuffle=Blosc.BITSHUFFLE))
    force = data.array("force", rng.standard_normal((n, 3)).astype(">f4"), chunks=(25, 3), compressor=None, fill_value=0.0)
    os.remove(os.path.join(out, "data/force/1.0"))  # zarr reads a missing chunk as fill_value
    ends = np.cumsum(lens).astype(np.int64)
    if variant == "bad_ends":
        ends[2] = ends[1]
    if variant == "short_array":
        data.array("short", np.zeros((n - 1, 2), np.float32))
    if variant == "float_images_mixed":
        # integral in the first and last chunks, not in a middle one
        f = img.astype(np.float32)
        f[40, 3, 4, 1] = 12.5
        data.array("img_f", f, chunks=(7, 32, 40, 3))
    if variant == "float_images":
        # Diffusion Policy keeps PushT's images as float32 holding 0..255; a depth map in [0, 1)
        data.array("img_f", img.astype(np.float32), chunks=(7, 32, 40, 3),
                   compressor=Blosc(cname="zstd", clevel=5, shuffle=Blosc.NOSHUFFLE))
        data.array("depth", rng.uniform(0, 1, size=(n, 32, 40, 1)).astype(np.float32), chunks=(9, 32, 40, 1))
    if variant == "filters":
        from numcodecs import Delta
        data.array("delta", np.zeros((n, 2), np.float32), filters=[Delta(dtype="f4")])
    meta.array("episode_ends", ends)


def read_store(store):
    import pyarrow as pa
    import pyarrow.parquet as pq
    m = json.load(open(os.path.join(store, "manifest.json")))
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames/part-*.parquet")))])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    return m, frames, eps


def column(frames, name, shape):
    import pyarrow as pa
    col = frames.column(name).combine_chunks()
    n = len(col)
    if pa.types.is_fixed_size_binary(col.type):
        w = col.type.byte_width
        return np.frombuffer(col.buffers()[1], np.uint8)[col.offset * w:(col.offset + n) * w].reshape(shape)
    if pa.types.is_fixed_size_list(col.type):
        return col.flatten().to_numpy(zero_copy_only=False).reshape(shape)
    return col.to_numpy(zero_copy_only=False).reshape(shape)


def check_npy(ref, store):
    """The store against arrays saved as .npy by zarr3_buffer.py (zarr-python 3's reading)."""
    m, frames, eps = read_store(store)
    ends = np.load(os.path.join(ref, "episode_ends.npy"))
    assert [e["length"] for e in eps] == list(np.diff(np.concatenate([[0], ends]))), eps
    names = sorted(f[:-4] for f in os.listdir(ref) if f != "episode_ends.npy")
    assert sorted(f["name"] for f in m["features"]) == names, (m["features"], names)
    for f in m["features"]:
        want = np.load(os.path.join(ref, f["name"] + ".npy"))
        got = column(frames, f["name"], want.shape)
        assert got.dtype == want.dtype and np.array_equal(got, want), f["name"]
    print(f"OK {len(eps)} episodes, {frames.num_rows} frames, {len(m['features'])} arrays")


def open_root(src):
    if src.endswith(".zip"):
        return zarr.open(zarr.ZipStore(src, mode="r"), mode="r")
    return zarr.open(zarr.DirectoryStore(src), mode="r")


def check(src, store):
    import pyarrow as pa
    import pyarrow.parquet as pq
    root = open_root(src)
    m = json.load(open(os.path.join(store, "manifest.json")))
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames/part-*.parquet")))])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    ends = root["meta/episode_ends"][:]
    assert [e["length"] for e in eps] == list(np.diff(np.concatenate([[0], ends]))), eps
    for f in m["features"]:
        ref = root["data"][f["name"]][:]
        col = frames.column(f["name"]).combine_chunks()
        n = len(col)
        if pa.types.is_fixed_size_binary(col.type):
            w = col.type.byte_width
            got = np.frombuffer(col.buffers()[1], np.uint8)[col.offset * w:(col.offset + n) * w].reshape(ref.shape)
        elif pa.types.is_fixed_size_list(col.type):
            got = col.flatten().to_numpy(zero_copy_only=False).reshape(ref.shape)
        else:
            got = col.to_numpy(zero_copy_only=False).reshape(ref.shape)
        assert np.array_equal(got, ref.astype(ref.dtype.newbyteorder("="))), f["name"]
        assert f["shape"] == list(ref.shape[1:]), (f["name"], f["shape"], ref.shape)
        if f["kind"] == "image" and f["dtype"] != "uint8":
            # float images: statistics per channel over every pixel, unscaled
            st = json.load(open(os.path.join(store, "stats.json")))["features"][f["name"]]
            px = ref.reshape(-1, ref.shape[-1]).astype(np.float64)
            assert st["count"] == ref.shape[0], st["count"]
            for k, v in [("mean", px.mean(0)), ("std", px.std(0)), ("min", px.min(0)), ("max", px.max(0))]:
                assert np.allclose(st[k], v, rtol=1e-9, atol=1e-12), (f["name"], k, st[k], v)
    print(f"OK {len(eps)} episodes, {frames.num_rows} frames, {len(m['features'])} arrays")


if __name__ == "__main__":
    {"make": make, "check": check, "check_npy": check_npy}[sys.argv[1]](sys.argv[2], sys.argv[3])
