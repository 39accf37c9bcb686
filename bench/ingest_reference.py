"""Python reference for `ptpdata bench ingest`.

The conversion a Python user writes today: read a robomimic HDF5 file with h5py demo by demo (in
robomimic's numeric order) and write one Parquet file with pyarrow (zstd, one row group per demo),
with the same columns and types as a ptpdata store (images as fixed-size binary HWC, vectors as
fixed-size lists, dtypes kept). Prints one JSON line: {"frames": N, "seconds": S}.

Usage: python ingest_reference.py SRC.hdf5 DST.parquet
"""
import json
import sys
import time

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def arrow_column(arr):
    n = arr.shape[0]
    if arr.dtype == np.uint8 and arr.ndim == 4:
        per = int(np.prod(arr.shape[1:]))
        buf = pa.py_buffer(np.ascontiguousarray(arr))
        return pa.FixedSizeBinaryArray.from_buffers(pa.binary(per), n, [None, buf])
    if arr.ndim == 1:
        return pa.array(arr)
    per = int(np.prod(arr.shape[1:]))
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(arr).reshape(-1)), per)


def main(src, dst):
    t0 = time.perf_counter()
    f = h5py.File(src, "r")
    data = f["data"]
    demos = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k[5:]))
    writer = None
    frames = 0
    for i, name in enumerate(demos):
        g = data[name]
        n = g["actions"].shape[0]
        cols = {
            "episode_index": pa.array(np.full(n, i, dtype=np.int64)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        }
        for k in ("actions", "rewards", "dones", "states"):
            if k in g:
                cols[k] = arrow_column(g[k][()])
        if "obs" in g:
            for k in sorted(g["obs"].keys()):
                cols["obs." + k] = arrow_column(g["obs"][k][()])
        table = pa.table(cols)
        if writer is None:
            writer = pq.ParquetWriter(dst, table.schema, compression="zstd", use_dictionary=["episode_index"])
        writer.write_table(table)
        frames += n
    if writer is not None:
        writer.close()
    print(json.dumps({"frames": frames, "seconds": time.perf_counter() - t0}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
