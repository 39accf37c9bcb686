"""Oracle: checks a ptpdata store against the LeRobot dataset it was ingested from, with pyarrow and
the ffmpeg command line only.

Usage: python check_lerobot.py DATASET STORE [OPTIONS_JSON]
OPTIONS_JSON: {"no_video": true}

For every store episode (matched by the episode_index in its metadata): the length, every value of
every low-dim feature against the dataset's parquet, the timestamps, and every camera frame
against the ffmpeg CLI's own decoding of the mp4 (rgb24, `-sws_flags bilinear+accurate_rnd`, the
frame at round((from_timestamp + timestamp) * fps)) — exactly. Prints OK or raises.
"""
import glob
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

BOOK = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
_cache = {}


def decode(path, h, w):
    if path not in _cache:
        raw = subprocess.run(["ffmpeg", "-v", "error", "-i", path, "-sws_flags", "bilinear+accurate_rnd",
                              "-f", "rawvideo", "-pix_fmt", "rgb24", "-"], capture_output=True, check=True).stdout
        _cache[path] = np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)
    return _cache[path]


def store_column(frames, feat):
    arr = frames.column(feat["name"]).combine_chunks()
    n, shape = len(arr), feat["shape"]
    if pa.types.is_fixed_size_binary(arr.type):
        wd = arr.type.byte_width
        return np.frombuffer(arr.buffers()[1], np.uint8)[arr.offset * wd:(arr.offset + n) * wd].reshape([n] + shape)
    if pa.types.is_fixed_size_list(arr.type):
        return arr.flatten().to_numpy(zero_copy_only=False).reshape([n] + shape)
    return arr.to_numpy(zero_copy_only=False).reshape([n] + shape)


def main(src, store, opts):
    info = json.load(open(os.path.join(src, "meta/info.json")))
    v3 = info["codebase_version"].startswith("v3")
    fps = info["fps"]
    m = json.load(open(os.path.join(store, "manifest.json")))
    frames = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(store, "frames/part-*.parquet")))])
    eps = pq.read_table(os.path.join(store, "episodes.parquet")).to_pylist()
    feats = {f["name"]: f for f in m["features"]}
    want = {k for k, f in info["features"].items() if k not in BOOK and not (opts.get("no_video") and f["dtype"] == "video")}
    assert set(feats) == want, (set(feats), want)
    cols = {k: store_column(frames, f) for k, f in feats.items()}
    epi = frames.column("episode_index").to_numpy()
    ts_store = frames.column("timestamp").to_numpy() if "timestamp" in frames.column_names else None
    if v3:
        ep_meta = pa.concat_tables([pq.read_table(p) for p in sorted(glob.glob(os.path.join(src, "meta/episodes/*/*.parquet")))]).to_pylist()
        ep_meta = {e["episode_index"]: e for e in ep_meta}
    checked_frames = 0
    for e in eps:
        md = json.loads(e["metadata"])
        src_ep = md["episode_index"]
        if v3:
            em = ep_meta[src_ep]
            data = pq.read_table(os.path.join(src, info["data_path"].format(chunk_index=em["data/chunk_index"], file_index=em["data/file_index"])))
            data = data.filter(pa.compute.equal(data.column("episode_index"), src_ep))
        else:
            chunk = src_ep // info.get("chunks_size", 1000)
            data = pq.read_table(os.path.join(src, info["data_path"].format(episode_chunk=chunk, episode_index=src_ep)))
        rows = np.where(epi == e["episode_index"])[0]
        assert len(rows) == data.num_rows == e["length"], (src_ep, len(rows), data.num_rows)
        ts = data.column("timestamp").to_numpy().astype(np.float64)
        if ts_store is not None:
            assert np.allclose(ts_store[rows], ts, atol=1e-9), src_ep
        for k, f in feats.items():
            got = cols[k][rows]
            spec = info["features"][k]
            if spec["dtype"] == "video":
                h, w = f["shape"][0], f["shape"][1]
                if v3:
                    path = os.path.join(src, info["video_path"].format(video_key=k, chunk_index=em[f"videos/{k}/chunk_index"], file_index=em[f"videos/{k}/file_index"]))
                    start = em[f"videos/{k}/from_timestamp"]
                else:
                    path = os.path.join(src, info["video_path"].format(video_key=k, episode_chunk=chunk, episode_index=src_ep))
                    start = 0.0
                ref = decode(path, h, w)[np.rint((start + ts) * fps).astype(int)]
                assert np.array_equal(got, ref), (k, src_ep, np.abs(got.astype(int) - ref).max())
                checked_frames += len(rows)
            elif spec["dtype"] == "image":
                # PNG bytes are lossless: the generator's own pixels come back exactly.
                sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
                from make_lerobot import frames_for
                cam = int(k.rsplit("cam", 1)[1])
                ref = frames_for(src_ep, cam, len(rows), f["shape"][0], f["shape"][1])
                assert np.array_equal(got, ref), (k, src_ep)
                checked_frames += len(rows)
            else:
                col = data.column(k).combine_chunks()
                if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
                    ref = col.flatten().to_numpy(zero_copy_only=False).reshape(got.shape)
                else:
                    ref = col.to_numpy(zero_copy_only=False).reshape(got.shape)
                assert np.array_equal(got, ref), (k, src_ep)
    print(f"OK {len(eps)} episodes, {frames.num_rows} frames, {checked_frames} camera frames compared")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]) if len(sys.argv) > 3 else {})
