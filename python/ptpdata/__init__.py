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
from typing import Iterable, Optional, Sequence

from . import _native
from ._native import PtpdataError

__version__ = _native.__version__

__all__ = ["Store", "Windows", "PtpdataError", "__version__"]


def _pyarrow():
    import pyarrow

    return pyarrow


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

    def windows(self, **spec) -> "Windows":
        """The training windows of this store; see :class:`Windows`."""
        return Windows(self, **spec)


class Windows:
    """Training windows exactly as ``ptpdata sample`` / ``ptpdata train`` make them.

    Keyword arguments (the CLI's names and defaults): ``n_obs=16``, ``horizon=32``,
    ``subsample=1``, ``pad_before`` (default: ``ptpdata train``'s, ``n_obs * subsample - 1``),
    ``pad_after`` (default: train's, ``horizon - n_obs``); ``obs=[features]`` (default: every
    low-dim state feature) or ``cache="KEY"`` (an embedding-cache entry, key or prefix);
    ``action`` (default: the first action feature); ``images=[features]`` (uint8 images, returned
    as ``[B, n_obs, H, W, C]``); ``split="train"`` or ``val_ratio=0.1, split_seed=42, val=False``.

    ``get(ids)`` returns one batch as a dict of numpy arrays: each observation feature (or
    ``embedding``) ``[B, n_obs, d]`` float32, each image feature ``[B, n_obs, H, W, C]`` uint8,
    ``action`` ``[B, horizon, a]`` float32, ``obs_is_pad`` ``[B, n_obs]`` and ``action_is_pad``
    ``[B, horizon]`` bool, and the anchor ``episode_index``, ``t`` ``[B]`` int64.
    """

    def __init__(self, store: "Store | str | os.PathLike[str]", **spec):
        self.store = store if isinstance(store, Store) else Store(store)
        self.spec = dict(spec)
        self._w = _native.Windows(self.store._native, **spec)

    @property
    def native(self):
        # A forked DataLoader worker uses the parent's object as it is (its buffers and mappings
        # are inherited; batch threads are started per iteration, in the worker). Reopening there
        # would be wrong: a rayon pool the parent started has no threads in the child, and any
        # parallel hash would wait for them forever.
        return self._w

    def __getstate__(self):
        # Spawned workers (and pickles) reopen the store in their own process.
        return {"path": self.store.path, "spec": self.spec}

    def __setstate__(self, state):
        self.store = Store(state["path"])
        self.spec = state["spec"]
        self._w = _native.Windows(self.store._native, **self.spec)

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
        """Windows ``ids`` as one batch (dict of numpy arrays, see the class docs)."""
        return self.native.get([int(i) for i in ids])

    def epoch_ids(self, epoch: int, seed: Optional[int] = 0, rank: int = 0, world: int = 1) -> list:
        """Window ids of ``epoch`` for shard ``rank`` of ``world`` (seeded permutation, then
        DistributedSampler's padding and striding)."""
        return self.native.epoch_ids(int(epoch), seed, int(rank), int(world))
