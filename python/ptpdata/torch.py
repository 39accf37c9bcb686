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

import inspect
import math
import os
import sys
import time
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np

import ptpdata
from ptpdata import _native

torch = ptpdata._torch("ptpdata.torch")

__all__ = [
    "WindowDataset",
    "WindowBatches",
    "build_cache",
    "module_hash",
    "images_to_float",
    "to_torch",
    "load_policy",
    "Normalizer",
    "normalizer",
    "lerobot_images",
]


def to_torch(batch: Dict[str, Any]) -> Dict[str, torch.Tensor]:
    """numpy arrays of a batch dict → tensors sharing their memory; ints (a batch's ``epoch`` and
    ``batch_index``) → 0-dim ``int64`` tensors, so that every value moves with ``.to(device)``."""
    return {
        k: torch.from_numpy(v) if isinstance(v, np.ndarray) else torch.scalar_tensor(v, dtype=torch.int64)
        for k, v in batch.items()
    }


def images_to_float(x: torch.Tensor) -> torch.Tensor:
    """``uint8 [..., H, W, C]`` → ``float32 [..., C, H, W]`` in ``[0, 1]`` (torchvision's
    layout)."""
    return x.movedim(-1, -3).float().div_(255.0)


def lerobot_images(batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """A ``transform=`` that gives images as LeRobot's datasets do: every
    ``observation.images.*`` (or ``observation.image``) key ``uint8 [..., H, W, C]`` → ``float32
    [..., C, H, W]`` in [0, 1]."""
    out = dict(batch)
    for k, v in batch.items():
        if (k.startswith("observation.images.") or k == "observation.image") and not k.endswith("_is_pad") \
                and v.dtype == torch.uint8:
            out[k] = images_to_float(v)
    return out


def _windows(store, spec) -> "ptpdata.Windows":
    if isinstance(store, ptpdata.Windows):
        if spec:
            raise ValueError("pass either a Windows object or a store and its window spec")
        return store
    return ptpdata.Windows(store, **spec)


def _takes_window_args(cls):
    """Gives ``cls.__init__`` (``store, <own args>, **window_args``) the signature ``help()`` and
    IDEs show: its own keyword arguments followed by :class:`ptpdata.Windows`'s."""
    own = inspect.signature(cls.__init__)
    win = inspect.signature(ptpdata.Windows.__init__)
    params = [p for p in own.parameters.values() if p.kind != p.VAR_KEYWORD]
    names = {p.name for p in params}
    params += [p.replace(kind=p.KEYWORD_ONLY) for n, p in win.parameters.items()
               if n not in ("self", "store") and n not in names]
    cls.__init__.__signature__ = own.replace(parameters=params)
    return cls


@_takes_window_args
class WindowDataset(torch.utils.data.Dataset):
    """Map-style: ``ds[i]`` is window ``i`` as a dict of tensors (no batch dimension), in DP's
    order (episode by episode, start ascending); use it with a ``DataLoader`` and a sampler of
    your choice."""

    def __init__(self, store, transform: Optional[Callable[[dict], dict]] = None, **window_args):
        """``store``: a store, its path, or a :class:`ptpdata.Windows`; ``transform``: called on
        each window's dict of tensors (in the DataLoader worker, before collation: augmentation,
        renaming); the other keyword arguments are :class:`ptpdata.Windows`'s (``n_obs``,
        ``horizon``, ``obs``, ``names``, ``history``, ``delta_timestamps``, …)."""
        self.windows = _windows(store, window_args)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> Dict[str, torch.Tensor]:
        """Window ``i`` (``-1`` is the last, as for a list; beyond either end an ``IndexError``)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"window {i} out of range: there are {n}")
        one = {k: v[0] for k, v in to_torch(self.windows.get([i % n])).items()}
        return self.transform(one) if self.transform is not None else one

    def __getitems__(self, ids: Sequence[int]):
        # DataLoader's batched fetch: one Rust call for the whole batch, split into samples for
        # the collate function.
        b = to_torch(self.windows.get(ids))
        out = [{k: v[j] for k, v in b.items()} for j in range(len(ids))]
        return [self.transform(x) for x in out] if self.transform is not None else out


def _dist_rank_world():
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


@_takes_window_args
class WindowBatches(torch.utils.data.IterableDataset):
    """Whole batches of windows, assembled in Rust ahead of the consumer.

    Use with ``DataLoader(ds, batch_size=None)`` (any ``num_workers``; with workers each takes
    every ``num_workers``-th batch, and the DataLoader's round-robin returns them in the same
    order as without). One ``iter`` is one epoch; call :meth:`set_epoch` before each (as with
    ``DistributedSampler``): the order is a seeded permutation per epoch — the one
    ``ptpdata train`` draws. Under ``torch.distributed`` the epoch is split between the ranks
    (disjoint, equal counts; when the world does not divide the windows, the first few repeat, as
    ``DistributedSampler`` does).

    Each batch is a dict of tensors only (see :class:`ptpdata.Windows`), ``epoch`` and
    ``batch_index`` (its position in this rank's epoch) among them as 0-dim ``int64`` tensors, so
    ``{k: v.to(device) for k, v in batch.items()}`` moves all of it. :meth:`state_dict` /
    :meth:`load_state_dict` resume mid-epoch with the same remaining batches; with DataLoader
    workers, take the state from the last batch consumed: ``ds.state_after(batch)``.

    The epoch and the resume point live in a small shared-memory tensor, so :meth:`set_epoch` and
    :meth:`load_state_dict` reach DataLoader workers however they were started — forked,
    spawned, and ``persistent_workers=True`` ones that outlive an epoch (each reads them when
    its next epoch begins). A resume applies to the epoch it names, until another epoch is set.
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
        transform: Optional[Callable[[dict], dict]] = None,
        **window_args,
    ):
        """
        Args:
            store: a store, its path, or a :class:`ptpdata.Windows`.
            batch_size: windows per batch.
            seed: the shuffle's seed (``None``: DP's unshuffled order, episode by episode).
            drop_last: leave out the epoch's last, smaller batch.
            threads: Rust threads filling batches ahead (per DataLoader worker).
            depth: batches each thread fills ahead.
            rank, world_size: this shard (default: ``torch.distributed``'s, else one shard).
            transform: called on each batch's dict of tensors where the batch is made (in the
                DataLoader worker when there are workers): augmentation, renaming. It must
                return the dict; ``epoch`` and ``batch_index`` are needed by :meth:`state_after`.
            **window_args: :class:`ptpdata.Windows`'s (``n_obs``, ``horizon``, ``obs``,
                ``names``, ``history``, ``delta_timestamps``, …).
        """
        super().__init__()
        self.windows = _windows(store, window_args)
        self.transform = transform
        self.batch_size = int(batch_size)
        self.seed = seed
        self.drop_last = bool(drop_last)
        self.threads = int(threads)
        self.depth = int(depth)
        self._rank, self._world = rank, world_size
        # [epoch, resume epoch (-1: none), resume batch]: shared with the DataLoader's workers
        # (forked ones inherit the memory; spawned ones receive it through torch.multiprocessing)
        self._shared = torch.tensor([0, -1, 0], dtype=torch.int64).share_memory_()
        self._next = (0, 0)

    @property
    def epoch(self) -> int:
        """The epoch the next ``iter`` yields (see :meth:`set_epoch`)."""
        return int(self._shared[0])

    def _shard(self):
        rank, world = _dist_rank_world()
        return (
            self._rank if self._rank is not None else rank,
            self._world if self._world is not None else world,
        )

    def set_epoch(self, epoch: int) -> None:
        """The epoch the next ``iter`` yields, in this process and in every DataLoader worker
        (persistent ones included). A resume point loaded for another epoch is dropped."""
        epoch = int(epoch)
        if epoch < 0:
            raise ValueError(f"set_epoch({epoch}): epochs count from 0")
        if int(self._shared[1]) != epoch:
            self._shared[1] = -1
        self._shared[0] = epoch

    def __len__(self) -> int:
        """Batches per epoch for this rank (all DataLoader workers together)."""
        _, world = self._shard()
        n = math.ceil(len(self.windows) / world)
        return n // self.batch_size if self.drop_last else math.ceil(n / self.batch_size)

    def __iter__(self):
        rank, world = self._shard()
        info = torch.utils.data.get_worker_info()
        stride, offset = (info.num_workers, info.id) if info is not None else (1, 0)
        epoch, resume_epoch, resume_batch = (int(x) for x in self._shared.tolist())
        start = resume_batch if resume_epoch == epoch else 0
        if info is None:
            # Without workers this iteration consumes the resume point; a worker leaves it for
            # its siblings (it is dropped by the next set_epoch to another epoch).
            self._shared[1] = -1
        it = self.windows.native.batches(
            epoch,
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
            self._next = (epoch, int(b["batch_index"]) + 1)
            t = to_torch(self.windows._shape(b))
            yield self.transform(t) if self.transform is not None else t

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
        epoch, batch = int(state["epoch"]), int(state["batch"])
        self._shared[0], self._shared[1], self._shared[2] = epoch, epoch, batch
        self._next = (epoch, batch)


class Normalizer(torch.nn.Module):
    """``x * scale + offset`` per key of a batch dict, over its last dimension (Diffusion
    Policy's ``LinearNormalizer``); the scales and offsets are buffers, so ``.to(device)`` and
    ``state_dict()`` carry them. Made by :func:`normalizer`."""

    def __init__(self, params: Dict[str, "tuple[Sequence[float], Sequence[float]]"], mode: str):
        super().__init__()
        self.mode = mode
        self.keys = list(params)
        for i, (k, (scale, offset)) in enumerate(params.items()):
            self.register_buffer(f"scale_{i}", torch.tensor(scale, dtype=torch.float32))
            self.register_buffer(f"offset_{i}", torch.tensor(offset, dtype=torch.float32))

    def params(self, key: str) -> "tuple[torch.Tensor, torch.Tensor]":
        """``(scale, offset)`` of ``key``."""
        try:
            i = self.keys.index(key)
        except ValueError:
            raise KeyError(f"{key!r}: this normalizer has {self.keys}") from None
        return getattr(self, f"scale_{i}"), getattr(self, f"offset_{i}")

    def normalize(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """A new dict: the keys this normalizer knows normalised, the rest as they were."""
        out = dict(batch)
        for k in self.keys:
            if k in out:
                scale, offset = self.params(k)
                out[k] = out[k].float() * scale + offset
        return out

    def unnormalize(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """The inverse of :meth:`normalize`."""
        out = dict(batch)
        for k in self.keys:
            if k in out:
                scale, offset = self.params(k)
                out[k] = (out[k] - offset) / scale
        return out

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, keys={self.keys}"


_NORMALIZER_MODES = ("limits", "gaussian", "dp-lowdim")


def normalizer(source, mode: str = "limits", keys: Optional[Sequence[str]] = None,
               range_eps: float = 1e-4) -> Normalizer:
    """A :class:`Normalizer` from the store's statistics (``stats.json``: exact over every frame).

    ``source`` is a :class:`ptpdata.Windows` (or a dataset holding one: its batch keys, with an
    array of several features — ``observation.state`` under ``names="lerobot"`` — getting their
    statistics concatenated) or a store (every numeric feature by its name). ``mode``:

    - ``"limits"``: each dimension's [min, max] onto [-1, 1] (Diffusion Policy's
      ``mode="limits"``; LeRobot's ``MIN_MAX``); a dimension whose range is below ``range_eps``
      is centred instead of scaled, as DP does.
    - ``"gaussian"``: ``(x - mean) / std`` (DP's ``mode="gaussian"``; LeRobot's ``MEAN_STD``); a
      std below ``range_eps`` is taken as 1.
    - ``"dp-lowdim"``: Diffusion Policy's low-dim robomimic workspaces: every observation
      dimension scaled by one global ``1 / max|x|`` over all observation keys, no offset; the
      action unchanged (robomimic's delta actions are already in [-1, 1]). ``ptpdata train
      decoder --obs-norm maxabs`` is this rule.

    Images are left out (``images_to_float`` and the model's own normalisation handle them).
    """
    if mode not in _NORMALIZER_MODES:
        raise ValueError(f"mode={mode!r}: expected one of {', '.join(_NORMALIZER_MODES)}")
    w = getattr(source, "windows", source)
    if isinstance(w, ptpdata.Windows):
        st = w.store
        d = w.describe()
        arrays = {k: v["features"] for k, v in d["arrays"].items() if "dim" in v}
        if any(f.startswith("cache:") for fs in arrays.values() for f in fs):
            raise ValueError("a cache's embeddings have no store statistics: normalise them in the "
                             "model, or build the normalizer from the store's features")
        arrays["action"] = [w.action_key]
        action_key = "action"
    else:
        st = source if isinstance(source, ptpdata.Store) else ptpdata.Store(source)
        feats = st.info()["features"]
        arrays = {f["name"]: [f["name"]] for f in feats
                  if f["kind"] != "image" and f["dtype"] != "bool"}
        action_key = next((f["name"] for f in feats if f["kind"] == "action"), None)
    if keys is not None:
        missing = sorted(set(keys) - set(arrays))
        if missing:
            raise ValueError(f"normalizer keys {missing} are not among {sorted(arrays)}")
        arrays = {k: arrays[k] for k in keys}
    stats = st.stats()["features"]

    def cat(fs, what):
        out = []
        for f in fs:
            if f not in stats:
                raise ValueError(f"no statistics for feature {f!r} in {st.path}/stats.json")
            v = stats[f][what]
            out += v if isinstance(v, list) else [v]
        return np.asarray(out, dtype=np.float64)

    params = {}
    if mode == "dp-lowdim":
        obs = [k for k in arrays if k != action_key]
        m = max([float(np.max(np.abs(np.concatenate([cat(arrays[k], "min"), cat(arrays[k], "max")]))))
                 for k in obs] or [1.0])
        s_ = 1.0 / m if m > 0 else 1.0
        for k, fs in arrays.items():
            n = len(cat(fs, "min"))
            params[k] = ([1.0] * n, [0.0] * n) if k == action_key else ([s_] * n, [0.0] * n)
        return Normalizer(params, mode)
    for k, fs in arrays.items():
        if mode == "limits":
            lo, hi = cat(fs, "min"), cat(fs, "max")
            rng = hi - lo
            ignore = rng < range_eps
            rng[ignore] = 2.0
            scale = 2.0 / rng
            offset = -1.0 - scale * lo
            offset[ignore] = -lo[ignore]
        else:
            mean, std = cat(fs, "mean"), cat(fs, "std")
            std[std < range_eps] = 1.0
            scale, offset = 1.0 / std, -mean / std
        params[k] = (scale.tolist(), offset.tolist())
    return Normalizer(params, mode)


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


def load_policy(run, device="cpu", store=None, encoder=None):
    """A trained run of ``ptpdata train decoder`` as a ``torch.nn.Module`` — with ``store=``, one
    that takes raw camera frames and low-dim state; see :func:`ptpdata.policy.load_policy`."""
    from ptpdata.policy import load_policy as _load

    return _load(run, device, store=store, encoder=encoder)
