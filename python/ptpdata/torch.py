"""PyTorch datasets over ptpdata windows, and caches built by PyTorch modules.

A Diffusion Policy or LeRobot user changes the dataset and keeps the loop::

    import torch, ptpdata.torch as pt
    ds = pt.WindowBatches("store", batch_size=64, n_obs=16, horizon=32, seed=0)
    loader = torch.utils.data.DataLoader(ds, batch_size=None)   # batches come whole
    for epoch in range(epochs):
        ds.set_epoch(epoch)
        for batch in loader:
            loss = policy.compute_loss(batch["observation.state"], batch["action"],
                                       batch["action_is_pad"])
            ...

Batches are assembled in Rust on ``threads`` threads while Python waits with the GIL released, and
the tensors share the buffers Rust filled (``torch.from_numpy``: no copy). Image features stay
``uint8`` until :func:`images_to_float` is asked.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np
import torch

import ptpdata
from ptpdata import _native

__all__ = [
    "WindowDataset",
    "WindowBatches",
    "build_cache",
    "module_hash",
    "images_to_float",
    "to_torch",
    "load_policy",
]


def to_torch(batch: Dict[str, Any]) -> Dict[str, Any]:
    """numpy arrays of a batch dict → tensors sharing their memory (ints stay ints)."""
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}


def images_to_float(x: torch.Tensor) -> torch.Tensor:
    """``uint8 [..., H, W, C]`` → ``float32 [..., C, H, W]`` in ``[0, 1]`` (torchvision's
    layout)."""
    return x.movedim(-1, -3).float().div_(255.0)


def _windows(store, spec) -> "ptpdata.Windows":
    if isinstance(store, ptpdata.Windows):
        if spec:
            raise ValueError("pass either a Windows object or a store and its window spec")
        return store
    return ptpdata.Windows(store, **spec)


class WindowDataset(torch.utils.data.Dataset):
    """Map-style: ``ds[i]`` is window ``i`` as a dict of tensors (no batch dimension), in DP's
    order (episode by episode, start ascending); use it with a ``DataLoader`` and a sampler of
    your choice. Keyword arguments are :class:`ptpdata.Windows`'s."""

    def __init__(self, store, **spec):
        self.windows = _windows(store, spec)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> Dict[str, torch.Tensor]:
        if i < 0:
            i += len(self)
        return {k: v[0] for k, v in to_torch(self.windows.get([i])).items()}

    def __getitems__(self, ids: Sequence[int]):
        # DataLoader's batched fetch: one Rust call for the whole batch, split into samples for
        # the collate function.
        b = to_torch(self.windows.get(ids))
        return [{k: v[j] for k, v in b.items()} for j in range(len(ids))]


def _dist_rank_world():
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class WindowBatches(torch.utils.data.IterableDataset):
    """Whole batches of windows, assembled in Rust ahead of the consumer.

    Use with ``DataLoader(ds, batch_size=None)`` (any ``num_workers``; with workers each takes
    every ``num_workers``-th batch, and the DataLoader's round-robin returns them in the same
    order as without). One ``iter`` is one epoch; call :meth:`set_epoch` before each (as with
    ``DistributedSampler``): the order is a seeded permutation per epoch — the one
    ``ptpdata train`` draws. Under ``torch.distributed`` the epoch is split between the ranks
    (disjoint, equal counts; when the world does not divide the windows, the first few repeat, as
    ``DistributedSampler`` does).

    Each batch is a dict of tensors (see :class:`ptpdata.Windows`) plus ``epoch`` and
    ``batch_index`` (its position in this rank's epoch). :meth:`state_dict` /
    :meth:`load_state_dict` resume mid-epoch with the same remaining batches; with DataLoader
    workers, take the state from the last batch consumed: ``ds.state_after(batch)``.
    """

    def __init__(
        self,
        store,
        batch_size: int = 64,
        seed: Optional[int] = 0,
        drop_last: bool = False,
        threads: int = 2,
        depth: int = 4,
        rank: Optional[int] = None,
        world_size: Optional[int] = None,
        **spec,
    ):
        super().__init__()
        self.windows = _windows(store, spec)
        self.batch_size = int(batch_size)
        self.seed = seed
        self.drop_last = bool(drop_last)
        self.threads = int(threads)
        self.depth = int(depth)
        self._rank, self._world = rank, world_size
        self.epoch = 0
        self._resume: Optional[dict] = None
        self._next = (0, 0)

    def _shard(self):
        rank, world = _dist_rank_world()
        return (
            self._rank if self._rank is not None else rank,
            self._world if self._world is not None else world,
        )

    def set_epoch(self, epoch: int) -> None:
        """The epoch the next ``iter`` yields."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        """Batches per epoch for this rank (all DataLoader workers together)."""
        _, world = self._shard()
        n = math.ceil(len(self.windows) / world)
        return n // self.batch_size if self.drop_last else math.ceil(n / self.batch_size)

    def __iter__(self):
        rank, world = self._shard()
        info = torch.utils.data.get_worker_info()
        stride, offset = (info.num_workers, info.id) if info is not None else (1, 0)
        start = 0
        if self._resume is not None and self._resume["epoch"] == self.epoch:
            start = int(self._resume["batch"])
        self._resume = None
        it = self.windows.native.batches(
            self.epoch,
            self.batch_size,
            self.seed,
            rank=rank,
            world=world,
            drop_last=self.drop_last,
            start=start,
            stride=stride,
            offset=offset,
            threads=self.threads,
            depth=self.depth,
        )
        for b in it:
            self._next = (b["epoch"], b["batch_index"] + 1)
            yield to_torch(b)

    def state_dict(self) -> dict:
        """Where the batches consumed in this process end (use :meth:`state_after` with
        DataLoader workers)."""
        return self._state(*self._next)

    def state_after(self, batch: Dict[str, Any]) -> dict:
        """The state that resumes right after ``batch``."""
        return self._state(int(batch["epoch"]), int(batch["batch_index"]) + 1)

    def _state(self, epoch: int, nxt: int) -> dict:
        rank, world = self._shard()
        return {
            "epoch": epoch,
            "batch": nxt,
            "seed": self.seed,
            "batch_size": self.batch_size,
            "rank": rank,
            "world_size": world,
            "windows": len(self.windows),
        }

    def load_state_dict(self, state: dict) -> None:
        """Resume: the next ``iter`` yields the rest of ``state``'s epoch."""
        for k in ("seed", "batch_size", "windows"):
            if k in state and state[k] != getattr(self, k, None) and not (
                k == "windows" and state[k] == len(self.windows)
            ):
                mine = len(self.windows) if k == "windows" else getattr(self, k)
                raise ValueError(
                    f"the state was saved with {k}={state[k]!r}, this dataset has {mine!r}: "
                    "resuming would not give the same batches"
                )
        self.epoch = int(state["epoch"])
        self._resume = {"epoch": self.epoch, "batch": int(state["batch"])}
        self._next = (self.epoch, int(state["batch"]))


def module_hash(module: torch.nn.Module, extra: str = "") -> str:
    """blake3 over the module's class, its ``repr`` (the architecture and hyper-parameters), and
    every ``state_dict`` entry's name, dtype, shape and bytes: what makes it compute what it
    computes. This is the checkpoint hash of a cache key."""
    h = _native.Hasher()
    cls = type(module)
    h.update(b"ptpdata-torch-module/1")
    h.update(f"{cls.__module__}.{cls.__qualname__}".encode())
    h.update(repr(module).encode())
    h.update(extra.encode())
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(f"{t.dtype} {tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


class _Bar:
    def __init__(self, what: str, enabled: bool):
        self.what, self.enabled, self.t0, self.last = what, enabled, time.monotonic(), 0.0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.last < 0.2 and done < total:
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        frac = done / total if total else 1.0
        bar = "#" * int(30 * frac)
        end = "\n" if done >= total else ""
        line = f"{self.what} [{bar:<30}] {done}/{total} frames, {rate:.0f}/s"
        if sys.stderr.isatty():
            sys.stderr.write("\r" + line + end)
        elif done >= total:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def _image_spec(images, preprocess):
    out = []
    for im in images or []:
        if isinstance(im, str):
            d = {"feature": im}
            d.update(preprocess or {})
        else:
            d = dict(im)
        for k in ("resize", "crop"):
            if k in d and d[k] is not None:
                d[k] = [int(x) for x in d[k]]
        for k in ("mean", "std"):
            if k in d and d[k] is not None:
                d[k] = [float(x) for x in d[k]]
        out.append({k: v for k, v in d.items() if v is not None})
    return out


def build_cache(
    store,
    module: torch.nn.Module,
    images: Sequence[Any] = (),
    preprocess: Optional[dict] = None,
    lowdim: Sequence[str] = (),
    append: Sequence[str] = (),
    batch_size: int = 64,
    device: "str | torch.device" = "cpu",
    dtype: str = "f32",
    threads: int = 1,
    progress: bool = True,
    shard: Optional[tuple] = None,
) -> dict:
    """Runs ``module`` over every frame of ``store`` and writes a normal cache entry.

    ``module(*inputs)`` receives one ``float32 [B, C, H, W]`` tensor per image feature of
    ``images`` (pixels / 255, then ``preprocess``: ``resize=[h, w]`` bilinear, ``crop=[h, w]``
    centre, ``mean``/``std`` per channel — done in Rust, and part of the key), followed by a
    ``[B, d]`` tensor of the ``lowdim`` features concatenated if any, on ``device``; it returns
    ``[B, dim]`` (more dimensions are flattened). The ``append`` features are concatenated after
    its output. Put any other transform inside the module (``nn.Sequential``): then it is hashed
    with it.

    The key covers the module (:func:`module_hash`), the preprocessing, the dtype and the store
    content, so a second call is a hit, a changed weight is a new entry, and a killed build resumes
    from its finished shards. Returns the build report (``key``, ``outcome`` ``hit`` or
    ``built``, frames, seconds). The entry is then usable as ``cache=KEY`` here and by
    ``ptpdata train decoder --cache KEY``.

    ``shard=(i, n)`` encodes only shard ``i`` of ``n`` (a contiguous 1/n of the store's row
    groups) into the entry's shared staging directory, so n processes (or machines sharing the
    store's file system) build one entry together; each returns ``outcome`` ``staged`` until the
    one that finds every row group staged finalises the entry (``built``). The result is the
    entry one process builds, byte for byte.
    """
    st = store if isinstance(store, ptpdata.Store) else ptpdata.Store(store)
    dev = torch.device(device)
    spec = {
        "images": _image_spec(images, preprocess),
        "lowdim": list(lowdim),
        "append": list(append),
    }
    if not spec["images"] and not spec["lowdim"]:
        raise ValueError("build_cache needs image features (images=[…]) or low-dim inputs (lowdim=[…])")
    was_training = module.training
    module.eval()
    ckpt = module_hash(module)
    cls = type(module)

    def encode(ims, low):
        xs = [torch.from_numpy(a).to(dev, non_blocking=True) for a in ims]
        if low is not None:
            xs.append(torch.from_numpy(low).to(dev, non_blocking=True))
        with torch.inference_mode():
            y = module(*xs)
        if not isinstance(y, torch.Tensor):
            raise TypeError(
                f"{cls.__qualname__}.forward returned {type(y).__name__}; build_cache needs one "
                "tensor [B, dim] (wrap the module to pick an output)"
            )
        return y.reshape(y.shape[0], -1).float().cpu().numpy()

    try:
        import json

        report = _native.build_cache(
            st._native,
            encode,
            ckpt,
            json.dumps(spec),
            f"python: {cls.__module__}.{cls.__qualname__}",
            batch=int(batch_size),
            dtype=dtype,
            threads=int(threads),
            device=str(dev),
            progress=_Bar(f"cache {os.path.basename(os.path.normpath(st.path))}", progress),
            shard=None if shard is None else (int(shard[0]), int(shard[1])),
        )
    finally:
        module.train(was_training)
    return json.loads(report)


def load_policy(run, device="cpu"):
    """A trained run of ``ptpdata train decoder`` as a ``torch.nn.Module``; see
    :mod:`ptpdata.policy`."""
    from ptpdata.policy import load_policy as _load

    return _load(run, device)
