"""Ray helpers: one cache entry built by many Ray workers.

Why Ray and not an engine of ptpdata's own: the users with data too large for one machine already
run Ray (Ray Data reads LeRobot and MCAP, and runs GPU actor pools). ptpdata's part is to make the
work splittable and the result exact — :func:`ptpdata.torch.build_cache` with ``shard=(i, n)``
encodes a contiguous 1/n of a store's row groups into the entry's shared staging, and the shard
that completes the set finalises it — so here each shard is just a Ray task. The entry is the one
a single process builds, byte for byte (tested on a local cluster).

The store must be on a file system every worker sees (a shared mount), or on object storage
(``s3://bucket/prefix``, with the ``AWS_*`` environment in every worker: set it before
``ray.init`` or pass it in ``runtime_env={"env_vars": …}``).
"""

from __future__ import annotations

from typing import Any, Sequence


def build_cache(
    store,
    module,
    images: Sequence[Any] = (),
    *,
    num_workers: int = 2,
    num_gpus_per_worker: float = 0,
    num_cpus_per_worker: float = 1,
    **kwargs,
) -> dict:
    """Builds the cache entry of ``module`` over ``store`` with ``num_workers`` Ray tasks.

    Every task gets the module (through Ray's object store, so its weights and therefore the key
    are the same everywhere) and runs ``ptpdata.torch.build_cache(store, module, images,
    shard=(i, num_workers), **kwargs)`` — ``device="cuda"`` is used when ``num_gpus_per_worker``
    is above 0 and no device is given. Returns the finalising shard's report with ``shards``: every
    task's report, in shard order. Call ``ray.init(...)`` first (or let Ray start a local
    cluster). Raises the first task's error if a task fails; the staged row groups of the others
    stay, and calling again finishes the entry.
    """
    import ray

    if num_workers < 1:
        raise ValueError(f"num_workers={num_workers}: at least one worker is needed")
    for k in ("shard", "progress"):
        if k in kwargs:
            raise TypeError(f"build_cache on Ray sets {k!r} itself")
    if num_gpus_per_worker > 0:
        kwargs.setdefault("device", "cuda")
    path = str(getattr(store, "path", store))
    mod = ray.put(module)

    @ray.remote(num_cpus=num_cpus_per_worker, num_gpus=num_gpus_per_worker)
    def shard(i: int, n: int, module) -> dict:
        import ptpdata.torch as pt

        return pt.build_cache(path, module, images, shard=(i, n), progress=False, **kwargs)

    reports = ray.get([shard.remote(i, num_workers, mod) for i in range(num_workers)])
    final = [r for r in reports if r["outcome"] in ("built", "hit")]
    if not final:
        # every shard saw another still working when it finished: impossible once all have
        # returned, since the last to let go of its lock finalises; say so if it happens
        raise RuntimeError(f"no shard finalised the entry: {reports}")
    out = dict(final[0])
    out["shards"] = reports
    return out


_OPEN: dict = {}


def _windows(path: str, spec: dict):
    """The worker's ``Windows`` of (path, spec), opened once per process."""
    import json

    from ptpdata import Windows

    k = (path, json.dumps(spec, sort_keys=True))
    if k not in _OPEN:
        _OPEN[k] = Windows(path, **spec)
    return _OPEN[k]


def read_windows(store, *, windows_per_block: int = 1024, **spec):
    """The training windows of ``store`` (``ptpdata.Windows(store, **spec)``: the same windows,
    pad masks and arrays) as a ``ray.data.Dataset``, one row per window, in window order.

    Blocks hold whole episodes (at least ``windows_per_block`` windows each, cut at episode
    boundaries), so consumers that take whole blocks — Ray Train's ``get_dataset_shard`` over
    ``streaming_split`` — see disjoint episodes. The windows are assembled in Rust on the workers
    (each opens the store once); the driver only reads each window's episode to cut the blocks
    (~5 s per million windows). The store must be on a file system every worker sees, or on
    object storage (``s3://…``).

    For Ray Train, pass ``dataset_config=ptpdata.ray.EpisodeDataConfig()`` to the trainer: Ray
    Train's default config splits with ``streaming_split(equal=True)``, which cuts blocks to give
    every worker the same number of rows and so can hand two workers parts of one episode; this
    one hands out whole blocks (``equal=False``), so each worker sees whole, disjoint episodes and
    the workers' counts may differ by up to a block.
    """
    import numpy as np
    import ray

    path = str(getattr(store, "path", store))
    w = _windows(path, spec)
    n = len(w)
    if n == 0:
        raise ValueError(f"{path}: no windows for {spec}")
    ep = np.fromiter((w.window_info(i)["episode_index"] for i in range(n)), np.int64, n)
    starts = (np.flatnonzero(np.diff(ep)) + 1).tolist() + [n]
    blocks, lo = [], 0
    for s in starts:
        if s - lo >= windows_per_block or s == n:
            blocks.append({"lo": lo, "hi": s})
            lo = s
    ds = ray.data.from_items(blocks, override_num_blocks=len(blocks))

    def fetch(batch):
        return _windows(path, spec).get(range(int(batch["lo"][0]), int(batch["hi"][0])))

    return ds.map_batches(fetch, batch_size=1)


def _episode_data_config():
    from ray.train import DataConfig

    class EpisodeDataConfig(DataConfig):
        """Ray Train's :class:`ray.train.DataConfig`, but splitting datasets into whole blocks
        (``streaming_split(equal=False)``): with :func:`read_windows`' blocks of whole episodes,
        every worker sees whole episodes and no two workers the same one."""

        def configure(self, datasets, world_size, worker_handles, worker_node_ids, **kwargs):
            out = [{} for _ in range(world_size)]
            split = (
                set(datasets) if self._datasets_to_split == "all" else set(self._datasets_to_split)
            )
            hints = worker_node_ids if self._enable_shard_locality else None
            for name, ds in datasets.items():
                if ds.name is None:
                    ds.set_name(name)
                ds = ds.copy(ds)
                ds.context.execution_options = self._resolve_execution_options(name)
                if name in split:
                    for i, it in enumerate(
                        ds.streaming_split(world_size, equal=False, locality_hints=hints)
                    ):
                        out[i][name] = it
                else:
                    for i in range(world_size):
                        out[i][name] = ds.iterator()
            return out

    return EpisodeDataConfig


def __getattr__(name):
    # EpisodeDataConfig subclasses ray.train.DataConfig: made on first use, so that importing
    # ptpdata.ray does not import Ray Train.
    if name == "EpisodeDataConfig":
        cls = _episode_data_config()
        globals()[name] = cls
        return cls
    raise AttributeError(name)
