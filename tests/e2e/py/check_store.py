"""Oracle: checks a ptpdata store against its robomimic source with h5py + pyarrow only.

Usage: python check_store.py SRC.hdf5 STORE [OPTIONS_JSON]
OPTIONS_JSON: {"filter_key": "train", "next_obs": true, "obs_keys": [...]}

Checks episode order (robomimic's numeric demo order), every value of every feature against
h5py, frame indices, split membership, counts in the manifest, and the global statistics in
stats.json against numpy. Prints OK or raises.
"""
import glob
import json
import os
import sys

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def column_to_numpy(col, feat):
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    shape = feat["shape"]
    n = len(arr)
    if pa.types.is_fixed_size_binary(arr.type):
        width = arr.type.byte_width
        buf = np.frombuffer(arr.buffers()[1], dtype=np.uint8)[arr.offset * width:(arr.offset + n) * width]
        return buf.reshape([n] + shape)
    if pa.types.is_fixed_size_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape([n] + shape)
    return arr.to_numpy(zero_copy_only=False)


def main(src, store, opts):
    m = json.load(open(os.path.join(store, "manifest.json")))
    parts = sorted(glob.glob(os.path.join(store, "frames", "part-*.parquet")))
    frames = pa.concat_tables([pq.read_table(p) for p in parts])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    f = h5py.File(src, "r")
    data = f["data"]
    demos = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k[5:]))
    masks = {k: [x.decode() for x in f["mask"][k][()]] for k in f["mask"]} if "mask" in f else {}
    if opts.get("filter_key"):
        demos = [d for d in demos if d in masks[opts["filter_key"]]]
    assert [e["source_name"] for e in eps] == demos, ([e["source_name"] for e in eps], demos)
    assert m["num_episodes"] == len(demos) and m["num_frames"] == frames.num_rows, (m["num_episodes"], m["num_frames"])
    feats = m["features"]
    expected_cols = {"actions", "rewards", "dones", "states"} & set(data[demos[0]].keys())
    for grp in ["obs"] + (["next_obs"] if opts.get("next_obs") else []):
        if grp in data[demos[0]]:
            keys = opts.get("obs_keys") or list(data[demos[0]][grp].keys())
            expected_cols |= {f"{grp}.{k}" for k in keys}
    for k in data[demos[0]].keys():
        if isinstance(data[demos[0]][k], h5py.Dataset):
            expected_cols.add(k)
    assert {x["name"] for x in feats} == expected_cols, ({x["name"] for x in feats}, expected_cols)
    cols = {x["name"]: column_to_numpy(frames.column(x["name"]), x) for x in feats}
    epi = frames.column("episode_index").to_numpy()
    fri = frames.column("frame_index").to_numpy()
    row = 0
    concat = {x["name"]: [] for x in feats}
    for i, (e, d) in enumerate(zip(eps, demos)):
        g = data[d]
        n = g["actions"].shape[0]
        assert e["episode_index"] == i and e["length"] == n and e["from_row"] == row and e["to_row"] == row + n, e
        assert (epi[row:row + n] == i).all() and (fri[row:row + n] == np.arange(n)).all(), d
        assert sorted(e["splits"]) == sorted(k for k, v in masks.items() if d in v), (d, e["splits"])
        meta = json.loads(e["metadata"])
        if "model_file" in g.attrs:
            mf = g.attrs["model_file"]
            assert meta["model_file"] == (mf.decode() if isinstance(mf, bytes) else mf)
        for x in feats:
            path = x["name"].replace(".", "/", 1)
            want = g[path][()]
            got = cols[x["name"]][row:row + n]
            assert got.dtype == want.dtype, (d, x["name"], got.dtype, want.dtype)
            assert got.shape == want.shape and np.array_equal(got, want), (d, x["name"])
            concat[x["name"]].append(want)
        row += n
    stats = json.load(open(os.path.join(store, "stats.json")))
    for x in feats:
        v = np.concatenate(concat[x["name"]]).astype(np.float64)
        s = stats["features"][x["name"]]
        if x["kind"] == "image":
            v = v.reshape(-1, x["shape"][-1]) / 255.0
        else:
            v = v.reshape(v.shape[0], -1)
        assert s["count"] == frames.num_rows
        for key, ref in [("mean", v.mean(0)), ("std", v.std(0)), ("min", v.min(0)), ("max", v.max(0)),
                         ("q01", np.quantile(v, 0.01, axis=0)), ("q50", np.quantile(v, 0.5, axis=0)),
                         ("q99", np.quantile(v, 0.99, axis=0))]:
            # float64 accumulation error scales with the magnitude of the data (int32 extremes)
            atol = 1e-9 * max(1.0, float(np.abs(v).max()))
            assert np.allclose(s[key], ref, rtol=1e-9, atol=atol), (x["name"], key, s[key], ref)
    print("OK", len(eps), "episodes", frames.num_rows, "frames")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]) if len(sys.argv) > 3 else {})
