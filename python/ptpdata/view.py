"""Episodes, embedding caches and eval runs as rerun recordings (``.rrd``), for the rerun viewer.

LeRobot users look at their data with ``lerobot-dataset-viz`` in rerun; this is the same for a
ptpdata store. ``ptpdata view`` (the CLI) runs it; from Python::

    from ptpdata import view
    view.episode("stores/square", 3, "square-3.rrd")          # cameras, state, actions
    view.cache("stores/square", "3fa4", 3, "emb-3.rrd")        # embedding norm + 2-D projection
    view.eval_run("runs/eval", "eval.rrd")                     # per-episode outcomes, the strip

Needs the ``rerun-sdk`` package (``pip install rerun-sdk``; the project venv has it). The
recording's timelines are ``frame`` (the frame index) and ``time`` (seconds, from the store's
fps) for episodes and caches, ``episode`` for eval runs. Entities: ``cameras/<feature>`` (images),
``state/<feature>/<i>``, ``action/<feature>/<i>``, ``reward/…``, ``other/…`` (one scalar series
per element), and for a
cache ``embedding/norm`` and ``embedding/pca/{0,1}`` and ``embedding/pca_path`` (2-D points).

Run as a module: ``python -m ptpdata.view episode STORE N OUT [--spawn]`` (also ``cache STORE
KEY N OUT`` and ``eval RUN OUT``); prints one JSON line describing what it wrote.
"""
from __future__ import annotations

import json
import os
import sys
from typing import Optional


def _rerun():
    try:
        import rerun as rr
    except ImportError as e:  # pragma: no cover - the message is the point
        raise ImportError(
            "ptpdata.view needs the rerun-sdk package: pip install rerun-sdk "
            "(the project's .venv has it; scripts/setup.sh installs it)"
        ) from e
    return rr


def _recording(name: str, out: str, spawn: bool):
    rr = _rerun()
    rec = rr.RecordingStream(f"ptpdata-{name}", recording_id=f"ptpdata-{name}")
    if spawn:
        rec.spawn()
    rec.save(out)
    return rr, rec


def _columns(rr, rec, entity_root: str, name: str, values, frame_idx, times):
    """One scalar series per element of a (frames, d) array, sent as columns."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64).reshape(len(frame_idx), -1)
    for j in range(v.shape[1]):
        rec.send_columns(
            f"{entity_root}/{name}/{j}",
            indexes=[rr.TimeColumn("frame", sequence=frame_idx),
                     rr.TimeColumn("time", duration=times)],
            columns=rr.Scalars.columns(scalars=v[:, j]),
        )
    return v.shape[1]


def _episode_rows(store, episode: int):
    eps = store.episodes().to_pylist()
    if not 0 <= episode < len(eps):
        raise ValueError(f"{store}: episode {episode} does not exist (the store has {len(eps)})")
    return eps[episode]


def episode(store_path, episode: int, out: str, spawn: bool = False, image_every: int = 1) -> dict:
    """Writes episode ``episode`` of the store at ``store_path`` to ``out`` (.rrd)."""
    import numpy as np
    import pyarrow as pa

    import ptpdata

    store = ptpdata.Store(store_path)
    info = store.info()
    fps = info.get("fps") or 10.0
    feats = info["features"]
    _episode_rows(store, episode)
    table = pa.table(store.frames(episodes=[episode]))
    n = table.num_rows
    rr, rec = _recording(f"episode-{episode}", out, spawn)
    frame_idx = np.arange(n, dtype=np.int64)
    times = frame_idx / float(fps)
    written = {"cameras": [], "state": [], "action": [], "reward": [], "other": []}
    for f in feats:
        col = table.column(f["name"]).combine_chunks()
        shape = f["shape"]
        if f["kind"] == "image" and f["dtype"] == "uint8" and len(shape) == 3:
            w = col.type.byte_width
            px = np.frombuffer(col.buffers()[1], np.uint8)[col.offset * w:(col.offset + n) * w]
            px = px.reshape((n, *shape))
            for t in range(0, n, max(1, image_every)):
                rec.set_time("frame", sequence=t)
                rec.set_time("time", duration=float(times[t]))
                rec.log(f"cameras/{f['name']}", rr.Image(px[t]))
            written["cameras"].append(f["name"])
            continue
        if f["dtype"] == "bool" or f["kind"] == "image":
            continue
        vals = col.flatten() if pa.types.is_fixed_size_list(col.type) else col
        v = np.asarray(vals.to_numpy(zero_copy_only=False), dtype=np.float64).reshape(n, -1)
        root = f["kind"] if f["kind"] in ("action", "state", "reward") else "other"
        _columns(rr, rec, root, f["name"], v, frame_idx, times)
        written[root].append(f["name"])
    rec.flush()
    return {"recording": out, "episode": episode, "frames": n, **written}


def cache(store_path, key: str, episode: int, out: str, spawn: bool = False) -> dict:
    """Writes the embeddings of cache entry ``key`` (or a prefix) for one episode: the norm of each
    frame's embedding and its projection on the episode's first two principal components."""
    import numpy as np

    import ptpdata

    store = ptpdata.Store(store_path)
    entries = [c for c in store.caches() if c["key"].startswith(key)]
    if len(entries) != 1:
        raise ValueError(f"{os.fspath(store_path)}: cache key {key!r} matches {len(entries)} entries "
                         f"({[c['key'] for c in store.caches()]})")
    # The entry's layout (docs/cache-format.md): cache/<key>/manifest.json and a raw file of
    # frames x embedding_dim values in store row order.
    entry_dir = os.path.join(os.fspath(store_path), "cache", entries[0]["key"])
    m = json.load(open(os.path.join(entry_dir, "manifest.json")))
    dtype = {"f32": np.float32, "f16": np.float16, "float32": np.float32,
             "float16": np.float16}[m["dtype"]]
    raw = np.memmap(os.path.join(entry_dir, m["raw"]["path"]), dtype=dtype, mode="r",
                    shape=(m["frames"], m["embedding_dim"]))
    e = _episode_rows(store, episode)
    emb = np.asarray(raw[e["from_row"]:e["to_row"]], dtype=np.float64)
    n = emb.shape[0]
    fps = store.info().get("fps") or 10.0
    frame_idx = np.arange(n, dtype=np.int64)
    times = frame_idx / float(fps)
    rr, rec = _recording(f"cache-{m['key'][:8]}-{episode}", out, spawn)
    _columns(rr, rec, "embedding", "norm", np.linalg.norm(emb, axis=1), frame_idx, times)
    centred = emb - emb.mean(0)
    if n >= 2:
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt[:2].T
    else:
        proj = np.zeros((n, 2))
    if proj.shape[1] < 2:
        proj = np.pad(proj, ((0, 0), (0, 2 - proj.shape[1])))
    _columns(rr, rec, "embedding", "pca", proj, frame_idx, times)
    rec.log("embedding/pca_path", rr.LineStrips2D([proj[:, :2]]), static=True)
    rec.flush()
    return {"recording": out, "key": m["key"], "episode": episode, "frames": n,
            "embedding_dim": m["embedding_dim"]}


def eval_run(run_dir: str, out: str, spawn: bool = False) -> dict:
    """Writes an ``ptpdata eval`` output directory: success, steps and outcome per episode on
    the ``episode`` timeline, where the object started and ended (3-D points), and the strip."""
    rr = _rerun()
    path = os.path.join(run_dir, "episodes.jsonl")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no episodes.jsonl (not a `ptpdata eval --out` directory)")
    rows = [json.loads(line) for line in open(path) if line.strip()]
    rr, rec = _recording("eval", out, spawn)
    for r in rows:
        rec.set_time("episode", sequence=int(r["episode"]))
        rec.log("eval/success", rr.Scalars(float(bool(r["success"]))))
        rec.log("eval/steps", rr.Scalars(float(r.get("steps", 0))))
        outcome = r.get("outcome") or ("success" if r["success"] else "failure")
        rec.log("eval/outcome", rr.TextLog(f"episode {r['episode']} (seed {r.get('seed')}): {outcome}"))
        colour = [40, 200, 60] if r["success"] else [220, 50, 40]
        for k in ("nut_start", "nut_end", "object_start", "object_end", "cube_start", "cube_end"):
            if isinstance(r.get(k), list) and len(r[k]) == 3:
                rec.log(f"eval/{k}", rr.Points3D([r[k]], colors=[colour], radii=0.01))
    strip = os.path.join(run_dir, "rollout.png")
    if os.path.isfile(strip):
        rec.log("eval/rollout", rr.EncodedImage(path=strip), static=True)
    rec.flush()
    return {"recording": out, "episodes": len(rows),
            "successes": sum(1 for r in rows if r["success"])}


def main(argv: Optional[list] = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m ptpdata.view", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("episode")
    a.add_argument("store")
    a.add_argument("episode", type=int)
    a.add_argument("out")
    a.add_argument("--image-every", type=int, default=1)
    c = sub.add_parser("cache")
    c.add_argument("store")
    c.add_argument("key")
    c.add_argument("episode", type=int)
    c.add_argument("out")
    e = sub.add_parser("eval")
    e.add_argument("run")
    e.add_argument("out")
    for p in (a, c, e):
        p.add_argument("--spawn", action="store_true", help="also open the rerun viewer")
    args = ap.parse_args(argv)
    try:
        if args.what == "episode":
            r = episode(args.store, args.episode, args.out, args.spawn, args.image_every)
        elif args.what == "cache":
            r = cache(args.store, args.key, args.episode, args.out, args.spawn)
        else:
            r = eval_run(args.run, args.out, args.spawn)
    except (ValueError, FileNotFoundError, ImportError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
