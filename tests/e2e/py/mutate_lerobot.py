"""Makes a LeRobot dataset (written by make_lerobot.py) hostile in one way, as an outside tester
would: the hardening tests (tests/e2e/hardening.rs) check that ptpdata refuses each by name.

Usage: python mutate_lerobot.py DIR WHAT VALUE
  length VALUE          the first episode's length in meta/episodes.jsonl (v2.1) or in
                        meta/episodes/chunk-000/file-000.parquet (v3.0); VALUE an integer
  data_path VALUE       info.json's data_path template
  video_path VALUE      info.json's video_path template
  rename VALUE          feature observation.state renamed VALUE, in info.json and in every data
                        file's column (so that nothing but the name is wrong)
"""
import glob
import json
import os
import sys

import pyarrow as pa
import pyarrow.parquet as pq


def main(root, what, value):
    info_path = os.path.join(root, "meta/info.json")
    info = json.load(open(info_path))
    v3 = info["codebase_version"].startswith("v3")
    if what == "length":
        n = int(value)
        if v3:
            p = os.path.join(root, "meta/episodes/chunk-000/file-000.parquet")
            t = pq.read_table(p)
            lengths = t.column("length").to_pylist()
            lengths[0] = n
            t = t.set_column(t.schema.get_field_index("length"), "length", pa.array(lengths, pa.int64()))
            pq.write_table(t, p)
        else:
            p = os.path.join(root, "meta/episodes.jsonl")
            rows = [json.loads(l) for l in open(p) if l.strip()]
            rows[0]["length"] = n
            with open(p, "w") as f:
                for r in rows:
                    f.write(json.dumps(r) + "\n")
    elif what in ("data_path", "video_path"):
        info[what] = value
        json.dump(info, open(info_path, "w"), indent=2)
    elif what == "rename":
        info["features"][value] = info["features"].pop("observation.state")
        json.dump(info, open(info_path, "w"), indent=2)
        for p in glob.glob(os.path.join(root, "data/**/*.parquet"), recursive=True):
            t = pq.read_table(p)
            t = t.rename_columns([value if c == "observation.state" else c for c in t.column_names])
            pq.write_table(t, p)
    else:
        sys.exit(f"unknown mutation {what}")


if __name__ == "__main__":
    main(*sys.argv[1:4])
