"""Writes a small LeRobot dataset (v3.0 or v2.1 layout) with pyarrow and the ffmpeg command line.

Usage: python make_lerobot.py OUT VERSION VARIANT [EPISODES] [HxW] [CAMERAS] [CODEC]
  VERSION  v30 | v21
  VARIANT  good | png (an `image` feature of PNG bytes instead of videos) | short_video (the last
           episode's video lacks 3 frames) | bad_features (info.json says 7 values of
           observation.state, the parquet has 6) | empty_info | empty_episodes
  CODEC    av1 (libsvtav1, LeRobot's default) | h264 (libx264)

The layout follows LeRobot's writers (REFERENCE §5): v3.0 puts episodes 0..n-2 in
data/chunk-000/file-000.parquet and the last in file-001, concatenates each camera's episodes in
videos/<key>/chunk-000/file-000.mp4 with from_timestamp offsets, and writes
meta/episodes/chunk-000/file-000.parquet and meta/tasks.parquet; v2.1 writes one parquet and one
mp4 per episode plus episodes.jsonl / tasks.jsonl. Pixel values are smooth patterns (so that the
codec error stays small) that differ per camera, episode and frame.
"""
import io
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 10


def frames_for(ep, cam, n, h, w):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        for c in range(3):
            v = 128 + 90 * np.sin(x / (6 + c) + t / 4 + cam) * np.cos(y / (8 + cam) - ep - c)
            out[t, :, :, c] = np.clip(v, 0, 255).astype(np.uint8)
    return out


def encode(path, frames, codec):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    n, h, w, _ = frames.shape
    enc = ["-c:v", "libsvtav1", "-crf", "20", "-preset", "10"] if codec == "av1" else \
        ["-c:v", "libx264", "-crf", "10", "-preset", "veryfast", "-bf", "0"]
    subprocess.run(
        ["ffmpeg", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
         "-r", str(FPS), "-i", "-", *enc, "-g", "2", "-pix_fmt", "yuv420p", path],
        input=frames.tobytes(), check=True, env={**os.environ, "SVT_LOG": "1"})


def png_bytes(img):
    # A minimal PNG writer (zlib + crc) so the fixture needs no imaging library.
    import struct
    import zlib
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def main(out, version, variant, n_eps=3, hw="64x64", cams=2, codec="av1"):
    h, w = map(int, hw.split("x"))
    rng = np.random.default_rng(7)
    lengths = [int(x) for x in rng.integers(20, 40, size=n_eps)]
    cam_keys = [f"observation.images.cam{c}" for c in range(cams)]
    tasks = ["pick the cube", "return the cube"]
    feats = {
        "observation.state": {"dtype": "float32", "shape": [6], "names": [["j0", "j1", "j2", "j3", "j4", "j5"]]},
        "action": {"dtype": "float32", "shape": [6], "names": None},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
    }
    for k in cam_keys:
        if variant == "png":
            feats[k] = {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        else:
            feats[k] = {"dtype": "video", "shape": [3, h, w], "names": ["channels", "height", "width"],
                        "info": {"video.fps": FPS, "video.height": h, "video.width": w,
                                 "video.codec": codec, "video.pix_fmt": "yuv420p",
                                 "video.is_depth_map": False, "video.channels": 3, "has_audio": False}}
    for k in ["timestamp", "frame_index", "episode_index", "index", "task_index"]:
        feats[k] = {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
    if variant == "bad_features":
        feats["observation.state"]["shape"] = [7]
    v3 = version == "v30"
    info = {
        "codebase_version": "v3.0" if v3 else "v2.1", "robot_type": "fixture_arm",
        "total_episodes": n_eps, "total_frames": sum(lengths), "total_tasks": len(tasks),
        "chunks_size": 1000, "fps": {"fps_zero": 0, "fps_negative": -30}.get(variant, FPS),
        "splits": {"train": f"0:{n_eps}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet" if v3
        else "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None if variant == "png" else (
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if v3
            else "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"),
        "features": feats,
    }
    os.makedirs(os.path.join(out, "meta"), exist_ok=True)
    with open(os.path.join(out, "meta/info.json"), "w") as f:
        f.write("" if variant == "empty_info" else json.dumps(info, indent=2))

    tables, videos, index = [], {k: [] for k in cam_keys}, 0
    for ep, n in enumerate(lengths):
        state = rng.standard_normal((n, 6)).astype(np.float32)
        action = rng.standard_normal((n, 6)).astype(np.float32)
        cols = {
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel()), 6),
            # LeRobot's writer (HF datasets) writes variable lists for sequences.
            "action": pa.array(list(action), type=pa.list_(pa.float32())),
            "next.reward": pa.array(rng.random(n).astype(np.float32)),
            "next.done": pa.array([t == n - 1 for t in range(n)]),
            "timestamp": pa.array(np.where(np.arange(n) == 5, np.nan, np.arange(n) / FPS).astype(np.float32)
                                  if variant == "nan_timestamp" else (np.arange(n) / FPS).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, ep, dtype=np.int64)),
            "index": pa.array(np.arange(index, index + n, dtype=np.int64)),
            "task_index": pa.array(np.full(n, ep % 2, dtype=np.int64)),
        }
        for c, k in enumerate(cam_keys):
            fr = frames_for(ep, c, n, h, w)
            if variant == "png":
                cols[k] = pa.array([{"bytes": png_bytes(img), "path": None} for img in fr],
                                   type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
            else:
                if variant == "short_video" and ep == n_eps - 1:
                    fr = fr[:-3]
                videos[k].append(fr)
        tables.append(pa.table(cols))
        index += n

    ep_rows = []
    if v3:
        groups = [list(range(n_eps - 1)), [n_eps - 1]] if n_eps > 1 else [[0]]
        os.makedirs(os.path.join(out, "data/chunk-000"), exist_ok=True)
        for fi, g in enumerate(groups):
            # small row groups, so that episodes span several and readers must select them
            pq.write_table(pa.concat_tables([tables[e] for e in g]),
                           os.path.join(out, "data/chunk-000", f"file-{fi:03d}.parquet"), row_group_size=16)
        starts = np.concatenate([[0], np.cumsum(lengths)])
        for k in cam_keys:
            if videos[k]:
                encode(os.path.join(out, f"videos/{k}/chunk-000/file-000.mp4"), np.concatenate(videos[k]), codec)
        for ep, n in enumerate(lengths):
            row = {"episode_index": ep, "tasks": [tasks[ep % 2]], "length": n,
                   "data/chunk_index": 0, "data/file_index": 0 if ep < n_eps - 1 else 1,
                   "dataset_from_index": int(starts[ep]), "dataset_to_index": int(starts[ep + 1])}
            if variant != "png":
                for k in cam_keys:
                    row[f"videos/{k}/chunk_index"] = 0
                    row[f"videos/{k}/file_index"] = 0
                    row[f"videos/{k}/from_timestamp"] = float(starts[ep] / FPS)
                    row[f"videos/{k}/to_timestamp"] = float(starts[ep + 1] / FPS)
            ep_rows.append(row)
        os.makedirs(os.path.join(out, "meta/episodes/chunk-000"), exist_ok=True)
        pq.write_table(pa.Table.from_pylist(ep_rows) if variant != "empty_episodes"
                       else pa.Table.from_pylist(ep_rows).slice(0, 0),
                       os.path.join(out, "meta/episodes/chunk-000/file-000.parquet"))
        pq.write_table(pa.table({"task_index": pa.array([0, 1], pa.int64()), "__index_level_0__": tasks}),
                       os.path.join(out, "meta/tasks.parquet"))
    else:
        os.makedirs(os.path.join(out, "data/chunk-000"), exist_ok=True)
        for ep, t in enumerate(tables):
            pq.write_table(t, os.path.join(out, f"data/chunk-000/episode_{ep:06d}.parquet"))
            for k in cam_keys:
                if videos[k]:
                    encode(os.path.join(out, f"videos/chunk-000/{k}/episode_{ep:06d}.mp4"), videos[k][ep], codec)
        with open(os.path.join(out, "meta/episodes.jsonl"), "w") as f:
            if variant != "empty_episodes":
                for ep, n in enumerate(lengths):
                    f.write(json.dumps({"episode_index": ep, "tasks": [tasks[ep % 2]], "length": n}) + "\n")
        with open(os.path.join(out, "meta/tasks.jsonl"), "w") as f:
            for i, t in enumerate(tasks):
                f.write(json.dumps({"task_index": i, "task": t}) + "\n")
    print(json.dumps({"lengths": lengths}))


if __name__ == "__main__":
    a = sys.argv[1:] + [None] * 7
    main(a[0], a[1], a[2], int(a[3] or 3), a[4] or "64x64", int(a[5] or 2), a[6] or "av1")
