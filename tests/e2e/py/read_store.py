"""Opens a store with pyarrow and json only and prints its episodes' metadata, one per line:
`read_store.py STORE`. Fails (non-zero) if any file is unreadable."""
import glob
import json
import os
import sys

import pyarrow.parquet as pq

store = sys.argv[1]
json.load(open(os.path.join(store, "manifest.json"), encoding="utf-8"))
json.load(open(os.path.join(store, "stats.json"), encoding="utf-8"))
for p in sorted(glob.glob(os.path.join(store, "frames", "part-*.parquet"))):
    pq.read_table(p)
for row in pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist():
    print(row["source_name"], row["metadata"])
