"""Type stubs of the extension module (``python/src/*.rs``); the pure-Python layer
(``ptpdata``, ``ptpdata.torch``, ``ptpdata.policy``) is what users call, and it is annotated in
place. ``py.typed`` marks the package as typed (PEP 561)."""

from os import PathLike
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

import numpy as np

__version__: str

class PtpdataError(Exception):
    """An error of the ptpdata core: a store, cache or window spec that cannot be used, with the
    file, feature and what was expected."""

class ArrowStream:
    def __arrow_c_stream__(self, requested_schema: Optional[object] = None) -> object: ...
    def column_names(self) -> List[str]: ...

class Store:
    def __init__(self, path: "str | PathLike[str]") -> None: ...
    @property
    def path(self) -> str: ...
    def manifest_json(self) -> str: ...
    def stats_json(self) -> str: ...
    def caches_json(self) -> str: ...
    def episodes(self) -> ArrowStream: ...
    def frames(self, columns: Optional[List[str]] = None, episodes: Optional[List[int]] = None) -> ArrowStream: ...

class BatchIter(Iterator[Dict[str, Any]]):
    def __iter__(self) -> "BatchIter": ...
    def __next__(self) -> Dict[str, Any]: ...
    def __len__(self) -> int: ...
    @property
    def batches_in_epoch(self) -> int: ...

class Windows:
    def __init__(
        self,
        store: Store,
        n_obs: int = 16,
        horizon: int = 32,
        subsample: int = 1,
        pad_before: Optional[int] = None,
        pad_after: Optional[int] = None,
        obs: Optional[List[str]] = None,
        cache: Optional[str] = None,
        action: Optional[str] = None,
        images: Optional[List[str]] = None,
        split: Optional[str] = None,
        val_ratio: Optional[float] = None,
        split_seed: int = 42,
        val: bool = False,
        names: Optional[str] = None,
        rename: Optional[Dict[str, str]] = None,
        episodes: Optional[List[int]] = None,
    ) -> None: ...
    def __len__(self) -> int: ...
    def keys(self) -> Tuple[List[str], str, List[str], List[str]]: ...
    def describe_json(self) -> str: ...
    def window_info_json(self, i: int) -> str: ...
    def get(self, ids: List[int]) -> Dict[str, np.ndarray]: ...
    def epoch_ids(self, epoch: int, seed: Optional[int], rank: int = 0, world: int = 1) -> List[int]: ...
    def batches(
        self,
        epoch: int,
        batch_size: int,
        seed: Optional[int],
        rank: int = 0,
        world: int = 1,
        drop_last: bool = False,
        start: int = 0,
        stride: int = 1,
        offset: int = 0,
        threads: int = 2,
        depth: int = 4,
    ) -> BatchIter: ...

class Hasher:
    def __init__(self) -> None: ...
    def update(self, data: bytes) -> None: ...
    def hexdigest(self) -> str: ...

class Lease: ...

def build_cache(
    store: Store,
    encode: Callable[[Sequence[np.ndarray], Optional[np.ndarray]], np.ndarray],
    checkpoint_blake3: str,
    spec_json: str,
    description: str,
    batch: int = 64,
    dtype: str = "f32",
    threads: int = 1,
    device: str = "cpu",
    progress: Optional[Callable[[int, int], None]] = None,
    shard: Optional[Tuple[int, int]] = None,
) -> str: ...
