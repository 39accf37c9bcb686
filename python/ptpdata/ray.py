"""Ray helpers: one cache entry built by many Ray workers.

Why Ray and not an engine of ptpdata's own: the users with data too large for one machine already
run Ray (Ray Data reads LeRobot and MCAP, and runs GPU actor pools). ptpdata's part is to make the
work splittable and the result exact — :func:`ptpdata.torch.build_cache` with ``shard=(i, n)``
encodes a contiguous 1/n of a store's row groups into the entry's shared staging, and the shard
that completes the set finalises it — so here each shard is just a Ray task. The entry is the one
a single process builds, byte for byte (tested on a local cluster).

The store must be on a file system every worker sees (a shared mount). Object storage is not
supported yet (issue 15).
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
