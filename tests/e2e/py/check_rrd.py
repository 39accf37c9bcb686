"""Reads a rerun recording back with rerun-sdk (rerun.chunk.RrdReader) and prints, as JSON, the
rows per entity path; with STORE and EPISODE also checks that every `action/<feature>/<i>` series
equals the store's values for that episode (read with pyarrow).

Usage: python check_rrd.py RECORDING [STORE EPISODE]
"""
import glob
import json
import os
import sys
from collections import defaultdict


def main(path, store=None, episode=None):
    import numpy as np
    import rerun.chunk as ch

    lazy = ch.RrdReader(path).store()
    rows = defaultdict(int)
    values = defaultdict(list)
    for c in lazy.stream():
        if c.is_static:
            rows[c.entity_path + " (static)"] += c.num_rows
            continue
        rows[c.entity_path] += c.num_rows
        if c.entity_path.startswith("/action/"):
            b = c.to_record_batch()
            frame = b.column(b.schema.names.index("frame")).to_pylist()
            col = [n for n in b.schema.names if n.endswith("Scalars:scalars")][0]
            vals = b.column(b.schema.names.index(col)).to_pylist()
            values[c.entity_path] += [(f, v[0]) for f, v in zip(frame, vals)]
    checked = 0
    if store:
        import pyarrow.parquet as pq
        episode = int(episode)
        m = json.load(open(os.path.join(store, "manifest.json")))
        t = pq.read_table(sorted(glob.glob(os.path.join(store, "frames", "*.parquet"))))
        ep = t.filter(np.asarray(t.column("episode_index").to_numpy()) == episode)
        for f in m["features"]:
            if f["kind"] != "action":
                continue
            col = ep.column(f["name"]).combine_chunks()
            d = int(np.prod(f["shape"])) if f["shape"] else 1
            v = np.asarray((col.flatten() if d > 1 else col).to_numpy(zero_copy_only=False),
                           dtype=np.float64).reshape(len(ep), d)
            for j in range(d):
                got = sorted(values[f"/action/{f['name']}/{j}"])
                assert [g[0] for g in got] == list(range(len(ep))), got
                assert np.array_equal([g[1] for g in got], v[:, j]), (f["name"], j)
                checked += 1
    print(json.dumps({"rows": rows, "checked_series": checked}))


if __name__ == "__main__":
    main(*sys.argv[1:])
