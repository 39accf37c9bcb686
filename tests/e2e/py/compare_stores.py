"""Oracle: two ptpdata stores hold the same episodes, with pyarrow only.

Usage: python compare_stores.py A B [OPTIONS_JSON]
OPTIONS_JSON: {"rename": {"name in A": "name in B"}, "image_tol": mean-abs tolerance (0 = exact),
               "image_max": max-abs tolerance, "splits": true}

Checks the episode count and lengths, every low-dim value exactly, images exactly or within the
given codec tolerance (mean and max absolute difference per feature), and optionally the splits.
Prints OK with the image errors it saw, or raises.
"""
import glob
import json
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def load(store):
    m = json.load(open(os.path.join(store, "manifest.json")))
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames/part-*.parquet")))])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    return m, frames, eps


def col(frames, feat):
    arr = frames.column(feat["name"]).combine_chunks()
    n = len(arr)
    if pa.types.is_fixed_size_binary(arr.type):
        w = arr.type.byte_width
        return np.frombuffer(arr.buffers()[1], np.uint8)[arr.offset * w:(arr.offset + n) * w].reshape(n, -1)
    if pa.types.is_fixed_size_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape(n, -1)
    return arr.to_numpy(zero_copy_only=False).reshape(n, -1)


def main(a, b, opts):
    ma, fa, ea = load(a)
    mb, fb, eb = load(b)
    rename = opts.get("rename", {})
    assert [e["length"] for e in ea] == [e["length"] for e in eb], "episode lengths differ"
    fb_feats = {f["name"]: f for f in mb["features"]}
    assert len(ma["features"]) == len(mb["features"]), ([f["name"] for f in ma["features"]], list(fb_feats))
    report = {}
    for f in ma["features"]:
        g = fb_feats[rename.get(f["name"], f["name"])]
        assert f["dtype"] == g["dtype"], (f, g)
        x, y = col(fa, f), col(fb, g)
        assert x.shape == y.shape, (f["name"], x.shape, y.shape)
        if f["kind"] == "image" and opts.get("image_tol", 0) > 0:
            d = np.abs(x.astype(np.int16) - y.astype(np.int16))
            report[f["name"]] = (float(d.mean()), int(d.max()))
            assert d.mean() <= opts["image_tol"] and d.max() <= opts.get("image_max", 255), (f["name"], d.mean(), d.max())
        else:
            assert np.array_equal(x, y), f["name"]
    if opts.get("splits"):
        assert ma["splits"] == mb["splits"], (ma["splits"], mb["splits"])
        assert [e["splits"] for e in ea] == [e["splits"] for e in eb]
    print("OK", json.dumps(report))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]) if len(sys.argv) > 3 else {})
