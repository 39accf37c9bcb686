"""ptpdata from Python: stores, training windows and embedding caches.

The Rust core does the work — reading the columnar store, assembling windows of past and future
actions exactly as ``ptpdata sample`` and ``ptpdata train`` do, building caches — and hands the
results over without copies: tables as Arrow streams (``pyarrow``, ``polars`` and ``duckdb`` take
them as they are), windows as numpy arrays whose buffers Rust filled.

    import ptpdata
    store = ptpdata.Store("demo-store")
    store.info()["num_episodes"]
    store.frames(columns=["episode_index", "action"], episodes=[0, 1])   # a pyarrow.Table
    w = store.windows(n_obs=16, horizon=32)        # the CLI's defaults
    len(w), w.get([0, 1])["action"].shape          # (windows, (2, 32, action_dim))

PyTorch (``ptpdata.torch``) adds ``WindowDataset`` (map-style), ``WindowBatches`` (an
``IterableDataset`` of whole batches, sharded by DataLoader worker and by ``torch.distributed``
rank, resumable mid-epoch), ``build_cache`` (any ``torch.nn.Module`` as the frame encoder) and
``load_policy`` (a trained run's decoder as a ``torch.nn.Module``). This package links no
libtorch: it uses the PyTorch you have.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Iterable, Mapping, Optional, Sequence

from . import _native
from ._native import PtpdataError

__version__ = _native.__version__

__all__ = ["Store", "Windows", "PtpdataError", "window_args_from_delta_timestamps", "image_array",
           "lerobot_meta", "LeRobotMeta", "preprocess", "__version__"]


def _pyarrow():
    import pyarrow

    return pyarrow


def _torch(module: str):
    """PyTorch for ``module``, or an ImportError that says how to get it (README command 1's
    set-up leaves it out: ``scripts/setup.sh --with-torch`` adds it to the project's .venv)."""
    try:
        import torch
    except ImportError as e:
        raise ImportError(
            f"{module} needs PyTorch: pip install torch (in this project: scripts/setup.sh --with-torch)"
        ) from e
    return torch


def image_array(column, shape: Sequence[int]):
    """A ``fixed_size_binary`` image column (``Store.frames``' layout: one ``H*W*C`` value per
    frame) as ``uint8 [N, H, W, C]``; a view of its buffer when it is one chunk."""
    import numpy as np

    pa = _pyarrow()
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    width = int(np.prod(shape))
    parts = []
    for c in chunks:
        if c.null_count:
            raise ValueError("an image column with missing frames")
        buf = c.buffers()[1]
        parts.append(np.frombuffer(buf, dtype=np.uint8, count=len(c) * width, offset=c.offset * width))
    flat = parts[0] if len(parts) == 1 else np.concatenate(parts) if parts else np.zeros(0, np.uint8)
    return flat.reshape(-1, *shape)


class Store:
    """A committed ptpdata store (a directory written by ``ptpdata ingest`` or ``collect``).

    Opening checks the manifest and the episode index; frame parts are checked against their
    blake3 the first time they are read, as in the CLI.
    """

    def __init__(self, path: "str | os.PathLike[str]"):
        self.path = os.fspath(path)
        self._native = _native.Store(self.path)

    def __repr__(self) -> str:
        return repr(self._native)

    def __reduce__(self):
        return (Store, (self.path,))

    def info(self) -> dict:
        """The manifest: features, episodes, frames, splits, provenance, content hash."""
        return json.loads(self._native.manifest_json())

    def stats(self) -> dict:
        """Per-feature statistics (``stats.json``: min, max, mean, std, quantiles)."""
        return json.loads(self._native.stats_json())

    def caches(self) -> list:
        """The embedding-cache entries beside the store, as ``ptpdata cache list --json``."""
        return json.loads(self._native.caches_json())

    def episodes(self):
        """The episode table (index, source name, length, row range, part, splits) as a
        ``pyarrow.Table``."""
        return _pyarrow().table(self._native.episodes())

    def frame_stream(
        self,
        columns: Optional[Sequence[str]] = None,
        episodes: Optional[Iterable[int]] = None,
    ):
        """Frames as a ``pyarrow.RecordBatchReader``, one batch per episode, read lazily."""
        stream = self._native.frames(
            list(columns) if columns is not None else None,
            [int(e) for e in episodes] if episodes is not None else None,
        )
        return _pyarrow().RecordBatchReader.from_stream(stream)

    def frames(
        self,
        columns: Optional[Sequence[str]] = None,
        episodes: Optional[Iterable[int]] = None,
    ):
        """Frames of ``episodes`` (default: all, in the order given) with ``columns`` (default:
        ``episode_index``, ``frame_index``, ``timestamp`` and every feature) as a
        ``pyarrow.Table``, columns in the order asked for."""
        table = self.frame_stream(columns, episodes).read_all()
        if columns is not None:
            table = table.select(list(columns))
        return table

    def images(self, feature: str, episodes: Optional[Iterable[int]] = None):
        """An image feature's frames (of ``episodes``, default all) as one ``uint8`` numpy array
        ``[N, H, W, C]``: a view of the Arrow buffer the store's column was read into (no copy
        when it comes in one chunk)."""
        feats = {f["name"]: f for f in self.info()["features"]}
        f = feats.get(feature)
        if f is None or f["kind"] != "image":
            images = [n for n, g in feats.items() if g["kind"] == "image"]
            raise ValueError(f"{feature!r} is not an image feature of {self.path} (images: {images})")
        col = self.frames(columns=[feature], episodes=episodes).column(0)
        return image_array(col, f["shape"])

    def windows(self, **window_args) -> "Windows":
        """The training windows of this store: ``Windows(self, **window_args)``, see
        :class:`Windows` for the arguments."""
        return Windows(self, **window_args)


def window_args_from_delta_timestamps(delta_timestamps: Mapping[str, Sequence[float]], fps: float) -> dict:
    """LeRobot's ``delta_timestamps`` (seconds relative to the current frame, per key) as the
    window arguments that give the same frames: ``n_obs``, ``subsample``, ``horizon`` and the
    per-key ``history``.

    A ptpdata window holds each observation key's last ``k`` observations at a common stride
    ``s`` (offsets ``-(k-1)s, …, -s, 0`` frames) and the actions at the history's steps followed by
    the dense future (``-(n_obs-1)s, …, -s, 0, 1, …, horizon-n_obs``) — LeRobot's Diffusion
    Policy and ACT configs are of that form. Other offsets are a ``ValueError`` naming the key and
    the offsets that would fit. Timestamps must fall on frames within 1e-4 s, as LeRobot checks."""
    if not fps or fps <= 0:
        raise ValueError(f"the store's fps is {fps!r}: delta_timestamps need a frame rate")
    idx = {}
    for k, ts in delta_timestamps.items():
        ts = [float(t) for t in ts]
        if not ts:
            raise ValueError(f"delta_timestamps[{k!r}] is empty")
        frames = [round(t * fps) for t in ts]
        off = [t for t, f in zip(ts, frames) if abs(t - f / fps) > 1e-4]
        if off:
            raise ValueError(f"delta_timestamps[{k!r}] has {off}, which fall between frames at {fps} fps")
        idx[k] = frames
    act_key = "action" if "action" in idx else ("actions" if "actions" in idx else None)
    obs = {k: v for k, v in idx.items() if k != act_key}
    strides = set()
    history = {}
    for k, f in obs.items():
        if f[-1] != 0 or sorted(f) != f:
            raise ValueError(f"delta_timestamps[{k!r}] as frames is {f}: an observation key's offsets "
                             "must rise to 0 (the current frame)")
        steps = {b - a for a, b in zip(f, f[1:])}
        if len(steps) > 1 or 0 in steps:
            raise ValueError(f"delta_timestamps[{k!r}] as frames is {f}: not evenly spaced")
        strides |= steps
        history[k] = len(f)
    if len(strides) > 1:
        raise ValueError(f"observation keys with different strides {sorted(strides)} (frames): a window "
                         "has one history stride")
    s = strides.pop() if strides else 1
    n_obs = max(history.values()) if history else 1
    past = [-(n_obs - 1 - j) * s for j in range(n_obs)]
    if act_key is None:
        horizon = n_obs
    else:
        a = idx[act_key]
        future = a[n_obs:]
        if a[:n_obs] != past or future != list(range(1, len(future) + 1)):
            raise ValueError(f"delta_timestamps[{act_key!r}] as frames is {a}; a window with this history "
                             f"holds the actions at {past} and then 1, 2, … (the dense future): "
                             f"e.g. {past + [1, 2, 3]}")
        horizon = len(a)
    return {"n_obs": n_obs, "subsample": s, "horizon": horizon,
            "history": {k: v for k, v in history.items() if v < n_obs} or None}


def _taps(src: int, resized: int, crop: int):
    # cache-store/src/prep.rs `taps`, operation for operation in float32
    import numpy as np

    off = (resized - crop) // 2
    r = np.arange(crop, dtype=np.int64) + off
    if src == resized:
        return r, r, np.zeros(crop, np.float32)
    ratio = np.float32(src) / np.float32(resized)
    x = np.maximum((r.astype(np.float32) + np.float32(0.5)) * ratio - np.float32(0.5), np.float32(0.0))
    i0 = np.minimum(np.floor(x).astype(np.int64), src - 1)
    i1 = np.minimum(i0 + 1, src - 1)
    return i0, i1, (x - i0.astype(np.float32)).astype(np.float32)


def preprocess(frames, resize: Optional[Sequence[int]] = None, crop: Optional[Sequence[int]] = None,
               mean: Optional[Sequence[float]] = None, std: Optional[Sequence[float]] = None):
    """The image preprocessing of ``ptpdata cache`` and ``pt.build_cache``, bit for bit:
    ``uint8 [..., H, W, C]`` → ``float32 [..., C, h, w]`` (numpy; a torch tensor in gives a
    tensor out).

    Bilinear resize to ``resize=[h, w]`` with half-pixel centres (``align_corners=False``, no
    antialiasing), then a centre crop ``crop=[h, w]`` with offsets rounded down, pixels / 255,
    then ``(x - mean) / std`` per channel — the same float32 operations in the same order as the
    Rust side (``cache-store/src/prep.rs``), so a policy deployed from Python sees exactly what its
    cache was built from (tested against a cache's embeddings of the same frames). Use the
    entry's own settings: ``ptpdata.Store(path).caches()`` and the entry's ``spec.json`` name them.
    """
    import numpy as np

    is_torch = type(frames).__module__.startswith("torch")
    x = frames.cpu().numpy() if is_torch else np.asarray(frames)
    if x.dtype != np.uint8 or x.ndim < 3:
        raise ValueError(f"preprocess takes uint8 frames [..., H, W, C], not {x.dtype} {x.shape}")
    h, w, c = x.shape[-3:]
    rh, rw = (int(v) for v in (resize if resize is not None else (h, w)))
    ch, cw = (int(v) for v in (crop if crop is not None else (rh, rw)))
    if ch > rh or cw > rw:
        raise ValueError(f"crop {[ch, cw]} is larger than the (resized) image {[rh, rw]}")
    m = np.asarray(mean if mean is not None else [0.0] * c, dtype=np.float32)
    sd = np.asarray(std if std is not None else [1.0] * c, dtype=np.float32)
    if m.shape != (c,) or sd.shape != (c,):
        raise ValueError(f"mean and std need one value per channel ({c})")
    scale = np.float32(1.0) / (np.float32(255.0) * sd)
    bias = -m / sd
    y0, y1, wy = _taps(h, rh, ch)
    x0, x1, wx = _taps(w, rw, cw)
    f = x.astype(np.float32)
    wy = wy[:, None, None]
    wx = wx[None, :, None]
    p00 = f[..., y0[:, None], x0[None, :], :]
    p01 = f[..., y0[:, None], x1[None, :], :]
    p10 = f[..., y1[:, None], x0[None, :], :]
    p11 = f[..., y1[:, None], x1[None, :], :]
    one = np.float32(1.0)
    top = p00 * (one - wx) + p01 * wx
    bot = p10 * (one - wx) + p11 * wx
    v = top * (one - wy) + bot * wy
    plain = (wy == 0) & (wx == 0)
    v = np.where(plain, p00, v)
    out = v * scale + bias
    out = np.ascontiguousarray(np.moveaxis(out, -1, -3)).astype(np.float32, copy=False)
    if is_torch:
        import torch

        return torch.from_numpy(out)
    return out


class LeRobotMeta:
    """What LeRobot's ``LeRobotDatasetMetadata`` gives a training script: ``features``,
    ``stats``, ``fps`` (see :func:`lerobot_meta`)."""

    def __init__(self, features: dict, stats: dict, fps: float):
        self.features, self.stats, self.fps = features, stats, fps

    def __repr__(self) -> str:
        return f"LeRobotMeta(fps={self.fps}, features={sorted(self.features)})"


def lerobot_meta(windows: "Windows | Store | str | os.PathLike[str]", **window_args) -> LeRobotMeta:
    """The ``features``, ``stats`` and ``fps`` of LeRobot's dataset metadata for a
    :class:`Windows` under ``names="lerobot"`` (a store or path is opened as ``Windows(store,
    names="lerobot", **window_args)``), so that LeRobot's own
    ``dataset_to_policy_features(meta.features)`` and ``make_pre_post_processors(cfg,
    dataset_stats=meta.stats)`` take them where they take ``LeRobotDatasetMetadata(repo_id)``'s.

    ``features``: ``observation.state`` and ``action`` as float32 vectors (with element names),
    each image as ``{"dtype": "image", "shape": [H, W, C], "names": ["height", "width",
    "channels"]}``. ``stats``: min, max, mean, std (and count) per key as numpy arrays from the
    store's exact statistics, concatenated over ``observation.state``'s features; images per
    channel in [0, 1] with shape ``(C, 1, 1)``, as LeRobot computes them."""
    import numpy as np

    w = windows if isinstance(windows, Windows) else Windows(windows, names="lerobot", **window_args)
    if w.spec.get("names") != "lerobot":
        raise ValueError("lerobot_meta needs windows made with names=\"lerobot\"")
    d = w.describe()
    st = w.store.stats()["features"]
    feats = {f["name"]: f for f in w.store.info()["features"]}

    def stat(fs, image=False):
        out = {}
        for k in ("min", "max", "mean", "std"):
            v = np.concatenate([np.atleast_1d(np.asarray(st[f][k], dtype=np.float64)) for f in fs])
            out[k] = v.reshape(-1, 1, 1) if image else v
        out["count"] = np.array([st[fs[0]]["count"]])
        return out

    features, stats = {}, {}
    for key, a in d["arrays"].items():
        fs = a["features"]
        if "shape" in a:  # an image
            features[key] = {"dtype": "image", "shape": list(a["shape"]), "names": ["height", "width", "channels"]}
            stats[key] = stat(fs, image=True)
        else:
            features[key] = {"dtype": "float32", "shape": [a["dim"]], "names": a.get("names")}
            stats[key] = stat(fs)
    act = feats[w.action_key]
    features["action"] = {"dtype": "float32", "shape": [int(np.prod(act["shape"])) or 1], "names": None}
    stats["action"] = stat([w.action_key])
    return LeRobotMeta(features, stats, w.store.info()["fps"])


class Windows:
    """Training windows exactly as ``ptpdata sample`` / ``ptpdata train`` make them.

    ``get(ids)`` returns one batch as a dict of numpy arrays: each observation array (a store
    feature, ``embedding`` for a cache, ``observation.state`` under ``names="lerobot"``) ``[B,
    n_obs, d]`` float32, each image ``[B, n_obs, H, W, C]`` uint8, ``action`` ``[B, horizon, a]``
    float32, ``obs_is_pad`` ``[B, n_obs]`` and ``action_is_pad`` ``[B, horizon]`` bool, and the
    anchor ``episode_index``, ``t`` ``[B]`` int64. Ids outside ``0 .. len(self)`` (negative ones
    included) are an ``IndexError``.
    """

    def __init__(
        self,
        store: "Store | str | os.PathLike[str]",
        *,
        n_obs: Optional[int] = None,
        horizon: Optional[int] = None,
        subsample: Optional[int] = None,
        pad_before: Optional[int] = None,
        pad_after: Optional[int] = None,
        obs: Optional[Sequence[str]] = None,
        cache: Optional[str] = None,
        action: Optional[str] = None,
        images: Optional[Sequence[str]] = None,
        split: Optional[str] = None,
        val_ratio: Optional[float] = None,
        split_seed: int = 42,
        val: bool = False,
        episodes: Optional[Iterable[int]] = None,
        where: Optional[Callable[[dict], bool]] = None,
        names: str = "store",
        rename: Optional[Mapping[str, str]] = None,
        history: Optional[Mapping[str, int]] = None,
        delta_timestamps: Optional[Mapping[str, Sequence[float]]] = None,
        timestamps: bool = False,
        tasks: bool = False,
    ):
        """
        Args:
            store: a :class:`Store` or its path.
            n_obs: observations per window (the history length; default 16, or the largest
                ``history``).
            horizon: actions per window (past, current and future; PTP predicts all of them;
                default 32).
            subsample: stride between the history's observations (default 1).
            pad_before: steps a window may start before its episode (default: ``ptpdata
                train``'s, ``n_obs * subsample - 1``).
            pad_after: steps it may run past the end (default: train's, ``horizon - n_obs``).
            obs: observation features. Default: every low-dim state feature except a
                simulator's full state (robomimic's ``states`` is privileged: name it to get it);
                none when ``images`` are given (unless ``names="lerobot"``).
            cache: observations from this embedding-cache entry (key or prefix) instead, under
                the key ``embedding``.
            action: the action feature (default: the first one).
            images: uint8 image features to return (``[B, n_obs, H, W, C]``).
            split: only the episodes of this split of the store (``"train"``, ``"valid"``, …).
            val_ratio: hold out this fraction of the episodes (seeded by ``split_seed``); the
                windows are the training ones, or the held-out ones with ``val=True``.
            episodes: only these episodes (``episode_index`` values, LeRobot's ``episodes=``);
                ``split`` and ``val_ratio`` then select among them.
            where: only the episodes for which ``where(record)`` is true, ``record`` being the
                episode's row of :meth:`Store.episodes` as a dict (``episode_index``,
                ``source_name``, ``length``, ``splits``, ``metadata`` parsed from JSON);
                combined with ``episodes`` when both are given.
            names: ``"store"`` (the store's feature names, which depend on what made it:
                ``obs.agentview_image``, ``observation.images.top``, ``img``) or ``"lerobot"``
                (the same keys whatever the source, as ``ptpdata export --names lerobot`` writes:
                the numeric observations concatenated in store order into
                ``observation.state``, whose element names ``describe()["state_names"]`` lists;
                images as ``observation.images.<camera>``; ``action``).
            rename: ``{old: new}`` for observation and image keys of the batch dict (an old key
                is a store feature or the key ``names`` gives it).
            history: observations per key, when keys need fewer than ``n_obs`` (Diffusion
                Policy's ``n_obs_steps`` per key, LeRobot's ``delta_timestamps``): ``{"observation.
                images.agentview": 2, "observation.state": 16}`` gives each key its last ``k``
                observations (a view, no copy) and its own ``<key>_is_pad`` mask. ``n_obs``
                defaults to the largest.
            delta_timestamps: LeRobot's form of the same, in seconds relative to the current
                frame (``{"observation.state": [-0.1, -0.05, 0.0], "action": [-0.1, …, 0.75]}``),
                turned into ``n_obs``, ``subsample``, ``horizon`` and ``history`` at the store's
                fps (:func:`window_args_from_delta_timestamps`); what a ptpdata window cannot
                hold is an error that says what it can.
            timestamps: add ``timestamp`` ``[B]`` float64 to each batch: the store's timestamp of
                the window's current frame (LeRobot's ``timestamp``; MCAP stores keep real ones).
            tasks: add ``task_index`` ``[B]`` int64 (into :attr:`tasks`, the episodes' task
                strings: LeRobot's tasks, a collector's task name, else the dataset's name).
        """
        if delta_timestamps is not None:
            given = {k: v for k, v in dict(n_obs=n_obs, horizon=horizon, subsample=subsample,
                                           history=history).items() if v is not None}
            if given:
                raise ValueError(f"give delta_timestamps or {', '.join(given)}, not both")
            st = store if isinstance(store, Store) else Store(store)
            args = window_args_from_delta_timestamps(delta_timestamps, st.info()["fps"])
            n_obs, horizon, subsample, history = (args[k] for k in ("n_obs", "horizon", "subsample", "history"))
            store = st
        horizon = 32 if horizon is None else horizon
        subsample = 1 if subsample is None else subsample
        if history:
            history = {str(k): int(v) for k, v in history.items()}
            top = max(history.values())
            if any(v < 1 for v in history.values()):
                raise ValueError(f"history={history}: every key needs at least 1 observation")
            n_obs = top if n_obs is None else n_obs
            if top > n_obs:
                raise ValueError(f"history={history} asks for {top} observations but n_obs={n_obs}: "
                                 f"pass n_obs={top}")
        n_obs = 16 if n_obs is None and not history else n_obs
        self.store = store if isinstance(store, Store) else Store(store)
        if where is not None:
            chosen = set(int(e) for e in episodes) if episodes is not None else None
            picked = []
            for rec in self.store.episodes().to_pylist():
                if chosen is not None and rec["episode_index"] not in chosen:
                    continue
                rec = dict(rec)
                try:
                    rec["metadata"] = json.loads(rec.get("metadata") or "{}")
                except ValueError:
                    pass
                if where(rec):
                    picked.append(rec["episode_index"])
            if not picked:
                raise ValueError(f"where= keeps no episode of {self.store.path}")
            episodes = picked
        self.spec = dict(
            n_obs=n_obs, horizon=horizon, subsample=subsample, pad_before=pad_before,
            pad_after=pad_after, obs=None if obs is None else list(obs), cache=cache, action=action,
            images=None if images is None else list(images), split=split, val_ratio=val_ratio,
            split_seed=split_seed, val=val, names=names, rename=None if rename is None else dict(rename),
            episodes=None if episodes is None else [int(e) for e in episodes],
        )
        self._w = _native.Windows(self.store._native, **self.spec)
        self._history = self._check_history(history)
        self._extras = (bool(timestamps), bool(tasks))
        self._tables = None

    def _check_history(self, history):
        if not history:
            return None
        keys = set(self.obs_keys) | set(self.image_keys)
        unknown = sorted(set(history) - keys)
        if unknown:
            raise ValueError(f"history names {unknown}, which are not observation or image keys of "
                             f"this batch dict ({', '.join(sorted(keys))})")
        n_obs = self.spec["n_obs"]
        return {k: v for k, v in history.items() if v < n_obs} or None

    def _episode_tables(self):
        """Per episode (by ``episode_index``): its first global row and its task's index; the
        store's timestamps by global row; the task strings. Read once, when first asked."""
        if self._tables is None:
            import numpy as np

            eps = self.store.episodes().to_pylist()
            top = max(e["episode_index"] for e in eps) + 1
            from_row = np.zeros(top, dtype=np.int64)
            task_of = np.zeros(top, dtype=np.int64)
            names: list = []
            for e in eps:
                from_row[e["episode_index"]] = e["from_row"]
                try:
                    meta = json.loads(e.get("metadata") or "{}")
                except ValueError:
                    meta = {}
                t = meta.get("tasks") if isinstance(meta, dict) else None
                task = (t[0] if isinstance(t, list) and t else None) or (
                    meta.get("task") if isinstance(meta, dict) else None) or self.store.info().get("dataset_name", "")
                task = str(task)
                if task not in names:
                    names.append(task)
                task_of[e["episode_index"]] = names.index(task)
            ts = None
            if self._extras[0]:
                import pyarrow.compute  # noqa: F401  (pyarrow is a dependency)

                col = self.store.frames(columns=["timestamp"]).column(0)
                ts = col.to_numpy().astype(np.float64)
                # frames() returns episodes in index order: map global rows onto that order
                order = np.concatenate([np.arange(e["from_row"], e["from_row"] + e["length"])
                                        for e in sorted(eps, key=lambda e: e["episode_index"])])
                by_row = np.empty(len(ts), dtype=np.float64)
                by_row[order] = ts
                ts = by_row
            self._tables = (from_row, task_of, ts, names)
        return self._tables

    @property
    def tasks(self) -> list:
        """The task strings ``task_index`` points into (see ``tasks=``)."""
        return list(self._episode_tables()[3])

    def _shape(self, batch: dict) -> dict:
        """Applies ``history`` (each key's last ``k`` observations and its own pad mask) and the
        ``timestamps`` / ``tasks`` extras."""
        if self._extras[0] or self._extras[1]:
            from_row, task_of, ts, _ = self._episode_tables()
            ep = batch["episode_index"]
            if self._extras[0]:
                batch["timestamp"] = ts[from_row[ep] + batch["t"]]
            if self._extras[1]:
                batch["task_index"] = task_of[ep]
        if self._history:
            pad = batch["obs_is_pad"]
            for k, n in self._history.items():
                batch[k] = batch[k][:, -n:]
                batch[f"{k}_is_pad"] = pad[:, -n:]
        return batch

    @property
    def native(self):
        # A forked DataLoader worker uses the parent's object as it is (its buffers and mappings
        # are inherited; batch threads are started per iteration, in the worker). Reopening there
        # would be wrong: a rayon pool the parent started has no threads in the child, and any
        # parallel hash would wait for them forever.
        return self._w

    def __getstate__(self):
        # Spawned workers (and pickles) reopen the store in their own process.
        return {"path": self.store.path, "spec": self.spec, "history": self._history, "extras": self._extras}

    def __setstate__(self, state):
        self.store = Store(state["path"])
        self.spec = state["spec"]
        self._w = _native.Windows(self.store._native, **self.spec)
        self._history = state.get("history")
        self._extras = state.get("extras", (False, False))
        self._tables = None

    def __len__(self) -> int:
        return len(self.native)

    def __repr__(self) -> str:
        d = self.describe()
        return (
            f"Windows({d['windows']} windows over {d['episodes']} episodes of {self.store.path!r}, "
            f"n_obs={d['spec']['n_obs']}, horizon={d['spec']['horizon']}, "
            f"subsample={d['spec']['subsample']})"
        )

    def describe(self) -> dict:
        """Spec, sequence length, keys, widths, episode and window counts."""
        return json.loads(self.native.describe_json())

    @property
    def obs_keys(self) -> list:
        """Dict keys of the observation arrays (feature names, or ``embedding``)."""
        return list(self.native.keys()[3])

    @property
    def image_keys(self) -> list:
        """Dict keys of the image arrays."""
        return list(self.native.keys()[2])

    @property
    def action_key(self) -> str:
        """The store feature the ``action`` array comes from."""
        return self.native.keys()[1]

    def window_info(self, i: int) -> dict:
        """Episode, anchor ``t``, start, DP's index and the rows and pad flags of window ``i``
        (what ``ptpdata sample --json`` shows)."""
        return json.loads(self.native.window_info_json(int(i)))

    def get(self, ids: Iterable[int]) -> dict:
        """Windows ``ids`` as one batch (dict of numpy arrays, see the class docs); an id outside
        ``0 .. len(self)`` is an ``IndexError``."""
        return self._shape(self.native.get([int(i) for i in ids]))

    def epoch_ids(self, epoch: int, seed: Optional[int] = 0, rank: int = 0, world: int = 1) -> list:
        """Window ids of ``epoch`` for shard ``rank`` of ``world`` (seeded permutation, then
        DistributedSampler's padding and striding)."""
        return self.native.epoch_ids(int(epoch), seed, int(rank), int(world))
