"""Replay buffers written by zarr-python 3 (its default: zarr v3 format), for the zarr tests.
Runs in .cache/venv-zarr3 (made by scripts/setup.sh --dev; zarr 3 cannot share the main venv's zarr 2).

  zarr3_buffer.py make OUT REF_DIR VARIANT   VARIANT: v3 | v3_zip | v3_sharded | v3_crc

Writes the buffer at OUT (a directory store, or for v3_zip a zip store OUT) and every array's
values as REF_DIR/<name>.npy (meta/episode_ends as REF_DIR/episode_ends.npy), which
`zarr_buffer.py check_npy REF_DIR STORE` compares with the ingested store in the main venv.
`v3`: zarr 3's defaults (bytes + zstd, `c/` chunk keys), chunks split on two axes for one array,
a big-endian array, Blosc and gzip compressors, a uint8 image array; `v3_sharded` adds a sharded
array and `v3_crc` a crc32c codec (both refused).
"""
import os
import shutil
import sys

import numpy as np
import zarr
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, GzipCodec


def make(out, ref, variant):
    shutil.rmtree(out, ignore_errors=True)
    if os.path.exists(out):
        os.remove(out)
    shutil.rmtree(ref, ignore_errors=True)
    os.makedirs(ref)
    rng = np.random.default_rng(11)
    lens = [9, 14, 6]
    n = sum(lens)
    arrays = {
        "img": rng.integers(0, 256, size=(n, 16, 20, 3), dtype=np.uint8),
        "state": rng.standard_normal((n, 5)).astype(np.float32),
        "action": rng.standard_normal((n, 2)).astype(np.float32),
        "keypoint": rng.standard_normal((n, 6, 2)),
        "stamp": np.arange(n, dtype=np.int64) * 10,
        "force": rng.standard_normal((n, 3)).astype(">f4"),
    }
    store = zarr.storage.ZipStore(out, mode="w") if variant == "v3_zip" else zarr.storage.LocalStore(out)
    root = zarr.open_group(store, mode="w", zarr_format=3)
    data, meta = root.create_group("data"), root.create_group("meta")
    for name, v in arrays.items():
        kw = {"chunks": (7,) + v.shape[1:]}
        if name == "keypoint":
            kw = {"chunks": (5, 4, 2)}  # split along axis 1 too
        if name == "state":
            kw["compressors"] = [BloscCodec(cname="lz4", clevel=3, shuffle="shuffle")]
        if name == "stamp":
            kw["compressors"] = [GzipCodec(level=1)]
        if name == "force":
            kw["serializer"] = BytesCodec(endian="big")
            kw["compressors"] = None
        a = data.create_array(name, shape=v.shape, dtype=v.dtype, fill_value=0, **kw)
        a[:] = v
        np.save(os.path.join(ref, f"{name}.npy"), v.astype(v.dtype.newbyteorder("=")))
    if variant == "v3_sharded":
        a = data.create_array("sharded", shape=(n, 4), dtype="float32", chunks=(5, 4), shards=(10, 4))
        a[:] = 1.0
    if variant == "v3_crc":
        a = data.create_array("crc", shape=(n, 4), dtype="float32", chunks=(5, 4),
                              compressors=[Crc32cCodec()])
        a[:] = 1.0
    ends = np.cumsum(lens).astype(np.int64)
    meta.create_array("episode_ends", shape=ends.shape, dtype=ends.dtype)[:] = ends
    np.save(os.path.join(ref, "episode_ends.npy"), ends)
    if variant == "v3_zip":
        store.close()


if __name__ == "__main__":
    make(*sys.argv[2:5])
